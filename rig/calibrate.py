"""Calibration sessions: the I/O around :mod:`dataset.calibration`.

Three ways to get a calibration (all end in :func:`dataset.calibration.fit_sensor`):

1. Interactive (:func:`run_session` / :func:`calibrate_port`): for each load, ask the user to
   place it ("place 2.00 N (204 g) on the left sensor, press Enter when it rests"), stream
   from the rig while the reading settles (a stability criterion on the MCU clock, not a fixed
   sleep), keep the settled window, then come back down through the same loads to measure
   hysteresis. ``prompt`` is a callback so scripts and tests can drive it (the tests apply
   the load on the virtual rig inside the callback).
2. From a recording plus a loads table (:func:`fit_recording`): a CSV with a header and the
   columns ``t_start_s,t_end_s,load_N`` and optionally ``direction`` (up/down) and ``sensor``
   (left/right); times are seconds since the first sample of the recording, on the MCU clock.
   In each row's window the first settled window is used.
3. Against a reference sensor (:func:`fit_reference`): a load cell under the same FSR logged
   as CSV ``t_s,force_N`` on its own clock; the trace is aligned to the recording by
   cross-correlation and binned into force levels (rising and falling separately).
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from dataset.calibration import (
    MIN_LOADS,
    MODELS,
    SENSOR_CHANNEL,
    SENSOR_NAMES,
    Calibration,
    Circuit,
    LoadPoint,
    SensorCurve,
    fit_sensor,
    newtons_to_grams,
    utc_now,
)
from dataset.errors import CalibrationError, FormatError, UsageError
from dataset.settling import (
    SettleCriterion,
    align_reference,
    find_settled_window,
    reference_points,
    window_is_settled,
)
from rig.errors import RigTimeoutError

# --------------------------------------------------------------------------------------------
# Configuration


def parse_loads(text: str) -> tuple[float, ...]:
    """``"0,0.5,1,2,5,10,15"`` -> loads in N; ``"204g"`` items are grams under standard gravity.

    Loads must be >= 0 and strictly increasing (the session adds the way back down itself).
    """
    out: list[float] = []
    for item in text.replace(";", ",").split(","):
        s = item.strip().lower()
        if not s:
            continue
        try:
            if s.endswith("kg"):
                v = float(s[:-2]) * 9.80665
            elif s.endswith("g"):
                v = float(s[:-1]) * 9.80665e-3
            else:
                v = float(s.removesuffix("n"))
        except ValueError as exc:
            raise UsageError(
                f"--loads: {item.strip()!r} is not a force in N (or grams 'NNNg')"
            ) from exc
        out.append(v)
    _check_loads(out)
    return tuple(out)


def _check_loads(loads: Sequence[float]) -> None:
    if any(not np.isfinite(v) or v < 0 for v in loads):
        raise UsageError(f"--loads must be forces >= 0 N, got {list(loads)}")
    if any(b <= a for a, b in zip(loads, loads[1:], strict=False)):
        raise UsageError(f"--loads must be strictly increasing, got {list(loads)}")
    nonzero = [v for v in loads if v > 0]
    if len(nonzero) < MIN_LOADS:
        raise CalibrationError(
            f"too few loads: {len(nonzero)} above 0 N ({', '.join(f'{v:g}' for v in nonzero)}); "
            f"need at least {MIN_LOADS} spanning the range you will measure, "
            "e.g. --loads 0,0.5,1,2,5,10,15"
        )


@dataclass(frozen=True, kw_only=True)
class SessionConfig:
    """What an interactive calibration session measures."""

    # Sensors to calibrate, one after the other.
    sensors: tuple[str, ...] = ("left",)
    # Loads in N, strictly increasing (the down pass revisits them in reverse).
    loads_N: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0, 15.0)
    # When a reading counts as settled (on the MCU clock).
    settle: SettleCriterion = field(default_factory=SettleCriterion)
    # Come back down through the loads to measure hysteresis.
    down_pass: bool = True
    # Serial numbers / labels of the parts, by sensor name (stored in the file).
    sensor_ids: dict[str, str] = field(default_factory=dict)
    # Divider and ADC constants (documented rig defaults).
    circuit: Circuit = field(default_factory=Circuit)
    # Candidate models (chosen by leave-one-load-out error).
    models: tuple[str, ...] = MODELS
    # Longest wall-clock wait for samples before the rig is declared silent, seconds.
    no_data_timeout_s: float = 3.0

    def __post_init__(self) -> None:
        if not self.sensors:
            raise UsageError("choose at least one sensor (--sensor left|right|both)")
        for s in self.sensors:
            if s not in SENSOR_NAMES:
                raise UsageError(f"--sensor must be left, right or both, got {s!r}")
        if len(set(self.sensors)) != len(self.sensors):
            raise UsageError(f"sensors repeated: {self.sensors}")
        _check_loads(self.loads_N)
        for m in self.models:
            if m not in MODELS:
                raise UsageError(f"unknown model {m!r}; known: {', '.join(MODELS)}")
        if self.no_data_timeout_s <= 0:
            raise UsageError(f"no_data_timeout_s must be > 0, got {self.no_data_timeout_s}")

    def steps(self) -> list[tuple[float, str]]:
        """(load_N, direction) in measuring order: up through all loads, then back down."""
        up = [(v, "up") for v in self.loads_N]
        down = [(v, "down") for v in reversed(self.loads_N[:-1])] if self.down_pass else []
        return up + down


def sensors_from_option(text: str) -> tuple[str, ...]:
    """``left``, ``right`` or ``both`` -> sensor names."""
    t = text.strip().lower()
    if t == "both":
        return SENSOR_NAMES
    if t in SENSOR_NAMES:
        return (t,)
    raise UsageError(f"--sensor must be left, right or both, got {text!r}")


# --------------------------------------------------------------------------------------------
# Interactive session


@dataclass(frozen=True)
class PromptRequest:
    """What the user is asked to do before one measurement."""

    message: str
    sensor: str
    load_N: float
    direction: str
    index: int
    total: int


#: Called before each measurement; returns when the load rests on the sensor.
Prompt = Callable[[PromptRequest], None]


class _RigLike(Protocol):  # the part of rig.device.Rig a session uses
    def start(self, led_ms: int | None = None) -> None: ...
    def stop(self) -> dict[str, int]: ...
    def read(self, timeout_s: float = 0.1, max_samples: int | None = None) -> list[Any]: ...


def prompt_message(sensor: str, load_N: float, direction: str) -> str:
    """The text shown to the user for one step."""
    if load_N <= 0:
        what = f"remove every load from the {sensor} sensor"
        tail = "press Enter when it is free"
    else:
        what = f"place {load_N:.2f} N ({newtons_to_grams(load_N):.0f} g) on the {sensor} sensor"
        tail = "press Enter when it rests"
    lead = "going back down: " if direction == "down" else ""
    return f"{lead}{what}, {tail}"


@dataclass(frozen=True, kw_only=True)
class Measurement:
    """One settled measurement: the summary point and the kept window."""

    point: LoadPoint
    sensor: str
    t_s: np.ndarray  # (n,) seconds on the MCU clock, kept window
    counts: np.ndarray  # (n,) counts, kept window
    n_read: int  # samples read in total for this step


def measure(
    rig: _RigLike,
    *,
    sensor: str,
    load_N: float,
    direction: str,
    settle: SettleCriterion,
    no_data_timeout_s: float = 3.0,
) -> Measurement:
    """Stream until the reading of ``sensor`` settles; return the settled window's summary.

    Starts the stream, reads samples (``adc0`` = left, ``adc1`` = right) and checks the last
    ``settle.window_s`` seconds of MCU time after every batch; stops at the first settled window
    or after ``settle.max_wait_s`` of MCU time (then ``settled`` is False). The stream is stopped
    again before returning, so nothing piles up while the user moves weights.
    """
    attr = f"adc{SENSOR_CHANNEL[sensor]}"
    t_list: list[float] = []
    c_list: list[float] = []
    wrap = 0
    prev_raw: int | None = None
    t0_us: int | None = None
    rig.start()
    completed = False
    try:
        last_data = time.monotonic()
        settled = False
        i0 = 0
        while True:
            batch = rig.read(timeout_s=0.1)
            if not batch:
                if time.monotonic() - last_data > no_data_timeout_s:
                    raise RigTimeoutError(
                        f"no samples from the rig for {no_data_timeout_s:g} s while measuring "
                        f"{load_N:g} N on the {sensor} sensor; check the cable and retry"
                    )
                continue
            last_data = time.monotonic()
            for s in batch:
                raw = int(s.t_mcu_us)
                if prev_raw is not None and raw < prev_raw - (1 << 31):
                    wrap += 1 << 32
                prev_raw = raw
                t_us = raw + wrap
                if t0_us is None:
                    t0_us = t_us
                t_list.append((t_us - t0_us) * 1e-6)
                c_list.append(float(getattr(s, attr)))
            t_end = t_list[-1]
            if t_end >= settle.skip_s + settle.window_s:
                t = np.asarray(t_list)
                i0 = int(np.searchsorted(t, t_end - settle.window_s, side="left"))
                i0 = max(i0, int(np.searchsorted(t, settle.skip_s, side="left")))
                if len(t) - i0 >= 3 and window_is_settled(t[i0:], np.asarray(c_list[i0:]), settle):
                    settled = True
                    break
            if t_end >= settle.max_wait_s:
                break
        completed = True
    finally:
        try:
            rig.stop()
            _drain(rig)
        except Exception:
            if completed:  # otherwise keep the error that got us here (e.g. device lost)
                raise
    t = np.asarray(t_list)
    c = np.asarray(c_list)
    if not settled:
        i0 = int(np.searchsorted(t, t[-1] - settle.window_s, side="left"))
    t_keep, c_keep = t[i0:], c[i0:]
    point = LoadPoint(
        load_N=float(load_N),
        direction=direction,
        counts_mean=float(np.mean(c_keep)),
        counts_std=float(np.std(c_keep)),
        n_samples=int(c_keep.size),
        settled=settled,
        settle_time_s=float(t_keep[0]) if t_keep.size else 0.0,
    )
    return Measurement(point=point, sensor=sensor, t_s=t_keep, counts=c_keep, n_read=len(t_list))


def _drain(rig: _RigLike, max_batches: int = 50) -> None:
    """Discard samples still queued after a stop (bounded: never waits on a live stream)."""
    for _ in range(max_batches):
        if not rig.read(timeout_s=0.02):
            return


@dataclass(frozen=True, kw_only=True)
class SessionResult:
    calibration: Calibration
    measurements: dict[str, list[Measurement]]


def run_session(
    rig: _RigLike,
    config: SessionConfig,
    *,
    prompt: Prompt,
    on_measured: Callable[[Measurement], None] | None = None,
    source: dict[str, Any] | None = None,
) -> SessionResult:
    """Calibrate each configured sensor on an open rig; returns the fitted calibration.

    For every sensor and every step of ``config.steps()``: ``prompt(request)`` (returns when
    the load rests), then :func:`measure`. Unsettled windows are kept but marked in the file.
    Raises CalibrationError (from the fit) when the data cannot give a trustworthy curve.
    """
    steps = config.steps()
    total = len(steps) * len(config.sensors)
    curves: dict[str, SensorCurve] = {}
    measurements: dict[str, list[Measurement]] = {}
    k = 0
    for sensor in config.sensors:
        ms: list[Measurement] = []
        for load, direction in steps:
            k += 1
            prompt(PromptRequest(prompt_message(sensor, load, direction), sensor, load,
                                 direction, k, total))
            m = measure(rig, sensor=sensor, load_N=load, direction=direction,
                        settle=config.settle, no_data_timeout_s=config.no_data_timeout_s)
            ms.append(m)
            if on_measured is not None:
                on_measured(m)
        measurements[sensor] = ms
        curves[sensor] = fit_sensor(
            [m.point for m in ms], sensor=sensor, sensor_id=config.sensor_ids.get(sensor, ""),
            circuit=config.circuit, models=config.models, method="interactive",
        )
    src = {"method": "interactive", "loads_N": list(config.loads_N),
           "settle": _settle_dict(config.settle), "down_pass": config.down_pass}
    src.update(source or {})
    cal = Calibration(sensors=curves, created_utc=utc_now(), source=src)
    return SessionResult(calibration=cal, measurements=measurements)


def calibrate_port(
    url: str,
    config: SessionConfig,
    *,
    prompt: Prompt,
    on_measured: Callable[[Measurement], None] | None = None,
    baud: int = 115200,
) -> SessionResult:
    """Open the rig at ``url`` (a port or a virtual rig's pty) and run :func:`run_session`."""
    from rig.device import Rig

    with Rig.open(url, baud=baud) as rig:
        info = rig.info()
        source = {"port": url, "firmware": info.text}
        return run_session(rig, config, prompt=prompt, on_measured=on_measured, source=source)


def _settle_dict(s: SettleCriterion) -> dict[str, float]:
    return {"window_s": s.window_s, "max_std_counts": s.max_std_counts,
            "max_drift_counts": s.max_drift_counts, "max_drift_fraction": s.max_drift_fraction,
            "skip_s": s.skip_s, "max_wait_s": s.max_wait_s}


# --------------------------------------------------------------------------------------------
# From a recording


@dataclass(frozen=True)
class LoadWindow:
    """One row of a loads table: a known load between two times of a recording."""

    t_start_s: float
    t_end_s: float
    load_N: float
    direction: str | None = None
    sensor: str | None = None


def read_loads_csv(path: str | Path) -> list[LoadWindow]:
    """Read a loads table (see the module doc); FormatError naming every bad row."""
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"loads table {p} does not exist")
    with open(p, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(_no_comments(fh)))
    need = {"t_start_s", "t_end_s", "load_N"}
    if not rows:
        raise FormatError(f"{p}: no rows (expected a header t_start_s,t_end_s,load_N and rows)")
    missing = need - set(rows[0])
    if missing:
        raise FormatError(f"{p}: missing column(s) {', '.join(sorted(missing))} "
                          f"(header must include t_start_s,t_end_s,load_N)")
    out: list[LoadWindow] = []
    problems: list[str] = []
    for i, r in enumerate(rows, start=2):
        try:
            w = LoadWindow(float(r["t_start_s"]), float(r["t_end_s"]), float(r["load_N"]),
                           (r.get("direction") or "").strip().lower() or None,
                           (r.get("sensor") or "").strip().lower() or None)
        except (TypeError, ValueError):
            problems.append(f"line {i}: not numbers")
            continue
        if not w.t_end_s > w.t_start_s:
            problems.append(f"line {i}: t_end_s must be after t_start_s")
        if w.load_N < 0:
            problems.append(f"line {i}: load_N must be >= 0")
        if w.direction not in (None, "up", "down"):
            problems.append(f"line {i}: direction must be up or down")
        if w.sensor not in (None, *SENSOR_NAMES):
            problems.append(f"line {i}: sensor must be left or right")
        out.append(w)
    if problems:
        raise FormatError(f"{p}: " + "; ".join(problems))
    return out


