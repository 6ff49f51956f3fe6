"""Training rows: what the learning code sees of an episode, and the features built from it.

``EpisodeData`` holds an episode in memory (fine per-frame statistics + labels + frame
ranges). Features and labels are low-pass filtered per contiguous run *inside* a range (a run
ends at a failed frame or the range's end), so no filter carries a sample across a range
boundary (``stream_rows``); histogram limits come from training rows only
(``learn_limits``).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from dataset import labels
from dataset.errors import UsageError
from estimators.colourmap import colour_features
from estimators.config import TrainConfig
from estimators.features import RawFeatures
from estimators.filtering import lowpass
from estimators.spatial import learn_spatial_limits, spatial_features
from estimators.temporal import learn_temporal_limits, temporal_features

# invalid_reason bits that do not disqualify a frame's label
_BELOW_BREAK = labels.BELOW_BREAK
_OUT_OF_RANGE = labels.OUT_OF_RANGE
_NO_DIFF = labels.NO_DIFF


@dataclass
class EpisodeData:
    """One episode as the learning code sees it (F frames).

    ``raw``: fine statistics; ``force_mean_N`` (F,), ``dforce_raw_N`` (F,) = f[k] - f[k-1]
    (NaN at run starts), ``usable`` (F,) bool (label trustworthy); ``train`` / ``test``: lists
    of [start, stop) frame ranges; ``content_sha256`` identifies the episode.
    """

    name: str
    fps: float
    raw: RawFeatures
    force_mean_N: np.ndarray
    dforce_raw_N: np.ndarray
    usable: np.ndarray
    train: list[tuple[int, int]]
    test: list[tuple[int, int]]
    content_sha256: str = ""
    calibration: dict | None = None
    label_units: str = "N"
    #: the video's frame size in pixels (0: unknown)
    width: int = 0
    height: int = 0


def usable_mask(
    valid: np.ndarray, invalid_reason: np.ndarray, force_mean: np.ndarray
) -> np.ndarray:
    """Frames whose mean-force label can be trusted (see the module docstring)."""
    ok_bits = _BELOW_BREAK | _OUT_OF_RANGE | _NO_DIFF
    return np.asarray(valid, bool) | (
        ((np.asarray(invalid_reason).astype(np.int64) & ~ok_bits) == 0) & np.isfinite(force_mean)
    )


def runs(mask: np.ndarray, a: int, b: int) -> list[tuple[int, int]]:
    """Contiguous runs [s, e) of True in ``mask[a:b]`` (absolute indices)."""
    m = np.asarray(mask[a:b], bool).astype(np.int8)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], m, [0]])))
    return [(a + int(s), a + int(e)) for s, e in zip(edges[::2], edges[1::2], strict=True)]


def _filtered(
    x: np.ndarray, ok: np.ndarray, ranges: list[tuple[int, int]], fps: float, cfg: TrainConfig
) -> np.ndarray:
    """Low-pass ``x`` (F, ...) per run of ``ok`` inside each range; NaN elsewhere."""
    out = np.full(x.shape, np.nan)
    for a, b in ranges:
        for s, e in runs(ok, a, b):
            out[s:e] = lowpass(
                x[s:e], fps, cutoff_hz=cfg.cutoff_hz, order=cfg.filter_order, mode=cfg.filter_mode
            )
    return out


def _lead(x: np.ndarray, ok: np.ndarray, ranges: list[tuple[int, int]], lead: int) -> np.ndarray:
    """Row k takes row min(k + lead, run end - 1) of its run."""
    out = np.full(x.shape, np.nan)
    for a, b in ranges:
        for s, e in runs(ok, a, b):
            i = np.arange(s, e)
            out[s:e] = x[np.minimum(i + lead, e - 1)]
    return out


def _deltas(
    x: np.ndarray, ok: np.ndarray, ranges: list[tuple[int, int]], cfg: TrainConfig
) -> np.ndarray:
    """Per-run change of ``x`` over ``spatial_delta_frames`` (clamped at the run's ends)."""
    k = cfg.spatial_delta_frames
    out = np.full(x.shape, np.nan)
    for a, b in ranges:
        for s, e in runs(ok, a, b):
            i = np.arange(s, e)
            if cfg.filter_mode == "causal":
                lo, hi = np.maximum(i - k, s), i
            else:
                lo, hi = np.maximum(i - k, s), np.minimum(i + k, e - 1)
            out[s:e] = x[hi] - x[lo]
    return out


def leaky_integrals(
    d: np.ndarray,
    ranges: list[tuple[int, int]],
    fps: float,
    taus_s: tuple[float, ...],
    *,
    backward: bool = False,
) -> np.ndarray:
    """Leaky running sums (F, len(taus_s)) of ``d`` (F,), restarted at every run of finite
    values inside each range: y[k] = lam * y[k-1] + d[k], lam = exp(-1 / (tau * fps)).

    ``backward`` (offline only) appends the anti-causal sums z[k] = lam * z[k+1] - d[k+1]
    (force now minus force later), giving (F, 2 * len(taus_s)).
    """
    from scipy.signal import lfilter

    d = np.asarray(d, float)
    nt = len(taus_s)
    out = np.full((d.shape[0], 2 * nt if backward else nt), np.nan)
    ok = np.isfinite(d)
    for a, b in ranges:
        for s, e in runs(ok, a, b):
            for j, tau in enumerate(taus_s):
                lam = float(np.exp(-1.0 / (tau * fps)))
                out[s:e, j] = lfilter([1.0], [1.0, -lam], d[s:e])
                if backward:
                    nxt = np.concatenate([d[s + 1 : e], [0.0]])
                    out[s:e, nt + j] = -lfilter([1.0], [1.0, -lam], nxt[::-1])[::-1]
    return out


@dataclass(frozen=True)
class Limits:
    """Learned histogram limits: spatial (3, 2) integer, temporal (2,) units/frame."""

    spatial: np.ndarray
    temporal: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        return {"spatial": self.spatial.tolist(), "temporal": self.temporal.tolist()}


def learn_limits(episodes: list[EpisodeData], cfg: TrainConfig) -> Limits:
    """Histogram limits from the training ranges' frames only."""
    sp, tp = [], []
    for ep in episodes:
        for a, b in ep.train:
            sp.append(ep.raw.spatial_fine[a:b][ep.raw.ok_spatial[a:b]].sum(axis=0))
            tp.append(ep.raw.temporal_fine[a:b][ep.raw.ok_temporal[a:b]].sum(axis=0))
    if not sp:
        raise UsageError("the split has no training frames")
    return Limits(
        learn_spatial_limits(np.array(sp, float), cfg.features.spatial),
        learn_temporal_limits(np.array(tp, float), cfg.features.temporal),
    )


@dataclass
class StreamRows:
    """Filtered features and labels of one episode over some ranges (frame-indexed, F rows)."""

    X_s: np.ndarray  # (F, 60), NaN outside the ranges or on failed frames
    X_t: np.ndarray  # (F, 100)
    y_s: np.ndarray  # (F,) force, NaN where not usable
    y_t: np.ndarray  # (F,) filtered force difference, NaN where not usable
    X_c: np.ndarray | None = None  # (F, colour map features) or None (no colour map)
    # the spatial stream alone: X_s without the temporal integrals (set by fit_force_model)
    X_a: np.ndarray | None = None

    @property
    def y_c(self) -> np.ndarray:
        return self.y_s  # the colour map's label is the force, like the spatial stream's

    @property
    def y_a(self) -> np.ndarray:
        return self.y_s


def stream_rows(
    ep: EpisodeData,
    ranges: list[tuple[int, int]],
    limits: Limits,
    cfg: TrainConfig,
    *,
    labels: bool = True,
) -> StreamRows:
    """Features (and labels) of ``ep`` restricted to ``ranges``, filtered per run."""
    fp = cfg.features
    n = len(ep.raw)
    sel = np.zeros(n, bool)
    for a, b in ranges:
        sel[a:b] = True
    Xs = np.full((n, fp.spatial.n_features), np.nan)
    Xt = np.full((n, fp.temporal.n_features), np.nan)
    if sel.any():
        Xs[sel] = spatial_features(ep.raw.spatial_fine[sel], limits.spatial, fp.spatial)
        Xt[sel] = temporal_features(ep.raw.temporal_fine[sel], limits.temporal, fp.temporal)
    ok_s = sel & ep.raw.ok_spatial & np.isfinite(Xs).all(axis=1)
    Xs = _filtered(Xs, ok_s, ranges, ep.fps, cfg)
    if cfg.spatial_lead_frames > 0:
        Xs = _lead(Xs, ok_s, ranges, cfg.spatial_lead_frames)
    if cfg.spatial_delta_frames > 0:
        Xs = np.concatenate([Xs, _deltas(Xs, ok_s, ranges, cfg)], axis=1)
    Xt = _filtered(Xt, sel & ep.raw.ok_temporal & np.isfinite(Xt).all(axis=1), ranges, ep.fps, cfg)
    if cfg.temporal_lead_frames > 0:
        Xt = _lead(Xt, np.isfinite(Xt).all(axis=1), ranges, cfg.temporal_lead_frames)
    Xc = None
    if cfg.colour_map and ep.raw.colour_map is not None:
        Xc = np.full((n, ep.raw.colour_map.shape[1]), np.nan)
        if sel.any():
            Xc[sel] = colour_features(ep.raw.colour_map[sel])
        ok_c = sel & np.isfinite(Xc).all(axis=1)
        Xc = _filtered(Xc, ok_c, ranges, ep.fps, cfg.colour_filter(ep.fps))
        if cfg.colour_deltas and cfg.spatial_delta_frames > 0:
            Xc = np.concatenate([Xc, _deltas(Xc, ok_c, ranges, cfg)], axis=1)
        if cfg.colour_lead_frames > 0:
            Xc = _lead(Xc, ok_c, ranges, cfg.colour_lead_frames)
    ys = np.full(n, np.nan)
    yt = np.full(n, np.nan)
    if labels:
        use = sel & ep.usable
        ys[use] = ep.force_mean_N[use]
        d = np.asarray(ep.dforce_raw_N, float)
        yt = _filtered(d, sel & np.isfinite(d), ranges, ep.fps, cfg)
        yt[~use] = np.nan
    return StreamRows(Xs, Xt, ys, yt, Xc)


def training_hash(episodes: list[EpisodeData]) -> str:
    """sha256 over each episode's content hash and training ranges."""
    h = hashlib.sha256()
    for ep in episodes:
        h.update(ep.content_sha256.encode())
        h.update(json.dumps([list(r) for r in ep.train]).encode())
    return h.hexdigest()

