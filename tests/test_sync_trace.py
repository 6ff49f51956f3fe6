"""The coded sync's trace fit (dataset.sync_trace): offset and drift fitted to the frames
around every LED switch through the camera's exposure model, on synthetic traces with a known
mapping; and the scan's contrast-weighted blocks for a coded trace."""

from __future__ import annotations

import numpy as np
import pytest

from dataset.led import find_led_marks
from dataset.sync import fit_coded
from dataset.sync_trace import fit_trace, lit_fraction, response
from dataset.synccode import mark_schedule_ticks

T = 1001 / 60000
E = 1 / 120
SID = 11
SCALE, OFFSET = 1 + 230e-6, 1.5  # video s = OFFSET + SCALE * mcu s
T0_US = 1_000_000


def _session(led_s: int = 60, c: tuple[float, float] = (0.0, 0.0), noise: float = 0.3,
             seed: int = 3):
    """A coded trace (marks of session SID, 10 ms ticks): brightness 40 dark, 190 lit, each
    frame's lit fraction passed through ``response(q, *c)``, Gaussian noise."""
    from rig.sim.camera import exposure_overlap

    ticks = mark_schedule_ticks(SID, 10_000, led_s * 1000)
    rec_us = T0_US + ticks * 10_000
    dark_v = OFFSET + SCALE * rec_us * 1e-6
    on_v, off_v = OFFSET + SCALE * T0_US * 1e-6, OFFSET + SCALE * (T0_US * 1e-6 + led_s)
    t = np.arange(int((led_s + 3) / T)) * T
    q = exposure_overlap(t, E, on_v, off_v)
    for d0, d1 in dark_v:
        q -= exposure_overlap(t, E, d0, d1)
    q = np.clip(q, 0.0, 1.0)
    b = 40 + 150 * response(q, *c) + np.random.default_rng(seed).normal(0, noise, t.size)
    return t, b, rec_us, led_s


def _fit(t, b, rec_us, led_s, exposure_s=E):
    marks = find_led_marks(b, t, exposure_s)
    return fit_coded(video_edges=marks, rec_marks_mcu_us=rec_us, on_mcu_us=T0_US,
                     off_mcu_us=T0_US + led_s * 1_000_000, led_ms=led_s * 1000,
                     frame_period_s=T, session_id=SID), marks


def _map_err_s(sync, span_s: float = 64.0) -> float:
    x_us = np.linspace(0, span_s, 200) * 1e6
    return float(np.abs(sync.mcu_to_video_s(x_us) - (OFFSET + SCALE * x_us * 1e-6)).max())


def test_lit_fraction_matches_the_camera() -> None:
    from rig.sim.camera import exposure_overlap

    t = np.linspace(0.0, 0.2, 97)
    want = 1 - exposure_overlap(t, E, 0.05, 0.13)
    np.testing.assert_allclose(lit_fraction(t, E, np.full(t.size, 0.05), 0.13), want, atol=1e-12)
    # open sides: dark before an on switch, dark after an off switch
    np.testing.assert_allclose(lit_fraction(t, E, -np.inf, 0.05),
                               exposure_overlap(t, E, 0.05, None), atol=1e-12)
    np.testing.assert_allclose(lit_fraction(t, E, 0.13, np.inf),
                               1 - exposure_overlap(t, E, 0.13, None), atol=1e-12)
    assert response(np.array([0.0, 1.0]), 0.2, 0.4).tolist() == [0.0, 1.0]


def test_known_mapping_recovered_through_a_nonlinear_response() -> None:
    """Partly lit frames read off their lit fraction (as a codec renders them): the edge
    times are biased, on and off edges in opposite directions; the trace fit models the
    response and recovers the mapping and the response itself."""
    c = (0.10, 0.30)
    sync, _ = _fit(*_session(c=c))
    assert sync.trace_frames > 0 and sync.n_rejected == 0
    assert abs(sync.drift_ppm - (SCALE - 1) * 1e6) < 0.5
    assert _map_err_s(sync) < 30e-6
    assert sync.drift_sd_ppm is not None and 0 < sync.drift_sd_ppm < 0.5


