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
from estimators.preprocess import Pyramid, pyramid_for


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

    def __post_init__(self) -> None:
        if not (self.cell_mm > 0 and min(self.half_size_mm) > 0):
            raise UsageError(
                f"colour map cell and size must be > 0 mm, got {self.cell_mm}, {self.half_size_mm}"
            )
        if self.marker_diameter_mm <= 0 or self.scale_frames < 1:
            raise UsageError("marker_diameter_mm must be > 0 and scale_frames >= 1")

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

    #: samples per cell along each axis before averaging
    SUPER = 3

    def __init__(self, params: ColourMapParams) -> None:
        self.params = params
        self._radii: list[float] = []
        self._px_per_mm: float | None = None

    def reset(self) -> None:
        self._radii = []
        self._px_per_mm = None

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

    def box_px(self, center_px: np.ndarray, radius_px: float) -> tuple[float, float, float, float]:
        """Full-frame bounding box of the grid (for a shared ``Pyramid``)."""
        ppm = self._px_per_mm or float(radius_px) * 2 / self.params.marker_diameter_mm
        r = float(np.hypot(*self.params.half_size_mm)) * ppm
        return (center_px[0] - r, center_px[1] - r, center_px[0] + r, center_px[1] + r)

    def push(self, frame_bgr: np.ndarray, center_px: np.ndarray | None,
             radius_px: float, pyramid: Pyramid | None = None) -> np.ndarray | None:
        """Mean B, G, R of every cell (row-major, channels last), or None without a marker.

        ``pyramid``: a ``Pyramid`` of this frame covering the grid (optional, faster)."""
        if center_px is None or not np.all(np.isfinite(center_px)) or not radius_px > 0:
            return None
        p = self.params
        ppm = self.scale_for(float(radius_px))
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
        box = self.box_px(center_px, radius_px)
        if pyramid is None or not pyramid.covers(*box):
            pyramid = pyramid_for(frame_bgr, [box], pad_px=8.0)
        fine = pyramid.warp(A, (out_w, out_h), step, border=cv2.BORDER_REPLICATE).astype(
            np.float32
        )
        cells = cv2.resize(fine, (cols, rows), interpolation=cv2.INTER_AREA)
        return cells.reshape(-1).astype(np.float32)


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
