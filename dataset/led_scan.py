"""Reading the video once: frame times and the LED region's brightness (see :mod:`dataset.led`).

:func:`scan_video` trusts ``CAP_PROP_POS_MSEC`` for each frame's time. Without an ROI it looks
for the LED with :class:`~dataset.led_finder.LedFinder`; once the region is known only a box
around it is read from every later frame, and :func:`select_blocks` keeps the blocks whose
brightness is linear in the lit fraction.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dataset.errors import FormatError, SyncError
from dataset.led_edges import LUMA_BGR, ROI_HINT, Roi, transitions, two_levels
from dataset.led_finder import FinderConfig, LedFinder
from dataset.video import VIDEO_HINT, check_complete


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


#: What :func:`select_blocks` warns when every block of the LED's region saturates.
SATURATED_WARNING = ("the LED saturates the camera in every block of its region: sub-frame "
                     "timing may be biased (lower the LED brightness or the exposure)")


def _linear_blocks(step: np.ndarray, lit_max: np.ndarray) -> np.ndarray | None:
    """The blocks that step by 8 levels or more, stay below :data:`SATURATION_LEVEL` when lit
    (``lit_max``: their brightest channel) and step by at least a fifth of the strongest such
    block; None when no block qualifies."""
    good = (lit_max < SATURATION_LEVEL) & (step >= 8.0)
    if not good.any():
        return None
    return good & (step >= 0.2 * step[good].max())


def select_blocks(grids: np.ndarray, mask0: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """The LED blocks whose brightness is linear in the lit fraction: the blocks with a
    weight in :func:`block_weights`; returns (mask, warnings)."""
    w, warnings = block_weights(grids, mask0)
    return w.sum(axis=-1) > 0, warnings


def block_weights(grids: np.ndarray, mask0: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Choose the LED blocks whose brightness is linear in the lit fraction, and weigh them.

    ``grids``: (F, bh, bw, 3) block means; ``mask0``: (bh, bw) provisional LED blocks. The
    edges come from the provisional trace; each block's step is measured locally at each edge
    (medians of 12 frames on either side, so a hand that covers a block for a while does not
    count), and blocks are kept when the step is >= 8 levels at every edge, the lit level
    near the edges stays below :data:`SATURATION_LEVEL` in every channel, and the step is at
    least a fifth of the strongest such step. Returns ((bh, bw, 3) weights of each block's
    B, G, R means, 0 for those not used; warnings): the trace is ``sum(weights * grid)``.
    For a trace with one step (the pulse) that is the chosen blocks' mean luma. For a trace
    with many switches (the coded sync, :func:`_select_blocks_coded`) every block and colour
    channel that steps and stays below saturation counts, weighted by its step, so the
    trace's lit fraction is their least-squares estimate (on the benchmark's sessions the
    codec's error on a partly lit frame is 6-52 % smaller than in the mean luma, docs/sync.md).
    Falls back to ``mask0``'s mean luma when the provisional trace has no clear single step or
    nothing qualifies.
    """
    y = grids @ LUMA_BGR  # (F, bh, bw)
    prov = y[:, mask0].mean(axis=1)
    lo, hi = two_levels(prov)
    if hi - lo < 4:
        return _equal(mask0), []
    rises, falls, initially_on = transitions(prov, lo, hi)
    if initially_on or len(rises) != 1 or len(falls) > 1:
        return _select_blocks_coded(grids, y, mask0, prov, lo, hi)
    mask, warnings = _select_blocks_pulse(grids, y, mask0, rises, falls)
    return _equal(mask), warnings


def _equal(mask: np.ndarray) -> np.ndarray:
    """(bh, bw, 3) weights of the mean luma of ``mask``'s blocks."""
    return mask[..., None] * LUMA_BGR / max(int(mask.sum()), 1)


def _select_blocks_pulse(grids: np.ndarray, y: np.ndarray, mask0: np.ndarray,
                         rises: list[int], falls: list[int]) -> tuple[np.ndarray, list[str]]:
    """:func:`block_weights`' blocks for a trace with one on (and at most one off) edge."""
    n = y.shape[0]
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
    mask = _linear_blocks(step, lit_max)
    if mask is None:
        return mask0, [SATURATED_WARNING]
    # The chosen blocks must show the same single on (and off) edge as the provisional trace.
    tr = y[:, mask].mean(axis=1)
    lo2, hi2 = two_levels(tr)
    r2, f2, on2 = transitions(tr, lo2, hi2) if hi2 - lo2 >= 4 else ([], [], True)
    if on2 or len(r2) != 1 or len(f2) != len(falls) or abs(r2[0] - rises[0]) > 1:
        return mask0, []
    return mask, []


