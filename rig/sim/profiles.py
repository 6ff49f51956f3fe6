"""Ground-truth force profiles for the virtual rig: true time (s) -> force (N) on both sensors.

A profile is any callable ``profile(t_s) -> force_N`` with ``t_s`` of shape (N,) and a result of
shape (N, 2) (left, right), plus a ``duration_s`` attribute (``None`` = unbounded).
"""

from __future__ import annotations

import csv
import math
import threading
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from dataset.errors import FormatError, UsageError


@runtime_checkable
class ForceProfile(Protocol):
    """Maps true time to force: ``(N,)`` seconds -> ``(N, 2)`` newtons (left, right)."""

    duration_s: float | None

    def __call__(self, t_s: np.ndarray) -> np.ndarray: ...


def force_at(profile: ForceProfile, t_s: float) -> tuple[float, float]:
    """Convenience: the (left_N, right_N) force of ``profile`` at one instant."""
    f = np.asarray(profile(np.array([float(t_s)])), dtype=np.float64).reshape(-1, 2)
    return float(f[0, 0]), float(f[0, 1])


class TabulatedProfile:
    """Force given at sample times, linearly interpolated; clamps to the end values outside.

    With ``periodic=True`` time wraps modulo ``duration_s`` (the table should start and end at
    the same force)."""

    def __init__(self, t_s: np.ndarray, force_N: np.ndarray, *, periodic: bool = False) -> None:
        t = np.asarray(t_s, dtype=np.float64).ravel()
        f = np.asarray(force_N, dtype=np.float64)
        if f.shape != (t.size, 2):
            raise ValueError(f"force_N must have shape ({t.size}, 2), got {f.shape}")
        if t.size < 2 or not np.all(np.diff(t) > 0):
            raise ValueError("t_s needs at least 2 strictly increasing times")
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(t))):
            raise ValueError("t_s and force_N must be finite")
        self.t_s = t
        self.force_N = f
        self._left = np.ascontiguousarray(f[:, 0])
        self._right = np.ascontiguousarray(f[:, 1])
        self.periodic = periodic
        self.duration_s: float | None = float(t[-1])

    def __call__(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=np.float64).ravel()
        if self.periodic:
            t = self.t_s[0] + np.mod(t - self.t_s[0], self.t_s[-1] - self.t_s[0])
        out = np.empty((t.size, 2))
        out[:, 0] = np.interp(t, self.t_s, self._left)
        out[:, 1] = np.interp(t, self.t_s, self._right)
        return out


def _cosine_ramp(n: int) -> np.ndarray:
    """n points rising smoothly 0 -> 1 (raised cosine)."""
    return 0.5 - 0.5 * np.cos(np.linspace(0.0, math.pi, n))


