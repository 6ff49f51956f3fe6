"""Calibration maths (dataset.calibration): divider, curves, model choice, flags, JSON, refusals.

Readings are generated in memory from the virtual FSR model (rig.sim.fsr) sampled at 100 Hz,
or from an independent copy of a power-law curve written here; no ports, no files except
tmp_path JSON.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dataset.calibration import (
    FLAG_BELOW_BREAK,
    FLAG_OUT_OF_RANGE,
    FLAG_SATURATED,
    Calibration,
    Circuit,
    LoadPoint,
    conductance_to_counts,
    counts_to_conductance_S,
    counts_to_newtons,
    fit_sensor,
    hobbyist_counts_to_newtons,
)
from dataset.errors import CalibrationError, FormatError, UsageError
from dataset.settling import SettleCriterion, align_reference, find_settled_window, reference_points
from rig.sim.fsr import (
    FSRParams,
    FSRSensor,
    divider_counts,
    make_sensor_pair,
    settled_load_points,
)

LOADS = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0, 15.0)
TEST_LOADS = (0.7, 1.5, 3.0, 4.0, 7.0, 8.5, 12.0, 13.5)  # never used in a fit


def _steps(loads=LOADS, down=True):
    up = [(v, "up") for v in loads]
    return up + ([(v, "down") for v in reversed(loads[:-1])] if down else [])


def _measure(sensor, steps, t0=0.0):
    """Sample a sensor at 100 Hz for 4 s per step and keep the settled window."""
    return settled_load_points(sensor, steps, t0_s=t0)


# -- divider ----------------------------------------------------------------------------------


def test_divider_inverse_matches_the_fsr_model_forward():
    g = np.geomspace(1e-7, 1e-2, 200)
    c = divider_counts(g, 10_000.0, 5.0, 10)
    np.testing.assert_allclose(counts_to_conductance_S(c), g, rtol=1e-9)
    np.testing.assert_allclose(conductance_to_counts(g), c, rtol=1e-12)


def test_divider_inverse_edges_and_shapes():
    g = counts_to_conductance_S(np.array([[0, 1023], [511.5, np.nan]]))
    assert g.shape == (2, 2)
    assert g[0, 0] == 0.0 and np.isinf(g[0, 1]) and np.isnan(g[1, 1])
    # half scale: R_FSR = R_M -> 100 uS
    assert g[1, 0] == pytest.approx(1e-4)
    # other circuit constants: 12-bit, 4.7 kOhm
    assert counts_to_conductance_S(2047.5, 4700.0, 3.3, 12) == pytest.approx(1 / 4700.0)
    with pytest.raises(UsageError):
        counts_to_conductance_S(100, r_m_ohm=0)


def test_hobbyist_conversion_reference_values():
    # G = 500 uS -> 6.25 N; G = 1300 uS -> (1300 - 1000) / 30 = 10 N; 0 counts -> 0 N
    c500 = conductance_to_counts(500e-6)
    c1300 = conductance_to_counts(1300e-6)
    f = hobbyist_counts_to_newtons([0, c500, c1300])
    np.testing.assert_allclose(f, [0.0, 6.25, 10.0], rtol=1e-9)
    # the discontinuity of the original code just above 1000 uS
    assert hobbyist_counts_to_newtons(conductance_to_counts(1001e-6)) < 0.1


# -- fits on an independent power law ---------------------------------------------------------


def _own_curve_counts(force_N, k=2e-5, n=1.1, g_sat=2e-3, f_break=0.2):
    f = np.asarray(force_N, dtype=float)
    g_lin = k * f**n
    g = np.where(f < f_break, 0.0, g_lin / (1 + g_lin / g_sat))
    return conductance_to_counts(g)


def test_power_law_recovers_its_own_curve_exactly():
    pts = [LoadPoint(load_N=v, counts_mean=float(_own_curve_counts(v)), n_samples=100)
           for v in LOADS]
    curve = fit_sensor(pts, sensor="left")
    assert curve.model == "power_law"
    assert curve.params["exponent"] == pytest.approx(1.1, rel=1e-4)
    assert curve.params["saturation_S"] == pytest.approx(2e-3, rel=1e-3)
    f, flags = counts_to_newtons(_own_curve_counts(TEST_LOADS), curve)
    np.testing.assert_allclose(f, TEST_LOADS, rtol=1e-4)
    assert not flags.any()
    # no down pass: hysteresis not measured, said so
    assert curve.info["hysteresis"]["measured"] is False


# -- the virtual FSR: accuracy ----------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1])
def test_ideal_fsr_recovers_untrained_loads_within_1pct_fs(seed, capsys):
    left, _ = make_sensor_pair(seed, hysteresis=0.0, creep=0.0)
    pts, t = _measure(left, _steps())
    curve = fit_sensor(pts, sensor="left")
    test_pts, _ = _measure(left, [(v, "up") for v in TEST_LOADS], t0=t)
    c = np.array([p.counts_mean for p in test_pts])
    f, flags = counts_to_newtons(c, curve)
    err = f - np.array(TEST_LOADS)
    hob = hobbyist_counts_to_newtons(c) - np.array(TEST_LOADS)
    fs = curve.full_scale_N
    assert fs == 15.0
    assert np.max(np.abs(err)) <= 0.01 * fs, err
    assert not flags.any()
    # hysteresis off: measured hysteresis is tiny
    assert curve.info["hysteresis"]["max_fraction"] < 0.01
    with capsys.disabled():
        print(f"\n[cal] ideal FSR seed {seed} ({curve.model}): max |err| "
              f"{np.max(np.abs(err)):.3f} N = {100 * np.max(np.abs(err)) / fs:.2f}% FS; "
              f"hobbyist {np.max(np.abs(hob)):.2f} N = {100 * np.max(np.abs(hob)) / fs:.0f}% FS")


def test_full_fsr_error_within_modelled_hysteresis_band_and_reported():
    params = FSRParams()  # hysteresis 10%, creep 3%/decade, noise 0.7 counts, spread
    assert params.hysteresis > 0 and params.creep > 0
    left = FSRSensor(params, seed=3)
    pts, t = _measure(left, _steps())
    curve = fit_sensor(pts, sensor="left")
    # back to 0 N (creep resets), then the untrained loads going up
    test_pts, _ = _measure(left, [(0.0, "up")] + [(v, "up") for v in TEST_LOADS], t0=t)
    c = np.array([p.counts_mean for p in test_pts[1:]])
    loads = np.array(TEST_LOADS)
    f, _ = counts_to_newtons(c, curve)
    err = f - loads
    assert np.all(np.abs(err) <= params.hysteresis * loads + 0.005 * curve.full_scale_N), err
    h = curve.info["hysteresis"]
    assert h["measured"]
    assert 0.5 * params.hysteresis <= h["max_fraction"] <= 2.0 * params.hysteresis
    assert h["band_N"] > 0 and curve.info["residuals"]["error_band_N"] >= h["band_N"] * 0.5
    # and it survives the JSON
    d = json.loads(Calibration(sensors={"left": curve}).to_json())
    assert d["sensors"]["left"]["hysteresis"]["max_fraction"] == pytest.approx(h["max_fraction"])


def test_model_choice_is_by_leave_one_load_out_error():
    left, _ = make_sensor_pair(0, hysteresis=0.0, creep=0.0)
    pts, _ = _measure(left, _steps())
    curve = fit_sensor(pts, sensor="left")
    lolo = curve.info["model_selection"]["lolo"]
    assert set(lolo) == {"power_law", "pchip_loglog"}
    assert curve.model == min(lolo, key=lambda m: lolo[m]["rms_N"])
    assert len(lolo["power_law"]["errors_N"]) == 4  # interior loads 1, 2, 5, 10 (0.5..15)
    only = fit_sensor(pts, sensor="left", models=("pchip_loglog",))
    assert only.model == "pchip_loglog"
    # PCHIP passes through the midline points exactly
    f = only.force_N(only.params["knots_counts"])
    np.testing.assert_allclose(f, only.params["knots_force_N"], rtol=1e-9)


# -- flags ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def curve():
    left, _ = make_sensor_pair(0, hysteresis=0.0, creep=0.0)
    pts, _ = _measure(left, _steps())
    return fit_sensor(pts, sensor="left")


def test_flags_below_break_saturated_out_of_range(curve):
    lo, hi = curve.range_counts
    c = np.array([0, curve.break_counts - 0.5, (lo + hi) / 2, lo - 5, hi + 2, 1023, np.nan])
    f, flags = counts_to_newtons(c, curve)
    assert flags.dtype == np.uint8 and f.shape == c.shape
    assert flags[0] == FLAG_BELOW_BREAK and f[0] == 0.0
    assert flags[1] == FLAG_BELOW_BREAK
    assert flags[2] == 0 and 0.5 < f[2] < 15
    assert flags[3] == FLAG_OUT_OF_RANGE and 0 < f[3] < 0.5
    assert flags[4] & FLAG_OUT_OF_RANGE and f[4] > 15
    assert flags[5] & FLAG_SATURATED and flags[5] & FLAG_OUT_OF_RANGE and np.isfinite(f[5])
    assert np.isnan(f[6]) and flags[6] & FLAG_OUT_OF_RANGE
    # saturated readings are a lower bound: not below the force at the top of the range
    assert f[5] >= 15.0


def test_counts_to_newtons_is_vectorised_and_monotone(curve):
    c = np.arange(0, 1024, dtype=float).reshape(32, 32)
    f, flags = counts_to_newtons(c, curve)
    assert f.shape == flags.shape == (32, 32)
    assert np.all(np.diff(f.ravel()) >= 0)
    f_int, _ = counts_to_newtons(np.arange(0, 1024), curve)
    np.testing.assert_allclose(f_int, f.ravel())


# -- refusals ---------------------------------------------------------------------------------


def _pts(counts, loads=LOADS):
    return [LoadPoint(load_N=v, counts_mean=c, counts_std=0.5, n_samples=100)
            for v, c in zip(loads, counts, strict=True)]


def test_refuses_non_monotone_data():
    with pytest.raises(CalibrationError, match="non-monotone.*5 N"):
        fit_sensor(_pts([0, 300, 450, 600, 800, 760, 900]), sensor="left")


def test_refuses_non_monotone_down_pass():
    up = _pts([0, 300, 450, 600, 800, 900, 950])
    down = [LoadPoint(load_N=v, direction="down", counts_mean=c, counts_std=0.5, n_samples=100)
            for v, c in zip((10.0, 5.0, 2.0, 1.0, 0.5), (905, 810, 840, 455, 302), strict=True)]
    with pytest.raises(CalibrationError, match="non-monotone.*down pass"):
        fit_sensor(up + down, sensor="left")


def test_refuses_too_few_loads():
    with pytest.raises(CalibrationError, match="too few loads.*need at least 4"):
        fit_sensor(_pts([0, 300, 600, 900], loads=(0.0, 0.5, 2.0, 15.0)), sensor="right")


def test_refuses_a_sensor_that_never_responds():
    with pytest.raises(CalibrationError, match="right sensor never responded.*A1"):
        fit_sensor(_pts([0, 0, 1, 0, 1, 0, 1]), sensor="right")


def test_refuses_loads_that_did_not_register_above_loads_that_did():
    with pytest.raises(CalibrationError, match="non-monotone.*slipped"):
        fit_sensor(_pts([0, 300, 450, 0, 800, 900, 950]), sensor="left")


def test_refuses_a_file_for_the_wrong_sensor(curve, tmp_path):
    p = Calibration(sensors={"left": curve}).save(tmp_path / "cal.json")
    cal = Calibration.load(p)
    assert cal.curve("left") is not None
    with pytest.raises(CalibrationError, match="no curve for the right sensor.*has: left"):
        cal.curve("right")
    with pytest.raises(CalibrationError, match="no curve for the right sensor"):
        cal.apply(np.zeros((3, 2)))


def test_refuses_a_file_for_another_part(curve, tmp_path):
    from dataclasses import replace

    c = replace(curve, sensor_id="FSR-A17")
    cal = Calibration.load(Calibration(sensors={"left": c}).save(tmp_path / "cal.json"))
    assert cal.curve("left", sensor_id="FSR-A17").sensor_id == "FSR-A17"
    with pytest.raises(CalibrationError, match="FSR-A17.*not 'FSR-B02'"):
        cal.curve("left", sensor_id="FSR-B02")


# -- JSON format ------------------------------------------------------------------------------


def test_json_roundtrip_gives_the_same_forces(curve, tmp_path):
    cal = Calibration(sensors={"left": curve, "right": curve.__class__(**{
        **{k: getattr(curve, k) for k in curve.__dataclass_fields__}, "sensor": "right"})})
    p = cal.save(tmp_path / "cal.json")
    d = json.loads(p.read_text())
    assert d["schema"] == "gripforce.calibration" and d["schema_version"] == 1
    left = d["sensors"]["left"]
    for key in ("model", "params", "valid_range", "residuals", "hysteresis", "date_utc",
                "sensor_id", "circuit", "model_selection", "points", "break_counts",
                "saturation_counts"):
        assert key in left, key
    assert left["circuit"] == {"r_m_ohm": 10000.0, "vcc_V": 5.0, "adc_bits": 10}
    back = Calibration.load(p)
    adc = np.array([[0, 0], [400, 500], [900, 950], [1023, 1023]])
    f1, fl1 = cal.apply(adc)
    f2, fl2 = back.apply(adc)
    np.testing.assert_array_equal(fl1, fl2)
    np.testing.assert_allclose(f1, f2, rtol=1e-12)
    with pytest.raises(UsageError, match="already exists"):
        cal.save(p)


def test_load_rejects_files_that_are_not_calibrations(tmp_path, curve):
    p = tmp_path / "x.json"
    p.write_text("{not json")
    with pytest.raises(FormatError, match="not JSON"):
        Calibration.load(p)
    p.write_text(json.dumps({"schema": "gripforce.split", "schema_version": 1}))
    with pytest.raises(FormatError, match="not a gripforce calibration"):
        Calibration.load(p)
    d = json.loads(Calibration(sensors={"left": curve}).to_json())
    d["schema_version"] = 2
    p.write_text(json.dumps(d))
    with pytest.raises(FormatError, match="schema_version 2"):
        Calibration.load(p)
    d["schema_version"] = 1
    del d["sensors"]["left"]["params"]
    del d["sensors"]["left"]["break_counts"]
    p.write_text(json.dumps(d))
    with pytest.raises(FormatError, match="missing 'params'; missing 'break_counts'"):
        Calibration.load(p)


# -- settling and reference alignment ---------------------------------------------------------


def test_settled_window_waits_for_the_transient():
    t = np.arange(0, 10, 0.01)
    c = 500 + 80 * np.exp(-t / 0.8) + np.random.default_rng(0).normal(0, 0.7, t.size)
    crit = SettleCriterion(window_s=1.0, max_wait_s=10.0)
    i0, i1, ok = find_settled_window(t, c, crit)
    assert ok
    assert t[i0] > 2.0  # the exponential has decayed to < ~4 counts
    assert t[i1 - 1] - t[i0] == pytest.approx(1.0, abs=0.02)
    # a reading that keeps ramping never settles; the last window before the limit is kept
    ramp = 300 + 10 * t
    i0, i1, ok = find_settled_window(t, ramp, SettleCriterion(window_s=1.0, max_wait_s=5.0))
    assert not ok and t[i1 - 1] <= 5.01


def test_settle_criterion_validates():
    with pytest.raises(UsageError, match="window_s"):
        SettleCriterion(window_s=0)
    with pytest.raises(UsageError, match="max_wait_s"):
        SettleCriterion(window_s=5, max_wait_s=2)


def test_reference_alignment_recovers_the_lag_and_the_curve():
    sensor = FSRSensor.ideal(FSRParams(hysteresis=0, creep=0), seed=5)
    t = np.arange(0, 60, 0.01)
    force = 7.5 - 7.0 * np.cos(2 * np.pi * t / 12.0) + 0.5 * np.sin(2 * np.pi * t / 3.7)
    counts = sensor.counts_series(force, t).astype(float)
    lag_true = 3.21  # load-cell clock is ahead of the recording by 3.21 s
    t_ref = np.arange(-5, 70, 0.02)
    f_ref = np.interp(t_ref - lag_true, t, force)
    lag, corr = align_reference(t, counts, t_ref, f_ref)
    assert lag == pytest.approx(lag_true, abs=0.01) and corr > 0.9
    pts = reference_points(t, counts, t_ref, f_ref, lag_s=lag)
    curve = fit_sensor(pts, sensor="left", method="reference")
    test = np.array([2.0, 5.0, 9.0, 12.0])
    f, _ = counts_to_newtons(sensor.ideal_counts(test), curve)
    np.testing.assert_allclose(f, test, atol=0.01 * 15)
    with pytest.raises(CalibrationError, match="does not match"):
        align_reference(t, counts, t_ref, np.random.default_rng(1).normal(size=t_ref.size))


def test_circuit_validates():
    with pytest.raises(UsageError, match="r_m_ohm"):
        Circuit(r_m_ohm=-1)
    assert Circuit(adc_bits=12).adc_max == 4095


# -- properties -------------------------------------------------------------------------------

REFUSED: list[int] = []
ACCEPTED: list[int] = []


@settings(max_examples=25, deadline=None)
@given(
    k=st.floats(3e-6, 3e-4),
    n=st.floats(0.6, 1.6),
    sat=st.one_of(st.none(), st.floats(5e-4, 2e-2)),
    noise=st.floats(0.0, 1.5),
    model=st.sampled_from(["power_law", "pchip_loglog"]),
    seed=st.integers(0, 1000),
)
def test_any_fitted_curve_is_monotone_and_flags_are_consistent(k, n, sat, noise, model, seed):
    rng = np.random.default_rng(seed)
    g_lin = k * np.array(LOADS) ** n
    g = g_lin if sat is None else g_lin / (1 + g_lin / sat)
    g[0] = 0.0
    c = conductance_to_counts(g) + rng.normal(0, noise / 10, g.size)
    c = np.clip(c, 0, 1023)
    try:
        curve = fit_sensor(_pts(list(c)), sensor="left", models=(model,))
    except CalibrationError as exc:  # only legitimate refusals (saturated or flat top)
        REFUSED.append(1)
        assert "non-monotone" in str(exc) or "too few" in str(exc) or "never" in str(exc)
        return
    ACCEPTED.append(1)
    grid = np.linspace(0, 1023, 2047)
    f, flags = counts_to_newtons(grid, curve)
    assert np.all(np.isfinite(f))
    assert np.all(np.diff(f) >= -1e-9)
    inside = (grid >= curve.range_counts[0]) & (grid <= curve.range_counts[1])
    inside &= grid < curve.saturation_counts
    assert not flags[inside].any()
    assert np.all(flags[~inside] != 0)
    assert np.all(f[flags & FLAG_BELOW_BREAK != 0] == 0.0)


def test_the_property_test_mostly_fits():
    # runs after the property test (file order): most random curves must be accepted
    assert len(ACCEPTED) >= 3 * len(REFUSED), (len(ACCEPTED), len(REFUSED))
