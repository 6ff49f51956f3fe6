"""Temporal stream features: 2-D histograms of rectified, sign-ruled dense optical flow.

For each pair of consecutive frames (k-1, k):

1. Both frames are resampled onto the same normalised grid, using frame k-1's similarity
   transform (``u_range`` x ``v_range`` at ``px_per_unit``): the hand region only, at a reduced
   resolution, so flow vectors come out directly in normalised units per frame, rotated into
   the paper's frame (X from marker 1 towards marker 2).
2. Dense optical flow between them: OpenCV DIS (default, preset ``dis_preset``) or Farneback.
3. Skin mask (frame k-1's hand) zeroes everything else; the mean flow of the skin pixels is
   subtracted ("rectified" flow: cancels the hand's rigid drift).
4. Polar coordinates; the paper's sign rule: the magnitude is negated if
   ``(y - c_y) * angle > 0`` (c_y = 0: the central marker lies on the X axis), so a vector
   pointing towards the middle line (a clench) is positive.
5. A fine 2-D histogram: ``dir_bins`` equal direction bins over (-pi, pi] x fine signed
   magnitude bins (symmetric, geometric spacing from ``fine_min`` to ``fine_max`` units/frame).
   Cached per episode. ``learn_temporal_limits`` picks the signed-magnitude limits that hold
   ``coverage`` (95 %) of the *training* vectors; ``temporal_features`` re-bins the fine
   histogram into ``mag_bins`` bins between those limits (vectors outside are dropped, as
   with ``numpy.histogram``'s range) and divides by the number of vectors -> (F, 100).

Frame k's features describe the motion from k-1 to k, so its label is f_k - f_{k-1}.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from dataset.errors import UsageError, check_choice
from dataset.jsonutil import dataclass_dict
from estimators.preprocess import FrameGeometry
from estimators.resample import Pyramid, warp_to_norm

FLOW_METHODS = ("dis", "farneback")
DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass(frozen=True, kw_only=True)
class TemporalParams:
    """Flow and histogram parameters."""

    # flow algorithm: "dis" (OpenCV DIS) or "farneback"
    method: str = "dis"
    # DIS preset: ultrafast, fast or medium. fast: a quarter of medium's cost, with the same
    # accuracy on the demo sessions (docs/results.md, 2026-12-22: the DIS preset)
    dis_preset: str = "fast"
    # hand region in normalised units (marker 1 at 0, marker 2 at u = 2)
    u_range: tuple[float, float] = (-0.6, 2.0)
    v_range: tuple[float, float] = (-1.1, 1.1)
    # resampling density for the flow, px per normalised unit (sets the flow resolution)
    px_per_unit: float = 80.0
    # histogram: direction bins over the full circle x signed magnitude bins
    dir_bins: int = 10
    mag_bins: int = 10
    # fraction of training vectors inside the learned magnitude limits
    coverage: float = 0.95
    # fine signed-magnitude binning of the cache, normalised units per frame
    fine_min: float = 1e-4
    fine_max: float = 0.5
    fine_half_bins: int = 96

    def __post_init__(self) -> None:
        check_choice("features.temporal.method", (self.method,), FLOW_METHODS)
        problems = []
        if self.dis_preset not in DIS_PRESETS:
            problems.append(
                f"dis_preset must be one of {tuple(DIS_PRESETS)}, got {self.dis_preset!r}"
            )
        if self.dir_bins < 1 or self.mag_bins < 2:
            problems.append(
                f"need dir_bins >= 1 and mag_bins >= 2, got {self.dir_bins}, {self.mag_bins}"
            )
        if not 0.5 < self.coverage <= 1:
            problems.append(f"coverage must be in (0.5, 1], got {self.coverage}")
        if not 0 < self.fine_min < self.fine_max:
            problems.append("need 0 < fine_min < fine_max")
        if self.px_per_unit < 8:
            problems.append(f"px_per_unit must be >= 8, got {self.px_per_unit}")
        if problems:
            raise UsageError("; ".join(problems))

    @property
    def n_features(self) -> int:
        return self.dir_bins * self.mag_bins

    def fine_edges(self) -> np.ndarray:
        """Fine signed-magnitude bin edges (2 * fine_half_bins + 2,), first/last are +-inf."""
        pos = np.geomspace(self.fine_min, self.fine_max, self.fine_half_bins)
        return np.concatenate([[-np.inf], -pos[::-1], pos, [np.inf]])

    @property
    def n_fine(self) -> int:
        return self.dir_bins * (2 * self.fine_half_bins + 1)

    def to_dict(self) -> dict:
        return dataclass_dict(self)


def sign_rule(
    y: np.ndarray, angle: np.ndarray, magnitude: np.ndarray, c_y: float = 0.0
) -> np.ndarray:
    """The paper's signed magnitude: ``-m`` if ``(y - c_y) * angle > 0`` else ``m``.

    ``angle = atan2(v_y, v_x)`` in (-pi, pi] in the same frame as ``y``: a vector pointing
    towards the line y = c_y (a clench) keeps a positive magnitude.
    """
    return np.where((np.asarray(y) - c_y) * np.asarray(angle) > 0, -magnitude, magnitude)


def flow_histogram_fine(
    flow: np.ndarray, y: np.ndarray, mask: np.ndarray, params: TemporalParams
) -> np.ndarray:
    """Fine 2-D histogram (dir_bins * (2 * fine_half_bins + 1),) of a flow field.

    ``flow`` (H, W, 2) in normalised units per frame, ``y`` (H, W) the normalised y of every
    pixel, ``mask`` (H, W) bool. Rectifies (subtracts the masked mean), applies the sign rule.
    """
    idx = np.flatnonzero(mask)  # np.take on flat indices: several times faster than flow[mask]
    n_m = 2 * params.fine_half_bins + 1
    if idx.size == 0:
        return np.zeros(params.dir_bins * n_m, np.int64)
    vec = np.take(flow.reshape(-1, 2), idx, axis=0)
    # one contiguous array per component: numpy reduces an (N, 2) array along axis 0 many
    # times slower than a column alone
    vx, vy = vec[:, 0].astype(np.float64), vec[:, 1].astype(np.float64)
    vx -= vx.mean()  # rectified flow
    vy -= vy.mean()
    ang = np.arctan2(vy, vx)
    mag = np.hypot(vx, vy)
    mag[np.take(np.ravel(y), idx) * ang > 0] *= -1  # the sign rule (c_y = 0), as sign_rule
    d = ((ang + np.pi) / (2 * np.pi) * params.dir_bins).astype(np.intp)
    np.clip(d, 0, params.dir_bins - 1, out=d)
    m = _fine_bins(mag, params)
    d *= n_m
    d += m
    return np.bincount(d, minlength=params.dir_bins * n_m).astype(np.int64)


@functools.lru_cache(maxsize=8)
def _fine_edges(params: TemporalParams) -> np.ndarray:
    """``params.fine_edges()``, computed once per parameter set."""
    return params.fine_edges()


def _fine_bins(mag: np.ndarray, params: TemporalParams) -> np.ndarray:
    """The fine signed-magnitude bin of every value: ``searchsorted(fine_edges, mag,
    "right") - 1`` clipped to the bins, in half the time. The edges are geometric, so a
    logarithm places each value within a bin of its own; two comparisons with the edges
    around that guess then make it exact (values on an edge included)."""
    edges, half = _fine_edges(params), params.fine_half_bins
    if not np.isfinite(mag).all():
        return np.clip(np.searchsorted(edges, mag, side="right") - 1, 0, 2 * half)
    step = np.log(params.fine_max / params.fine_min) / (half - 1)
    with np.errstate(divide="ignore"):
        j = np.floor((np.log(np.abs(mag)) - np.log(params.fine_min)) / step)
    np.clip(j, -1, half - 1, out=j)
    k = j.astype(np.intp)  # pos[k] <= |mag| < pos[k + 1], roughly (pos: the positive edges)
    i = np.where(mag >= 0, half + 1 + k, half - 1 - k)
    for _ in range(2):  # edges[i] <= mag < edges[i + 1]
        i -= mag < edges[i]
        i += mag >= edges[i + 1]
    return i


class FlowComputer:
    """Dense flow between two grayscale images (uint8, same shape) -> (H, W, 2) float32 px."""

    def __init__(self, params: TemporalParams) -> None:
        self.params = params
        self._dis = None
        if params.method == "dis":
            self._dis = cv2.DISOpticalFlow_create(DIS_PRESETS[params.dis_preset])

    def __call__(self, prev: np.ndarray, cur: np.ndarray) -> np.ndarray:
        if self._dis is not None:
            return self._dis.calc(prev, cur, None)
        return cv2.calcOpticalFlowFarneback(prev, cur, None, 0.5, 3, 15, 3, 5, 1.2, 0)


class TemporalFineExtractor:
    """Streaming fine flow histograms: ``push(frame, geom)`` for every frame, in order.

    Returns the fine histogram of the pair (previous frame, this frame), or ``None`` when this
    or the previous frame failed preprocessing (or this is the first frame).
    """

    def __init__(self, params: TemporalParams) -> None:
        self.params = params
        self.flow = FlowComputer(params)
        self._prev: tuple[np.ndarray, np.ndarray, FrameGeometry] | None = None
        p = params
        w = max(1, round((p.u_range[1] - p.u_range[0]) * p.px_per_unit))
        h = max(1, round((p.v_range[1] - p.v_range[0]) * p.px_per_unit))
        self._y = np.repeat(p.v_range[0] + (np.arange(h)[:, None] + 0.5) / p.px_per_unit, w, 1)

    def reset(self) -> None:
        self._prev = None

    def _warp(
        self, frame: np.ndarray, geom: FrameGeometry, pyramid: Pyramid | None
    ) -> np.ndarray:
        p = self.params
        img = warp_to_norm(
            frame, geom, u_range=p.u_range, v_range=p.v_range, px_per_unit=p.px_per_unit,
            pyramid=pyramid,
        )
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)

    @property
    def prev_geometry(self) -> FrameGeometry | None:
        """The previous frame's geometry (this frame is also resampled with it)."""
        return None if self._prev is None else self._prev[2]

    def push(
        self, frame_bgr: np.ndarray, geom: FrameGeometry, pyramid: Pyramid | None = None
    ) -> np.ndarray | None:
        """``pyramid``: optionally a shared ``Pyramid`` of this frame."""
        p = self.params
        if not geom.ok:
            self._prev = None
            return None
        out = None
        if self._prev is not None:
            prev_gray, prev_mask, prev_geom = self._prev
            cur_gray = self._warp(frame_bgr, prev_geom, pyramid)
            flow = self.flow(prev_gray, cur_gray) / p.px_per_unit
            out = flow_histogram_fine(flow, self._y, prev_mask, p)
        mask = (
            warp_to_norm(
                geom.skin,
                geom,
                u_range=p.u_range,
                v_range=p.v_range,
                px_per_unit=p.px_per_unit,
                image_scale=geom.work_scale,
                nearest=True,
            )
            > 0
        )
        self._prev = (self._warp(frame_bgr, geom, pyramid), mask, geom)
        return out


