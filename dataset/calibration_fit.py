"""Fitting a calibration curve to settled readings at known loads (:func:`fit_sensor`).

The break threshold, the monotonicity check, the leave-one-load-out choice between the curve
models, the saturation point and the hysteresis report (see :mod:`dataset.calibration`, which
re-exports :func:`fit_sensor` and :func:`utc_now`).
"""

from __future__ import annotations

import datetime as _dt
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dataset.calibration_curves import (
    MIN_LOADS,
    MODELS,
    SATURATION_FS_PER_COUNT,
    SENSOR_CHANNEL,
    SENSOR_NAMES,
    Circuit,
    LoadPoint,
    SensorCurve,
    fit_model,
    model_force_N,
)
from dataset.errors import CalibrationError, UsageError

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
        params = fit_model(model, load_N[keep], counts[keep], circuit)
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
        fitted[m] = fit_model(m, fl, fc, circuit)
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

