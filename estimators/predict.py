"""``rig predict``: force from a video with no sensor (the reason the method exists).

The whole video is one block: features are extracted streaming, filtered like in training
(the model's filter mode: zero phase offline by default; a causal model filters causally),
and both streams are fused by the model's Kalman filter (causal) and RTS smoother.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from dataset.errors import UsageError
from estimators.features import extract_frames, read_video_frames
from estimators.train import EpisodeData, ForceModel


def predict_video(
    model: ForceModel,
    video: str | os.PathLike[str],
    *,
    progress: Callable[[int, int | None], None] | None = None,
) -> dict[str, np.ndarray]:
    """Per-frame estimates of a video: t_s, force (spatial alone, stacked, fused,
    fused_smooth), dforce, ok. The estimates are NaN in a frame where neither stream found
    the hand (no ``ok_spatial``, ``ok_temporal`` or colour-map estimate)."""
    frames, fps, n_hint = read_video_frames(video)
    raw = extract_frames(frames, model.config.features, n_frames=n_hint or None, progress=progress)
    n = len(raw)
    if n == 0:
        raise UsageError(f"video {str(video)!r} has no frames")
    ep = EpisodeData(
        name=Path(video).stem,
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
    """CSV with one row per frame (NaN written as empty cells); refuses to overwrite."""
    p = Path(path)
    if p.exists():
        raise UsageError(f"{str(p)!r} exists; choose another -o or remove it")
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
    return p
