"""A long video's features in contiguous parts, extracted in parallel.

``estimators.features.extract_episode(..., workers=N)`` cuts an episode's video into N
contiguous parts (:func:`split_parts`). Every part after the first starts
:data:`WARMUP_FRAMES` early and throws those rows away, so its adaptive state (the skin
model's 60-frame memory, the marker track, the previous frame of the flow pair) is the
sequential one up to the skin model's decayed memory; the colour map gets the mm scale and
the hand-tracking reference frame the video's first frames gave, and the skin model the veto
table they first learned (:func:`plan_parts`, one pass over the first part's frames).

A plain video (``rig predict --video``, no episode) is cut the same way
(:class:`VideoFrames`): a part after the first seeks to its frames and knows each frame's
index by its presentation time on the video's constant-rate grid (checked on every frame it
decodes), and the last part reads to the video's end, as the one-process pass does.

A part is a :class:`PartJob`: everything a worker needs, picklable. Two engines run the jobs,
and both run the same per-part code (:func:`part_rows`), so their rows are the same to the
bit:

- the local pool (:func:`run_local`, the default): one fresh interpreter per part
  (``python -m estimators._partworker``), writing its rows to a part file next to the cache;
- a Dask cluster (``estimators.cluster``): each part a task whose result is its rows
  (:func:`run_part`), sent back to the client, which appends them to the cache.
"""

from __future__ import annotations

import json
import os
import queue
import threading
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dataset.errors import FormatError
from estimators.features import FeatureParams, FrameFeaturizer, RawFeatures, _read, _Sink

#: frames each worker after the first runs before its part starts (state warm-up: the skin
#: model's 60-frame memory decays to < 1 %, the marker is tracked, the flow has its pair)
WARMUP_FRAMES = 300
#: a video is split only into parts of at least this many frames
MIN_PART_FRAMES = 1200


def default_workers() -> int:
    """Worker processes for feature extraction: the usable cores, at most 4."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return max(1, min(n, 4))


def split_parts(n_frames: int, workers: int,
                warmup: int | None = None) -> list[tuple[int, int]]:
    """Contiguous [start, stop) parts for ``workers`` processes (one part if too short).

    Every part after the first also runs ``warmup`` frames before its start, so the parts
    are cut for equal work, not equal length: the first is ``warmup`` frames longer than
    the others (2400 frames in 2 parts: 1350 + 1050, each worker running 1350 frames; equal
    halves would leave the first worker idle for 300 of them)."""
    warmup = WARMUP_FRAMES if warmup is None else int(warmup)
    k = max(1, min(int(workers), n_frames // MIN_PART_FRAMES))
    if k == 1:
        return [(0, n_frames)]
    each = (n_frames + (k - 1) * warmup) / k  # the frames every worker runs
    cuts = [0] + [round(each + j * (each - warmup)) for j in range(k - 1)] + [n_frames]
    return [(int(a), int(b)) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]


@dataclass(frozen=True)
class ColourStart:
    """What a colour map worker needs from the video's first frames: the mm scale and the
    reference frame of the hand tracking (its index and marker 1)."""

    px_per_mm: float
    ref_index: int
    ref_center: tuple[float, float]


@dataclass(frozen=True)
class VideoGrid:
    """A plain video's frame times: frame ``i`` is presented at ``t0_s + i / fps`` (a
    constant rate); ``n_frames`` is the count its container states."""

    fps: float
    t0_s: float
    n_frames: int


@dataclass(frozen=True)
class PartJob:
    """Frames ``[start, stop)`` of an episode or a plain video: what a worker needs to
    extract them.

    ``episode`` is the episode file's path as the worker sees it, or the video's when
    ``video`` (its frame grid) is given; ``colour_start`` and ``table`` are the state the
    video's first frames fixed (None for the first part, which finds them itself, as the
    sequential pass does). ``to_end``: the part reads to the video's end (the last part of a
    plain video, whose container's frame count may be an estimate)."""

    episode: str
    params_json: str
    start: int
    stop: int
    part: int
    colour_start: ColourStart | None = None
    table: dict[str, np.ndarray] | None = None
    warmup: int = WARMUP_FRAMES
    video: VideoGrid | None = None
    to_end: bool = False

    @property
    def n_rows(self) -> int:
        """The rows the part is planned to give (for ``to_end``: as the container says)."""
        return self.stop - self.start

    def rows_ok(self, n: int) -> bool:
        """Whether ``n`` rows are the whole part."""
        return n == self.n_rows or (self.to_end and n > 0)

    def source(self) -> Any:
        """The episode or the video the part reads (opened here, in the worker)."""
        if self.video is not None:
            return VideoFrames(self.episode, self.video)
        from dataset.episode import Episode

        return Episode.open(self.episode)


