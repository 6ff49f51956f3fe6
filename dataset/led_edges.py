"""Sub-frame timing of LED switches in a per-frame brightness trace (pure functions).

:func:`find_led_edges` checks that the trace steps up exactly once (and down at most once) and
times each edge from the partially exposed frame; :func:`subframe_on_time` /
:func:`subframe_off_time` do the sub-frame maths (see :mod:`dataset.led`). The level, hysteresis
and half-way helpers here are shared with the region search, the video scan and the coded marks.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dataset.errors import SyncError, UsageError

#: BT.601 luma weights in B, G, R order. The trace is the region's luma: H.264 stores luma at
#: full resolution and quantises it more finely than chroma, so partially lit frames keep their
#: level better than in the green channel alone (smaller edge errors; docs/results.md). The
#: search uses the green channel to tell the LED from other things that brighten.
LUMA_BGR = np.array([0.114, 0.587, 0.299])

#: Hint for the no-LED-found errors so users know what to pass.
ROI_HINT = "pass --led-roi x,y,w,h (pixels) around the LED"


@dataclass(frozen=True, kw_only=True)
class Roi:
    """A pixel rectangle: columns ``x..x+w``, rows ``y..y+h``."""

    x: int
    y: int
    w: int
    h: int

    def __post_init__(self) -> None:
        if self.x < 0 or self.y < 0 or self.w <= 0 or self.h <= 0:
            raise UsageError(f"LED ROI must have x,y >= 0 and w,h > 0, got {self.as_text()}")

    @classmethod
    def parse(cls, text: str) -> Roi:
        """Parse ``"x,y,w,h"`` (pixels)."""
        parts = text.replace(" ", "").split(",")
        try:
            x, y, w, h = (int(p) for p in parts)
        except ValueError:
            raise UsageError(f"--led-roi must be x,y,w,h in integer pixels, got {text!r}") from None
        return cls(x=x, y=y, w=w, h=h)

    def as_text(self) -> str:
        return f"{self.x},{self.y},{self.w},{self.h}"

    def as_tuple(self) -> tuple[int, int, int, int]:
        return (self.x, self.y, self.w, self.h)

    def check_inside(self, width: int, height: int) -> None:
        if self.x + self.w > width or self.y + self.h > height:
            raise UsageError(
                f"--led-roi {self.as_text()} lies outside the {width}x{height} video frame"
            )


# ---------------------------------------------------------------------------------------------
# Sub-frame edge timing (pure)


def subframe_on_time(
    t_prev_s: float, t_k_s: float, p_prev: float, p_k: float, exposure_s: float, noise_p: float
) -> float:
    """Switch-on time (s, video clock) from the last off-ish frame ``k-1`` and first on-ish ``k``.

    ``p_prev``, ``p_k``: lit fractions of frames ``k-1`` and ``k`` (``p_k >= 0.5``).
    ``S = p_prev + p_k``; ``S > 1``: the LED lit during frame ``k-1``'s exposure,
    ``t_on = t_{k-1} + E (2 - S)``; ``S < 1``: during frame ``k``'s, ``t_on = t_k + E (1 - S)``.
    ``|S - 1| <= noise_p`` with a gap between exposures: see :func:`_gap_blend`.
    """
    s = float(np.clip(p_prev, 0.0, 1.0) + np.clip(p_k, 0.0, 1.0))

    def exact(s: float) -> float:
        if s >= 1.0:
            return t_prev_s + exposure_s * (2.0 - s)
        return t_k_s + exposure_s * (1.0 - s)

    return _gap_blend(s, exact, t_prev_s + exposure_s, t_k_s, noise_p)


def _gap_blend(s: float, exact: Callable[[float], float], gap_start: float, gap_end: float,
               noise_p: float) -> float:
    """With an unexposed gap between frames and ``S`` within ``noise_p`` of 1 the switch may be
    anywhere in the gap: blend linearly from the gap's middle (S = 1) to the closed form at
    ``S = 1 -+ noise_p``, so the estimate is continuous in S."""
    gap_s = gap_end - gap_start
    if gap_s <= 1e-6 or abs(s - 1.0) > noise_p or noise_p <= 0:
        return exact(s)
    mid = gap_start + gap_s / 2
    edge_s = 1.0 + np.copysign(noise_p, s - 1.0)
    w = abs(s - 1.0) / noise_p
    return (1 - w) * mid + w * exact(float(edge_s))


def subframe_off_time(
    t_prev_s: float, t_k_s: float, p_prev: float, p_k: float, exposure_s: float, noise_p: float
) -> float:
    """Switch-off time (s, video clock) from the last on-ish frame ``k-1`` and first off-ish ``k``.

    ``S = p_prev + p_k``; ``S < 1``: the LED went dark during frame ``k-1``'s exposure,
    ``t_off = t_{k-1} + E S``; ``S > 1``: during frame ``k``'s, ``t_off = t_k + E (S - 1)``.
    """
    s = float(np.clip(p_prev, 0.0, 1.0) + np.clip(p_k, 0.0, 1.0))

    def exact(s: float) -> float:
        if s <= 1.0:
            return t_prev_s + exposure_s * s
        return t_k_s + exposure_s * (s - 1.0)

    return _gap_blend(s, exact, t_prev_s + exposure_s, t_k_s, noise_p)


@dataclass(frozen=True, kw_only=True)
class LedEdge:
    """One LED switch seen in the video."""

    #: "on" or "off".
    kind: str
    #: Video-clock time of the switch (s).
    t_video_s: float
    #: First frame at least half lit (on) / at most half lit (off).
    frame: int
    #: Lit fractions of frames ``frame - 1`` and ``frame`` between the local levels.
    p_prev: float
    p_frame: float
    #: Local brightness levels (trace units) before and after the edge.
    level_before: float
    level_after: float


@dataclass(frozen=True, kw_only=True)
class LedEdges:
    """The result of :func:`find_led_edges`."""

    on: LedEdge
    #: None when the video ends with the LED still lit.
    off: LedEdge | None
    off_level: float
    on_level: float
    #: Noise of the trace (trace units, robust std of frame-to-frame steps / sqrt 2).
    noise: float
    warnings: tuple[str, ...] = field(default_factory=tuple)

    @property
    def spacing_s(self) -> float | None:
        return None if self.off is None else self.off.t_video_s - self.on.t_video_s


def two_levels(b: np.ndarray) -> tuple[float, float]:
    """Off/on levels of a bimodal trace by iterated mid-point thresholding (1-D 2-means)."""
    lo, hi = float(np.min(b)), float(np.max(b))
    thr = (lo + hi) / 2
    for _ in range(50):
        below, above = b[b <= thr], b[b > thr]
        if below.size == 0 or above.size == 0:
            break
        lo, hi = float(np.median(below)), float(np.median(above))
        new = (lo + hi) / 2
        if abs(new - thr) < 1e-9:
            break
        thr = new
    return lo, hi


def transitions(b: np.ndarray, lo: float, hi: float) -> tuple[list[int], list[int], bool]:
    """Hysteresis (25% / 75%) state changes: (rises, falls, initially_on). Indices = first frame
    of the new state."""
    c = hi - lo
    up, down = lo + 0.75 * c, lo + 0.25 * c
    state = bool(b[0] > lo + 0.5 * c)
    initial = state
    rises: list[int] = []
    falls: list[int] = []
    for i, v in enumerate(b):
        if not state and v > up:
            state = True
            rises.append(i)
        elif state and v < down:
            state = False
            falls.append(i)
    return rises, falls, initial


def half_crossing(p: np.ndarray, k: int, kind: str) -> int:
    """The first frame past half-way of a step in the normalised trace ``p`` (0 dark, 1 lit),
    searched from frame ``k`` (near the step): back while the frame before is already past
    half-way, then forward until this one is."""
    if kind == "on":
        while k - 1 > 0 and p[k - 1] >= 0.5:
            k -= 1
        while k + 1 < p.size and p[k] < 0.5:
            k += 1
    else:
        while k - 1 > 0 and p[k - 1] <= 0.5:
            k -= 1
        while k + 1 < p.size and p[k] > 0.5:
            k += 1
    return k



def check_trace(brightness: np.ndarray, t_video_s: np.ndarray,
                exposure_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The trace and its frame times as float64 (F,) arrays; refuses arrays of other shapes,
    fewer than 8 frames and an exposure that is not positive."""
    b = np.asarray(brightness, dtype=np.float64)
    t = np.asarray(t_video_s, dtype=np.float64)
    if b.ndim != 1 or b.shape != t.shape:
        raise UsageError(f"brightness and t_video_s must be (F,) arrays, got {b.shape}, {t.shape}")
    if b.size < 8:
        raise SyncError(f"video too short to find the LED: {b.size} frames")
    if not exposure_s > 0:
        raise UsageError(f"exposure must be > 0 s, got {exposure_s}")
    return b, t


