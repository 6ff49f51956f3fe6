"""Feature extraction throughput at 1080p 59.94 fps: decoding alone against the extraction
`rig train` and `rig predict` run, at the source's bitrate and at a camcorder's, and on a
Dask cluster of 1 and 2 worker processes.

One run prints, for the same 1080p 59.94 fps file (a rendered clip by default, or an
episode's video, or any video):

- decoding alone (OpenCV's FFmpeg backend, every frame read as BGR), and the full
  extraction with the default settings: the video in contiguous parts, one local worker
  process per part, as many parts as usable cores (at most 4; 2 on 2 cores), the code
  `rig train` runs on an episode and `rig predict` on a video (``estimators.parts``); as
  frames/s, x real time (59.94 frames/s = 1.0) and the ratio extraction / decoding;
- the same on a copy re-encoded at a camcorder's bitrate (H.264 High, 1080p60, 40 Mb/s,
  maxrate 50 Mb/s, buffer 80 Mb, as a Canon or Sony camcorder writes);
- the extraction as the tasks of a Dask ``LocalCluster`` of 1 and 2 worker processes (one
  thread each, the cluster's start not timed), on the source file, and from those figures
  the time an archive of 500 video-hours takes on N machines like this one;
- the load averages at the start and the end: above the number of cores, other work shared
  the machine and the figures are low.

    .venv/bin/python benchmarks/bench_features.py [--episode EP.h5 | --video FILE]
        [--frames N] [--bitrate-mbps 40] [--no-dask] [--variants] [--ceiling] [--contend F]

``--ceiling`` also runs, side by side, one whole-file extraction per core, each in one
process decoding inline as a part's worker does (no parts, warm-up frames, start-up or
merge): the most the default extraction could reach on this machine with these features.

``--contend F`` measures a slow machine state on purpose: while the files are timed, one
background process per core is busy a fraction F of every 20 ms (at the same priority), as
other tenants of a shared machine or virtual host are. F = 0.25 takes about a quarter of
the machine: it brought decoding alone down by 12-24 % in the measured runs, a milder state
than the slow ones seen on 2-core virtual machines (decoding alone at 125-160 frames/s
against 186-211 when idle, 25-40 % down). F must be in [0, 1]; 0 (the default) is none.

Without ``--episode`` or ``--video`` a clip of ``--frames`` (default 2400, the shortest
video cut into two parts) 1920x1080 frames is rendered with rig.sim.scene and encoded with
ffmpeg (H.264 High, 8 Mb/s). With ``--frames`` an episode's video or ``--video`` is cut to
its first N frames by a stream copy (not re-encoded). ``--variants`` also times the
one-process streaming extraction with DIS (default and ultrafast) and Farneback, and its
Python heap peak.
"""

from __future__ import annotations

import argparse
import contextlib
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
#: the camcorder-like re-encode (H.264 High at 1080p60, as a Canon or Sony camcorder writes)
CAMERA = ["-c:v", "libx264", "-profile:v", "high", "-pix_fmt", "yuv420p", "-preset", "veryfast"]


def _ffmpeg(*args: str) -> None:
    if shutil.which("ffmpeg") is None:
        sys.exit("ffmpeg not found (make install installs it)")
    subprocess.run(["ffmpeg", "-loglevel", "error", "-y", *args], check=True)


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


def source_video(args: argparse.Namespace, td: Path) -> Path:
    """The file every figure is measured on: rendered, an episode's video or ``--video``,
    cut to ``--frames`` by a stream copy when asked."""
    if args.episode is None and args.video is None:
        path = td / "clip.mov"
        w, h = (int(v) for v in args.size.split("x"))
        t0 = time.perf_counter()
        render_clip(path, args.frames or 2400, (w, h))
        print(f"rendered + encoded {args.frames or 2400} frames {w}x{h} in "
              f"{time.perf_counter() - t0:.1f} s", file=sys.stderr)
        return path
    if args.episode is not None:
        from dataset.episode import Episode

        src = Episode.open(args.episode).video_path
    else:
        src = args.video
    if not args.frames:
        return Path(src)
    cut = td / f"first{args.frames}{Path(src).suffix}"
    _ffmpeg("-i", str(src), "-map", "0:v:0", "-c", "copy", "-frames:v", str(args.frames),
            str(cut))
    return cut