def learn_temporal_limits(fine_train: np.ndarray, params: TemporalParams) -> np.ndarray:
    """Signed-magnitude limits (2,) [lo, hi] holding ``coverage`` of the training vectors.

    ``fine_train`` (F_train, n_fine): fine histograms of *training frames only*. The central
    ``coverage`` interval (equal tails), interpolated linearly inside a fine bin.
    """
    fine_train = np.asarray(fine_train, float)
    n_m = 2 * params.fine_half_bins + 1
    if fine_train.ndim != 2 or fine_train.shape[1] != params.n_fine:
        raise UsageError(
            f"fine flow histograms must be (F, {params.n_fine}), got {fine_train.shape}"
        )
    counts = fine_train.reshape(-1, params.dir_bins, n_m).sum(axis=(0, 1))
    tot = counts.sum()
    if tot <= 0:
        raise UsageError("no flow vectors on the hand in any training frame")
    edges = params.fine_edges().copy()
    edges[0], edges[-1] = 2 * edges[1] - edges[2], 2 * edges[-2] - edges[-3]
    cdf = np.concatenate([[0.0], np.cumsum(counts) / tot])
    tail = (1 - params.coverage) / 2
    lo = float(np.interp(tail, cdf, edges))
    hi = float(np.interp(1 - tail, cdf, edges))
    if not hi > lo:
        hi = lo + params.fine_min
    return np.array([lo, hi])