#: what a video's frame times may be off the constant-rate grid (a quarter of a frame)
GRID_TOLERANCE = 0.25


class VideoFrames:
    """A plain video as the parts read it (``path``, ``len()``, ``iter_frames``, like an
    ``Episode``): frame ``i`` is the ``i``-th frame decoded from its start. Without ``grid``
    the video is probed (``info``: its ``dataset.video.VideoInfo``; a one-line error for
    anything that is not a readable video)."""

    def __init__(self, path: str | os.PathLike[str], grid: VideoGrid | None = None):
        self.path = Path(path)
        self.video_path = self.path
        self.info: Any = None
        self.grid = grid if grid is not None else self._grid()

    def _grid(self) -> VideoGrid:
        import cv2

        from dataset.video import open_video, probe_video

        info = self.info = probe_video(self.path)
        cap = open_video(self.path)
        try:
            ok, _ = cap.read()
            t0 = cap.get(cv2.CAP_PROP_POS_MSEC) * 1e-3 if ok else 0.0
        finally:
            cap.release()
        return VideoGrid(float(info.fps), float(t0), int(info.n_frames))

    def __len__(self) -> int:
        return self.grid.n_frames

    def _index(self, t_s: float) -> int:
        g = self.grid
        i = int(round((t_s - g.t0_s) * g.fps))
        if abs(t_s - g.t0_s - i / g.fps) > GRID_TOLERANCE / g.fps:
            raise FormatError(
                f"{self.path}: a frame at {t_s:.4f} s is off the video's {g.fps:.3f} fps grid "
                "(a variable frame rate); extract it in one process with --workers 1"
            )
        return i

    def iter_frames(self, start: int = 0, stop: int | None = None) -> Iterator[tuple]:
        """``(index, frame_bgr)`` for ``start <= index < stop`` (``stop`` None: to the
        video's end). A part after the first seeks a little before ``start`` and walks
        forward; every frame's time must fall on the grid, one frame after the other."""
        import cv2

        from dataset.video import open_video

        cap = open_video(self.path)
        try:
            seek = start > 0
            if seek:  # seeks can land early, or late: then read from the beginning
                cap.set(cv2.CAP_PROP_POS_FRAMES, max(0, start - 3))
            last = None
            while stop is None or last is None or last + 1 < stop:
                ok, frame = cap.read()
                if not ok:
                    if stop is None and last is not None and last >= start:
                        return
                    raise FormatError(f"{self.path}: the video ended before frame "
                                      f"{start if stop is None else stop - 1}")
                i = self._index(cap.get(cv2.CAP_PROP_POS_MSEC) * 1e-3)
                if seek:
                    seek = False
                    if i > start:
                        cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                        continue
                elif i != (0 if last is None else last + 1):
                    raise FormatError(
                        f"{self.path}: frame {i} follows frame {last} (frames missing or "
                        "repeated); extract it in one process with --workers 1"
                    )
                last = i
                if i >= start:
                    yield i, frame
        finally:
            cap.release()


def _starts(
    episode: Any, params: FeatureParams, stop: int
) -> tuple[ColourStart | None, dict | None]:
    """What a sequential pass fixes in the video's first frames, found in one pass over
    frames ``[0, stop)``: the colour map's scale and reference (None: no marker seen in time,
    or the colour map is off) and the skin model's veto table as first learned (None: not
    learned in time, or the table is off)."""
    from estimators.colourmap import ColourMapExtractor
    from estimators.preprocess import Preprocessor

    p = params.preprocess
    want_colour = params.colour.enabled
    want_table = p.adaptive_skin and p.hand_check
    colour: ColourStart | None = None
    table: dict | None = None
    if not (want_colour or want_table):
        return None, None
    pre = Preprocessor(p)
    ex = ColourMapExtractor(params.colour)
    for i, frame in episode.iter_frames(0, stop):
        g = pre.process(frame)
        if want_colour and colour is None and np.all(np.isfinite(g.m1_px)):
            ex.scale_for(g.marker_radius_px)
            if ex.px_per_mm is not None:
                colour = ColourStart(ex.px_per_mm, int(i), (float(g.m1_px[0]), float(g.m1_px[1])))
        if want_table and table is None:
            table = pre.table_state()
        if (colour is not None or not want_colour) and (table is not None or not want_table):
            break
    return colour, table


