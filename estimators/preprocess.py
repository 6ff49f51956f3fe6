"""General preprocessing of every frame: skin, markers, and the paper's similarity transform.

Per frame (``Preprocessor.process``):

1. A *work image*: the frame shrunk (``cv2.INTER_AREA``) to ``work_width_px`` wide. Skin and the
   coarse marker search run there; everything that needs detail goes back to the full frame.
2. Skin. Baseline = the paper's "threshold + morphology": fixed YCrCb thresholds
   (Cr 133..173, Cb 77..127 by default) followed by an opening and a closing. Adaptive (default):
   a Gaussian colour model in (Cr, Cb) *seeded* from the baseline pixels of the hand and kept
   per episode as an exponentially forgetting running estimate (time constant
   ``skin_adapt_frames``); a pixel is skin when its Mahalanobis distance to the model is below
   ``skin_maha``. The model only ever sees pixels (never labels) and only past frames, so it is
   what an online estimator can run too. In both cases the *hand* is the largest connected skin
   component close to the yellow marker; skin-hued clutter elsewhere is dropped.
   The hand check (``hand_check``, adaptive only): a hand mask that covers much of the hand
   disc's rim (it leaked into a skin-coloured desk) or is only a fingertip sends a search over
   seed splits and tighter thresholds, and the model found replaces the running one; a frame
   for which nothing passes is marked (``HAND_IMPLAUSIBLE``). The veto table (``hand_table``),
   learned from the hands that pass, vetoes the colours much more frequent in the rest of the
   hand disc than in the hand (a leak inside the disc, which the rim does not see).
   docs/results.md has the measurements.
3. Marker 1: the yellow marker, HSV threshold + opening, the roundest sufficiently large blob
   (fill ratio of its enclosing circle), then a sub-pixel centre on the full frame: the centroid
   of a soft "yellowness" weight, calibrated between the marker interior and its surroundings
   (anti-aliased edge pixels count by how yellow they are).
4. Marker 2: the centroid of the hand component. Central marker: the midpoint of 1 and 2.
5. The similarity transform: marker 1 -> (0, 0), X axis from marker 1 towards marker 2,
   |marker 1 - central marker| = 1 (so marker 2 is at (2, 0), the central marker at (1, 0)).

A frame where any step fails is returned with ``ok=False`` and a ``reason``; nothing is filled
in from neighbouring frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dataset.errors import UsageError
from dataset.jsonutil import dataclass_dict
from estimators.skin import SkinModel, chroma_index, gaussian_mask, robust_skin_gaussian

#: failure reason of a frame whose hand mask leaked into the background or is only a fingertip,
#: and for which no skin model passing the check was found
HAND_IMPLAUSIBLE = "hand mask leaks into the background or is too small"


@dataclass(frozen=True, kw_only=True)
class PreprocessParams:
    """Parameters of the general preprocessing (all pixel sizes at the work resolution)."""

    # width of the work image (skin, coarse marker search), px
    work_width_px: int = 480
    # baseline skin thresholds in YCrCb (OpenCV 8-bit scale), inclusive
    skin_cr: tuple[int, int] = (133, 173)
    skin_cb: tuple[int, int] = (77, 127)
    # morphology: elliptic kernel size (px) and iterations of opening and closing
    morph_kernel_px: int = 3
    morph_open_iter: int = 1
    morph_close_iter: int = 2
    # adaptive per-episode skin colour model on top of the baseline
    adaptive_skin: bool = True
    # Mahalanobis distance threshold of the adaptive model (chroma plane)
    skin_maha: float = 3.0
    # time constant of the running colour model, frames
    skin_adapt_frames: float = 60.0
    # a seed more than this many times as spread (covariance trace) as the model is ignored
    skin_max_var_ratio: float = 2.0
    # the seed is split in two materials when its two k-means clusters are more than this many
    # pooled standard deviations apart (0: never split)
    skin_split_sigma: float = 3.5
    # check every frame's hand mask (below) and, where it fails, search for a skin model that
    # passes: each seed split (this one and the fallbacks) at each Mahalanobis threshold (the
    # configured one and the fallbacks); the one whose hand leaks least is taken
    hand_check: bool = True
    skin_split_fallbacks: tuple[float, ...] = (2.5, 0.0)
    skin_maha_fallbacks: tuple[float, ...] = (2.5, 2.0)
    # a hand mask covering more than this fraction of the hand disc's rim (its edge and the
    # image border inside it) has leaked into the background (a desk of skin-like colour)
    hand_max_leak: float = 0.2
    # a model found by the search must pass a stricter leak (its hand teaches the table below)
    hand_search_max_leak: float = 0.1
    # a hand mask smaller than this many squared marker radii is a fingertip, not a hand
    hand_min_area_markers: float = 50.0
    # after a search, frames before the next one is allowed (a failing hand is marked meanwhile)
    hand_recheck_frames: int = 30
    # the veto table (with hand_check): learned from the first hand that passes the check and
    # then from every one, it vetoes the colours this many times more frequent in the rest of
    # the hand disc than in the hand; after a search found a model, the stricter ratio
    hand_table: bool = True
    hand_table_ratio: float = 4.0
    hand_table_ratio_found: float = 1.0
    # the hand is eroded, and the rest of the disc taken outside it dilated, by this kernel, px
    hand_table_margin_px: int = 7
    # yellow marker: hue range (OpenCV 0..179), minimum saturation and value (0..255)
    marker_hue: tuple[int, int] = (18, 40)
    marker_s_min: int = 110
    marker_v_min: int = 110
    # minimum blob area at the work resolution, px
    marker_min_area_px: int = 4
    # minimum fill ratio of the blob's enclosing circle (1 for a disc)
    marker_min_roundness: float = 0.6
    # the hand: skin within this many marker radii of marker 1 ("a region around the hand")
    hand_radius_markers: float = 30.0
    # seed ring of the adaptive model / fingertip zone, in marker radii from marker 1
    seed_ring_markers: tuple[float, float] = (1.8, 5.0)
    # minimum skin area of the hand at the work resolution, px
    hand_min_area_px: int = 200
    # minimum |marker 1 - central marker| in full-frame px for a usable transform
    min_scale_px: float = 8.0

    def __post_init__(self) -> None:
        problems = []
        if self.work_width_px < 64:
            problems.append(f"work_width_px must be >= 64, got {self.work_width_px}")
        for name in ("skin_cr", "skin_cb", "marker_hue"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi <= 255:
                problems.append(f"{name} must be 0 <= lo <= hi <= 255, got {(lo, hi)}")
        if self.skin_maha <= 0:
            problems.append(f"skin_maha must be > 0, got {self.skin_maha}")
        if not self.skin_max_var_ratio > 1:
            problems.append(f"skin_max_var_ratio must be > 1, got {self.skin_max_var_ratio}")
        if self.skin_adapt_frames < 1:
            problems.append(f"skin_adapt_frames must be >= 1, got {self.skin_adapt_frames}")
        if self.skin_split_sigma < 0:
            problems.append(f"skin_split_sigma must be >= 0, got {self.skin_split_sigma}")
        if any(v < 0 for v in self.skin_split_fallbacks):
            problems.append(f"skin_split_fallbacks must be >= 0, got {self.skin_split_fallbacks}")
        if any(v <= 0 for v in self.skin_maha_fallbacks):
            problems.append(f"skin_maha_fallbacks must be > 0, got {self.skin_maha_fallbacks}")
        for name in ("hand_max_leak", "hand_search_max_leak"):
            if not 0 < getattr(self, name) <= 1:
                problems.append(f"{name} must be in (0, 1], got {getattr(self, name)}")
        if self.hand_min_area_markers < 0:
            problems.append(
                f"hand_min_area_markers must be >= 0, got {self.hand_min_area_markers}"
            )
        for name in ("hand_table_ratio", "hand_table_ratio_found"):
            if not getattr(self, name) > 0:
                problems.append(f"{name} must be > 0, got {getattr(self, name)}")
        if self.hand_table_margin_px < 1:
            problems.append(f"hand_table_margin_px must be >= 1, got {self.hand_table_margin_px}")
        if self.hand_recheck_frames < 1:
            problems.append(f"hand_recheck_frames must be >= 1, got {self.hand_recheck_frames}")
        if not 0 < self.marker_min_roundness <= 1:
            problems.append(
                f"marker_min_roundness must be in (0, 1], got {self.marker_min_roundness}"
            )
        if problems:
            raise UsageError("; ".join(problems))

    def to_dict(self) -> dict:
        return dataclass_dict(self)


@dataclass(frozen=True)
class Marker:
    """A marker centre (x, y) in full-frame px and its radius in px."""

    center_px: np.ndarray
    radius_px: float


@dataclass(frozen=True)
class FrameGeometry:
    """Result of preprocessing one frame.

    ``m1_px``, ``m2_px``, ``c_px``: marker 1, marker 2, central marker (x, y), full-frame px.
    ``scale_px``: |m1 - c| in px (one normalised unit). ``angle_rad``: direction m1 -> m2 in the
    image. ``skin``: hand mask at the work resolution (uint8 0/1, H_w x W_w), ``work_scale``:
    work px per full-frame px. ``ok`` False with ``reason`` when the frame failed.
    """

    ok: bool
    reason: str
    m1_px: np.ndarray
    m2_px: np.ndarray
    scale_px: float
    angle_rad: float
    skin: np.ndarray | None
    work_scale: float
    # radius of marker 1 in full-frame px (NaN when no marker was found)
    marker_radius_px: float = float("nan")

    @property
    def c_px(self) -> np.ndarray:
        return 0.5 * (self.m1_px + self.m2_px)

    def norm_to_image(self) -> np.ndarray:
        """Affine (2, 3) mapping normalised (u, v) to full-frame (x, y) px."""
        ca, sa = np.cos(self.angle_rad), np.sin(self.angle_rad)
        s = self.scale_px
        return np.array([[s * ca, -s * sa, self.m1_px[0]], [s * sa, s * ca, self.m1_px[1]]])

    def image_to_norm(self, xy: np.ndarray) -> np.ndarray:
        """Full-frame px (N, 2) -> normalised (N, 2) (the paper's similarity transform)."""
        return similarity_to_norm(np.asarray(xy, float), self.m1_px, self.m2_px)


def _failed(reason: str, work_scale: float = 1.0, marker: Marker | None = None) -> FrameGeometry:
    """A failed frame; ``marker`` keeps marker 1 when it was found (the colour map needs only
    it), the transform stays NaN."""
    nan2 = np.full(2, np.nan)
    m1 = nan2 if marker is None else marker.center_px
    r = float("nan") if marker is None else float(marker.radius_px)
    return FrameGeometry(False, reason, m1, nan2, float("nan"), float("nan"), None, work_scale, r)


def similarity_to_norm(xy: np.ndarray, m1: np.ndarray, m2: np.ndarray) -> np.ndarray:
    """Map points (N, 2) to the paper's frame: m1 -> (0,0), X towards m2, |m1 - c| = 1."""
    d = np.asarray(m2, float) - np.asarray(m1, float)
    s = 0.5 * float(np.hypot(*d))
    if not s > 0:
        raise UsageError("markers 1 and 2 coincide; the similarity transform is undefined")
    ca, sa = d / (2 * s)
    rel = (np.asarray(xy, float) - m1) / s
    return np.column_stack([ca * rel[:, 0] + sa * rel[:, 1], -sa * rel[:, 0] + ca * rel[:, 1]])


def _kernel(size: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))


