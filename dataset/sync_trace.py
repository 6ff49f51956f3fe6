"""Coded sync: fit offset and drift to the LED trace itself, frame by frame (the trace fit).

The edge fit of :mod:`dataset.sync` turns each LED switch into one video time; an edge that
falls in the unexposed gap between two exposures is then only an interval. Here the model is
the camera's: frame ``j`` integrates the LED over its exposure ``[t_j, t_j + E]``, and the LED
is dark exactly when the recording's schedule says so (each switch at a known MCU tick). Under
the mapping ``t_video = a + b * (t_mcu - x_ref)`` every frame around a matched switch has a
predicted lit fraction ``q_j(a, b)`` (the exposure's overlap with the lit schedule), and its
measured one ``p_j`` (the trace between the edge's local dark and lit levels, as
:mod:`dataset.led_marks` normalises it). The fit minimises ``sum (g(q_j) - p_j)^2`` over
offset, drift and the two coefficients of ``g``, the trace's response to a partly lit frame:

    g(q) = q + q (1 - q) (c1 + c2 (2 q - 1))

(0 and 1 stay fixed; the codec renders partly lit frames a few percent off their lit fraction,
darker at small fractions and brighter at large ones, which biases on and off edges in
opposite directions). Each frame counts with the same weight: a partly lit frame pins its
switch to ``E * sigma_p``; a fully lit or dark frame has zero residual while the predicted
switch stays in the gap next to it and a growing one when the line would move the switch into
its exposure, so the edges in a gap enter as the intervals they are, with soft boundaries of
about ``E * sigma_p``. ``scipy.optimize.least_squares`` (soft-L1 loss at 3 sigma) from the
edge fit's line, twice: the second time with sigma the first fit's robust scatter of the
partly lit frames.

The information is in the partly lit frames: about one per switch that falls inside an
exposure. :attr:`TraceFit.drift_sd_ppm` is the fit's own standard deviation of the drift
(``E * sigma_p / sqrt(sum (x_i - mean x)^2)`` over the partly lit frames): what the stretch
of video allows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: The trace's error on a partly lit frame (lit fraction, one sd) that scales the first
#: pass's robust loss: about the codec's error at the default camera settings (docs/sync.md).
PARTIAL_SIGMA_P = 0.03
#: The robust loss turns from squares to absolute values this many sigma out; sigma is the
#: trace's own error on partly lit frames (a first fit's robust estimate, at least
#: MIN_SIGMA_P).
LOSS_SCALE = 3.0
MIN_SIGMA_P = 0.005
#: Prior sd of the response coefficients (c1, c2): they stay near 0 on short videos with few
#: partly lit frames.
RESPONSE_PRIOR = (0.3, 0.5)
#: A frame is partly lit when its predicted fraction is inside (PARTIAL_EPS, 1 - PARTIAL_EPS).
PARTIAL_EPS = 0.01
#: The trace fit needs this many partly lit frames; fewer, and the edge fit stands.
MIN_PARTIAL_FRAMES = 4


@dataclass(frozen=True, kw_only=True)
class TraceFit:
    """The result of :func:`fit_trace`: ``t_video = a + b * (t_mcu_s - x_ref_s)``."""

    a: float
    b: float
    #: Response coefficients (c1, c2) of ``g`` (module docstring).
    response: tuple[float, float]
    #: Frames modelled, and those partly lit under the fit.
    n_frames: int
    n_partial: int
    #: RMS residual of the partly lit frames (lit fraction).
    sigma_p: float
    #: One standard deviation of the fitted drift (ppm) from the partly lit frames.
    drift_sd_ppm: float


@dataclass(frozen=True, kw_only=True)
class _Frames:
    """The frames the fit models: exposure start ``t`` (s), measured lit fraction ``p``, the
    group each belongs to (``g``: a mark, or a lone window edge) and each group's dark
    intervals as MCU-time offsets from ``x_ref`` (``lo``/``hi``, s; +-inf for an open side)."""

    t: np.ndarray
    p: np.ndarray
    g: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


def _frames(groups: Sequence[Sequence[tuple[object, float]]]) -> _Frames:
    """Collect the windows of each group's edges, ``(TimedEdge, t_mcu_s - x_ref)`` pairs: a
    mark is (off, on), a window edge alone. A frame in two windows of a group keeps the value
    of the edge whose switch frame is nearer."""
    ts: list[float] = []
    ps: list[float] = []
    gs: list[int] = []
    lo = np.full(len(groups), -np.inf)
    hi = np.full(len(groups), np.inf)
    for gi, group in enumerate(groups):
        best: dict[int, tuple[int, float, float]] = {}
        for e, x in group:
            if e.kind == "off":
                lo[gi] = x
            else:
                hi[gi] = x
            for i, (t, p) in enumerate(zip(e.window_t_s, e.window_p, strict=True)):
                f = e.window_first + i
                d = abs(f - e.frame)
                if f not in best or d < best[f][0]:
                    best[f] = (d, t, p)
        for _, t, p in best.values():
            ts.append(t)
            ps.append(p)
            gs.append(gi)
    return _Frames(t=np.asarray(ts), p=np.asarray(ps), g=np.asarray(gs, np.int64), lo=lo, hi=hi)


def lit_fraction(t_s: np.ndarray, exposure_s: float, dark_lo_s: np.ndarray,
                 dark_hi_s: np.ndarray) -> np.ndarray:
    """Lit fraction of each exposure ``[t, t + E]`` with the LED dark in ``[lo, hi)`` (video
    s, either side may be infinite) and lit otherwise."""
    t0 = np.asarray(t_s, dtype=np.float64)
    dark = np.clip(np.minimum(t0 + exposure_s, dark_hi_s) - np.maximum(t0, dark_lo_s), 0.0,
                   exposure_s)
    return 1.0 - dark / exposure_s


def response(q: np.ndarray, c1: float, c2: float) -> np.ndarray:
    """The trace's lit fraction for a frame lit for fraction ``q`` of its exposure."""
    u = q * (1.0 - q)
    return q + u * (c1 + c2 * (2.0 * q - 1.0))


