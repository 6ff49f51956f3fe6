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

``ForceModel.save(dir)`` writes ``manifest.json`` (schema "gripforce.model" v1: feature
parameters, filter, limits, the chosen models and CV scores, Kalman Q/R, versions, training
data hash) and ``estimators.joblib`` (the fitted scikit-learn estimators).
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from dataset import labels
from dataset.errors import FormatError, UsageError
from dataset.jsonutil import json_default, read_json_file
from estimators.colourmap import colour_features
from estimators.features import FeatureParams, RawFeatures, reason_code
from estimators.filtering import FILTER_MODES, lowpass
from estimators.fusion import ADC_FULL_SCALE, KALMAN_FITS, KalmanFusion, selection_note
from estimators.models import StreamModel
from estimators.preprocess import HAND_IMPLAUSIBLE
from estimators.spatial import learn_spatial_limits, spatial_features
from estimators.temporal import learn_temporal_limits, temporal_features

MODEL_SCHEMA = "gripforce.model"
MODEL_SCHEMA_VERSION = 1
#: What the Kalman filter may observe as the force: the spatial stream alone (the paper's), or
#: the spatial model with the temporal stream's integrals stacked in.
KALMAN_INPUTS: tuple[str, ...] = ("spatial", "stacked")

# invalid_reason bits that do not disqualify a frame's label
_BELOW_BREAK = labels.BELOW_BREAK
_OUT_OF_RANGE = labels.OUT_OF_RANGE
_NO_DIFF = labels.NO_DIFF


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Everything that shapes a trained model besides the data."""

    # per-frame feature parameters (preprocessing, spatial, temporal)
    features: FeatureParams = field(default_factory=FeatureParams)
    # low-pass filter of features and labels: "zero_phase" (offline) or "causal" (online)
    filter_mode: str = "zero_phase"
    cutoff_hz: float = 3.0
    filter_order: int = 1
    # model families searched for each stream
    candidates: tuple[str, ...] = ("ridge", "knn", "extra_trees", "hist_gb")
    # time-blocked CV folds and guard rows removed around each held-out fold
    n_folds: int = 5
    cv_guard_frames: int = 60
    # spatial lag compensation (not in the paper): append the change of each spatial feature
    # over this many frames (centred for zero_phase, backward for causal); 0 disables
    spatial_delta_frames: int = 10
    # spatial lag compensation, offline only (not in the paper): frame k uses the spatial
    # features of frame k + lead (clamped at the run's end): skin colour lags force
    spatial_lead_frames: int = 18
    # temporal -> spatial stacking (not in the paper): the spatial model also gets leaky
    # integrals of the temporal stream's prediction (out-of-fold on training rows) with these
    # time constants (s); the integral of the force difference carries the force itself,
    # without the colour's lag and saturation. () disables
    spatial_integral_tau_s: tuple[float, ...] = (0.05, 0.1, 0.25, 0.5)
    # ... and the anti-causal integrals too (force now minus force later); zero_phase only
    # (ignored with the causal filter)
    spatial_integral_backward: bool = True
    # fingertip colour map (not in the paper; estimators/colourmap.py): a linear model on the
    # hand-stabilised grid of cell colours around the fingertips; its
    # prediction (out-of-fold on training rows) is one more spatial feature. Used when the
    # features hold a colour map; False: ignored
    colour_map: bool = True
    # also give the colour model the cells' changes over spatial_delta_frames (off: the
    # time-blocked CV of the hand-stabilised map is better without them; docs/results.md)
    colour_deltas: bool = False
    # the colour model's inputs: frame k uses the cells of frame k + lead (offline only, like
    # spatial_lead_frames: the fingertip outline follows force through the tissue's lag). The
    # lead is chosen among colour_lead_candidates by the colour model's time-blocked CV
    # (ignored with the causal filter: 0); colour_lead_frames is the one a fitted model uses
    colour_lead_candidates: tuple[int, ...] = (0, 1, 2)
    colour_lead_frames: int = 0
    # the temporal stream's inputs: frame k uses the flow histograms of frame k + lead
    # (offline only: the soft tissue follows force with a lag, 0.04 s in the synthetic scene,
    # so the flow that shows a force change comes a frame or two after it). Chosen among
    # temporal_lead_candidates by the temporal model's time-blocked CV (0 with the causal
    # filter); temporal_lead_frames is the one a fitted model uses. Off by default: it
    # lowers the temporal CV, but the fused estimate's training-block MSE rises
    # (docs/results.md); (0, 1, 2, 3) searches
    temporal_lead_candidates: tuple[int, ...] = (0,)
    temporal_lead_frames: int = 0
    # the spatial ensemble may also take the colour model's estimate as it is (ensemble
    # selection weighs it against the fitted families by the same CV): trees cannot read
    # above the forces of their leaves, the linear colour model extrapolates further
    spatial_colour_estimate: bool = True
    # where the fingertip ROI has no skin (the HSV features failed) but the colour map has a
    # row (it does not use the skin mask), the spatial estimate is the colour model's alone
    spatial_colour_fallback: bool = True
    # low-pass cut-off of the colour map's cells, Hz (not in the paper; None: cutoff_hz). The
    # cells average tens of pixels each, and the PLS model thousands of cells, so they need
    # less smoothing than the paper's histograms: at 3 Hz (filtfilt, order 1) a 2-3 Hz clench
    # reaches the model at 0.69-0.50 of its size (0.97-0.93 at 10 Hz), while the label is not
    # filtered. Chosen by the colour model's time-blocked CV on the training rows
    # (docs/results.md)
    colour_cutoff_hz: float | None = 10.0
    # model families searched for the colour map (thousands of correlated inputs: PLS)
    colour_candidates: tuple[str, ...] = ("pls8", "pls16", "pls8_sat", "pls16_sat")
    # EM iterations for the Kalman covariances (0: keep the paper's initial values)
    kalman_em_iter: int = 20
    # Kalman Q, R: "em" (the paper), "supervised" (against the labels) or "auto" (the one
    # with the lower training-block MSE)
    kalman_fit: str = "auto"
    # what the Kalman filter observes as force: "spatial" (the spatial stream alone, the
    # paper's fusion: the filter then combines two independent streams, and the fused row
    # shows what the filter and the temporal stream add to the picture) or "stacked" (the
    # spatial model with the temporal integrals, which already holds the temporal stream:
    # the filter would count that evidence twice)
    kalman_input: str = "spatial"
    # label range for scaling the paper's covariances (None: the training label range)
    label_range_N: float | None = None
    seed: int = 0
    n_jobs: int = 2

    @property
    def colour_leads(self) -> tuple[int, ...]:
        """Colour-model leads to choose from (only 0 with the causal filter)."""
        return self._offline_leads(self.colour_lead_candidates)

    @property
    def temporal_leads(self) -> tuple[int, ...]:
        """Temporal-stream leads to choose from (only 0 with the causal filter)."""
        return self._offline_leads(self.temporal_lead_candidates)

    def _offline_leads(self, candidates: tuple[int, ...]) -> tuple[int, ...]:
        """``candidates`` without repeats (only 0 with the causal filter: a lead looks ahead)."""
        if self.filter_mode == "causal":
            return (0,)
        return tuple(dict.fromkeys(candidates)) or (0,)

    def colour_filter(self, fps: float) -> TrainConfig:
        """This configuration with the colour map's cut-off as the filter's (at most 0.4 of
        the frame rate ``fps``, so a slow camera keeps the default usable)."""
        if self.colour_cutoff_hz is None or self.colour_cutoff_hz == self.cutoff_hz:
            return self
        return replace(self, cutoff_hz=min(self.colour_cutoff_hz, 0.4 * fps))

    @property
    def integral_backward(self) -> bool:
        """Anti-causal integrals in use (offline filter only)."""
        return self.spatial_integral_backward and self.filter_mode == "zero_phase"

    def __post_init__(self) -> None:
        if self.spatial_lead_frames and self.filter_mode == "causal":
            raise UsageError("spatial_lead_frames looks into the future; it needs zero_phase")
        if self.filter_mode not in FILTER_MODES:
            raise UsageError(f"filter_mode must be one of {FILTER_MODES}, got {self.filter_mode!r}")
        if self.n_folds < 2:
            raise UsageError(f"n_folds must be >= 2, got {self.n_folds}")
        if self.kalman_fit not in KALMAN_FITS:
            raise UsageError(
                f"kalman_fit must be one of {', '.join(KALMAN_FITS)}, got {self.kalman_fit!r}"
            )
        if self.kalman_input not in KALMAN_INPUTS:
            raise UsageError(
                f"kalman_input must be one of {', '.join(KALMAN_INPUTS)}, got {self.kalman_input!r}"
            )
        if self.spatial_delta_frames < 0 or self.spatial_lead_frames < 0:
            raise UsageError("spatial_delta_frames and spatial_lead_frames must be >= 0")
        if any(not (t > 0) for t in self.spatial_integral_tau_s):
            raise UsageError("spatial_integral_tau_s must all be > 0 s")
        if "colour_estimate" in (*self.candidates, *self.colour_candidates):
            raise UsageError(
                "colour_estimate is not a model family to search (the spatial stream adds "
                "it when it has a colour map); leave it out of the model lists"
            )
        if any(k < 0 for k in self.colour_lead_candidates) or self.colour_lead_frames < 0:
            raise UsageError("colour_lead_candidates and colour_lead_frames must be >= 0")
        if any(k < 0 for k in self.temporal_lead_candidates) or self.temporal_lead_frames < 0:
            raise UsageError("temporal_lead_candidates and temporal_lead_frames must be >= 0")
        if self.temporal_lead_frames and self.filter_mode == "causal":
            raise UsageError("temporal_lead_frames looks into the future; it needs zero_phase")
        if self.colour_lead_frames and self.filter_mode == "causal":
            raise UsageError("colour_lead_frames looks into the future; it needs zero_phase")
        if self.kalman_em_iter < 0:
            raise UsageError(f"kalman_em_iter must be >= 0, got {self.kalman_em_iter}")
        for name in ("cutoff_hz", "colour_cutoff_hz"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise UsageError(f"{name} must be > 0 Hz, got {v}")


#: ``rig train --preset``: "default" (the project's pipeline) or "paper" (:func:`paper_preset`).
PRESETS: tuple[str, ...] = ("default", "paper")


def paper_preset(base: TrainConfig | None = None) -> TrainConfig:
    """The paper's pipeline as published (arXiv 1803.01630), none of the project's additions.

    Fixed-threshold skin segmentation + morphology (no adaptive skin model, no hand check,
    no veto table), the fingertip ROI's relative HSV histograms (60 features) and the
    rectified flow histograms (100), both low-pass filtered at 3 Hz, one ensemble per stream
    (the families of ``base.candidates``, chosen by the same time-blocked CV on training rows),
    and the Kalman filter over (f, df) observing the spatial stream and the temporal stream,
    its Q and R refined by EM from the paper's initial values (scaled to the label range). Off:
    the colour map, the spatial deltas and lead, the temporal integrals (stacking), the
    temporal lead and the colour fallback. ``base`` keeps its filter mode, flow method, model
    families, folds, EM iterations and seed. The flow is DIS (or Farneback), not Ce Liu's."""
    base = base or TrainConfig()
    f = base.features
    features = replace(
        f,
        preprocess=replace(f.preprocess, adaptive_skin=False, hand_check=False,
                           hand_table=False),
        colour=replace(f.colour, enabled=False),
    )
    return replace(
        base,
        features=features,
        spatial_delta_frames=0,
        spatial_lead_frames=0,
        spatial_integral_tau_s=(),
        spatial_integral_backward=False,
        colour_map=False,
        colour_cutoff_hz=None,
        spatial_colour_estimate=False,
        spatial_colour_fallback=False,
        temporal_lead_candidates=(0,),
        temporal_lead_frames=0,
        colour_lead_candidates=(0,),
        colour_lead_frames=0,
        kalman_fit="em",
        kalman_input="spatial",
    )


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


