"""Clock alignment from the two LED edges."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dataset.errors import SyncError
from dataset.sync import MODE_FULL, MODE_OFFSET, SyncResult, fit_clock

T = 1001 / 60000


def _fit(on_mcu, off_mcu, on_v, off_v, led_ms=100_000, video_end=120.0, mcu_end=None, **kw):
    return fit_clock(
        on_mcu_us=on_mcu, off_mcu_us=off_mcu, on_video_s=on_v, off_video_s=off_v,
        led_ms=led_ms, frame_period_s=T, video_end_s=video_end,
        mcu_end_us=mcu_end if mcu_end is not None else (off_mcu or on_mcu) + 500_000, **kw,
    )


@settings(max_examples=60, deadline=None)
@given(ppm=st.floats(-500, 500), early=st.floats(1, 10), m0=st.integers(0, 2**31))
def test_exact_edges_recover_offset_and_drift(ppm: float, early: float, m0: int) -> None:
    k = 1 + ppm * 1e-6
    on_mcu = m0 + 123_450
    off_mcu = on_mcu + 100_000_000
    # True mapping: t_video = (t_mcu - c) / k with c chosen so the on edge is at `early`.
    c = on_mcu - early * 1e6 * k
    on_v, off_v = (on_mcu - c) * 1e-6 / k, (off_mcu - c) * 1e-6 / k
    r = _fit(on_mcu, off_mcu, on_v, off_v, video_end=off_v + 2)
    assert r.mode == MODE_FULL
    assert r.drift_ppm == pytest.approx((1 / k - 1) * 1e6, abs=1e-3)
    t = np.array([on_mcu, (on_mcu + off_mcu) // 2, off_mcu])
    assert np.allclose(r.mcu_to_video_s(t), (t - c) * 1e-6 / k, atol=1e-7)
    assert max(abs(x) for x in r.residuals_s) < 1e-7
    assert SyncResult.from_dict(r.to_dict()) == r


def test_spacing_mismatch_is_refused() -> None:
    with pytest.raises(SyncError, match="LED spacing inconsistent.*same session"):
        _fit(1_000_000, 61_000_000, 2.0, 102.0, led_ms=60_000)


def test_recording_led_ms_disagreeing_with_its_own_edges() -> None:
    with pytest.raises(SyncError, match="led_ms"):
        _fit(1_000_000, 61_000_000, 2.0, 62.0, led_ms=100_000)


def test_video_ends_before_off_edge_gives_offset_only() -> None:
    r = _fit(5_000_000, 105_000_000, 3.0, None, video_end=50.0)
    assert r.mode == MODE_OFFSET and r.scale == 1.0 and r.drift_ppm == 0.0
    assert r.mcu_to_video_s(5_000_000) == pytest.approx(3.0)
    assert any("offset only" in w for w in r.warnings)


def test_video_long_enough_but_no_off_edge_is_a_mismatch() -> None:
    with pytest.raises(SyncError, match="without an off edge"):
        _fit(5_000_000, 105_000_000, 3.0, None, video_end=110.0)


def test_recording_stopped_before_off_edge() -> None:
    r = _fit(5_000_000, None, 3.0, 103.0, mcu_end=60_000_000)
    assert r.mode == MODE_OFFSET and r.warnings
    with pytest.raises(SyncError, match="LED still on"):
        _fit(5_000_000, None, 3.0, 103.0, mcu_end=200_000_000)
