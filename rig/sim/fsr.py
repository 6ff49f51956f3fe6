"""FSR 402 + voltage divider + 10-bit ADC: force (N) -> ADC counts, for the virtual rig.

The forward direction only (force -> conductance -> divider ratio -> counts); the inverse used by
calibration lives in ``dataset/calibration.py`` (``counts_to_conductance_S``), which uses the same
convention ``ratio = counts / (2**adc_bits - 1)``. The model and the datasheet sources of its
defaults are documented in ``docs/formats/fsr-model.md``.

Static curve, for a force ``F`` in newtons and a part gain ``k`` (part-to-part spread)::

    F >= F_b:  G_pl = k * g_1N * F**n                       (power law, conductance in S)
    F <  F_b:  G_pl = g_off + (k * g_1N * F_b**n - g_off) * (F / F_b)**m   (steep onset)
    G = G_pl / (1 + (G_pl / g_sat)**s)**(1/s)               (soft saturation towards g_sat)
    counts = (2**bits - 1) * G R_M / (1 + G R_M)            (divider, ratiometric ADC)

On top of it the stateful sensor adds hysteresis (unloading reads up to ``hysteresis`` higher in
force), creep (conductance grows by ``creep`` per decade of time under load) and Gaussian noise in
counts, then rounds and clips to 0..2**bits-1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np


@dataclass(frozen=True, kw_only=True)
class FSRParams:
    """Parameters of one FSR + divider channel (defaults: FSR 402, 10 kOhm, 5 V, UNO ADC)."""

    # measuring resistor of the divider, ohms (V_out = Vcc * R_M / (R_M + R_FSR))
    r_m_ohm: float = 10_000.0
    # divider supply and ADC reference, volts (ratiometric: cancels out of the counts)
    vcc_V: float = 5.0
    # ADC resolution, bits
    adc_bits: int = 10
    # force where the power law starts (datasheet: ~0.2 N turn-on), newtons
    break_force_N: float = 0.2
    # conductance at 1 N on the power law, siemens (1e-4 S = 10 kOhm at 1 N)
    g_1N_S: float = 1.0e-4
    # power-law exponent of conductance vs force (~1: conductance roughly proportional)
    exponent: float = 1.1
    # saturation conductance, siemens (5e-3 S = 200 Ohm minimum resistance)
    g_sat_S: float = 5.0e-3
    # sharpness of the saturation knee (larger = harder knee)
    sat_sharpness: float = 2.0
    # conductance when not actuated, siemens (datasheet: > 10 MOhm)
    g_off_S: float = 1.0e-7
    # exponent of the steep onset below the break force
    onset_exponent: float = 4.0
    # hysteresis band: unloading reads up to this fraction higher in force than loading; 0 = off
    hysteresis: float = 0.10
    # creep: relative conductance growth per decade of time under load; 0 = off
    creep: float = 0.03
    # time constant of the creep law, seconds: factor = 1 + creep * log10(1 + t_loaded / tau)
    creep_tau_s: float = 1.0
    # standard deviation of the ADC noise, counts; 0 = off
    noise_counts: float = 0.7
    # part-to-part gain spread: gain = 1 + clip(N(0, spread/2), -spread, +spread); 0 = off
    spread: float = 0.06

    def __post_init__(self) -> None:
        problems = []
        for name in ("r_m_ohm", "vcc_V", "break_force_N", "g_1N_S", "exponent", "g_sat_S",
                     "sat_sharpness", "g_off_S", "onset_exponent", "creep_tau_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                problems.append(f"{name} must be > 0, got {v!r}")
        for name in ("hysteresis", "creep", "noise_counts", "spread"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                problems.append(f"{name} must be >= 0, got {v!r}")
        if not (isinstance(self.adc_bits, int) and 1 <= self.adc_bits <= 16):
            problems.append(f"adc_bits must be an int 1..16, got {self.adc_bits!r}")
        if self.spread >= 0.5:
            problems.append(f"spread must be < 0.5, got {self.spread!r}")
        if problems:
            raise ValueError("invalid FSRParams: " + "; ".join(problems))

    @property
    def full_scale(self) -> int:
        """Largest ADC code (1023 for 10 bits)."""
        return (1 << self.adc_bits) - 1

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-friendly) of all parameters."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def divider_counts(conductance_S: Any, r_m_ohm: float = 10_000.0, vcc_V: float = 5.0,
                   adc_bits: int = 10) -> np.ndarray:
    """Divider + ideal ADC: conductance (S, any shape) -> unrounded counts (float64, same shape).

    ``counts = (2**adc_bits - 1) * G R_M / (1 + G R_M)``; ``vcc_V`` cancels (ratiometric) and is
    only validated. Inverse: ``dataset.calibration.counts_to_conductance_S``.
    """
    if not (r_m_ohm > 0 and vcc_V > 0):
        raise ValueError(f"r_m_ohm and vcc_V must be positive, got {r_m_ohm!r}, {vcc_V!r}")
    g = np.asarray(conductance_S, dtype=np.float64)
    x = np.maximum(g, 0.0) * r_m_ohm
    with np.errstate(invalid="ignore"):
        ratio = np.where(np.isinf(x), 1.0, x / (1.0 + x))
    return ((1 << int(adc_bits)) - 1) * ratio


def static_conductance_S(force_N: Any, params: FSRParams, gain: float = 1.0,
                         creep_factor: Any = 1.0) -> np.ndarray:
    """The static curve: force (N, any shape) -> conductance (S, float64, same shape).

    ``creep_factor`` multiplies the power-law conductance before saturation."""
    p = params
    f = np.maximum(np.asarray(force_N, dtype=np.float64), 0.0)
    g_break = gain * p.g_1N_S * p.break_force_N ** p.exponent
    with np.errstate(divide="ignore"):
        g_pl = np.where(
            f >= p.break_force_N,
            gain * p.g_1N_S * np.power(f, p.exponent),
            p.g_off_S + (g_break - p.g_off_S) * np.power(f / p.break_force_N,
                                                          p.onset_exponent),
        )
    g_pl = g_pl * creep_factor
    s = p.sat_sharpness
    return g_pl / np.power(1.0 + np.power(g_pl / p.g_sat_S, s), 1.0 / s)


class FSRSensor:
    """One FSR channel with hysteresis, creep and noise (stateful: feed it in time order).

    ``seed`` draws the part gain (spread) and seeds the noise generator; the same seed and the
    same calls give the same counts. ``gain`` overrides the drawn part gain.
    """

    def __init__(self, params: FSRParams | None = None, *, seed: int = 0,
                 gain: float | None = None) -> None:
        self.params = params if params is not None else FSRParams()
        self.seed = int(seed)
        rng = np.random.default_rng([self.seed, 0x4F5352])
        if gain is None:
            sp = self.params.spread
            gain = 1.0 + float(np.clip(rng.normal(0.0, sp / 2.0), -sp, sp)) if sp > 0 else 1.0
        self.gain = float(gain)
        self._noise_rng = np.random.default_rng([self.seed, 0x4E4F49])
        self._noise = np.zeros(0)
        self._noise_i = 0
        p = self.params
        self._g_break = self.gain * p.g_1N_S * p.break_force_N ** p.exponent
        self.reset()

    @classmethod
    def ideal(cls, params: FSRParams | None = None, *, seed: int = 0) -> FSRSensor:
        """A sensor with the nominal gain (no part-to-part spread)."""
        return cls(params, seed=seed, gain=1.0)

    def reset(self) -> None:
        """Forget the load history (hysteresis memory, creep age)."""
        self._memory_N = 0.0
        self._load_start_s: float | None = None

    def conductance_S(self, force_N: Any) -> np.ndarray:
        """Static curve of this part (no hysteresis, creep or noise): N -> S, any shape."""
        return static_conductance_S(force_N, self.params, self.gain)

    def ideal_counts(self, force_N: Any) -> np.ndarray:
        """Static curve to unrounded counts, no noise (float64, same shape as force_N)."""
        p = self.params
        return divider_counts(self.conductance_S(force_N), p.r_m_ohm, p.vcc_V, p.adc_bits)

    def effective_force_N(self, force_N: float, t_s: float) -> tuple[float, float]:
        """Advance the state to (force_N, t_s); return (hysteresis force, creep factor)."""
        p = self.params
        f = max(float(force_N), 0.0)
        if p.hysteresis > 0:
            # play operator: the memory follows the force up at once, and on the way down stays
            # up to `hysteresis` above it (unloading reads higher conductance, datasheet +10%)
            self._memory_N = min(max(self._memory_N, f), f * (1.0 + p.hysteresis))
            f_eff = self._memory_N
        else:
            f_eff = f
        factor = 1.0
        if p.creep > 0:
            if f < p.break_force_N:
                self._load_start_s = None
            else:
                if self._load_start_s is None:
                    self._load_start_s = float(t_s)
                age = max(float(t_s) - self._load_start_s, 0.0)
                factor = 1.0 + p.creep * math.log10(1.0 + age / p.creep_tau_s)
        return f_eff, factor

    def counts(self, force_N: float, t_s: float) -> int:
        """ADC code for ``force_N`` at time ``t_s`` (seconds, non-decreasing across calls)."""
        p = self.params
        f, factor = self.effective_force_N(force_N, t_s)
        # scalar version of static_conductance_S + divider_counts (this runs per sample)
        if f >= p.break_force_N:
            g = self.gain * p.g_1N_S * f ** p.exponent
        else:
            g = p.g_off_S + (self._g_break - p.g_off_S) * (f / p.break_force_N) ** p.onset_exponent
        g *= factor
        s = p.sat_sharpness
        g = g / (1.0 + (g / p.g_sat_S) ** s) ** (1.0 / s)
        x = g * p.r_m_ohm
        c = p.full_scale * x / (1.0 + x)
        if p.noise_counts > 0:
            if self._noise_i >= self._noise.size:
                self._noise = self._noise_rng.normal(0.0, p.noise_counts, 4096)
                self._noise_i = 0
            c += float(self._noise[self._noise_i])
            self._noise_i += 1
        return int(min(max(math.floor(c + 0.5), 0), p.full_scale))

    def counts_series(self, force_N: Any, t_s: Any) -> np.ndarray:
        """``counts`` for each (force, time) pair in order: (N,) -> (N,) int64."""
        f = np.asarray(force_N, dtype=np.float64).ravel()
        t = np.asarray(t_s, dtype=np.float64).ravel()
        if f.shape != t.shape:
            raise ValueError(f"force_N and t_s must have the same length, got {f.shape}, {t.shape}")
        return np.array([self.counts(a, b) for a, b in zip(f, t, strict=True)], dtype=np.int64)


def make_sensor_pair(seed: int = 0, params: FSRParams | None = None,
                     **overrides: Any) -> tuple[FSRSensor, FSRSensor]:
    """Two parts (left on A0, right on A1) from the same batch: each with its own drawn gain.

    ``overrides`` replace FSRParams fields, e.g. ``make_sensor_pair(1, noise_counts=0)``."""
    base = params if params is not None else FSRParams()
    if overrides:
        base = replace(base, **overrides)
    return FSRSensor(base, seed=2 * int(seed) + 1), FSRSensor(base, seed=2 * int(seed) + 2)


def settled_load_points(sensor: FSRSensor, steps: Any, *, t0_s: float = 0.0,
                        dur_s: float = 4.0, gap_s: float = 0.01,
                        criterion: Any = None) -> tuple[list, float]:
    """Hold each ``(load_N, direction)`` of ``steps`` on ``sensor`` for ``dur_s``, sampled at
    100 Hz, and keep its settled window (``dataset.settling.find_settled_window``), as a
    calibration session does: the ``LoadPoint`` list and the time after the last step (plus
    ``gap_s``). For benchmarks and tests of the calibration maths without a port."""
    from dataset.calibration import LoadPoint
    from dataset.settling import SettleCriterion, find_settled_window

    crit = criterion if criterion is not None else SettleCriterion(window_s=2.0)
    pts, t = [], float(t0_s)
    for load, direction in steps:
        ts = t + np.arange(0.0, dur_s, 0.01)
        cs = np.array([sensor.counts(load, x) for x in ts], dtype=float)
        i0, i1, ok = find_settled_window(ts, cs, crit)
        keep = cs[i0:i1]
        pts.append(LoadPoint(load_N=load, direction=direction, counts_mean=float(keep.mean()),
                             counts_std=float(keep.std()), n_samples=i1 - i0, settled=ok))
        t = float(ts[-1]) + gap_s
    return pts, t