class ForceModel:
    """A trained two-stream estimator: limits, two StreamModels, the Kalman fusion."""

    def __init__(
        self,
        config: TrainConfig,
        limits: Limits,
        spatial: StreamModel,
        temporal: StreamModel,
        fusion: KalmanFusion,
        info: dict[str, Any],
        colour: StreamModel | None = None,
        spatial_alone: StreamModel | None = None,
    ) -> None:
        self.config = config
        self.limits = limits
        # the spatial model the Kalman filter observes: with the temporal integrals stacked in
        # (when spatial_integral_tau_s is set), so it already fuses the two streams
        self.spatial = spatial
        self.temporal = temporal
        self.fusion = fusion
        self.info = info
        self.colour = colour
        # the paper's spatial stream: the same inputs without the temporal integrals (None
        # when there are none to leave out, or for models saved before it)
        self.spatial_alone = spatial_alone

    # -- prediction ------------------------------------------------------------------------
    def predict_episode(
        self, ep: EpisodeData, ranges: list[tuple[int, int]]
    ) -> dict[str, np.ndarray]:
        """Per-frame predictions (F,) over ``ranges`` (NaN elsewhere).

        Keys: ``spatial_N`` (the spatial stream alone, from the picture only),
        ``stacked_N`` (the spatial model with the temporal stream's integrals stacked in: what
        the Kalman filter observes; equal to ``spatial_N`` without integrals or for models
        saved before the split), ``temporal_dN`` (N/frame), ``fused_N`` (causal Kalman
        filter), ``fused_smooth_N`` (RTS), ``fused_dN``, ``colour_N`` (the colour-map model
        alone, NaN without one), ``spatial_colour_only`` (bool: the frame's spatial estimates
        are the colour model's, because the fingertip ROI had no skin); each range is
        filtered independently. No force is below 0 N when no training label was; the causal
        ``fused_N`` is NaN before a range's first force estimate.
        """
        if self.colour is not None and ep.raw.colour_map is None:
            raise UsageError(
                f"{ep.name}: this model uses the fingertip colour map but the features have "
                "none; extract them with the model's feature parameters"
            )
        rows = stream_rows(ep, ranges, self.limits, self.config, labels=False)
        n = len(ep.raw)
        out = {
            k: np.full(n, np.nan)
            for k in (
                "spatial_N", "stacked_N", "temporal_dN", "fused_N", "fused_smooth_N", "fused_dN",
                "colour_N",
            )
        }
        out["temporal_dN"] = self.temporal.predict(rows.X_t)
        X_s = X_alone = rows.X_s
        taus = self.config.spatial_integral_tau_s
        if taus:
            li = leaky_integrals(
                out["temporal_dN"], ranges, ep.fps, taus, backward=self.config.integral_backward
            )
            X_s = np.concatenate([X_s, li], axis=1)
        if self.colour is not None:
            out["colour_N"] = self.colour.predict(rows.X_c)
            X_s = np.concatenate([X_s, out["colour_N"][:, None]], axis=1)
            X_alone = np.concatenate([X_alone, out["colour_N"][:, None]], axis=1)
        out["stacked_N"] = self.spatial.predict(X_s)
        alone = self.spatial_alone
        out["spatial_N"] = alone.predict(X_alone) if alone is not None else out["stacked_N"].copy()
        out["spatial_colour_only"] = np.zeros(n, bool)
        if self.colour is not None and self.config.spatial_colour_fallback:
            # no skin in the fingertip ROI, but a colour-map row: the colour model's estimate
            fb = np.isnan(out["stacked_N"]) & np.isfinite(out["colour_N"]) & ~np.isfinite(
                rows.X_s
            ).all(axis=1)
            for key in ("stacked_N", "spatial_N"):
                out[key][fb] = np.clip(out["colour_N"][fb], *self.spatial.y_range_)
            out["spatial_colour_only"] = fb
        f_in = out["spatial_N"] if self.config.kalman_input == "spatial" else out["stacked_N"]
        for a, b in ranges:
            x = self.fusion.fuse(f_in[a:b], out["temporal_dN"][a:b])
            xs = self.fusion.fuse(f_in[a:b], out["temporal_dN"][a:b], smooth=True)
            out["fused_N"][a:b] = x[:, 0]
            out["fused_dN"][a:b] = x[:, 1]
            out["fused_smooth_N"][a:b] = xs[:, 0]
        if self.spatial.y_range_[0] >= 0:  # no training force was negative (models.py)
            for key in ("fused_N", "fused_smooth_N"):
                np.maximum(out[key], 0.0, out=out[key])
        return out

    def summaries(self) -> dict[str, dict[str, Any]]:
        """The fitted models' summaries by role: ``spatial`` (what the Kalman filter
        observes), ``spatial_alone``, ``temporal`` and ``colour`` (the last two only when
        present)."""
        models = {"spatial": self.spatial, "spatial_alone": self.spatial_alone,
                  "temporal": self.temporal, "colour": self.colour}
        return {k: m.summary() for k, m in models.items() if m is not None}

    # -- persistence -----------------------------------------------------------------------
    def manifest(self) -> dict[str, Any]:
        import cv2
        import scipy
        import sklearn

        return {
            "schema": MODEL_SCHEMA,
            "schema_version": MODEL_SCHEMA_VERSION,
            "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
            "feature_params": self.config.features.to_dict(),
            "feature_key": self.config.features.key(),
            "filter": {
                "mode": self.config.filter_mode,
                "cutoff_hz": self.config.cutoff_hz,
                "order": self.config.filter_order,
                "per_run": True,
            },
            "train_config": {
                "candidates": list(self.config.candidates),
                "n_folds": self.config.n_folds,
                "cv_guard_frames": self.config.cv_guard_frames,
                "kalman_em_iter": self.config.kalman_em_iter,
                "spatial_delta_frames": self.config.spatial_delta_frames,
                "kalman_fit": self.config.kalman_fit,
                "kalman_input": self.config.kalman_input,
                "spatial_lead_frames": self.config.spatial_lead_frames,
                "spatial_integral_tau_s": list(self.config.spatial_integral_tau_s),
                "spatial_integral_backward": self.config.spatial_integral_backward,
                "colour_map": self.colour is not None,
                "colour_candidates": list(self.config.colour_candidates),
                "colour_cutoff_hz": self.config.colour_cutoff_hz,
                "colour_deltas": self.config.colour_deltas,
                "colour_lead_candidates": list(self.config.colour_lead_candidates),
                "colour_lead_frames": self.config.colour_lead_frames,
                "temporal_lead_candidates": list(self.config.temporal_lead_candidates),
                "temporal_lead_frames": self.config.temporal_lead_frames,
                "spatial_colour_estimate": self.config.spatial_colour_estimate,
                "spatial_colour_fallback": self.config.spatial_colour_fallback,
                "label_range_N": self.config.label_range_N,
                "seed": self.config.seed,
            },
            "limits": self.limits.to_dict(),
            "models": self.summaries(),
            "kalman": self.fusion.to_dict(),
            "versions": {
                "python": platform.python_version(),
                "numpy": np.__version__,
                "scipy": scipy.__version__,
                "scikit-learn": sklearn.__version__,
                "opencv": cv2.__version__,
            },
            **self.info,
        }

    def save(self, directory: str | os.PathLike[str]) -> Path:
        """Write the model directory (refuses a non-empty existing one)."""
        import joblib

        d = Path(directory)
        check_model_output(d)
        d.mkdir(parents=True, exist_ok=True)
        joblib.dump(
            {
                "spatial": self.spatial,
                "temporal": self.temporal,
                "colour": self.colour,
                "spatial_alone": self.spatial_alone,
            },
            d / "estimators.joblib",
        )
        man = self.manifest()
        # every other file of the directory, so that load can tell a damaged copy
        man["files"] = {
            f.name: {"sha256": _file_sha256(f), "bytes": f.stat().st_size}
            for f in sorted(d.iterdir())
            if f.is_file() and f.name != "manifest.json"
        }
        (d / "manifest.json").write_text(
            json.dumps(man, indent=2, sort_keys=True, default=json_default) + "\n"
        )
        return d

    @classmethod
    def load(cls, directory: str | os.PathLike[str]) -> ForceModel:
        """Read a model directory; FormatError (exit 2) naming the damaged file when a file is
        missing, truncated or changed since ``save`` (the manifest's ``files`` checksums)."""
        import joblib

        d = Path(directory)
        mpath = d / "manifest.json"
        if not d.is_dir():
            raise UsageError(
                f"{str(d)!r} is not a model directory"
                + (" (a file)" if d.exists() else " (it does not exist)")
                + "; give the folder rig train wrote"
            )
        if not mpath.is_file():
            raise UsageError(
                f"{str(d)!r} is not a model directory (no manifest.json); train one with rig train"
            )
        man = read_json_file(mpath, "model manifest", DAMAGED_MODEL_HINT)
        if not isinstance(man, dict) or man.get("schema") != MODEL_SCHEMA:
            got = man.get("schema") if isinstance(man, dict) else None
            raise FormatError(
                f"{mpath}: schema {got!r}, expected {MODEL_SCHEMA!r}; give the folder rig train "
                "wrote"
            )
        version = man.get("schema_version")
        if not isinstance(version, int):
            raise FormatError(f"{mpath}: no integer schema_version; {DAMAGED_MODEL_HINT}")
        if version > MODEL_SCHEMA_VERSION:
            raise FormatError(
                f"{mpath}: model schema_version {version} is newer "
                "than this gripforce reads; update gripforce"
            )
        _check_model_files(d, man)
        try:
            est = joblib.load(d / "estimators.joblib")
            return cls._from_manifest(man, est)
        except FormatError:
            raise
        except Exception as exc:  # a pickle or manifest damaged in ways no checksum covers
            raise FormatError(
                f"{d}: damaged model ({type(exc).__name__}: {exc}); {DAMAGED_MODEL_HINT}"
            ) from exc

    @classmethod
    def _from_manifest(cls, man: dict[str, Any], est: dict[str, Any]) -> ForceModel:
        """The model from its parsed manifest and unpickled estimators (KeyError, TypeError
        or ValueError when the manifest lacks a field)."""
        from estimators.features import FeatureParams

        tc = man["train_config"]
        cfg = TrainConfig(
            features=FeatureParams.from_dict(man["feature_params"]),
            filter_mode=man["filter"]["mode"],
            cutoff_hz=man["filter"]["cutoff_hz"],
            filter_order=man["filter"]["order"],
            candidates=tuple(tc["candidates"]),
            n_folds=tc["n_folds"],
            cv_guard_frames=tc["cv_guard_frames"],
            kalman_em_iter=tc["kalman_em_iter"],
            spatial_delta_frames=tc.get("spatial_delta_frames", 0),
            kalman_fit=tc.get("kalman_fit", "auto"),
            # models from before this option observed the stacked spatial model
            kalman_input=tc.get("kalman_input", "stacked"),
            spatial_lead_frames=tc.get("spatial_lead_frames", 0),
            spatial_integral_tau_s=tuple(tc.get("spatial_integral_tau_s", ())),
            spatial_integral_backward=tc.get("spatial_integral_backward", False),
            colour_map=bool(tc.get("colour_map", False)),
            colour_candidates=tuple(tc.get("colour_candidates", ("pls8", "pls16"))),
            # models from before this option filtered the colour map like everything else
            colour_cutoff_hz=tc.get("colour_cutoff_hz"),
            # models from before this option always had the deltas
            colour_deltas=bool(tc.get("colour_deltas", True)),
            colour_lead_candidates=tuple(tc.get("colour_lead_candidates", (0,))),
            colour_lead_frames=int(tc.get("colour_lead_frames", 0)),
            # models from before this option used the flow of the frame itself
            temporal_lead_candidates=tuple(tc.get("temporal_lead_candidates", (0,))),
            temporal_lead_frames=int(tc.get("temporal_lead_frames", 0)),
            spatial_colour_estimate=bool(tc.get("spatial_colour_estimate", False)),
            spatial_colour_fallback=bool(tc.get("spatial_colour_fallback", False)),
            label_range_N=tc["label_range_N"],
            seed=tc["seed"],
        )
        k = man["kalman"]
        fusion = KalmanFusion(
            scale=k["scale"],
            n_iter=k["n_iter"],
            use_em=k["use_em"],
            method=k.get("method", "auto"),
            select_smooth=bool(k.get("select_smooth", False)),
        )
        fusion.Q_, fusion.R_ = np.array(k["Q"]), np.array(k["R"])
        fusion.method_, fusion.train_mse_ = k.get("method_used", "em"), k.get("train_mse", {})
        fusion.train_mse_smooth_ = k.get("train_mse_smooth", {})
        fusion.Q_init_, fusion.R_init_ = np.array(k["Q_init"]), np.array(k["R_init"])
        fusion.loglik_ = k["loglik"]
        lim = Limits(
            np.array(man["limits"]["spatial"], np.int64), np.array(man["limits"]["temporal"], float)
        )
        info = {
            key: man[key]
            for key in ("training_data_sha256", "training", "label_units", "split")
            if key in man
        }
        return cls(
            cfg, lim, est["spatial"], est["temporal"], fusion, info, est.get("colour"),
            est.get("spatial_alone"),
        )