def skin_threshold(ycrcb: np.ndarray, params: PreprocessParams) -> np.ndarray:
    """The paper's baseline: fixed YCrCb threshold + opening + closing -> uint8 0/1 mask."""
    lo = np.array([0, params.skin_cr[0], params.skin_cb[0]], np.uint8)
    hi = np.array([255, params.skin_cr[1], params.skin_cb[1]], np.uint8)
    m = cv2.inRange(ycrcb, lo, hi)
    k = _kernel(params.morph_kernel_px)
    if params.morph_open_iter:
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k, iterations=params.morph_open_iter)
    if params.morph_close_iter:
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, k, iterations=params.morph_close_iter)
    return (m > 0).astype(np.uint8)


def yellow_mask(hsv: np.ndarray, params: PreprocessParams) -> np.ndarray:
    """Yellow marker threshold in HSV + opening -> uint8 0/1 mask."""
    lo = np.array([params.marker_hue[0], params.marker_s_min, params.marker_v_min], np.uint8)
    hi = np.array([params.marker_hue[1], 255, 255], np.uint8)
    m = cv2.inRange(hsv, lo, hi)
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, _kernel(3))
    return (m > 0).astype(np.uint8)


def _yellowness(bgr: np.ndarray) -> np.ndarray:
    b, g, r = (bgr[..., i].astype(np.float32) for i in range(3))
    return np.minimum(r, g) - b