def _no_comments(lines):
    for line in lines:
        if not line.lstrip().startswith("#"):
            yield line


def points_from_windows(
    t_s: np.ndarray, counts: np.ndarray, windows: Sequence[LoadWindow], settle: SettleCriterion
) -> list[LoadPoint]:
    """Settled points of one sensor from a recording: t_s (N,) s, counts (N,) of that channel.

    Direction, where the table does not give it: "up" until the first row with the largest
    load, "down" after it.
    """
    if not windows:
        raise CalibrationError("the loads table has no rows for this sensor")
    top = int(np.argmax([w.load_N for w in windows]))
    pts = []
    for i, w in enumerate(windows):
        sel = (t_s >= w.t_start_s) & (t_s <= w.t_end_s)
        if sel.sum() < 3:
            raise CalibrationError(
                f"the recording has {int(sel.sum())} samples between {w.t_start_s:g} and "
                f"{w.t_end_s:g} s (load {w.load_N:g} N); the loads table times are seconds since "
                "the first sample"
            )
        ts, cs = t_s[sel], counts[sel]
        span = float(ts[-1] - ts[0])
        if span >= settle.window_s + settle.skip_s:
            window_s, skip_s = settle.window_s, settle.skip_s
        else:  # a short table window: search all of it with a shorter window
            window_s, skip_s = max(span / 2, 1e-3), 0.0
        crit = SettleCriterion(
            window_s=window_s, skip_s=skip_s, max_wait_s=span + window_s + 1.0,
            max_std_counts=settle.max_std_counts, max_drift_counts=settle.max_drift_counts,
            max_drift_fraction=settle.max_drift_fraction,
        )
        i0, i1, ok = find_settled_window(ts, cs, crit)
        keep = cs[i0:i1]
        direction = w.direction or ("up" if i <= top else "down")
        pts.append(LoadPoint(load_N=w.load_N, direction=direction,
                             counts_mean=float(np.mean(keep)), counts_std=float(np.std(keep)),
                             n_samples=int(keep.size), settled=ok,
                             settle_time_s=float(ts[i0] - ts[0])))
    return pts


