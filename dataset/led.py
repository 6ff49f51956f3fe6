"""Find the sync LED in a video and time its on and off edges to a fraction of a frame.

Two layers:

- Pure functions on a per-frame brightness trace: :func:`find_led_edges` checks that the trace
  steps up exactly once (and down at most once) and times each edge from the partially
  exposed frame, :func:`subframe_on_time` / :func:`subframe_off_time` do the sub-frame maths.
- :func:`scan_video` reads the video once, sequentially, trusting ``CAP_PROP_POS_MSEC`` for
  each frame's time. Without an ROI it looks for the LED on a coarse grid of block means of
  the green channel (:class:`LedFinder`); once one small region has stepped up sharply and
  stayed up, only that region is read from every later frame.

Sub-frame timing. Frame ``j`` integrates light over its exposure window
``[t_j, t_j + E]`` (``t_j`` = the frame's presentation time = exposure start, ``E`` = exposure
time, ``E <= T`` the frame period). With the trace normalised between the local off and on
levels, a frame's value ``p_j`` is the lit fraction of its exposure. For an on edge at
``t_on``: ``p_j = clip(t_j + E - t_on, 0, E) / E``; for an off edge at ``t_off``:
``p_j = clip(t_off - t_j, 0, E) / E``. With ``k`` the first frame past half-way, only frames
``k - 1`` and ``k`` can be partial, and ``S = p_{k-1} + p_k`` gives the switch time in closed
form (see the two functions). When ``E < T`` and ``S`` is within noise of 1, the switch fell
in the unexposed gap between frames and the middle of the gap is returned.
Brightness is taken as linear in the pixel values (mean over the region).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dataset.errors import FormatError, SyncError, UsageError
from dataset.video import VIDEO_HINT, check_complete

#: BT.601 luma weights in B, G, R order. The trace is the region's luma: H.264 stores luma at
#: full resolution and quantises it more finely than chroma, so partially lit frames keep their
#: level better than in the green channel alone (smaller edge errors; docs/results.md). The
#: search uses the green channel to tell the LED from other things that brighten.
LUMA_BGR = np.array([0.114, 0.587, 0.299])

#: Hint for the no-LED-found errors so users know what to pass.
ROI_HINT = "pass --led-roi x,y,w,h (pixels) around the LED"

#: Dark-mark search (:meth:`LedFinder._dips`): frames between the dip and its lit windows, and
#: the windows' length.
DIP_MARGIN = 9
DIP_WINDOW = 10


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


def _two_levels(b: np.ndarray) -> tuple[float, float]:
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


def _transitions(b: np.ndarray, lo: float, hi: float) -> tuple[list[int], list[int], bool]:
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


def _half_crossing(p: np.ndarray, k: int, kind: str) -> int:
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
    b = np.asarray(brightness, dtype=np.float64)
    t = np.asarray(t_video_s, dtype=np.float64)
    if b.ndim != 1 or b.shape != t.shape:
        raise UsageError(f"brightness and t_video_s must be (F,) arrays, got {b.shape}, {t.shape}")
    if b.size < 8:
        raise SyncError(f"video too short to find the LED: {b.size} frames")
    if not exposure_s > 0:
        raise UsageError(f"exposure must be > 0 s, got {exposure_s}")
    lo, hi = _two_levels(b)
    d = np.diff(b)
    noise = float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2)) + 1e-6
    contrast = hi - lo
    if contrast < max(min_contrast, min_snr * noise):
        raise SyncError(
            f"no LED found in {where}: brightness varies by only {contrast:.1f} levels "
            f"(noise {noise:.2f}); {ROI_HINT}"
        )
    rises, falls, initially_on = _transitions(b, lo, hi)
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
        k = _half_crossing(p, k_state, kind)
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


# ---------------------------------------------------------------------------------------------
# Finding the LED region (streaming, on block means)


@dataclass(frozen=True, kw_only=True)
class FinderConfig:
    """How :class:`LedFinder` looks for the LED."""

    #: Block size (px) of the search grid; None: max(4, width // 160).
    block_px: int | None = None
    #: Frames averaged before / after a candidate step (the LED must stay lit that long).
    pre_frames: int = 20
    post_frames: int = 60
    #: A step must raise the green channel by this many levels ...
    min_step: float = 12.0
    #: ... by this many times the larger within-window std (+ 0.5 level floor) ...
    min_score: float = 8.0
    #: ... and (at its strongest block) more than red and blue by this fraction of the step.
    min_greenness: float = 0.2
    #: The lit region may cover at most this fraction of the frame.
    max_area_fraction: float = 0.02
    #: Give up when no LED has lit within this many seconds of video (bounds memory: the
    #: search keeps one small grid per frame, ~43 kB at 1080p).
    max_search_s: float = 90.0

    def __post_init__(self) -> None:
        if self.block_px is not None and self.block_px < 1:
            raise UsageError(f"block_px must be >= 1, got {self.block_px}")
        if self.pre_frames < 2 or self.post_frames < 2:
            raise UsageError("pre_frames and post_frames must be >= 2")
        if not self.max_search_s > 0:
            raise UsageError(f"max_search_s must be > 0, got {self.max_search_s}")


class LedFinder:
    """Streaming LED search: feed BGR frames, get an :class:`Roi` once found.

    Each frame is reduced to a grid of block means (uint8 B, G, R; ``cv2.resize`` INTER_AREA),
    kept until the LED is found so that the trace of the frames already seen can be recovered
    (the ROI is block-aligned: the mean of its block means is the mean of its pixels, up to
    the rounding of each block mean to an integer level).

    A candidate at frame k and block b: the mean green level over ``post_frames`` after k
    exceeds the mean over ``pre_frames`` before k by ``min_step`` and by ``min_score`` times
    the larger std within either window (an LED is steady; moving hands and texture are not),
    the step is green (``dG - max(dR, dB) >= min_greenness * dG``: skin and white light are
    not), and the blocks that step with it (>= half its step, connected) are a small region.
    """

    def __init__(self, width: int, height: int, config: FinderConfig | None = None) -> None:
        self.config = config or FinderConfig()
        self.block = self.config.block_px or max(4, width // 160)
        self.gw, self.gh = width // self.block, height // self.block
        if self.gw < 1 or self.gh < 1:
            raise UsageError(f"frame {width}x{height} is smaller than one search block")
        self.width, self.height = width, height
        self._grids: list[np.ndarray] = []
        self._checked_to = 0
        self.roi: Roi | None = None
        self.roi_blocks: tuple[int, int, int, int] | None = None
        self.glow_blocks: tuple[int, int, int, int] | None = None
        self.prov_mask: np.ndarray | None = None
        self.step_frame: int | None = None
        self.best_step = 0.0
        self.best_where = (0, 0)
        self.best_frame = -1

    def feed(self, frame_bgr: np.ndarray) -> Roi | None:
        """Add one (H, W, 3) uint8 BGR frame; returns the ROI once it has been found."""
        import cv2

        crop = frame_bgr[: self.gh * self.block, : self.gw * self.block]
        grid = cv2.resize(crop, (self.gw, self.gh), interpolation=cv2.INTER_AREA)
        return self.feed_grid(grid)

    def feed_grid(self, grid: np.ndarray) -> Roi | None:
        """Add one frame's (gh, gw, 3) block-mean grid (B, G, R)."""
        self._grids.append(np.asarray(grid))
        n = len(self._grids)
        cfg = self.config
        if self.roi is None and n >= cfg.pre_frames + cfg.post_frames + 3 and n % 24 == 0:
            self._check()
        return self.roi

    def finish(self) -> Roi | None:
        """Check the last frames too (call at the end of the video)."""
        if self.roi is None and len(self._grids) >= self.config.pre_frames + 8:
            self._check(final=True)
        return self.roi

    def _check(self, final: bool = False) -> None:
        cfg = self.config
        n = len(self._grids)
        P = cfg.pre_frames
        C = cfg.post_frames if not final else max(4, min(cfg.post_frames, n - P - 3))
        k_lo = max(self._checked_to, P + 1)
        k_hi = n - C - 1  # exclusive
        if k_hi <= k_lo:
            return
        first = k_lo - 1 - P
        slab = np.stack(self._grids[first : k_hi + 1 + C]).astype(np.float32)  # (T, gh, gw, 3)
        zeros = np.zeros((1, *slab.shape[1:]), np.float32)
        cs = np.concatenate([zeros, np.cumsum(slab, 0)])
        g = slab[..., 1]
        cs2 = np.concatenate([zeros[..., 1], np.cumsum(g * g, 0)])
        ks = np.arange(k_lo, k_hi) - first
        pre_m = (cs[ks - 1] - cs[ks - 1 - P]) / P  # (K, gh, gw, 3)
        post_m = (cs[ks + 1 + C] - cs[ks + 1]) / C
        pre_var = (cs2[ks - 1] - cs2[ks - 1 - P]) / P - pre_m[..., 1] ** 2
        post_var = (cs2[ks + 1 + C] - cs2[ks + 1]) / C - post_m[..., 1] ** 2
        sd = np.sqrt(np.maximum(np.maximum(pre_var, post_var), 0.0))
        d = post_m - pre_m
        step = d[..., 1]
        flat = (step >= cfg.min_step) & (step >= cfg.min_score * (sd + 0.5))
        green = step - np.maximum(d[..., 0], d[..., 2]) >= cfg.min_greenness * step
        seed_ok = flat & green
        masked = np.where(green, step, 0.0)
        i_best = np.unravel_index(int(np.argmax(masked)), masked.shape)
        if masked[i_best] > self.best_step:
            self.best_step = float(masked[i_best])
            self.best_where = (int(i_best[2]) * self.block, int(i_best[1]) * self.block)
            self.best_frame = int(ks[i_best[0]] + first)
        self._checked_to = k_hi
        if not seed_ok.any():
            # No step up: a coded-sync LED that was lit before the video began shows its
            # dark marks instead (a single darker frame between two steady, equal levels).
            seed_ok, flat, step, ks = self._dips(slab, cs, cs2, ks)
            if not seed_ok.any():
                return
        self._region(seed_ok, flat, step, ks, first)

    def _dips(self, slab: np.ndarray, cs: np.ndarray, cs2: np.ndarray, ks: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Dark-mark candidates at the frames ``ks`` of ``slab``: (seed_ok, flat, step, ks)
        for the frames with both windows inside the slab.

        Frames k and k + 1 are both darker than the means of ``DIP_WINDOW`` frames that end
        ``DIP_MARGIN`` frames before k and start ``DIP_MARGIN`` frames after it (a mark lasts
        at most 130 ms: 8 frames at 60 fps), by ``min_step`` and ``min_score`` times their
        larger standard deviation, both windows agree within a quarter of the step, and the
        dip is green."""
        cfg = self.config
        m, w = DIP_MARGIN, DIP_WINDOW
        ks = ks[(ks - m - w >= 0) & (ks + m + 1 + w < cs.shape[0])]
        shape = (len(ks), *slab.shape[1:3])
        if ks.size == 0:
            return np.zeros(shape, bool), np.zeros(shape, bool), np.zeros(shape), ks
        pre = (cs[ks - m] - cs[ks - m - w]) / w
        post = (cs[ks + m + 1 + w] - cs[ks + m + 1]) / w
        pre_var = (cs2[ks - m] - cs2[ks - m - w]) / w - pre[..., 1] ** 2
        post_var = (cs2[ks + m + 1 + w] - cs2[ks + m + 1]) / w - post[..., 1] ** 2
        sd = np.sqrt(np.maximum(np.maximum(pre_var, post_var), 0.0))
        d = np.minimum(pre, post) - np.maximum(slab[ks], slab[ks + 1])  # two dark frames
        step = d[..., 1]
        level_ok = np.abs(pre[..., 1] - post[..., 1]) <= 0.25 * step
        flat = (step >= cfg.min_step) & (step >= cfg.min_score * (sd + 0.5)) & level_ok
        green = step - np.maximum(d[..., 0], d[..., 2]) >= cfg.min_greenness * step
        return flat & green, flat, step, ks

    def _region(self, seed_ok: np.ndarray, flat: np.ndarray, step: np.ndarray, ks: np.ndarray,
                first: int) -> None:
        """The LED region from the first candidate frame whose blocks form a small region."""
        import cv2

        cfg = self.config
        for kk in np.flatnonzero(seed_ok.any(axis=(1, 2))):
            st = np.where(seed_ok[kk], step[kk], 0.0)
            by, bx = np.unravel_index(int(np.argmax(st)), st.shape)
            mask = (flat[kk] & (step[kk] >= 0.5 * st[by, bx])).astype(np.uint8)
            _, labels = cv2.connectedComponents(mask, connectivity=8)
            region = labels == labels[by, bx]
            if region.sum() > cfg.max_area_fraction * region.size + 1:
                continue  # a lighting change, not an LED
            ys, xs = np.nonzero(region)
            y0, y1, x0, x1 = int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1
            self.roi_blocks = (y0, y1, x0, x1)
            # The whole glow, for the box read from now on: connected blocks that stepped by a
            # quarter of the seed's step, steady or not (a saturated or shaken core is neither
            # a good seed nor flat, but it is part of the LED).
            wide = (step[kk] >= max(0.5 * cfg.min_step, 0.25 * st[by, bx])).astype(np.uint8)
            _, lab2 = cv2.connectedComponents(wide, connectivity=8)
            reg2 = (lab2 == lab2[by, bx]) | region
            if reg2.sum() > cfg.max_area_fraction * reg2.size + 1:
                reg2 = region
            ys, xs = np.nonzero(reg2)
            self.glow_blocks = (int(ys.min()), int(ys.max()) + 1, int(xs.min()),
                                int(xs.max()) + 1)
            # Provisional trace (to find the edges before choosing blocks): the glow's
            # strongest blocks.
            self.prov_mask = reg2 & (step[kk] >= 0.5 * float(step[kk][reg2].max()))
            b = self.block
            self.roi = Roi(x=x0 * b, y=y0 * b, w=(x1 - x0) * b, h=(y1 - y0) * b)
            self.step_frame = int(ks[kk] + first)
            return

    def past_trace(self) -> np.ndarray:
        """(n,) mean luma of the ROI in every frame fed so far (after it was found)."""
        if self.roi_blocks is None:
            raise RuntimeError("no ROI yet")
        y0, y1, x0, x1 = self.roi_blocks
        g = np.stack(self._grids)[:, y0:y1, x0:x1].astype(np.float64)
        return (g @ LUMA_BGR).mean(axis=(1, 2))

    def release(self) -> None:
        """Drop the stored grids (after the trace was recovered)."""
        self._n_seen = len(self._grids)
        self._grids = []

    def where_text(self) -> str:
        x, y = self.best_where
        where = (f"at x={x},y={y} (frame {self.best_frame})" if self.best_frame >= 0 else "")
        return (
            f"searched the whole {self.width}x{self.height} frame in {self.block}px blocks over "
            f"{len(self._grids)} frames for a steady green step; the strongest was "
            f"{self.best_step:.1f} levels {where}".rstrip()
        )


# ---------------------------------------------------------------------------------------------
# Reading the video


@dataclass(frozen=True, kw_only=True)
class VideoScan:
    """What one sequential pass over the video gives."""

    #: (F,) exposure start of each frame on the video clock (s), from CAP_PROP_POS_MSEC.
    t_video_s: np.ndarray
    #: (F,) mean luma of the LED region (see LUMA_BGR).
    brightness: np.ndarray
    roi: Roi
    #: True when the region was found automatically.
    auto_roi: bool
    fps: float
    width: int
    height: int
    n_frames: int
    #: Frame index where the search locked on (auto only).
    found_at_frame: int | None = None
    #: CPU seconds spent on decoding vs on LED work (for the benchmark).
    decode_s: float = 0.0
    led_s: float = 0.0
    #: CPU seconds of LED work while searching / after the region was found, and frame counts.
    led_search_s: float = 0.0
    led_roi_s: float = 0.0
    search_frames: int = 0
    #: Blocks of ``block_px`` averaged into the trace (the unsaturated LED blocks).
    blocks_used: int = 0
    block_px: int = 0
    warnings: tuple[str, ...] = ()


def roi_luma(frame_bgr: np.ndarray, roi: Roi) -> float:
    """Mean BT.601 luma of ``roi`` in a (H, W, 3) uint8 BGR frame."""
    crop = frame_bgr[roi.y : roi.y + roi.h, roi.x : roi.x + roi.w]
    return float(crop.reshape(-1, 3).mean(axis=0) @ LUMA_BGR)


def open_video(path: str | Path):  # -> cv2.VideoCapture
    """Open a video with OpenCV or raise a one-line error (see :mod:`dataset.video`)."""
    from dataset.video import open_video as _open

    return _open(path)


@dataclass(frozen=True, kw_only=True)
class _Box:
    """The region read from every frame once the LED is known: a pixel rectangle cut into
    ``block`` px blocks (aligned with the search grid in auto mode)."""

    x: int
    y: int
    bw: int  # blocks across
    bh: int  # blocks down
    block: int

    def grid(self, frame_bgr: np.ndarray) -> np.ndarray:
        """(bh, bw, 3) float32 block means of the box in one frame."""
        import cv2

        b = self.block
        crop = frame_bgr[self.y : self.y + self.bh * b, self.x : self.x + self.bw * b]
        return cv2.resize(crop.astype(np.float32), (self.bw, self.bh),
                          interpolation=cv2.INTER_AREA)

    def roi_of(self, mask: np.ndarray) -> Roi:
        ys, xs = np.nonzero(mask)
        b = self.block
        return Roi(x=self.x + int(xs.min()) * b, y=self.y + int(ys.min()) * b,
                   w=(int(xs.max()) - int(xs.min()) + 1) * b,
                   h=(int(ys.max()) - int(ys.min()) + 1) * b)


#: A block whose lit level reaches this in any channel is treated as saturated (clipped pixels
#: make a partially lit frame look brighter than its lit fraction).
SATURATION_LEVEL = 245.0


def select_blocks(grids: np.ndarray, mask0: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Choose the LED blocks whose brightness is linear in the lit fraction.

    ``grids``: (F, bh, bw, 3) block means; ``mask0``: (bh, bw) provisional LED blocks. The
    edges come from the provisional trace; each block's step is measured locally at each edge
    (medians of 12 frames on either side, so a hand that covers a block for a while does not
    count), and blocks are kept when the step is >= 8 levels at every edge, the lit level
    near the edges stays below :data:`SATURATION_LEVEL` in every channel, and the step is at
    least a fifth of the strongest such step. Returns (mask, warnings); falls back to
    ``mask0`` when the provisional trace has no clear single step or nothing qualifies.
    """
    y = grids @ LUMA_BGR  # (F, bh, bw)
    n = y.shape[0]
    prov = y[:, mask0].mean(axis=1)
    lo, hi = _two_levels(prov)
    if hi - lo < 4:
        return mask0, []
    rises, falls, initially_on = _transitions(prov, lo, hi)
    if initially_on or len(rises) != 1 or len(falls) > 1:
        return _select_blocks_coded(grids, y, mask0, prov, lo, hi)
    w = 12

    def med(i0: int, i1: int) -> np.ndarray | None:
        i0, i1 = max(0, i0), min(n, i1)
        return None if i1 - i0 < 3 else np.median(grids[i0:i1], axis=0)  # (bh, bw, 3)

    pairs = [(med(rises[0] - 2 - w, rises[0] - 2), med(rises[0] + 2, rises[0] + 2 + w))]
    if falls:
        pairs.append((med(falls[0] + 2, falls[0] + 2 + w), med(falls[0] - 2 - w, falls[0] - 2)))
    pairs = [(d, lit) for d, lit in pairs if d is not None and lit is not None]
    if not pairs:
        return mask0, []
    steps = np.stack([(lit - d) @ LUMA_BGR for d, lit in pairs])  # (edges, bh, bw)
    lit_max = np.stack([lit.max(axis=-1) for _, lit in pairs]).max(axis=0)
    step = steps.min(axis=0)
    good = (lit_max < SATURATION_LEVEL) & (step >= 8.0)
    if not good.any():
        return mask0, ["the LED saturates the camera in every block of its region: sub-frame "
                       "timing may be biased (lower the LED brightness or the exposure)"]
    mask = good & (step >= 0.2 * step[good].max())
    # The chosen blocks must show the same single on (and off) edge as the provisional trace.
    tr = y[:, mask].mean(axis=1)
    lo2, hi2 = _two_levels(tr)
    r2, f2, on2 = _transitions(tr, lo2, hi2) if hi2 - lo2 >= 4 else ([], [], True)
    if on2 or len(r2) != 1 or len(f2) != len(falls) or abs(r2[0] - rises[0]) > 1:
        return mask0, []
    return mask, []


def _select_blocks_coded(grids: np.ndarray, y: np.ndarray, mask0: np.ndarray, prov: np.ndarray,
                         lo: float, hi: float) -> tuple[np.ndarray, list[str]]:
    """:func:`select_blocks` for a trace with many switches (the coded sync's marks).

    Each block's lit and dark levels are its medians over the frames that are clearly lit
    (two frames or more from any switch) and clearly dark (inside a dark run, away from its
    ends); the same rules as for one edge then keep the unsaturated blocks that step."""
    n = prov.size
    state = prov > (lo + hi) / 2
    change = np.flatnonzero(state[1:] != state[:-1]) + 1
    near = np.zeros(n, bool)
    for c in change:
        near[max(0, c - 2) : c + 2] = True
    lit_f = state & ~near
    dark_f = ~state & ~near
    if lit_f.sum() < 3 or dark_f.sum() < 3:
        return mask0, []
    lit = np.median(grids[lit_f], axis=0)  # (bh, bw, 3)
    dark = np.median(grids[dark_f], axis=0)
    step = (lit - dark) @ LUMA_BGR
    good = (lit.max(axis=-1) < SATURATION_LEVEL) & (step >= 8.0)
    if not good.any():
        return mask0, ["the LED saturates the camera in every block of its region: sub-frame "
                       "timing may be biased (lower the LED brightness or the exposure)"]
    mask = good & (step >= 0.2 * step[good].max())
    # the chosen blocks must switch with the provisional trace
    tr = y[:, mask].mean(axis=1)
    lo2, hi2 = _two_levels(tr)
    if hi2 - lo2 < 4:
        return mask0, []
    state2 = tr > (lo2 + hi2) / 2
    if np.mean(state2 != state) > 0.01:
        return mask0, []
    return mask, []


def scan_video(
    path: str | Path,
    *,
    roi: Roi | None = None,
    finder: FinderConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> VideoScan:
    """Read the whole video once: frame times and the LED region's brightness (luma).

    Without ``roi`` the LED is searched for (:class:`LedFinder`); raises :class:`SyncError`
    saying where it looked when nothing steps up like an LED. Once the region is known, only a
    box around it is read from each frame, as block means; at the end the blocks that stay
    below saturation when lit are averaged into the trace (:func:`select_blocks`).
    """
    import time

    import cv2

    cap = open_video(path)
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        box: _Box | None = None
        mask0: np.ndarray | None = None
        if roi is not None:
            roi.check_inside(width, height)
            b = max(1, min(4, roi.w // 2, roi.h // 2))
            box = _Box(x=roi.x, y=roi.y, bw=roi.w // b, bh=roi.h // b, block=b)
            mask0 = np.ones((box.bh, box.bw), bool)
        lf = None if roi is not None else LedFinder(width, height, finder)
        times: list[float] = []
        grids: list[np.ndarray] = []
        decode_s = led_s = search_s = 0.0
        search_frames = 0
        n = 0
        while True:
            c0 = time.process_time()
            ok, frame = cap.read()
            c1 = time.process_time()
            decode_s += c1 - c0
            if not ok:
                break
            times.append(cap.get(cv2.CAP_PROP_POS_MSEC) * 1e-3)
            searching = box is None
            if box is not None:
                grids.append(box.grid(frame))
            else:
                assert lf is not None
                lf.feed(frame)
                if lf.roi is not None:
                    box, mask0, grids = _box_from_finder(lf)
                elif times[-1] - times[0] > lf.config.max_search_s:
                    raise SyncError(
                        f"no LED found in the first {lf.config.max_search_s:g} s of "
                        f"{str(path)!r}: {lf.where_text()}; {ROI_HINT}"
                    )
            dt = time.process_time() - c1
            led_s += dt
            if searching:
                search_s += dt
                search_frames += 1
            n += 1
            if progress is not None and n % 30 == 0:
                progress(n, total)
        if progress is not None:
            progress(n, total)
    finally:
        cap.release()
    if n == 0:
        raise FormatError(f"video {str(path)!r} has no decodable frames; {VIDEO_HINT}")
    check_complete(path, n, total)
    found_at = None
    if lf is not None:
        if box is None and lf.finish() is not None:
            box, mask0, grids = _box_from_finder(lf)
        if box is None:
            raise SyncError(f"no LED found in {str(path)!r}: {lf.where_text()}; {ROI_HINT}")
        found_at = lf.step_frame
    t = np.asarray(times)
    if np.any(np.diff(t) <= 0):
        raise FormatError(f"video {str(path)!r} has non-increasing frame times")
    assert box is not None and mask0 is not None
    g = np.stack(grids).astype(np.float32)
    mask, warnings = select_blocks(g, mask0)
    trace = (g[:, mask] @ LUMA_BGR).mean(axis=1)
    return VideoScan(
        t_video_s=t,
        brightness=trace.astype(np.float64),
        roi=roi if roi is not None else box.roi_of(mask),
        auto_roi=lf is not None,
        fps=fps,
        width=width,
        height=height,
        n_frames=n,
        found_at_frame=found_at,
        decode_s=decode_s,
        led_s=led_s,
        led_search_s=search_s,
        led_roi_s=led_s - search_s,
        search_frames=search_frames,
        blocks_used=int(mask.sum()),
        block_px=box.block,
        warnings=tuple(warnings),
    )


def _box_from_finder(lf: LedFinder) -> tuple[_Box, np.ndarray, list[np.ndarray]]:
    """The box (found region and glow + 2 blocks margin) and its past block grids; frees the
    finder."""
    assert lf.roi_blocks is not None
    y0, y1, x0, x1 = lf.roi_blocks
    gy0, gy1, gx0, gx1 = lf.glow_blocks or lf.roi_blocks
    m = 2
    by0, by1 = max(0, min(y0, gy0) - m), min(lf.gh, max(y1, gy1) + m)
    bx0, bx1 = max(0, min(x0, gx0) - m), min(lf.gw, max(x1, gx1) + m)
    b = lf.block
    box = _Box(x=bx0 * b, y=by0 * b, bw=bx1 - bx0, bh=by1 - by0, block=b)
    if lf.prov_mask is not None:
        mask0 = lf.prov_mask[by0:by1, bx0:bx1].copy()
    else:
        mask0 = np.zeros((box.bh, box.bw), bool)
        mask0[y0 - by0 : y1 - by0, x0 - bx0 : x1 - bx0] = True
    past = [gr[by0:by1, bx0:bx1].astype(np.float32) for gr in lf._grids]
    lf.release()
    return box, mask0, past


# ---------------------------------------------------------------------------------------------
# Coded sync: every switch of the LED (dark marks, the window's start and end)

#: A dark run of the trace at most this long (s) is a mark; longer ones lie outside the LED's
#: window (the longest mark is 130 ms; a frame or two of slack on each side).
MAX_MARK_S = 0.25
#: Floor of an edge's timing uncertainty (s) when it falls inside an exposure: the codec's
#: error on the partly lit frames (a few % of the step) at a 1/120 s exposure.
EDGE_SIGMA_FLOOR_S = 0.25e-3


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
    b = np.asarray(brightness, dtype=np.float64)
    t = np.asarray(t_video_s, dtype=np.float64)
    if b.ndim != 1 or b.shape != t.shape:
        raise UsageError(f"brightness and t_video_s must be (F,) arrays, got {b.shape}, {t.shape}")
    if b.size < 8:
        raise SyncError(f"video too short to find the LED: {b.size} frames")
    if not exposure_s > 0:
        raise UsageError(f"exposure must be > 0 s, got {exposure_s}")
    period_s = float(np.median(np.diff(t)))
    if exposure_s > period_s * 1.001:
        raise UsageError(
            f"exposure {exposure_s * 1e3:.2f} ms is longer than the frame period "
            f"{period_s * 1e3:.2f} ms"
        )
    lo, hi = _two_levels(b)
    d = np.diff(b)
    noise = float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2)) + 1e-6
    contrast = hi - lo
    if contrast < max(min_contrast, min_snr * noise):
        raise SyncError(
            f"no LED found in {where}: brightness varies by only {contrast:.1f} levels "
            f"(noise {noise:.2f}); {ROI_HINT}"
        )
    # hysteresis state per frame
    up, down = lo + 0.75 * contrast, lo + 0.25 * contrast
    state = np.empty(b.size, bool)
    cur = bool(b[0] > (lo + hi) / 2)
    for i, v in enumerate(b):
        if not cur and v > up:
            cur = True
        elif cur and v < down:
            cur = False
        state[i] = cur
    runs = _runs(state)
    # fully dark frames: dark runs without their first and last frame
    dark_inner = np.zeros(b.size, bool)
    for a, z, lit in runs:
        if not lit and z - a >= 3:
            dark_inner[a + 1 : z - 1] = True
    global_dark = float(np.median(b[dark_inner])) if dark_inner.any() else lo
    gap_s = max(period_s - exposure_s, 0.0)

    def lit_level(a: int, z: int, near_end: bool) -> float | None:
        """Median of up to ``level_frames`` lit frames of run [a, z) beside the edge."""
        n_lev = level_frames
        i0, i1 = (max(a, z - 1 - n_lev), z - 1) if near_end else (a + 1, a + 1 + n_lev)
        seg = b[i0:i1]
        return float(np.median(seg)) if seg.size else None

    def time_edge(kind: str, role: str, k0: int, lit_lev: float,
                  dark_lev: float) -> TimedEdge | None:
        span = lit_lev - dark_lev
        if span < 0.5 * contrast:
            return None
        p = (b - dark_lev) / span
        k = _half_crossing(p, k0, kind)
        if k < 1:
            return None
        noise_p = max(3.0 * noise / span, 0.08)
        s = float(np.clip(p[k - 1], 0, 1) + np.clip(p[k], 0, 1))
        fn = subframe_on_time if kind == "on" else subframe_off_time
        te = fn(float(t[k - 1]), float(t[k]), float(p[k - 1]), float(p[k]), exposure_s, noise_p)
        in_gap = gap_s > 1e-6 and abs(s - 1.0) <= noise_p
        if in_gap:
            sigma = max(gap_s / math.sqrt(12.0), EDGE_SIGMA_FLOOR_S)
            lo_s = float(t[k - 1]) + exposure_s * (1.0 - noise_p)
            hi_s = float(t[k]) + exposure_s * noise_p
        else:
            sigma = max(exposure_s * math.sqrt(2.0) * noise / span, EDGE_SIGMA_FLOOR_S)
            lo_s, hi_s = float(te) - 3 * sigma, float(te) + 3 * sigma
        return TimedEdge(kind=kind, role=role, t_video_s=float(te), frame=int(k),
                         p_prev=float(p[k - 1]), p_frame=float(p[k]), in_gap=bool(in_gap),
                         sigma_s=float(sigma), lo_s=lo_s, hi_s=hi_s)

    edges: list[TimedEdge] = []
    marks: list[tuple[float, float]] = []
    mark_edges: list[tuple[int, int]] = []
    warnings: list[str] = []
    skipped = 0
    for j, (a, z, lit) in enumerate(runs):
        if lit:
            continue
        dur_s = t[z - 1] - t[a] + period_s if z > a else 0.0
        before = runs[j - 1] if j > 0 else None
        after = runs[j + 1] if j + 1 < len(runs) else None
        inner = b[a + 1 : z - 1]
        if before is not None and after is not None and dur_s <= MAX_MARK_S:
            dark_lev = float(np.median(inner)) if inner.size else global_dark
            l_before = lit_level(before[0], before[1], True)
            l_after = lit_level(after[0], after[1], False)
            if l_before is None or l_after is None:
                skipped += 1
                continue
            e_off = time_edge("off", "mark", a, l_before, dark_lev)
            e_on = time_edge("on", "mark", z, l_after, dark_lev)
            if e_off is None or e_on is None or not e_on.t_video_s > e_off.t_video_s:
                skipped += 1
                continue
            mark_edges.append((len(edges), len(edges) + 1))
            edges += [e_off, e_on]
            marks.append((e_off.t_video_s, e_on.t_video_s))
            continue
        if dur_s <= MAX_MARK_S:
            continue  # a short dark run at the video's start or end: cannot tell what it is
        dark_lev = float(np.median(inner)) if inner.size else global_dark
        if before is not None:  # the LED window ends here
            lev = lit_level(before[0], before[1], True)
            e = None if lev is None else time_edge("off", "end", a, lev, dark_lev)
            if e is not None:
                edges.append(e)
        if after is not None:  # the LED window starts here
            lev = lit_level(after[0], after[1], False)
            e = None if lev is None else time_edge("on", "start", z, lev, dark_lev)
            if e is not None:
                edges.append(e)
    if skipped:
        warnings.append(f"{skipped} dark mark(s) could not be timed (unclear levels)")
    # runs are in time order, and so are the edges (mark_edges index them)
    return CodedMarks(edges=tuple(edges), marks_video_s=np.array(marks, np.float64).reshape(-1, 2),
                      mark_edges=np.array(mark_edges, np.int64).reshape(-1, 2),
                      off_level=float(global_dark), on_level=float(hi), noise=noise,
                      warnings=tuple(warnings))
