"""Dataset builder benchmark: sync accuracy and build time.

1. Sync accuracy over seeds x MCU clock error x camera head start, on 100 s synthetic sessions
   with known truth (rig/sim/minisession.py; plus rig.sim.session sessions with
   --scene if that module is available): LED edge time error, drift error, per-frame label
   error (pipeline only = true per-sample force through the fitted sync and the exposure
   averaging; full = through the ADC and the calibration).
2. Build time of a 100 s 1080p session, split into decoding, LED work while searching and
   once the region is found, labels and writing, against a decode-only pass of the same file.

Usage: .venv/bin/python benchmarks/bench_dataset.py [--quick] [--no-accuracy] [--no-1080p]
       [--scene] [--duration S] [--scene-duration S]
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from dataset.build import build_episode
from rig.sim.minisession import make_session, score

ROOT = Path(__file__).resolve().parents[1]

T = 1001 / 60000


def accuracy(tmp: Path, quick: bool) -> None:
    seeds = [101, 102] if quick else [101, 102, 103, 104]
    ppms = [-500.0, 500.0] if quick else [-500.0, -120.0, 250.0, 500.0]
    earlies = [1.0, 10.0] if quick else [1.0, 4.5, 10.0]
    print("\n## Sync accuracy, 100 s sessions (own renderer, 192x108, H.264 crf 18)")
    print("| exposure | seed | ppm | early s | on err ms | off err ms | drift err ppm | "
          "label err % (pipeline) | label err % (full) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for exposure, name in ((T, "1/59.94"), (1 / 120, "1/120")):
        rows = []
        for i, seed in enumerate(seeds):
            ppm = ppms[i % len(ppms)]
            early = earlies[i % len(earlies)]
            d = tmp / f"acc_{name.replace('/', '_')}_{seed}"
            s = make_session(d, seed=seed, ppm=ppm, camera_early_s=early, led_ms=100_000,
                             size=(192, 108), exposure_s=exposure)
            r = build_episode(s.recording, s.video, s.calibration, d / "ep.h5",
                              exposure_s=exposure)
            m = score(s, r)
            rows.append(m)
            print(f"| {name} | {seed} | {ppm:+.0f} | {early:.1f} | {m['on_err_ms']:+.3f} | "
                  f"{m['off_err_ms']:+.3f} | {m['drift_err_ppm']:+.2f} | "
                  f"{m['label_pipeline_pct']:.3f} | {m['label_full_pct']:.3f} |")
        edge = np.abs([x for m in rows for x in (m["on_err_ms"], m["off_err_ms"])])
        drift = np.abs([m["drift_err_ppm"] for m in rows])
        print(f"| {name} | max | | | {edge.max():.3f} (edges) | | {drift.max():.2f} | "
              f"{max(m['label_pipeline_pct'] for m in rows):.3f} | "
              f"{max(m['label_full_pct'] for m in rows):.3f} |")


def scene_accuracy(tmp: Path, quick: bool, duration_s: float = 100.0) -> None:
    try:
        from rig.sim.camera import FRAME_PERIOD_S, CameraParams
        from rig.sim.session import simulate_session
    except ImportError:
        print("\n(rig.sim.session not available: scene sessions skipped)")
        return
    import h5py

    from dataset.labels import frame_labels

    print(f"\n## Sync accuracy on rig.sim.session sessions ({duration_s:.0f} s, 640x360, "
          "seeded lead 1..10 s and clock error)")
    print("| exposure | seed | ppm | lead s | on err ms | off err ms | drift err ppm | "
          "label err % (pipeline) | build s |")
    print("|---|---|---|---|---|---|---|---|---|")
    seeds = [11] if quick else [11, 12, 13]
    for exposure, name in ((FRAME_PERIOD_S, "1/59.94"), (1 / 120, "1/120")):
        for seed in seeds:
            d = tmp / f"scene_{name.replace('/', '_')}_{seed}"
            simulate_session(d, duration_s=duration_s, seed=seed,
                             camera_params=CameraParams(exposure_s=exposure))
            with h5py.File(d / "truth.h5", "r") as f:
                a = dict(f.attrs)
                ff = f["frames/force_N"][()]
                mt, mf = f["mcu/t_mcu_us"][()], f["mcu/force_N"][()]
            t0 = time.perf_counter()
            r = build_episode(d / "recording.h5", d / "video.mov", None, d / "ep.h5", raw=True,
                              exposure_s=exposure)
            bt = time.perf_counter() - t0
            s = r.sync
            lab = frame_labels(
                frame_t_video_s=np.arange(r.n_frames) * T, exposure_s=exposure,
                sample_t_video_s=s.mcu_to_video_s(mt), force=mf,
                sample_flags=np.zeros(mf.shape, np.uint8), led_on_video_s=s.led_on_video_s,
                led_off_video_s=s.led_off_video_s, fps=r.fps, max_gap_s=0.015)
            v = lab.valid
            pipe = np.abs(lab.force_N[v] - ff[v]).max() / np.ptp(ff) * 100
            on_err = (s.led_on_video_s - float(a["led_on_video_s"])) * 1e3
            off_err = (
                (s.led_off_video_s - float(a["led_off_video_s"])) * 1e3
                if s.led_off_video_s is not None else float("nan")
            )
            drift_err = (s.scale - float(a["video_from_mcu_scale"])) * 1e6
            print(f"| {name} | {seed} | {float(a['mcu_clock_ppm']):+.0f} | "
                  f"{float(a['camera_lead_s']):.1f} | {on_err:+.3f} | {off_err:+.3f} | "
                  f"{drift_err:+.2f} | {pipe:.3f} | {bt:.1f} |")


def render_1080p(tmp: Path, duration_s: float) -> tuple[Path, Path, Path]:
    """A 1080p session: the small synthetic session upscaled by ffmpeg (nearest neighbour,
    so the LED stays a small sharp region), re-encoded at a Canon-like bitrate."""
    s = make_session(tmp / "hd_src", seed=7, ppm=300.0, camera_early_s=2.5,
                     led_ms=int((duration_s - 4.0) * 1000), size=(320, 180), exposure_s=T)
    hd = tmp / "hd.mov"
    subprocess.run(
        ["ffmpeg", "-hide_banner", "-loglevel", "error", "-nostdin", "-i", str(s.video),
         "-vf", "scale=1920:1080:flags=neighbor", "-c:v", "libx264", "-preset", "ultrafast",
         "-b:v", "20M", "-g", "30", "-bf", "2", "-pix_fmt", "yuv420p",
         "-video_track_timescale", "60000", "-f", "mov", str(hd)],
        check=True,
    )
    return s.recording, hd, s.calibration


def build_time(tmp: Path, duration_s: float) -> None:
    import cv2

    print(f"\n## Build time, {duration_s:.0f} s 1080p session (20 Mb/s H.264, 2-core machine)")
    t0 = time.perf_counter()
    rec, video, cal = render_1080p(tmp, duration_s)
    print(f"(rendering the test video took {time.perf_counter() - t0:.0f} s, not counted)")
    # Decode-only baseline.
    cap = cv2.VideoCapture(str(video))
    c0, w0 = time.process_time(), time.perf_counter()
    n = 0
    while True:
        ok, _ = cap.read()
        if not ok:
            break
        n += 1
    cap.release()
    dec_cpu, dec_wall = time.process_time() - c0, time.perf_counter() - w0
    r = build_episode(rec, video, cal, tmp / "hd_ep.h5", exposure_s=T)
    ts = r.timings_s
    print("| step | seconds |")
    print("|---|---|")
    print(f"| decode only (baseline, {n} frames), wall | {dec_wall:.2f} |")
    print(f"| decode only, CPU | {dec_cpu:.2f} |")
    print(f"| build total, wall | {ts['total']:.2f} |")
    print(f"| video pass, wall | {ts['video_pass']:.2f} |")
    print(f"| decode inside the pass, CPU | {ts['video_decode_cpu']:.2f} |")
    print(f"| LED work, CPU (search + region) | {ts['led_cpu']:.2f} |")
    print(f"| labels | {ts['labels']:.3f} |")
    print(f"| write episode (incl. video sha256) | {ts['write']:.2f} |")
    from dataset.led import scan_video

    sc = scan_video(video)
    per_search = sc.led_search_s / max(1, sc.search_frames) * 1e3
    per_roi = sc.led_roi_s / max(1, sc.n_frames - sc.search_frames) * 1e3
    print(f"\nLED search ran on {sc.search_frames} of {sc.n_frames} frames "
          f"({per_search:.2f} CPU-ms per frame, block grid of the whole frame); after that "
          f"only a box of blocks around the LED is read (LED blocks used: {sc.roi.as_text()}) "
          f"({per_roi:.3f} CPU-ms per frame). Decoding: "
          f"{sc.decode_s / sc.n_frames * 1e3:.2f} CPU-ms per frame.")
    print(f"Sync on this session: drift {r.sync.drift_ppm:+.1f} ppm, mode {r.sync.mode}.")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer sessions")
    ap.add_argument("--no-accuracy", action="store_true", help="skip the own-renderer sessions")
    ap.add_argument("--no-1080p", action="store_true", help="skip the build-time benchmark")
    ap.add_argument("--scene", action="store_true", help="also run rig.sim.session sessions")
    ap.add_argument("--duration", type=float, default=100.0, help="1080p session length (s)")
    ap.add_argument("--scene-duration", type=float, default=100.0, help="scene session length")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_ds_") as td:
        tmp = Path(td)
        if not args.no_accuracy:
            accuracy(tmp, args.quick)
        if args.scene:
            scene_accuracy(tmp, args.quick, args.scene_duration)
        if not args.no_1080p:
            build_time(tmp, args.duration)


if __name__ == "__main__":
    main()
