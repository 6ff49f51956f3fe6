"""Coded sync: time every switch of the LED in a trace (dark marks, the window's start and end).

:func:`find_led_marks` splits the trace into lit and dark runs and times each mark's two edges
with the sub-frame model of :mod:`dataset.led_edges`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dataset.errors import UsageError
from dataset.led_edges import (
    check_trace,
    half_crossing,
    subframe_off_time,
    subframe_on_time,
    trace_levels,
)

#: A dark run of the trace at most this long (s) is a mark; longer ones lie outside the LED's
#: window (the longest mark is 130 ms; a frame or two of slack on each side).
MAX_MARK_S = 0.25
#: Floor of an edge's timing uncertainty (s) when it falls inside an exposure: the codec's
#: error on the partly lit frames (a few % of the step) at a 1/120 s exposure.
EDGE_SIGMA_FLOOR_S = 0.25e-3
#: Frames kept around each switch for the trace fit: ``frame - WINDOW_BEFORE`` up to
#: ``frame + WINDOW_AFTER - 1`` (``frame``: the first frame past half-way).
WINDOW_BEFORE = 2
WINDOW_AFTER = 2


@dataclass(frozen=True, kw_only=True)
class TimedEdge:
    """One LED switch timed from the partly lit frames (coded sync)."""

    #: "off" (LED goes dark) or "on".
    kind: str
    #: "mark" (a dark mark's start or end), "start" (the LED window's first light) or "end".
    role: str
    t_video_s: float
    #: First frame at least half lit (on) / at most half lit (off).
    frame: int
    p_prev: float
    p_frame: float
    #: The switch fell in the unexposed gap between two exposures (E < T): it is only known
    #: to lie in that gap, and ``sigma_s`` says so.
    in_gap: bool
    #: Timing uncertainty (s, one standard deviation).
    sigma_s: float
    #: The video times (s) between which the switch must lie: the unexposed gap (widened by
    #: the noise) for an edge in a gap, else +/- 3 sigma around ``t_video_s``.
    lo_s: float = 0.0
    hi_s: float = 0.0
    #: The frames around the switch the trace fit models (:mod:`dataset.sync_trace`): their
    #: exposure starts (s) and lit fractions between this edge's dark and lit levels, frames
    #: ``window_first .. window_first + len(window_p) - 1`` of the video.
    window_first: int = 0
    window_t_s: tuple[float, ...] = ()
    window_p: tuple[float, ...] = ()


@dataclass(frozen=True, kw_only=True)
class CodedMarks:
    """Every LED switch in a coded-sync trace (:func:`find_led_marks`)."""

    edges: tuple[TimedEdge, ...]
    #: (K, 2) video times (s) of each complete mark's dark start and end (LED on again).
    marks_video_s: np.ndarray
    #: Index into ``edges`` of each mark's two edges, (K, 2).
    mark_edges: np.ndarray
    off_level: float
    on_level: float
    noise: float
    warnings: tuple[str, ...] = ()
    #: The exposure the edges were timed with (s).
    exposure_s: float | None = None


def _runs(state: np.ndarray) -> list[tuple[int, int, bool]]:
    """Runs ``(start, stop, value)`` of a bool array."""
    change = np.flatnonzero(state[1:] != state[:-1]) + 1
    bounds = np.concatenate([[0], change, [state.size]])
    return [(int(a), int(b), bool(state[a])) for a, b in zip(bounds[:-1], bounds[1:],
                                                               strict=True)]


def find_led_marks(
    brightness: np.ndarray,
    t_video_s: np.ndarray,
    exposure_s: float,
    *,
    min_contrast: float = 8.0,
    min_snr: float = 8.0,
    where: str = "the LED region",
    level_frames: int = 4,
) -> CodedMarks:
    """Time every switch of a coded-sync LED trace to a fraction of a frame.

    The trace is split into lit and dark runs (2-means levels, hysteresis at 25%/75%). A dark
    run of at most :data:`MAX_MARK_S` between two lit runs is a mark: its start (off) and end
    (on) are timed with the sub-frame model of :func:`subframe_off_time` /
    :func:`subframe_on_time`, normalised between the local lit level (median of
    ``level_frames`` frames beside the edge, clear of it) and the mark's own dark level (the
    median of its fully dark frames, or of all dark frames of the trace if it has none). A
    rise after a long dark run is the LED window's start, a fall into one its end. Raises
    :class:`SyncError` when the trace has no clear two-level LED.
    """
    b, t = check_trace(brightness, t_video_s, exposure_s)
    period_s = float(np.median(np.diff(t)))
    if exposure_s > period_s * 1.001:
        raise UsageError(
            f"exposure {exposure_s * 1e3:.2f} ms is longer than the frame period "
            f"{period_s * 1e3:.2f} ms"
        )
    lo, hi, noise = trace_levels(b, min_contrast=min_contrast, min_snr=min_snr, where=where)
    runs = _runs(_hysteresis_state(b, lo, hi))
    global_dark = _dark_level(b, runs, lo)
    tr = _MarkTrace(b=b, t=t, exposure_s=exposure_s, gap_s=max(period_s - exposure_s, 0.0),
                    contrast=hi - lo, noise=noise, level_frames=level_frames)
    edges, marks, mark_edges, skipped = _time_runs(tr, runs, global_dark, period_s)
    warnings: list[str] = []
    if skipped:
        warnings.append(f"{skipped} dark mark(s) could not be timed (unclear levels)")
    # runs are in time order, and so are the edges (mark_edges index them)
    return CodedMarks(edges=tuple(edges), marks_video_s=np.array(marks, np.float64).reshape(-1, 2),
                      mark_edges=np.array(mark_edges, np.int64).reshape(-1, 2),
                      off_level=float(global_dark), on_level=float(hi), noise=noise,
                      warnings=tuple(warnings), exposure_s=float(exposure_s))


def _hysteresis_state(b: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(F,) bool lit state of each frame: switches on above 75% and off below 25% of the way
    from ``lo`` to ``hi``, starting from the side of the mid-level the first frame is on."""
    contrast = hi - lo
    up, down = lo + 0.75 * contrast, lo + 0.25 * contrast
    state = np.empty(b.size, bool)
    cur = bool(b[0] > (lo + hi) / 2)
    for i, v in enumerate(b):
        if not cur and v > up:
            cur = True
        elif cur and v < down:
            cur = False
        state[i] = cur
    return state


