"""The temporal stream's lead: frame k's force difference from the flow of frame k + lead,
chosen by the temporal model's time-blocked CV (the tissue follows force with a lag)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from helpers.estimators import CFG, assert_refused_as_old, two_episodes

from dataset.errors import UsageError
from estimators.features import RawFeatures
from estimators.train import EpisodeData, ForceModel, fit_force_model


def _lagged_flow(ep: EpisodeData, lag: int) -> EpisodeData:
    """The episode with its flow histograms ``lag`` frames late (frame k shows the motion of
    frame k - lag), as tissue that follows force with a lag would."""
    r = ep.raw
    tf = np.roll(r.temporal_fine, lag, axis=0)
    tf[:lag] = r.temporal_fine[:1]
    raw = RawFeatures(r.spatial_fine, tf, r.ok_spatial, r.ok_temporal, r.geometry, r.reason,
                      r.colour_map)
    return replace(ep, raw=raw)


@pytest.mark.slow
def test_the_cv_finds_the_flows_lag(tmp_path) -> None:
    cfg = replace(CFG, temporal_lead_candidates=(0, 1, 2, 3))
    model = fit_force_model([_lagged_flow(ep, 2) for ep in two_episodes()], cfg)
    cv = model.info["temporal_lead_cv_mse"]
    assert set(cv) == {"0", "1", "2", "3"}
    assert model.config.temporal_lead_frames == 2 == int(min(cv, key=cv.get))
    assert cv["2"] < 0.8 * cv["0"]
    plain = fit_force_model(two_episodes(), cfg)
    assert plain.config.temporal_lead_frames == 0
    # the lead is part of the model: saved, loaded, and applied when predicting
    ep = _lagged_flow(two_episodes()[0], 2)
    p = model.predict_episode(ep, ep.test)
    back = ForceModel.load(model.save(tmp_path / "m"))
    assert back.config.temporal_lead_frames == 2
    assert np.array_equal(back.predict_episode(ep, ep.test)["temporal_dN"], p["temporal_dN"],
                          equal_nan=True)
    # a manifest from before the option is refused

    def before(man: dict) -> None:
        for k in ("temporal_lead_candidates", "temporal_lead_frames"):
            del man["train_config"][k]

    assert_refused_as_old(tmp_path / "m", before)


def test_the_causal_filter_takes_no_lead() -> None:
    cfg = replace(CFG, filter_mode="causal", spatial_lead_frames=0)
    assert cfg.temporal_leads == (0,)
    with pytest.raises(UsageError, match="temporal_lead_frames looks into the future"):
        replace(cfg, temporal_lead_frames=2)
    with pytest.raises(UsageError, match="temporal_lead_candidates"):
        replace(CFG, temporal_lead_candidates=(0, -1))
