"""Preprocessing: marker to < 1 px, skin and hand, similarity transform, failures marked."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from helpers.estimators import draw_scene

from dataset.errors import UsageError
from estimators.preprocess import (
    Preprocessor,
    PreprocessParams,
    find_marker,
    shrink,
    similarity_to_norm,
)
from estimators.resample import warp_to_norm


def test_marker_subpixel_on_rendered_circles() -> None:
    rng = np.random.default_rng(0)
    p = PreprocessParams(work_width_px=320)
    errs = []
    for _ in range(25):
        h, w = 360, 640
        img = np.full((h, w, 3), (90, 100, 110), np.uint8)
        img = cv2.add(img, rng.integers(0, 20, (h, w, 3), dtype=np.uint8))
        cx, cy, r = rng.uniform(100, 540), rng.uniform(80, 280), rng.uniform(5, 14)
        # skin touching the marker, and a yellow non-round distractor (a bar)
        cv2.ellipse(
            img,
            (int(cx + 2 * r), int(cy)),
            (int(4 * r), int(3 * r)),
            0,
            0,
            360,
            (120, 150, 210),
            -1,
        )
        cv2.rectangle(img, (10, 10), (90, 16), (30, 220, 235), -1)
        s = 256
        cv2.circle(
            img, (round(cx * s), round(cy * s)), round(r * s), (30, 220, 235), -1, cv2.LINE_AA, 8
        )
        m = find_marker(img, p)
        assert m is not None
        errs.append(np.hypot(*(m.center_px - [cx, cy])))
        assert m.radius_px == pytest.approx(r, abs=1.0)
    assert max(errs) < 1.0
    assert np.mean(errs) < 0.25


def test_no_marker_is_a_marked_failure() -> None:
    g = Preprocessor(PreprocessParams(work_width_px=320)).process(draw_scene(0.5, marker=False))
    assert not g.ok and "marker" in g.reason
    assert np.isnan(g.m1_px).all()
    g = Preprocessor(PreprocessParams(work_width_px=320)).process(draw_scene(0.5, hand=False))
    assert not g.ok and "skin" in g.reason


@pytest.mark.parametrize("adaptive", [False, True])
def test_hand_markers_and_transform(adaptive: bool) -> None:
    pre = Preprocessor(PreprocessParams(work_width_px=320, adaptive_skin=adaptive))
    m1 = (120.3, 121.7)
    for k in range(3):
        g = pre.process(draw_scene(0.2 * k, m1=m1, seed=k))
        assert g.ok, g.reason
        assert np.hypot(*(g.m1_px - m1)) < 1.0
        # marker 2 lies roughly towards the palm (angle 0.1 rad), clutter box ignored
        assert abs(g.angle_rad - 0.1) < 0.15
        assert 30 < g.scale_px < 60
        q = g.image_to_norm(np.stack([g.m1_px, g.m2_px, g.c_px]))
        assert np.allclose(q, [[0, 0], [2, 0], [1, 0]], atol=1e-9)
        assert g.skin is not None and g.skin.shape == (240, 320)
        assert g.skin[5:30, 280:312].sum() == 0  # skin-hued box is not the hand
        # marker 2 is the centroid of the hand mask's pixels (at the work resolution)
        ys, xs = np.nonzero(g.skin)
        c2 = (np.array([xs.mean(), ys.mean()]) + 0.5) / g.work_scale - 0.5
        assert np.allclose(g.m2_px, c2, rtol=0, atol=1e-9)


def test_similarity_transform_properties() -> None:
    m1, m2 = np.array([10.0, 20.0]), np.array([10.0, 60.0])  # marker 2 straight below
    q = similarity_to_norm(np.array([[10.0, 40.0], [30.0, 20.0]]), m1, m2)
    assert np.allclose(q, [[1, 0], [0, -1]])  # +x image is -Y in this frame
    with pytest.raises(UsageError):
        similarity_to_norm(np.zeros((1, 2)), m1, m1)


@pytest.mark.parametrize("ppu", [40.0, 20.0, 10.0])
def test_warp_to_norm_puts_points_where_they_belong(ppu: float) -> None:
    img = np.zeros((400, 600, 3), np.uint8)
    pre = Preprocessor(PreprocessParams(work_width_px=300))
    scene = draw_scene(0.0, size=(600, 400), m1=(200.0, 200.0), angle_rad=0.5, scale_px=60)
    g = pre.process(scene)
    assert g.ok
    target = np.array([[0.5, 0.3]])
    A = g.norm_to_image()
    xy = target[0] @ A[:, :2].T + A[:, 2]
    cv2.circle(
        img, (round(xy[0] * 16), round(xy[1] * 16)), 3 * 16, (255, 255, 255), -1, cv2.LINE_AA, 4
    )
    out = warp_to_norm(img, g, u_range=(-1, 1), v_range=(-1, 1), px_per_unit=ppu)
    gray = out[..., 0].astype(float)
    yy, xx = np.mgrid[0 : gray.shape[0], 0 : gray.shape[1]]
    cu = (gray * xx).sum() / gray.sum()
    cv = (gray * yy).sum() / gray.sum()
    u = -1 + (cu + 0.5) / ppu
    v = -1 + (cv + 0.5) / ppu
    assert abs(u - 0.5) < 0.15 / ppu
    assert abs(v - 0.3) < 0.15 / ppu


def test_shared_pyramid_resamples_like_the_per_roi_path() -> None:
    from estimators.resample import Pyramid, norm_box, pyramid_for

    rng = np.random.default_rng(5)
    img = cv2.GaussianBlur(rng.integers(0, 256, (1080, 1920, 3), dtype=np.uint8), (0, 0), 3)
    g = Preprocessor(PreprocessParams()).process(draw_scene(0.5))
    # a geometry scaled to the big frame: unit 260 px, turned by 0.1 rad
    from dataclasses import replace

    g = replace(g, m1_px=np.array([900.0, 520.0]), scale_px=260.0, angle_rad=0.1)
    kw = {"u_range": (-0.6, 2.0), "v_range": (-1.1, 1.1), "px_per_unit": 80.0}
    ref = warp_to_norm(img, g, **kw).astype(float)
    pyr = pyramid_for(img, [norm_box(g, kw["u_range"], kw["v_range"])], pad_px=32)
    assert pyr.covers(*norm_box(g, kw["u_range"], kw["v_range"]))
    out = warp_to_norm(img, g, pyramid=pyr, **kw).astype(float)
    # the same resampling up to 8-bit rounding of the pyramid levels (their sample grids
    # may sit one full-frame px apart: both crops start where they like), borders aside
    diff = np.abs(out - ref)[4:-4, 4:-4]
    assert diff.max() <= 3.0 and diff.mean() < 0.3
    # a pyramid that does not cover the ROI is not used (the result is still right)
    small = Pyramid(img, (0, 0, 100, 100))
    assert not small.covers(*norm_box(g, kw["u_range"], kw["v_range"]))
    assert np.array_equal(warp_to_norm(img, g, pyramid=small, **kw), ref.astype(np.uint8))


def test_skin_lookup_table_matches_the_per_pixel_distance() -> None:
    from estimators.skin import SkinModel

    rng = np.random.default_rng(6)
    sm = SkinModel(60)
    sm.update(np.column_stack([rng.normal(150, 6, 500), rng.normal(105, 4, 500)]))
    ycrcb = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    ycrcb[30:90, 40:120, 1] = rng.integers(135, 165, (60, 80))
    ycrcb[30:90, 40:120, 2] = rng.integers(95, 115, (60, 80))
    m = sm.mask(ycrcb, 3.0)
    x = ycrcb[..., 1:3].reshape(-1, 2).astype(np.float64) - sm.mean
    d2 = np.einsum("ni,ij,nj->n", x, np.linalg.inv(sm.cov), x).reshape(120, 160)
    clear = np.abs(d2 - 9.0) > 1e-3  # away from the boundary, float32 vs float64 agree
    assert m.dtype == np.uint8 and 100 < m.sum() < m.size
    assert np.array_equal(m[clear].astype(bool), (d2 < 9.0)[clear])


def test_skin_model_ignores_a_seed_spread_over_another_material() -> None:
    from estimators.skin import SkinModel

    rng = np.random.default_rng(7)

    def skin(n: int, mu=(150.0, 105.0)) -> np.ndarray:
        return np.column_stack([rng.normal(mu[0], 5, n), rng.normal(mu[1], 3, n)])

    sm = SkinModel(20)
    sm.update(skin(800))
    var0 = np.trace(sm.cov)
    # skin plus a wide, overlapping second material (a wooden desk)
    desk = np.column_stack([rng.normal(145, 14, 800), rng.normal(110, 8, 800)])
    for _ in range(30):
        sm.update(np.concatenate([skin(800), desk]))
    assert sm.skipped == 30 and np.trace(sm.cov) == pytest.approx(var0)
    # a slow, genuine change of the skin colour (light) is still followed
    for k in range(100):
        sm.update(skin(800, (150.0 + 0.05 * k, 105.0)))
    assert sm.skipped == 30 and sm.mean[0] > 152.5
    # without the gate the model widens
    wide = SkinModel(20, max_var_ratio=1e9)
    wide.update(skin(800))
    for _ in range(30):
        wide.update(np.concatenate([skin(800), desk]))
    assert np.trace(wide.cov) > 2 * var0


@pytest.mark.parametrize(("w", "h"), [(1920, 1080), (1280, 720), (640, 360), (960, 541)])
def test_shrink_in_halvings_matches_one_area_step(w: int, h: int) -> None:
    """The work image is area-averaged in halvings (OpenCV's fast path) where the size
    allows: the same size as one INTER_AREA step, and the same pixels within one level for
    exact factors of two (a smooth image: the difference is the intermediate rounding)."""
    rng = np.random.default_rng(w + h)
    img = cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (0, 0), 3)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)
    out = shrink(img, 480)
    ref = cv2.resize(img, (480, round(h * 480 / w)), interpolation=cv2.INTER_AREA)
    assert out.shape == ref.shape
    diff = np.abs(out.astype(int) - ref)
    if w % 480 == 0 and (w // 480) & (w // 480 - 1) == 0:
        assert diff.max() <= 1
    else:  # halved first (1280 -> 640 -> 480), or one step (640, odd height)
        assert diff.mean() < 1.0
    narrow = img[:, :400]
    assert shrink(narrow, 480) is narrow  # never enlarges
