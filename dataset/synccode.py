"""The coded LED sync schedule: dark marks at pseudo-random times, from a 32-bit session id.

In the coded sync mode (protocol version 2, ``start <led_ms> <session_id>``) the firmware
lights the LED at the first sample, as in the pulse mode, switches it off ``led_ms`` later,
and in between darkens it for short **marks**. Mark ``k`` is drawn from the ``k``-th output
of a xorshift32 generator seeded with the session id, so the schedule is a function of
(session id, sample period, ``led_ms``) alone: the host computes it without trusting the
link, and the firmware (``firmware/src/main.cpp``) and the virtual firmware
(``rig/sim/firmware.py``) compute the same one. Every switch is on a sample tick.

For each mark, with ``x`` the generator's next output:

- light before the mark: ``GAP_MIN_MS + x % GAP_SPAN_MS`` ms (0.5 to 2.0 s), counted from the
  end of the previous mark (from ``LEAD_MS`` after the first sample for mark 0, so the LED
  is first lit steadily for at least 2.5 s);
- dark: ``MARK_MS[x >> 30]`` ms (70, 90, 110 or 130 ms: at least one whole exposure is dark
  at 30 fps and 1/30 s shutter, and at least ``MIN_MARK_TICKS`` samples at any rate).

Times are kept in milliseconds from the first tick and converted to ticks by rounding up
(``ceil(ms * 1000 / period_us)``), like the LED's off time, so rounding never accumulates.
Marks stop ``END_GUARD_MS`` before the LED goes off. Both the gaps and the mark lengths
depend on the session id and on the mark's running number, so about ten consecutive marks
(15 s of video) identify the session among others and the mark's place in it.

Pure Python and numpy; imported by the recorder, the virtual firmware and the aligner.
"""

from __future__ import annotations

import numpy as np

#: Seed used instead of a session id of 0 (xorshift32 would stay at 0 for ever).
ZERO_SEED = 0x9E3779B9
#: The LED stays lit this long after the first sample before the first gap begins (ms).
LEAD_MS = 2000
#: Light between marks: GAP_MIN_MS + x % GAP_SPAN_MS ms.
GAP_MIN_MS = 500
GAP_SPAN_MS = 1501
#: Dark mark lengths (ms), chosen by the top two bits of x.
MARK_MS = (70, 90, 110, 130)
#: A mark lasts at least this many samples (at low sample rates).
MIN_MARK_TICKS = 3
#: No mark ends later than this before the LED's off tick (ms).
END_GUARD_MS = 500
#: Largest session id (32 bits).
MAX_SESSION_ID = 0xFFFFFFFF

SYNC_PULSE = "pulse"
SYNC_CODED = "coded"
SYNC_MODES = (SYNC_CODED, SYNC_PULSE)


def xorshift32(x: int) -> int:
    """One step of Marsaglia's xorshift32 (shifts 13, 17, 5) on an unsigned 32-bit int."""
    x &= 0xFFFFFFFF
    x ^= (x << 13) & 0xFFFFFFFF
    x ^= x >> 17
    x ^= (x << 5) & 0xFFFFFFFF
    return x


def _ceil_div(a: int, b: int) -> int:
    return -(-a // b)


def led_off_tick(led_ms: int, period_us: int) -> int:
    """Index of the first tick without the LED: the first at or after ``led_ms``."""
    return _ceil_div(int(led_ms) * 1000, int(period_us))


def mark_schedule_ticks(session_id: int, period_us: int, led_ms: int) -> np.ndarray:
    """(M, 2) int64 ``[dark_start_tick, dark_end_tick)`` of every mark of a coded session.

    Tick 0 is the first sample (LED on). The samples at ticks ``dark_start .. dark_end - 1``
    have the LED flag clear; the sample at ``dark_end`` has it set again.
    """
    sid = int(session_id)
    if not 0 <= sid <= MAX_SESSION_ID:
        raise ValueError(f"session_id must be 0..{MAX_SESSION_ID}, got {session_id}")
    period_us, led_ms = int(period_us), int(led_ms)
    if period_us <= 0 or led_ms <= 0:
        raise ValueError("period_us and led_ms must be > 0")
    off_n = led_off_tick(led_ms, period_us)
    guard = _ceil_div(END_GUARD_MS * 1000, period_us)
    x = sid if sid else ZERO_SEED
    pos_ms = LEAD_MS
    out: list[tuple[int, int]] = []
    while True:
        x = xorshift32(x)
        start_ms = pos_ms + GAP_MIN_MS + x % GAP_SPAN_MS
        end_ms = start_ms + MARK_MS[x >> 30]
        a = _ceil_div(start_ms * 1000, period_us)
        b = max(a + MIN_MARK_TICKS, _ceil_div(end_ms * 1000, period_us))
        if b + guard > off_n:
            break
        out.append((a, b))
        pos_ms = end_ms
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def led_flags_for_ticks(n_ticks: int, session_id: int | None, period_us: int,
                        led_ms: int) -> np.ndarray:
    """(n_ticks,) bool: the LED flag of ticks 0..n_ticks-1 (``session_id`` None: pulse mode)."""
    led = np.zeros(int(n_ticks), bool)
    led[: min(n_ticks, led_off_tick(led_ms, period_us))] = True
    if session_id is not None:
        for a, b in mark_schedule_ticks(session_id, period_us, led_ms):
            if a >= n_ticks:
                break
            led[a:b] = False
    return led