def random_profile(seed: int = 0, duration_s: float = 100.0, *, max_force_N: float = 15.0,
                   rate_hz: float = 1000.0) -> TabulatedProfile:
    """The ``random`` profile (the default before the grip protocol): blocks of clench cycles
    (depth 1.5..max N, 0.3..3 Hz), holds with a little tremor, and rests, both
    sensors nearly equal (a few % asymmetry that drifts slowly).

    Deterministic in ``seed``; periodic (starts and ends at rest). Tabulated at ``rate_hz``.
    Its range is not designed: a session's strongest grips may all fall in one stretch, so a
    test block there holds forces no training frame reaches (see docs/formats/split.md,
    coverage).
    """
    if not duration_s > 0:
        raise UsageError(f"duration_s must be > 0, got {duration_s!r}")
    if not max_force_N > 1.5:
        raise UsageError(f"max_force_N must be > 1.5 N, got {max_force_N!r}")
    rng = np.random.default_rng([int(seed), 0x50524F])
    dt = 1.0 / rate_hz
    n_total = int(round(duration_s * rate_hz)) + 1
    pieces: list[np.ndarray] = [np.zeros(int(rate_hz * min(1.0, duration_s / 10)))]
    n = pieces[0].size
    while n < n_total:
        kind = rng.choice(["cycles", "hold", "rest"], p=[0.55, 0.3, 0.15])
        if kind == "rest":
            seg = np.full(int(rate_hz * rng.uniform(0.8, 3.0)), 0.0)
            seg += np.abs(rng.normal(0, 0.02)) * _cosine_ramp(seg.size)[::-1]
        elif kind == "cycles":
            freq = rng.uniform(0.3, 3.0)
            k = int(rng.integers(2, 9))
            parts = []
            base = rng.uniform(0.0, 0.6)  # fingers may keep light contact between clenches
            for _ in range(k):
                depth = rng.uniform(1.5, max_force_N)
                period = max(int(rate_hz / freq * rng.uniform(1.0, 1.15)), 4)
                ph = np.linspace(0.0, 2 * math.pi, period, endpoint=False)
                parts.append(base + (depth - base) * (0.5 - 0.5 * np.cos(ph)))
            seg = np.concatenate(parts)
            # ease in/out of the light-contact baseline
            ramp_n = min(int(0.2 * rate_hz), seg.size // 2)
            seg[:ramp_n] *= _cosine_ramp(ramp_n)
            seg[-ramp_n:] *= _cosine_ramp(ramp_n)[::-1]
        else:  # hold
            level = rng.uniform(2.0, max_force_N)
            up = _cosine_ramp(int(rate_hz * rng.uniform(0.3, 1.2)))
            hold_n = int(rate_hz * rng.uniform(1.5, 5.0))
            th = np.arange(hold_n) * dt
            tremor = level * rng.uniform(0.005, 0.02) * np.sin(
                2 * math.pi * rng.uniform(7.0, 11.0) * th)
            sag = level * rng.uniform(-0.08, 0.05) * th / max(th[-1], dt)
            down = _cosine_ramp(int(rate_hz * rng.uniform(0.3, 1.2)))[::-1]
            seg = np.concatenate([level * up, level + tremor + sag, (level + sag[-1]) * down])
        pieces.append(seg)
        n += seg.size
    mean = np.maximum(np.concatenate(pieces)[:n_total], 0.0)
    # end at rest (the profile is periodic): taper the last 0.6 s down to zero
    taper_n = min(int(0.6 * rate_hz), n_total // 4)
    if taper_n > 1:
        mean[-taper_n:] *= _cosine_ramp(taper_n)[::-1]
    t = np.arange(n_total) * (duration_s / (n_total - 1))
    # slowly drifting left/right asymmetry of a few percent
    phase = rng.uniform(0, 2 * math.pi, size=2)
    asym = 0.04 * np.sin(2 * math.pi * t / rng.uniform(15.0, 40.0) + phase[0]) \
        + 0.02 * np.sin(2 * math.pi * t / rng.uniform(3.0, 8.0) + phase[1])
    left = mean * (1.0 + asym)
    right = mean * (1.0 - asym)
    return TabulatedProfile(t, np.stack([left, right], axis=1), periodic=True)


class FollowerProfile(TabulatedProfile):
    """A participant who follows a grip protocol's target (rig.grip_protocol) on both sensors.

    The participant reacts ``lag_s`` late, responds with a first-order lag of ``tau_s``,
    presses ``gain`` times the target (a steady error), wobbles by ``wobble`` (relative, slow,
    a few seconds' period) and trembles by ``tremor`` (relative, 8..10 Hz); the two sensors
    differ by a slowly drifting asymmetry of a few percent, as in :func:`random_profile`.
    Parameters left ``None`` are drawn from ``seed``. Tabulated at ``rate_hz``; periodic.
    """

    def __init__(self, protocol, seed: int = 0, *, lag_s: float | None = None,
                 tau_s: float = 0.08, gain: float | None = None, wobble: float | None = None,
                 tremor: float | None = None, rate_hz: float = 1000.0) -> None:
        from scipy.signal import lfilter

        rng = np.random.default_rng([int(seed), 0x464F4C])
        self.protocol = protocol
        self.lag_s = float(rng.uniform(0.15, 0.3) if lag_s is None else lag_s)
        self.gain = float(rng.uniform(0.95, 1.0) if gain is None else gain)
        self.wobble = float(0.01 if wobble is None else wobble)
        self.tremor = float(rng.uniform(0.008, 0.012) if tremor is None else tremor)
        self.tau_s = float(tau_s)
        if not (self.lag_s >= 0 and self.tau_s > 0 and self.gain > 0 and self.wobble >= 0
                and self.tremor >= 0):
            raise UsageError("lag_s, wobble and tremor must be >= 0; tau_s and gain > 0")
        duration_s = float(protocol.duration_s)
        n = int(round(duration_s * rate_hz)) + 1
        t = np.linspace(0.0, duration_s, n)
        dt = t[1] - t[0]
        wanted = protocol.target(t - self.lag_s)
        a = dt / (self.tau_s + dt)
        mean = lfilter([a], [1.0, a - 1.0], wanted, zi=[wanted[0] * (1 - a)])[0]
        ph = rng.uniform(0, 2 * math.pi, size=4)
        slow = self.wobble * (np.sin(2 * math.pi * t / rng.uniform(3.0, 6.0) + ph[0])
                              + 0.5 * np.sin(2 * math.pi * t / rng.uniform(1.2, 2.0) + ph[1])
                              ) / 1.5
        f_tr = rng.uniform(8.0, 10.0) + 0.5 * np.sin(2 * math.pi * t / 7.0 + ph[2])
        trem = self.tremor * np.sin(2 * math.pi * np.cumsum(f_tr) * dt + ph[3])
        mean = np.maximum(self.gain * mean * (1.0 + slow + trem), 0.0)
        # end at rest (the profile is periodic)
        taper_n = min(int(0.3 * rate_hz), n // 4)
        if taper_n > 1:
            mean[-taper_n:] *= _cosine_ramp(taper_n)[::-1]
        phase = rng.uniform(0, 2 * math.pi, size=2)
        asym = 0.04 * np.sin(2 * math.pi * t / rng.uniform(15.0, 40.0) + phase[0]) \
            + 0.02 * np.sin(2 * math.pi * t / rng.uniform(3.0, 8.0) + phase[1])
        super().__init__(t, np.stack([mean * (1.0 + asym), mean * (1.0 - asym)], axis=1),
                         periodic=True)


def protocol_profile(seed: int = 0, duration_s: float = 100.0, *,
                     rate_hz: float = 1000.0) -> FollowerProfile:
    """The ``protocol`` profile (the default): a participant (:class:`FollowerProfile`, seeded)
    following the built-in grip protocol (:func:`rig.grip_protocol.builtin_protocol`): holds
    at 2, 5, 8, 11 and 14 N, slow and fast clench cycles and ramps, every level in every third
    of the session, in a seeded order with seeded timing and tremor."""
    from rig.grip_protocol import builtin_protocol

    if not duration_s > 0:
        raise UsageError(f"duration_s must be > 0, got {duration_s!r}")
    return FollowerProfile(builtin_protocol(seed, duration_s), seed, rate_hz=rate_hz)


#: The built-in profiles by name (``rig simulate session --profile NAME``); the first is the
#: default.
PROFILE_NAMES = ("protocol", "random")


def named_profile(name: str, seed: int = 0, duration_s: float = 100.0) -> TabulatedProfile:
    """A built-in profile by name (see :data:`PROFILE_NAMES`)."""
    if name == "protocol":
        return protocol_profile(seed, duration_s)
    if name == "random":
        return random_profile(seed, duration_s)
    raise UsageError(f"unknown profile {name!r}: give one of {', '.join(PROFILE_NAMES)} or a "
                     "CSV file t_s,left_N,right_N")


def builtin_profile(seed: int = 0, duration_s: float = 100.0) -> TabulatedProfile:
    """The default session profile: :func:`protocol_profile` (the old default is
    :func:`random_profile`, by name ``random``)."""
    return protocol_profile(seed, duration_s)


class CsvProfile(TabulatedProfile):
    """A profile read from a CSV with the header ``t_s,left_N,right_N`` (times increasing)."""

    def __init__(self, path: str | Path, *, periodic: bool = False) -> None:
        path = Path(path)
        if not path.is_file():
            raise UsageError(f"no such profile file '{path}'. Give a CSV with columns "
                             "t_s,left_N,right_N")
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
        if not rows or [c.strip() for c in rows[0]][:3] != ["t_s", "left_N", "right_N"]:
            raise FormatError(f"'{path}' is not a force profile: the first line must be "
                              f"'t_s,left_N,right_N', got {','.join(rows[0]) if rows else ''!r}")
        try:
            data = np.array([[float(x) for x in r[:3]] for r in rows[1:] if r], dtype=np.float64)
        except (ValueError, IndexError) as e:
            raise FormatError(f"'{path}': every row needs 3 numbers t_s,left_N,right_N ({e})"
                              ) from e
        try:
            super().__init__(data[:, 0] if data.size else data, data[:, 1:3] if data.size
                             else np.zeros((0, 2)), periodic=periodic)
        except ValueError as e:
            raise FormatError(f"'{path}': {e}") from e
        if np.any(self.force_N < 0):
            raise FormatError(f"'{path}': forces must be >= 0 N")
        self.path = path


class ManualProfile:
    """A constant force that can be changed at run time (thread-safe), e.g. for calibration."""

    duration_s: float | None = None

    def __init__(self, left_N: float = 0.0, right_N: float = 0.0) -> None:
        self._lock = threading.Lock()
        self._f = (0.0, 0.0)
        self.set(left_N, right_N)

    def set(self, left_N: float, right_N: float) -> None:
        """Apply (left_N, right_N) from now on."""
        if not (left_N >= 0 and right_N >= 0 and math.isfinite(left_N + right_N)):
            raise UsageError(f"forces must be finite and >= 0 N, got {left_N!r}, {right_N!r}")
        with self._lock:
            self._f = (float(left_N), float(right_N))

    @property
    def force_N(self) -> tuple[float, float]:
        """The current (left_N, right_N)."""
        with self._lock:
            return self._f

    def __call__(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=np.float64).ravel()
        with self._lock:
            f = self._f
        return np.tile(np.array(f, dtype=np.float64), (t.size, 1))
