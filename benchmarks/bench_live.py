"""`rig live` latency and frame rate: a synthetic session's video played as a camera.

For each resolution: simulate a session (``--seconds`` of video at 59.94 fps), build its
episode, train a small causal model (ridge), then run the live pipeline on the video twice:

- ``--realtime`` (frames due at their presentation times, dropped when the loop is behind):
  the estimate rate, dropped frames and the latency distribution (scheduled presentation to
  estimate ready: median, p90, p95, p99, max) against the frame period;
- every frame as fast as it goes: the pipeline's own cost (ms per frame, frames/s).

LSL is kept on the loopback interface (rig/lsl_loopback.cfg); the LSL outlet is on, with no
consumer, so its cost is in the figures.

    .venv/bin/python benchmarks/bench_live.py [--seconds 20] [--sizes 640x360,1280x720]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from rig.lsl import use_loopback_config  # noqa: E402

use_loopback_config()


def _prepare(d: Path, size: tuple[int, int], seconds: float) -> tuple[Path, Path]:
    from bench_estimators import calibrate_memory

    from dataset.build import build_episode
    from dataset.split import SplitConfig, make_split
    from estimators.train import TrainConfig, train_from_split
    from rig.sim.session import simulate_session

    s = d / "session"
    simulate_session(s, duration_s=seconds, seed=1, resolution=size, camera_lead_s=1.0)
    cal = calibrate_memory(1, d / "cal.json")
    ep = d / "ep.h5"
    build_episode(s / "recording.h5", s / "video.mov", cal, ep)
    split = d / "split.json"
    make_split([ep], SplitConfig(test_seconds=seconds / 4, guard_seconds=0.5, seed=0)).save(split)
    cfg = TrainConfig(filter_mode="causal", spatial_lead_frames=0, candidates=("ridge",),
                      kalman_em_iter=3)
    train_from_split(split, d / "model", cfg)
    return s / "video.mov", d / "model"


def _run(video: Path, model_dir: Path, realtime: bool) -> dict:
    from estimators.live import CausalPredictor
    from estimators.train import ForceModel
    from rig.live import FrameSource, live_outlet, run_live

    model = ForceModel.load(model_dir)
    src = FrameSource(str(video), realtime=realtime)
    pred = CausalPredictor(model, src.fps)
    outlet = live_outlet("gripforce-bench-live", src.fps, str(model_dir)).start()
    t0, c0 = time.monotonic(), time.process_time()
    try:
        res = run_live(pred, src, outlet=outlet)
    finally:
        outlet.close()
        pred.close()
    wall, cpu = time.monotonic() - t0, time.process_time() - c0
    return {"res": res, "wall": wall, "cpu": cpu, "fps_file": src.fps}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--sizes", default="640x360,1280x720")
    args = ap.parse_args()
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    for size in sizes:
        with tempfile.TemporaryDirectory(prefix="gripforce-bench-live-") as tmp:
            video, model = _prepare(Path(tmp), size, args.seconds)
            rt = _run(video, model, realtime=True)
            full = _run(video, model, realtime=False)
        r, f = rt["res"], full["res"]
        period = 1e3 / rt["fps_file"]
        lat = r.latency_ms
        q = np.percentile(lat, [50, 90, 95, 99]) if lat.size else [np.nan] * 4
        print(f"{size[0]}x{size[1]} --realtime: {r.frames} frames estimated at {r.fps:.2f} fps "
              f"(file {rt['fps_file']:.3f}), {r.dropped} dropped; latency ms median {q[0]:.1f}, "
              f"p90 {q[1]:.1f}, p95 {q[2]:.1f}, p99 {q[3]:.1f}, max {lat.max():.1f} "
              f"(1 period {period:.1f}, 2 periods {2 * period:.1f}; "
              f"{100 * np.mean(lat < 2 * period):.1f} % below 2 periods)")
        print(f"{size[0]}x{size[1]} every frame: {f.frames} frames in {full['wall']:.1f} s = "
              f"{f.frames / full['wall']:.1f} frames/s, {1e3 * full['cpu'] / max(f.frames, 1):.1f}"
              f" CPU-ms/frame, {1e3 * full['wall'] / max(f.frames, 1):.1f} wall-ms/frame")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