def fit_trace(groups: Sequence[Sequence[tuple[object, float]]], *, a0: float, b0: float,
              exposure_s: float) -> TraceFit | None:
    """Fit ``t_video = a + b * x`` to the frames around every switch (module docstring).

    ``groups``: the matched switches, each mark as ((off edge, x_off), (on edge, x_on)) and a
    window edge alone, with ``x`` its MCU time minus ``x_ref`` (s) and each edge a
    :class:`~dataset.led_marks.TimedEdge` carrying its window of frames; ``(a0, b0)``: the
    edge fit's line. None when the edges carry no windows or fewer than
    :data:`MIN_PARTIAL_FRAMES` frames are partly lit.
    """
    from scipy.optimize import least_squares

    fr = _frames(groups)
    if fr.t.size == 0:
        return None
    E = float(exposure_s)
    prior = np.asarray(RESPONSE_PRIOR)

    def q_of(p: np.ndarray) -> np.ndarray:
        a, b = a0 + p[0] * 1e-3, b0 + p[1] * 1e-6
        lo = a + b * fr.lo[fr.g]
        hi = a + b * fr.hi[fr.g]
        return lit_fraction(fr.t, E, lo, hi)

    def solve(x0: np.ndarray, sigma: float):
        def fun(p: np.ndarray) -> np.ndarray:
            r = (response(q_of(p), p[2], p[3]) - fr.p) / sigma
            return np.concatenate([r, p[2:] / prior])

        return least_squares(fun, x0=x0, loss="soft_l1", f_scale=LOSS_SCALE,
                             x_scale=[0.05, 0.5, 0.05, 0.05], diff_step=1e-4).x

    q0 = q_of(np.zeros(4))
    if int(((q0 > PARTIAL_EPS) & (q0 < 1 - PARTIAL_EPS)).sum()) < MIN_PARTIAL_FRAMES:
        return None
    # twice: the second time with the loss scaled to this trace's own error
    x = solve(np.zeros(4), PARTIAL_SIGMA_P)
    q = q_of(x)
    part = (q > PARTIAL_EPS) & (q < 1 - PARTIAL_EPS)
    if int(part.sum()) < MIN_PARTIAL_FRAMES:
        return None
    r = (response(q, x[2], x[3]) - fr.p)[part]
    x = solve(x, max(1.4826 * float(np.median(np.abs(r - np.median(r)))), MIN_SIGMA_P))
    q = q_of(x)
    part = (q > PARTIAL_EPS) & (q < 1 - PARTIAL_EPS)
    if int(part.sum()) < MIN_PARTIAL_FRAMES:
        return None
    a, b = a0 + x[0] * 1e-3, b0 + x[1] * 1e-6
    res = response(q, x[2], x[3]) - fr.p
    sigma_p = float(np.sqrt(np.mean(res[part] ** 2)))
    # x of each partly lit frame's switch: the nearer side of its group's dark interval
    t_sw_lo, t_sw_hi = a + b * fr.lo[fr.g], a + b * fr.hi[fr.g]
    x_part = np.where(np.abs(fr.t + E / 2 - t_sw_lo) < np.abs(fr.t + E / 2 - t_sw_hi),
                      fr.lo[fr.g], fr.hi[fr.g])[part]
    spread = float(np.sum((x_part - x_part.mean()) ** 2))
    sd = E * max(sigma_p, 1e-6) / np.sqrt(spread) * 1e6 if spread > 0 else float("inf")
    return TraceFit(a=float(a), b=float(b), response=(float(x[2]), float(x[3])),
                    n_frames=int(fr.t.size), n_partial=int(part.sum()), sigma_p=sigma_p,
                    drift_sd_ppm=float(sd))