def camera_copy(src: Path, dst: Path, mbps: float) -> Path:
    """``src`` re-encoded at a camcorder's bitrate (constant frame rate kept)."""
    _ffmpeg("-i", str(src), "-map", "0:v:0", *CAMERA, "-b:v", f"{mbps:g}M",
            "-maxrate", f"{1.25 * mbps:g}M", "-bufsize", f"{2 * mbps:g}M", str(dst))
    return dst


def describe(path: Path) -> str:
    """Size, rate, frames and bitrate of a video, as its container says."""
    from dataset.video import probe_video

    info = probe_video(path)
    mbps = path.stat().st_size * 8 / (info.n_frames / info.fps) / 1e6
    return f"{info.describe()}, {info.n_frames} frames, {mbps:.1f} Mb/s"


def time_decode(path: Path) -> tuple[int, float, float]:
    from estimators.features import read_video_frames

    frames, _, _ = read_video_frames(path)
    c0, t0 = time.process_time(), time.perf_counter()
    n = sum(1 for _ in frames)
    return n, time.perf_counter() - t0, time.process_time() - c0


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def time_default(path: Path, cluster=None) -> tuple[int, float, int, float]:
    """The default extraction (``rig predict``'s and ``rig train``'s parts: the usable
    cores' worker processes, or the cluster's threads as tasks): frames, wall s, parts, and
    CPU s of this process and its local workers (not a cluster's: those are not its
    children)."""
    from estimators.features import FeatureParams
    from estimators.parts import VideoFrames, plan_parts
    from estimators.predict import n_parts_for, video_features

    src = VideoFrames(path)
    # the parts the run will have (a video shorter than two parts is extracted in one)
    jobs = plan_parts(src, FeatureParams(), n_parts_for(None, cluster))
    c0, t0 = time.process_time() + _children_cpu_s(), time.perf_counter()
    raw, _ = video_features(FeatureParams(), src, workers=None, cluster=cluster)
    wall = time.perf_counter() - t0
    cpu = time.process_time() + _children_cpu_s() - c0
    return len(raw), wall, len(jobs) if jobs else 1, cpu


#: a background process busy ``sys.argv[1]`` of every 20 ms until it is stopped
_CONTENDER = """
import sys, time
busy = 0.02 * float(sys.argv[1])
while True:
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < busy:
        pass
    time.sleep(max(0.02 - busy, 0.0))
"""


class Contention:
    """One background process per core, each busy ``fraction`` of the time (a slow machine
    state on purpose); stopped on leaving the block."""

    def __init__(self, fraction: float) -> None:
        if not 0 < fraction <= 1:
            raise ValueError(f"the busy fraction must be in (0, 1], got {fraction:g}")
        self.fraction = fraction
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> Contention:
        import os

        n = os.cpu_count() or 1
        self.procs = [subprocess.Popen([sys.executable, "-c", _CONTENDER, str(self.fraction)])
                      for _ in range(n)]
        print(f"contention: {n} background processes, each busy {self.fraction:.0%} of the "
              "time")
        return self

    def __exit__(self, *exc) -> None:
        for p in self.procs:
            p.terminate()
        for p in self.procs:
            p.wait()


def load() -> str:
    """The machine's state: its load averages against its cores (a load above the cores
    means other work shared them, and the figures are low)."""
    import os

    one, five, _ = os.getloadavg()
    return f"load average {one:.1f} (1 min), {five:.1f} (5 min) on {os.cpu_count()} cores"


def rate(n: int, wall: float) -> str:
    return f"{n / wall:7.1f} frames/s ({n / wall / FPS:.2f}x real time)"


