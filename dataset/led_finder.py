"""Finding the sync LED's region in a video, streaming, on a coarse grid of block means.

:class:`LedFinder` is fed one frame at a time (see :mod:`dataset.led`); once one small region
has stepped up sharply and stayed up (or, for a coded-sync LED lit before the video began,
shown a dark mark) it gives that region as an :class:`~dataset.led_edges.Roi`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dataset.errors import UsageError
from dataset.led_edges import LUMA_BGR, Roi

#: Dark-mark search (:meth:`LedFinder._dips`): frames between the dip and its lit windows, and
#: the windows' length.
DIP_MARGIN = 9
DIP_WINDOW = 10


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

