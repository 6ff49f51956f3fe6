"""The paper's spatial stream is reported on its own: ``spatial_N`` comes from a model that never
sees the temporal stream, ``stacked_N`` from the one with the temporal integrals stacked in.
The Kalman filter observes the one ``TrainConfig.kalman_input`` names (default: the spatial
stream, the paper's fusion; "stacked" observes the stacked model)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from helpers.estimators import CFG, assert_refused_as_old, two_episodes

from dataset.errors import UsageError
from estimators.features import RawFeatures
from estimators.train import EpisodeData, ForceModel, fit_force_model


def _scrambled_flow(ep: EpisodeData) -> EpisodeData:
    """The same episode with the test block's flow histograms shuffled in time."""
    r = ep.raw
    tf = r.temporal_fine.copy()
    rng = np.random.default_rng(0)
    tf[540:660] = tf[540:660][rng.permutation(120)]
    raw = RawFeatures(r.spatial_fine, tf, r.ok_spatial, r.ok_temporal, r.geometry, r.reason,
                      r.colour_map)
    return EpisodeData(name=ep.name, fps=ep.fps, raw=raw, force_mean_N=ep.force_mean_N,
                       dforce_raw_N=ep.dforce_raw_N, usable=ep.usable, train=ep.train,
                       test=ep.test, content_sha256=ep.content_sha256)


@pytest.mark.slow
def test_the_spatial_stream_alone_never_sees_the_temporal_stream(tmp_path) -> None:
    model = fit_force_model(two_episodes(), CFG)
    assert model.spatial_alone is not None
    # the stacked model has the integrals' columns, the one alone does not
    n_int = 2 * len(CFG.spatial_integral_tau_s)
    assert model.spatial.n_features_in_ == model.spatial_alone.n_features_in_ + n_int
    ep = two_episodes()[0]
    p = model.predict_episode(ep, ep.test)
    q = model.predict_episode(_scrambled_flow(ep), ep.test)
    a, b = ep.test[0]
    assert np.isfinite(p["spatial_N"][a:b]).all()
    assert np.array_equal(p["spatial_N"], q["spatial_N"], equal_nan=True)
    assert not np.allclose(p["stacked_N"][a:b], q["stacked_N"][a:b])
    # the Kalman filter observes the temporal stream too
    assert not np.allclose(p["fused_N"][a:b], q["fused_N"][a:b])
    back = ForceModel.load(model.save(tmp_path / "m"))
    r = back.predict_episode(ep, ep.test)
    for k in ("spatial_N", "stacked_N", "fused_N"):
        assert np.array_equal(p[k], r[k], equal_nan=True)


@pytest.mark.slow
def test_without_integrals_the_two_are_one(tmp_path) -> None:
    model = fit_force_model(two_episodes(), replace(CFG, spatial_integral_tau_s=()))
    assert model.spatial_alone is None
    ep = two_episodes()[0]
    p = model.predict_episode(ep, ep.test)
    assert np.array_equal(p["spatial_N"], p["stacked_N"], equal_nan=True)
    # a model saved before the split (and the manifest's file checksums) is refused
    d = model.save(tmp_path / "m")
    assert_refused_as_old(d, lambda man: man.pop("files"))


@pytest.mark.slow
def test_the_kalman_filter_observes_the_stream_it_is_told_to(tmp_path) -> None:

    import pytest

    from dataset.errors import UsageError

    ep = two_episodes()[0]
    a, b = ep.test[0]
    for which in ("spatial", "stacked"):
        model = fit_force_model(two_episodes(), replace(CFG, kalman_input=which))
        p = model.predict_episode(ep, ep.test)
        force = p["spatial_N" if which == "spatial" else "stacked_N"][a:b]
        other = p["stacked_N" if which == "spatial" else "spatial_N"][a:b]
        assert not np.allclose(force, other)
        assert model.spatial.y_range_[0] < 0  # these labels go below 0: no floor
        want = model.fusion.fuse(force, p["temporal_dN"][a:b])
        assert np.allclose(p["fused_N"][a:b], want[:, 0])
        smooth = model.fusion.fuse(force, p["temporal_dN"][a:b], smooth=True)
        assert np.allclose(p["fused_smooth_N"][a:b], smooth[:, 0])
        # had no training label been below 0, no stream or fused force would be
        lo, hi = model.spatial.y_range_
        model.spatial.y_range_ = (0.0, hi)
        q = model.predict_episode(ep, ep.test)
        raw = model.fusion.fuse(q[f"{which}_N"][a:b], q["temporal_dN"][a:b])[:, 0]
        assert raw.min() < 0 and np.nanmin(q["stacked_N"]) >= 0
        assert np.allclose(q["fused_N"][a:b], np.maximum(raw, 0))
        assert np.nanmin(q["fused_smooth_N"]) >= 0
        model.spatial.y_range_ = (lo, hi)
        back = ForceModel.load(model.save(tmp_path / which))
        assert back.config.kalman_input == which
        assert np.array_equal(back.predict_episode(ep, ep.test)["fused_N"], p["fused_N"],
                              equal_nan=True)
    # a manifest from before the option is refused
    assert_refused_as_old(tmp_path / "stacked", lambda man: man["train_config"].pop("kalman_input"))
    with pytest.raises(UsageError, match="kalman_input"):
        replace(CFG, kalman_input="colour")


def test_an_unfitted_model_says_so() -> None:
    from estimators.train import TrainConfig

    ep = two_episodes()[0]
    with pytest.raises(UsageError, match="not fitted"):
        ForceModel(TrainConfig()).predict_episode(ep, ep.test)
