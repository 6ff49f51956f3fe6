"""LED edge finding: sub-frame maths on synthetic traces, the search on synthetic frames."""

from __future__ import annotations

import numpy as np
import pytest

from dataset.errors import SyncError, UsageError
from dataset.led import (
    FinderConfig,
    LedFinder,
    Roi,
    find_led_edges,
    subframe_off_time,
    subframe_on_time,
)

T = 1001 / 60000


def lit_fraction(t0: np.ndarray, e: float, on: float, off: float | None) -> np.ndarray:
    t1 = t0 + e
    hi = t1 if off is None else np.minimum(t1, off)
    return np.clip((hi - np.maximum(t0, on)) / e, 0, 1)


def trace(n: int, e: float, on: float, off: float | None, rng, noise: float = 0.5,
          lo: float = 40.0, hi: float = 200.0) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) * T
    b = lo + (hi - lo) * lit_fraction(t, e, on, off) + rng.normal(0, noise, n)
    return b, t


@pytest.mark.parametrize("exposure", [T, 0.75 * T])
def test_subframe_edges_within_a_twentieth_of_a_frame(exposure: float) -> None:
    rng = np.random.default_rng(1)
    errs = []
    for _ in range(200):
        on = rng.uniform(1.0, 2.0)
        off = on + rng.uniform(3.0, 4.0)
        b, t = trace(400, exposure, on, off, rng)
        e = find_led_edges(b, t, exposure)
        assert e.off is not None
        errs += [e.on.t_video_s - on, e.off.t_video_s - off]
    errs = np.abs(errs)
    gap = T - exposure
    # Partial frames: noise-limited; switches inside the unexposed gap: at most half the gap.
    assert errs.max() <= gap / 2 + 0.05 * T + 1e-9
    if gap == 0:
        assert np.median(errs) < 0.005 * T


def test_subframe_closed_forms() -> None:
    e = T
    # On during frame k-1's exposure, 30% lit.
    assert subframe_on_time(0.0, T, 0.3, 1.0, e, 0.01) == pytest.approx(0.7 * T)
    # On during frame k's exposure, 60% lit (frame k-1 dark).
    assert subframe_on_time(0.0, T, 0.0, 0.6, e, 0.01) == pytest.approx(T + 0.4 * T)
    assert subframe_off_time(0.0, T, 0.25, 0.0, e, 0.01) == pytest.approx(0.25 * T)
    assert subframe_off_time(0.0, T, 1.0, 0.5, e, 0.01) == pytest.approx(1.5 * T)
    # Exposure half a frame and S == 1: middle of the gap.
    assert subframe_on_time(0.0, T, 0.0, 1.0, T / 2, 0.05) == pytest.approx(0.75 * T)


def test_no_off_edge_gives_warning() -> None:
    rng = np.random.default_rng(2)
    b, t = trace(300, T, 1.234, None, rng)
    e = find_led_edges(b, t, T)
    assert e.off is None and e.warnings
    assert abs(e.on.t_video_s - 1.234) < 0.05 * T


def test_flat_trace_is_no_led() -> None:
    rng = np.random.default_rng(3)
    b = 50 + rng.normal(0, 1, 300)
    with pytest.raises(SyncError, match="no LED found.*--led-roi"):
        find_led_edges(b, np.arange(300) * T, T)


def test_several_edges_refused() -> None:
    rng = np.random.default_rng(4)
    t = np.arange(600) * T
    b = 40 + 160 * (lit_fraction(t, T, 1.0, 3.0) + lit_fraction(t, T, 5.0, 8.0))
    b += rng.normal(0, 0.5, t.size)
    with pytest.raises(SyncError, match="several candidate LED edges"):
        find_led_edges(b, t, T)


def test_lit_at_start_refused() -> None:
    t = np.arange(300) * T
    b = 40 + 160 * lit_fraction(t, T, -1.0, 3.0)
    with pytest.raises(SyncError, match="already lit"):
        find_led_edges(b, t, T)


def test_roi_parse() -> None:
    assert Roi.parse("10, 20,30,40").as_tuple() == (10, 20, 30, 40)
    with pytest.raises(UsageError, match="--led-roi"):
        Roi.parse("1,2,3")
    with pytest.raises(UsageError):
        Roi.parse("1,2,0,4")
    with pytest.raises(UsageError, match="outside"):
        Roi(x=100, y=0, w=50, h=5).check_inside(120, 80)


def frames_with_led(n: int, on: float, off: float | None, rng, *, hand: bool = True,
                    led_xy: tuple[int, int] = (150, 20), size=(192, 108)):
    """Synthetic BGR frames: dark scene, a moving skin-coloured 'hand' (green channel high
    too), flicker, and a small green LED."""
    w, h = size
    t = np.arange(n) * T
    lit = lit_fraction(t, T, on, off)
    yy, xx = np.mgrid[0:h, 0:w]
    blob = (np.hypot(xx - led_xy[0], yy - led_xy[1]) < 3).astype(np.float32)
    for i in range(n):
        img = np.full((h, w, 3), 30, np.float32) * (1 + 0.1 * np.sin(t[i]))
        if hand:
            cx = int(60 + 25 * np.sin(2 * np.pi * 0.8 * t[i]))
            img[30:80, cx - 20 : cx + 20] = (120, 170, 220)
        img[..., 1] += 200 * lit[i] * blob
        img += rng.normal(0, 2, img.shape).astype(np.float32)
        yield np.clip(img, 0, 255).astype(np.uint8)


