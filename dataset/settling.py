"""Settling of a held load: when an FSR reading is stable enough to be a calibration point.

A calibration session holds each load until the reading settles (:class:`SettleCriterion`,
:func:`find_settled_window`), or follows a reference force sensor continuously
(:func:`align_reference` finds the lag between the two clocks, :func:`reference_points` turns
the aligned traces into load points). The points then go to
:func:`dataset.calibration.fit_sensor`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dataset.calibration import Circuit, LoadPoint, counts_to_conductance_S
from dataset.errors import CalibrationError, UsageError


@dataclass(frozen=True, kw_only=True)
class SettleCriterion:
    """When a reading under a new load counts as settled.

    The last ``window_s`` seconds of counts must have a standard deviation within
    ``max_std_counts`` and a drift (least-squares slope times window) within
    ``max_drift_counts + max_drift_fraction * mean``; the first ``skip_s`` after the load is
    placed are ignored; after ``max_wait_s`` the latest window is taken as it is (flagged
    ``settled = False``).
    """

    # Length of the settled window that is kept and averaged, seconds.
    window_s: float = 2.0
    # Largest standard deviation of the counts in the window.
    max_std_counts: float = 2.0
    # Largest drift over the window: absolute part (counts) ...
    max_drift_counts: float = 1.0
    # ... plus this fraction of the mean reading (FSR creep is proportional to the reading).
    max_drift_fraction: float = 0.005
    # Ignore this long after the load is placed (mechanical transient), seconds.
    skip_s: float = 0.2
    # Give up waiting for stability after this long, seconds.
    max_wait_s: float = 30.0

    def __post_init__(self) -> None:
        for name in ("window_s", "max_wait_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise UsageError(f"{name} must be > 0 s, got {v!r}")
        for name in ("max_std_counts", "max_drift_counts", "max_drift_fraction", "skip_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise UsageError(f"{name} must be >= 0, got {v!r}")
        if self.max_wait_s < self.window_s + self.skip_s:
            raise UsageError(
                f"max_wait_s ({self.max_wait_s:g}) must be at least window_s + skip_s "
                f"({self.window_s + self.skip_s:g})"
            )


def window_is_settled(t_s: np.ndarray, counts: np.ndarray, crit: SettleCriterion) -> bool:
    """Whether one window of readings (t_s, counts: (N,)) meets the criterion."""
    t = np.asarray(t_s, dtype=np.float64)
    c = np.asarray(counts, dtype=np.float64)
    if c.size < 3 or t[-1] - t[0] <= 0:
        return False
    if float(np.std(c)) > crit.max_std_counts:
        return False
    slope = float(np.polyfit(t - t[0], c, 1)[0])
    drift = abs(slope) * crit.window_s
    return drift <= crit.max_drift_counts + crit.max_drift_fraction * abs(float(np.mean(c)))


def find_settled_window(
    t_s: np.ndarray, counts: np.ndarray, crit: SettleCriterion
) -> tuple[int, int, bool]:
    """First settled window in a series of readings that starts when the load was placed.

    t_s: (N,) seconds (any origin, increasing); counts: (N,). Returns ``(i0, i1, settled)``:
    the kept window is ``[i0, i1)``, ``settled`` False when none met the criterion within
    ``max_wait_s`` (then the last window before the limit is returned).
    """
    t = np.asarray(t_s, dtype=np.float64)
    c = np.asarray(counts, dtype=np.float64)
    if t.size == 0:
        raise CalibrationError("no readings to settle on")
    t0 = t[0]
    i_limit = int(np.searchsorted(t, t0 + crit.max_wait_s, side="right"))
    i_skip = int(np.searchsorted(t, t0 + crit.skip_s, side="left"))
    first = max(int(np.searchsorted(t, t0 + crit.skip_s + crit.window_s, side="left")), 1)
    step = max(1, int(np.searchsorted(t, t0 + crit.window_s / 10.0)))
    ends = list(range(min(first, i_limit), i_limit, step)) + [i_limit]
    last = (i_skip if i_skip < t.size else 0, t.size, False)
    for i1 in ends:
        i0 = max(int(np.searchsorted(t, t[i1 - 1] - crit.window_s, side="left")), i_skip)
        if i1 - i0 < 3:
            continue
        last = (i0, i1, False)
        if window_is_settled(t[i0:i1], c[i0:i1], crit):
            return i0, i1, True
    return last


# --------------------------------------------------------------------------------------------
# Reference-sensor mode: align a load-cell trace to the FSR reading and bin it into points


def align_reference(
    t_fsr_s: np.ndarray,
    counts: np.ndarray,
    t_ref_s: np.ndarray,
    force_ref_N: np.ndarray,
    *,
    circuit: Circuit | None = None,
    dt_s: float = 0.01,
    max_lag_s: float | None = None,
) -> tuple[float, float]:
    """Time offset of a reference force trace relative to the FSR reading, by cross-correlation.

    Both series are resampled on a ``dt_s`` grid; the FSR conductance (roughly a power of
    force) is correlated against the reference force after removing means and scaling.
    Returns ``(lag_s, peak_corr)``: the reference sample at ``t_ref`` belongs to FSR time
    ``t_ref - lag_s`` (so ``ref_time = fsr_time + lag_s``); ``peak_corr`` is the normalised
    correlation at the peak (1 = identical shape). Raises CalibrationError if the traces do
    not look alike (peak correlation < 0.5).
    """
    circuit = circuit or Circuit()
    tf = np.asarray(t_fsr_s, dtype=np.float64)
    tr = np.asarray(t_ref_s, dtype=np.float64)
    g = counts_to_conductance_S(counts, circuit.r_m_ohm, circuit.vcc_V, circuit.adc_bits)
    g = np.where(np.isfinite(g), g, np.nan)
    g = np.nan_to_num(g, nan=float(np.nanmax(g)) if np.isfinite(np.nanmax(g)) else 0.0)
    fr = np.asarray(force_ref_N, dtype=np.float64)
    if tf.size < 10 or tr.size < 10:
        raise CalibrationError("reference mode needs at least 10 samples in each trace")
    gf = np.arange(tf[0], tf[-1], dt_s)
    gr = np.arange(tr[0], tr[-1], dt_s)
    a = np.interp(gf, tf, g)
    b = np.interp(gr, tr, fr)
    a = (a - a.mean()) / (a.std() or 1.0)
    b = (b - b.mean()) / (b.std() or 1.0)
    # Full cross-correlation xc[l] = sum_n b[n + l] a[n] by FFT, lags -(len(a)-1)..len(b)-1.
    nfft = 1 << int(math.ceil(math.log2(a.size + b.size - 1)))
    cc = np.fft.irfft(np.fft.rfft(b, nfft) * np.conj(np.fft.rfft(a, nfft)), nfft)
    xc = np.concatenate([cc[nfft - (a.size - 1):], cc[: b.size]])
    lags = np.arange(-(a.size - 1), b.size)
    # Unnormalised correlation of mean-free signals: largest where the shapes match over the
    # longest overlap (a short overlap that happens to match cannot win).
    overlap = np.minimum(b.size, a.size + lags) - np.maximum(0, lags)
    ok = overlap >= 0.3 * min(a.size, b.size)
    lag_t = lags * dt_s + (gr[0] - gf[0])
    if max_lag_s is not None:
        ok &= np.abs(lag_t) <= max_lag_s
    if not ok.any():
        raise CalibrationError("reference and FSR traces do not overlap in time enough to align")
    k = int(np.argmax(np.where(ok, xc, -np.inf)))
    coarse = float(lag_t[k])

    # Refine: Pearson correlation over the overlap, on a fine grid of lags around the peak.
    def pearson(lag: float) -> float:
        tq = gf + lag
        inside = (tq >= tr[0]) & (tq <= tr[-1])
        if inside.sum() < 10:
            return -1.0
        r = np.corrcoef(a[inside], np.interp(tq[inside], tr, fr))[0, 1]
        return float(r) if np.isfinite(r) else -1.0

    fine = coarse + np.linspace(-3 * dt_s, 3 * dt_s, 61)
    rs = np.array([pearson(v) for v in fine])
    j = int(np.argmax(rs))
    lag = float(fine[j])
    if 0 < j < rs.size - 1:
        y0, y1, y2 = rs[j - 1], rs[j], rs[j + 1]
        den = y0 - 2 * y1 + y2
        if den < 0:
            lag += float(0.5 * (y0 - y2) / den) * float(fine[1] - fine[0])
    peak = pearson(lag)
    if not np.isfinite(peak) or peak < 0.5:
        raise CalibrationError(
            f"the reference force does not match the FSR reading (best correlation {peak:.2f}); "
            "check that the load cell was under the same sensor and the CSV is t_s,force_N"
        )
    return lag, peak


def reference_points(
    t_fsr_s: np.ndarray,
    counts: np.ndarray,
    t_ref_s: np.ndarray,
    force_ref_N: np.ndarray,
    *,
    lag_s: float,
    n_levels: int = 10,
    smooth_s: float = 0.1,
    min_samples: int = 5,
) -> list[LoadPoint]:
    """Turn a continuous (FSR, reference) pair into calibration points at force levels.

    The reference force is interpolated at each FSR sample time (``t + lag_s``); samples are
    split into rising and falling (sign of the smoothed force derivative) and binned around
    ``n_levels`` force levels spread between the 5th and 95th percentile of the loaded part;
    per level and direction, a local straight line through (force, counts) gives the counts at
    the level itself. A level is used only where the FSR is above its no-load reading.
    """
    tf = np.asarray(t_fsr_s, dtype=np.float64)
    c = np.asarray(counts, dtype=np.float64)
    tr = np.asarray(t_ref_s, dtype=np.float64)
    fr = np.asarray(force_ref_N, dtype=np.float64)
    tq = tf + lag_s
    inside = (tq >= tr[0]) & (tq <= tr[-1])
    if inside.sum() < 20:
        raise CalibrationError("after alignment the reference covers fewer than 20 FSR samples")
    f = np.interp(tq[inside], tr, fr)
    c = c[inside]
    t = tf[inside]
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.01
    w = max(1, int(round(smooth_s / dt)))
    ker = np.ones(w) / w
    fs = np.convolve(f, ker, mode="same")
    dfdt = np.gradient(fs, t)
    loaded = f > max(0.05 * float(np.max(f)), 1e-3)
    if loaded.sum() < 20:
        raise CalibrationError("the reference force never rose above 5% of its peak")
    lo, hi = np.percentile(f[loaded], [5, 95])
    levels = np.linspace(lo, hi, n_levels)
    half = 0.5 * (levels[1] - levels[0]) if n_levels > 1 else 0.5
    pts: list[LoadPoint] = []
    # A zero-load point from the unloaded part (reference below 0.05 N), if there is one.
    rest = f < 0.05
    if rest.sum() >= min_samples:
        pts.append(LoadPoint(load_N=0.0, direction="up", counts_mean=float(np.mean(c[rest])),
                             counts_std=float(np.std(c[rest])), n_samples=int(rest.sum())))
    for lev in levels:
        for name, sel in (("up", dfdt > 0), ("down", dfdt < 0)):
            m = sel & (np.abs(f - lev) <= half)
            if m.sum() < min_samples:
                continue
            x = f[m] - lev
            if np.ptp(x) > 1e-9:
                slope, icpt = np.polyfit(x, c[m], 1)
                resid = c[m] - (icpt + slope * x)
            else:
                icpt, resid = float(np.mean(c[m])), c[m] - np.mean(c[m])
            pts.append(LoadPoint(load_N=float(lev), direction=name, counts_mean=float(icpt),
                                 counts_std=float(np.std(resid)), n_samples=int(m.sum())))
    return pts


# --------------------------------------------------------------------------------------------
# The calibration file
