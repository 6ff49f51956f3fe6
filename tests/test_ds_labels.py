"""Per-frame labels: exposure averaging, gaps, flags, the zero-phase filter, the valid mask."""

from __future__ import annotations

import numpy as np
import pytest

from dataset import labels as L

T = 1001 / 60000


def test_exposure_average_is_exact_for_piecewise_linear_signals() -> None:
    t = np.arange(0, 5, 0.01)
    v = np.stack([3 * t + 1, np.abs(np.sin(t))], axis=1)
    a = np.arange(0.2, 4.5, T)
    b = a + T / 2
    avg, cov, _, _ = L.exposure_average(t, v, a, b, max_gap_s=0.015)
    assert cov.all()
    assert np.allclose(avg[:, 0], 3 * (a + b) / 2 + 1)
    # Brute-force average of the linear interpolant.
    for i in (0, 7, 100):
        x = np.linspace(a[i], b[i], 20001)
        ref = np.interp(x, t, v[:, 1]).mean()
        assert avg[i, 1] == pytest.approx(ref, abs=1e-6)


def test_gaps_are_never_interpolated_across() -> None:
    t = np.arange(0, 2, 0.01)
    keep = (t < 0.5) | (t > 0.8)
    t, v = t[keep], np.ones((keep.sum(), 2))
    a = np.arange(0, 1.9, T)
    avg, cov, _, _ = L.exposure_average(t, v, a, a + T, max_gap_s=0.015)
    inside_gap = (a + T > 0.49) & (a < 0.81)
    assert not cov[inside_gap].any()
    assert np.isnan(avg[inside_gap]).all()
    assert cov[~inside_gap & (a + T <= t[-1])].all()


def _labels(force, flags=None, on=0.5, off=4.0, drop=None):
    t_s = np.arange(0, 5, 0.01)
    if drop is not None:
        keep = (t_s < drop[0]) | (t_s > drop[1])
        t_s, force = t_s[keep], force[keep]
        flags = None if flags is None else flags[keep]
    flags = np.zeros(force.shape, np.uint8) if flags is None else flags
    tf = np.arange(0, 4.9, T)
    return tf, L.frame_labels(
        frame_t_video_s=tf, exposure_s=T / 2, sample_t_video_s=t_s, force=force,
        sample_flags=flags, led_on_video_s=on, led_off_video_s=off, fps=1 / T, max_gap_s=0.015,
    )


def test_valid_mask_reasons() -> None:
    t_s = np.arange(0, 5, 0.01)
    force = np.stack([5 + np.sin(t_s), 6 + np.cos(t_s)], axis=1)
    flags = np.zeros(force.shape, np.uint8)
    flags[(t_s > 2.0) & (t_s < 2.1), 1] = L.FLAG_SATURATED
    flags[(t_s > 3.0) & (t_s < 3.1), 0] = L.FLAG_BELOW_BREAK
    tf, lab = _labels(force, flags, drop=(1.2, 1.4))
    r = lab.invalid_reason
    assert (r[tf < 0.5] & L.OUTSIDE_LED).all() and (r[tf + T / 2 > 4.0] & L.OUTSIDE_LED).all()
    assert (r[(tf > 1.21) & (tf < 1.38)] & L.NO_SAMPLES).all()
    assert (r[(tf > 2.02) & (tf < 2.08)] & L.SATURATED).all()
    assert (r[(tf > 3.02) & (tf < 3.08)] & L.BELOW_BREAK).all()
    # below the break force the label is 0 N and stays valid (rest frames are data)
    assert lab.valid[(tf > 3.02) & (tf < 3.08)].all()
    ok = (tf > 0.6) & (tf < 1.1)
    assert lab.valid[ok].all()
    assert np.allclose(lab.force_mean_N, lab.force_N.mean(axis=1), equal_nan=True)
    # The first frame after the gap has force but no difference.
    after = int(np.flatnonzero(tf > 1.4)[0])
    assert np.isnan(lab.dforce_N[after]) and not lab.valid[after]


def test_difference_filter_is_zero_phase() -> None:
    t_s = np.arange(0, 5, 0.01)
    f = 5 + 2 * np.sin(2 * np.pi * 0.5 * t_s)
    tf, lab = _labels(np.stack([f, f], axis=1), on=0.0, off=None)
    d = lab.dforce_N
    ok = np.isfinite(d)
    # Expected: the derivative per frame of the exposure-averaged signal, centred half a frame
    # back; a 0.5 Hz sine passes a 3 Hz low-pass almost unchanged and with no lag.
    tc = tf + T / 4 - T / 2
    expect = 2 * 2 * np.pi * 0.5 * np.cos(2 * np.pi * 0.5 * tc) * T
    mid = ok & (tf > 0.5) & (tf < 4.3)
    assert np.max(np.abs(d[mid] - expect[mid])) < 0.03 * np.max(np.abs(expect))
    lag = np.argmax(np.correlate(d[mid] - d[mid].mean(), expect[mid] - expect[mid].mean(), "full"))
    assert lag - (mid.sum() - 1) == 0
    # The filter removes high-frequency noise from the difference.
    rng = np.random.default_rng(0)
    noisy = f + rng.normal(0, 0.05, f.size)
    _, lab2 = _labels(np.stack([noisy, noisy], axis=1), on=0.0, off=None)
    assert np.nanstd(lab2.dforce_N - lab.dforce_N) < 0.5 * np.nanstd(lab2.dforce_raw_N -
                                                                      lab.dforce_raw_N)


def test_raw_count_flags() -> None:
    f = L.raw_count_flags(np.array([[0, 5], [1023, 400]]))
    assert f.tolist() == [[L.FLAG_BELOW_BREAK, 0], [L.FLAG_SATURATED, 0]]
