"""Fingertip colour map: a coarse grid of mean colours around the marker (not in the paper).

The paper's spatial stream summarises the fingertip ROI by relative HSV histograms, which
throw away *where* a colour is. Blanching, though, has a place: it starts at the contact pad
and spreads from there as force grows; and the compressed fingertip moves its outline by a
pixel or two towards the middle line. A grid of cell means keeps both. It is sampled in the
*tool frame*: centred on marker 1 (tracked per frame, so stand vibration is followed), axes
along the image axes turned by ``angle_deg`` (the rig's stand holds the tool; in the
synthetic scene and the documented set-up the tool is horizontal), scaled by the marker's
size (the median radius over the first ``scale_frames`` frames where it was found; the
camera does not move relative to the tool). Unlike the paper's normalised frame it does not
depend on the hand mask (whose centroid, marker 2, wanders by tens of pixels as the skin
model adapts), so a cell always looks at the same place on the tool.

Hand stabilisation (``stabilise``, on by default): the hand drifts and turns by a few pixels
while it holds the tool, which slides skin texture, creases and shading across the cells and
buries the blanching that changes a cell by a level or two. So the grid follows the hand's
rigid motion: the back of the hand (``track_box_mm``, well behind the fingertips, where force
hardly blanches or compresses the skin) is aligned to the same box in a reference frame by
OpenCV's ECC (``findTransformECC``, Euclidean: shift + rotation; run from rest and, where it
disagrees with that, from a phase correlation shift, the higher correlation kept, so a
frame's result does not depend on the frames before it), and the
grid, laid out around marker 1 in the reference frame, is carried by that motion. The
reference is the frame at which the mm scale is fixed; rows before it, and frames whose
alignment fails, are NaN (marked, never filled).

Two stages, like the other streams:

1. ``ColourMapExtractor.push(frame, marker)`` -> (n_cells * 3,) float32 mean B, G, R per cell
   (8-bit units), cached per episode. Nothing learned.
2. ``colour_features(raw)`` -> log(mean + 1) minus, per frame and channel, the mean over all
   cells: the light level and colour temperature (a gain per channel) cancel exactly.
   The training code then low-pass filters them, adds their changes (deltas) and fits a
   linear model (PLS) whose out-of-fold prediction is stacked into the spatial stream.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dataset.errors import UsageError
from dataset.jsonutil import dataclass_dict
from estimators.resample import Pyramid, pyramid_for


@dataclass(frozen=True, kw_only=True)
class ColourMapParams:
    """Grid of the fingertip colour map, in millimetres at the tool."""

    # off: no colour map is extracted or used
    enabled: bool = True
    # half width and half height of the grid around marker 1, mm
    half_size_mm: tuple[float, float] = (25.0, 25.0)
    # cell size, mm (1.75 mm: 4 px at 640x360, 12 px at 1920x1080)
    cell_mm: float = 1.75
    # diameter of the yellow marker, mm (cad/tweezers.scad: 10 mm)
    marker_diameter_mm: float = 10.0
    # direction of the tool axis in the image, degrees (0: horizontal, tip to the right)
    angle_deg: float = 0.0
    # the mm scale is the median marker radius over this many first frames with a marker
    scale_frames: int = 30
    # follow the hand's rigid motion (tracked on the back of the hand), see the module doc
    stabilise: bool = True
    # tracking box on the back of the hand: x0, y0, x1, y1 in mm from marker 1 in the tool
    # frame (x towards the tool's tip and the hand, y across the tool, image-down positive)
    track_box_mm: tuple[float, float, float, float] = (55.0, -35.0, 125.0, 40.0)
    # resolution the tracking runs at, px per mm (coarser images are left as they are)
    track_px_per_mm: float = 2.0

    def __post_init__(self) -> None:
        if not (self.cell_mm > 0 and min(self.half_size_mm) > 0):
            raise UsageError(
                f"colour map cell and size must be > 0 mm, got {self.cell_mm}, {self.half_size_mm}"
            )
        if self.marker_diameter_mm <= 0 or self.scale_frames < 1:
            raise UsageError("marker_diameter_mm must be > 0 and scale_frames >= 1")
        x0, y0, x1, y1 = self.track_box_mm
        if not (x1 > x0 and y1 > y0 and self.track_px_per_mm > 0):
            raise UsageError(
                f"track_box_mm must be x0 < x1, y0 < y1 and track_px_per_mm > 0, got "
                f"{self.track_box_mm}, {self.track_px_per_mm}"
            )

    @property
    def grid(self) -> tuple[int, int]:
        """(rows, cols) of the grid."""
        hx, hy = self.half_size_mm
        return (max(1, round(2 * hy / self.cell_mm)), max(1, round(2 * hx / self.cell_mm)))

    @property
    def n_raw(self) -> int:
        r, c = self.grid
        return 3 * r * c

    def to_dict(self) -> dict:
        return dataclass_dict(self)


class ColourMapExtractor:
    """Per-episode, stateful (the mm scale is fixed from the first frames)."""

    # These constants are code, not ColourMapParams: the feature cache's key does not see
    # them, so changing one needs a FEATURE_CODE_VERSION bump (estimators/features.py).

    #: samples per cell along each axis before averaging
    SUPER = 3

    #: ECC: at most this many iterations, stop when the warp changes by less than this
    ECC_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 1e-3)
    #: a phase correlation shift this close (px at the tracking resolution) to where ECC
    #: from rest moved the box centre is not tried as a second start
    AGREE_PX = 1.5
    #: the smallest tracking image side (px at the tracking resolution) worth aligning
    MIN_TRACK_PX = 24

    def __init__(self, params: ColourMapParams) -> None:
        self.params = params
        self.reset()

    def reset(self) -> None:
        self._radii: list[float] = []
        self._px_per_mm: float | None = None
        self._ref: _Reference | None = None

    @property
    def reference_center(self) -> np.ndarray | None:
        """Marker 1 in the hand-tracking reference frame (None before the reference)."""
        return None if self._ref is None else self._ref.center.copy()

    def fix_scale(self, px_per_mm: float) -> None:
        """Use this mm scale from now on (a worker that starts mid-video gets the scale the
        first frames gave)."""
        self._px_per_mm = float(px_per_mm)

    @property
    def px_per_mm(self) -> float | None:
        """The frozen scale (None until ``scale_frames`` markers were seen)."""
        return self._px_per_mm

    def scale_for(self, radius_px: float) -> float:
        """px per mm for a frame whose marker radius is ``radius_px`` (fixed after the first
        ``scale_frames`` such frames: their median)."""
        if self._px_per_mm is None:
            self._radii.append(radius_px)
            px = float(np.median(self._radii)) * 2 / self.params.marker_diameter_mm
            if len(self._radii) >= self.params.scale_frames:
                self._px_per_mm = px
            return px
        return self._px_per_mm

    def set_reference(self, frame_bgr: np.ndarray, center_px: np.ndarray) -> None:
        """Make ``frame_bgr`` (marker 1 at ``center_px``) the hand-tracking reference. Needs
        the mm scale (``fix_scale``, or ``scale_frames`` markers pushed)."""
        if self._px_per_mm is None:
            raise UsageError("the colour map's reference needs its mm scale first")
        p = self.params
        ppm = self._px_per_mm
        th = np.radians(p.angle_deg)
        c, s = np.cos(th), np.sin(th)
        x0, y0, x1, y1 = p.track_box_mm
        corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) * ppm
        pts = corners @ np.array([[c, s], [-s, c]]) + np.asarray(center_px, float)
        h, w = frame_bgr.shape[:2]
        lo, hi = np.floor(pts.min(0)), np.ceil(pts.max(0))
        bx0, bx1 = (int(np.clip(v, 0, w)) for v in (lo[0], hi[0]))
        by0, by1 = (int(np.clip(v, 0, h)) for v in (lo[1], hi[1]))
        f = min(1.0, p.track_px_per_mm / ppm)
        ref = _Reference(np.asarray(center_px, np.float64).copy(), (bx0, by0, bx1, by1), f)
        if min(bx1 - bx0, by1 - by0) * f < self.MIN_TRACK_PX:
            ref.template = None  # the box is (mostly) outside the picture: no tracking
        else:
            ref.template = ref.cut(frame_bgr)
            ref.window = cv2.createHanningWindow(ref.template.shape[::-1], cv2.CV_32F)
        self._ref = ref

    def track(self, frame_bgr: np.ndarray) -> np.ndarray | None:
        """The hand's rigid motion from the reference frame as a 2x3 affine on frame pixels
        (reference -> this frame), or None when the alignment fails."""
        ref = self._ref
        assert ref is not None
        if ref.template is None:
            return None
        img = ref.cut(frame_bgr)
        # ECC from rest, and from the whole-pixel phase correlation shift unless that shift
        # agrees with where the first alignment moved the box; the higher correlation wins.
        # Neither start is safe alone: with the hand turned by a few degrees the phase
        # correlation can peak 10-15 px away, and ECC from there settles in a wrong optimum
        # (a grid off by px for a frame: a force spike); a hand that moved further than ECC's
        # reach from rest needs the shift.
        (dx, dy), _ = cv2.phaseCorrelate(ref.template, img, ref.window)
        best_cc, warp = -np.inf, None
        for k, (sx, sy) in enumerate(((0, 0), (round(dx), round(dy)))):
            if k and ((sx, sy) == (0, 0) or (warp is not None
                                             and _agrees(warp, img.shape, dx, dy))):
                break
            start = np.array([[1, 0, sx], [0, 1, sy]], np.float32)
            try:
                cc, w = cv2.findTransformECC(
                    ref.template, img, start, cv2.MOTION_EUCLIDEAN, self.ECC_CRITERIA, None, 3
                )
            except cv2.error:  # did not converge
                continue
            if np.all(np.isfinite(w)) and cc > best_cc:
                best_cc, warp = cc, w
        if warp is None:
            return None
        # tracking-image coords -> frame px: x = o + u / f
        f = ref.scale
        o = np.array(ref.box[:2], np.float64)
        rot = warp[:, :2].astype(np.float64)
        motion = np.empty((2, 3))
        motion[:, :2] = rot
        motion[:, 2] = warp[:, 2] / f + o - rot @ o
        return motion if np.all(np.isfinite(motion)) else None

    def box_px(self, center_px: np.ndarray, radius_px: float) -> tuple[float, float, float, float]:
        """Full-frame bounding box of the grid (for a shared ``Pyramid``)."""
        ppm = self._px_per_mm or float(radius_px) * 2 / self.params.marker_diameter_mm
        r = float(np.hypot(*self.params.half_size_mm)) * ppm
        return (center_px[0] - r, center_px[1] - r, center_px[0] + r, center_px[1] + r)

    def push(self, frame_bgr: np.ndarray, center_px: np.ndarray | None,
             radius_px: float, pyramid: Pyramid | None = None) -> np.ndarray | None:
        """Mean B, G, R of every cell (row-major, channels last), or None without a marker,
        before the hand-tracking reference (``stabilise``) or when the hand's alignment fails.

        ``pyramid``: a ``Pyramid`` of this frame covering the grid (optional, faster)."""
        if center_px is None or not np.all(np.isfinite(center_px)) or not radius_px > 0:
            return None
        p = self.params
        ppm = self.scale_for(float(radius_px))
        motion = None
        if p.stabilise:
            if self._px_per_mm is None:
                return None  # before the reference frame
            if self._ref is None:
                self.set_reference(frame_bgr, center_px)
            assert self._ref is not None
            if self._ref.template is not None:
                motion = self.track(frame_bgr)
                if motion is None:
                    return None
                center_px = self._ref.center
        rows, cols = p.grid
        k = self.SUPER
        out_w, out_h = cols * k, rows * k
        step = p.cell_mm * ppm / k  # frame px per output sample
        th = np.radians(p.angle_deg)
        c, s = np.cos(th), np.sin(th)
        hx, hy = p.half_size_mm
        # output (j, i) -> frame: centre + R @ ((j + 0.5) * step - hx * ppm, ...)
        A = np.array(
            [[c * step, -s * step, 0.0], [s * step, c * step, 0.0]], np.float64
        )
        ox, oy = 0.5 * step - hx * ppm, 0.5 * step - hy * ppm
        A[0, 2] = center_px[0] + c * ox - s * oy
        A[1, 2] = center_px[1] + s * ox + c * oy
        if motion is not None:  # grid laid out in the reference frame, carried by the hand
            A = np.concatenate([motion[:, :2] @ A[:, :2], (motion[:, :2] @ A[:, 2:]
                                                           + motion[:, 2:])], axis=1)
            center_px = motion[:, :2] @ np.asarray(center_px) + motion[:, 2]
        box = self.box_px(center_px, radius_px)
        if pyramid is None or not pyramid.covers(*box):
            pyramid = pyramid_for(frame_bgr, [box], pad_px=8.0)
        fine = pyramid.warp(A, (out_w, out_h), step, border=cv2.BORDER_REPLICATE).astype(
            np.float32
        )
        cells = cv2.resize(fine, (cols, rows), interpolation=cv2.INTER_AREA)
        return cells.reshape(-1).astype(np.float32)


def _agrees(warp: np.ndarray, shape: tuple[int, ...], dx: float, dy: float) -> bool:
    """Whether ``warp`` (2x3, template -> image) moves the template's centre by the shift
    (dx, dy) to within ``ColourMapExtractor.AGREE_PX`` (ECC from that shift would land in the
    same place)."""
    c = np.array([(shape[1] - 1) / 2, (shape[0] - 1) / 2])
    moved = warp[:, :2].astype(np.float64) @ c + warp[:, 2] - c
    return bool(np.hypot(moved[0] - dx, moved[1] - dy) <= ColourMapExtractor.AGREE_PX)


class _Reference:
    """The hand-tracking reference: marker 1, the box (frame px) and its template."""

    def __init__(self, center: np.ndarray, box: tuple[int, int, int, int], scale: float):
        self.center = center
        self.box = box
        self.scale = scale
        self.template: np.ndarray | None = None
        self.window: np.ndarray | None = None

    def cut(self, frame_bgr: np.ndarray) -> np.ndarray:
        """The box of a frame as float32 grey at the tracking resolution."""
        x0, y0, x1, y1 = self.box
        g = cv2.cvtColor(frame_bgr[y0:y1, x0:x1], cv2.COLOR_BGR2GRAY).astype(np.float32)
        if self.scale < 1.0:
            g = cv2.resize(g, None, fx=self.scale, fy=self.scale, interpolation=cv2.INTER_AREA)
        return g


def colour_features(raw_rows: np.ndarray) -> np.ndarray:
    """(F, n_raw) cell means -> (F, n_raw) gain-free log colours (see the module docstring).

    Rows that are NaN (no marker) stay NaN.
    """
    x = np.asarray(raw_rows, np.float64)
    if x.ndim != 2 or x.shape[1] % 3:
        raise UsageError(f"colour map rows must be (F, 3 * cells), got {x.shape}")
    lg = np.log(x + 1.0).reshape(x.shape[0], -1, 3)
    lg -= lg.mean(axis=1, keepdims=True)
    return lg.reshape(x.shape[0], -1)
