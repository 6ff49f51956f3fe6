"""Training: learned limits, filtered features and labels, stream models, Kalman covariances.

The learning code works on in-memory ``EpisodeData`` (fine per-frame statistics + labels +
frame ranges), so the split discipline can be tested without any file:

- histogram limits are learned from training rows only (``learn_limits``);
- features and labels are low-pass filtered per contiguous run *inside* a range (a run ends at
  a failed frame or the range's end), so no filter carries a sample across a range boundary;
- model selection is time-blocked cross-validation inside the training rows only
  (estimators.models); the Kalman filter's Q and R are learned by EM on the *out-of-fold*
  training predictions;
- test rows are never read by ``fit_force_model``: poisoning them leaves the fitted model
  bit-identical (tests/test_est_split_discipline.py).

Labels: spatial = the mean of the left and right force (``force_mean_N``); temporal =
``f[k] - f[k-1]`` of the mean (N per frame), filtered like the features. Frames flagged only
"below break force" (the FSR cannot resolve below ~0.2 N; the calibration reports 0 N) are
kept with their label: rest is part of the signal. Frames with any other invalid reason are
not used for training or scoring (but still pass through the Kalman filter as predictions).

The pieces live in their own modules, re-exported here: the configuration
(estimators.config), the training rows (estimators.rows), the model and its files
(estimators.model) and the fitting stages (estimators.fit). This module reads episodes and
splits from files (``episode_data``, ``load_split_episodes``) and runs ``rig train``
(``train_from_split``).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from dataset.errors import FormatError
from estimators.config import KALMAN_INPUTS, PRESETS, TrainConfig, paper_preset
from estimators.features import FeatureParams, RawFeatures
from estimators.fit import HOLD_S, kalman_choice, sustained_force_N
from estimators.model import (
    DAMAGED_MODEL_HINT,
    MODEL_SCHEMA,
    MODEL_SCHEMA_VERSION,
    ForceModel,
    check_model_output,
    fit_force_model,
)
from estimators.rows import (
    EpisodeData,
    Limits,
    StreamRows,
    leaky_integrals,
    learn_limits,
    runs,
    stream_rows,
    training_hash,
    usable_mask,
)

__all__ = [
    "DAMAGED_MODEL_HINT",
    "HOLD_S",
    "KALMAN_INPUTS",
    "MODEL_SCHEMA",
    "MODEL_SCHEMA_VERSION",
    "PRESETS",
    "EpisodeData",
    "ForceModel",
    "Limits",
    "ProgressFactory",
    "StreamRows",
    "TrainConfig",
    "check_model_output",
    "episode_data",
    "fit_force_model",
    "kalman_choice",
    "leaky_integrals",
    "learn_limits",
    "load_split_episodes",
    "paper_preset",
    "runs",
    "stream_rows",
    "sustained_force_N",
    "train_from_split",
    "training_hash",
    "usable_mask",
]

# ------------------------------------------------------------------------------------------
# files: episodes and splits -> EpisodeData
# ------------------------------------------------------------------------------------------

ProgressFactory = Callable[[str, int], Callable[[int, int | None], None]]


def episode_data(episode: Any, raw: RawFeatures, train: list, test: list) -> EpisodeData:
    """Build ``EpisodeData`` from a ``dataset.episode.Episode`` and its fine features."""
    f = np.asarray(episode.force_mean_N, float)
    d = np.asarray(episode.dforce_raw_N, float)
    if not np.isfinite(d).any():
        d = np.diff(f, prepend=np.nan)
    return EpisodeData(
        name=Path(episode.path).stem,
        fps=float(episode.fps),
        raw=raw,
        force_mean_N=f,
        dforce_raw_N=d,
        usable=usable_mask(episode.valid, episode.invalid_reason, f),
        train=[tuple(map(int, r)) for r in train],
        test=[tuple(map(int, r)) for r in test],
        content_sha256=str(episode.content_sha256),
        calibration=episode.calibration,
        label_units=str(episode.label_units),
        width=int(episode.attrs.get("width", 0) or 0),
        height=int(episode.attrs.get("height", 0) or 0),
    )


def load_split_episodes(
    split_path: str | os.PathLike[str],
    params: FeatureParams,
    *,
    progress: ProgressFactory | None = None,
    cache: bool = True,
    workers: int | None = None,
    cluster: Any | None = None,
) -> list[EpisodeData]:
    """Open every episode of a split (verified), extract or load cached features
    (``workers`` processes per video, default: the usable cores, at most 4; or the tasks of
    ``cluster``, an ``estimators.cluster.Cluster``)."""
    from dataset.episode import Episode
    from dataset.split import Split
    from estimators.features import extract_episodes

    split = Split.load(split_path, verify=True)
    eps = []
    for es in split.episodes:
        ep = Episode.open(es.path)
        if len(ep) != es.n_frames:
            raise FormatError(f"{es.path}: {len(ep)} frames, the split says {es.n_frames}")
        eps.append(ep)
    raws = extract_episodes(eps, params, cache=cache, progress=progress, workers=workers,
                            cluster=cluster)
    return [episode_data(ep, raw, es.train, es.test)
            for ep, raw, es in zip(eps, raws, split.episodes, strict=True)]


def train_from_split(
    split_path: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    cfg: TrainConfig | None = None,
    *,
    progress: ProgressFactory | None = None,
    on_message: Callable[[str], None] | None = None,
    cache: bool = True,
    workers: int | None = None,
    cluster: Any | None = None,
) -> tuple[ForceModel, Path]:
    """``rig train``: features for every episode of the split, fit, save the model dir."""
    cfg = cfg or TrainConfig()
    out = Path(out_dir)
    check_model_output(out)
    eps = load_split_episodes(
        split_path, cfg.features, progress=progress, cache=cache, workers=workers,
        cluster=cluster,
    )
    model = ForceModel(cfg).fit(eps, on_message=on_message)
    model.info["split"] = str(Path(split_path).resolve())
    return model, model.save(out)
