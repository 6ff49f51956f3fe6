"""The real UNO firmware (firmware/build/gripforce.elf) inside the simavr harness, through the
host API: what only the real firmware can show (timing, LED edges, ADC path, overflow, link).

Time in the harness logs is simulated time; the firmware's t_mcu_us is its own clock.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers.firmware_sim import SimHarness, expected_code, open_rig, wait_for, write_profile

from rig.errors import DeviceError
from rig.protocol import PROTOCOL_VERSION, ErrorCode, parse_kv

pytestmark = pytest.mark.firmware

PERIOD_US = 10_000
LED_MS = 100_000
N_LONG = 10_100  # 101 s at 100 Hz: past the LED-off edge at sample 10000


def _profile_arrays(duration_s: float = 400.0, step_s: float = 0.01):
    """A profile that sweeps both channels over the full range, clipping above 5 V."""
    t = np.arange(0.0, duration_s, step_s)
    mv0 = np.clip(2500 + 2700 * np.sin(2 * np.pi * t / 7.3), 0, None)
    mv1 = np.clip(2500 + 2700 * np.sin(2 * np.pi * t / 3.1 + 1.0), 0, None)
    return t, mv0, mv1


def _read_n(rig, n: int, timeout_s: float = 120.0) -> list:
    out: list = []
    end = time.monotonic() + timeout_s
    while len(out) < n:
        assert time.monotonic() < end, f"only {len(out)} of {n} samples within {timeout_s} s"
        out += rig.read(timeout_s=0.2)
    return out


def _seq_diffs(samples) -> np.ndarray:
    seq = np.array([s.seq for s in samples], dtype=np.int64)
    return np.diff(seq) % 65536


def _t_us(samples) -> np.ndarray:
    """Unwrapped t_mcu_us (int64)."""
    raw = np.array([s.t_mcu_us for s in samples], dtype=np.int64)
    d = np.diff(raw) % (1 << 32)
    return np.concatenate([[raw[0]], raw[0] + np.cumsum(d)])


@pytest.fixture(scope="module")
def long_stream(tmp_path_factory):
    """101 s of 100 Hz streaming (as fast as possible) with the ADC log on."""
    work = tmp_path_factory.mktemp("fw_long")
    t, mv0, mv1 = _profile_arrays()
    profile = write_profile(work / "profile.txt", t, mv0, mv1)
    harness = SimHarness(work, speed=0, profile=profile, adc_log=True)
    harness.start()
    try:
        with open_rig(harness.port) as rig:
            rig.start()
            samples = _read_n(rig, N_LONG)
            stop = rig.stop()
            samples += rig.read(timeout_s=0.1)
            stats = rig.stats
            events = [e for e in rig.poll_events() if e.kind not in ("hello", "stale_reply")]
    finally:
        rc = harness.stop()
    assert rc == 0, harness.stderr()
    return {
        "samples": samples, "stop": stop, "stats": stats, "events": events,
        "led": harness.led_edges(), "adc": harness.adc_entries(), "profile": (t, mv0, mv1),
    }


def test_no_gaps_over_100_s(long_stream):
    samples = long_stream["samples"]
    assert len(samples) >= N_LONG
    assert samples[0].seq == 0
    assert np.all(_seq_diffs(samples) == 1)
    assert not any(s.overflow for s in samples)
    st = long_stream["stats"]
    assert st.crc_errors == 0 and st.seq_gaps == 0 and st.samples_missing == 0
    assert long_stream["stop"] == {"samples": len(samples), "overflows": 0}
    assert long_stream["events"] == []
    duration_s = (_t_us(samples)[-1] - _t_us(samples)[0]) * 1e-6
    assert duration_s >= 100.0


def test_timestamp_period_and_jitter(long_stream):
    samples = long_stream["samples"]
    t_us = _t_us(samples)
    jitter_us = np.abs(np.diff(t_us) - PERIOD_US).max()
    assert jitter_us < 20
    # The timestamps follow the real tick instants: the simulated times at which the firmware
    # started each A0 conversion (harness ADC log) agree with t_mcu_us within 20 us.
    adc = long_stream["adc"]
    on_ns = long_stream["led"][long_stream["led"][:, 1] == 1][0, 0]
    a0 = adc[(adc[:, 1] == 0) & (adc[:, 0] >= on_ns)][: len(samples)]
    assert len(a0) == len(samples)
    conv_us = (a0[:, 0] - a0[0, 0]) / 1000.0
    assert np.abs(np.diff(conv_us) - PERIOD_US).max() < 20, "conversion start jitter"
    assert np.abs((t_us - t_us[0]) - conv_us).max() < 20


def test_led_edges_at_the_right_samples_and_time(long_stream):
    samples = long_stream["samples"]
    led = np.array([s.led for s in samples])
    assert led[: LED_MS * 1000 // PERIOD_US].all()
    assert not led[LED_MS * 1000 // PERIOD_US:].any()
    edges = long_stream["led"]
    ons = edges[edges[:, 1] == 1, 0]
    offs = edges[edges[:, 1] == 0, 0]
    assert len(ons) == 1, edges
    on_ns = ons[0]
    off_ns = offs[offs > on_ns]
    assert len(off_ns) == 1, edges
    assert abs((off_ns[0] - on_ns) - 100_000_000_000) < 10_000, "off edge not at 100.000 s"
    # each edge is within a few us of the conversion start of its sample
    adc = long_stream["adc"]
    a0 = adc[(adc[:, 1] == 0) & (adc[:, 0] >= on_ns - 50_000)]
    assert abs(a0[0, 0] - on_ns) < 5_000
    assert abs(a0[10_000, 0] - off_ns[0]) < 5_000


def test_adc_codes_equal_injected(long_stream):
    samples = long_stream["samples"]
    adc = long_stream["adc"]
    on_ns = long_stream["led"][long_stream["led"][:, 1] == 1][0, 0]
    conv = adc[adc[:, 0] >= on_ns - 50_000][: 2 * len(samples)]
    assert np.array_equal(conv[0::2, 1], np.zeros(len(samples)))
    assert np.array_equal(conv[1::2, 1], np.ones(len(samples)))
    got = np.array([[s.adc0, s.adc1] for s in samples])
    assert np.array_equal(got[:, 0], conv[0::2, 3])
    assert np.array_equal(got[:, 1], conv[1::2, 3])
    # the harness injected the profile value at the conversion time, coded as simavr does
    assert np.array_equal(conv[:, 3], expected_code(conv[:, 2]))
    t, mv0, mv1 = long_stream["profile"]
    t_conv = conv[:, 0] * 1e-9
    want = np.where(conv[:, 1] == 0, np.interp(t_conv, t, mv0), np.interp(t_conv, t, mv1))
    assert np.abs(conv[:, 2] - want).max() <= 1.0
    assert len(np.unique(got[:, 0])) > 300 and got.min() == 0 and got.max() == 1023


@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    with SimHarness(tmp_path_factory.mktemp("fw_sim"), speed=0, mv=(3000, 1000)) as h:
        yield h


def test_max_rate_without_overflow(harness):
    """628 Hz is the limit in simavr (its UART takes ~94 us per byte); 600 Hz is safe."""
    with open_rig(harness.port) as rig:
        rig.set_rate(600)
        rig.start()
        samples = _read_n(rig, 1800, timeout_s=60)
        stop = rig.stop()
        samples += rig.read(timeout_s=0.1)
        assert np.all(_seq_diffs(samples) == 1)
        assert stop["overflows"] == 0
        assert not [e for e in rig.poll_events() if e.kind == "overflow"]
        assert np.all(np.diff(_t_us(samples)) == 1668)  # 417 counts of 4 us
        assert samples[0].adc0 == expected_code(3000) and samples[0].adc1 == expected_code(1000)


def test_1000_hz_overflow_is_reported(harness):
    """115200 baud cannot carry 1000 Hz of 17-byte frames: the firmware must say so."""
    with open_rig(harness.port) as rig:
        rig.set_rate(1000)
        rig.start()
        samples = _read_n(rig, 3000, timeout_s=60)
        stop = rig.stop()
        samples += rig.read(timeout_s=0.1)
        events = [e for e in rig.poll_events() if e.kind == "overflow"]
    diffs = _seq_diffs(samples)
    gap_after = np.flatnonzero(diffs != 1) + 1  # index of the first sample after each gap
    flagged = np.flatnonzero([s.overflow for s in samples])
    assert len(gap_after) > 0, "1000 Hz at 115200 baud should overflow"
    assert np.array_equal(gap_after, flagged), "every gap and only gaps carry the overflow flag"
    missing = int((diffs - 1).sum())
    assert len(samples) + missing == samples[-1].seq + 1
    # samples dropped after the last delivered one show no gap, only in the stop reply
    assert missing <= stop["overflows"] <= missing + 10
    assert events, "no OVERFLOW error frame"
    totals = [e.detail["total"] for e in events]
    dropped = [e.detail["dropped"] for e in events]
    assert totals == sorted(totals) and totals[-1] <= stop["overflows"]
    assert np.array_equal(np.cumsum(dropped), totals)
    stream_s = (samples[-1].seq + 1) / 1000
    assert len(events) <= stream_s / 0.1 + 2, "OVERFLOW frames are rate-limited to 10/s"
    rate = len(samples) / stream_s
    assert 550 < rate < 700, f"delivered {rate:.0f} samples/s"


def test_command_burst_each_answered(harness):
    with open_rig(harness.port) as rig:
        for i in range(60):
            assert rig.command(f"led {1000 + i}") == f"ok led_ms={1000 + i}"
            assert parse_kv(rig.command("info"))["led_ms"] == str(1000 + i)
            with pytest.raises(DeviceError) as exc:
                rig.command(f"nonsense{i}")
            assert exc.value.code == ErrorCode.UNKNOWN_COMMAND
            rig.set_rate(10 + i)
        # and while streaming at 200 Hz: commands answered, no sample lost (at 500 Hz a burst of
        # 140-byte info replies can take the link long enough to overflow the ring)
        rig.set_rate(200)
        rig.start(led_ms=50)
        samples = []
        for _ in range(30):
            samples += rig.read(timeout_s=0.0)
            assert parse_kv(rig.command("info"))["rate_hz"] == "200"
            with pytest.raises(DeviceError) as exc:
                rig.command("rate 100")
            assert exc.value.code == ErrorCode.BUSY
        stop = rig.stop()
        samples += rig.read(timeout_s=0.1)
    assert stop == {"samples": len(samples), "overflows": 0}
    assert np.all(_seq_diffs(samples) == 1)
    led = np.array([s.led for s in samples])
    assert led[:10].all() and not led[10:].any()  # 50 ms at 5 ms per sample


def test_line_too_long_and_bad_arguments(harness):
    with open_rig(harness.port) as rig:
        # Rig.command refuses lines over 40 characters itself; send one past that guard
        with pytest.raises(DeviceError) as exc:
            rig._command_raw(b"x" * 40 + b"\n", "x" * 40, None)
        assert exc.value.code == ErrorCode.LINE_TOO_LONG
        E = ErrorCode
        cases = [("x" * 39, E.UNKNOWN_COMMAND), ("rate 9", E.BAD_ARGUMENT),
                 ("rate 1001", E.BAD_ARGUMENT), ("rate 1e3", E.BAD_ARGUMENT),
                 ("led 0", E.BAD_ARGUMENT),
                 ("led 86400001", E.BAD_ARGUMENT), ("start -5", E.BAD_ARGUMENT)]
        for line, code in cases:
            with pytest.raises(DeviceError) as exc:
                rig.command(line)
            assert exc.value.code == code, line
        assert rig.command("rate   1000") == "ok rate_hz=1000 period_us=1000"
        assert rig.command("led 86400000") == "ok led_ms=86400000"
        assert rig.command("stop") == "ok stop samples=0 overflows=0"


def test_reopen_after_close(harness):
    for _ in range(3):
        rig = open_rig(harness.port)
        try:
            assert rig.hello, "the harness resets the MCU on open, like the UNO's DTR"
            kv = parse_kv(rig.hello.text)
            assert kv["proto"] == str(PROTOCOL_VERSION)
            assert kv["rate_hz"] == "100" and kv["led_pin"] == "7"
            rig.start()
            samples = _read_n(rig, 20, timeout_s=20)
            assert samples[0].seq == 0 and samples[0].led
        finally:
            rig.close()
    assert harness.proc is not None and harness.proc.poll() is None


def test_harness_stops_on_duration_signal_and_parent_exit(tmp_path):
    h = SimHarness(tmp_path / "a", speed=0, duration_s=0.5)
    h.start()
    # no host connected: simulated time stands still, so it waits; connect one
    with open_rig(h.port):
        assert wait_for(lambda: h.proc.poll() is not None, timeout_s=10)
    assert h.proc.returncode == 0
    assert "stopped (duration)" in h.stderr()
    h.stop()

    h = SimHarness(tmp_path / "b", speed=1)
    h.start()
    t0 = time.monotonic()
    assert h.stop() == 0 and time.monotonic() - t0 < 2
    assert "stopped (signal)" in h.stderr()

    # parent exit: a child python starts gf_sim and dies without cleaning up
    code = ("import subprocess,sys; p=subprocess.Popen(sys.argv[1:], stdout=subprocess.PIPE); "
            "print(p.pid, p.stdout.readline().decode().strip(), flush=True); "
            "import os; os._exit(0)")
    h = SimHarness(tmp_path / "c", speed=1)
    h.workdir.mkdir()
    out = subprocess.run([sys.executable, "-c", code, *h.argv()], capture_output=True, text=True,
                         timeout=20, check=True).stdout.split()
    pid = int(out[0])
    assert out[1] == "PTY"

    def gone() -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        # a zombie reparented to init counts as gone once reaped; check its state
        try:
            with open(f"/proc/{pid}/stat") as f:
                return f.read().split(")")[1].split()[0] == "Z"
        except OSError:
            return True

    ok = wait_for(gone, timeout_s=10)
    if not ok:
        os.kill(pid, signal.SIGKILL)
    assert ok, "gf_sim survived its parent"


def test_real_time_pacing_and_step_profile(tmp_path):
    """--speed 1 runs the MCU clock at wall-clock pace; --step holds each profile point."""
    t = np.array([0.0, 0.5, 1.0, 1.5])
    profile = write_profile(tmp_path / "steps.txt", t, np.array([1000, 2000, 3000, 4000]),
                            np.array([4000, 3000, 2000, 1000]))
    with SimHarness(tmp_path / "rt", speed=1, profile=profile, step=True) as h, \
            open_rig(h.port) as rig:
        rig.start()
        t0 = time.monotonic()
        samples = _read_n(rig, 150, timeout_s=30)
        wall_s = time.monotonic() - t0
        rig.stop()
    mcu_s = (_t_us(samples)[-1] - _t_us(samples)[0]) * 1e-6
    assert 0.8 < wall_s / mcu_s < 1.3, (wall_s, mcu_s)
    host_s = (samples[-1].t_host_ns - samples[0].t_host_ns) * 1e-9
    assert abs(host_s - mcu_s) < 0.3
    codes0 = {int(c) for c in expected_code(np.array([1000, 2000, 3000, 4000]))}
    codes1 = {int(c) for c in expected_code(np.array([4000, 3000, 2000, 1000]))}
    assert {s.adc0 for s in samples} <= codes0 and len({s.adc0 for s in samples}) >= 2
    assert {s.adc1 for s in samples} <= codes1
    assert all(expected_code(4000) - s.adc1 == s.adc0 - expected_code(1000) for s in samples)
