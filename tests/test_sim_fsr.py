"""rig.sim.fsr and rig.sim.profiles: the FSR model and the ground-truth force profiles."""

from __future__ import annotations

import numpy as np
import pytest

from dataset.errors import FormatError, UsageError
from rig.sim import fsr
from rig.sim.profiles import CsvProfile, ManualProfile, builtin_profile, force_at

QUIET = fsr.FSRParams(noise_counts=0, hysteresis=0, creep=0)


def test_static_curve_monotone_and_continuous() -> None:
    s = fsr.FSRSensor.ideal(QUIET)
    f = np.linspace(0.0, 40.0, 40_001)
    g = s.conductance_S(f)
    assert np.all(np.diff(g) > 0)
    c = s.ideal_counts(f)
    assert np.all(np.diff(c) >= 0)
    # continuous at the break force
    fb = QUIET.break_force_N
    lo, hi = s.ideal_counts([fb * (1 - 1e-9), fb])
    assert abs(hi - lo) < 1e-3
    # quantised counts are monotone too
    q = s.counts_series(f[::100], np.zeros(f[::100].size))
    assert np.all(np.diff(q) >= 0)


def test_operating_range() -> None:
    """Near 0 with no load; high but not clipped at 15-20 N; power law above the break."""
    s = fsr.FSRSensor.ideal(QUIET)
    c = s.ideal_counts([0.0, 0.2, 1.0, 15.0, 20.0, 1000.0])
    assert c[0] < 2  # > 10 MOhm unloaded
    assert 100 < c[1] < 250
    assert 450 < c[2] < 570  # ~10 kOhm at 1 N with R_M = 10 kOhm
    assert 950 < c[3] < c[4] < 1000  # near full scale, not hard-clipped
    assert c[5] < 1023  # saturation conductance keeps it below the rail
    g = s.conductance_S([1.0, 10.0])
    slope = np.log10(g[1] / g[0])
    assert 0.9 < slope < 1.2  # ~ power law (softened by saturation)
    assert 1 / s.conductance_S(0.0) > 1e7


def test_divider_matches_calibration_inverse() -> None:
    from dataset.calibration import counts_to_conductance_S

    g = np.logspace(-7, -2, 50)
    c = fsr.divider_counts(g)
    np.testing.assert_allclose(counts_to_conductance_S(c), g, rtol=1e-9)
    assert fsr.divider_counts(np.inf) == 1023
    assert fsr.divider_counts(0.0) == 0


def test_determinism_and_spread() -> None:
    a1, b1 = fsr.make_sensor_pair(7)
    a2, b2 = fsr.make_sensor_pair(7)
    t = np.arange(500) / 100
    f = 5 + 4 * np.sin(t)
    np.testing.assert_array_equal(a1.counts_series(f, t), a2.counts_series(f, t))
    np.testing.assert_array_equal(b1.counts_series(f, t), b2.counts_series(f, t))
    assert a1.gain != b1.gain
    gains = np.array([s.gain for k in range(300) for s in fsr.make_sensor_pair(k)])
    assert np.all(np.abs(gains - 1) <= 0.06 + 1e-12)
    assert 0.02 < gains.std() < 0.04
    assert fsr.make_sensor_pair(3, spread=0.0)[0].gain == 1.0
    a3, _ = fsr.make_sensor_pair(8)
    assert not np.array_equal(a1.counts_series(f, t), a3.counts_series(f, t))


def test_noise_on_off() -> None:
    t = np.arange(2000) * 0.01
    f = np.full(t.size, 5.0)
    quiet = fsr.FSRSensor(QUIET, seed=1).counts_series(f, t)
    assert np.ptp(quiet) == 0
    noisy = fsr.FSRSensor(fsr.FSRParams(noise_counts=2.0, hysteresis=0, creep=0), seed=1)
    c = noisy.counts_series(f, t).astype(float)
    assert 1.5 < c.std() < 2.5
    assert abs(c.mean() - quiet[0]) < 0.3


def test_hysteresis_band() -> None:
    p = fsr.FSRParams(noise_counts=0, creep=0, hysteresis=0.10)
    s = fsr.FSRSensor.ideal(p)
    up = np.linspace(0, 10, 101)
    down = up[::-1]
    f = np.concatenate([up, down])
    t = np.arange(f.size) * 0.01
    c = s.counts_series(f, t)
    at4_up, at4_down = c[40], c[f.size - 1 - 40]
    assert f[40] == f[f.size - 1 - 40] == 4.0
    assert at4_down > at4_up  # unloading reads higher
    g = s.conductance_S([4.0, 4.4])
    # the unloading curve is the static curve at +10 % force
    assert abs(at4_down - fsr.divider_counts(g[1])) <= 0.5 + 1e-9
    assert abs(at4_up - fsr.divider_counts(g[0])) <= 0.5 + 1e-9
    off = fsr.FSRSensor.ideal(QUIET).counts_series(f, t)
    assert off[40] == off[f.size - 1 - 40]


