"""Streaming per-frame feature extraction and its per-episode cache.

``FrameFeaturizer.push(frame)`` turns one frame into *fine* per-frame statistics (exact HSV
value counts of the fingertip skin, a fine 2-D flow histogram; see spatial.py and temporal.py)
plus the frame's geometry. Nothing that depends on the training data (histogram limits) is
applied here, so the cache is valid for every split; limits are learned later from the
training rows only and applied by ``spatial_features`` / ``temporal_features``.

``extract_episode(episode, params)`` streams the episode's video (decoded in a thread, bounded
queue) through the featurizer and writes rows to the cache in blocks: memory stays constant
whatever the video length (the frames are never held; only the fine rows, ~15 kB per frame,
sit in the cache file until they are read back).

``extract_episode(..., workers=N)`` cuts a long video into N contiguous parts extracted by
N local processes, or by the tasks of a Dask cluster (``cluster=``); see ``estimators.parts``
and ``estimators.cluster``.

Cache: one HDF5 file *next to the episode*, ``<episode stem>.features-<key>.h5``, schema
``gripforce.features`` v1, where ``key`` is a hash of the feature parameters and the feature
code version. It is reused only if its parameters, the episode's ``video_sha256`` and frame
count match and it was completed (``complete`` attribute, set last; files are written under a
temporary name and renamed, so a crash never leaves a half cache that looks complete).
"""

from __future__ import annotations

import hashlib
import json
import os
import queue
import threading
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dataset.errors import FormatError
from estimators.colourmap import ColourMapExtractor, ColourMapParams
from estimators.preprocess import HAND_IMPLAUSIBLE, FrameGeometry, Preprocessor, PreprocessParams
from estimators.resample import Pyramid, norm_box, pyramid_for
from estimators.spatial import N_FINE_TOTAL, SpatialParams, roi_ranges, spatial_fine
from estimators.temporal import TemporalFineExtractor, TemporalParams

FEATURE_CODE_VERSION = 7  # 7: the hand tracking keeps the better of two ECC starts
# 6: the work image is shrunk in halvings (preprocess.shrink)
CACHE_SCHEMA = "gripforce.features"
CACHE_SCHEMA_VERSION = 1
_BLOCK = 256

#: failure codes per frame (``reason`` column)
REASONS = {
    0: "ok",
    1: "marker not found",
    2: "no hand skin near the marker",
    3: "markers 1 and 2 too close",
    4: HAND_IMPLAUSIBLE,
    9: "other",
}


def reason_code(text: str) -> int:
    """The ``reason`` column's code of a failure text (9: other)."""
    for k, v in REASONS.items():
        if v == text:
            return k
    return 9


@dataclass(frozen=True, kw_only=True)
class FeatureParams:
    """All parameters that change the cached per-frame statistics."""

    preprocess: PreprocessParams = field(default_factory=PreprocessParams)
    spatial: SpatialParams = field(default_factory=SpatialParams)
    temporal: TemporalParams = field(default_factory=TemporalParams)
    colour: ColourMapParams = field(default_factory=ColourMapParams)

    def to_dict(self) -> dict[str, Any]:
        return {
            "code_version": FEATURE_CODE_VERSION,
            "preprocess": self.preprocess.to_dict(),
            "spatial": self.spatial.to_dict(),
            "temporal": self.temporal.to_dict(),
            "colour": self.colour.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FeatureParams:
        def conv(klass: type, sub: dict[str, Any]) -> Any:
            fields = klass.__dataclass_fields__
            kw = {
                k: (tuple(v) if isinstance(v, list) else v) for k, v in sub.items() if k in fields
            }
            return klass(**kw)

        return cls(
            preprocess=conv(PreprocessParams, d["preprocess"]),
            spatial=conv(SpatialParams, d["spatial"]),
            temporal=conv(TemporalParams, d["temporal"]),
            colour=conv(ColourMapParams, d["colour"]),
        )

    @property
    def n_colour(self) -> int:
        """Width of the cached colour map rows (0: the colour map is off)."""
        return self.colour.n_raw if self.colour.enabled else 0

    def key(self) -> str:
        """16 hex digits identifying these parameters (and the feature code version)."""
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


@dataclass(frozen=True)
class RawFeatures:
    """Per-frame fine statistics of one video (F frames).

    ``spatial_fine`` (F, 692) H/S/V value counts; ``temporal_fine`` (F, n_fine) fine flow
    histograms; ``ok_spatial`` / ``ok_temporal`` (F,) bool (False: failed, the rows are zero);
    ``geometry`` (F, 6) float: m1 x, m1 y, m2 x, m2 y (px), scale (px), angle (rad), NaN
    where preprocessing failed; ``reason`` (F,) uint8 failure code (see ``REASONS``);
    ``colour_map`` (F, n_raw) float32 cell means (NaN rows: no marker, before the hand-tracking
    reference, or the hand not tracked), or None when the
    colour map is off (see colourmap.py).
    """

    spatial_fine: np.ndarray
    temporal_fine: np.ndarray
    ok_spatial: np.ndarray
    ok_temporal: np.ndarray
    geometry: np.ndarray
    reason: np.ndarray
    colour_map: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.ok_spatial.shape[0])


