"""``rig predict``: force from a video with no sensor (the reason the method exists).

The whole video is one block: features are extracted (in contiguous parts by worker
processes or the tasks of a Dask cluster, as ``rig train`` does; see ``estimators.parts``),
stitched in frame order, filtered like in training (the model's filter mode: zero phase
offline by default; a causal model filters causally), and both streams are fused by the
model's Kalman filter (causal) and RTS smoother over the whole sequence.

- :func:`predict_video`: a video file (no cache: a plain video has no episode to keep one
  next to);
- :func:`predict_episode_file`: an episode's video, through the episode's feature cache (the
  one ``rig train`` and ``rig evaluate`` write and read);
- :func:`predict_videos`: many videos; on a cluster every video's parts are tasks, a few
  videos in flight at a time, each video's result handed over as soon as it is complete.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from dataset.errors import UsageError
from estimators.features import FeatureParams, RawFeatures, extract_frames, read_video_frames
from estimators.train import EpisodeData, ForceModel

Progress = Callable[[int, int | None], None]


def predict_features(model: ForceModel, raw: RawFeatures, fps: float,
                     name: str) -> dict[str, np.ndarray]:
    """Per-frame estimates from a video's features: t_s, force (spatial alone, stacked,
    fused, fused_smooth), dforce, ok. The estimates are NaN in a frame where neither stream
    found the hand (no ``ok_spatial``, ``ok_temporal`` or colour-map estimate)."""
    n = len(raw)
    if n == 0:
        raise UsageError(f"video {name!r} has no frames")
    ep = EpisodeData(
        name=Path(name).stem,
        fps=fps,
        raw=raw,
        force_mean_N=np.full(n, np.nan),
        dforce_raw_N=np.full(n, np.nan),
        usable=np.zeros(n, bool),
        train=[],
        test=[(0, n)],
    )
    pred = model.predict_episode(ep, [(0, n)])
    # a frame in which neither stream found the hand has no evidence: no number (the filters
    # would otherwise carry their last state, or their prior, through it)
    evidence = raw.ok_spatial | raw.ok_temporal | np.asarray(pred["spatial_colour_only"], bool)
    for key in FORCE_COLUMNS:
        pred[key] = np.where(evidence, np.asarray(pred[key], float), np.nan)
    return {
        "frame": np.arange(n),
        "t_s": np.arange(n) / fps,
        "spatial_N": pred["spatial_N"],
        "stacked_N": pred["stacked_N"],
        "temporal_dN": pred["temporal_dN"],
        "fused_N": pred["fused_N"],
        "fused_smooth_N": pred["fused_smooth_N"],
        "ok_spatial": raw.ok_spatial,
        "spatial_colour_only": pred["spatial_colour_only"],
        "ok_temporal": raw.ok_temporal,
    }


def n_parts_for(workers: int | None, cluster: Any | None) -> int:
    """Parts per video: ``workers``, else the cluster's threads, else the usable cores (at
    most 4), as for ``rig train``."""
    from estimators.parts import default_workers

    if workers:
        return int(workers)
    return cluster.n_threads() if cluster is not None else default_workers()


def _frames_of(video: Any) -> Any:
    """``estimators.parts.VideoFrames`` of a path (probed), or ``video`` itself."""
    from estimators.parts import VideoFrames

    return video if isinstance(video, VideoFrames) else VideoFrames(video)


def video_features(
    params: FeatureParams,
    video: Any,
    *,
    workers: int | None = 1,
    cluster: Any | None = None,
    progress: Progress | None = None,
) -> tuple[RawFeatures, float]:
    """A video's features (``params``: the model's ``config.features``) and frame rate.
    ``video``: a path or an ``estimators.parts.VideoFrames``. One part (``workers=1``, a video
    shorter than two parts, or one whose colour-map start comes too late): the one-process
    streaming pass; else ``workers`` parts (None: as :func:`n_parts_for`) in local worker
    processes or, with ``cluster``, as its tasks."""
    import tempfile

    import h5py

    from dataset.video import check_complete
    from estimators import parts as P

    n_parts = n_parts_for(workers, cluster)
    if n_parts > 1 or cluster is not None:
        src = _frames_of(video)
        if cluster is not None and src.grid.fps > 0:
            got: list[RawFeatures] = []
            cluster.extract([src], params, n_parts, [progress],
                            on_done=lambda _k, rows: got.append(P.concat_rows(rows)))
            raw = got[0]
            check_complete(src.path, len(raw), src.grid.n_frames)
            return raw, src.grid.fps
        jobs = P.plan_parts(src, params, n_parts) if src.grid.fps > 0 else None
        if jobs is not None and len(jobs) > 1:
            with tempfile.TemporaryDirectory(prefix="gripforce-parts-") as td, \
                    h5py.File(Path(td) / "features.h5", "w", driver="core",
                              backing_store=False) as fh:
                raw = P.run_local(jobs, fh, progress, len(src))
            check_complete(src.path, len(raw), src.grid.n_frames)
            return raw, src.grid.fps
    frames, fps, n_hint = read_video_frames(getattr(video, "path", video))
    raw = extract_frames(frames, params, n_frames=n_hint or None, progress=progress)
    return raw, fps


def predict_video(
    model: ForceModel,
    video: Any,
    *,
    progress: Progress | None = None,
    workers: int | None = 1,
    cluster: Any | None = None,
) -> dict[str, np.ndarray]:
    """Per-frame estimates of a video (see :func:`predict_features`); its features as
    :func:`video_features` extracts them (default: one process)."""
    raw, fps = video_features(model.config.features, video, workers=workers, cluster=cluster,
                              progress=progress)
    return predict_features(model, raw, fps, str(getattr(video, "path", video)))


def predict_episode_file(
    model: ForceModel,
    episode: str | os.PathLike[str],
    *,
    progress: Progress | None = None,
    workers: int | None = None,
    cluster: Any | None = None,
    cache: bool = True,
) -> dict[str, np.ndarray]:
    """Per-frame estimates of an episode's video, its features read from (or written to)
    the episode's feature cache, the one ``rig train`` keeps: the same numbers as
    :func:`predict_video` on the episode's video with the same ``workers`` (the frame rate
    is the video's, as there), without extracting again what training extracted."""
    from dataset.episode import Episode
    from dataset.video import probe_video
    from estimators.features import extract_episode

    ep = Episode.open(episode)
    fps = probe_video(ep.video_path).fps
    raw = extract_episode(ep, model.config.features, cache=cache, progress=progress,
                          workers=workers, cluster=cluster)
    return predict_features(model, raw, fps, str(ep.video_path))