def bench_file(label: str, path: Path) -> tuple[float, float]:
    """Decoding alone and the default extraction of one file; their frames/s."""
    print(f"{label}: {describe(path)}")
    n, wall, cpu = time_decode(path)
    dec = n / wall
    print(f"  decode only             : {rate(n, wall)}, {1e3 * cpu / n:.1f} CPU-ms/frame")
    n, wall, parts, cpu = time_default(path)
    ext = n / wall
    print(f"  extraction, {parts} process{'es' if parts > 1 else '  '}: {rate(n, wall)}, "
          f"{ext / dec:.2f} of decoding alone, {1e3 * cpu / n:.1f} CPU-ms/frame")
    return dec, ext


def bench_dask(path: Path) -> dict[int, float]:
    """The default extraction as tasks of a LocalCluster of 1 and 2 worker processes (one
    thread each; the cluster's start is not timed); frames/s per worker count."""
    from distributed import LocalCluster

    from estimators.cluster import Cluster

    out = {}
    for n_workers in (1, 2):
        with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                          host="127.0.0.1", dashboard_address=None, silence_logs=50) as lc, \
                Cluster(lc.scheduler_address) as grid:
            n, wall, parts, _ = time_default(path, cluster=grid)
        out[n_workers] = n / wall
        print(f"  Dask, {n_workers} worker{'s' if n_workers > 1 else ' '} ({parts} "
              f"part{'s' if parts > 1 else ''}): {rate(n, wall)}")
    return out


def archive_note(per_machine_fps: float, hours: float = 500.0) -> None:
    """What an archive of ``hours`` video-hours takes on N machines like this one, if the
    cluster scales linearly with machines (each extracting at ``per_machine_fps``)."""
    x = per_machine_fps / FPS
    est = ", ".join(f"{n} machine{'s' if n > 1 else ''}: {hours / (n * x):.0f} h"
                    for n in (1, 10, 50))
    print(f"estimate, {hours:.0f} video-hours at {x:.2f}x real time per machine (2 Dask "
          f"workers, linear in machines): {est}")


def time_extract(path: Path, params, *, heap: bool = False,
                 decode_thread: bool = True) -> tuple[int, float, float, float]:
    """Frames, wall s, CPU s and (with ``heap``) the Python heap peak in MB of one streaming
    extraction in this process (``decode_thread``: decoding ahead in a thread, as the
    one-process path does, or inline, as a part's worker does). ``tracemalloc`` slows Python
    down, so the heap is measured in a pass of its own and that pass's times are not
    reported."""
    from estimators.features import extract_frames, read_video_frames

    frames, _, _ = read_video_frames(path)
    if heap:
        tracemalloc.start()
    c0, t0 = time.process_time(), time.perf_counter()
    raw = extract_frames(frames, params, decode_thread=decode_thread)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    peak = 0.0
    if heap:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    return len(raw), wall, cpu, peak / 1e6


def _whole_file(path: str) -> tuple[int, float, float]:
    """One process: every frame of ``path`` decoded inline and through the featurizer, as a
    part's worker runs them (one OpenCV thread): frames, wall s, CPU s."""
    import cv2

    from estimators.features import FeatureParams

    cv2.setNumThreads(1)
    n, wall, cpu, _ = time_extract(Path(path), FeatureParams(), decode_thread=False)
    return n, wall, cpu


def bench_ceiling(path: Path, dec: float) -> None:
    """One whole-file extraction per core, side by side: the frames/s they give together
    (the default extraction's ceiling with these features on this machine)."""
    import multiprocessing as mp
    import os
    from concurrent.futures import ProcessPoolExecutor

    k = max(1, min(os.cpu_count() or 1, 4))
    with ProcessPoolExecutor(k, mp_context=mp.get_context("spawn")) as ex:
        runs = list(ex.map(_whole_file, [str(path)] * k))
    fps = sum(n / wall for n, wall, _ in runs)
    cpu_ms = 1e3 * sum(c for _, _, c in runs) / sum(n for n, _, _ in runs)
    print(f"  ceiling, {k} whole-file extractions side by side: {fps:7.1f} frames/s together "
          f"({fps / FPS:.2f}x real time), {fps / dec:.2f} of decoding alone, {cpu_ms:.1f} "
          "CPU-ms/frame")


