"""Drawing primitives of the synthetic scene: sub-pixel anti-aliased shapes (OpenCV's fixed
point with 4 fractional bits), band-limited noise, blur, and the height-field shading (normals,
wrapped Lambert, Blinn specular) that the hand and the props are lit with.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

_SHIFT = 4
_ONE = 1 << _SHIFT


def ip(pt) -> tuple[int, int]:
    return (int(round(pt[0] * _ONE)), int(round(pt[1] * _ONE)))


def poly(img, pts, color, aa: bool = True) -> None:
    arr = np.round(np.asarray(pts, dtype=np.float64) * _ONE).astype(np.int32)
    cv2.fillPoly(img, [arr], color, cv2.LINE_AA if aa else cv2.LINE_8, _SHIFT)


def circle(img, c, r, color, thickness=-1) -> None:
    cv2.circle(img, ip(c), int(round(r * _ONE)), color, thickness, cv2.LINE_AA, _SHIFT)


def line(img, pts, color, thickness: float) -> None:
    arr = np.round(np.asarray(pts, dtype=np.float64) * _ONE).astype(np.int32)
    cv2.polylines(img, [arr], False, color, max(1, int(round(thickness))), cv2.LINE_AA, _SHIFT)


def noise(rng: np.random.Generator, h: int, w: int, cell: float) -> np.ndarray:
    """Smooth value noise, zero mean, unit-ish std, feature size ``cell`` px. (h,w) float32."""
    gh = max(2, int(math.ceil(h / max(cell, 1.0))) + 3)
    gw = max(2, int(math.ceil(w / max(cell, 1.0))) + 3)
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    big = cv2.resize(g, (int(gw * cell), int(gh * cell)) if cell > 1 else (w, h),
                     interpolation=cv2.INTER_CUBIC)
    return np.ascontiguousarray(big[:h, :w])


def fbm(rng, h, w, cell, octaves=4, gain=0.5) -> np.ndarray:
    out = np.zeros((h, w), np.float32)
    a, tot = 1.0, 0.0
    for _ in range(octaves):
        out += a * noise(rng, h, w, cell)
        tot += a * a
        a *= gain
        cell /= 2
    return out / math.sqrt(tot)


def blur(img, sigma: float):
    if sigma <= 0.05:
        return img
    return cv2.GaussianBlur(img, (0, 0), sigma)


def capsule_chain(mask, pts, radii, value=255) -> None:
    """Draw a chain of tapered capsules (circles joined by tangent quads) into ``mask``."""
    for i in range(len(pts) - 1):
        p, q = np.asarray(pts[i], float), np.asarray(pts[i + 1], float)
        rp, rq = radii[i], radii[i + 1]
        d = q - p
        L = float(np.hypot(*d))
        if L < 1e-6:
            continue
        u = d / L
        nrm = np.array([-u[1], u[0]])
        # tangent points of the outer tangents of two circles
        sa = (rp - rq) / L
        ca = math.sqrt(max(0.0, 1 - sa * sa))
        t1 = u * sa + nrm * ca
        t2 = u * sa - nrm * ca
        quad = [p + t1 * rp, q + t1 * rq, q + t2 * rq, p + t2 * rp]
        poly(mask, quad, value)
    for c, r in zip(pts, radii, strict=True):
        circle(mask, c, r, value)


def height_from_mask(mask_u8: np.ndarray, radius_px: float) -> np.ndarray:
    """Rounded height field (px) of a blob: a cylinder-like profile of the given radius."""
    binm = (mask_u8 > 127).astype(np.uint8)
    d = cv2.distanceTransform(binm, cv2.DIST_L2, 5)
    x = np.clip(d / max(radius_px, 1.0), 0.0, 1.0)
    h = np.sqrt(np.clip(1.0 - (1.0 - x) ** 2, 0.0, 1.0)) * radius_px
    return blur(h.astype(np.float32), max(0.6, radius_px * 0.08))


def normals(h: np.ndarray) -> np.ndarray:
    gx = cv2.Sobel(h, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(h, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    n = np.dstack([-gx, -gy, np.ones_like(h)])
    return n / np.linalg.norm(n, axis=2, keepdims=True)


def lambert(n: np.ndarray, light: np.ndarray, wrap: float = 0.0) -> np.ndarray:
    d = n @ light.astype(np.float32)
    return np.clip((d + wrap) / (1 + wrap), 0.0, 1.0)


def specular(n: np.ndarray, light: np.ndarray, power: float) -> np.ndarray:
    hv = light + np.array([0.0, 0.0, 1.0])
    hv = (hv / np.linalg.norm(hv)).astype(np.float32)
    return np.clip(n @ hv, 0.0, 1.0) ** power
