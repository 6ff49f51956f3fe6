"""The paper's low-pass filter: Butterworth, order 1, cut-off 3 Hz, at the video frame rate.

Applied along the time axis (axis 0) to feature matrices (F, n_features) and to the force
difference label (F,). Two modes:

- ``"causal"``: ``scipy.signal.lfilter`` started in steady state at the first sample. Needs
  only past frames, so it is what an online estimator can run; it lags by about
  1 / (2 pi f_c) = 53 ms (about 3 frames at 59.94 fps) at low frequencies.
- ``"zero_phase"``: ``scipy.signal.filtfilt`` (forward and backward, so the effective order
  is 2 and there is no lag). Needs the whole block, so offline only (training, evaluation,
  ``rig predict`` on a finished video).

Features and labels are always filtered with the same mode, so the model never learns a lag.
Filtering is done per contiguous frame range (a train block, a test block): no sample of one
range leaks into another through the filter's memory.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from scipy import signal

from dataset.errors import UsageError

FilterMode = Literal["causal", "zero_phase"]
FILTER_MODES: tuple[str, ...] = ("causal", "zero_phase")


def butter_coeffs(
    fps: float, cutoff_hz: float = 3.0, order: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Digital Butterworth low-pass coefficients ``(b, a)`` for a sample rate of ``fps`` Hz."""
    if not fps > 0:
        raise UsageError(f"frame rate must be > 0 Hz, got {fps}")
    if not 0 < cutoff_hz < fps / 2:
        raise UsageError(f"cut-off must be in (0, {fps / 2:g}) Hz (Nyquist), got {cutoff_hz}")
    if order < 1:
        raise UsageError(f"filter order must be >= 1, got {order}")
    b, a = signal.butter(order, cutoff_hz, btype="low", fs=fps)
    return np.asarray(b, float), np.asarray(a, float)


def lowpass(
    x: np.ndarray,
    fps: float,
    *,
    cutoff_hz: float = 3.0,
    order: int = 1,
    mode: str = "zero_phase",
) -> np.ndarray:
    """Low-pass ``x`` (F,) or (F, n) along axis 0; returns float64 of the same shape.

    ``mode`` is ``"causal"`` (online) or ``"zero_phase"`` (offline); see the module docstring.
    Blocks shorter than the filter's padding fall back to the causal filter.
    """
    if mode not in FILTER_MODES:
        raise UsageError(f"filter mode must be one of {FILTER_MODES}, got {mode!r}")
    x = np.asarray(x, dtype=float)
    if x.shape[0] == 0:
        return x.copy()
    b, a = butter_coeffs(fps, cutoff_hz, order)
    padlen = 3 * max(len(a), len(b))
    if mode == "zero_phase" and x.shape[0] > padlen:
        return signal.filtfilt(b, a, x, axis=0)
    zi = signal.lfilter_zi(b, a)
    zi = zi.reshape((-1,) + (1,) * (x.ndim - 1)) * x[:1]
    y, _ = signal.lfilter(b, a, x, axis=0, zi=zi)
    return y


def lowpass_ranges(
    x: np.ndarray,
    ranges: list[tuple[int, int]],
    fps: float,
    *,
    cutoff_hz: float = 3.0,
    order: int = 1,
    mode: str = "zero_phase",
) -> np.ndarray:
    """Filter each ``[start, stop)`` frame range of ``x`` separately and concatenate them.

    Returns (sum of range lengths, ...) in the order of ``ranges``.
    """
    parts = [lowpass(x[a:b], fps, cutoff_hz=cutoff_hz, order=order, mode=mode) for a, b in ranges]
    if not parts:
        return np.zeros((0,) + np.shape(x)[1:])
    return np.concatenate(parts, axis=0)


class StreamingLowpass:
    """Causal Butterworth filter fed one sample (a vector of n values) at a time.

    Identical to ``lowpass(..., mode="causal")`` on the same sequence (tested).
    """

    def __init__(self, fps: float, *, cutoff_hz: float = 3.0, order: int = 1) -> None:
        self.b, self.a = butter_coeffs(fps, cutoff_hz, order)
        self._zi_unit = signal.lfilter_zi(self.b, self.a)
        self._z: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the past (start of a new block)."""
        self._z = None

    def step(self, x: np.ndarray) -> np.ndarray:
        """Filter one sample ``x`` (n,) -> (n,)."""
        x = np.atleast_1d(np.asarray(x, dtype=float))
        if self._z is None:
            self._z = self._zi_unit[:, None] * x[None, :]
        y, self._z = signal.lfilter(self.b, self.a, x[None, :], axis=0, zi=self._z)
        return y[0]