def bench_variants(path: Path) -> None:
    """The one-process streaming extraction with DIS (default, ultrafast) and Farneback."""
    from estimators.features import FeatureParams
    from estimators.temporal import TemporalParams

    base = FeatureParams()
    variants = [("DIS " + base.temporal.dis_preset, base),
                ("DIS ultrafast", replace(base, temporal=replace(base.temporal,
                                                                 dis_preset="ultrafast"))),
                ("Farneback", replace(base, temporal=TemporalParams(
                    method="farneback", px_per_unit=base.temporal.px_per_unit)))]
    for name, params in variants:
        n, wall, cpu, _ = time_extract(path, params)
        print(f"  one process, {name:<13}: {rate(n, wall)}, {1e3 * cpu / n:.1f} CPU-ms/frame")
    *_, peak = time_extract(path, base, heap=True)
    print(f"  Python heap peak (one process, DIS {base.temporal.dis_preset}): {peak:.1f} MB")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--episode", type=Path, help="measure on this episode's video (e.g. one "
                     "of `rig demo --full`)")
    src.add_argument("--video", type=Path, help="measure on this video")
    ap.add_argument("--frames", type=int, default=0, help="frames to render (default 2400), "
                    "or the first N frames of --episode / --video (default: all)")
    ap.add_argument("--size", default="1920x1080", help="size of the rendered clip")
    ap.add_argument("--bitrate-mbps", type=float, default=40.0,
                    help="bitrate of the camcorder-like copy, Mb/s (default 40)")
    ap.add_argument("--no-dask", action="store_true", help="skip the Dask LocalCluster runs")
    ap.add_argument("--variants", action="store_true", help="also the one-process DIS / "
                    "Farneback variants and the heap peak")
    ap.add_argument("--ceiling", action="store_true", help="also one whole-file extraction "
                    "per core side by side (no parts): the most the extraction could reach")
    ap.add_argument("--contend", type=float, default=0.0, metavar="F",
                    help="a slow machine state on purpose: one background process per core "
                    "busy F of the time (0.25: about a quarter of the machine) while the "
                    "files are timed")
    args = ap.parse_args()
    if not 0 <= args.contend <= 1:
        ap.error(f"--contend must be between 0 and 1 (a fraction of each core), got "
                 f"{args.contend:g}")
    print(f"{load()} at the start")
    with tempfile.TemporaryDirectory() as tdir:
        td = Path(tdir)
        path = source_video(args, td)
        t0 = time.perf_counter()
        cam = camera_copy(path, td / "camera.mp4", args.bitrate_mbps)
        print(f"re-encoded at {args.bitrate_mbps:g} Mb/s in {time.perf_counter() - t0:.1f} s",
              file=sys.stderr)
        with Contention(args.contend) if args.contend else contextlib.nullcontext():
            dec, _ = bench_file("source", path)
            if args.ceiling:
                bench_ceiling(path, dec)
            dec, _ = bench_file(f"camcorder copy ({args.bitrate_mbps:g} Mb/s H.264 High)", cam)
            if args.ceiling:
                bench_ceiling(cam, dec)
            if not args.no_dask:
                print("source on a Dask LocalCluster (processes, 1 thread each):")
                archive_note(bench_dask(path)[2])
            if args.variants:
                print("source, one process:")
                bench_variants(path)
    print(f"{load()} at the end")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    crss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(f"max RSS: this process {rss:.0f} MB (the renderer when it ran), a child "
          f"{crss:.0f} MB (worker processes, ffmpeg)")


if __name__ == "__main__":
    main()