def check_model_output(out: Path) -> None:
    """UsageError unless ``out`` can become a new model directory: it must not exist, or be
    an empty folder (checked before any work)."""
    if out.exists() and not out.is_dir():
        raise UsageError(
            f"{str(out)!r} exists and is a file, not a model directory; choose another -o"
        )
    if out.is_dir() and any(out.iterdir()):
        raise UsageError(
            f"model directory {str(out)!r} exists and is not empty; choose another -o or remove it"
        )


#: What to do about a model directory that fails its checks.
DAMAGED_MODEL_HINT = "copy the model directory again or retrain it with rig train"


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _check_model_files(d: Path, man: dict[str, Any]) -> None:
    """FormatError naming the first file of ``man["files"]`` that is missing or whose size or
    sha256 differs (models saved before the checksums: only estimators.joblib must exist)."""
    files = man.get("files")
    if files is None:
        files = {"estimators.joblib": {}}
    if not isinstance(files, dict):
        raise FormatError(f"{d / 'manifest.json'}: 'files' is not an object; {DAMAGED_MODEL_HINT}")
    for name, want in sorted(files.items()):
        f = d / name
        if not f.is_file():
            raise FormatError(f"{f}: model file missing; {DAMAGED_MODEL_HINT}")
        if not isinstance(want, dict) or not want:
            continue
        size = f.stat().st_size
        if "bytes" in want and size != want["bytes"]:
            raise FormatError(
                f"{f}: damaged model file ({size} bytes, the manifest says {want['bytes']}); "
                f"{DAMAGED_MODEL_HINT}"
            )
        if "sha256" in want and _file_sha256(f) != want["sha256"]:
            raise FormatError(
                f"{f}: damaged model file (sha256 differs from the manifest's); "
                f"{DAMAGED_MODEL_HINT}"
            )