def test_creep_per_decade() -> None:
    p = fsr.FSRParams(noise_counts=0, hysteresis=0, creep=0.03, creep_tau_s=1.0)
    s = fsr.FSRSensor.ideal(p)
    force = 3.0
    _, f10 = s.effective_force_N(force, 0.0), s.effective_force_N(force, 9.0)[1]
    f100 = s.effective_force_N(force, 99.0)[1]
    # +3 % per decade of load time, i.e. below the datasheet's 5 %/decade
    assert f10 == pytest.approx(1.03)
    assert f100 == pytest.approx(1.06)
    c_hold = s.counts(force, 200.0)
    assert c_hold > fsr.FSRSensor.ideal(QUIET).counts(force, 200.0)
    # unloading resets the creep age
    s.counts(0.0, 201.0)
    assert s.effective_force_N(force, 202.0)[1] == 1.0
    off = fsr.FSRSensor.ideal(QUIET)
    assert off.counts(force, 0.0) == off.counts(force, 1000.0)


def test_params_validation() -> None:
    with pytest.raises(ValueError, match="r_m_ohm"):
        fsr.FSRParams(r_m_ohm=0)
    with pytest.raises(ValueError, match="noise_counts.*hysteresis|hysteresis"):
        fsr.FSRParams(hysteresis=-1, noise_counts=-1)
    assert fsr.FSRParams().to_dict()["r_m_ohm"] == 10_000.0


def test_builtin_profile() -> None:
    p = builtin_profile(seed=3, duration_s=100.0)
    t = np.arange(0, 100, 0.001)
    f = p(t)
    assert f.shape == (t.size, 2) and p.duration_s == 100.0
    assert np.all(f >= 0) and 8 < f.max() < 17
    assert np.all(f[:500] < 0.05)  # starts at rest
    assert np.array_equal(f, builtin_profile(seed=3, duration_s=100.0)(t))
    assert not np.array_equal(f, builtin_profile(seed=4, duration_s=100.0)(t))
    # both hands nearly equal
    m = f.mean(axis=1)
    busy = m > 1
    assert np.all(np.abs(f[busy, 0] - f[busy, 1]) <= 0.15 * m[busy])
    # clench cycles up to ~3 Hz: no energy well above it
    spec = np.abs(np.fft.rfft(m - m.mean())) ** 2
    freqs = np.fft.rfftfreq(m.size, 0.001)
    assert spec[freqs > 6].sum() < 0.01 * spec.sum()
    # periodic beyond its duration
    np.testing.assert_allclose(p(np.array([100.0 + 12.3])), p(np.array([12.3])), atol=1e-9)
    assert force_at(p, 0.0) == (0.0, 0.0)
    with pytest.raises(UsageError):
        builtin_profile(duration_s=0)


def test_csv_profile(tmp_path) -> None:
    path = tmp_path / "p.csv"
    path.write_text("t_s,left_N,right_N\n0,0,0\n1,2,4\n2,0,0\n")
    p = CsvProfile(path)
    np.testing.assert_allclose(p(np.array([0.5, 1.0, 5.0])), [[1, 2], [2, 4], [0, 0]])
    assert p.duration_s == 2.0
    bad = tmp_path / "bad.csv"
    bad.write_text("time,a,b\n0,0,0\n")
    with pytest.raises(FormatError, match="t_s,left_N,right_N"):
        CsvProfile(bad)
    bad.write_text("t_s,left_N,right_N\n0,0,0\n0,1,1\n")
    with pytest.raises(FormatError, match="increasing"):
        CsvProfile(bad)
    with pytest.raises(UsageError, match="no such profile"):
        CsvProfile(tmp_path / "missing.csv")


def test_manual_profile() -> None:
    p = ManualProfile()
    assert p(np.zeros(3)).shape == (3, 2)
    p.set(1.5, 2.5)
    assert force_at(p, 10.0) == (1.5, 2.5)
    with pytest.raises(UsageError):
        p.set(-1, 0)


def test_scalar_path_matches_vectorised_curve() -> None:
    for gain in (0.95, 1.0, 1.05):
        s = fsr.FSRSensor(QUIET, gain=gain)
        f = np.concatenate([np.linspace(0, 0.3, 50), np.linspace(0.3, 50, 200)])
        q = s.counts_series(f, np.zeros(f.size))
        np.testing.assert_array_equal(q, np.floor(s.ideal_counts(f) + 0.5).astype(np.int64))