def test_finder_locks_on_led_not_on_hand() -> None:
    rng = np.random.default_rng(5)
    f = LedFinder(192, 108)
    found_at = None
    for i, fr in enumerate(frames_with_led(300, 1.5, None, rng)):
        if f.feed(fr) is not None and found_at is None:
            found_at = i
    assert f.roi is not None
    r = f.roi
    assert r.x <= 150 < r.x + r.w and r.y <= 20 < r.y + r.h
    assert r.w * r.h <= 16 * 16
    # Found soon after the step (post window of 1 s plus a check interval).
    assert found_at is not None and found_at < 1.5 / T + 80
    tr = f.past_trace()
    e = find_led_edges(tr, np.arange(tr.size) * T, T)
    assert abs(e.on.t_video_s - 1.5) < 0.1 * T


def test_finder_reports_where_it_looked() -> None:
    rng = np.random.default_rng(6)
    f = LedFinder(192, 108)
    for fr in frames_with_led(200, 99.0, None, rng):
        f.feed(fr)
    assert f.finish() is None
    assert "searched the whole 192x108 frame" in f.where_text()


def test_finder_ignores_global_light_change() -> None:
    f = LedFinder(64, 48, FinderConfig(block_px=4))
    for i in range(200):
        level = 40 if i < 100 else 120
        f.feed(np.full((48, 64, 3), (level * 0.5, level, level * 0.5), np.uint8))
    assert f.finish() is None


def test_saturated_shaking_led_box_covers_core_and_trace_is_linear() -> None:
    """A bright LED that clips at 255 in its core, on a shaking camera: the search may seed on
    the steady halo, but the box read afterwards must cover the whole glow, and the chosen
    blocks' mean lit level must stay below saturation."""
    from dataset.led import _box_from_finder, select_blocks

    rng = np.random.default_rng(9)
    w, h, n = 160, 96, 260
    on, off = 1.2071, 3.4137
    t = np.arange(n) * T
    lit = lit_fraction(t, T, on, off)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    frames = []
    for i in range(n):
        cx, cy = 100 + rng.normal(0, 0.7), 40 + rng.normal(0, 0.7)  # camera shake
        d = np.hypot(xx - cx, yy - cy)
        glow = 400 * np.clip(1.5 - d / 3, 0, 1) + 60 * np.exp(-0.5 * (d / 8) ** 2)
        img = np.full((h, w, 3), 60, np.float32)
        img[..., 1] += lit[i] * glow
        img[..., 0] += lit[i] * 0.3 * glow
        img += rng.normal(0, 1.0, img.shape).astype(np.float32)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
    f = LedFinder(w, h)
    for fr in frames:
        if f.feed(fr) is not None:
            break
    assert f.roi is not None
    box, mask0, grids = _box_from_finder(f)
    assert box.x <= 100 < box.x + box.bw * box.block and box.y <= 40 < box.y + box.bh * box.block
    grids += [box.grid(fr) for fr in frames[len(grids) :]]
    g = np.stack(grids)
    mask, warnings = select_blocks(g, mask0)
    assert not warnings and mask.sum() >= 2
    lit_lvl = np.median(g[int(2 / T) : int(3 / T)], axis=0)
    assert (lit_lvl[mask].max(axis=-1) < 250).all()
    from dataset.led import LUMA_BGR

    tr = (g[:, mask] @ LUMA_BGR).mean(axis=1)
    e = find_led_edges(tr, t, T)
    # Blocks partly clipped at their edge still bias partial frames a little (~0.1 frame here).
    assert abs(e.on.t_video_s - on) < 0.15 * T and abs(e.off.t_video_s - off) < 0.15 * T


def test_coded_trace_blocks_weighed_by_their_step() -> None:
    """A trace with many switches: every block and channel that steps and stays below
    saturation counts, weighted by its step; a trace with one step: the blocks' mean luma."""
    from dataset.led import LUMA_BGR
    from dataset.led_scan import block_weights

    rng = np.random.default_rng(4)
    n = 600
    lit = np.ones(n, bool)
    for a in range(40, n - 20, 60):
        lit[a : a + 6] = False  # marks
    steps = np.array([[0.0, 30.0, 60.0], [90.0, 120.0, 3.0]])  # block (1, 2): too weak
    base = rng.uniform(30, 60, (2, 3))
    y = base[None] + lit[:, None, None] * steps[None] + rng.normal(0, 0.3, (n, 2, 3))
    grids = np.repeat(y[..., None], 3, axis=-1).astype(np.float32)  # grey: luma = value
    w, warnings = block_weights(grids, np.ones((2, 3), bool))
    assert not warnings
    want = np.where(steps >= 0.2 * 120, steps, 0.0)
    np.testing.assert_allclose(w.sum(axis=-1), want / want.sum(), atol=0.01)
    # a channel that clips when lit drops out, the block's other channels stay
    clipped = grids.copy()
    clipped[:, 1, 1, 1] = np.minimum(clipped[:, 1, 1, 1] + 150 * lit, 255)
    wc, _ = block_weights(clipped, np.ones((2, 3), bool))
    assert wc[1, 1, 1] == 0 and wc[1, 1, 0] > 0 and wc[1, 1, 2] > 0
    # one step only (the pulse): equal weights
    one = np.zeros(n, bool)
    one[100:500] = True
    y1 = base[None] + one[:, None, None] * steps[None] + rng.normal(0, 0.3, (n, 2, 3))
    w1, _ = block_weights(np.repeat(y1[..., None], 3, axis=-1).astype(np.float32),
                          np.ones((2, 3), bool))
    used = w1.sum(axis=-1) > 0
    np.testing.assert_allclose(w1[used], np.tile(LUMA_BGR / used.sum(), (used.sum(), 1)))
