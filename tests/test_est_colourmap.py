"""Fingertip colour map: cells land where they should, light gains cancel, no marker = NaN,
the grid follows the hand's rigid motion."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from helpers.estimators import assert_refused_as_old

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
    p = ColourMapParams(half_size_mm=(20.0, 20.0), cell_mm=2.0, stabilise=False)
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
    p = ColourMapParams(half_size_mm=(20.0, 20.0), cell_mm=2.0, stabilise=False)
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
    # scale_frames=1: the first frame fixes the scale and is the hand-tracking reference
    # (the tracking box lies outside this small picture: the grid stays in the tool frame)
    params = FeatureParams(colour=ColourMapParams(scale_frames=1))
    res = extract_frames([img, blank, img], params, decode_thread=False)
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


def _hand_scene(ppm: float, rng: np.random.Generator):
    """A textured 'hand' layer over a static desk, a fixed marker (the tool) and a red patch
    on the hand at (10, 6) mm from the marker. ``render(dx, dy, deg)`` moves the hand
    rigidly about the marker (px, degrees)."""
    h, w = int(130 * ppm), int(200 * ppm)
    c = np.array([45 * ppm, h / 2])
    desk = np.full((h, w, 3), (70, 80, 90), np.float32)
    tex = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 1.2 * ppm)
    tex = (tex - tex.mean()) / tex.std()
    hand = np.dstack([120 + 18 * tex, 140 + 18 * tex, 190 + 15 * tex]).astype(np.float32)
    alpha = np.zeros((h, w), np.float32)
    cv2.rectangle(alpha, (int(c[0] - 15 * ppm), int(c[1] - 50 * ppm)), (w, int(c[1] + 55 * ppm)),
                  1.0, -1)
    x0, y0 = c[0] + 8 * ppm, c[1] + 4 * ppm
    cv2.rectangle(hand, (int(x0), int(y0)), (int(x0 + 4 * ppm), int(y0 + 4 * ppm)),
                  (40, 40, 220), -1)

    def render(dx: float, dy: float, deg: float) -> np.ndarray:
        m = cv2.getRotationMatrix2D((float(c[0]), float(c[1])), -deg, 1.0)
        m[:, 2] += (dx, dy)
        hw = cv2.warpAffine(hand, m, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
        aw = cv2.warpAffine(alpha, m, (w, h), flags=cv2.INTER_LINEAR)[..., None]
        img = desk * (1 - aw) + hw * aw
        cv2.circle(img, (int(round(c[0])), int(round(c[1]))), int(round(5 * ppm)),
                   (30, 220, 235), -1)
        return np.clip(img + rng.normal(0, 1.0, img.shape), 0, 255).astype(np.uint8)

    return render, c, 5.0 * ppm


@pytest.mark.parametrize("stabilise", [True, False])
def test_the_grid_follows_the_hand(stabilise: bool) -> None:
    ppm = 3.0
    render, c, r = _hand_scene(ppm, np.random.default_rng(4))
    p = ColourMapParams(half_size_mm=(20.0, 20.0), cell_mm=2.0, scale_frames=1,
                        stabilise=stabilise)
    ex = ColourMapExtractor(p)
    rows, cols = p.grid
    moves = [(0.0, 0.0, 0.0), (4.0, -3.0, 0.0), (-3.5, 2.5, 2.0), (2.0, 4.0, -2.5)]
    peaks = []
    for dx, dy, deg in moves:
        frame = render(dx, dy, deg)
        cells = ex.push(frame, c, r).reshape(rows, cols, 3)
        red = cells[..., 2] - cells[..., 1]
        peaks.append(red[np.unravel_index(np.argmax(red), red.shape)])
        if stabilise:
            motion = ex.track(frame)
            assert motion is not None
            want = cv2.getRotationMatrix2D((float(c[0]), float(c[1])), -deg, 1.0)
            want[:, 2] += (dx, dy)
            # where the motion takes a point on the patch (px): within 0.15 px
            q = np.array([c[0] + 10 * ppm, c[1] + 6 * ppm, 1.0])
            assert np.abs(motion @ q - want @ q).max() < 0.15
        if len(peaks) == 1:
            first = cells
    drift = [np.abs(ex.push(render(*m), c, r).reshape(rows, cols, 3) - first)[..., 2].mean()
             for m in moves[1:]]
    if stabilise:
        # the patch keeps its cell and the cells keep their colour
        assert min(peaks) > 0.8 * max(peaks)
        assert max(drift) < 2.0
    else:  # a tool-frame grid sees the hand slide under it
        assert max(drift) > 4.0


def test_the_alignment_keeps_the_better_of_two_starts(monkeypatch) -> None:
    """The phase correlation of a turned hand can peak far from the true shift, and ECC
    started there settles in a wrong optimum: the start from rest keeps the alignment. A
    turn that carries the tracking box out of ECC's reach from rest needs the phase
    correlation's start."""
    ppm = 3.0
    render, c, r = _hand_scene(ppm, np.random.default_rng(6))
    ex = ColourMapExtractor(ColourMapParams(half_size_mm=(20.0, 20.0), cell_mm=2.0,
                                            scale_frames=1))
    ex.push(render(0.0, 0.0, 0.0), c, r)  # the reference
    q = np.array([c[0] + 10 * ppm, c[1] + 6 * ppm, 1.0])

    def error_px(move: tuple[float, float, float]) -> float:
        dx, dy, deg = move
        want = cv2.getRotationMatrix2D((float(c[0]), float(c[1])), -deg, 1.0)
        want[:, 2] += (dx, dy)
        motion = ex.track(render(*move))
        assert motion is not None
        return float(np.abs(motion @ q - want @ q).max())

    assert error_px((3.0, -2.0, 4.5)) < 0.15  # 13 px at the box: rest alone fails here
    phase = cv2.phaseCorrelate
    for shift in ((15.0, -12.0), (-15.0, 12.0), (9.0, 3.0)):
        monkeypatch.setattr(cv2, "phaseCorrelate", lambda *a, s=shift: (s, 0.05))
        assert error_px((0.5, -0.5, 0.3)) < 0.15, shift
    monkeypatch.setattr(cv2, "phaseCorrelate", phase)


def test_frames_before_the_reference_are_nan() -> None:
    render, c, r = _hand_scene(3.0, np.random.default_rng(5))
    ex = ColourMapExtractor(ColourMapParams(scale_frames=3))
    rows = [ex.push(render(0.0, 0.0, 0.0), c, r) for _ in range(4)]
    assert rows[0] is None and rows[1] is None  # the scale is not fixed yet
    assert rows[2] is not None and rows[3] is not None  # frame 2 is the reference
    np.testing.assert_allclose(ex.reference_center, c)
    with pytest.raises(UsageError):
        ColourMapExtractor(ColourMapParams()).set_reference(render(0, 0, 0), c)
    with pytest.raises(UsageError):
        ColourMapParams(track_box_mm=(50.0, 0.0, 40.0, 10.0))


def test_models_from_before_the_stabilisation_are_refused(tmp_path) -> None:
    new = FeatureParams()
    assert new.colour.stabilise
    d = new.to_dict()
    assert FeatureParams.from_dict(d) == new  # round trip
    del d["colour"]["stabilise"]  # a manifest written before the option existed
    assert_refused_as_old(
        tmp_path / "m", manifest={"schema": "gripforce.model", "feature_params": d}
    )