def plan_parts(episode: Any, params: FeatureParams, workers: int,
               path: str | None = None) -> list[PartJob] | None:
    """The jobs that extract ``episode`` in (at most) ``workers`` parts, or None when the
    colour map's scale and reference cannot be fixed before the second part starts (then the
    video is extracted as one part). ``path``: the episode's path as the workers see it
    (default: as this process does)."""
    parts = split_parts(len(episode), workers)
    pj = json.dumps(params.to_dict(), sort_keys=True)
    where = str(episode.path) if path is None else path
    grid = episode.grid if isinstance(episode, VideoFrames) else None
    if len(parts) == 1:
        return [PartJob(where, pj, 0, parts[0][1], 0, warmup=WARMUP_FRAMES, video=grid,
                        to_end=grid is not None)]
    colour, table = _starts(episode, params, parts[1][0])
    if params.colour.enabled and colour is None:
        return None
    return [PartJob(where, pj, a, b, k, colour if k else None, table if k else None,
                    WARMUP_FRAMES, grid, grid is not None and k == len(parts) - 1)
            for k, (a, b) in enumerate(parts)]


def part_rows(job: PartJob, episode: Any | None = None) -> Iterator[tuple]:
    """The feature rows of ``job``'s frames, in order (the code every engine runs)."""
    params = FeatureParams.from_dict(json.loads(job.params_json))
    ep = job.source() if episode is None else episode
    fz = FrameFeaturizer(params)
    if job.table is not None:
        fz.pre.set_table_state(dict(job.table))
    if job.colour_start is not None and fz.cmap is not None:
        cs = job.colour_start
        fz.cmap.fix_scale(cs.px_per_mm)
        if params.colour.stabilise:
            for _, ref_frame in ep.iter_frames(cs.ref_index, cs.ref_index + 1):
                fz.cmap.set_reference(ref_frame, np.array(cs.ref_center))
            if fz.cmap.reference_center is None:  # else its rows would not match
                raise FormatError(f"cannot decode the reference frame {cs.ref_index}")
    first = max(0, job.start - job.warmup)
    for i, frame in ep.iter_frames(first, None if job.to_end else job.stop):
        row = fz.push(frame)
        if i >= job.start:
            yield row


def run_part(job: PartJob) -> RawFeatures:
    """A job's rows in memory (a cluster task's result)."""
    import cv2

    cv2.setNumThreads(1)  # one task per core; OpenCV's own threads only cost here
    params = FeatureParams.from_dict(json.loads(job.params_json))
    sink = _Sink(params.temporal.n_fine, None, params.n_colour)
    for row in part_rows(job):
        sink.add(row)
    res = sink.result()
    if not job.rows_ok(len(res)):
        raise FormatError(f"{job.episode}: frames {job.start}-{job.stop} gave {len(res)} rows")
    return res


def _extract_part(job: PartJob, out_path: str, messages: Any) -> None:
    """Worker process: ``job``'s rows into the HDF5 file ``out_path``; progress, the end or
    the error go to ``messages``."""
    try:
        import cv2
        import h5py

        cv2.setNumThreads(1)  # one process per core; OpenCV's own threads only cost here
        params = FeatureParams.from_dict(json.loads(job.params_json))
        with h5py.File(out_path, "w-") as fh:
            sink = _Sink(params.temporal.n_fine, fh, params.n_colour)
            for j, row in enumerate(part_rows(job)):
                sink.add(row)
                if j % 32 == 31:
                    messages.put(("progress", job.part, j + 1))
            sink.flush()
            fh.attrs["n_rows"] = sink.n
        messages.put(("done", job.part, sink.n))
    except BaseException as exc:  # reported by the parent, which removes the part files
        messages.put(("error", job.part, f"{type(exc).__name__}: {exc}"))


def job_to_json(job: PartJob, table_path: str | None) -> str:
    """A job as the command-line argument of ``estimators._partworker`` (the veto table goes
    through ``table_path``, an .npz file)."""
    d = asdict(job)
    d["colour_start"] = asdict(job.colour_start) if job.colour_start else None
    d["video"] = asdict(job.video) if job.video else None
    d["table"] = table_path if job.table is not None else None
    return json.dumps(d)


