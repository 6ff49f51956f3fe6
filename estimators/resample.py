"""Resampling a frame into the normalised hand frame (the similarity transform of the
markers), through one Gaussian pyramid per frame shared by every region that is resampled.
"""

from __future__ import annotations

import threading

import cv2
import numpy as np

from estimators.preprocess import FrameGeometry


class Pyramid:
    """Gaussian pyramid of one box of a frame, built lazily and shared by every resampling of
    that frame (the streams' ROIs all lie in the hand region: one ``pyrDown`` chain instead of
    one per ROI). Level ``k`` pixel (i, j) is centred on full-frame px
    ``(x0 + 2**k * j, y0 + 2**k * i)`` (``pyrDown`` centres output pixel i on input 2i)."""

    def __init__(self, frame: np.ndarray, box: tuple[int, int, int, int] | None = None) -> None:
        h, w = frame.shape[:2]
        x0, y0, x1, y1 = box if box is not None else (0, 0, w, h)
        self.x0, self.y0 = min(max(int(x0), 0), w), min(max(int(y0), 0), h)
        self.x1, self.y1 = max(min(int(x1), w), self.x0), max(min(int(y1), h), self.y0)
        self._frame_wh = (w, h)
        self._levels = [frame[self.y0 : self.y1, self.x0 : self.x1]]
        self._lock = threading.Lock()

    def covers(self, x0: float, y0: float, x1: float, y1: float) -> bool:
        """True if the full-frame box lies inside (an edge on the frame's border counts as
        open: resampling beyond the frame gives the same zeros either way)."""
        w, h = self._frame_wh
        if self.x1 - self.x0 < 16 or self.y1 - self.y0 < 16:
            return False
        return (
            (x0 >= self.x0 or self.x0 == 0)
            and (y0 >= self.y0 or self.y0 == 0)
            and (x1 <= self.x1 or self.x1 == w)
            and (y1 <= self.y1 or self.y1 == h)
        )

    def level(self, k: int) -> np.ndarray:
        if len(self._levels) <= k:
            with self._lock:  # the streams may read one pyramid from two threads
                while len(self._levels) <= k:
                    self._levels.append(cv2.pyrDown(self._levels[-1]))
        return self._levels[k]

    def warp(
        self, A: np.ndarray, size: tuple[int, int], ratio: float, *, border: int
    ) -> np.ndarray:
        """Bilinear resampling: output pixel (j, i) samples full-frame px ``A @ (j, i, 1)``;
        ``ratio`` is full-frame px per output px. Reads the pyramid level where that ratio
        drops below 2 (no aliasing, no more blur than needed)."""
        B = np.array(A, np.float64)
        B[:, 2] -= (self.x0, self.y0)
        k = 0
        while ratio >= 2.0 and min(self.level(k).shape[:2]) >= 16:
            k += 1
            ratio /= 2
        return cv2.warpAffine(
            self.level(k), B * 0.5**k, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=border,
        )


def pyramid_for(frame: np.ndarray, boxes: list[tuple[float, float, float, float]],
                pad_px: float = 16.0) -> Pyramid:
    """A ``Pyramid`` over the union of ``boxes`` (full-frame px), grown by ``pad_px``."""
    b = np.array(boxes, float)
    box = (int(np.floor(b[:, 0].min() - pad_px)), int(np.floor(b[:, 1].min() - pad_px)),
           int(np.ceil(b[:, 2].max() + pad_px)), int(np.ceil(b[:, 3].max() + pad_px)))
    return Pyramid(frame, box)


def norm_box(
    geom: FrameGeometry, u_range: tuple[float, float], v_range: tuple[float, float]
) -> tuple[float, float, float, float]:
    """Full-frame bounding box (x0, y0, x1, y1) of a normalised rectangle."""
    A = geom.norm_to_image()
    uv = np.array([[u, v, 1.0] for u in u_range for v in v_range])
    xy = uv @ A.T
    return (float(xy[:, 0].min()), float(xy[:, 1].min()), float(xy[:, 0].max()),
            float(xy[:, 1].max()))


def warp_to_norm(
    image: np.ndarray,
    geom: FrameGeometry,
    *,
    u_range: tuple[float, float],
    v_range: tuple[float, float],
    px_per_unit: float,
    image_scale: float = 1.0,
    nearest: bool = False,
    pyramid: Pyramid | None = None,
) -> np.ndarray:
    """Resample ``image`` onto a normalised-coordinate grid (the similarity transform).

    Output pixel (i, j) samples normalised point (u_range[0] + (j + 0.5) / px_per_unit,
    v_range[0] + (i + 0.5) / px_per_unit). ``image_scale`` is image px per full-frame px
    (the work scale for the work-resolution skin mask). When the grid is much coarser than
    the image, the image is first reduced with a Gaussian pyramid to avoid aliasing.
    """
    A = geom.norm_to_image().copy()  # norm -> full px
    A[:, :2] *= 1.0 / px_per_unit
    A[:, 2] += A[:, 0] * (u_range[0] * px_per_unit + 0.5) + A[:, 1] * (
        v_range[0] * px_per_unit + 0.5
    )
    # full px -> image px
    A = A * image_scale
    A[:, 2] += 0.5 * image_scale - 0.5
    out_w = max(1, round((u_range[1] - u_range[0]) * px_per_unit))
    out_h = max(1, round((v_range[1] - v_range[0]) * px_per_unit))
    src = image
    ratio = geom.scale_px * image_scale / px_per_unit  # image px per output px
    if pyramid is not None and not nearest and image_scale == 1.0:
        corners = np.array([[0, 0, 1], [out_w, 0, 1], [0, out_h, 1], [out_w, out_h, 1]], float)
        xy = corners @ A.T
        pad = 4 * max(ratio, 1)
        if pyramid.covers(xy[:, 0].min() - pad, xy[:, 1].min() - pad,
                          xy[:, 0].max() + pad, xy[:, 1].max() + pad):
            return pyramid.warp(A, (out_w, out_h), ratio, border=cv2.BORDER_CONSTANT)
    if not nearest:
        # crop the needed box first, then pyramid down
        corners = np.array([[0, 0, 1], [out_w, 0, 1], [0, out_h, 1], [out_w, out_h, 1]], float)
        xy = corners @ A.T
        pad = 4 * max(ratio, 1)
        x0 = int(max(np.floor(xy[:, 0].min() - pad), 0))
        y0 = int(max(np.floor(xy[:, 1].min() - pad), 0))
        x1 = int(min(np.ceil(xy[:, 0].max() + pad), image.shape[1]))
        y1 = int(min(np.ceil(xy[:, 1].max() + pad), image.shape[0]))
        if x1 - x0 < 2 or y1 - y0 < 2:
            return np.zeros((out_h, out_w) + image.shape[2:], image.dtype)
        src = image[y0:y1, x0:x1]
        A[:, 2] -= [x0, y0]
        while ratio >= 2.0 and min(src.shape[:2]) >= 8:
            src = cv2.pyrDown(src)
            A = A * 0.5
            # pyrDown: output pixel i is centred on input pixel 2i
            ratio /= 2
    flags = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.warpAffine(
        src, A, (out_w, out_h), flags=flags | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT
    )