def predict_videos(
    model: ForceModel,
    videos: list[Any],
    on_result: Callable[[int, dict[str, np.ndarray]], None],
    *,
    progress: list[Progress | None] | None = None,
    workers: int | None = None,
    cluster: Any | None = None,
) -> None:
    """:func:`predict_video` for every video of ``videos`` (paths or
    ``estimators.parts.VideoFrames``): ``on_result(k, result)`` as soon as video ``k`` is
    done. Locally one video after the other, each in ``workers`` parts; on a cluster every
    video's parts as tasks, a few videos in flight at a time."""
    from dataset.video import check_complete
    from estimators import parts as P

    cbs = progress if progress is not None else [None] * len(videos)
    if cluster is None:
        for k, v in enumerate(videos):
            on_result(k, predict_video(model, v, progress=cbs[k], workers=workers))
        return
    srcs = [_frames_of(v) for v in videos]

    def done(k: int, rows: list[RawFeatures]) -> None:
        raw = P.concat_rows(rows)
        check_complete(srcs[k].path, len(raw), srcs[k].grid.n_frames)
        on_result(k, predict_features(model, raw, srcs[k].grid.fps, str(srcs[k].path)))

    cluster.extract(srcs, model.config.features, n_parts_for(workers, cluster), list(cbs),
                    on_done=done)


#: The estimate columns; empty in a frame where no stream found the hand.
FORCE_COLUMNS = ("spatial_N", "stacked_N", "temporal_dN", "fused_N", "fused_smooth_N")


def summary_counts(result: dict[str, np.ndarray]) -> dict[str, int]:
    """What a result holds (the CSV's rows): frames, frames with a spatial estimate, of them
    from the colour map alone, frames with a fused estimate, frames with no estimate at all."""
    finite = {k: np.isfinite(np.asarray(result[k], float)) for k in FORCE_COLUMNS}
    spatial = finite["spatial_N"]
    return {
        "frames": int(result["frame"].size),
        "spatial": int(spatial.sum()),
        "colour_only": int((spatial & np.asarray(result["spatial_colour_only"], bool)).sum()),
        "fused": int(finite["fused_N"].sum()),
        "empty": int((~np.logical_or.reduce(list(finite.values()))).sum()),
    }


def training_videos(model: ForceModel) -> list[tuple[int, int, float]]:
    """(width, height, fps) of the model's training videos, as far as its manifest says."""
    out = []
    for e in (model.info.get("training") or {}).get("episodes", []):
        if isinstance(e, dict) and e.get("width") and e.get("fps"):
            key = (int(e["width"]), int(e["height"]), float(e["fps"]))
            if key not in out:
                out.append(key)
    return out


def video_mismatch(model: ForceModel, width: int, height: int, fps: float) -> str | None:
    """Why a video of this size and rate is not what the model was trained on (None: it is,
    or the manifest does not say). The features are pixel statistics and frame differences,
    so another size or rate gives numbers the model has never seen."""
    known = training_videos(model)
    if not known:
        return None
    for w, h, f in known:
        if (w, h) == (width, height) and abs(f - fps) <= 0.01 * f:
            return None
    trained = ", ".join(f"{w}x{h} at {f:.3f} fps" for w, h, f in known)
    return f"the video is {width}x{height} at {fps:.3f} fps; the model was trained on {trained}"


def write_forces_csv(result: dict[str, np.ndarray], path: str | os.PathLike[str]) -> Path:
    """CSV with one row per frame (NaN written as empty cells); refuses to overwrite. The
    file is written under a temporary name and linked to its name when complete, so an
    interrupted run never leaves a CSV that looks whole."""
    p = Path(path)
    if p.exists():
        raise UsageError(f"{str(p)!r} exists; choose another -o or remove it")
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    try:
        _write_rows(result, tmp)
        try:
            os.link(tmp, p)  # fails if p appeared meanwhile: never overwrites
        except FileExistsError:
            raise UsageError(f"{str(p)!r} exists; choose another -o or remove it") from None
        except OSError:  # a file system without hard links
            if p.exists():
                raise UsageError(f"{str(p)!r} exists; choose another -o or remove it") from None
            os.replace(tmp, p)
    finally:
        if tmp.exists():
            tmp.unlink()
    return p


def _write_rows(result: dict[str, np.ndarray], p: Path) -> None:
    cols = list(result)
    with open(p, "x", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for i in range(result["frame"].size):
            row = []
            for c in cols:
                v = result[c][i]
                if isinstance(v, (bool, np.bool_, int, np.integer)):
                    row.append(int(v))
                else:
                    row.append("" if not np.isfinite(v) else f"{float(v):.6g}")
            w.writerow(row)
