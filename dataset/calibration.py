"""FSR calibration maths: ADC counts -> FSR conductance -> newtons, per sensor.

Pure functions and small value objects; no ports, no files except the JSON calibration
format ("gripforce.calibration" v1, see docs/formats/calibration.md), which this module owns.

The chain, for one FSR 402 read through a voltage divider by a 10-bit ADC:

1. Divider inverse (:func:`counts_to_conductance_S`). The FSR sits between Vcc and the ADC
   input, the measuring resistor R_M between the input and ground, so
   ``V_out = Vcc * R_M / (R_M + R_FSR)``. The ADC is ratiometric (its reference is the same
   Vcc), and the counts are read as the ratio ``counts / (2**adc_bits - 1)`` (the convention of
   Arduino's ``map(counts, 0, 1023, 0, 5000)`` used by the hobbyist code), so
   ``G_FSR = 1 / R_FSR = ratio / (R_M * (1 - ratio))``. Vcc cancels; it is kept as a
   documented circuit constant.
2. A curve from conductance to force, one of two models, fitted to settled readings at known
   loads:

   * ``"power_law"`` (physical): below the break force the FSR is open (> 10 MOhm, the ADC
     reads ~0); above it the conductance grows as a power of force and saturates softly:
     ``G(F) = G_lin / (1 + G_lin / G_sat)`` with ``G_lin = k * F**n``. Inverse in closed form:
     ``F = ((G / (1 - G / G_sat)) / k) ** (1 / n)``. Parameters ``gain_S`` (k, siemens at 1 N),
     ``exponent`` (n), ``saturation_S`` (G_sat; ``null`` = no saturation seen).
   * ``"pchip_loglog"`` (non-parametric): a monotone PCHIP through the settled points in
     (log G, log F); it is exact at the loads and never overshoots between them. Beyond the
     outermost loads it continues as the end segment's power law (flagged, see below).

   The model with the lower leave-one-load-out RMS force error (each interior load predicted
   by a curve fitted without it) is chosen; both errors are stored.
3. :func:`counts_to_newtons` applies a curve to any array of counts and returns a flag per
   reading: bit 0 (:data:`FLAG_BELOW_BREAK`) the reading is at the no-load level (force
   reported as 0 N, the true force is somewhere below the break force); bit 1
   (:data:`FLAG_SATURATED`) the sensor no longer resolves force (one count is worth more than
   :data:`SATURATION_FS_PER_COUNT` of full scale, or the ADC is at its rail); the reported
   force is the lower bound at the saturation point; bit 2 (:data:`FLAG_OUT_OF_RANGE`) the
   reading lies outside the calibrated range of counts (between the break and the lowest load,
   or above the highest load): the value is the model's continuation, not a measurement.

Hysteresis: the calibration goes up through the loads and back down; the curve is fitted to
the midline (mean of the up and down readings at each load), and the difference between the
two passes, converted to newtons, is reported per load (``hysteresis``), so a user knows the
error band of a reading whose history is unknown (about +/- half the up-down difference).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dataset.errors import CalibrationError, FormatError, UsageError
from dataset.jsonutil import read_json_file, write_new_text

SCHEMA = "gripforce.calibration"
SCHEMA_VERSION = 1

#: Sensor names, in ADC channel order (A0 = left, A1 = right).
SENSOR_NAMES: tuple[str, ...] = ("left", "right")
SENSOR_CHANNEL: dict[str, int] = {"left": 0, "right": 1}

FLAG_BELOW_BREAK = 1
FLAG_SATURATED = 2
FLAG_OUT_OF_RANGE = 4

MODELS: tuple[str, ...] = ("power_law", "pchip_loglog")

#: Fewest distinct loads above the break force a calibration accepts (4 leaves 2 interior
#: loads for the leave-one-load-out model choice).
MIN_LOADS = 4
#: A reading is "saturated" where one ADC count is worth more than this fraction of full scale.
SATURATION_FS_PER_COUNT = 0.05
#: Standard gravity, for "2.00 N (204 g)" prompts.
G_STANDARD_M_S2 = 9.80665


# --------------------------------------------------------------------------------------------
# Circuit and the divider


@dataclass(frozen=True, kw_only=True)
class Circuit:
    """The divider and ADC in front of one FSR (documented defaults of the gripforce rig)."""

    # Measuring resistor between the ADC input and ground, ohms.
    r_m_ohm: float = 10_000.0
    # Divider supply, volts (also the ADC reference: the reading is ratiometric).
    vcc_V: float = 5.0
    # ADC resolution; full scale is 2**adc_bits - 1 counts.
    adc_bits: int = 10

    def __post_init__(self) -> None:
        if not (math.isfinite(self.r_m_ohm) and self.r_m_ohm > 0):
            raise UsageError(f"r_m_ohm must be a positive resistance, got {self.r_m_ohm!r}")
        if not (math.isfinite(self.vcc_V) and self.vcc_V > 0):
            raise UsageError(f"vcc_V must be a positive voltage, got {self.vcc_V!r}")
        if not (isinstance(self.adc_bits, int) and 1 <= self.adc_bits <= 24):
            raise UsageError(f"adc_bits must be an integer 1..24, got {self.adc_bits!r}")

    @property
    def adc_max(self) -> int:
        """Highest ADC code (1023 for 10 bits)."""
        return (1 << self.adc_bits) - 1

    def to_dict(self) -> dict[str, Any]:
        return {"r_m_ohm": self.r_m_ohm, "vcc_V": self.vcc_V, "adc_bits": self.adc_bits}


def counts_to_conductance_S(
    counts: Any, r_m_ohm: float = 10_000.0, vcc_V: float = 5.0, adc_bits: int = 10
) -> np.ndarray:
    """Divider inverse: ADC counts -> FSR conductance in siemens (vectorised).

    ``ratio = counts / (2**adc_bits - 1)``; ``G = ratio / (r_m_ohm * (1 - ratio))``.
    counts: any shape, int or float (averaged counts are fine). Returns float64 of the same
    shape: 0 for counts <= 0, ``inf`` for counts at or above full scale (the FSR looks like a
    short), NaN stays NaN. ``vcc_V`` cancels (ratiometric ADC) and is only validated.
    """
    if not (r_m_ohm > 0 and vcc_V > 0):
        raise UsageError(f"r_m_ohm and vcc_V must be positive, got {r_m_ohm!r}, {vcc_V!r}")
    full = float((1 << int(adc_bits)) - 1)
    c = np.asarray(counts, dtype=np.float64)
    ratio = np.clip(c / full, 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        g = ratio / (r_m_ohm * (1.0 - ratio))
    g = np.where(ratio >= 1.0, np.inf, g)
    return np.where(np.isnan(c), np.nan, g)


def conductance_to_counts(
    conductance_S: Any, r_m_ohm: float = 10_000.0, vcc_V: float = 5.0, adc_bits: int = 10
) -> np.ndarray:
    """Divider forward: FSR conductance (S) -> ideal, unrounded ADC counts (vectorised).

    ``counts = (2**adc_bits - 1) * G R_M / (1 + G R_M)``; inf -> full scale.
    """
    if not (r_m_ohm > 0 and vcc_V > 0):
        raise UsageError(f"r_m_ohm and vcc_V must be positive, got {r_m_ohm!r}, {vcc_V!r}")
    full = float((1 << int(adc_bits)) - 1)
    g = np.maximum(np.asarray(conductance_S, dtype=np.float64), 0.0)
    x = g * r_m_ohm
    with np.errstate(invalid="ignore"):
        ratio = np.where(np.isinf(x), 1.0, x / (1.0 + x))
    return full * ratio


def hobbyist_counts_to_newtons(counts: Any) -> np.ndarray:
    """The widely copied FSR conversion (10 kOhm to ground, 5 V, 10-bit ADC), in float.

    ``V_mV = counts * 5000 / 1023``; ``R = (5000 - V) * 10000 / V``; ``G_uS = 1e6 / R``;
    ``F = G_uS / 80`` N if ``G_uS <= 1000`` else ``(G_uS - 1000) / 30`` N (note the jump
    back towards 0 N just above 1000 uS: that is how the original code behaves). Its own
    authors call it rough (about 10% sensor to sensor). Kept for comparison only.
    counts: any shape; returns float64 newtons of the same shape (0 for 0 counts).
    """
    c = np.asarray(counts, dtype=np.float64)
    g_uS = counts_to_conductance_S(c) * 1e6
    with np.errstate(invalid="ignore"):
        f = np.where(g_uS <= 1000.0, g_uS / 80.0, (g_uS - 1000.0) / 30.0)
    return np.where(np.isnan(c), np.nan, f)


def newtons_to_grams(force_N: float) -> float:
    """Mass that weighs ``force_N`` under standard gravity, in grams (for load prompts)."""
    return force_N / G_STANDARD_M_S2 * 1000.0


# --------------------------------------------------------------------------------------------
# The two curve models (conductance <-> force)


def _power_law_force(g: np.ndarray, params: Mapping[str, Any]) -> np.ndarray:
    k = float(params["gain_S"])
    n = float(params["exponent"])
    g_sat = params.get("saturation_S")
    s = 0.0 if g_sat is None else 1.0 / float(g_sat)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        denom = 1.0 - s * g
        g_lin = np.where(denom > 0, g / denom, np.inf)
        f = np.power(np.maximum(g_lin, 0.0) / k, 1.0 / n)
    return f


def _power_law_conductance(force_N: np.ndarray, params: Mapping[str, Any]) -> np.ndarray:
    k = float(params["gain_S"])
    n = float(params["exponent"])
    g_sat = params.get("saturation_S")
    s = 0.0 if g_sat is None else 1.0 / float(g_sat)
    g_lin = k * np.power(np.maximum(force_N, 0.0), n)
    return g_lin / (1.0 + s * g_lin)


def _fit_power_law(load_N: np.ndarray, g: np.ndarray) -> dict[str, Any]:
    """Least squares in log conductance; saturation only fitted with >= 4 points."""
    from scipy.optimize import least_squares  # lazy: keeps `rig` start-up fast

    logf = np.log(load_N)
    logg = np.log(g)
    n0, a0 = np.polyfit(logf, logg, 1)
    n0 = float(np.clip(n0, 0.3, 3.0))
    g_max = float(g.max())

    def model(theta: np.ndarray) -> np.ndarray:
        a, n, u = theta
        g_lin = np.exp(a + n * logf)
        return np.log(g_lin) - np.log1p(u / g_max * g_lin)

    def resid(theta: np.ndarray) -> np.ndarray:
        return model(theta) - logg

    if len(load_N) >= 4:
        best = None
        for u0 in (0.0, 0.3, 0.7):
            x0 = np.array([a0, n0, u0])
            sol = least_squares(
                resid, x0, bounds=([-60.0, 0.2, 0.0], [60.0, 5.0, 0.99]), method="trf"
            )
            if best is None or sol.cost < best.cost:
                best = sol
        assert best is not None
        a, n, u = (float(v) for v in best.x)
    else:
        sol = least_squares(lambda th: model(np.array([th[0], th[1], 0.0])) - logg, [a0, n0])
        a, n = (float(v) for v in sol.x)
        u = 0.0
    g_sat = None if u <= 1e-9 else g_max / u
    return {"gain_S": math.exp(a), "exponent": n, "saturation_S": g_sat}


def _pchip_parts(params: Mapping[str, Any], circuit: Circuit) -> tuple[np.ndarray, np.ndarray]:
    c = np.asarray(params["knots_counts"], dtype=np.float64)
    f = np.asarray(params["knots_force_N"], dtype=np.float64)
    x = np.log(counts_to_conductance_S(c, circuit.r_m_ohm, circuit.vcc_V, circuit.adc_bits))
    return x, np.log(f)


def _pchip_force(g: np.ndarray, params: Mapping[str, Any], circuit: Circuit) -> np.ndarray:
    from scipy.interpolate import PchipInterpolator  # lazy: keeps `rig` start-up fast

    x, y = _pchip_parts(params, circuit)
    interp = PchipInterpolator(x, y, extrapolate=False)
    d = interp.derivative()
    slope_lo, slope_hi = float(d(x[0])), float(d(x[-1]))
    with np.errstate(divide="ignore", invalid="ignore"):
        lg = np.log(g)
    inside = np.clip(lg, x[0], x[-1])
    out = interp(inside)
    out = np.where(lg < x[0], y[0] + slope_lo * (lg - x[0]), out)
    out = np.where(lg > x[-1], y[-1] + slope_hi * (lg - x[-1]), out)
    with np.errstate(over="ignore"):
        f = np.exp(out)
    f = np.where(g <= 0, 0.0, f)
    return np.where(np.isinf(g), np.inf, f)


def _fit_pchip(load_N: np.ndarray, counts: np.ndarray) -> dict[str, Any]:
    return {
        "knots_counts": [float(v) for v in counts],
        "knots_force_N": [float(v) for v in load_N],
    }


def _fit_model(model: str, load_N: np.ndarray, counts: np.ndarray, circuit: Circuit) -> dict:
    if model == "power_law":
        g = counts_to_conductance_S(counts, circuit.r_m_ohm, circuit.vcc_V, circuit.adc_bits)
        return _fit_power_law(load_N, g)
    if model == "pchip_loglog":
        return _fit_pchip(load_N, counts)
    raise UsageError(f"unknown calibration model {model!r}; known: {', '.join(MODELS)}")


def model_force_N(model: str, params: Mapping[str, Any], counts: Any, circuit: Circuit):
    """Raw model evaluation (no flags, no clamping): counts -> force in N, float64 array."""
    g = counts_to_conductance_S(counts, circuit.r_m_ohm, circuit.vcc_V, circuit.adc_bits)
    if model == "power_law":
        f = _power_law_force(g, params)
    elif model == "pchip_loglog":
        f = _pchip_force(g, params, circuit)
    else:
        raise FormatError(f"unknown calibration model {model!r}; known: {', '.join(MODELS)}")
    return np.where(np.isnan(g), np.nan, f)


# --------------------------------------------------------------------------------------------
# Calibration points and the fitted curve


@dataclass(frozen=True, kw_only=True)
class LoadPoint:
    """One settled reading of one sensor under one known load."""

    # Known load, newtons.
    load_N: float
    # "up" (loads increasing) or "down" (coming back).
    direction: str = "up"
    # Mean ADC counts over the settled window.
    counts_mean: float
    # Standard deviation of the counts over the window.
    counts_std: float = 0.0
    # Samples in the window.
    n_samples: int = 1
    # Whether the stability criterion was met (False: window taken at the time limit).
    settled: bool = True
    # Time from the start of the measurement to the start of the kept window, seconds.
    settle_time_s: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.load_N) and self.load_N >= 0):
            raise CalibrationError(f"load must be a finite force >= 0 N, got {self.load_N!r}")
        if self.direction not in ("up", "down"):
            raise CalibrationError(f"direction must be 'up' or 'down', got {self.direction!r}")
        if not math.isfinite(self.counts_mean):
            raise CalibrationError(f"no valid reading at {self.load_N:g} N (counts are NaN)")

    def to_dict(self) -> dict[str, Any]:
        return {
            "load_N": self.load_N,
            "direction": self.direction,
            "counts_mean": self.counts_mean,
            "counts_std": self.counts_std,
            "n_samples": self.n_samples,
            "settled": self.settled,
            "settle_time_s": self.settle_time_s,
        }


@dataclass(frozen=True, kw_only=True)
class SensorCurve:
    """A fitted counts -> newtons curve for one sensor, with everything needed to apply it.

    The fields mirror one entry of ``sensors`` in the JSON file (docs/formats/calibration.md).
    """

    sensor: str
    model: str
    params: dict[str, Any]
    circuit: Circuit = field(default_factory=Circuit)
    # Readings below this (counts) are at the no-load level.
    break_counts: float
    # Readings at or above this (counts) no longer resolve force.
    saturation_counts: float
    # Calibrated range: counts at the lowest and highest load above the break.
    range_counts: tuple[float, float]
    range_N: tuple[float, float]
    sensor_id: str = ""
    date_utc: str = ""
    # Everything else stored in the file (points, residuals, hysteresis, model selection).
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.sensor not in SENSOR_NAMES:
            raise FormatError(f"sensor must be one of {SENSOR_NAMES}, got {self.sensor!r}")
        if self.model not in MODELS:
            raise FormatError(f"unknown calibration model {self.model!r}; known: {MODELS}")
        lo, hi = self.range_counts
        if not (lo < hi):
            raise FormatError(f"{self.sensor}: range_counts must be increasing, got {lo}, {hi}")

    @property
    def full_scale_N(self) -> float:
        return float(self.range_N[1])

    def force_N(self, counts: Any) -> np.ndarray:
        """Force only (see :func:`counts_to_newtons` for the flags)."""
        return counts_to_newtons(counts, self)[0]

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "sensor": self.sensor,
            "channel": SENSOR_CHANNEL[self.sensor],
            "sensor_id": self.sensor_id,
            "date_utc": self.date_utc,
            "circuit": self.circuit.to_dict(),
            "model": self.model,
            "params": self.params,
            "valid_range": {"force_N": list(self.range_N), "counts": list(self.range_counts)},
            "break_counts": self.break_counts,
            "saturation_counts": self.saturation_counts,
        }
        d.update(self.info)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], *, where: str = "") -> SensorCurve:
        problems: list[str] = []
        for key in ("sensor", "model", "params", "circuit", "valid_range", "break_counts",
                    "saturation_counts"):
            if key not in d:
                problems.append(f"missing '{key}'")
        if problems:
            raise FormatError(f"{where}: " + "; ".join(problems))
        try:
            circuit = Circuit(**d["circuit"])
            vr = d["valid_range"]
            curve = cls(
                sensor=d["sensor"],
                model=d["model"],
                params=dict(d["params"]),
                circuit=circuit,
                break_counts=float(d["break_counts"]),
                saturation_counts=float(d["saturation_counts"]),
                range_counts=(float(vr["counts"][0]), float(vr["counts"][1])),
                range_N=(float(vr["force_N"][0]), float(vr["force_N"][1])),
                sensor_id=str(d.get("sensor_id", "")),
                date_utc=str(d.get("date_utc", "")),
                info={k: v for k, v in d.items() if k not in _CURVE_KEYS},
            )
            # Evaluate once so a broken parameter set fails at load time, not mid-build.
            model_force_N(curve.model, curve.params, np.array(curve.range_counts), circuit)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            if isinstance(exc, FormatError):
                raise FormatError(f"{where}: {exc}") from exc
            raise FormatError(f"{where}: bad curve entry ({exc!r})") from exc
        return curve


_CURVE_KEYS = {"sensor", "channel", "sensor_id", "date_utc", "circuit", "model", "params",
               "valid_range", "break_counts", "saturation_counts"}


def counts_to_newtons(counts: Any, curve: SensorCurve) -> tuple[np.ndarray, np.ndarray]:
    """ADC counts -> (force_N float64, flags uint8), vectorised, same shape as ``counts``.

    flags: bit 0 below break (force reported 0 N), bit 1 saturated (force reported as the
    lower bound at the saturation point), bit 2 outside the calibrated range of counts (value
    is the model's continuation). NaN counts give NaN force with bit 2 set.
    """
    c = np.asarray(counts, dtype=np.float64)
    f = np.asarray(model_force_N(curve.model, curve.params, c, curve.circuit), dtype=np.float64)
    flags = np.zeros(c.shape, dtype=np.uint8)
    nan = np.isnan(c)
    below = c < curve.break_counts
    sat = c >= curve.saturation_counts
    lo, hi = curve.range_counts
    out = ((c < lo) & ~below) | (c > hi) | nan
    f_sat = float(model_force_N(curve.model, curve.params, curve.saturation_counts,
                                curve.circuit))
    f = np.where(sat, f_sat, f)
    f = np.where(below, 0.0, f)
    f = np.where(nan, np.nan, f)
    flags |= np.where(below, FLAG_BELOW_BREAK, 0).astype(np.uint8)
    flags |= np.where(sat, FLAG_SATURATED, 0).astype(np.uint8)
    flags |= np.where(out, FLAG_OUT_OF_RANGE, 0).astype(np.uint8)
    return f, flags


# --------------------------------------------------------------------------------------------
# Fitting


def _group_points(points: Sequence[LoadPoint]) -> dict[float, dict[str, list[LoadPoint]]]:
    by_load: dict[float, dict[str, list[LoadPoint]]] = {}
    for p in points:
        key = round(float(p.load_N), 9)
        by_load.setdefault(key, {"up": [], "down": []})[p.direction].append(p)
    return dict(sorted(by_load.items()))


def _mean_counts(ps: Sequence[LoadPoint]) -> float:
    w = np.array([max(p.n_samples, 1) for p in ps], dtype=np.float64)
    c = np.array([p.counts_mean for p in ps], dtype=np.float64)
    return float(np.sum(w * c) / np.sum(w))


def _lolo_errors(
    model: str, load_N: np.ndarray, counts: np.ndarray, circuit: Circuit
) -> np.ndarray:
    """Leave-one-load-out force errors (N) at the interior loads."""
    errs = []
    for i in range(1, len(load_N) - 1):
        keep = np.ones(len(load_N), dtype=bool)
        keep[i] = False
        params = _fit_model(model, load_N[keep], counts[keep], circuit)
        f = float(model_force_N(model, params, counts[i], circuit))
        errs.append(f - load_N[i])
    return np.asarray(errs, dtype=np.float64)


def _saturation_counts(
    model: str, params: Mapping[str, Any], circuit: Circuit, start: float, full_scale_N: float
) -> float:
    """First count where one more count adds > SATURATION_FS_PER_COUNT of full scale."""
    grid = np.arange(math.floor(start), circuit.adc_max + 1, dtype=np.float64)
    f = model_force_N(model, params, grid, circuit)
    with np.errstate(invalid="ignore"):
        step = np.diff(f)
    bad = ~np.isfinite(step) | (step > SATURATION_FS_PER_COUNT * full_scale_N)
    bad &= grid[:-1] >= start
    idx = np.flatnonzero(bad)
    return float(grid[idx[0]]) if idx.size else float(circuit.adc_max)


@dataclass(frozen=True)
class _LoadTable:
    """The readings grouped by load: per distinct load (ascending) the mean counts of the up
    and down passes (NaN where a pass has none), their midline, and the largest spread."""

    loads: np.ndarray
    up: np.ndarray
    down: np.ndarray
    mid: np.ndarray
    std: np.ndarray

    @classmethod
    def of(cls, points: Sequence[LoadPoint]) -> _LoadTable:
        groups = _group_points(points)
        up = np.array([_mean_counts(g["up"]) if g["up"] else np.nan for g in groups.values()])
        down = np.array([_mean_counts(g["down"]) if g["down"] else np.nan
                         for g in groups.values()])
        return cls(
            loads=np.array(list(groups), dtype=np.float64),
            up=up,
            down=down,
            mid=np.where(np.isnan(up), down, np.where(np.isnan(down), up, (up + down) / 2.0)),
            std=np.array([max(p.counts_std for ps in g.values() for p in ps)
                          for g in groups.values()]),
        )


def _break_threshold(t: _LoadTable, sensor: str) -> tuple[float, np.ndarray]:
    """The break threshold (counts) and the mask of loads that read above it.

    An FSR below its break force is open: the no-load level (plus 4 standard deviations)
    is the threshold. Raises CalibrationError when too few loads respond."""
    zero = t.loads <= 1e-9
    if zero.any():
        floor = float(np.max(np.fmax(t.up[zero], np.nan_to_num(t.down[zero], nan=-1.0))))
        floor += 4.0 * float(np.max(t.std[zero])) + 1.0
    else:
        floor = 1.0
    loaded = ~zero
    if not loaded.any():
        raise CalibrationError(
            f"too few loads for the {sensor} sensor: only 0 N; need at least {MIN_LOADS} "
            "distinct loads above the break force, e.g. --loads 0,0.5,1,2,5,10,15"
        )
    peak = float(np.nanmax(t.mid[loaded]))
    if peak < max(floor, 3.0) + 2.0:
        raise CalibrationError(
            f"the {sensor} sensor never responded: it read {np.nanmin(t.mid):.0f}..{peak:.0f} "
            f"counts for loads up to {t.loads.max():g} N; check that the FSR and the 10 kOhm "
            f"resistor are wired to A{SENSOR_CHANNEL[sensor]} and that the load sits on the "
            "active area"
        )
    break_counts = float(min(floor, 0.5 * peak))
    responding = loaded & (t.mid > break_counts)
    if responding.sum() < MIN_LOADS:
        got = ", ".join(f"{v:g}" for v in t.loads[responding]) or "none"
        raise CalibrationError(
            f"too few loads for the {sensor} sensor: {int(responding.sum())} distinct loads "
            f"above the break force ({got} N); need at least {MIN_LOADS}, spanning the range "
            "you will measure, e.g. --loads 0,0.5,1,2,5,10,15"
        )
    # Loads that gave no reading above the no-load level must all lie below the responding ones.
    dead = loaded & ~responding
    if dead.any() and t.loads[dead].max() > t.loads[responding].min():
        bad = t.loads[dead].max()
        raise CalibrationError(
            f"non-monotone data for the {sensor} sensor: {bad:g} N read at the no-load level "
            f"but {t.loads[responding].min():g} N did not; the load slipped off the sensor: "
            "redo that load"
        )
    return break_counts, responding


def _check_monotone(t: _LoadTable, responding: np.ndarray, sensor: str) -> None:
    """Readings must rise with load, on the midline and on each pass (a load that slipped on
    the way down shows on the down pass alone). Raises CalibrationError."""
    fl, fc = t.loads[responding], t.mid[responding]
    tol = np.maximum(0.25, 0.5 * t.std[responding])
    for i in range(1, len(fc)):
        if fc[i] - fc[i - 1] < tol[i]:
            raise CalibrationError(
                f"non-monotone data for the {sensor} sensor: {fc[i - 1]:.1f} counts at "
                f"{fl[i - 1]:g} N but {fc[i]:.1f} counts at {fl[i]:g} N (readings must rise "
                "with load); the load probably slipped or was off-centre, or the sensor is "
                "saturated: redo the calibration, or drop loads above the sensor's range"
            )
    for name, arr in (("up", t.up), ("down", t.down)):
        ok = ~np.isnan(arr[responding])
        a, la, sa = arr[responding][ok], fl[ok], t.std[responding][ok]
        drop = np.flatnonzero(np.diff(a) < -np.maximum(1.0, 3.0 * sa[1:]))
        if drop.size:
            i = int(drop[0])
            raise CalibrationError(
                f"non-monotone data for the {sensor} sensor on the {name} pass: "
                f"{a[i]:.1f} counts at {la[i]:g} N but {a[i + 1]:.1f} at {la[i + 1]:g} N; "
                "redo the calibration"
            )


def _select_model(
    models: Sequence[str], fl: np.ndarray, fc: np.ndarray, circuit: Circuit
) -> tuple[str, dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """Fit every candidate model; choose the one with the least leave-one-load-out RMS error.
    Returns (chosen, fitted params per model, LOLO errors per model)."""
    lolo: dict[str, dict[str, Any]] = {}
    fitted: dict[str, dict[str, Any]] = {}
    for m in models:
        fitted[m] = _fit_model(m, fl, fc, circuit)
        e = _lolo_errors(m, fl, fc, circuit)
        lolo[m] = {
            "rms_N": float(np.sqrt(np.mean(e**2))),
            "max_abs_N": float(np.max(np.abs(e))),
            "errors_N": [float(v) for v in e],
        }
    return min(models, key=lambda m: lolo[m]["rms_N"]), fitted, lolo


def _hysteresis(
    fl: np.ndarray, up: np.ndarray, down: np.ndarray, f_up: np.ndarray, f_down: np.ndarray,
    full_scale: float,
) -> dict[str, Any]:
    """Hysteresis (down - up, in N) at every load above the break, and its summaries."""
    per_load = []
    for i, load in enumerate(fl):
        entry: dict[str, Any] = {
            "load_N": float(load),
            "counts_up": _f(up[i]),
            "counts_down": _f(down[i]),
            "force_up_N": _f(f_up[i]),
            "force_down_N": _f(f_down[i]),
        }
        if not (np.isnan(f_up[i]) or np.isnan(f_down[i])):
            entry["diff_N"] = float(f_down[i] - f_up[i])
            entry["fraction"] = float((f_down[i] - f_up[i]) / load)
        per_load.append(entry)
    diffs = np.array([e["diff_N"] for e in per_load if "diff_N" in e])
    fracs = np.array([e["fraction"] for e in per_load if "fraction" in e])
    return {
        "measured": bool(diffs.size),
        "per_load": per_load,
        "max_N": float(np.max(np.abs(diffs))) if diffs.size else None,
        "max_fraction": float(np.max(np.abs(fracs))) if fracs.size else None,
        "mean_fraction": float(np.mean(fracs)) if fracs.size else None,
        "max_fraction_of_full_scale": (
            float(np.max(np.abs(diffs)) / full_scale) if diffs.size else None
        ),
        # Half the up/down difference: the error band of a reading whose history is unknown.
        "band_N": float(np.max(np.abs(diffs)) / 2.0) if diffs.size else None,
    }


def fit_sensor(
    points: Sequence[LoadPoint],
    *,
    sensor: str,
    sensor_id: str = "",
    circuit: Circuit | None = None,
    models: Sequence[str] = MODELS,
    date_utc: str | None = None,
    method: str = "loads",
) -> SensorCurve:
    """Fit a counts -> newtons curve for one sensor from settled readings at known loads.

    points: the up pass and (optionally) the down pass, any order; several points at the same
    load and direction are averaged (weighted by samples). The curve is fitted to the midline
    (mean of up and down at each load). Raises CalibrationError when the data cannot give a
    trustworthy curve: a sensor that never responds, fewer than MIN_LOADS distinct loads above
    the break force, readings that do not increase with load.
    """
    circuit = circuit or Circuit()
    if sensor not in SENSOR_NAMES:
        raise UsageError(f"sensor must be one of {', '.join(SENSOR_NAMES)}, got {sensor!r}")
    for m in models:
        if m not in MODELS:
            raise UsageError(f"unknown calibration model {m!r}; known: {', '.join(MODELS)}")
    if not points:
        raise CalibrationError(f"{sensor} sensor: no calibration readings")
    t = _LoadTable.of(points)
    break_counts, responding = _break_threshold(t, sensor)
    _check_monotone(t, responding, sensor)
    fl, fc = t.loads[responding], t.mid[responding]
    up, down = t.up[responding], t.down[responding]

    chosen, fitted, lolo = _select_model(models, fl, fc, circuit)
    params = fitted[chosen]
    full_scale = float(fl.max())

    def f_of(c: Any) -> np.ndarray:
        return np.asarray(model_force_N(chosen, params, c, circuit), dtype=np.float64)

    sat = _saturation_counts(chosen, params, circuit, float(fc[-1]), full_scale)
    sat = min(max(sat, float(fc[-1]) + 0.5), float(circuit.adc_max))

    f_up, f_down = f_of(up), f_of(down)
    both = np.concatenate([f_up[~np.isnan(f_up)] - fl[~np.isnan(f_up)],
                           f_down[~np.isnan(f_down)] - fl[~np.isnan(f_down)]])
    r = f_of(fc) - fl
    info: dict[str, Any] = {
        "method": method,
        "full_scale_N": full_scale,
        "break_force_N": _break_force(chosen, params, circuit, break_counts, t.loads,
                                      responding),
        "points": [p.to_dict() for p in points],
        "residuals": {
            "load_N": [float(v) for v in fl],
            "midline_N": [float(v) for v in r],
            "rms_N": float(np.sqrt(np.mean(r**2))),
            "max_abs_N": float(np.max(np.abs(r))),
            # Worst error of a single-direction reading (fit + hysteresis), N.
            "error_band_N": float(np.max(np.abs(both))) if both.size else float(np.max(np.abs(r))),
        },
        "model_selection": {
            "criterion": "leave-one-load-out RMS force error at interior loads",
            "lolo": lolo,
            "chosen": chosen,
            "candidates": {m: fitted[m] for m in models},
        },
        "hysteresis": _hysteresis(fl, up, down, f_up, f_down, full_scale),
    }
    return SensorCurve(
        sensor=sensor,
        model=chosen,
        params=params,
        circuit=circuit,
        break_counts=break_counts,
        saturation_counts=sat,
        range_counts=(float(fc[0]), float(fc[-1])),
        range_N=(float(fl[0]), float(fl[-1])),
        sensor_id=sensor_id,
        date_utc=date_utc or utc_now(),
        info=info,
    )


def _f(v: float) -> float | None:
    return None if (v is None or not np.isfinite(v)) else float(v)


def _break_force(model, params, circuit, break_counts, loads, responding) -> dict[str, Any]:
    """What the data say about the break force: it lies between ``above_N`` and ``below_N``.

    ``model_at_break_counts_N`` is the curve's value at the no-load threshold; the FSR's steep
    onset below the break force is not modelled, so it is only an indication.
    """
    lo = loads[~responding & (loads > 0)]
    est = float(model_force_N(model, params, break_counts, circuit))
    return {
        "above_N": float(lo.max()) if lo.size else 0.0,
        "below_N": float(loads[responding].min()),
        "model_at_break_counts_N": _f(est),
    }


def utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class Calibration:
    """A calibration file: one :class:`SensorCurve` per sensor ("left", "right")."""

    sensors: dict[str, SensorCurve]
    created_utc: str = ""
    software: str = ""
    source: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.sensors:
            raise CalibrationError("a calibration needs at least one sensor curve")
        for name, curve in self.sensors.items():
            if name != curve.sensor:
                raise FormatError(f"sensor entry {name!r} holds a curve for {curve.sensor!r}")

    def curve(self, sensor: str, *, sensor_id: str | None = None) -> SensorCurve:
        """The curve for ``sensor``; CalibrationError if the file is for another sensor.

        If ``sensor_id`` is given and the file records a different id, that is refused too.
        """
        if sensor not in SENSOR_NAMES:
            raise UsageError(f"sensor must be one of {', '.join(SENSOR_NAMES)}, got {sensor!r}")
        if sensor not in self.sensors:
            have = ", ".join(self.sensors) or "none"
            raise CalibrationError(
                f"this calibration has no curve for the {sensor} sensor (it has: {have}); "
                f"calibrate the {sensor} sensor (rig calibrate --sensor {sensor}) or use the "
                "file made for it"
            )
        c = self.sensors[sensor]
        if sensor_id and c.sensor_id and c.sensor_id != sensor_id:
            raise CalibrationError(
                f"this calibration is for {sensor} sensor id {c.sensor_id!r}, not {sensor_id!r}; "
                "recalibrate after swapping or re-mounting a sensor"
            )
        return c

    def apply(self, adc: Any) -> tuple[np.ndarray, np.ndarray]:
        """Both channels at once: adc (N, 2) counts [left, right] -> force (N, 2), flags (N, 2).

        Refuses (CalibrationError) if either sensor has no curve in this file.
        """
        a = np.asarray(adc)
        if a.ndim != 2 or a.shape[1] != 2:
            raise UsageError(f"adc must have shape (N, 2), got {a.shape}")
        force = np.empty(a.shape, dtype=np.float64)
        flags = np.empty(a.shape, dtype=np.uint8)
        for name, ch in SENSOR_CHANNEL.items():
            force[:, ch], flags[:, ch] = counts_to_newtons(a[:, ch], self.curve(name))
        return force, flags

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "created_utc": self.created_utc or utc_now(),
            "software": self.software or _software(),
            "source": self.source,
            "sensors": {k: self.sensors[k].to_dict() for k in SENSOR_NAMES if k in self.sensors},
        }

    def to_json(self) -> str:
        return json.dumps(_jsonable(self.to_dict()), indent=2, sort_keys=False, allow_nan=False)

    def save(self, path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
        """Write the JSON file; refuses to replace an existing file unless ``overwrite``."""
        return write_new_text(path, self.to_json() + "\n", overwrite=overwrite,
                              hint="choose another name or pass --force")

    @classmethod
    def from_dict(cls, d: Any, *, where: str = "calibration") -> Calibration:
        if not isinstance(d, dict):
            raise FormatError(f"{where}: not a JSON object")
        if d.get("schema") != SCHEMA:
            raise FormatError(
                f"{where}: schema is {d.get('schema')!r}, expected {SCHEMA!r} (not a gripforce "
                "calibration file)"
            )
        if d.get("schema_version") != SCHEMA_VERSION:
            raise FormatError(
                f"{where}: schema_version {d.get('schema_version')!r} is not supported "
                f"(this gripforce reads version {SCHEMA_VERSION})"
            )
        sensors = d.get("sensors")
        if not isinstance(sensors, dict) or not sensors:
            raise FormatError(f"{where}: 'sensors' must be a non-empty object")
        curves = {}
        for name, entry in sensors.items():
            if name not in SENSOR_NAMES:
                raise FormatError(f"{where}: unknown sensor {name!r} (expected left or right)")
            if not isinstance(entry, dict):
                raise FormatError(f"{where}: sensors.{name} must be an object")
            curves[name] = SensorCurve.from_dict(entry, where=f"{where}: sensors.{name}")
        return cls(
            sensors=curves,
            created_utc=str(d.get("created_utc", "")),
            software=str(d.get("software", "")),
            source=dict(d.get("source") or {}),
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Calibration:
        """Read and validate a calibration JSON file (FormatError if it is not one)."""
        p = Path(path)
        hint = "give the calibration JSON made by rig calibrate"
        d = read_json_file(p, "calibration", hint)
        try:
            return cls.from_dict(d, where=str(p))
        except FormatError as exc:
            raise FormatError(f"{exc}; {hint}") from exc


def _software() -> str:
    try:
        from importlib.metadata import version

        return f"gripforce {version('gripforce')}"
    except Exception:  # pragma: no cover - not installed
        return "gripforce"


def _jsonable(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o