def _select_blocks_coded(grids: np.ndarray, y: np.ndarray, mask0: np.ndarray, prov: np.ndarray,
                         lo: float, hi: float) -> tuple[np.ndarray, list[str]]:
    """:func:`block_weights` for a trace with many switches (the coded sync's marks).

    Each block's lit and dark levels are its medians over the frames that are clearly lit
    (two frames or more from any switch) and clearly dark (inside a dark run, away from its
    ends); the same rules as for one edge, applied to each block's B, G and R, keep the
    channels that step and stay below saturation, each weighted by its step (a block whose
    green clips on a bright background may keep its blue and red)."""
    n = prov.size
    state = prov > (lo + hi) / 2
    change = np.flatnonzero(state[1:] != state[:-1]) + 1
    near = np.zeros(n, bool)
    for c in change:
        near[max(0, c - 2) : c + 2] = True
    lit_f = state & ~near
    dark_f = ~state & ~near
    if lit_f.sum() < 3 or dark_f.sum() < 3:
        return _equal(mask0), []
    lit = np.median(grids[lit_f], axis=0)  # (bh, bw, 3)
    dark = np.median(grids[dark_f], axis=0)
    step = lit - dark
    linear = _linear_blocks(step, lit)  # per channel
    if linear is None:
        return _equal(mask0), [SATURATED_WARNING]
    w = np.where(linear, step, 0.0)
    w /= w.sum()
    # the chosen channels must switch with the provisional trace
    tr = np.tensordot(grids, w, axes=3)
    lo2, hi2 = two_levels(tr)
    if hi2 - lo2 < 2:
        return _equal(mask0), []
    state2 = tr > (lo2 + hi2) / 2
    if np.mean(state2 != state) > 0.01:
        return _equal(mask0), []
    return w, []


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
    import cv2

    cap = open_video(path)
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        box, mask0 = _given_box(roi, width, height)
        lf = None if roi is not None else LedFinder(width, height, finder)
        rd = _read_frames(cap, path, _Pass(box=box, mask0=mask0), lf, progress, total)
    finally:
        cap.release()
    n = len(rd.times)
    if n == 0:
        raise FormatError(f"video {str(path)!r} has no decodable frames; {VIDEO_HINT}")
    check_complete(path, n, total)
    found_at = None
    if lf is not None:
        if rd.box is None and lf.finish() is not None:
            rd.box, rd.mask0, rd.grids = _box_from_finder(lf)
        if rd.box is None:
            raise SyncError(f"no LED found in {str(path)!r}: {lf.where_text()}; {ROI_HINT}")
        found_at = lf.step_frame
    t = np.asarray(rd.times)
    if np.any(np.diff(t) <= 0):
        raise FormatError(f"video {str(path)!r} has non-increasing frame times")
    box, mask0 = rd.box, rd.mask0
    assert box is not None and mask0 is not None
    g = np.stack(rd.grids).astype(np.float32)
    weights, warnings = block_weights(g, mask0)
    mask = weights.sum(axis=-1) > 0
    trace = np.tensordot(g.astype(np.float64), weights, axes=3)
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
        decode_s=rd.decode_s,
        led_s=rd.led_s,
        led_search_s=rd.search_s,
        led_roi_s=rd.led_s - rd.search_s,
        search_frames=rd.search_frames,
        blocks_used=int(mask.sum()),
        block_px=box.block,
        warnings=tuple(warnings),
    )


def _given_box(roi: Roi | None, width: int, height: int) -> tuple[_Box | None, np.ndarray | None]:
    """The box read from every frame for a given ``roi`` (blocks of up to 4 px, all of them
    LED blocks), after checking it lies inside the frame; (None, None) without one."""
    if roi is None:
        return None, None
    roi.check_inside(width, height)
    b = max(1, min(4, roi.w // 2, roi.h // 2))
    box = _Box(x=roi.x, y=roi.y, bw=roi.w // b, bh=roi.h // b, block=b)
    return box, np.ones((box.bh, box.bw), bool)


@dataclass(kw_only=True)
class _Pass:
    """What the pass over the frames collects: each frame's time, the box's block grids once
    the box is known (and the LED blocks in it), and CPU seconds of decoding and LED work."""

    box: _Box | None
    mask0: np.ndarray | None
    times: list[float] = field(default_factory=list)
    grids: list[np.ndarray] = field(default_factory=list)
    decode_s: float = 0.0
    led_s: float = 0.0
    search_s: float = 0.0
    search_frames: int = 0


def _read_frames(cap, path: str | Path, rd: _Pass, lf: LedFinder | None,
                 progress: Callable[[int, int], None] | None, total: int) -> _Pass:
    """Read every frame of ``cap`` into ``rd`` (returned): the box's grids, or frames fed to
    the finder ``lf`` until it finds the LED; :class:`SyncError` when it has not found it
    within its ``max_search_s``."""
    import time

    import cv2

    n = 0
    while True:
        c0 = time.process_time()
        ok, frame = cap.read()
        c1 = time.process_time()
        rd.decode_s += c1 - c0
        if not ok:
            break
        rd.times.append(cap.get(cv2.CAP_PROP_POS_MSEC) * 1e-3)
        searching = rd.box is None
        if rd.box is not None:
            rd.grids.append(rd.box.grid(frame))
        else:
            assert lf is not None
            lf.feed(frame)
            if lf.roi is not None:
                rd.box, rd.mask0, rd.grids = _box_from_finder(lf)
            elif rd.times[-1] - rd.times[0] > lf.config.max_search_s:
                raise SyncError(
                    f"no LED found in the first {lf.config.max_search_s:g} s of "
                    f"{str(path)!r}: {lf.where_text()}; {ROI_HINT}"
                )
        dt = time.process_time() - c1
        rd.led_s += dt
        if searching:
            rd.search_s += dt
            rd.search_frames += 1
        n += 1
        if progress is not None and n % 30 == 0:
            progress(n, total)
    if progress is not None:
        progress(n, total)
    return rd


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