def _recording_series(rec_path: str | Path) -> tuple[np.ndarray, np.ndarray, Any]:
    from dataset.recording import Recording

    rec = Recording.open(rec_path)
    if rec.t_mcu_us.size < 3:
        raise CalibrationError(f"{rec_path}: the recording has fewer than 3 samples")
    t = (rec.t_mcu_us - rec.t_mcu_us[0]) * 1e-6
    return t, np.asarray(rec.adc, dtype=np.float64), rec


def fit_recording(
    rec_path: str | Path,
    loads_csv: str | Path,
    *,
    sensors: Sequence[str] = ("left",),
    settle: SettleCriterion | None = None,
    sensor_ids: dict[str, str] | None = None,
    circuit: Circuit | None = None,
    models: Sequence[str] = MODELS,
) -> Calibration:
    """Fit curves from a recording of steps plus a loads table (see the module doc)."""
    settle = settle or SettleCriterion()
    windows = read_loads_csv(loads_csv)
    t, adc, rec = _recording_series(rec_path)
    curves = {}
    for sensor in sensors:
        rows = [w for w in windows if w.sensor in (None, sensor)]
        if not rows:
            named = sorted({w.sensor for w in windows if w.sensor})
            raise CalibrationError(
                f"the loads table {loads_csv} has no rows for the {sensor} sensor (its sensor "
                f"column names: {', '.join(named)}); pass --sensor {named[0]} or add rows"
            )
        pts = points_from_windows(t, adc[:, SENSOR_CHANNEL[sensor]], rows, settle)
        sid = (sensor_ids or {}).get(sensor, "")
        curves[sensor] = fit_sensor(pts, sensor=sensor, sensor_id=sid, circuit=circuit,
                                    models=models, method="recording")
    src = {"method": "recording", "recording": str(rec_path), "loads_table": str(loads_csv),
           "settle": _settle_dict(settle),
           "recording_start_utc": str(rec.attrs.get("start_utc", ""))}
    return Calibration(sensors=curves, created_utc=utc_now(), source=src)


