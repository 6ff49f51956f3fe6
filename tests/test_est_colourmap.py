"""Fingertip colour map: cells land where they should, light gains cancel, no marker = NaN."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from dataset.errors import UsageError
from estimators.colourmap import ColourMapExtractor, ColourMapParams, colour_features
from estimators.features import FeatureParams, extract_frames


def _frame(h: int, w: int, ppm: float, patch_mm: tuple[float, float] | None,
           rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """Grey textured frame, a 10 mm yellow marker at the centre, a red square (4 mm) at
    ``patch_mm`` (x, y) from the marker. Returns frame, marker centre, marker radius px."""
    img = np.full((h, w, 3), (90, 110, 120), np.uint8)
    img = cv2.add(img, rng.integers(0, 12, (h, w, 3), dtype=np.uint8))
    c = np.array([w / 2 - 0.5, h / 2 - 0.5])
    r = 5.0 * ppm
    cv2.circle(img, (int(round(c[0])), int(round(c[1]))), int(round(r)), (30, 220, 235), -1)
    if patch_mm is not None:
        x0 = c[0] + (patch_mm[0] - 2) * ppm
        y0 = c[1] + (patch_mm[1] - 2) * ppm
        cv2.rectangle(img, (int(round(x0)), int(round(y0))),
                      (int(round(x0 + 4 * ppm)), int(round(y0 + 4 * ppm))), (40, 40, 220), -1)
    return img, c, r


@pytest.mark.parametrize("ppm", [2.33, 7.0])
def test_a_patch_lands_in_its_cell_at_any_resolution(ppm: float) -> None:
    rng = np.random.default_rng(1)
    p = ColourMapParams(half_size_mm=(20.0, 20.0), cell_mm=2.0)
    rows, cols = p.grid
    assert (rows, cols) == (20, 20)
    h, w = int(60 * ppm), int(80 * ppm)
    img, c, r = _frame(h, w, ppm, (-13.0, 9.0), rng)
    cells = ColourMapExtractor(p).push(img, c, r).reshape(rows, cols, 3)
    red = cells[..., 2] - cells[..., 1]
    i, j = np.unravel_index(np.argmax(red), red.shape)
    # cell centres: -20 + (j + 0.5) * 2 mm
    assert -20 + (j + 0.5) * 2 == pytest.approx(-13.0, abs=1.01)
    assert -20 + (i + 0.5) * 2 == pytest.approx(9.0, abs=1.01)
    # the marker's cells are yellow, the patch does not leak far
    assert cells[rows // 2, cols // 2, 1] > 180
    assert red[rows // 2, 2] < 10 + 5  # background R - G is 10


def test_light_gains_cancel_in_the_features() -> None:
    rng = np.random.default_rng(2)
    p = ColourMapParams(half_size_mm=(20.0, 20.0), cell_mm=2.0)
    img, c, r = _frame(300, 400, 5.0, (8.0, -6.0), rng)
    gain = np.array([0.9, 1.05, 1.08])  # light level and colour temperature
    dim = np.clip(img.astype(np.float64) * gain, 0, 255).round().astype(np.uint8)
    a = ColourMapExtractor(p).push(img, c, r)
    b = ColourMapExtractor(p).push(dim, c, r)
    fa, fb = colour_features(np.stack([a, b]))
    assert np.abs(np.log(b + 1) - np.log(a + 1)).max() > 0.05  # the raw cells did change
    assert np.abs(fa - fb).max() < 0.02  # the features did not (8-bit rounding aside)


def test_scale_is_frozen_from_the_first_frames() -> None:
    p = ColourMapParams(scale_frames=3)
    ex = ColourMapExtractor(p)
    frame = np.zeros((200, 200, 3), np.uint8)
    for r in (10.0, 12.0, 11.0):
        ex.push(frame, np.array([100.0, 100.0]), r)
    assert ex.px_per_mm == pytest.approx(11.0 * 2 / 10)
    ex.push(frame, np.array([100.0, 100.0]), 30.0)  # a bad radius later changes nothing
    assert ex.px_per_mm == pytest.approx(2.2)


def test_no_marker_gives_nan_rows() -> None:
    rng = np.random.default_rng(3)
    img, _, _ = _frame(180, 320, 2.33, None, rng)
    blank = np.full_like(img, 100)
    res = extract_frames([img, blank, img], FeatureParams(), decode_thread=False)
    assert res.colour_map is not None
    assert res.colour_map.shape == (3, ColourMapParams().n_raw)
    assert np.isfinite(res.colour_map[0]).all() and np.isfinite(res.colour_map[2]).all()
    assert np.isnan(res.colour_map[1]).all()
    off = extract_frames([img], FeatureParams(colour=ColourMapParams(enabled=False)),
                         decode_thread=False)
    assert off.colour_map is None


def test_bad_parameters_are_refused() -> None:
    with pytest.raises(UsageError):
        ColourMapParams(cell_mm=0)
    with pytest.raises(UsageError):
        colour_features(np.zeros((2, 5)))
