"""Split discipline: nothing of the test frames (features, labels, limits) reaches training."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.estimators import synthetic_episode

from estimators.colourmap import ColourMapParams
from estimators.features import FeatureParams, RawFeatures
from estimators.train import EpisodeData, TrainConfig, fit_force_model


def _poison(ep: EpisodeData, rng: np.random.Generator) -> EpisodeData:
    (a, b), = ep.test
    sf = ep.raw.spatial_fine.copy()
    tf = ep.raw.temporal_fine.copy()
    sf[a:b] = rng.integers(0, 1000, sf[a:b].shape)
    tf[a:b] = rng.integers(0, 1000, tf[a:b].shape)
    cm = ep.raw.colour_map.copy()
    cm[a:b] = rng.uniform(0, 255, cm[a:b].shape)
    raw = RawFeatures(sf, tf, ep.raw.ok_spatial, ep.raw.ok_temporal, ep.raw.geometry,
                      ep.raw.reason, cm)
    f = ep.force_mean_N.copy()
    d = ep.dforce_raw_N.copy()
    f[a:b] = 1e6
    d[a:b] = -1e6
    return EpisodeData(name=ep.name, fps=ep.fps, raw=raw, force_mean_N=f, dforce_raw_N=d,
                       usable=ep.usable, train=ep.train, test=ep.test,
                       content_sha256=ep.content_sha256)


@pytest.mark.slow
def test_poisoned_test_frames_leave_the_model_bit_identical() -> None:
    cfg = TrainConfig(features=FeatureParams(), candidates=("ridge", "knn"), n_folds=3,
                      kalman_em_iter=3)
    eps = [synthetic_episode(1), synthetic_episode(2)]
    rng = np.random.default_rng(9)
    clean = fit_force_model(eps, cfg)
    dirty = fit_force_model([_poison(ep, rng) for ep in eps], cfg)
    assert np.array_equal(clean.limits.spatial, dirty.limits.spatial)
    assert np.array_equal(clean.limits.temporal, dirty.limits.temporal)
    assert np.array_equal(clean.spatial.oof_, dirty.spatial.oof_)
    assert np.array_equal(clean.temporal.oof_, dirty.temporal.oof_)
    assert np.array_equal(clean.fusion.Q_, dirty.fusion.Q_)
    assert np.array_equal(clean.fusion.R_, dirty.fusion.R_)
    assert clean.spatial.weights_ == dirty.spatial.weights_
    assert clean.colour is not None and dirty.colour is not None
    assert np.array_equal(clean.colour.oof_, dirty.colour.oof_)
    # same predictions on the same (clean) inputs, train and test ranges alike
    for ep in eps:
        rngs = ep.train + ep.test
        pc, pd = clean.predict_episode(ep, rngs), dirty.predict_episode(ep, rngs)
        for k in pc:
            assert np.array_equal(pc[k], pd[k], equal_nan=True), k
    # and the model is not trivial: the spatial stream tracks force on the test block
    ep = eps[0]
    (a, b), = ep.test
    p = clean.predict_episode(ep, ep.test)
    r2 = 1 - np.mean((p["spatial_N"][a:b] - ep.force_mean_N[a:b]) ** 2) / np.var(
        ep.force_mean_N[a:b])
    assert r2 > 0.6  # (these synthetic features have no colour lag, the default lead costs a bit)
    # poisoning a *training* frame does change the model (the test above could fail)
    e2 = synthetic_episode(1)
    e2.force_mean_N[100:200] += 5.0
    moved = fit_force_model([e2, eps[1]], cfg)
    assert not np.array_equal(moved.spatial.oof_, clean.spatial.oof_)
    assert not np.array_equal(moved.colour.oof_, clean.colour.oof_)


@pytest.mark.slow
def test_colour_deltas_option_widens_the_colour_inputs_and_is_saved(tmp_path) -> None:
    from estimators.train import ForceModel

    eps = [synthetic_episode(1, 900), synthetic_episode(2, 900)]
    for ep in eps:
        ep.train, ep.test = [(0, 500), (700, 900)], [(540, 660)]
    n_cells = ColourMapParams().n_raw
    for deltas in (False, True):
        cfg = TrainConfig(candidates=("ridge",), n_folds=3, kalman_em_iter=2,
                          colour_candidates=("pls8",), colour_deltas=deltas)
        model = fit_force_model(eps, cfg)
        assert model.colour is not None
        assert model.colour.n_features_in_ == n_cells * (2 if deltas else 1)
        model.save(tmp_path / f"m{int(deltas)}")
        back = ForceModel.load(tmp_path / f"m{int(deltas)}")
        assert back.config.colour_deltas is deltas
        # the spatial ensemble was offered the colour estimate itself
        assert "colour_estimate" in model.spatial.candidates
        assert back.config.spatial_colour_estimate
        p, q = model.predict_episode(eps[0], eps[0].test), back.predict_episode(eps[0], eps[0].test)
        assert np.array_equal(p["colour_N"], q["colour_N"], equal_nan=True)


@pytest.mark.slow
def test_training_says_how_many_frames_lack_a_colour_row() -> None:
    eps = [synthetic_episode(1, 900), synthetic_episode(2, 900)]
    for ep in eps:
        ep.train, ep.test = [(0, 500), (700, 900)], [(540, 660)]
    eps[0].raw.colour_map[100:400] = np.nan  # e.g. the hand's back left the picture
    cfg = TrainConfig(candidates=("ridge",), n_folds=3, kalman_em_iter=2,
                      colour_candidates=("pls8",))
    said: list[str] = []
    fit_force_model(eps, cfg, on_progress=said.append)
    gap = [m for m in said if "have no colour row" in m]
    assert len(gap) == 1 and gap[0].startswith("colour map: 300 of 1400 ")
    assert "keep the back of the hand in view" in gap[0]  # 21 % of the frames: a hint
    eps[0].raw.colour_map[:] = synthetic_episode(1, 900).raw.colour_map
    said.clear()
    fit_force_model(eps, cfg, on_progress=said.append)
    assert not [m for m in said if "have no colour row" in m]


def test_colour_estimate_is_not_a_family_a_user_can_list() -> None:
    import pytest

    from dataset.errors import UsageError

    with pytest.raises(UsageError, match="colour_estimate"):
        TrainConfig(candidates=("ridge", "colour_estimate"))
    with pytest.raises(UsageError, match="colour_estimate"):
        TrainConfig(colour_candidates=("colour_estimate",))
