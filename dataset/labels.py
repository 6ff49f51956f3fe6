"""Per-frame force labels from the MCU samples, on the video clock.

- **Exposure average**: the samples (100 Hz point values) are joined by straight lines, never
  across a gap (two samples further apart than ``max_gap_s``), and the line is averaged over
  each frame's exposure window ``[t_f, t_f + E]``. A frame whose window is not fully covered
  by joined samples gets NaN force and ``valid = False``.
- **Mean** of the two sensors, and the **discrete difference per frame** of the mean,
  ``d[n] = f[n] - f[n-1]`` (N per frame), raw and low-pass filtered with the paper's filter:
  Butterworth order 1, 3 Hz cut-off at the video frame rate, applied forward and backward
  (``scipy.signal.filtfilt``: zero phase, so no lag; effective order 2). Offline labels may
  use the future, so zero phase is right here; an online estimator has to filter causally and
  should compare against ``dforce_raw_N`` filtered the same way. Filtering runs per
  contiguous run of finite frames, so nothing leaks across a gap.
- **Valid** mask and the reasons (bits of ``invalid_reason``): :data:`OUTSIDE_LED` (window not
  inside the LED-on interval), :data:`NO_SAMPLES` (gap or outside the recording),
  :data:`SATURATED` (any contributing sample flagged so by the calibration), :data:`NO_DIFF`
  (first frame of a run: no difference). :data:`OUT_OF_RANGE` (outside the calibrated range)
  and :data:`BELOW_BREAK` are recorded but do not invalidate: below the break force (about
  0.2 N) an FSR reads its no-load level, the calibration reports 0 N, and that label is right
  to within the break force. Rest frames are genuine data (the paper trains on them too);
  dropping them would teach the estimators that hands never rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

from dataset.errors import UsageError

OUTSIDE_LED = 1
NO_SAMPLES = 2
BELOW_BREAK = 4
SATURATED = 8
NO_DIFF = 16
OUT_OF_RANGE = 32

REASON_NAMES = {
    OUTSIDE_LED: "outside LED window",
    NO_SAMPLES: "no samples (gap or outside the recording)",
    BELOW_BREAK: "below break force",
    SATURATED: "saturated",
    NO_DIFF: "no force difference",
    OUT_OF_RANGE: "outside calibrated range",
}
INVALIDATING = OUTSIDE_LED | NO_SAMPLES | SATURATED | NO_DIFF

#: Calibration flag bits (dataset.calibration.counts_to_newtons).
FLAG_BELOW_BREAK = 1
FLAG_SATURATED = 2
FLAG_OUT_OF_RANGE = 4


def exposure_average(
    t_s: np.ndarray,
    values: np.ndarray,
    win_start_s: np.ndarray,
    win_end_s: np.ndarray,
    *,
    max_gap_s: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Average of the piecewise-linear signal through ``(t_s, values)`` over each window.

    ``t_s``: (N,) increasing sample times (s); ``values``: (N, C); windows (F,) with
    ``win_end_s > win_start_s``. Segments longer than ``max_gap_s`` (or touching a NaN) are gaps.
    Returns ``(avg (F, C) with NaN where not covered, covered (F,) bool, first (F,), last (F,))``
    where ``first..last`` are the indices of the samples that contribute to each window.
    """
    t = np.asarray(t_s, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 1:
        v = v[:, None]
    a = np.asarray(win_start_s, dtype=np.float64)
    b = np.asarray(win_end_s, dtype=np.float64)
    n, c = v.shape
    f = a.size
    out = np.full((f, c), np.nan)
    empty_idx = np.zeros(f, dtype=np.int64)
    if n < 2:
        return out, np.zeros(f, bool), empty_idx, empty_idx
    if t.shape != (n,) or np.any(np.diff(t) <= 0):
        raise UsageError("sample times must be a strictly increasing (N,) array")
    dt = np.diff(t)
    bad_seg = (dt > max_gap_s) | ~np.isfinite(v[:-1]).all(1) | ~np.isfinite(v[1:]).all(1)
    slope = np.where(bad_seg[:, None], 0.0, (v[1:] - v[:-1]) / dt[:, None])
    v0 = np.where(bad_seg[:, None], 0.0, v[:-1])
    seg_int = v0 * dt[:, None] + 0.5 * slope * dt[:, None] ** 2
    cum = np.concatenate([np.zeros((1, c)), np.cumsum(seg_int, axis=0)])
    gaps = np.concatenate([[0], np.cumsum(bad_seg)])

    inside = (a >= t[0]) & (b <= t[-1])
    ia = np.clip(np.searchsorted(t, a, side="right") - 1, 0, n - 2)
    ib = np.clip(np.searchsorted(t, b, side="left") - 1, 0, n - 2)

    def integral(x: np.ndarray, i: np.ndarray) -> np.ndarray:
        u = (x - t[i])[:, None]
        return cum[i] + v0[i] * u + 0.5 * slope[i] * u**2

    covered = inside & (gaps[ib + 1] - gaps[ia] == 0) & (b > a)
    width = np.where(b > a, b - a, 1.0)
    avg = (integral(b, ib) - integral(a, ia)) / width[:, None]
    out[covered] = avg[covered]
    return out, covered, ia, ib + 1


def _any_in_range(mask: np.ndarray, first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """For (N,) bool ``mask``: whether any of ``mask[first[i]..last[i]]`` (inclusive) is set."""
    cs = np.concatenate([[0], np.cumsum(mask.astype(np.int64))])
    return cs[last + 1] - cs[first] > 0


def lowpass_zero_phase(x: np.ndarray, fps: float, cutoff_hz: float = 3.0) -> np.ndarray:
    """The paper's filter (Butterworth order 1, ``cutoff_hz``), run forward and backward.

    ``x``: (F,) finite samples at ``fps``. Runs shorter than the filter's padding are returned
    unfiltered (at 59.94 fps that is fewer than 7 frames).
    """
    b, a = signal.butter(1, cutoff_hz, btype="low", fs=fps)
    x = np.asarray(x, dtype=np.float64)
    padlen = 3 * max(len(a), len(b))
    if x.size <= padlen:
        return x.copy()
    return signal.filtfilt(b, a, x)


@dataclass(frozen=True, kw_only=True)
class Labels:
    """Per-frame labels (F frames). Units: newtons, or ADC counts for raw builds."""

    force_N: np.ndarray  # (F, 2) left, right; NaN where no samples cover the exposure
    force_mean_N: np.ndarray  # (F,)
    dforce_raw_N: np.ndarray  # (F,) f[n] - f[n-1] of the mean; NaN at run starts
    dforce_N: np.ndarray  # (F,) dforce_raw_N low-pass filtered (zero phase)
    valid: np.ndarray  # (F,) bool
    invalid_reason: np.ndarray  # (F,) uint8 bits, see module docstring
    flags: np.ndarray  # (F, 2) uint8 OR of contributing samples' calibration flags


def frame_labels(
    *,
    frame_t_video_s: np.ndarray,
    exposure_s: float,
    sample_t_video_s: np.ndarray,
    force: np.ndarray,
    sample_flags: np.ndarray,
    led_on_video_s: float,
    led_off_video_s: float | None,
    fps: float,
    max_gap_s: float,
    cutoff_hz: float = 3.0,
) -> Labels:
    """Labels per frame (see the module docstring).

    ``frame_t_video_s``: (F,) exposure starts; ``sample_t_video_s``: (N,) sample times already
    mapped to the video clock; ``force``: (N, 2); ``sample_flags``: (N, 2) uint8 calibration
    flags; the LED window bounds on the video clock (``None`` off: until the samples end).
    """
    t_f = np.asarray(frame_t_video_s, dtype=np.float64)
    force = np.asarray(force, dtype=np.float64)
    flags = np.asarray(sample_flags, dtype=np.uint8)
    if force.ndim != 2 or force.shape[1] != 2 or flags.shape != force.shape:
        raise UsageError(f"force and flags must be (N, 2), got {force.shape}, {flags.shape}")
    if not exposure_s > 0:
        raise UsageError(f"exposure must be > 0 s, got {exposure_s}")
    nf = t_f.size
    win_end = t_f + exposure_s
    avg, covered, first, last = exposure_average(
        sample_t_video_s, force, t_f, win_end, max_gap_s=max_gap_s
    )
    reason = np.zeros(nf, dtype=np.uint8)
    led_end = np.inf if led_off_video_s is None else led_off_video_s
    reason[(t_f < led_on_video_s) | (win_end > led_end)] |= OUTSIDE_LED
    reason[~covered] |= NO_SAMPLES
    frame_flags = np.zeros((nf, 2), dtype=np.uint8)
    if flags.shape[0] >= 2:
        for bit in (FLAG_BELOW_BREAK, FLAG_SATURATED, FLAG_OUT_OF_RANGE):
            for s in range(2):
                hit = _any_in_range((flags[:, s] & bit) > 0, first, last) & covered
                frame_flags[hit, s] |= bit
    any_flag = np.bitwise_or(frame_flags[:, 0], frame_flags[:, 1])
    reason[(any_flag & FLAG_BELOW_BREAK) > 0] |= BELOW_BREAK
    reason[(any_flag & FLAG_SATURATED) > 0] |= SATURATED
    reason[(any_flag & FLAG_OUT_OF_RANGE) > 0] |= OUT_OF_RANGE

    mean = avg.mean(axis=1)
    d_raw = np.full(nf, np.nan)
    d_filt = np.full(nf, np.nan)
    finite = np.isfinite(mean)
    # Contiguous runs of finite frames.
    edges = np.flatnonzero(np.diff(np.concatenate([[0], finite.astype(np.int8), [0]])))
    for start, stop in zip(edges[::2], edges[1::2], strict=True):
        if stop - start < 2:
            continue
        d = np.diff(mean[start:stop])
        d_raw[start + 1 : stop] = d
        d_filt[start + 1 : stop] = lowpass_zero_phase(d, fps, cutoff_hz)
    reason[finite & ~np.isfinite(d_raw)] |= NO_DIFF
    valid = (reason & INVALIDATING) == 0
    return Labels(
        force_N=avg,
        force_mean_N=mean,
        dforce_raw_N=d_raw,
        dforce_N=d_filt,
        valid=valid,
        invalid_reason=reason,
        flags=frame_flags,
    )


def raw_count_flags(adc: np.ndarray, adc_bits: int = 10) -> np.ndarray:
    """Flags for raw ADC-count labels (no calibration): saturated at full scale, "below break"
    at zero counts (no contact). (N, 2) uint8."""
    adc = np.asarray(adc)
    full = (1 << adc_bits) - 1
    f = np.zeros(adc.shape, dtype=np.uint8)
    f[adc >= full] |= FLAG_SATURATED
    f[adc <= 0] |= FLAG_BELOW_BREAK
    return f
