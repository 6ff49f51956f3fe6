"""The protocol test suite: the same tests for every firmware that claims protocol version 1.

Not collected by itself. A test module imports it and provides a ``rig_url`` fixture, a
factory returning the URL of the device under test (it may return the same URL every call)::

    from helpers.protocol_suite import *  # noqa: F403

    @pytest.fixture
    def rig_url(...): return lambda: "/dev/pts/5"

Runs today against the Python virtual firmware (tests/test_proto_suite_virtual.py), the real
firmware ELF in simavr (tests/test_fw_suite.py) and a real UNO (tests/test_proto_suite_hardware.py,
``pytest --port /dev/ttyACM0 -m hardware``). Expectations scale with what the link can carry:
the ``baud`` of the info reply (0 = no limit, e.g. a pty) gives the highest sample rate that must
stream without overflow; above it the firmware must report every lost sample honestly.

Overridable fixtures: ``suite_long_stream_s`` (MCU seconds of the no-gap test, default 60) and
``suite_timeout_s`` (wall-clock patience for any one collection, default 120).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import pytest
import serial

from rig import protocol as p
from rig.device import DeviceInfo, Rig, TimedSample
from rig.errors import DeviceError

__all__ = [
    "suite_long_stream_s", "suite_timeout_s",
    "test_suite_info", "test_suite_start_stop_ordering", "test_suite_stop_is_idempotent",
    "test_suite_seq_restarts_each_stream", "test_suite_rates", "test_suite_led_timing",
    "test_suite_no_gaps_long_stream", "test_suite_command_burst", "test_suite_reopen",
    "test_suite_open_while_streaming", "test_suite_error_frames", "test_suite_busy",
]

URL = Callable[[], str]


@pytest.fixture
def suite_long_stream_s() -> float:
    """MCU seconds of streaming in the no-gap test."""
    return 60.0


@pytest.fixture
def suite_timeout_s() -> float:
    """Wall-clock patience for one collection of samples."""
    return 120.0


# ------------------------------------------------------------------------------- helpers


def open_rig(rig_url: URL) -> Rig:
    """Open the device under test with generous timeouts (simavr, a real UNO's boot)."""
    return Rig.open(rig_url(), boot_timeout_s=6.0, reply_timeout_s=3.0)


def collect(rig: Rig, *, n: int | None = None, mcu_span_s: float | None = None,
            timeout_s: float = 120.0) -> list[TimedSample]:
    """Read until ``n`` samples, or until the MCU timestamps span ``mcu_span_s``."""
    out: list[TimedSample] = []
    t_first: int | None = None
    deadline = time.monotonic() + timeout_s
    while True:
        out += rig.read(timeout_s=0.2)
        if out and t_first is None:
            t_first = out[0].t_mcu_us
        if n is not None and len(out) >= n:
            return out
        if mcu_span_s is not None and out and t_first is not None \
                and ((out[-1].t_mcu_us - t_first) % 2**32) >= mcu_span_s * 1e6:
            return out
        if time.monotonic() > deadline:
            pytest.fail(f"only {len(out)} samples within {timeout_s} s")


def seq_steps(samples: list[TimedSample]) -> np.ndarray:
    """Differences of consecutive seq numbers, wrap-aware (1 everywhere = no gap)."""
    seq = np.array([s.seq for s in samples], dtype=np.int64)
    return np.diff(seq) % 65536


def t_mcu_unwrapped(samples: list[TimedSample]) -> np.ndarray:
    """MCU timestamps, unwrapped past 2^32."""
    t = np.array([s.t_mcu_us for s in samples], dtype=np.int64)
    return t[0] + np.concatenate([[0], np.cumsum(np.diff(t) % 2**32)]) if t.size else t


def reply_period_us(text: str, rate_hz: int) -> float:
    """The period the firmware says it uses (``period_us=``), or 1e6/rate."""
    kv = p.parse_kv(text)
    return float(kv["period_us"]) if "period_us" in kv else 1e6 / rate_hz


class RawLink:
    """The port without the Rig: bytes in, frames out, to check frame ordering exactly."""

    def __init__(self, url: str, *, boot_timeout_s: float = 6.0) -> None:
        self.ser = serial.serial_for_url(url, baudrate=115200, timeout=0.05)
        self.dec = p.Decoder()
        self.frames: list[p.Frame] = []  # decoded, not handed out yet
        self.ser.write(b"\n")
        deadline = time.monotonic() + boot_timeout_s
        while time.monotonic() < deadline:
            got = self.command("info", timeout_s=1.0, check=False)
            if got and isinstance(got[-1], p.Reply) and got[-1].text.startswith("gripforce"):
                break
        else:
            raise AssertionError(f"no answer to 'info' from {url}")
        self.drain(0.2)

    def read_frames(self, duration_s: float) -> list[p.Frame]:
        out, self.frames = self.frames, []
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            out += self.dec.feed(self.ser.read(max(1, self.ser.in_waiting)))
        return out

    def drain(self, duration_s: float) -> list[p.Frame]:
        return self.read_frames(duration_s)

    def command(self, line: str, *, timeout_s: float = 3.0, check: bool = True
                ) -> list[p.Frame]:
        """Send ``line``; return every frame up to and including its answer (the first REPLY or
        non-OVERFLOW ERROR)."""
        self.ser.write(p.encode_command(line))
        out: list[p.Frame] = []
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if not self.frames:
                self.frames = self.dec.feed(self.ser.read(max(1, self.ser.in_waiting)))
            while self.frames:
                f = self.frames.pop(0)
                out.append(f)
                if isinstance(f, p.Reply) or (isinstance(f, p.ErrorFrame)
                                              and f.code != p.ErrorCode.OVERFLOW):
                    return out
        if check:
            raise AssertionError(f"no answer to {line!r} within {timeout_s} s")
        return out

    def close(self) -> None:
        self.ser.close()


def answers(frames: list[p.Frame]) -> list[p.Frame]:
    """The command answers among ``frames`` (replies and non-OVERFLOW errors)."""
    return [f for f in frames if isinstance(f, p.Reply)
            or (isinstance(f, p.ErrorFrame) and f.code != p.ErrorCode.OVERFLOW)]


# ------------------------------------------------------------------------------- the suite


def test_suite_info(rig_url: URL) -> None:
    with open_rig(rig_url) as rig:
        info = rig.info()
        assert info.text.startswith("gripforce ")
        assert info.protocol_version == p.PROTOCOL_VERSION == 2
        assert info.firmware_version
        assert 10 <= info.rate_hz <= 1000
        assert 1 <= info.led_ms <= 86_400_000
        assert info.led_pin >= 0 and info.baud >= 0
        assert info.fields.get("adc_bits") == "10"
        assert rig.info_cache == info
        assert DeviceInfo.parse(info.text) == info


def test_suite_start_stop_ordering(rig_url: URL) -> None:
    """`start` answered before the first sample, `stop` after the last; one answer per line."""
    link = RawLink(rig_url())
    try:
        got = link.command("info")
        assert answers(got) == got[-1:] and isinstance(got[-1], p.Reply)
        assert not answers(link.drain(0.2)), "a command got more than one answer"
        got = link.command("rate 100")
        assert isinstance(got[-1], p.Reply) and got[-1].text.startswith("ok rate_hz=100")
        got = link.command("start 200")
        assert isinstance(got[-1], p.Reply), got[-1]
        assert got[-1].text.startswith("ok start") and p.parse_kv(got[-1].text)["led_ms"] == "200"
        assert not [f for f in got if isinstance(f, p.Sample)], "a sample before the start reply"
        streamed = [f for f in link.read_frames(0.3) if isinstance(f, p.Sample)]
        got = link.command("stop")
        streamed += [f for f in got if isinstance(f, p.Sample)]
        stop = got[-1]
        assert isinstance(stop, p.Reply) and stop.text.startswith("ok stop")
        after = link.read_frames(0.3)
        assert not [f for f in after if isinstance(f, p.Sample)], "a sample after the stop reply"
        kv = p.parse_kv(stop.text)
        assert int(kv["samples"]) == len(streamed) > 0
        assert int(kv["overflows"]) == 0
        assert [s.seq for s in streamed] == list(range(len(streamed)))
        assert streamed[0].led
        assert link.dec.stats.crc_errors == 0 and link.dec.stats.junk_bytes == 0
    finally:
        link.close()


def test_suite_stop_is_idempotent(rig_url: URL) -> None:
    with open_rig(rig_url) as rig:
        assert rig.stop() == {"samples": 0, "overflows": 0}
        assert rig.command("stop") == "ok stop samples=0 overflows=0"
        assert rig.read(timeout_s=0.2) == []


def test_suite_seq_restarts_each_stream(rig_url: URL, suite_timeout_s: float) -> None:
    with open_rig(rig_url) as rig:
        rig.set_rate(200)
        for _ in range(3):
            rig.start()
            got = collect(rig, n=20, timeout_s=suite_timeout_s)
            stop = rig.stop()
            got += rig.read(timeout_s=0.0)
            assert got[0].seq == 0 and got[0].led
            assert np.all(seq_steps(got) == 1)
            assert stop == {"samples": len(got), "overflows": 0}
        assert rig.stats.seq_gaps == 0 and rig.stats.samples_missing == 0


@pytest.mark.parametrize("rate_hz", [10, 37, 100, 250, 500, 1000])
def test_suite_rates(rig_url: URL, rate_hz: int, suite_timeout_s: float) -> None:
    """Every rate streams at its period; what the link cannot carry is reported, never hidden."""
    with open_rig(rig_url) as rig:
        cap = rig.info().max_rate_hz
        rate_reply = rig.command(f"rate {rate_hz}")
        assert p.parse_kv(rate_reply)["rate_hz"] == str(rate_hz)
        assert rig.info().rate_hz == rate_hz
        period = reply_period_us(rate_reply, rate_hz)
        assert abs(period - 1e6 / rate_hz) <= 0.005 * 1e6 / rate_hz
        before = rig.stats
        rig.start()
        got = collect(rig, mcu_span_s=max(1.0, 20 / rate_hz), timeout_s=suite_timeout_s)
        stop = rig.stop()
        got += rig.read(timeout_s=0.0)
        after = rig.stats
    steps = seq_steps(got)
    missing = int((steps - 1).sum())
    assert stop["samples"] == len(got), "every sample sent arrived (no corruption on this link)"
    assert after.crc_errors == before.crc_errors
    dt = np.diff(t_mcu_unwrapped(got))
    assert np.all(dt == (steps * period).round()) or np.all(np.abs(dt - steps * period) <= 8)
    if rate_hz <= 0.9 * cap:
        assert missing == 0 and stop["overflows"] == 0, f"{rate_hz} Hz within link capacity"
        assert not any(s.overflow for s in got)
    else:
        # beyond the link: lost samples show as seq gaps, flagged, and counted in the stop reply
        assert missing <= stop["overflows"]
        assert after.samples_missing - before.samples_missing == missing
        gap_after = np.flatnonzero(steps != 1) + 1
        assert all(got[i].overflow for i in gap_after)


@pytest.mark.parametrize("rate_hz", [100, 250])
def test_suite_led_timing(rig_url: URL, rate_hz: int, suite_timeout_s: float) -> None:
    """LED on at the first sample; off at the first tick >= t_start + led_ms (MCU clock)."""
    with open_rig(rig_url) as rig:
        rig.set_rate(rate_hz)
        rig.set_led_ms(500)
        for led_ms in (None, 300):
            rig.start(led_ms=led_ms)
            got = collect(rig, mcu_span_s=0.8, timeout_s=suite_timeout_s)
            rig.stop()
            got += rig.read(timeout_s=0.0)
            want_ms = 500 if led_ms is None else led_ms
            led = np.array([s.led for s in got])
            t = t_mcu_unwrapped(got) - got[0].t_mcu_us
            k = int(np.argmin(led))
            assert led[0] and not led[-1]
            assert led[:k].all() and not led[k:].any(), "one on-period, then off"
            assert t[k] >= want_ms * 1000 > t[k - 1]
        # `start <ms>` is for that stream only; the default stays as set by `led`
        assert rig.info().led_ms == 500


@pytest.mark.parametrize("rate_hz", [100, 250])
def test_suite_coded_sync(rig_url: URL, rate_hz: int, suite_timeout_s: float) -> None:
    """`start <led_ms> <session_id>`: the LED flags follow the session's mark schedule."""
    from dataset.synccode import led_flags_for_ticks

    led_ms, session_id = 6000, 4_000_000_007
    with open_rig(rig_url) as rig:
        rig.set_rate(rate_hz)
        reply = rig.start(led_ms, session_id=session_id)
        assert reply["sync"] == "coded" and reply["session_id"] == str(session_id)
        got = collect(rig, mcu_span_s=6.3, timeout_s=suite_timeout_s)
        rig.stop()
        period_us = int(reply["period_us"])
        assert [s.seq for s in got[:5]] == list(range(5)) and np.all(seq_steps(got) == 1)
        led = np.array([s.led for s in got])
        want = led_flags_for_ticks(len(got), session_id, period_us, led_ms)
        assert (~want[: led_ms * 1000 // period_us]).sum() >= 3 * 5, "marks were played"
        np.testing.assert_array_equal(led, want)
        # the pulse start still plays one pulse
        assert rig.start(300)["sync"] == "pulse"
        got = collect(rig, mcu_span_s=0.5, timeout_s=suite_timeout_s)
        rig.stop()
        led = np.array([s.led for s in got])
        assert led[:30].all() and not led[-5:].any()


def test_suite_no_gaps_long_stream(rig_url: URL, suite_long_stream_s: float,
                                   suite_timeout_s: float) -> None:
    with open_rig(rig_url) as rig:
        rig.set_rate(100)
        before = rig.stats
        rig.start(led_ms=1000)
        got = collect(rig, mcu_span_s=suite_long_stream_s,
                      timeout_s=max(suite_timeout_s, 2 * suite_long_stream_s))
        stop = rig.stop()
        got += rig.read(timeout_s=0.0)
        after = rig.stats
        events = rig.poll_events()
    assert len(got) >= 100 * suite_long_stream_s
    assert np.all(seq_steps(got) == 1)
    assert stop == {"samples": len(got), "overflows": 0}
    assert after.seq_gaps == before.seq_gaps and after.samples_missing == before.samples_missing
    assert after.crc_errors == before.crc_errors and after.junk_bytes == before.junk_bytes
    assert not [e for e in events if e.kind in ("overflow", "gap", "crc_error")]
    dt = np.diff(t_mcu_unwrapped(got))
    assert np.all(np.abs(dt - 10_000) <= 8)
    assert sum(s.led for s in got) == 100  # 1000 ms at 10 ms per sample
    assert all(0 <= s.adc0 <= 1023 and 0 <= s.adc1 <= 1023 for s in got)


def test_suite_command_burst(rig_url: URL, suite_timeout_s: float) -> None:
    """Many commands one after the other, stopped and while streaming: each one answered."""
    with open_rig(rig_url) as rig:
        for i in range(25):
            assert rig.command(f"led {1000 + i}") == f"ok led_ms={1000 + i}"
            assert p.parse_kv(rig.command("info"))["led_ms"] == str(1000 + i)
            with pytest.raises(DeviceError) as exc:
                rig.command(f"nonsense{i}")
            assert exc.value.code == p.ErrorCode.UNKNOWN_COMMAND
            rig.set_rate(10 + i)
        rig.set_rate(100)
        rig.start(led_ms=100)
        got: list[TimedSample] = []
        for i in range(15):
            got += rig.read(timeout_s=0.0)
            assert p.parse_kv(rig.command("info"))["rate_hz"] == "100"
            assert rig.command(f"led {2000 + i}") == f"ok led_ms={2000 + i}"
            with pytest.raises(DeviceError) as exc:
                rig.command("rate 200")
            assert exc.value.code == p.ErrorCode.BUSY
        got += collect(rig, n=5, timeout_s=suite_timeout_s)
        stop = rig.stop()
        got += rig.read(timeout_s=0.0)
    assert stop == {"samples": len(got), "overflows": 0}
    assert np.all(seq_steps(got) == 1)


def test_suite_reopen(rig_url: URL, suite_timeout_s: float) -> None:
    for _ in range(3):
        rig = open_rig(rig_url)
        try:
            assert rig.read(timeout_s=0.3) == [], "streaming right after open"
            assert rig.info().protocol_version == 2
            rig.start()
            got = collect(rig, n=10, timeout_s=suite_timeout_s)
            assert got[0].seq == 0 and got[0].led
        finally:
            rig.close()  # stops the stream
        assert not rig.is_streaming


def test_suite_open_while_streaming(rig_url: URL, suite_timeout_s: float) -> None:
    """A host that died without `stop` leaves the device streaming: open() recovers."""
    link = RawLink(rig_url())
    try:
        assert link.command("start")[-1].text.startswith("ok start")  # type: ignore[union-attr]
        link.read_frames(0.2)
    finally:
        link.close()
    with open_rig(rig_url) as rig:
        rig.read(timeout_s=0.3)
        assert rig.read(timeout_s=0.3) == [], "open() should have stopped the old stream"
        rig.start()
        got = collect(rig, n=10, timeout_s=suite_timeout_s)
        assert got[0].seq == 0
        rig.stop()


@pytest.mark.parametrize(("line", "code"), [
    ("foo", p.ErrorCode.UNKNOWN_COMMAND),
    ("INFO", p.ErrorCode.UNKNOWN_COMMAND),
    ("x" * 39, p.ErrorCode.UNKNOWN_COMMAND),
    ("x" * 40, p.ErrorCode.LINE_TOO_LONG),
    ("info " + "y" * 60, p.ErrorCode.LINE_TOO_LONG),
    ("rate", p.ErrorCode.BAD_ARGUMENT),
    ("rate abc", p.ErrorCode.BAD_ARGUMENT),
    ("rate 9", p.ErrorCode.BAD_ARGUMENT),
    ("rate 1001", p.ErrorCode.BAD_ARGUMENT),
    ("rate 1e3", p.ErrorCode.BAD_ARGUMENT),
    ("rate -5", p.ErrorCode.BAD_ARGUMENT),
    ("led 0", p.ErrorCode.BAD_ARGUMENT),
    ("led 86400001", p.ErrorCode.BAD_ARGUMENT),
    ("start x", p.ErrorCode.BAD_ARGUMENT),
    ("start 0", p.ErrorCode.BAD_ARGUMENT),
    ("start 1000 4294967296", p.ErrorCode.BAD_ARGUMENT),
    ("start 1000 12345678901", p.ErrorCode.BAD_ARGUMENT),
    ("start 1000 -1", p.ErrorCode.BAD_ARGUMENT),
    ("start 1000 7 9", p.ErrorCode.BAD_ARGUMENT),
    ("info now", p.ErrorCode.BAD_ARGUMENT),
    ("stop now", p.ErrorCode.BAD_ARGUMENT),
])
def test_suite_error_frames(rig_url: URL, line: str, code: p.ErrorCode) -> None:
    with open_rig(rig_url) as rig:
        with pytest.raises(DeviceError) as exc:
            rig.command(line)
        assert exc.value.code == code
        # the device is fine afterwards, and sent exactly one answer
        assert rig.info().protocol_version == 2
        assert rig.command("rate   250").startswith("ok rate_hz=250")
        assert not [e for e in rig.poll_events() if e.kind == "stale_reply"]


def test_suite_busy(rig_url: URL) -> None:
    with open_rig(rig_url) as rig:
        rig.set_rate(100)
        rig.start()
        for line in ("start", "start 500", "rate 100"):
            with pytest.raises(DeviceError) as exc:
                rig.command(line)
            assert exc.value.code == p.ErrorCode.BUSY, line
        assert rig.command("led 777") == "ok led_ms=777"  # allowed: applies to the next start
        stop = rig.stop()
        assert stop["samples"] > 0 and stop["overflows"] == 0
        assert rig.info().led_ms == 777
