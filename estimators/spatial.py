"""Spatial stream features: skin-masked relative HSV histograms of the fingertip region.

Two stages, so that the histogram limits can be learned from training frames only without a
second pass over the video:

1. ``spatial_fine(frame, geom, params)`` -> exact integer histograms of the skin pixels in the
   fingertip ROI: hue 180 values (OpenCV 0..179, rotated by ``hue_shift`` so that skin's reds
   do not wrap around), saturation 256, value 256 -> (692,) counts. Cached per episode.
2. ``learn_spatial_limits(fine_train)`` picks, per channel, the range holding the central
   ``coverage`` of the training skin pixels ("limits tuned to the significant range");
   ``spatial_features(fine, limits)`` re-bins into ``bins`` (20) equal bins per channel between
   the limits (values outside go to the end bins) and divides by the pixel count -> relative
   histograms, (F, 60).

The ROI is the rectangle ``roi_w x roi_h`` (0.68 x 0.82 normalised units) centred on marker 1
(plus ``roi_offset``), resampled at ``px_per_unit`` so it is rotation and scale invariant.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dataset.errors import UsageError
from dataset.jsonutil import dataclass_dict
from estimators.preprocess import FrameGeometry
from estimators.resample import Pyramid, warp_to_norm

N_FINE = (180, 256, 256)
N_FINE_TOTAL = sum(N_FINE)


@dataclass(frozen=True, kw_only=True)
class SpatialParams:
    """Fingertip ROI and histogram parameters."""

    # ROI size in normalised units (the paper: 0.68 wide along X, 0.82 high)
    roi_w: float = 0.68
    roi_h: float = 0.82
    # ROI centre relative to marker 1, normalised units
    roi_offset: tuple[float, float] = (0.0, 0.0)
    # resampling density of the ROI, px per normalised unit
    px_per_unit: float = 100.0
    # bins per channel
    bins: int = 20
    # fraction of training skin pixels inside the learned limits, per channel
    coverage: float = 0.99
    # hue rotation (OpenCV hue units) so that skin hues form one contiguous interval
    hue_shift: int = 30

    def __post_init__(self) -> None:
        if not (self.roi_w > 0 and self.roi_h > 0):
            raise UsageError(f"ROI size must be > 0, got {self.roi_w} x {self.roi_h}")
        if self.bins < 2:
            raise UsageError(f"bins must be >= 2, got {self.bins}")
        if not 0.5 < self.coverage <= 1:
            raise UsageError(f"coverage must be in (0.5, 1], got {self.coverage}")
        if self.px_per_unit < 10:
            raise UsageError(f"px_per_unit must be >= 10, got {self.px_per_unit}")

    @property
    def n_features(self) -> int:
        return 3 * self.bins

    def to_dict(self) -> dict:
        return dataclass_dict(self)


def roi_ranges(params: SpatialParams) -> tuple[tuple[float, float], tuple[float, float]]:
    """The ROI as (u_range, v_range) in normalised units."""
    u0, v0 = params.roi_offset
    return (
        (u0 - params.roi_w / 2, u0 + params.roi_w / 2),
        (v0 - params.roi_h / 2, v0 + params.roi_h / 2),
    )


def spatial_fine(
    frame_bgr: np.ndarray,
    geom: FrameGeometry,
    params: SpatialParams,
    pyramid: Pyramid | None = None,
) -> np.ndarray:
    """Exact H/S/V value counts of the hand's skin pixels in the fingertip ROI -> (692,) int64.

    ``geom`` must be an ``ok`` geometry from the same frame; ``pyramid`` optionally a shared
    ``Pyramid`` of the frame.
    """
    if not geom.ok or geom.skin is None:
        raise UsageError("spatial_fine needs a successfully preprocessed frame")
    u_r, v_r = roi_ranges(params)
    roi = warp_to_norm(
        frame_bgr, geom, u_range=u_r, v_range=v_r, px_per_unit=params.px_per_unit,
        pyramid=pyramid,
    )
    mask = warp_to_norm(
        geom.skin,
        geom,
        u_range=u_r,
        v_range=v_r,
        px_per_unit=params.px_per_unit,
        image_scale=geom.work_scale,
        nearest=True,
    )
    hsv = cv2.cvtColor(roi, cv2.COLOR_BGR2HSV)
    sel = mask > 0
    h = (hsv[..., 0][sel].astype(np.int64) + params.hue_shift) % 180
    s = hsv[..., 1][sel]
    v = hsv[..., 2][sel]
    return np.concatenate(
        [
            np.bincount(h, minlength=180),
            np.bincount(s, minlength=256),
            np.bincount(v, minlength=256),
        ]
    ).astype(np.int64)


def _split(fine: np.ndarray) -> list[np.ndarray]:
    a, b = N_FINE[0], N_FINE[0] + N_FINE[1]
    return [fine[..., :a], fine[..., a:b], fine[..., b:]]


def learn_spatial_limits(fine_train: np.ndarray, params: SpatialParams) -> np.ndarray:
    """Per-channel integer limits (3, 2) [lo, hi] holding ``coverage`` of the training pixels.

    ``fine_train`` (F_train, 692) are the fine counts of *training frames only*.
    """
    fine_train = np.asarray(fine_train)
    if fine_train.ndim != 2 or fine_train.shape[1] != N_FINE_TOTAL:
        raise UsageError(
            f"fine spatial histograms must be (F, {N_FINE_TOTAL}), got {fine_train.shape}"
        )
    tail = (1 - params.coverage) / 2
    limits = np.zeros((3, 2), np.int64)
    for c, counts in enumerate(_split(fine_train.sum(axis=0).astype(float))):
        tot = counts.sum()
        if tot <= 0:
            raise UsageError("no skin pixels in the fingertip ROI of any training frame")
        cdf = np.cumsum(counts) / tot
        lo = int(np.searchsorted(cdf, tail, side="right"))
        hi = int(np.searchsorted(cdf, 1 - tail, side="left"))
        hi = max(hi, lo + params.bins - 1)
        limits[c] = (lo, min(hi, len(counts) - 1))
    return limits


def _rebin_matrix(n_values: int, lo: int, hi: int, bins: int) -> np.ndarray:
    v = np.arange(n_values)
    width = (hi + 1 - lo) / bins
    idx = np.clip(np.floor((v - lo) / width).astype(int), 0, bins - 1)
    M = np.zeros((n_values, bins))
    M[v, idx] = 1.0
    return M


def spatial_features(fine: np.ndarray, limits: np.ndarray, params: SpatialParams) -> np.ndarray:
    """Relative histograms (F, 3 * bins) from fine counts (F, 692) and limits (3, 2).

    Rows with no skin pixel are NaN (a failed spatial observation).
    """
    fine = np.atleast_2d(np.asarray(fine, float))
    out = []
    for c, counts in enumerate(_split(fine)):
        M = _rebin_matrix(counts.shape[1], int(limits[c, 0]), int(limits[c, 1]), params.bins)
        tot = counts.sum(axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            out.append(np.where(tot > 0, (counts @ M) / tot, np.nan))
    return np.concatenate(out, axis=1)
