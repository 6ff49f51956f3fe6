"""The colour map's own low-pass cut-off (TrainConfig.colour_cutoff_hz): it filters the colour
cells only, is saved with the model, and models saved before it keep the shared 3 Hz."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from helpers.estimators import assert_refused_as_old, synthetic_episode

from dataset.errors import UsageError
from estimators.features import RawFeatures
from estimators.train import (
    EpisodeData,
    ForceModel,
    TrainConfig,
    fit_force_model,
    learn_limits,
    stream_rows,
)

CFG = TrainConfig(candidates=("ridge",), n_folds=3, kalman_em_iter=2, colour_candidates=("pls8",))
N = 900


def _wobbling_cells(
    ep: EpisodeData, hz: float, fps: float | None = None, levels: float = 10.0
) -> EpisodeData:
    """The same episode whose first 40 cells also carry a ``hz`` sinusoid of ``levels``."""
    fps = fps or ep.fps
    n = len(ep.raw)
    cm = ep.raw.colour_map.reshape(n, -1, 3).astype(np.float64)
    cm[:, :40, 2] += levels * np.sin(2 * np.pi * hz * np.arange(n) / fps)[:, None]
    r = ep.raw
    raw = RawFeatures(r.spatial_fine, r.temporal_fine, r.ok_spatial, r.ok_temporal, r.geometry,
                      r.reason, cm.reshape(n, -1).astype(np.float32))
    return EpisodeData(name=ep.name, fps=fps, raw=raw, force_mean_N=ep.force_mean_N,
                       dforce_raw_N=ep.dforce_raw_N, usable=ep.usable, train=[(0, N)], test=[])


def _amplitude(x: np.ndarray) -> float:
    """Standard deviation of the wobble in the middle of the run (filter edges left out)."""
    return float(np.std(x[200:700]))


def test_the_colour_cutoff_filters_the_colour_cells_only() -> None:
    ep = _wobbling_cells(synthetic_episode(1, N), 6.0)
    still = _wobbling_cells(synthetic_episode(1, N), 6.0, levels=0.0)  # the same cells, no wobble
    limits = learn_limits([ep], CFG)
    amp = {}
    for cut in (None, 10.0):
        cfg = replace(CFG, colour_cutoff_hz=cut)
        a = stream_rows(ep, ep.train, limits, cfg)
        b = stream_rows(still, still.train, limits, cfg)
        # a wobbling cell's log level minus the still one's: the wobble after the filter
        amp[cut] = _amplitude(a.X_c[:, 2] - b.X_c[:, 2])
        # the spatial (HSV) and temporal features keep the shared cut-off
        base = stream_rows(ep, ep.train, limits, CFG)
        assert np.array_equal(a.X_s, base.X_s, equal_nan=True)
        assert np.array_equal(a.X_t, base.X_t, equal_nan=True)
    # filtfilt of order 1: |H|^2 = 1 / (1 + (f / fc)^2); 6 Hz at 3 Hz: 0.2, at 10 Hz: 0.74
    assert amp[10.0] > 3 * amp[None]
    assert CFG.colour_cutoff_hz == 10.0 and replace(CFG, colour_cutoff_hz=None).colour_filter(
        59.94
    ).cutoff_hz == 3.0


@pytest.mark.slow
def test_a_slow_camera_keeps_the_default_usable() -> None:
    ep = _wobbling_cells(synthetic_episode(2, N), 1.0, fps=15.0)
    cfg = CFG.colour_filter(15.0)
    assert cfg.cutoff_hz == pytest.approx(6.0)  # 0.4 x 15 frames/s, under Nyquist (7.5 Hz)
    rows = stream_rows(ep, ep.train, learn_limits([ep], CFG), CFG)
    assert np.isfinite(rows.X_c[100:800]).all()
    # rig train says so, and says nothing at the usual frame rate
    msgs: list[str] = []
    fit_force_model([ep], CFG, on_progress=msgs.append)
    assert [m for m in msgs if "cut-off" in m] == [
        "colour map: the cut-off of 10 Hz is above 0.4 of the frame rate at 15 fps; those "
        "cells are low-passed at 6 Hz"
    ]
    msgs.clear()
    fit_force_model([_wobbling_cells(synthetic_episode(2, N), 1.0)], CFG, on_progress=msgs.append)
    assert not [m for m in msgs if "cut-off" in m]


def test_cutoffs_are_validated() -> None:
    for bad in (0.0, -1.0):
        with pytest.raises(UsageError, match="colour_cutoff_hz"):
            TrainConfig(colour_cutoff_hz=bad)


def _eps() -> list[EpisodeData]:
    out = []
    for seed in (1, 2):
        ep = synthetic_episode(seed, N)
        ep.train, ep.test = [(0, 500), (700, 900)], [(540, 660)]
        out.append(ep)
    return out


@pytest.mark.slow
def test_the_cutoff_is_saved_and_old_models_are_refused(tmp_path) -> None:
    model = fit_force_model(_eps(), replace(CFG, colour_cutoff_hz=8.0))
    d = model.save(tmp_path / "m")
    back = ForceModel.load(d)
    assert back.config.colour_cutoff_hz == 8.0
    ep = _eps()[0]
    p, q = model.predict_episode(ep, ep.test), back.predict_episode(ep, ep.test)
    assert np.array_equal(p["colour_N"], q["colour_N"], equal_nan=True)
    man = json.loads((d / "manifest.json").read_text())
    assert man["train_config"]["colour_cutoff_hz"] == 8.0
    # a model saved before the option (its colour rows filtered at 3 Hz) is refused
    assert_refused_as_old(d, lambda man: man["train_config"].pop("colour_cutoff_hz"))

