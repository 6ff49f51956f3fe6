"""Feature extraction speed on a 1080p H.264 clip at 59.94 fps, DIS vs Farneback.

Renders a short synthetic clip with rig.sim.scene (the estimators never import rig; the
benchmark may), encodes it with ffmpeg (H.264 High, 60000/1001 fps, ~8 Mb/s), then times:
decoding alone, the full streaming extraction (decode thread + preprocessing + spatial +
temporal fine features) with DIS (default) and with Farneback, and reports frames/s, the
real-time factor (1.0 = 59.94 frames/s), CPU time per frame and peak memory.

    .venv/bin/python benchmarks/bench_features.py [--frames 300] [--size 1920x1080]
        [--episode demo-output/<run>/episode1.h5] [--dask]

With ``--episode`` it also times the extraction `rig train` runs on that episode with 1 and 2
local worker processes, and with ``--dask`` the same on a Dask ``LocalCluster`` of 1 and 2
worker processes (one thread each, on this machine).
"""

from __future__ import annotations

import argparse
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import tracemalloc
from dataclasses import replace
from pathlib import Path

import numpy as np

FPS = 60000 / 1001


def render_clip(path: Path, n: int, size: tuple[int, int], seed: int = 0) -> None:
    from rig.sim.camera import CameraParams
    from rig.sim.profiles import builtin_profile
    from rig.sim.scene import Scene, SceneParams, build_timeline

    if shutil.which("ffmpeg") is None:
        sys.exit("ffmpeg not found (make install installs it)")
    prof = builtin_profile(seed, 100.0)
    t = np.arange(n) / FPS
    tl = build_timeline(SceneParams(), CameraParams(), seed=seed, t_video_s=t,
                        force_of_video_time=prof, led_on_s=0.0, led_off_s=None)
    sc = Scene(seed=seed, size=size)
    w, h = size
    cmd = ["ffmpeg", "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "bgr24",
           "-s", f"{w}x{h}", "-r", "60000/1001", "-i", "-", "-c:v", "libx264",
           "-profile:v", "high", "-pix_fmt", "yuv420p", "-b:v", "8M", "-preset", "veryfast",
           str(path)]
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE)
    assert proc.stdin is not None
    for i in range(n):
        proc.stdin.write(sc.render(tl, i).tobytes())
    proc.stdin.close()
    if proc.wait() != 0:
        sys.exit("ffmpeg failed")


def time_decode(path: Path) -> tuple[int, float, float]:
    from estimators.features import read_video_frames

    frames, _, _ = read_video_frames(path)
    c0, t0 = time.process_time(), time.perf_counter()
    n = sum(1 for _ in frames)
    return n, time.perf_counter() - t0, time.process_time() - c0


def time_extract(path: Path, params, *, heap: bool = False) -> tuple[int, float, float, float]:
    """Frames, wall s, CPU s and (with ``heap``) the Python heap peak in MB of one streaming
    extraction. ``tracemalloc`` slows Python down, so the heap is measured in a pass of its
    own and that pass's times are not reported."""
    from estimators.features import extract_frames, read_video_frames

    frames, _, _ = read_video_frames(path)
    if heap:
        tracemalloc.start()
    c0, t0 = time.process_time(), time.perf_counter()
    raw = extract_frames(frames, params)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    peak = 0.0
    if heap:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    return len(raw), wall, cpu, peak / 1e6


def time_episode(episode_path: Path, workers: int,
                 cluster=None) -> tuple[int, float, float]:
    """``extract_episode`` (the path `rig train` takes) on a copy of the episode in a
    temporary folder (the video is linked), with ``workers`` processes (or parts, on
    ``cluster``); wall s, RSS MB of the children (the workers) at their peak."""
    import shutil as sh

    from dataset.episode import Episode
    from estimators.features import FeatureParams, extract_episode

    with tempfile.TemporaryDirectory() as td:
        ep = Episode.open(episode_path)
        dst = Path(td) / episode_path.name
        sh.copyfile(episode_path, dst)
        rel = Path(str(ep.attrs["video_relpath"]))
        (Path(td) / rel).parent.mkdir(parents=True, exist_ok=True)
        (Path(td) / rel).symlink_to(ep.video_path.resolve())
        t0 = time.perf_counter()
        raw = extract_episode(Episode.open(dst), FeatureParams(), workers=workers,
                              cluster=cluster)
        wall = time.perf_counter() - t0
    rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return len(raw), wall, rss