def _on_frames(
    values: np.ndarray, where: list[tuple[int, np.ndarray]], episodes: list[EpisodeData]
) -> list[np.ndarray]:
    """Rows gathered from the episodes (``where``: episode index, frame indices per block,
    in gathering order) back on each episode's frame axis (F,), NaN elsewhere."""
    out = [np.full(len(ep.raw), np.nan) for ep in episodes]
    pos = 0
    for ei, idx in where:
        out[ei][idx] = values[pos : pos + idx.size]
        pos += idx.size
    return out


def _colour_gaps(episodes: list[EpisodeData]) -> tuple[int, int]:
    """(preprocessed training frames without a colour row, preprocessed training frames),
    from the first colour row on (the frames before the hand-tracking reference have none,
    by design)."""
    missing = marked = 0
    for ep in episodes:
        cm, geom = ep.raw.colour_map, ep.raw.geometry
        if cm is None:
            continue
        have = np.flatnonzero(np.isfinite(cm[:, 0]))
        first = int(have[0]) if have.size else len(cm)
        for a, b in ep.train:
            a = max(a, first)
            if a >= b:
                continue
            has_marker = np.isfinite(geom[a:b, 0])
            marked += int(has_marker.sum())
            missing += int((has_marker & ~np.isfinite(cm[a:b, 0])).sum())
    return missing, marked


