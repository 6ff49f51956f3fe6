"""Coded LED sync against the paper's pulse: accuracy of the fitted clock mapping.

Sessions of ``rig simulate session`` (100 s, 640x360, the scene's default camera: 1/120 s
shutter at 59.94 fps, its noise and compression), seeds chosen for MCU clock errors spread over
-500..+500 ppm, each rendered twice: with the coded sync (the default) and with the single pulse
(``--sync pulse``). Each is built with ``rig dataset build``'s code (``build_episode``, raw
counts) and compared with the truth file:

- mapping error: max over every frame of the video of |fitted - true| video time of the MCU
  time at that frame (ms), i.e. how far the labels' clock is off anywhere in the video;
- drift error: fitted minus true drift (ppm);
- edges: how many LED edges the fit used (and rejected as outliers), the residual RMS.

Coded sessions are also cut (frames copied, re-encoded with the scene's encoder settings) to a
video that starts 30 s after the recording, one that stops 30 s before its end, and a 20 s
stretch from the middle; each cut is aligned against the full recording.

Usage: .venv/bin/python benchmarks/bench_sync.py [--sessions DIR] [--seeds 10,13,...]
       [--render-only] [--quick]
DIR keeps the rendered sessions (rendering takes minutes each); default: a temporary folder.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=Path, default=None, help="folder for the sessions")
    ap.add_argument("--seeds", default=",".join(map(str, SEEDS)), help="comma-separated seeds")
    ap.add_argument("--render-only", action="store_true", help="only render the sessions")
    ap.add_argument("--quick", action="store_true", help="first two seeds only")
    a = ap.parse_args()
    seeds = tuple(int(s) for s in a.seeds.split(","))[: 2 if a.quick else None]
    with tempfile.TemporaryDirectory() as tmp:
        root = a.sessions or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        render(root, seeds)
        if a.render_only:
            return
        report(root, seeds)


if __name__ == "__main__":
    sys.exit(main())
