"""The tiny hand-drawn scene of the estimator tests (``helpers.estimators.draw_scene``): checks.

``draw_scene(force_frac, ...)``: a grey desk with noise and a skin-hued box far from the hand,
a yellow anti-aliased marker at a sub-pixel position, a palm towards +X and two fingertips
above and below the marker; with force the fingertips move towards the middle line and
blanch (paler, less saturated).
"""

from __future__ import annotations

import numpy as np
from helpers.estimators import draw_scene


def test_draw_scene_is_deterministic() -> None:
    a = draw_scene(0.3, seed=4)
    b = draw_scene(0.3, seed=4)
    assert a.shape == (240, 320, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert not np.array_equal(a, draw_scene(0.9, seed=4))