def trace_levels(b: np.ndarray, *, min_contrast: float, min_snr: float,
                 where: str) -> tuple[float, float, float]:
    """(off level, on level, noise) of a trace; :class:`SyncError` when the two levels differ
    by less than ``min_contrast`` or ``min_snr`` times the noise (robust std of the
    frame-to-frame steps / sqrt 2)."""
    lo, hi = two_levels(b)
    d = np.diff(b)
    noise = float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2)) + 1e-6
    contrast = hi - lo
    if contrast < max(min_contrast, min_snr * noise):
        raise SyncError(
            f"no LED found in {where}: brightness varies by only {contrast:.1f} levels "
            f"(noise {noise:.2f}); {ROI_HINT}"
        )
    return lo, hi, noise


def find_led_edges(
    brightness: np.ndarray,
    t_video_s: np.ndarray,
    exposure_s: float,
    *,
    min_contrast: float = 8.0,
    min_snr: float = 8.0,
    where: str = "the LED region",
    level_frames: int = 4,
) -> LedEdges:
    """Time the LED's on and (optional) off edge in a per-frame brightness trace.

    ``brightness``: (F,) brightness of the LED region per frame (any linear units: its luma);
    ``t_video_s``: (F,) exposure start of each frame (s, video clock); ``exposure_s``: exposure
    time E (s), ``0 < E <= frame period``. Raises :class:`SyncError` when the trace has no clear
    step, starts lit, or steps up or down more than once.
    """
    b, t = check_trace(brightness, t_video_s, exposure_s)
    lo, hi, noise = trace_levels(b, min_contrast=min_contrast, min_snr=min_snr, where=where)
    contrast = hi - lo
    rises, falls, initially_on = transitions(b, lo, hi)
    if initially_on:
        raise SyncError(
            f"{where} is already lit in the first frame: start the camera before the recording "
            f"(or {ROI_HINT})"
        )
    if len(rises) != 1 or len(falls) > 1:
        rt = ", ".join(f"{t[i]:.2f}" for i in rises[:6])
        ft = ", ".join(f"{t[i]:.2f}" for i in falls[:6])
        raise SyncError(
            f"several candidate LED edges in {where}: rises at [{rt}] s and falls at [{ft}] s, "
            f"expected one on and at most one off edge; check the video or {ROI_HINT}"
        )
    warnings: list[str] = []
    period_s = float(np.median(np.diff(t))) if t.size > 1 else exposure_s
    if exposure_s > period_s * 1.001:
        raise UsageError(
            f"exposure {exposure_s * 1e3:.2f} ms is longer than the frame period "
            f"{period_s * 1e3:.2f} ms"
        )

    def edge(kind: str, k_state: int, k_next: int | None) -> LedEdge:
        # Local levels just outside the transition, within the runs on either side.
        before_lo = max(0, k_state - 2 - level_frames)
        seg_before = b[before_lo : max(before_lo + 1, k_state - 2)]
        after_hi = min(b.size if k_next is None else k_next - 1, k_state + 2 + level_frames)
        seg_after = b[k_state + 1 : max(k_state + 2, after_hi)]
        if seg_before.size == 0 or seg_after.size == 0:
            raise SyncError(f"LED {kind} edge at frame {k_state} is too close to the video's end")
        lev_before, lev_after = float(np.median(seg_before)), float(np.median(seg_after))
        if kind == "on":
            off_lev, on_lev = lev_before, lev_after
        else:
            on_lev, off_lev = lev_before, lev_after
        span = on_lev - off_lev
        if span < 0.5 * contrast:
            raise SyncError(f"LED {kind} edge at frame {k_state} is not a clean step")
        p = (b - off_lev) / span
        # k = first frame past half-way, searched back from the hysteresis crossing.
        k = half_crossing(p, k_state, kind)
        if k < 1:
            raise SyncError(f"LED {kind} edge is at the first frame; cannot time it")
        noise_p = max(3.0 * noise / span, 0.08)
        fn = subframe_on_time if kind == "on" else subframe_off_time
        t_edge = fn(float(t[k - 1]), float(t[k]), float(p[k - 1]), float(p[k]), exposure_s, noise_p)
        return LedEdge(
            kind=kind,
            t_video_s=t_edge,
            frame=k,
            p_prev=float(p[k - 1]),
            p_frame=float(p[k]),
            level_before=lev_before,
            level_after=lev_after,
        )

    on = edge("on", rises[0], falls[0] if falls else None)
    off = edge("off", falls[0], None) if falls else None
    if off is None:
        warnings.append("the video ends with the LED still lit: no off edge")
    return LedEdges(
        on=on, off=off, off_level=lo, on_level=hi, noise=noise, warnings=tuple(warnings)
    )
