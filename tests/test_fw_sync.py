"""The coded LED sync of the real firmware in simavr, recorded by the real recorder: the LED
pin and the samples' LED flags follow the schedule the recorder stored, tick for tick."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.firmware_sim import SimHarness

from dataset.recording import Recording
from dataset.synccode import led_flags_for_ticks, mark_schedule_ticks
from rig.recorder import RecordConfig, record

pytestmark = pytest.mark.firmware


@pytest.mark.parametrize(("rate_hz", "led_ms", "session_id"),
                         [(100, 25_000, 0xC0FFEE42), (250, 12_000, 4_294_967_295)])
def test_coded_schedule_matches_the_stored_one(tmp_path, rate_hz, led_ms, session_id):
    out = tmp_path / "coded.h5"
    with SimHarness(tmp_path / "sim", speed=0, mv=(2500, 1200)) as h:
        result = record(RecordConfig(port=h.port, output=out, rate_hz=rate_hz, led_ms=led_ms,
                                     duration_s=led_ms / 1000 + 1.0, session_id=session_id))
        pin = h.led_edges()
    assert result.ok, result.message
    rec = Recording.open(out)
    assert rec.sync_mode == "coded" and rec.session_id == session_id
    period_us = 4 * round(250_000 / rate_hz)
    assert rec.period_us == period_us
    planned = mark_schedule_ticks(session_id, period_us, led_ms)
    assert len(planned) >= led_ms / 2100  # a mark every 0.57..2.13 s
    np.testing.assert_array_equal(rec.mark_ticks, planned)
    # every sample's LED flag is what the schedule says, and every tick arrived
    ticks = rec.tick_index()
    assert ticks[0] == 0 and np.all(np.diff(ticks) == 1)
    assert ticks[-1] * period_us >= led_ms * 1000
    assert rec.led_schedule_mismatches().size == 0
    np.testing.assert_array_equal(
        rec.led, led_flags_for_ticks(int(ticks[-1]) + 1, session_id, period_us, led_ms))
    # the pin itself: on at tick 0, each mark's switches, off at led_ms (simulated ns)
    on0 = pin[pin[:, 1] == 1][0, 0]
    rel_us = (pin[pin[:, 0] >= on0, 0] - on0) / 1000.0
    want_us = np.concatenate([[0], planned.ravel(), [-(-led_ms * 1000 // period_us)]]) * period_us
    assert rel_us.size == want_us.size, (rel_us[:8], want_us[:8])
    assert np.abs(rel_us - want_us).max() < 20  # the timer's ticks, within ISR latency
    # the recording's MCU times of the marks agree with the flags' switches
    dark = rec.coded_marks_mcu_us()
    off_events = [e.t_mcu_us for e in rec.events_of("led_off")]
    assert set(dark[:, 0].tolist()) <= set(off_events)
    on, off = rec.led_edges_mcu_us()
    assert on == rec.tick0_mcu_us() and off == on + led_ms * 1000
