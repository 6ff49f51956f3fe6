"""Spatial and temporal stream features: shapes, limits, the sign rule."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.estimators import draw_scene

from estimators import spatial, temporal
from estimators.preprocess import Preprocessor, PreprocessParams


def _geom(img: np.ndarray, pre: Preprocessor | None = None):
    pre = pre or Preprocessor(PreprocessParams(work_width_px=320))
    g = pre.process(img)
    assert g.ok, g.reason
    return g


def test_spatial_fine_and_features_shapes() -> None:
    sp = spatial.SpatialParams()
    fines = []
    for f in (0.0, 0.5, 1.0):
        img = draw_scene(f)
        fine = spatial.spatial_fine(img, _geom(img), sp)
        assert fine.shape == (692,)
        assert fine[:180].sum() == fine[180:436].sum() == fine[436:].sum() > 100
        fines.append(fine)
    fines = np.array(fines)
    limits = spatial.learn_spatial_limits(fines, sp)
    assert limits.shape == (3, 2) and np.all(limits[:, 1] >= limits[:, 0])
    feats = spatial.spatial_features(fines, limits, sp)
    assert feats.shape == (3, 60)
    for c in range(3):  # relative histograms: each channel sums to 1
        assert np.allclose(feats[:, 20 * c : 20 * (c + 1)].sum(axis=1), 1.0)
    # blanching changes the histogram
    assert np.abs(feats[0] - feats[2]).sum() > 0.2
    empty = spatial.spatial_features(np.zeros((1, 692)), limits, sp)
    assert np.isnan(empty).all()


def test_spatial_limits_hold_coverage() -> None:
    rng = np.random.default_rng(0)
    fine = np.zeros((50, 692))
    for row in fine:
        for off, n in ((0, 180), (180, 256), (436, 256)):
            v = np.clip(rng.normal(n / 2, n / 10, 500).astype(int), 0, n - 1)
            row[off : off + n] += np.bincount(v, minlength=n)
    sp = spatial.SpatialParams(coverage=0.9)
    lim = spatial.learn_spatial_limits(fine, sp)
    tot = fine.sum(axis=0)
    for c, (off, n) in enumerate(((0, 180), (180, 256), (436, 256))):
        inside = tot[off + lim[c, 0] : off + lim[c, 1] + 1].sum() / tot[off : off + n].sum()
        assert 0.88 < inside < 0.95


def _radial_field(clench: bool, n: int = 40) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fingertips above and below the X axis moving towards it (clench) or away."""
    v = np.linspace(-1, 1, n)
    yy = np.repeat(v[:, None], n, axis=1)
    flow = np.zeros((n, n, 2))
    s = -1.0 if clench else 1.0
    flow[..., 1] = s * 0.01 * np.sign(yy)  # towards (clench) or away from y = 0
    flow[..., 0] = 0.002  # common drift, removed by rectification
    mask = np.abs(yy) > 0.2
    return flow, yy, mask


@pytest.mark.parametrize("clench", [True, False])
def test_sign_rule_on_synthetic_field(clench: bool) -> None:
    flow, yy, mask = _radial_field(clench)
    vec = flow[mask] - flow[mask].mean(axis=0)
    ang = np.arctan2(vec[:, 1], vec[:, 0])
    signed = temporal.sign_rule(yy[mask], ang, np.hypot(vec[:, 0], vec[:, 1]))
    assert np.all(signed > 0) if clench else np.all(signed < 0)
    tp = temporal.TemporalParams()
    fine = temporal.flow_histogram_fine(flow, yy, mask, tp)
    assert fine.shape == (tp.n_fine,) and fine.sum() == mask.sum()
    mags = fine.reshape(tp.dir_bins, -1).sum(axis=0)
    centre = tp.fine_half_bins
    pos, neg = mags[centre + 1 :].sum(), mags[:centre].sum()
    assert (pos > 0.99 * fine.sum()) if clench else (neg > 0.99 * fine.sum())


def _plain_flow_histogram(flow, y, mask, tp):
    """The fine flow histogram written out plainly (the paper's steps one by one)."""
    vec = flow[mask].astype(np.float64)
    vec -= vec.mean(axis=0)
    ang = np.arctan2(vec[:, 1], vec[:, 0])
    mag = temporal.sign_rule(y[mask], ang, np.hypot(vec[:, 0], vec[:, 1]))
    n_m = 2 * tp.fine_half_bins + 1
    d = np.clip(((ang + np.pi) / (2 * np.pi) * tp.dir_bins).astype(int), 0, tp.dir_bins - 1)
    m = np.clip(np.searchsorted(tp.fine_edges(), mag, side="right") - 1, 0, n_m - 1)
    return np.bincount(d * n_m + m, minlength=tp.dir_bins * n_m)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_flow_histogram_equals_the_plain_formula(seed: int) -> None:
    # the fast histogram (flat indices, one array per component) counts every vector in the
    # same bin as the plain formula, on a random field of the flow grid's size
    rng = np.random.default_rng(seed)
    tp = temporal.TemporalParams()
    h, w = 176, 208
    flow = (rng.normal(size=(h, w, 2)) * 10.0 ** rng.uniform(-4, -0.5, (h, w, 1))).astype(
        np.float32
    )
    yy = np.repeat(tp.v_range[0] + (np.arange(h)[:, None] + 0.5) / tp.px_per_unit, w, 1)
    mask = rng.random((h, w)) < 0.45
    fine = temporal.flow_histogram_fine(flow, yy, mask, tp)
    assert fine.sum() == mask.sum()
    np.testing.assert_array_equal(fine, _plain_flow_histogram(flow, yy, mask, tp))
    empty = temporal.flow_histogram_fine(flow, yy, np.zeros_like(mask), tp)
    assert empty.shape == (tp.n_fine,) and not empty.any()


