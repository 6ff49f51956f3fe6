"""An episode whose fingertip ROI holds no skin (the skin model took a wooden desk for skin,
rig demo --seed 3): training says so, the Kalman fit uses a range where both streams exist,
and the spatial estimate falls back to the colour model's where the colour map has rows."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.estimators import assert_refused_as_old, synthetic_episode

from dataset.errors import UsageError
from estimators.features import RawFeatures
from estimators.train import EpisodeData, ForceModel, TrainConfig, fit_force_model

CFG = TrainConfig(candidates=("ridge",), n_folds=3, kalman_em_iter=2, colour_candidates=("pls8",))


def _no_roi_skin(ep: EpisodeData, a: int = 0, b: int | None = None) -> EpisodeData:
    """The same episode with empty fingertip-ROI histograms in frames [a, b)."""
    b = len(ep.raw) if b is None else b
    ok = ep.raw.ok_spatial.copy()
    sf = ep.raw.spatial_fine.copy()
    ok[a:b] = False
    sf[a:b] = 0
    r = ep.raw
    raw = RawFeatures(sf, r.temporal_fine, ok, r.ok_temporal, r.geometry, r.reason, r.colour_map)
    return EpisodeData(name=ep.name, fps=ep.fps, raw=raw, force_mean_N=ep.force_mean_N,
                       dforce_raw_N=ep.dforce_raw_N, usable=ep.usable, train=ep.train,
                       test=ep.test, content_sha256=ep.content_sha256)


@pytest.mark.slow
def test_an_episode_without_roi_skin_is_named_and_the_kalman_fit_avoids_it() -> None:
    big = synthetic_episode(1, 1400)
    big.train, big.test = [(0, 1000), (1200, 1400)], [(1060, 1140)]
    eps = [_no_roi_skin(big), synthetic_episode(2, 900)]
    eps[1].train, eps[1].test = [(0, 500), (700, 900)], [(540, 660)]
    said: list[str] = []
    model = fit_force_model(eps, CFG, on_progress=said.append)
    warn = [m for m in said if "fingertip ROI" in m]
    assert len(warn) == 1 and warn[0].startswith("ep1: only 0 of 1200 training frames")
    # the longest range (ep1 0..1000) has no spatial estimate: EM ran on ep2's 0..500
    assert model.info["training"]["kalman_em_range"] == [1, 0, 500]
    # an episode with skin in the ROI gets no message
    said.clear()
    fit_force_model([synthetic_episode(1, 1400), eps[1]], CFG, on_progress=said.append)
    assert not [m for m in said if "fingertip ROI" in m]


def test_no_roi_skin_anywhere_is_a_usage_error() -> None:
    eps = [synthetic_episode(1, 900), synthetic_episode(2, 900)]
    for ep in eps:
        ep.train, ep.test = [(0, 500), (700, 900)], [(540, 660)]
    with pytest.raises(UsageError, match="no skin pixels in the fingertip ROI"):
        fit_force_model([_no_roi_skin(ep) for ep in eps], CFG)


@pytest.mark.slow
def test_no_range_with_both_streams_is_a_usage_error() -> None:
    from dataclasses import replace

    eps = []
    for seed in (1, 2):
        ep = _no_roi_skin(synthetic_episode(seed, 900), 250)  # ROI skin only in frames 0..250
        ep.raw.ok_temporal[:250] = False  # ... where the flow failed
        ep.train, ep.test = [(0, 500), (700, 900)], [(540, 660)]
        eps.append(ep)
    cfg = replace(CFG, spatial_integral_tau_s=())  # no temporal inputs to the spatial stream
    with pytest.raises(UsageError, match="both a spatial and a temporal estimate"):
        fit_force_model(eps, cfg)


@pytest.mark.parametrize("fallback", [True, False])
@pytest.mark.slow
def test_spatial_estimate_falls_back_to_the_colour_model_without_roi_skin(
    fallback: bool, tmp_path
) -> None:
    eps = [synthetic_episode(1, 900), synthetic_episode(2, 900)]
    for ep in eps:
        ep.train, ep.test = [(0, 500), (700, 900)], [(540, 660)]
    from dataclasses import replace

    model = fit_force_model(eps, replace(CFG, spatial_colour_fallback=fallback))
    back = ForceModel.load(model.save(tmp_path / "m"))
    assert back.config.spatial_colour_fallback is fallback
    test = _no_roi_skin(eps[0], 580, 620)
    for m in (model, back):
        p = m.predict_episode(test, test.test)
        hole = np.zeros(len(test.raw), bool)
        hole[580:620] = True
        inside = slice(540, 660)
        assert np.isfinite(p["colour_N"][inside]).all()
        if fallback:
            assert np.array_equal(p["spatial_colour_only"], hole)
            assert np.allclose(p["spatial_N"][hole], p["colour_N"][hole])
            assert np.isfinite(p["fused_N"][inside]).all()
        else:
            assert not p["spatial_colour_only"].any()
            assert np.isnan(p["spatial_N"][hole]).all()
        # frames with skin in the ROI keep the full spatial model (finite, not flagged)
        rest = np.zeros(len(test.raw), bool)
        rest[inside] = True
        rest &= ~hole
        assert np.isfinite(p["spatial_N"][rest]).all() and not p["spatial_colour_only"][rest].any()


@pytest.mark.slow
def test_models_saved_before_the_fallback_are_refused(tmp_path) -> None:
    eps = [synthetic_episode(1, 900), synthetic_episode(2, 900)]
    for ep in eps:
        ep.train, ep.test = [(0, 500), (700, 900)], [(540, 660)]
    d = fit_force_model(eps, CFG).save(tmp_path / "m")
    assert ForceModel.load(d).config.spatial_colour_fallback is True
    assert_refused_as_old(d, lambda man: man["train_config"].pop("spatial_colour_fallback"))


@pytest.mark.slow
def test_the_report_says_how_many_scored_frames_used_the_fallback(tmp_path) -> None:
    from estimators.evaluate import evaluate_episode, write_report

    eps = [synthetic_episode(1, 900), synthetic_episode(2, 900)]
    for ep in eps:
        ep.train, ep.test = [(0, 500), (700, 900)], [(540, 660)]
    model = fit_force_model(eps, CFG)
    res = [evaluate_episode(model, _no_roi_skin(eps[0], 580, 620)), evaluate_episode(model, eps[1])]
    assert [r.spatial_colour_only for r in res] == [40, 0]
    write_report(res, model, tmp_path / "rep")
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "ep1: the spatial estimate of 40 of 120 scored frames is the colour model's" in md
    assert "ep2: the spatial estimate" not in md


@pytest.mark.slow
def test_frames_the_hand_check_marked_are_counted_in_training() -> None:
    from estimators.features import reason_code
    from estimators.preprocess import HAND_IMPLAUSIBLE

    ep = synthetic_episode(1, 1400)
    ep.train, ep.test = [(0, 1000), (1200, 1400)], [(1060, 1140)]
    other = synthetic_episode(2, 900)
    other.train, other.test = [(0, 500), (700, 900)], [(540, 660)]
    r = ep.raw
    reason, ok, geom = r.reason.copy(), r.ok_spatial.copy(), r.geometry.copy()
    code = reason_code(HAND_IMPLAUSIBLE)
    reason[100:160], ok[100:160], geom[100:160, 2:] = code, False, np.nan  # marker 1 kept
    reason[1070:1100] = code  # test frames do not count
    raw = RawFeatures(r.spatial_fine, r.temporal_fine, ok, r.ok_temporal, geom, reason,
                      r.colour_map)
    marked = EpisodeData(name=ep.name, fps=ep.fps, raw=raw, force_mean_N=ep.force_mean_N,
                         dforce_raw_N=ep.dforce_raw_N, usable=ep.usable, train=ep.train,
                         test=ep.test, content_sha256=ep.content_sha256)
    said: list[str] = []
    fit_force_model([marked, other], CFG, on_progress=said.append)
    warn = [m for m in said if HAND_IMPLAUSIBLE in m]
    assert len(warn) == 1 and warn[0].startswith("ep1: 60 of 1200 training frames are marked")
    said.clear()
    fit_force_model([ep, other], CFG, on_progress=said.append)
    assert not [m for m in said if HAND_IMPLAUSIBLE in m]