def read_reference_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A load-cell log ``t_s,force_N`` (header required; extra columns ignored)."""
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"reference file {p} does not exist")
    with open(p, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(_no_comments(fh)))
    if not rows or not {"t_s", "force_N"} <= set(rows[0]):
        raise FormatError(f"{p}: expected a CSV with a header t_s,force_N")
    try:
        t = np.array([float(r["t_s"]) for r in rows])
        f = np.array([float(r["force_N"]) for r in rows])
    except (TypeError, ValueError) as exc:
        raise FormatError(f"{p}: t_s and force_N must be numbers") from exc
    if np.any(np.diff(t) <= 0):
        raise FormatError(f"{p}: t_s must be strictly increasing")
    return t, f


def fit_reference(
    rec_path: str | Path,
    ref_csv: str | Path,
    *,
    sensor: str = "left",
    sensor_id: str = "",
    circuit: Circuit | None = None,
    models: Sequence[str] = MODELS,
    n_levels: int = 10,
    max_lag_s: float | None = None,
) -> Calibration:
    """Fit one sensor against a reference force trace (see the module doc)."""
    if sensor not in SENSOR_NAMES:
        raise UsageError(f"--sensor must be left or right in reference mode, got {sensor!r}")
    t_ref, f_ref = read_reference_csv(ref_csv)
    t, adc, rec = _recording_series(rec_path)
    c = adc[:, SENSOR_CHANNEL[sensor]]
    lag, corr = align_reference(t, c, t_ref, f_ref, circuit=circuit, max_lag_s=max_lag_s)
    pts = reference_points(t, c, t_ref, f_ref, lag_s=lag, n_levels=n_levels)
    curve = fit_sensor(pts, sensor=sensor, sensor_id=sensor_id, circuit=circuit, models=models,
                       method="reference")
    src = {"method": "reference", "recording": str(rec_path), "reference": str(ref_csv),
           "lag_s": lag, "correlation": corr, "n_levels": n_levels,
           "note": "reference time = recording time (s since first sample) + lag_s"}
    return Calibration(sensors={sensor: curve}, created_utc=utc_now(), source=src)


def summary(cal: Calibration) -> dict[str, Any]:
    """Short per-sensor figures for the CLI (--json) and the log."""
    out: dict[str, Any] = {}
    for name, c in cal.sensors.items():
        ms = c.info.get("model_selection", {})
        h = c.info.get("hysteresis", {})
        r = c.info.get("residuals", {})
        out[name] = {
            "model": c.model,
            "range_N": list(c.range_N),
            "lolo_rms_N": {m: v["rms_N"] for m, v in ms.get("lolo", {}).items()},
            "fit_rms_N": r.get("rms_N"),
            "error_band_N": r.get("error_band_N"),
            "hysteresis_max_fraction": h.get("max_fraction"),
            "hysteresis_band_N": h.get("band_N"),
            "unsettled_points": sum(1 for p in c.info.get("points", []) if not p["settled"]),
        }
    return out