class FrameFeaturizer:
    """One frame in, one row of fine statistics out (stateful: flow needs the previous frame).

    ``threads=2`` runs the temporal stream (the optical flow) in a second thread while this
    one computes the spatial stream and the colour map: the same row, sooner (OpenCV and
    numpy release the GIL). For a single stream of frames that must keep up (``rig live``);
    where several processes share the cores already (training's workers) it only costs.
    """

    def __init__(self, params: FeatureParams, *, threads: int = 1) -> None:
        self.params = params
        self.pre = Preprocessor(params.preprocess)
        self.tex = TemporalFineExtractor(params.temporal)
        self.n_fine_t = params.temporal.n_fine
        self.cmap = ColourMapExtractor(params.colour) if params.colour.enabled else None
        self._pool = None
        if threads > 1:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(1, thread_name_prefix="gripforce-flow")

    def close(self) -> None:
        """Stop the second thread (``threads=2``); the featurizer is not used after."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def _pyramid(self, frame_bgr: np.ndarray, g: FrameGeometry) -> Pyramid | None:
        """One shared pyramid over every region this frame is resampled from."""
        tp = self.params.temporal
        boxes = []
        if g.ok:
            boxes.append(norm_box(g, tp.u_range, tp.v_range))
            prev = self.tex.prev_geometry
            if prev is not None:
                boxes.append(norm_box(prev, tp.u_range, tp.v_range))
            sp = self.params.spatial
            boxes.append(norm_box(g, *roi_ranges(sp)))
        if self.cmap is not None and np.all(np.isfinite(g.m1_px)):
            boxes.append(self.cmap.box_px(g.m1_px, g.marker_radius_px))
        return pyramid_for(frame_bgr, boxes, pad_px=32.0) if boxes else None

    def push(
        self, frame_bgr: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, bool, bool, np.ndarray, int, np.ndarray | None]:
        g = self.pre.process(frame_bgr)
        pyr = self._pyramid(frame_bgr, g)
        flow = None
        if self._pool is not None:
            flow = self._pool.submit(self.tex.push, frame_bgr, g, pyr)
        geom = np.full(6, np.nan)
        sp = np.zeros(N_FINE_TOTAL, np.int64)
        ok_s = False
        if g.ok:
            geom[:] = (*g.m1_px, *g.m2_px, g.scale_px, g.angle_rad)
            sp = spatial_fine(frame_bgr, g, self.params.spatial, pyr)
            ok_s = bool(sp[:180].sum() > 0)
        cm = None
        if self.cmap is not None:
            cm = self.cmap.push(frame_bgr, g.m1_px, g.marker_radius_px, pyr)
            if cm is None:
                cm = np.full(self.params.colour.n_raw, np.nan, np.float32)
        tf = flow.result() if flow is not None else self.tex.push(frame_bgr, g, pyr)
        ok_t = tf is not None and bool(tf.sum() > 0)
        if tf is None:
            tf = np.zeros(self.n_fine_t, np.int64)
        return sp, tf, ok_s, ok_t, geom, (0 if g.ok else reason_code(g.reason)), cm


def threaded(frames: Iterable[np.ndarray], maxsize: int = 8) -> Iterator[np.ndarray]:
    """Decode ahead in a thread (OpenCV releases the GIL while decoding); bounded queue."""
    q: queue.Queue = queue.Queue(maxsize=maxsize)
    stop = threading.Event()
    done = object()

    def work() -> None:
        try:
            for f in frames:
                while not stop.is_set():
                    try:
                        q.put(f, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(done)
        except BaseException as exc:  # re-raised in the consumer
            q.put(exc)

    t = threading.Thread(target=work, daemon=True, name="gripforce-decode")
    t.start()
    try:
        while True:
            item = q.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        while t.is_alive():
            try:
                q.get_nowait()
            except queue.Empty:
                t.join(timeout=0.05)


class _Sink:
    """Collect rows in blocks, in memory or into an HDF5 file (constant memory)."""

    def __init__(self, n_fine_t: int, h5: Any | None, n_colour: int = 0) -> None:
        self.h5 = h5
        self.n_fine_t = n_fine_t
        self.n_colour = n_colour
        self.rows: list[tuple] = []
        self.parts: dict[str, list[np.ndarray]] = {
            k: [] for k in ("sf", "tf", "oks", "okt", "geom", "reason", "cm")
        }
        self.n = 0
        if h5 is not None:
            opts = {"chunks": True, "compression": "gzip", "compression_opts": 1}
            h5.create_dataset(
                "spatial_fine", (0, N_FINE_TOTAL), np.uint32, maxshape=(None, N_FINE_TOTAL), **opts
            )
            h5.create_dataset(
                "temporal_fine", (0, n_fine_t), np.uint32, maxshape=(None, n_fine_t), **opts
            )
            h5.create_dataset("ok_spatial", (0,), bool, maxshape=(None,), chunks=True)
            h5.create_dataset("ok_temporal", (0,), bool, maxshape=(None,), chunks=True)
            h5.create_dataset("geometry", (0, 6), np.float64, maxshape=(None, 6), chunks=True)
            h5.create_dataset("reason", (0,), np.uint8, maxshape=(None,), chunks=True)
            if n_colour:
                h5.create_dataset(
                    "colour_map", (0, n_colour), np.float32, maxshape=(None, n_colour), **opts
                )

    def add(self, row: tuple) -> None:
        self.rows.append(row)
        if len(self.rows) >= _BLOCK:
            self.flush()

    def flush(self) -> None:
        if not self.rows:
            return
        sf = np.array([r[0] for r in self.rows], np.uint32)
        tf = np.array([r[1] for r in self.rows], np.uint32)
        oks = np.array([r[2] for r in self.rows], bool)
        okt = np.array([r[3] for r in self.rows], bool)
        geom = np.array([r[4] for r in self.rows], np.float64)
        reason = np.array([r[5] for r in self.rows], np.uint8)
        cm = (
            np.array([r[6] for r in self.rows], np.float32)
            if self.n_colour
            else np.zeros((len(self.rows), 0), np.float32)
        )
        k = len(self.rows)
        if self.h5 is None:
            for name, arr in zip(self.parts, (sf, tf, oks, okt, geom, reason, cm), strict=True):
                self.parts[name].append(arr)
        else:
            named = [
                ("spatial_fine", sf),
                ("temporal_fine", tf),
                ("ok_spatial", oks),
                ("ok_temporal", okt),
                ("geometry", geom),
                ("reason", reason),
            ]
            if self.n_colour:
                named.append(("colour_map", cm))
            for name, arr in named:
                ds = self.h5[name]
                ds.resize(self.n + k, axis=0)
                ds[self.n : self.n + k] = arr
        self.n += k
        self.rows = []

    def result(self) -> RawFeatures:
        self.flush()
        if self.h5 is not None:
            return _read(self.h5)
        cat = {k: (np.concatenate(v) if v else None) for k, v in self.parts.items()}
        if cat["sf"] is None:
            return RawFeatures(
                np.zeros((0, N_FINE_TOTAL), np.uint32),
                np.zeros((0, self.n_fine_t), np.uint32),
                np.zeros(0, bool),
                np.zeros(0, bool),
                np.zeros((0, 6)),
                np.zeros(0, np.uint8),
                np.zeros((0, self.n_colour), np.float32) if self.n_colour else None,
            )
        return RawFeatures(
            cat["sf"], cat["tf"], cat["oks"], cat["okt"], cat["geom"], cat["reason"],
            cat["cm"] if self.n_colour else None,
        )


def _read(h5: Any) -> RawFeatures:
    return RawFeatures(
        np.asarray(h5["spatial_fine"][()]),
        np.asarray(h5["temporal_fine"][()]),
        np.asarray(h5["ok_spatial"][()]),
        np.asarray(h5["ok_temporal"][()]),
        np.asarray(h5["geometry"][()]),
        np.asarray(h5["reason"][()]),
        np.asarray(h5["colour_map"][()]) if "colour_map" in h5 else None,
    )


def extract_frames(
    frames: Iterable[np.ndarray],
    params: FeatureParams,
    *,
    n_frames: int | None = None,
    progress: Callable[[int, int | None], None] | None = None,
    h5: Any | None = None,
    decode_thread: bool = True,
) -> RawFeatures:
    """Fine statistics of every frame of ``frames`` (BGR uint8), in order.

    With ``h5`` (an open, writable h5py group) rows go there in blocks and are read back at
    the end; otherwise they are kept in memory (small clips, tests).
    """
    fz = FrameFeaturizer(params)
    sink = _Sink(params.temporal.n_fine, h5, params.n_colour)
    it = threaded(frames) if decode_thread else iter(frames)
    for i, frame in enumerate(it):
        sink.add(fz.push(frame))
        if progress is not None and (i % 16 == 0):
            progress(i + 1, n_frames)
    res = sink.result()
    if progress is not None:
        progress(len(res), n_frames)
    return res


def cache_path(episode_path: str | os.PathLike[str], params: FeatureParams) -> Path:
    """Where the feature cache of an episode lives: next to it, keyed by the parameters."""
    p = Path(episode_path)
    return p.with_name(f"{p.stem}.features-{params.key()}.h5")


def _cache_ok(path: Path, params: FeatureParams, video_sha256: str, n_frames: int) -> bool:
    import h5py

    if not path.is_file():
        return False
    try:
        with h5py.File(path, "r") as fh:
            a = fh.attrs
            return (
                a.get("schema") == CACHE_SCHEMA
                and int(a.get("schema_version", -1)) == CACHE_SCHEMA_VERSION
                and bool(a.get("complete", False))
                and a.get("key") == params.key()
                and a.get("video_sha256") == video_sha256
                and int(a.get("n_frames", -1)) == n_frames
            )
    except OSError:
        return False


def extract_episode(
    episode: Any,
    params: FeatureParams,
    *,
    cache: bool = True,
    progress: Callable[[int, int | None], None] | None = None,
    workers: int | None = None,
    cluster: Any | None = None,
) -> RawFeatures:
    """Fine statistics of every frame of a ``dataset.episode.Episode``, cached next to it.

    ``workers`` (default: ``estimators.parts.default_workers()``, or the cluster's threads)
    > 1 splits a long video into contiguous parts (with the cache only), extracted by that
    many local processes or, with ``cluster`` (an ``estimators.cluster.Cluster``), as tasks
    of a Dask cluster; see ``estimators.parts``.
    """
    return extract_episodes([episode], params, cache=cache,
                            progress=(lambda _name, _n: progress) if progress else None,
                            workers=workers, cluster=cluster)[0]


def extract_episodes(
    episodes: list[Any],
    params: FeatureParams,
    *,
    cache: bool = True,
    progress: Callable[[str, int], Callable[[int, int | None], None] | None] | None = None,
    workers: int | None = None,
    cluster: Any | None = None,
) -> list[RawFeatures]:
    """``extract_episode`` for several episodes; ``progress(name, n_frames)`` gives each its
    progress callback. On a cluster every episode's parts are submitted at once."""
    import h5py

    from estimators import parts as P

    out: list[RawFeatures | None] = [None] * len(episodes)
    todo: list[int] = []
    cbs = [progress(Path(ep.path).name, len(ep)) if progress else None for ep in episodes]
    for k, ep in enumerate(episodes):
        path = cache_path(ep.path, params)
        if cache and _cache_ok(path, params, ep.video_sha256, len(ep)):
            with h5py.File(path, "r") as fh:
                out[k] = _read(fh)
            if cbs[k] is not None:
                cbs[k](len(ep), len(ep))
        elif not cache:
            frames = (f for _, f in ep.iter_frames())
            out[k] = extract_frames(frames, params, n_frames=len(ep), progress=cbs[k])
        else:
            todo.append(k)
    if cluster is not None and todo:
        n_parts = workers if workers is not None else cluster.n_threads()
        results = cluster.extract([episodes[k] for k in todo], params, n_parts,
                                  [cbs[k] for k in todo])
        for k, rows_of in zip(todo, results, strict=True):
            out[k] = _write_cache(episodes[k], params, lambda fh, rows=rows_of:
                                  _append_parts(fh, params, rows))
    else:
        for k in todo:
            ep, cb = episodes[k], cbs[k]
            n_parts = P.default_workers() if workers is None else workers

            def fill(fh: Any, ep: Any = ep, cb: Any = cb, n_parts: int = n_parts) -> RawFeatures:
                jobs = P.plan_parts(ep, params, n_parts) if n_parts > 1 else None
                if jobs is not None and len(jobs) > 1:
                    fh.attrs["workers"] = len(jobs)
                    return P.run_local(jobs, fh, cb, len(ep))
                fh.attrs["workers"] = 1
                frames = (f for _, f in ep.iter_frames())
                return extract_frames(frames, params, n_frames=len(ep), progress=cb, h5=fh)

            out[k] = _write_cache(ep, params, fill)
    for ep, res in zip(episodes, out, strict=True):
        if res is None or len(res) != len(ep):
            got = "no" if res is None else len(res)
            raise FormatError(f"{ep.path}: video gave {got} frames, episode has {len(ep)}")
    return out  # type: ignore[return-value]


def _append_parts(fh: Any, params: FeatureParams, rows: list[RawFeatures]) -> RawFeatures:
    """A cluster's part results, in order, into the cache file being written."""
    from estimators.parts import append_rows

    fh.attrs["workers"] = len(rows)
    sink = _Sink(params.temporal.n_fine, fh, params.n_colour)
    for part in rows:
        append_rows(fh, part, sink)
    return _read(fh)


def _write_cache(episode: Any, params: FeatureParams,
                 fill: Callable[[Any], RawFeatures]) -> RawFeatures:
    """Write an episode's cache: ``fill(fh)`` writes the rows; the file is written under a
    temporary name, marked complete last and renamed, so a crash never leaves a half cache
    that looks complete."""
    import h5py

    path = cache_path(episode.path, params)
    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    if tmp.exists():
        tmp.unlink()
    try:
        with h5py.File(tmp, "w-") as fh:
            fh.attrs["schema"] = CACHE_SCHEMA
            fh.attrs["schema_version"] = CACHE_SCHEMA_VERSION
            fh.attrs["key"] = params.key()
            fh.attrs["params_json"] = json.dumps(params.to_dict(), sort_keys=True)
            fh.attrs["video_sha256"] = episode.video_sha256
            fh.attrs["episode_content_sha256"] = episode.content_sha256
            fh.attrs["complete"] = False
            res = fill(fh)
            fh.attrs["n_frames"] = len(res)
            fh.attrs["complete"] = True
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return res


def read_video_frames(path: str | os.PathLike[str]) -> tuple[Iterator[np.ndarray], float, int]:
    """Frames of a video file in order, its frame rate and (approximate) frame count; the
    iterator raises FormatError at its end when the file ended far short of that count."""
    import cv2

    from dataset.video import check_complete, open_video

    cap = open_video(path)
    fps = float(cap.get(cv2.CAP_PROP_FPS)) or 60000 / 1001
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))

    def gen() -> Iterator[np.ndarray]:
        done = 0
        try:
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                done += 1
                yield frame
        finally:
            cap.release()
        check_complete(path, done, n)

    return gen(), fps, n
