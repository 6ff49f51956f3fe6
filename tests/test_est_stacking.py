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