#: How long a grip must be held to count as sustained (``sustained_force_N``), s.
HOLD_S = 1.0


def sustained_force_N(
    force_N: np.ndarray, ranges: list[tuple[int, int]], fps: float, hold_s: float = HOLD_S
) -> float:
    """The largest force held for ``hold_s`` inside ``ranges``: the maximum over every window
    of that length of the window's smallest label (a window with a missing label does not
    count); 0 when no range is that long. Blanching lags force (0.3 s in the synthetic
    scene), so only sustained grips show the colour a strong grip settles at."""
    from scipy.ndimage import minimum_filter1d

    w = max(1, int(round(hold_s * fps)))
    best = 0.0
    for a, b in ranges:
        seg = np.asarray(force_N[a:b], float)
        if seg.size < w:
            continue
        seg = np.where(np.isfinite(seg), seg, -np.inf)
        lo = minimum_filter1d(seg, w, mode="constant", cval=-np.inf)
        best = max(best, float(lo.max()))
    return best


def _implausible_hands(ep: EpisodeData) -> tuple[int, int]:
    """(training frames marked with the hand check's failure, training frames)."""
    code = reason_code(HAND_IMPLAUSIBLE)
    n_bad = sum(int((ep.raw.reason[a:b] == code).sum()) for a, b in ep.train)
    return n_bad, sum(b - a for a, b in ep.train)