def find_marker(
    frame_bgr: np.ndarray,
    params: PreprocessParams,
    *,
    work_bgr: np.ndarray | None = None,
    near: Marker | None = None,
) -> Marker | None:
    """Find the yellow round marker; ``None`` if there is no round yellow blob.

    ``frame_bgr`` is the full frame (H, W, 3) uint8; ``work_bgr`` optionally the same frame
    already shrunk to the work resolution. Returns the sub-pixel centre in full-frame px.
    """
    h, w = frame_bgr.shape[:2]
    if work_bgr is None:
        work_bgr = shrink(frame_bgr, params.work_width_px)
    ws = work_bgr.shape[1] / w
    ox = oy = 0
    if near is not None:  # a window around a previous position (tracking)
        half = int(near.radius_px * ws * 6 + 8)
        cx0, cy0 = (near.center_px + 0.5) * ws - 0.5
        ox, oy = max(int(cx0) - half, 0), max(int(cy0) - half, 0)
        work_bgr = work_bgr[oy : int(cy0) + half + 1, ox : int(cx0) + half + 1]
        if work_bgr.size == 0:
            return None
    m = yellow_mask(cv2.cvtColor(work_bgr, cv2.COLOR_BGR2HSV), params)
    n, lab, stats, cent = cv2.connectedComponentsWithStats(m, connectivity=8)
    best, best_score = None, 0.0
    for i in range(1, n):
        area = stats[i, cv2.CC_STAT_AREA]
        if area < params.marker_min_area_px:
            continue
        ys, xs = np.nonzero(
            lab[stats[i, 1] : stats[i, 1] + stats[i, 3], stats[i, 0] : stats[i, 0] + stats[i, 2]]
            == i
        )
        pts = np.column_stack([xs + stats[i, 0], ys + stats[i, 1]]).astype(np.float32)
        (_, _), rad = cv2.minEnclosingCircle(pts)
        roundness = area / (np.pi * max(rad, 0.5) ** 2)
        roundness = min(1.0, roundness * (1 + 1.0 / max(rad, 1.0)))  # small-blob pixel bias
        if roundness < params.marker_min_roundness:
            continue
        score = area * roundness
        if score > best_score:
            best, best_score = (cent[i], np.sqrt(area / np.pi)), score
    if best is None:
        return None
    (cx, cy), r_w = best
    cx, cy = cx + ox, cy + oy
    # refine on the full frame
    r = r_w / ws
    cx, cy = cx / ws + 0.5 / ws - 0.5, cy / ws + 0.5 / ws - 0.5  # work px centre -> full px
    pad = int(np.ceil(r * 1.6 + 3))
    x0, x1 = max(int(cx) - pad, 0), min(int(cx) + pad + 2, w)
    y0, y1 = max(int(cy) - pad, 0), min(int(cy) + pad + 2, h)
    roi = frame_bgr[y0:y1, x0:x1]
    if roi.size == 0:
        return None
    yl = _yellowness(roi)
    yy = np.arange(y0, y1, dtype=np.float32)[:, None]
    xx = np.arange(x0, x1, dtype=np.float32)[None, :]
    for _ in range(2):
        d = np.hypot(xx - cx, yy - cy)
        inner = d < max(r - 1.5, 0.75)
        ring = (d > r + 1.5) & (d < r + 3.5)
        if not inner.any() or not ring.any():
            return None
        y_in, y_bg = float(np.median(yl[inner])), float(np.median(yl[ring]))
        if y_in - y_bg < 10:
            return None
        wgt = np.clip((yl - y_bg) / (y_in - y_bg), 0.0, 1.0)
        wgt[d > r + 1.5] = 0.0
        tot = float(wgt.sum())
        if tot <= 0:
            return None
        cx, cy = float((wgt * xx).sum() / tot), float((wgt * yy).sum() / tot)
        r = float(np.sqrt(tot / np.pi))
    return Marker(np.array([cx, cy]), r)