def time_dask(episode_path: Path) -> None:
    """The episode's extraction as tasks of a LocalCluster with 1 and 2 worker processes
    (one thread each; the cluster's start is not timed)."""
    from distributed import LocalCluster

    from estimators.cluster import Cluster

    for n_workers in (1, 2):
        with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                          host="127.0.0.1", dashboard_address=None, silence_logs=50) as lc, \
                Cluster(lc.scheduler_address) as grid:
            n, wall, _ = time_episode(episode_path, n_workers, cluster=grid)
        print(f"episode, Dask {n_workers} worker{'s' if n_workers > 1 else ''}: {n} frames in "
              f"{wall:.1f} s = {n / wall:7.1f} frames/s ({n / wall / FPS:.2f}x real time)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--video", type=Path, help="use this video instead of rendering one")
    ap.add_argument("--no-farneback", action="store_true")
    ap.add_argument("--episode", type=Path, help="also time `rig train`'s extraction of this "
                    "episode (e.g. one of `rig demo --full`) with 1 and 2 worker processes")
    ap.add_argument("--dask", action="store_true", help="with --episode: also on a Dask "
                    "LocalCluster of 1 and 2 worker processes")
    args = ap.parse_args()
    from estimators.features import FeatureParams
    from estimators.temporal import TemporalParams

    if args.episode is not None:
        # first, while the only child processes are the extraction workers (the clip's ffmpeg
        # encoder would otherwise count in RUSAGE_CHILDREN's peak)
        for workers in (1, 2):
            n, wall, crss = time_episode(args.episode, workers)
            extra = f", worker max RSS {crss:.0f} MB" if workers > 1 else ""
            print(f"episode, {workers} process{'es' if workers > 1 else ''}: {n} frames in "
                  f"{wall:.1f} s = {n / wall:7.1f} frames/s ({n / wall / FPS:.2f}x real time)"
                  f"{extra}")
        if args.dask:
            time_dask(args.episode)
    w, h = (int(v) for v in args.size.split("x"))
    with tempfile.TemporaryDirectory() as td:
        path = args.video
        if path is None:
            path = Path(td) / "clip.mov"
            t0 = time.perf_counter()
            render_clip(path, args.frames, (w, h))
            print(f"rendered + encoded {args.frames} frames {w}x{h} in "
                  f"{time.perf_counter() - t0:.1f} s", file=sys.stderr)
        n, wall, cpu = time_decode(path)
        print(f"decode only        : {n / wall:7.1f} frames/s  ({n / wall / FPS:.2f}x real "
              f"time), {1e3 * cpu / n:.1f} CPU-ms/frame")
        base = FeatureParams()
        variants = [("DIS " + base.temporal.dis_preset, base)]
        for preset in ("ultrafast",):
            variants.append((f"DIS {preset}", replace(
                base, temporal=replace(base.temporal, dis_preset=preset))))
        if not args.no_farneback:
            variants.append(("Farneback", replace(base, temporal=TemporalParams(
                method="farneback", px_per_unit=base.temporal.px_per_unit))))
        for name, params in variants:
            n, wall, cpu, _ = time_extract(path, params)
            print(f"features {name:<10}: {n / wall:7.1f} frames/s  ({n / wall / FPS:.2f}x real "
                  f"time), {1e3 * cpu / n:.1f} CPU-ms/frame")
        *_, peak = time_extract(path, base, heap=True)
        print(f"Python heap peak (DIS {base.temporal.dis_preset}, separate pass): {peak:.1f} MB")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"process max RSS {rss:.0f} MB (includes the renderer when it ran)")


if __name__ == "__main__":
    main()