def _matched_edges(**session) -> tuple[list, np.ndarray, float]:
    """A synthetic session's timed edges matched to its schedule: the edges, their MCU times
    (s, from their mean) and the true video time at that mean."""
    from dataset.sync import _paired_edges, match_marks

    t, b, rec_us, _led_s = _session(**session)
    marks = find_led_marks(b, t, E)
    m = match_marks(marks.marks_video_s, rec_us * 1e-6)
    x, _, _, used = _paired_edges(marks, rec_us, m)
    x_ref = float(np.mean(x))
    return used, (x - x_ref) * 1e-6, OFFSET + SCALE * x_ref * 1e-6


def test_the_response_that_biases_the_edges_is_fitted() -> None:
    used, xr, truth_a = _matched_edges(c=(0.15, 0.35), noise=0.2)
    groups = [[(used[i], xr[i]), (used[i + 1], xr[i + 1])] for i in range(0, len(used), 2)]
    # start 1 ms and 40 ppm away from the truth
    fit = fit_trace(groups, a0=truth_a + 1e-3, b0=SCALE + 40e-6, exposure_s=E)
    assert fit is not None
    assert abs(fit.a - truth_a) < 20e-6 and abs(fit.b - SCALE) * 1e6 < 0.5
    assert fit.response == pytest.approx((0.15, 0.35), abs=0.05)
    # the edges timed inside an exposure, through the sub-frame closed form, are biased
    inside = np.array([not e.in_gap for e in used])
    err = np.array([e.t_video_s for e in used]) - (truth_a + SCALE * xr)
    kind_on = np.array([e.kind == "on" for e in used])
    bias = np.mean(err[inside & ~kind_on]) - np.mean(err[inside & kind_on])
    assert bias > 0.1e-3  # off edges late, on edges early


def test_edges_in_the_gap_are_honoured_as_intervals() -> None:
    """Only the edges that fell in the unexposed gap between exposures: each one bounds the
    line to its gap; the fit ends with every switch predicted inside its gap (no frame of a
    gap edge predicted partly lit), from a start that violates many of them."""
    used, xr, truth_a = _matched_edges(noise=0.2)
    # the edges whose switch fell in a gap, 0.1 ms or more from either exposure
    true_s = truth_a + SCALE * xr
    gaps = [(e.window_t_s[1] + E + 1e-4 < ts < e.window_t_s[2] - 1e-4)
            for e, ts in zip(used, true_s, strict=True)]
    lone = [[(used[i], xr[i])] for i in range(len(used)) if gaps[i]]
    assert len(lone) >= 20
    assert all(used[i].in_gap for i in range(len(used)) if gaps[i])

    def violations(a: float, bb: float) -> int:
        n = 0
        for ((e, xi),) in lone:
            s = a + bb * xi
            lo, hi = e.window_t_s[1] + E, e.window_t_s[2]  # frames k-1 and k around the gap
            n += not (lo - 1e-5 <= s <= hi + 1e-5)
        return n

    a0, b0 = truth_a + 2.0e-3, SCALE - 30e-6
    assert violations(a0, b0) > 5
    # gap edges alone give no partly lit frame: the fit needs a few exposure edges too
    assert fit_trace(lone, a0=a0, b0=b0, exposure_s=E) is None
    inside = [[(used[i], xr[i])] for i in range(len(used)) if not used[i].in_gap][:6]
    fit = fit_trace(lone + inside, a0=a0, b0=b0, exposure_s=E)
    assert fit is not None and violations(fit.a, fit.b) == 0
    assert abs(fit.a - truth_a) < 0.2e-3 and abs(fit.b - SCALE) * 1e6 < 5


def test_edges_without_frames_keep_the_edge_fit() -> None:
    from dataclasses import replace

    t, b, rec_us, led_s = _session()
    marks = find_led_marks(b, t, E)
    bare = replace(marks, edges=tuple(replace(e, window_t_s=(), window_p=())
                                      for e in marks.edges))
    sync = fit_coded(video_edges=bare, rec_marks_mcu_us=rec_us, on_mcu_us=T0_US,
                     off_mcu_us=T0_US + led_s * 1_000_000, led_ms=led_s * 1000,
                     frame_period_s=T, session_id=SID)
    assert sync.trace_frames == 0 and sync.drift_sd_ppm is None
    assert abs(sync.drift_ppm - (SCALE - 1) * 1e6) < 3  # the edge fit's figure