def shrink(frame_bgr: np.ndarray, width_px: int) -> np.ndarray:
    """Shrink a frame to ``width_px`` wide with area averaging (never enlarges).

    Halves first while the frame stays at least ``width_px`` wide: OpenCV's area averaging by
    exactly 2 has a fast path that its factor 4 lacks (1080p to 480 px wide: 0.4 ms in two
    halvings against 2.2 ms in one step; the results differ by at most one level, from the
    rounding of the intermediate image)."""
    h, w = frame_bgr.shape[:2]
    if w <= width_px:
        return frame_bgr
    height = max(1, round(h * width_px / w))
    out = frame_bgr
    while out.shape[1] >= 2 * width_px and out.shape[1] % 2 == 0 and out.shape[0] % 2 == 0:
        out = cv2.resize(out, (out.shape[1] // 2, out.shape[0] // 2), interpolation=cv2.INTER_AREA)
    if out.shape[1] == width_px and out.shape[0] == height:
        return out
    return cv2.resize(out, (width_px, height), interpolation=cv2.INTER_AREA)


def disc_rim(disc: np.ndarray) -> np.ndarray:
    """The rim of a uint8 0/1 disc mask: its edge and the image border inside it, 2 px wide."""
    inner = cv2.erode(disc, _kernel(5), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return (disc > 0) & (inner == 0)


class Preprocessor:
    """Stateful per-episode preprocessing (the adaptive skin model lives here).

    Feed frames in video order with ``process(frame_bgr)``; call ``reset()`` between videos.
    """

    def __init__(self, params: PreprocessParams | None = None) -> None:
        self.params = params or PreprocessParams()
        self.skin_model: SkinModel
        self._last_marker: Marker | None = None
        self.reset()

    def reset(self) -> None:
        p = self.params
        self.skin_model = SkinModel(
            p.skin_adapt_frames, split_sigma=p.skin_split_sigma, max_var_ratio=p.skin_max_var_ratio
        )
        self._last_marker = None
        # frames since the last search for a skin model, searches, and how many replaced it
        self._since_search = p.hand_recheck_frames
        self.searches = 0
        self.replaced = 0
        # the veto table: normalised (Cr, Cb) histograms of the hand and of the rest of the
        # hand disc, and the ratio above which a colour is vetoed
        self._hist: list[np.ndarray] | None = None
        self._table: np.ndarray | None = None
        self._ratio = p.hand_table_ratio

    def table_state(self) -> dict | None:
        """The veto table's state (histograms, ratio, the seed split in use), or None before
        it is learned; ``set_table_state`` starts another Preprocessor from it (the parallel
        feature extraction hands the video's first table to the workers of later parts, so a
        part that starts while the plain model leaks does not learn the leak as skin)."""
        if self._hist is None:
            return None
        # copies: the running histograms are blended in place
        return {"fg": self._hist[0].copy(), "bg": self._hist[1].copy(), "ratio": self._ratio,
                "split_sigma": self.skin_model.split_sigma}

    def set_table_state(self, state: dict) -> None:
        """Start from a ``table_state()`` of another Preprocessor."""
        self._hist = [np.array(state["fg"], np.float32), np.array(state["bg"], np.float32)]
        self._ratio = float(state["ratio"])
        self.skin_model.split_sigma = float(state["split_sigma"])
        self._veto_from_hist()

    def _veto_from_hist(self) -> None:
        """The veto table from the histograms: a colour more than ``_ratio`` times as frequent
        in the background as in the hand is vetoed."""
        assert self._hist is not None
        self._table = (self._hist[1] <= self._ratio * self._hist[0]).astype(np.uint8).ravel()

    def _hand(
        self, mask: np.ndarray, m1_w: np.ndarray, r_w: float
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Union of skin components reaching the fingertip zone, within the hand disc."""
        p = self.params
        n, lab, stats, cent = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n <= 1:
            return None
        h, w = mask.shape
        # the fingertip zone, looked at in its bounding box only
        rz = p.seed_ring_markers[1] * r_w
        x0, x1 = max(int(m1_w[0] - rz), 0), min(int(m1_w[0] + rz) + 2, w)
        y0, y1 = max(int(m1_w[1] - rz), 0), min(int(m1_w[1] + rz) + 2, h)
        sub = lab[y0:y1, x0:x1]
        yy, xx = np.ogrid[y0:y1, x0:x1]
        zone = (xx - m1_w[0]) ** 2 + (yy - m1_w[1]) ** 2 <= rz**2
        touching = np.unique(sub[zone & (sub > 0)])
        keep = [i for i in touching if stats[i, cv2.CC_STAT_AREA] >= p.hand_min_area_px]
        if not keep:
            return None
        lut = np.zeros(n, np.uint8)
        lut[keep] = 1
        hand = lut[lab]
        # the hand's centroid: its components' centroids weighted by their areas
        area = stats[keep, cv2.CC_STAT_AREA].astype(np.float64)
        return hand, (cent[keep] * area[:, None]).sum(axis=0) / area.sum()

    def _clean(self, m: np.ndarray) -> np.ndarray:
        p = self.params
        k = _kernel(p.morph_kernel_px)
        if p.morph_open_iter:
            m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k, iterations=p.morph_open_iter)
        if p.morph_close_iter:
            m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, k, iterations=p.morph_close_iter)
        return m

    def _plausible(
        self, hand: tuple[np.ndarray, np.ndarray] | None, rim: np.ndarray, r_w: float,
        max_leak: float | None = None,
    ) -> bool:
        """A hand mask that neither leaks into the background nor is only a fingertip."""
        p = self.params
        max_leak = p.hand_max_leak if max_leak is None else max_leak
        if hand is None:
            return False
        mask = hand[0]
        if mask.sum() < p.hand_min_area_markers * r_w * r_w:
            return False
        return bool(rim.any()) and float(mask[rim].mean()) <= max_leak

    def _search(
        self, ycrcb: np.ndarray, disc: np.ndarray, rim: np.ndarray, seed: np.ndarray | None,
        m1_c: np.ndarray, r_w: float,
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Look for a skin model whose hand passes ``_plausible`` with the stricter
        ``hand_search_max_leak``: the Gaussian of this frame's seed under each seed split, at
        the configured Mahalanobis threshold and each tighter one. Of those that pass, the one
        whose hand leaks least (the first in that order on a tie) replaces the running model and
        teaches the table; None when none passes (the model is left as it was)."""
        p = self.params
        self.searches += 1
        if seed is None or seed.shape[0] < 20:
            return None
        fits: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        best = None
        for maha in (p.skin_maha, *p.skin_maha_fallbacks):
            for split in (p.skin_split_sigma, *p.skin_split_fallbacks):
                if split not in fits:
                    fits[split] = robust_skin_gaussian(seed, split)
                mu, cov = fits[split]
                m = self._clean(gaussian_mask(ycrcb, mu, cov, maha) & disc)
                hand = self._hand(m, m1_c, r_w)
                if hand is not None and self._plausible(hand, rim, r_w, p.hand_search_max_leak):
                    leak = float(hand[0][rim].mean())
                    if best is None or leak < best[0]:
                        best = (leak, split, hand)
        if best is None:
            return None
        _, split, hand = best
        self.skin_model.mean, self.skin_model.cov = fits[split]
        self.skin_model.split_sigma = split
        self.replaced += 1
        self._hist = None
        self._ratio = p.hand_table_ratio_found
        self._update_table(ycrcb, disc, hand[0])
        return hand

    def _update_table(self, ycrcb: np.ndarray, disc: np.ndarray, hand: np.ndarray) -> None:
        """Blend this frame's hand / background chroma histograms into the veto table (skin
        model's time constant): a colour whose normalised histogram is more than ``_ratio``
        times higher in the background than in the hand is vetoed; one seen in neither is
        left to the Gaussian."""
        p = self.params
        k = _kernel(p.hand_table_margin_px)
        fg = cv2.erode(hand, k)  # thin bridges into the desk and the edges are left out
        bg = disc & (cv2.dilate(hand, k) == 0)
        hists = []
        for m in (fg, bg):
            h = cv2.calcHist([ycrcb], [1, 2], m, [256, 256], [0, 256, 0, 256])
            h = cv2.GaussianBlur(h, (0, 0), 1.0)
            hists.append(h / max(float(h.sum()), 1.0))
        if self._hist is None:
            self._hist = hists
        else:
            a = 1.0 / p.skin_adapt_frames
            for o, n in zip(self._hist, hists, strict=True):  # o = (1 - a) * o + a * n
                o *= 1 - a
                n *= a
                o += n
        self._veto_from_hist()

    def process(self, frame_bgr: np.ndarray) -> FrameGeometry:
        """Preprocess one frame (H, W, 3) uint8 BGR -> ``FrameGeometry``."""
        p = self.params
        if frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3:
            raise UsageError(f"frames must be HxWx3 BGR, got shape {frame_bgr.shape}")
        h, w = frame_bgr.shape[:2]
        work = shrink(frame_bgr, p.work_width_px)
        ws = work.shape[1] / w
        marker = None
        if self._last_marker is not None:  # search near the last position first
            marker = find_marker(frame_bgr, p, work_bgr=work, near=self._last_marker)
        if marker is None:
            marker = find_marker(frame_bgr, p, work_bgr=work)
        self._last_marker = marker
        if marker is None:
            return _failed("marker not found", ws)
        m1_w = (marker.center_px + 0.5) * ws - 0.5
        r_w = max(marker.radius_px * ws, 1.0)
        hh, ww = work.shape[:2]
        # everything below runs on the bounding box of the hand disc only
        rad = p.hand_radius_markers * r_w
        x0, x1 = max(int(m1_w[0] - rad), 0), min(int(m1_w[0] + rad) + 2, ww)
        y0, y1 = max(int(m1_w[1] - rad), 0), min(int(m1_w[1] + rad) + 2, hh)
        m1_c = m1_w - [x0, y0]
        yy, xx = np.ogrid[0 : y1 - y0, 0 : x1 - x0]
        d2 = (xx - m1_c[0]) ** 2 + (yy - m1_c[1]) ** 2
        disc = (d2 <= rad**2).astype(np.uint8)
        ycrcb = cv2.cvtColor(work[y0:y1, x0:x1], cv2.COLOR_BGR2YCrCb)
        base = skin_threshold(ycrcb, p) & disc
        seed = None
        if p.adaptive_skin:
            ring = (d2 >= (p.seed_ring_markers[0] * r_w) ** 2) & (
                d2 <= (p.seed_ring_markers[1] * r_w) ** 2
            )
            seed = ycrcb[cv2.erode(base, _kernel(3)).astype(bool) & ring][:, 1:3].astype(
                np.float64
            )
            self.skin_model.update(seed)
        adaptive = p.adaptive_skin and self.skin_model.mean is not None
        if adaptive:
            idx = chroma_index(ycrcb)
            m = self.skin_model.mask(ycrcb, p.skin_maha, idx) & disc
            if self._table is not None:
                m &= self._table[idx]
            m = self._clean(m)
        else:
            m = base
        hand = self._hand(m, m1_c, r_w)
        implausible = False
        if adaptive and p.hand_check:
            rim = disc_rim(disc)
            self._since_search += 1
            if not self._plausible(hand, rim, r_w):
                found = None
                if self._since_search > p.hand_recheck_frames:
                    self._since_search = 0
                    found = self._search(ycrcb, disc, rim, seed, m1_c, r_w)
                if found is not None:
                    hand = found
                else:
                    implausible = hand is not None
            elif hand is not None and (p.hand_table or self._table is not None):
                self._update_table(ycrcb, disc, hand[0])
        if hand is None:
            return _failed("no hand skin near the marker", ws, marker)
        if implausible:
            return _failed(HAND_IMPLAUSIBLE, ws, marker)
        skin_c, c2_c = hand
        skin = np.zeros((hh, ww), np.uint8)
        skin[y0:y1, x0:x1] = skin_c
        c2_w = c2_c + [x0, y0]
        m2 = (np.asarray(c2_w, float) + 0.5) / ws - 0.5
        d = m2 - marker.center_px
        scale = 0.5 * float(np.hypot(*d))
        if scale < p.min_scale_px:
            return _failed("markers 1 and 2 too close", ws, marker)
        return FrameGeometry(
            True, "", marker.center_px, m2, scale, float(np.arctan2(d[1], d[0])), skin, ws,
            float(marker.radius_px),
        )