def _dark_level(b: np.ndarray, runs: list[tuple[int, int, bool]], lo: float) -> float:
    """Median of the fully dark frames (dark runs of 3 frames or more without their first and
    last frame); ``lo`` when there are none."""
    dark_inner = np.zeros(b.size, bool)
    for a, z, lit in runs:
        if not lit and z - a >= 3:
            dark_inner[a + 1 : z - 1] = True
    return float(np.median(b[dark_inner])) if dark_inner.any() else lo


@dataclass(frozen=True, kw_only=True)
class _MarkTrace:
    """A trace being timed: the (F,) brightness ``b`` and frame times ``t``, the exposure and
    the unexposed gap between frames (s), the trace's contrast and noise, and how many frames
    give a lit level."""

    b: np.ndarray
    t: np.ndarray
    exposure_s: float
    gap_s: float
    contrast: float
    noise: float
    level_frames: int

    def lit_level(self, a: int, z: int, near_end: bool) -> float | None:
        """Median of up to ``level_frames`` lit frames of run [a, z) beside the edge."""
        n_lev = self.level_frames
        i0, i1 = (max(a, z - 1 - n_lev), z - 1) if near_end else (a + 1, a + 1 + n_lev)
        seg = self.b[i0:i1]
        return float(np.median(seg)) if seg.size else None

    def time_edge(self, kind: str, role: str, k0: int, lit_lev: float,
                  dark_lev: float) -> TimedEdge | None:
        """The switch near frame ``k0`` timed between ``dark_lev`` and ``lit_lev``; None when
        the levels are less than half the trace's contrast apart or the switch is at frame 0."""
        b, t, exposure_s, noise = self.b, self.t, self.exposure_s, self.noise
        span = lit_lev - dark_lev
        if span < 0.5 * self.contrast:
            return None
        p = (b - dark_lev) / span
        k = half_crossing(p, k0, kind)
        if k < 1:
            return None
        noise_p = max(3.0 * noise / span, 0.08)
        s = float(np.clip(p[k - 1], 0, 1) + np.clip(p[k], 0, 1))
        fn = subframe_on_time if kind == "on" else subframe_off_time
        te = fn(float(t[k - 1]), float(t[k]), float(p[k - 1]), float(p[k]), exposure_s, noise_p)
        in_gap = self.gap_s > 1e-6 and abs(s - 1.0) <= noise_p
        if in_gap:
            sigma = max(self.gap_s / math.sqrt(12.0), EDGE_SIGMA_FLOOR_S)
            lo_s = float(t[k - 1]) + exposure_s * (1.0 - noise_p)
            hi_s = float(t[k]) + exposure_s * noise_p
        else:
            sigma = max(exposure_s * math.sqrt(2.0) * noise / span, EDGE_SIGMA_FLOOR_S)
            lo_s, hi_s = float(te) - 3 * sigma, float(te) + 3 * sigma
        w0, w1 = max(k - WINDOW_BEFORE, 0), min(k + WINDOW_AFTER, p.size)
        return TimedEdge(kind=kind, role=role, t_video_s=float(te), frame=int(k),
                         p_prev=float(p[k - 1]), p_frame=float(p[k]), in_gap=bool(in_gap),
                         sigma_s=float(sigma), lo_s=lo_s, hi_s=hi_s, window_first=int(w0),
                         window_t_s=tuple(float(v) for v in t[w0:w1]),
                         window_p=tuple(float(v) for v in p[w0:w1]))


