"""Coded LED sync against the paper's pulse: accuracy of the fitted clock mapping.

Sessions of ``rig simulate session`` (100 s, 640x360, the scene's default camera: 1/120 s
shutter at 59.94 fps, its noise and compression), seeds chosen for MCU clock errors spread over
-500..+500 ppm, each rendered twice: with the coded sync (the default) and with the single pulse
(``--sync pulse``). Each is built with ``rig dataset build``'s code (``build_episode``, raw
counts) and compared with the truth file:

- mapping error: max over every frame of the video of |fitted - true| video time of the MCU
  time at that frame (ms), i.e. how far the labels' clock is off anywhere in the video;
- drift error: fitted minus true drift (ppm);
- edges: how many LED edges the fit used (and rejected as outliers);
- drift sd: the coded fit's own standard deviation of the drift (ppm), from its partly lit
  frames and their scatter (``dataset.sync_trace``): what the stretch of video allows.

Coded sessions are also cut (frames copied, re-encoded with the scene's encoder settings) to a
video that starts 30 s after the recording, one that stops 30 s before its end, and a 20 s
stretch from the middle; each cut is aligned against the full recording.

Usage: .venv/bin/python benchmarks/bench_sync.py [--sessions DIR] [--seeds 10,13,...]
       [--render-only [--modes coded,pulse]] [--quick] [--fresh]
DIR keeps the rendered sessions (rendering takes minutes each) and the measured rows
(DIR/results.json, reused by a rerun; ``--fresh`` measures again, after a change to the
aligner); default: a temporary folder.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

#: Seeds whose MCU clock errors (plan_session) span -427..+402 ppm.
SEEDS = (10, 13, 15, 12, 2, 17)
DURATION_S = 100.0
MODES = ("coded", "pulse")


def session_dir(root: Path, seed: int, mode: str) -> Path:
    return root / f"{mode}_{seed}"


def render(root: Path, seeds: tuple[int, ...], modes: tuple[str, ...] = MODES) -> None:
    """Render every missing session (mode-major, so the coded ones come first)."""
    from rig.sim.session import simulate_session

    for mode in modes:
        for seed in seeds:
            d = session_dir(root, seed, mode)
            if (d / "truth.h5").exists():
                continue
            if d.exists():  # an interrupted render: start it again
                for f in d.iterdir():
                    f.unlink()
            t0 = time.perf_counter()
            simulate_session(d, duration_s=DURATION_S, seed=seed, sync=mode)
            print(f"rendered {d.name} in {time.perf_counter() - t0:.0f} s", flush=True)


T = 1001 / 60000
EXPOSURE_S = 1 / 120


def truth_of(d: Path) -> dict:
    with h5py.File(d / "truth.h5", "r") as f:
        a = dict(f.attrs)
        a["t_last_sample_video_s"] = float(f["mcu/t_video_s"][-1])
        a["n_frames"] = int(f["frames/t_video_s"].shape[0])
    return a


def errors(sync, truth: dict, n_frames: int, first_frame: int = 0) -> tuple[float, float]:
    """(max mapping error over the video's frames in ms, drift error in ppm)."""
    t_v = (first_frame + np.arange(n_frames)) * T  # the source video's clock
    off, scale = float(truth["video_from_mcu_offset_s"]), float(truth["video_from_mcu_scale"])
    t_mcu_us = (t_v - off) / scale * 1e6
    fitted = sync.offset_s + sync.scale * t_mcu_us * 1e-6 + first_frame * T
    return float(np.abs(fitted - t_v).max() * 1e3), (sync.scale - scale) * 1e6


def measure(root: Path, rec: Path, video: Path, truth: dict, first_frame: int = 0) -> dict:
    """Build and score one video (cached in DIR/results.json: reruns only build new ones)."""
    import json

    from dataset.build import build_episode

    cache_path = root / "results.json"
    cache = json.loads(cache_path.read_text()) if cache_path.exists() else {}
    key = f"{rec.parent.name}/{video.name}"
    if key in cache:
        return cache[key]
    out = video.with_suffix(".ep.h5")
    if out.exists():
        out.unlink()
    t0 = time.perf_counter()
    r = build_episode(rec, video, None, out, raw=True, exposure_s=EXPOSURE_S)
    m, dd = errors(r.sync, truth, r.n_frames, first_frame)
    s = r.sync
    res = {"map_err_ms": m, "drift_err_ppm": dd, "frames": r.n_frames, "edges": s.n_edges,
           "rejected": s.n_rejected, "marks": list(s.marks_matched or (0, 0)),
           "drift_sd_ppm": s.drift_sd_ppm, "build_s": time.perf_counter() - t0}
    out.unlink()
    cache = json.loads(cache_path.read_text()) if cache_path.exists() else {}
    cache[key] = res
    cache_path.write_text(json.dumps(cache, indent=1))
    return res


def cuts(truth: dict) -> dict[str, tuple[int, int]]:
    """(first frame, frames) of the three partial videos."""
    on = float(truth["led_on_video_s"])
    end = float(truth["t_last_sample_video_s"])
    n = int(truth["n_frames"])
    late = int(np.ceil((on + 30.0) / T))
    early = int((end - 30.0) / T)
    mid = int(((on + end) / 2 - 10.0) / T)
    return {"starts 30 s late": (late, n - late), "stops 30 s early": (0, early),
            "middle 20 s": (mid, int(round(20.0 / T)))}


def report(root: Path, seeds: tuple[int, ...]) -> None:
    from rig.sim.session import cut_video

    print(f"## Coded LED sync vs the pulse: {DURATION_S:.0f} s rig.sim.session sessions, "
          "640x360, 1/120 s shutter at 59.94 fps (scene defaults)")
    print("mapping error = max over every frame of |fitted - true video time| of the MCU time")
    print("\n| seed | MCU ppm | coded: map err ms | coded: drift err ppm | coded: drift sd ppm "
          "| coded: edges (rejected) | pulse: map err ms | pulse: drift err ppm |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    for seed in seeds:
        dc, dp = session_dir(root, seed, "coded"), session_dir(root, seed, "pulse")
        tc = truth_of(dc)
        c = measure(root, dc / "recording.h5", dc / "video.mov", tc)
        if (dp / "truth.h5").exists():
            p = measure(root, dp / "recording.h5", dp / "video.mov", truth_of(dp))
            pm, pd = f"{p['map_err_ms']:.3f}", f"{p['drift_err_ppm']:+.2f}"
            rows.append((c["map_err_ms"], c["drift_err_ppm"], p["map_err_ms"],
                         p["drift_err_ppm"]))
        else:
            pm = pd = "n/a"
            rows.append((c["map_err_ms"], c["drift_err_ppm"], np.nan, np.nan))
        print(f"| {seed} | {float(tc['mcu_clock_ppm']):+.0f} | {c['map_err_ms']:.3f} | "
              f"{c['drift_err_ppm']:+.2f} | {_sd(c)} | {c['edges']} ({c['rejected']}) | {pm} | "
              f"{pd} |", flush=True)
    a = np.array(rows)
    print(f"| **max** | | **{a[:, 0].max():.3f}** | **{np.abs(a[:, 1]).max():.2f}** | | | "
          f"**{np.nanmax(a[:, 2]):.3f}** | **{np.nanmax(np.abs(a[:, 3])):.2f}** |")

    print("\n## Partial videos (coded sessions, cut and re-encoded), against the whole "
          "recording")
    print("\n| seed | video | frames | marks matched | map err ms | drift err ppm | drift sd ppm |")
    print("|---|---|---|---|---|---|---|")
    worst: dict[str, list[tuple[float, float]]] = {}
    for seed in seeds:
        dc = session_dir(root, seed, "coded")
        tc = truth_of(dc)
        for name, (first, n) in cuts(tc).items():
            v = dc / f"cut_{name.split()[0]}_{name.split()[1]}.mov"
            if not v.exists():
                cut_video(dc / "video.mov", v, first, n)
            r = measure(root, dc / "recording.h5", v, tc, first_frame=first)
            worst.setdefault(name, []).append((r["map_err_ms"], abs(r["drift_err_ppm"])))
            mk = r["marks"]
            print(f"| {seed} | {name} | {r['frames']} | {mk[0]}..{mk[1]} | "
                  f"{r['map_err_ms']:.3f} | {r['drift_err_ppm']:+.2f} | {_sd(r)} |", flush=True)
    for name, w in worst.items():
        print(f"| **max** | {name} | | | **{max(x for x, _ in w):.3f}** | "
              f"**{max(y for _, y in w):.2f}** | |")


def _sd(r: dict) -> str:
    """The fit's drift sd (ppm) of one result, or n/a (the edge fit stood, or an old cache)."""
    sd = r.get("drift_sd_ppm")
    return "n/a" if sd is None else f"{sd:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=Path, default=None, help="folder for the sessions")
    ap.add_argument("--seeds", default=",".join(map(str, SEEDS)), help="comma-separated seeds")
    ap.add_argument("--render-only", action="store_true", help="only render the sessions")
    ap.add_argument("--quick", action="store_true", help="first two seeds only")
    ap.add_argument("--no-render", action="store_true",
                    help="report on the sessions there are (pulse columns n/a if missing)")
    ap.add_argument("--modes", default=",".join(MODES), help="modes to render (coded,pulse)")
    ap.add_argument("--fresh", action="store_true",
                    help="measure every video again (drop DIR/results.json)")
    a = ap.parse_args()
    seeds = tuple(int(s) for s in a.seeds.split(","))[: 2 if a.quick else None]
    with tempfile.TemporaryDirectory() as tmp:
        root = a.sessions or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        if not a.no_render:
            render(root, seeds, tuple(a.modes.split(",")))
        if a.render_only:
            return
        if a.fresh:
            (root / "results.json").unlink(missing_ok=True)
        report(root, seeds)


if __name__ == "__main__":
    sys.exit(main())
