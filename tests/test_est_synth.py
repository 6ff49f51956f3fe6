"""A tiny hand-drawn scene for the estimator tests (no dependency on rig.sim), and its checks.

``draw_scene(force_frac, ...)``: a grey desk with noise and a skin-hued box far from the hand,
a yellow anti-aliased marker at a sub-pixel position, a palm towards +X and two fingertips
above and below the marker; with force the fingertips move towards the middle line and
blanch (paler, less saturated).
"""

from __future__ import annotations

import cv2
import numpy as np

SHIFT = 8
S = 1 << SHIFT


def _pt(p: np.ndarray) -> tuple[int, int]:
    return int(round(p[0] * S)), int(round(p[1] * S))


def draw_scene(
    force_frac: float,
    *,
    size: tuple[int, int] = (320, 240),
    m1: tuple[float, float] = (120.3, 121.7),
    angle_rad: float = 0.1,
    scale_px: float = 40.0,
    seed: int = 0,
    marker: bool = True,
    hand: bool = True,
) -> np.ndarray:
    """BGR uint8 frame (H, W, 3). ``force_frac`` in [0, 1]."""
    w, h = size
    rng = np.random.default_rng(seed)
    img = np.full((h, w, 3), (95, 105, 100), np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    img = cv2.add(img, ((xx // 8 + yy // 8) % 2 * 12).astype(np.uint8)[..., None].repeat(3, 2))
    img = cv2.add(img, rng.integers(0, 6, (h, w, 3), dtype=np.uint8))
    cv2.rectangle(img, (w - 40, 5), (w - 8, 30), (110, 140, 200), -1)  # skin-hued clutter
    m1v = np.asarray(m1, float)
    ex = np.array([np.cos(angle_rad), np.sin(angle_rad)])
    ey = np.array([-np.sin(angle_rad), np.cos(angle_rad)])
    deg = float(np.degrees(angle_rad))
    if hand:
        skin = (120, 150, 205)
        palm = m1v + 2.2 * scale_px * ex
        cv2.ellipse(
            img,
            _pt(palm),
            (int(1.1 * scale_px * S), int(0.9 * scale_px * S)),
            deg,
            0,
            360,
            skin,
            -1,
            cv2.LINE_AA,
            SHIFT,
        )
        tip_y = 0.42 - 0.12 * force_frac
        blanch = force_frac
        tip_col = tuple(int(c + blanch * d) for c, d in zip(skin, (55, 45, 20), strict=True))
        for side in (-1, 1):
            tip = m1v + side * tip_y * scale_px * ey + 0.05 * scale_px * ex
            base = m1v + side * 0.8 * scale_px * ey + 1.6 * scale_px * ex
            cv2.line(img, _pt(tip), _pt(base), skin, int(0.35 * scale_px), cv2.LINE_AA, SHIFT)
            cv2.ellipse(
                img,
                _pt(tip),
                (int(0.22 * scale_px * S), int(0.16 * scale_px * S)),
                deg,
                0,
                360,
                tip_col,
                -1,
                cv2.LINE_AA,
                SHIFT,
            )
            # a bit of texture on the finger so that flow has something to hold on to
            for k in range(6):
                p = tip + (0.1 * k) * scale_px * ex + side * 0.05 * k * scale_px * ey
                cv2.circle(
                    img, _pt(p), int(0.03 * scale_px * S), (100, 125, 185), -1, cv2.LINE_AA, SHIFT
                )
    if marker:
        cv2.circle(
            img, _pt(m1v), int(round(0.2 * scale_px * S)), (30, 215, 230), -1, cv2.LINE_AA, SHIFT
        )
    return img


def test_draw_scene_is_deterministic() -> None:
    a = draw_scene(0.3, seed=4)
    b = draw_scene(0.3, seed=4)
    assert a.shape == (240, 320, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert not np.array_equal(a, draw_scene(0.9, seed=4))