def _time_runs(tr: _MarkTrace, runs: list[tuple[int, int, bool]], global_dark: float,
               period_s: float
               ) -> tuple[list[TimedEdge], list[tuple[float, float]], list[tuple[int, int]], int]:
    """Time the edges of every dark run: (edges, marks' video times, marks' edge indices,
    marks that could not be timed). A short dark run between two lit ones is a mark, a long
    one the time outside the LED's window; a short one at the video's start or end is
    skipped silently."""
    edges: list[TimedEdge] = []
    marks: list[tuple[float, float]] = []
    mark_edges: list[tuple[int, int]] = []
    skipped = 0
    t = tr.t
    for j, (a, z, lit) in enumerate(runs):
        if lit:
            continue
        dur_s = t[z - 1] - t[a] + period_s if z > a else 0.0
        before = runs[j - 1] if j > 0 else None
        after = runs[j + 1] if j + 1 < len(runs) else None
        inner = tr.b[a + 1 : z - 1]
        dark_lev = float(np.median(inner)) if inner.size else global_dark
        if before is not None and after is not None and dur_s <= MAX_MARK_S:
            pair = _time_mark(tr, a, z, before, after, dark_lev)
            if pair is None:
                skipped += 1
                continue
            mark_edges.append((len(edges), len(edges) + 1))
            edges += list(pair)
            marks.append((pair[0].t_video_s, pair[1].t_video_s))
        elif dur_s > MAX_MARK_S:
            edges += _window_edges(tr, a, z, before, after, dark_lev)
    return edges, marks, mark_edges, skipped


def _time_mark(tr: _MarkTrace, a: int, z: int, before: tuple[int, int, bool],
               after: tuple[int, int, bool], dark_lev: float
               ) -> tuple[TimedEdge, TimedEdge] | None:
    """The off and on edge of the mark ``[a, z)`` between two lit runs, or None when either
    cannot be timed or they are not in order."""
    l_before = tr.lit_level(before[0], before[1], True)
    l_after = tr.lit_level(after[0], after[1], False)
    if l_before is None or l_after is None:
        return None
    e_off = tr.time_edge("off", "mark", a, l_before, dark_lev)
    e_on = tr.time_edge("on", "mark", z, l_after, dark_lev)
    if e_off is None or e_on is None or not e_on.t_video_s > e_off.t_video_s:
        return None
    return e_off, e_on


def _window_edges(tr: _MarkTrace, a: int, z: int, before: tuple[int, int, bool] | None,
                  after: tuple[int, int, bool] | None, dark_lev: float) -> list[TimedEdge]:
    """The LED window's end (a fall into the long dark run ``[a, z)``) and start (the rise
    after it), those that have a lit run beside them and can be timed."""
    out: list[TimedEdge] = []
    if before is not None:  # the LED window ends here
        lev = tr.lit_level(before[0], before[1], True)
        e = None if lev is None else tr.time_edge("off", "end", a, lev, dark_lev)
        if e is not None:
            out.append(e)
    if after is not None:  # the LED window starts here
        lev = tr.lit_level(after[0], after[1], False)
        e = None if lev is None else tr.time_edge("on", "start", z, lev, dark_lev)
        if e is not None:
            out.append(e)
    return out
