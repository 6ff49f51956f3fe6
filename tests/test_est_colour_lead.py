"""The colour model's lead (frame k uses the cells of frame k + lead) is chosen by its
time-blocked CV among TrainConfig.colour_lead_candidates, saved, and used for prediction."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from helpers.estimators import assert_refused_as_old, synthetic_episode

from dataset.errors import UsageError
from estimators.colourmap import ColourMapParams
from estimators.features import RawFeatures
from estimators.train import EpisodeData, ForceModel, TrainConfig, fit_force_model

CFG = TrainConfig(candidates=("ridge",), n_folds=3, kalman_em_iter=2, colour_candidates=("pls8",))


def _late_colour(ep: EpisodeData, lag: int, seed: int) -> EpisodeData:
    """The same episode whose colour cells follow the force ``lag`` frames late."""
    rng = np.random.default_rng(seed)
    n = len(ep.raw)
    f = np.concatenate([np.full(lag, ep.force_mean_N[0]), ep.force_mean_N[: n - lag]])
    cm = rng.normal(120, 3, (n, ColourMapParams().n_raw // 3, 3))
    cm[:, :40, 2] += 6 * f[:, None]
    r = ep.raw
    raw = RawFeatures(r.spatial_fine, r.temporal_fine, r.ok_spatial, r.ok_temporal, r.geometry,
                      r.reason, cm.reshape(n, -1).astype(np.float32))
    return EpisodeData(name=ep.name, fps=ep.fps, raw=raw, force_mean_N=ep.force_mean_N,
                       dforce_raw_N=ep.dforce_raw_N, usable=ep.usable, train=ep.train,
                       test=ep.test, content_sha256=ep.content_sha256)


def _eps(lag: int) -> list[EpisodeData]:
    out = []
    for seed in (1, 2):
        ep = _late_colour(synthetic_episode(seed, 900), lag, seed)
        ep.train, ep.test = [(0, 500), (700, 900)], [(540, 660)]
        out.append(ep)
    return out


@pytest.mark.parametrize("lag", [0, 2])
@pytest.mark.slow
def test_the_cv_picks_the_lead_that_undoes_the_colour_lag(lag: int, tmp_path) -> None:
    said: list[str] = []
    model = fit_force_model(_eps(lag), CFG, on_progress=said.append)
    assert model.config.colour_lead_frames == lag
    cv = model.info["colour_lead_cv_mse"]
    assert set(cv) == {"0", "1", "2"} and min(cv, key=cv.get) == str(lag)
    assert any(m.startswith(f"colour map: lead {lag} frames (CV MSE by lead") for m in said)
    back = ForceModel.load(model.save(tmp_path / "m"))
    assert back.config.colour_lead_frames == lag
    ep = _eps(lag)[0]
    p, q = model.predict_episode(ep, ep.test), back.predict_episode(ep, ep.test)
    assert np.array_equal(p["colour_N"], q["colour_N"], equal_nan=True)
    err = p["colour_N"][540:660] - ep.force_mean_N[540:660]
    assert np.sqrt(np.nanmean(err**2)) < 0.3


@pytest.mark.slow
def test_causal_filter_uses_no_colour_lead_and_leads_are_validated() -> None:
    cfg = replace(CFG, filter_mode="causal", spatial_lead_frames=0)
    assert cfg.colour_leads == (0,)
    model = fit_force_model(_eps(2), cfg)
    assert model.config.colour_lead_frames == 0
    with pytest.raises(UsageError, match="colour_lead"):
        TrainConfig(colour_lead_candidates=(0, -1))
    with pytest.raises(UsageError, match="future"):
        TrainConfig(filter_mode="causal", spatial_lead_frames=0, colour_lead_frames=2)


@pytest.mark.slow
def test_models_saved_before_the_colour_lead_are_refused(tmp_path) -> None:
    d = fit_force_model(_eps(2), CFG).save(tmp_path / "m")
    assert ForceModel.load(d).config.colour_lead_frames == 2

    def before(man: dict) -> None:
        for k in ("colour_lead_candidates", "colour_lead_frames"):
            del man["train_config"][k]

    assert_refused_as_old(d, before)


@pytest.mark.slow
def test_a_fitted_models_config_passed_back_in_does_not_lead_twice() -> None:
    first = fit_force_model(_eps(2), CFG)
    assert first.config.colour_lead_frames == 2
    again = fit_force_model(_eps(2), first.config)  # e.g. retraining with a loaded config
    assert again.config.colour_lead_frames == 2
    assert again.info["colour_lead_cv_mse"] == first.info["colour_lead_cv_mse"]
