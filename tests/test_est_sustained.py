"""Sustained grips: ``rig train`` says when its training rows never hold a strong grip, and
``rig evaluate`` when a test block holds one well above anything the training rows held."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from helpers.estimators import CFG, two_episodes

from estimators.evaluate import EpisodeResult, beyond_training
from estimators.train import HOLD_S, EpisodeData, fit_force_model, sustained_force_N

FPS = 59.94


def test_sustained_force_is_the_largest_force_held_for_the_whole_window() -> None:
    f = np.full(600, 1.0)
    f[60:150] = 9.0  # 1.5 s at 9 N
    f[300:318] = 15.0  # a 0.3 s spike
    assert sustained_force_N(f, [(0, 600)], FPS) == 9.0
    # a missing label inside the hold breaks it: 9 N is then held for less than 1 s
    g = f.copy()
    g[105] = np.nan
    assert sustained_force_N(g, [(0, 600)], FPS) == 1.0
    # the window never spans two ranges, and a range shorter than it counts for nothing
    assert sustained_force_N(f, [(60, 100), (100, 150)], FPS) == 0.0
    assert sustained_force_N(f, [(0, 600)], FPS, hold_s=0.25) == 15.0


def _spiky(ep: EpisodeData) -> EpisodeData:
    """The episode with labels that peak at 14 N only in 0.2 s spikes, else under 5 N."""
    t = np.arange(len(ep.force_mean_N)) / FPS
    f = 2.5 + 2 * np.sin(2 * np.pi * 0.3 * t)
    for k in range(0, len(f), 240):
        f[k : k + 12] = 14.0
    return replace(ep, force_mean_N=f, dforce_raw_N=np.diff(f, prepend=np.nan))


@pytest.mark.slow
def test_training_without_a_strong_hold_is_named() -> None:
    msgs: list[str] = []
    eps = [_spiky(ep) for ep in two_episodes()]
    model = fit_force_model(eps, CFG, on_progress=msgs.append)
    note = [m for m in msgs if "is held for" in m]
    assert len(note) == 1 and "14.0 N" in note[0] and "near the top of the force range" in note[0]
    held = model.info["training"]["sustained_force_N"]
    # the 0.3 Hz wave's crest held for 1 s: 2.5 + 2 cos(0.3 pi) = 3.68 N
    assert 3.5 < held < 3.9 and model.info["training"]["hold_s"] == HOLD_S
    # the same with one 2 s hold at 13 N in the training rows: no message
    msgs.clear()
    held = []
    for ep in eps:
        f = ep.force_mean_N.copy()
        f[100:220] = 13.0
        held.append(replace(ep, force_mean_N=f, dforce_raw_N=np.diff(f, prepend=np.nan)))
    model = fit_force_model(held, CFG, on_progress=msgs.append)
    assert not [m for m in msgs if "is held for" in m]
    assert model.info["training"]["sustained_force_N"] == 13.0
    # ... and the message gives the labels' units
    msgs.clear()
    fit_force_model([replace(ep, label_units="counts") for ep in eps], CFG,
                    on_progress=msgs.append)
    assert [m for m in msgs if "no grip above" in m and "14.0 counts" in m]


def _result(sustained: float) -> EpisodeResult:
    z = np.zeros(3)
    return EpisodeResult("ep1", z, z, z.astype(bool), {}, {}, sustained_test_N=sustained)


def test_a_test_block_beyond_the_training_holds_is_named() -> None:
    model = SimpleNamespace(info={"training": {"sustained_force_N": 10.0, "hold_s": 1.0}})
    note = beyond_training(_result(14.3), model)
    assert note is not None and "14.3 N" in note and "10.0 N" in note
    assert beyond_training(_result(10.9), model) is None  # within 1 N
    assert beyond_training(_result(float("nan")), model) is None
    # a model saved before the figure was recorded says nothing
    assert beyond_training(_result(14.3), SimpleNamespace(info={"training": {}})) is None
    # labels in sensor counts (an episode built without a calibration) say so
    counts = SimpleNamespace(info={**model.info, "label_units": "counts"})
    assert "14.3 counts for 1 s" in beyond_training(_result(14.3), counts)