def _rebin_matrix(params: TemporalParams, limits: np.ndarray) -> np.ndarray:
    """(n_fine_mag, mag_bins): fraction of each fine bin inside each coarse bin."""
    edges = params.fine_edges().copy()
    edges[0], edges[-1] = 2 * edges[1] - edges[2], 2 * edges[-2] - edges[-3]
    coarse = np.linspace(limits[0], limits[1], params.mag_bins + 1)
    a, b = edges[:-1, None], edges[1:, None]
    overlap = np.clip(np.minimum(b, coarse[None, 1:]) - np.maximum(a, coarse[None, :-1]), 0, None)
    return overlap / (b - a)


def temporal_features(fine: np.ndarray, limits: np.ndarray, params: TemporalParams) -> np.ndarray:
    """Relative 2-D histograms (F, dir_bins * mag_bins) from fine ones (F, n_fine).

    Divided by the number of vectors of the frame (including those outside the limits);
    rows with no vector are NaN (failed temporal observation).
    """
    fine = np.atleast_2d(np.asarray(fine, float))
    n_m = 2 * params.fine_half_bins + 1
    f3 = fine.reshape(fine.shape[0], params.dir_bins, n_m)
    out = f3 @ _rebin_matrix(params, np.asarray(limits, float))  # (F, dir, mag)
    tot = f3.sum(axis=(1, 2))[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        res = np.where(tot > 0, out.reshape(fine.shape[0], -1) / tot, np.nan)
    return res
