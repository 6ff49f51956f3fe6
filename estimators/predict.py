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
    fused_smooth), dforce, ok."""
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