def _spatial_coverage(ep: EpisodeData) -> tuple[int, int]:
    """(training frames with skin in the fingertip ROI, training frames with a marker)."""
    n_roi = n_marked = 0
    for a, b in ep.train:
        marked = np.isfinite(ep.raw.geometry[a:b, 0])
        n_marked += int(marked.sum())
        n_roi += int((marked & ep.raw.ok_spatial[a:b]).sum())
    return n_roi, n_marked


def fit_force_model(
    episodes: list[EpisodeData],
    cfg: TrainConfig,
    *,
    on_progress: Callable[[str], None] | None = None,
) -> ForceModel:
    """Fit the whole estimator on the training ranges of ``episodes`` (never their tests)."""
    say = on_progress or (lambda _m: None)
    # the colour and temporal leads are chosen below among their candidates; rows are built
    # without them (a config passed back in from a fitted model must not add a lead twice)
    cfg = replace(cfg, colour_lead_frames=0, temporal_lead_frames=0)
    limits = learn_limits(episodes, cfg)
    per_ep_rows = [stream_rows(ep, ep.train, limits, cfg) for ep in episodes]
    common = {
        "candidates": cfg.candidates,
        "n_folds": cfg.n_folds,
        "guard": cfg.cv_guard_frames,
        "random_state": cfg.seed,
        "n_jobs": cfg.n_jobs,
    }

    def gather(key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
        Xl, yl, bl, where = [], [], [], []
        for ei, ep in enumerate(episodes):
            rows = per_ep_rows[ei]
            X = getattr(rows, "X_" + key)
            if X is None:
                continue
            y = getattr(rows, "y_" + key)
            for a, b in ep.train:
                m = np.isfinite(y[a:b]) & np.isfinite(X[a:b]).all(axis=1)
                Xl.append(X[a:b][m])
                yl.append(y[a:b][m])
                bl.append(np.full(m.sum(), len(bl)))
                where.append((ei, np.arange(a, b)[m]))
        return np.concatenate(Xl), np.concatenate(yl), np.concatenate(bl), where

    def choose_lead(
        key: str, leads: tuple[int, ...], title: str, tag: str, candidates: tuple[str, ...],
        digits: int, min_rows: int = 0,
    ) -> tuple[StreamModel, int, list, dict[str, float]]:
        """Fit the stream ``key`` ("t", "c") with its rows led by each of ``leads`` (shifted
        within runs, so the same rows for every lead), keep the lead with the lowest ensemble
        CV MSE and leave the rows led by it. Returns (model, lead, where, CV MSE by lead)."""
        unled = [getattr(r, "X_" + key) for r in per_ep_rows]

        def apply(lead: int) -> None:
            for ei, ep in enumerate(episodes):
                X = unled[ei]
                led = _lead(X, np.isfinite(X).all(axis=1), ep.train, lead) if lead else X
                setattr(per_ep_rows[ei], "X_" + key, led)

        cv: dict[str, float] = {}
        best: tuple[StreamModel, int, list] | None = None
        for lead in leads:
            apply(lead)
            X_, y_, b_, where = gather(key)
            if y_.size < min_rows:
                raise UsageError(
                    f"too few usable training frames ({y_.size} {tag}); record longer "
                    "sessions or check the episode's valid mask"
                )
            if best is None:
                say(f"{title}: {y_.size} frames x {X_.shape[1]} features")
            pre = f"{tag} (lead {lead}) " if len(leads) > 1 else f"{tag} "
            m = StreamModel(**{**common, "candidates": candidates}).fit(
                X_, y_, b_, on_progress=lambda msg, pre=pre: say(pre + msg)
            )
            del X_, y_, b_  # one copy of the rows at a time (the colour map's are wide)
            cv[str(lead)] = m.cv_mse_["ensemble"]
            if best is None or cv[str(lead)] < best[0].cv_mse_["ensemble"]:
                best = (m, lead, where)
        assert best is not None  # leads is never empty
        model, lead, where = best
        apply(lead)
        if len(cv) > 1:
            say(
                f"{title}: lead {lead} frames (CV MSE by lead: "
                + ", ".join(f"{k}: {v:.{digits}f}" for k, v in cv.items())
                + ")"
            )
        return model, lead, where, cv

    tm, best_t, where_t, t_lead_cv = choose_lead(
        "t", cfg.temporal_leads, "temporal stream", "temporal", cfg.candidates, 4, min_rows=100
    )
    cfg = replace(cfg, temporal_lead_frames=best_t)
    n_rows_t = sum(len(idx) for _, idx in where_t)
    oof_t = _on_frames(tm.oof_, where_t, episodes)
    n_base = per_ep_rows[0].X_s.shape[1]  # the spatial inputs before the temporal integrals
    if cfg.spatial_integral_tau_s:
        # stacking on the temporal stream's out-of-fold predictions (honest noise level)
        for ei, ep in enumerate(episodes):
            rows = per_ep_rows[ei]
            li = leaky_integrals(
                oof_t[ei], ep.train, ep.fps, cfg.spatial_integral_tau_s,
                backward=cfg.integral_backward,
            )
            rows.X_s = np.concatenate([rows.X_s, li], axis=1)
    cm = None
    if cfg.colour_map and all(r.X_c is not None for r in per_ep_rows):
        missing, marked = _colour_gaps(episodes)
        if missing:
            say(
                f"colour map: {missing} of {marked} preprocessed training frames have no "
                "colour row (the back of the hand was not tracked)"
                + (
                    "; keep the back of the hand in view behind the fingertips"
                    if missing > 0.2 * marked
                    else ""
                )
            )
        capped = sorted({ep.fps for ep in episodes if cfg.colour_filter(ep.fps).cutoff_hz
                         < (cfg.colour_cutoff_hz or cfg.cutoff_hz)})
        if capped:
            say(
                f"colour map: the cut-off of {cfg.colour_cutoff_hz:g} Hz is above 0.4 of the "
                f"frame rate at {', '.join(f'{f:.4g}' for f in capped)} fps; those cells are "
                f"low-passed at {', '.join(f'{0.4 * f:.3g}' for f in capped)} Hz"
            )
        cm, best_lead, where_c, lead_cv = choose_lead(
            "c", cfg.colour_leads, "colour map", "colour map", cfg.colour_candidates, 3
        )
        cfg = replace(cfg, colour_lead_frames=best_lead)
        # stacking on the colour model's out-of-fold predictions (honest noise level)
        oof_c = _on_frames(cm.oof_, where_c, episodes)
        for ei, rows in enumerate(per_ep_rows):
            rows.X_s = np.concatenate([rows.X_s, oof_c[ei][:, None]], axis=1)
    for ep in episodes:
        n_bad, n_train = _implausible_hands(ep)
        if n_bad > 0.01 * n_train:
            say(
                f"{ep.name}: {n_bad} of {n_train} training frames are marked "
                f"'{HAND_IMPLAUSIBLE}' (no skin model kept the hand apart from the background "
                "there) and have no spatial estimate; a plainer, less skin-coloured desk or "
                "cover helps"
            )
        n_roi, n_marked = _spatial_coverage(ep)
        if n_marked and n_roi < 0.5 * n_marked:
            say(
                f"{ep.name}: only {n_roi} of {n_marked} training frames with a marker have skin "
                "in the fingertip ROI, so the spatial stream learns little from this episode "
                "(the skin model may have taken the desk or another skin-coloured surface for "
                "skin); keep skin-coloured surfaces away from the hand or cover them"
            )
    # sustained strong grips in the training rows (the colour of one needs time to settle)
    units = episodes[0].label_units
    labels = [np.where(ep.usable, ep.force_mean_N, np.nan) for ep in episodes]
    sustained = max(
        sustained_force_N(y, ep.train, ep.fps) for y, ep in zip(labels, episodes, strict=True)
    )
    peak = max(
        (
            float(np.nanmax(y[a:b]))
            for y, ep in zip(labels, episodes, strict=True)
            for a, b in ep.train
            if np.isfinite(y[a:b]).any()
        ),
        default=0.0,
    )
    if peak > 0 and sustained < 0.75 * peak:
        say(
            f"training rows: no grip above {sustained:.1f} {units} is held for {HOLD_S:g} s "
            f"(their peaks reach {peak:.1f} {units}); the skin's colour lags force, so a "
            "sustained strong grip will read low. Record a few holds of a few seconds near the "
            "top of the force range"
        )
    Xs_, ys_, bs_, where_s = gather("s")
    if ys_.size < 100:
        raise UsageError(
            f"too few usable training frames ({ys_.size} spatial); record longer "
            "sessions or check the episode's valid mask"
        )
    say(f"spatial stream: {ys_.size} frames x {Xs_.shape[1]} features")
    spatial_common = common
    if cm is not None and cfg.spatial_colour_estimate:
        # the colour estimate (the last spatial input) is one more ensemble candidate
        spatial_common = {**common, "candidates": (*cfg.candidates, "colour_estimate")}
    sp = StreamModel(**spatial_common).fit(
        Xs_, ys_, bs_, on_progress=lambda m: say(f"spatial {m}")
    )
    sp_alone = None
    n_int = per_ep_rows[0].X_s.shape[1] - n_base - (cm is not None)
    if n_int > 0:
        # the paper's spatial stream, for the report: the same inputs without the temporal
        # integrals (fitted on its own rows: those where the picture gave features)
        keep = np.r_[0:n_base, n_base + n_int : per_ep_rows[0].X_s.shape[1]]
        for rows in per_ep_rows:
            rows.X_a = rows.X_s[:, keep]
        Xa_, ya_, ba_, where_a = gather("a")
        say(f"spatial stream alone (no temporal integrals): {ya_.size} frames")
        sp_alone = StreamModel(**spatial_common).fit(
            Xa_, ya_, ba_, on_progress=lambda m: say(f"spatial alone {m}")
        )
        del Xa_
    # out-of-fold spatial predictions back on the frame axis, per training range
    oof_s = _on_frames(sp.oof_, where_s, episodes)
    if cfg.kalman_input == "spatial" and sp_alone is not None:
        oof_s = _on_frames(sp_alone.oof_, where_a, episodes)
    label_range = cfg.label_range_N
    if label_range is None:
        label_range = float(np.ptp(ys_)) or 1.0
    scale = (label_range / ADC_FULL_SCALE) ** 2
    fusion = KalmanFusion(
        scale=scale,
        n_iter=cfg.kalman_em_iter,
        use_em=cfg.kalman_em_iter > 0,
        method=cfg.kalman_fit,
        # offline, the fused estimate of a recorded video is the RTS smoother's
        select_smooth=cfg.filter_mode == "zero_phase",
    )
    # EM on the training range with the most frames where both streams have an out-of-fold
    # estimate (the filter must not integrate across range gaps)
    def both(r: tuple[int, int, int]) -> int:
        ei, a, b = r
        return int((np.isfinite(oof_s[ei][a:b]) & np.isfinite(oof_t[ei][a:b])).sum())

    ranges = [(ei, a, b) for ei, ep in enumerate(episodes) for a, b in ep.train]
    best = max(ranges, key=lambda r: (both(r), r[2] - r[1]))
    if both(best) < 3:
        raise UsageError(
            "no training range has frames with both a spatial and a temporal estimate, so the "
            "Kalman fusion cannot be fitted; check the messages above about the fingertip ROI"
        )
    ei, a, b = best
    rows = per_ep_rows[ei]
    fusion.fit(oof_s[ei][a:b], oof_t[ei][a:b], rows.y_s[a:b], rows.y_t[a:b])
    say(kalman_choice(fusion, units))
    info = {
        "training_data_sha256": training_hash(episodes),
        "training": {
            "episodes": [
                {
                    "name": ep.name,
                    "content_sha256": ep.content_sha256,
                    "train": [list(r) for r in ep.train],
                    # what rig predict compares a video with
                    "fps": ep.fps,
                    "width": ep.width,
                    "height": ep.height,
                }
                for ep in episodes
            ],
            "rows_spatial": int(ys_.size),
            "rows_temporal": n_rows_t,
            "label_range_N": label_range,
            "kalman_em_range": [ei, a, b],
            # the largest force the training rows hold for HOLD_S, and their largest label
            "sustained_force_N": sustained,
            "hold_s": HOLD_S,
            "peak_force_N": peak,
        },
        "label_units": episodes[0].label_units,
    }
    if cm is not None:
        info["colour_lead_cv_mse"] = lead_cv
    info["temporal_lead_cv_mse"] = t_lead_cv
    return ForceModel(cfg, limits, sp, tm, fusion, info, cm, sp_alone)


def kalman_choice(fusion: KalmanFusion, units: str = "N") -> str:
    """One line on the Kalman fit: the method used and, when ``auto`` compared two, the
    training-block MSE (in ``units`` squared) that decided."""
    note = selection_note(fusion.to_dict(), units)
    return f"Kalman fusion: Q and R by {fusion.method_}" + (f" ({note})" if note else "")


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
    model = fit_force_model(eps, cfg, on_progress=on_message)
    model.info["split"] = str(Path(split_path).resolve())
    return model, model.save(out)
