"""Leaky integrals of the temporal prediction (the spatial stream's stacked features)."""

import numpy as np
import pytest

from dataset.errors import UsageError
from estimators.train import TrainConfig, leaky_integrals


def test_leaky_integral_matches_recursion_and_restarts_per_run() -> None:
    fps = 50.0
    d = np.ones(40)
    d[20] = np.nan  # a failed frame splits the range into two runs
    out = leaky_integrals(d, [(0, 30)], fps, (0.1, 1.0))
    assert out.shape == (40, 2)
    assert np.isnan(out[30:]).all()  # outside the range
    assert np.isnan(out[20]).all()
    for j, tau in enumerate((0.1, 1.0)):
        lam = np.exp(-1.0 / (tau * fps))
        expect = np.cumsum(lam ** -np.arange(20)) * lam ** np.arange(20)  # sum_i lam^(k-i)
        np.testing.assert_allclose(out[:20, j], expect)
        np.testing.assert_allclose(out[21:30, j], expect[:9])  # restarted after the gap
    # a longer time constant integrates more: the slower column is larger
    assert out[19, 1] > out[19, 0] > 1.0


def test_integral_time_constants_must_be_positive() -> None:
    with pytest.raises(UsageError):
        TrainConfig(spatial_integral_tau_s=(0.5, 0.0))


def test_backward_integral_is_force_now_minus_force_later() -> None:
    fps = 100.0
    f = np.sin(np.linspace(0, 6, 300)) * 5.0
    d = np.diff(f, prepend=np.nan)  # d[k] = f[k] - f[k-1]
    out = leaky_integrals(d, [(0, 300)], fps, (1e6,), backward=True)
    assert out.shape == (300, 2)
    # almost no leak: the backward sum telescopes to f[k] - f[end]
    np.testing.assert_allclose(out[1:, 1], f[1:] - f[-1], atol=1e-3)
    np.testing.assert_allclose(out[1:, 0], f[1:] - f[0], atol=1e-3)
    assert TrainConfig(filter_mode="causal", spatial_lead_frames=0).integral_backward is False
    assert TrainConfig().integral_backward is True