def test_sign_rule_formula() -> None:
    # the paper's equation, case by case
    y = np.array([1.0, 1.0, -1.0, -1.0, 0.0])
    a = np.array([-1.0, 1.0, 1.0, -1.0, 2.0])
    m = np.ones(5)
    assert temporal.sign_rule(y, a, m).tolist() == [1, -1, 1, -1, 1]


@pytest.mark.parametrize("method", ["dis", "farneback"])
def test_temporal_extractor_sees_clench_and_unclench(method: str) -> None:
    tp = temporal.TemporalParams(method=method, px_per_unit=40)
    pre = Preprocessor(PreprocessParams(work_width_px=320, adaptive_skin=False))

    def mean_signed(f0: float, f1: float) -> float:
        ex = temporal.TemporalFineExtractor(tp)
        out = None
        for f in (f0, f1):
            img = draw_scene(f, seed=1)
            out = ex.push(img, _geom(img, pre))
        assert out is not None and out.shape == (tp.n_fine,)
        edges = tp.fine_edges()
        centres = np.concatenate([[edges[1]], 0.5 * (edges[1:-2] + edges[2:-1]), [edges[-2]]])
        mags = out.reshape(tp.dir_bins, -1).sum(axis=0)
        return float((mags * centres).sum() / mags.sum())

    assert mean_signed(0.0, 0.3) > 0  # clench: fingertips towards the middle line
    assert mean_signed(0.3, 0.0) < 0  # unclench


def test_temporal_first_frame_and_failures_give_none() -> None:
    tp = temporal.TemporalParams(px_per_unit=40)
    pre = Preprocessor(PreprocessParams(work_width_px=320))
    ex = temporal.TemporalFineExtractor(tp)
    img = draw_scene(0.1)
    assert ex.push(img, pre.process(img)) is None  # no previous frame
    bad = pre.process(draw_scene(0.1, marker=False))
    assert ex.push(draw_scene(0.1, marker=False), bad) is None
    assert ex.push(img, pre.process(img)) is None  # previous one failed


def test_temporal_limits_and_features() -> None:
    tp = temporal.TemporalParams()
    rng = np.random.default_rng(1)
    n = 40
    yy = np.repeat(np.linspace(-1, 1, n)[:, None], n, axis=1)
    mask = np.ones((n, n), bool)
    fines = np.array(
        [
            temporal.flow_histogram_fine(rng.normal(0, 0.01, (n, n, 2)), yy, mask, tp)
            for _ in range(30)
        ]
    )
    lim = temporal.learn_temporal_limits(fines, tp)
    assert lim[0] < 0 < lim[1]
    feats = temporal.temporal_features(fines, lim, tp)
    assert feats.shape == (30, 100)
    frac_inside = feats.sum(axis=1)
    assert np.all(np.abs(frac_inside - 0.95) < 0.03)
    assert np.isnan(temporal.temporal_features(np.zeros((1, tp.n_fine)), lim, tp)).all()


def test_the_threaded_featurizer_gives_the_same_rows() -> None:
    # threads=2 (rig live) runs the flow beside the spatial stream and the colour map: every
    # row must be the one the plain featurizer gives, frame by frame
    from estimators.features import FeatureParams, FrameFeaturizer

    params = FeatureParams(preprocess=PreprocessParams(work_width_px=320))
    frames = [draw_scene(0.5 + 0.4 * np.sin(k / 3), m1=(120.3 + 0.3 * k, 121.7), seed=k)
              for k in range(12)]
    plain, threaded = FrameFeaturizer(params), FrameFeaturizer(params, threads=2)
    try:
        for k, f in enumerate(frames):
            a, b = plain.push(f), threaded.push(f)
            for x, y in zip(a, b, strict=True):
                np.testing.assert_array_equal(np.asarray(x, float), np.asarray(y, float),
                                              err_msg=f"frame {k}")
        assert a[3]  # the flow stream ran (ok_temporal) on the last frame
    finally:
        threaded.close()


def test_fine_magnitude_bins_equal_searchsorted() -> None:
    # the logarithmic guess and its correction give searchsorted's bin for every value,
    # values on an edge and next to it included
    tp = temporal.TemporalParams()
    edges = tp.fine_edges()
    rng = np.random.default_rng(0)
    inner = edges[1:-1]
    mag = np.concatenate([
        rng.normal(size=100_000) * 10.0 ** rng.uniform(-6, 0.5, 100_000),
        inner, np.nextafter(inner, np.inf), np.nextafter(inner, -np.inf),
        [0.0, -0.0, 1e-300, -1e-300, 50.0, -50.0],
    ])
    ref = np.clip(np.searchsorted(edges, mag, side="right") - 1, 0, 2 * tp.fine_half_bins)
    np.testing.assert_array_equal(temporal._fine_bins(mag, tp), ref)
    with_nan = np.array([np.nan, 0.01, -0.01])
    np.testing.assert_array_equal(
        temporal._fine_bins(with_nan, tp),
        np.clip(np.searchsorted(edges, with_nan, side="right") - 1, 0, 2 * tp.fine_half_bins))