def job_from_json(text: str) -> PartJob:
    d = json.loads(text)
    if d["colour_start"] is not None:
        cs = d["colour_start"]
        d["colour_start"] = ColourStart(cs["px_per_mm"], cs["ref_index"], tuple(cs["ref_center"]))
    if d.get("video") is not None:
        d["video"] = VideoGrid(**d["video"])
    if d["table"] is not None:
        with np.load(d["table"]) as z:
            d["table"] = {k: z[k] for k in z.files}
    return PartJob(**d)


def run_local(
    jobs: list[PartJob],
    h5: Any,
    progress: Callable[[int, int | None], None] | None,
    n_frames: int,
) -> RawFeatures:
    """Extract ``jobs`` in worker processes and append their rows, in order, to ``h5``."""
    import subprocess
    import sys

    import h5py

    from dataset.errors import GripforceError

    base = Path(h5.filename)
    paths = [base.with_name(f"{base.name}.part{j.part}") for j in jobs]
    table_path = base.with_name(f"{base.name}.table.npz")
    for q in (*paths, table_path):
        if q.exists():
            q.unlink()
    table = next((j.table for j in jobs if j.table is not None), None)
    if table is not None:
        np.savez(table_path, **table)
    messages: queue.Queue = queue.Queue()
    procs: list[subprocess.Popen] = []

    def pump(k: int, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        try:
            with proc.stdout:
                for line in proc.stdout:
                    try:
                        messages.put(tuple(json.loads(line)))
                    except ValueError:  # not one of our lines (a library printed something)
                        continue
        finally:  # the parent always hears of the worker's end, whatever happened here
            messages.put(("exit", k, proc.wait()))

    done = [0] * len(jobs)
    finished: set[int] = set()
    span = {j.part: (j.start, j.stop) for j in jobs}
    try:
        for job, q in zip(jobs, paths, strict=True):
            arg = {"job": job_to_json(job, str(table_path)), "out": str(q)}
            proc = subprocess.Popen(
                [sys.executable, "-m", "estimators._partworker", json.dumps(arg)],
                stdout=subprocess.PIPE, text=True,
            )
            procs.append(proc)
            threading.Thread(target=pump, args=(job.part, proc), daemon=True).start()
        while len(finished) < len(jobs):
            kind, k, value = messages.get()
            if kind == "error":
                raise GripforceError(f"feature extraction failed in frames {span[k]}: {value}")
            if kind == "exit":
                if k not in finished:
                    raise GripforceError(
                        f"feature worker for frames {span[k]} stopped (exit code {value})"
                    )
                continue
            done[k] = int(value)
            if kind == "done":
                finished.add(k)
            if progress is not None:
                progress(sum(done), n_frames)
        for proc in procs:
            proc.wait()
        params = FeatureParams.from_dict(json.loads(jobs[0].params_json))
        sink = _Sink(params.temporal.n_fine, h5, params.n_colour)
        for job, q in zip(jobs, paths, strict=True):
            with h5py.File(q, "r") as ph:
                if not job.rows_ok(int(ph.attrs.get("n_rows", -1))):
                    raise GripforceError(f"feature part {job.start}-{job.stop} is incomplete")
                append_rows(h5, ph, sink)
        return _read(h5)
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    proc.kill()
        for q in (*paths, table_path):
            if q.exists():
                q.unlink()


_FIELDS = ("spatial_fine", "temporal_fine", "ok_spatial", "ok_temporal", "geometry", "reason",
           "colour_map")


def append_rows(h5: Any, part: Any, sink: _Sink, block: int = 4096) -> None:
    """Append a part's rows to ``h5`` (created by ``sink``), in blocks. ``part`` is a part's
    HDF5 file or its :class:`RawFeatures`."""
    if isinstance(part, RawFeatures):
        part = {k: getattr(part, k) for k in _FIELDS if getattr(part, k) is not None}
    m = int(part["reason"].shape[0])
    for name in list(part.keys()):
        src, dst = part[name], h5[name]
        n0 = dst.shape[0]
        dst.resize(n0 + m, axis=0)
        for i in range(0, m, block):
            dst[n0 + i : n0 + min(m, i + block)] = src[i : i + block]
    sink.n += m


def concat_rows(parts: list[RawFeatures]) -> RawFeatures:
    """The rows of a source's parts, in order, as one :class:`RawFeatures` (the same arrays
    as the parts appended to a cache and read back)."""
    cm = [p.colour_map for p in parts]
    return RawFeatures(
        *(np.concatenate([getattr(p, k) for p in parts]) for k in _FIELDS[:-1]),
        np.concatenate(cm) if all(c is not None for c in cm) else None,
    )
