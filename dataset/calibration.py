"""FSR calibration maths: ADC counts -> FSR conductance -> newtons, per sensor.

Pure functions and small value objects; no ports, no files except the JSON calibration
format ("gripforce.calibration" v1, see docs/formats/calibration.md), which this module owns.
The curves and the divider are in :mod:`dataset.calibration_curves`, the fitting in
:mod:`dataset.calibration_fit`; every public name of both is re-exported here.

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

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dataset.calibration_curves import (
    FLAG_BELOW_BREAK,
    FLAG_OUT_OF_RANGE,
    FLAG_SATURATED,
    G_STANDARD_M_S2,
    MIN_LOADS,
    MODELS,
    SATURATION_FS_PER_COUNT,
    SENSOR_CHANNEL,
    SENSOR_NAMES,
    Circuit,
    LoadPoint,
    SensorCurve,
    conductance_to_counts,
    counts_to_conductance_S,
    counts_to_newtons,
    hobbyist_counts_to_newtons,
    model_force_N,
    newtons_to_grams,
)
from dataset.calibration_fit import fit_sensor, utc_now
from dataset.errors import CalibrationError, FormatError, UsageError
from dataset.jsonutil import read_json_file, write_new_text
from dataset.schema import check_schema

__all__ = [
    "FLAG_BELOW_BREAK",
    "FLAG_OUT_OF_RANGE",
    "FLAG_SATURATED",
    "G_STANDARD_M_S2",
    "MIN_LOADS",
    "MODELS",
    "SATURATION_FS_PER_COUNT",
    "SCHEMA",
    "SCHEMA_VERSION",
    "SENSOR_CHANNEL",
    "SENSOR_NAMES",
    "Calibration",
    "Circuit",
    "LoadPoint",
    "SensorCurve",
    "conductance_to_counts",
    "counts_to_conductance_S",
    "counts_to_newtons",
    "fit_sensor",
    "hobbyist_counts_to_newtons",
    "model_force_N",
    "newtons_to_grams",
    "utc_now",
]

SCHEMA = "gripforce.calibration"
SCHEMA_VERSION = 1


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
        check_schema(where, d.get("schema"), d.get("schema_version"), expected_name=SCHEMA,
                     supported_versions=(SCHEMA_VERSION,), what="calibration", key="key")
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
