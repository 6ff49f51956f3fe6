"""FSR calibration curves: the divider, the two curve models and applying a fitted curve.

ADC counts -> FSR conductance (:func:`counts_to_conductance_S`) -> newtons (one of
:data:`MODELS`), per sensor; :class:`SensorCurve` is one fitted curve and
:func:`counts_to_newtons` applies it with a flag per reading. The maths is described in
:mod:`dataset.calibration`, which re-exports every public name of this module.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dataset.errors import CalibrationError, FormatError, UsageError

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


def fit_model(model: str, load_N: np.ndarray, counts: np.ndarray, circuit: Circuit) -> dict:
    """The parameters of ``model`` fitted to readings ``counts`` at loads ``load_N``."""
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
