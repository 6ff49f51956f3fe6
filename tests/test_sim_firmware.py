"""The virtual firmware beyond the shared suite: clock, truth log, faults, real-time mode."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from helpers.protocol_suite import RawLink, answers, collect, seq_steps, t_mcu_unwrapped

from rig import protocol as p
from rig.device import Rig, TimedSample
from rig.errors import RigConnectionError, RigTimeoutError
from rig.sim.firmware import FaultConfig, VirtualFirmware, period_us_for
from rig.sim.fsr import FSRParams, FSRSensor
from rig.sim.profiles import ManualProfile, TabulatedProfile

Make = Callable[..., VirtualFirmware]


def _stream(rig: Rig, *, mcu_span_s: float, rate_hz: int = 100, led_ms: int | None = None
            ) -> tuple[list[TimedSample], dict[str, int]]:
    rig.set_rate(rate_hz)
    rig.start(led_ms=led_ms)
    got = collect(rig, mcu_span_s=mcu_span_s, timeout_s=60)
    stop = rig.stop()
    return got + rig.read(timeout_s=0.0), stop


def test_60_s_at_100_hz_no_gaps_fast(virtual_firmware: Make) -> None:
    """Required by the issue: 0 gaps over 60 s of simulated streaming, in well under 5 s."""
    fw = virtual_firmware(seed=3, clock_ppm=-180.0, t_mcu0_us=123_456)
    t0 = time.monotonic()
    with Rig.open(fw.port) as rig:
        got, stop = _stream(rig, mcu_span_s=60.0, led_ms=100_000)
        stats = rig.stats
    wall = time.monotonic() - t0
    assert wall < 5.0, f"60 s of simulated streaming took {wall:.1f} s"
    assert len(got) >= 6000 and stop == {"samples": len(got), "overflows": 0}
    assert np.all(seq_steps(got) == 1)
    assert stats.seq_gaps == 0 and stats.samples_missing == 0 and stats.crc_errors == 0
    # what arrived is exactly what the firmware logged as sent
    tr = fw.truth
    assert len(tr) == len(got)
    np.testing.assert_array_equal(tr.seq, [s.seq for s in got])
    np.testing.assert_array_equal(tr.counts, [[s.adc0, s.adc1] for s in got])
    np.testing.assert_array_equal(tr.t_mcu_us % 2**32, [s.t_mcu_us for s in got])
    assert tr.led.all() and all(s.led for s in got)


def test_mcu_clock_formula_and_adc_gap(virtual_firmware: Make) -> None:
    """t_mcu_us = round(t_mcu0 + t_true * 1e6 * (1 + ppm 1e-6)); A1 is read 110 us after A0."""
    ppm = 400.0
    t = np.array([0.0, 100.0])
    ramp = TabulatedProfile(t, np.stack([t * 0.1, t * 0.1], axis=1))  # 0.1 N/s on both
    fw = virtual_firmware(ramp, clock_ppm=ppm, t_mcu0_us=2**32 - 3_000_000)  # wraps at ~3 s
    with Rig.open(fw.port) as rig:
        got, _ = _stream(rig, mcu_span_s=10.0, rate_hz=250)
    tr = fw.truth
    expect = np.round(fw.t_mcu0_us + tr.t_true_s * 1e6 * (1 + ppm * 1e-6)).astype(np.int64)
    np.testing.assert_array_equal(tr.t_mcu_us, expect)
    assert period_us_for(250) == 4000
    assert np.all(np.diff(tr.t_mcu_us) == 4000)
    # the 32-bit wire value wrapped; unwrapping it gives the truth back
    raw = np.array([s.t_mcu_us for s in got])
    assert np.any(np.diff(raw) < 0)
    np.testing.assert_array_equal(t_mcu_unwrapped(got), tr.t_mcu_us)
    # right force taken 110 us (MCU) after the left one
    dt_true = (tr.force_N[:, 1] - tr.force_N[:, 0]) / 0.1
    np.testing.assert_allclose(dt_true, 110e-6 / (1 + ppm * 1e-6), rtol=1e-6, atol=1e-9)


def test_deterministic_at_speed_0(virtual_firmware: Make) -> None:
    runs = []
    for _ in range(2):
        fw = virtual_firmware(seed=5)
        with Rig.open(fw.port) as rig:
            _stream(rig, mcu_span_s=5.0)
        runs.append(fw.truth)
    a, b = runs
    n = min(len(a), len(b))
    np.testing.assert_array_equal(a.counts[:n], b.counts[:n])
    np.testing.assert_array_equal(a.t_mcu_us[:n], b.t_mcu_us[:n])
    np.testing.assert_array_equal(a.force_N[:n], b.force_N[:n])
    assert a.counts.std() > 10  # the built-in profile moves


def test_corruption_counters_exact(virtual_firmware: Make) -> None:
    """Injected byte corruption: no corrupted sample accepted; gaps and missing counts exact."""
    fw = virtual_firmware(seed=9, faults=FaultConfig(corrupt_rate=0.003))
    with Rig.open(fw.port) as rig:
        rig.set_rate(200)
        rig.start()
        got = collect(rig, mcu_span_s=30.0, timeout_s=60)
        stop = rig.stop()
        got += rig.read(timeout_s=0.0)
        stats = rig.stats
        events = rig.poll_events()
    tr = fw.truth
    bad = tr.corrupted
    assert 100 < bad.sum() < 0.2 * len(tr), bad.sum()
    assert fw.stats.frames_corrupted == bad.sum()
    # exactly the uncorrupted frames arrive, bit for bit
    assert [s.seq for s in got] == list(tr.seq[~bad])
    np.testing.assert_array_equal([[s.adc0, s.adc1] for s in got], tr.counts[~bad])
    assert stop["samples"] == len(tr)
    # runs of corrupted frames followed by a good one are the gaps
    last_good = np.flatnonzero(~bad).max()
    inner = bad[: last_good + 1]
    runs = int(np.sum(inner[1:] & ~inner[:-1]) + inner[0])
    assert stats.seq_gaps == runs
    assert stats.samples_missing == int(inner.sum())
    # a hit on the sync bytes (2 of 17), the length or the type byte can make the header
    # impossible (junk, no CRC check): most corrupted frames still count as CRC errors
    assert 0.7 * bad.sum() <= stats.crc_errors
    assert stats.crc_errors <= fw.stats.bytes_corrupted + 5
    gaps = [e for e in events if e.kind == "gap"]
    assert len(gaps) == runs and sum(e.detail["missing"] for e in gaps) == inner.sum()
    assert any(e.kind == "crc_error" for e in events) and any(e.kind == "junk" for e in events)
    # the gaps are where the truth says
    steps = seq_steps(got)
    assert int((steps - 1).sum()) == inner.sum()


def test_disconnect_keeps_samples_already_read(virtual_firmware: Make) -> None:
    fw = virtual_firmware(seed=2, faults=FaultConfig(disconnect_at_s=20.0))
    rig = Rig.open(fw.port)
    try:
        rig.start()
        got: list[TimedSample] = []
        with pytest.raises(RigConnectionError, match="lost the connection"):
            while True:
                got += rig.read(timeout_s=1.0)
        assert fw.disconnected
        # every sample the host had received came out before the error, in order, no gap
        # (bytes still in the kernel's pty buffer are lost, as with a pulled cable)
        assert len(got) == rig.stats.samples > 200
        assert np.all(seq_steps(got) == 1)
        tr = fw.truth
        assert [s.seq for s in got] == list(tr.seq[: len(got)])
        assert tr.t_true_s[-1] < 20.0
        # and the error sticks: reads and commands keep failing clearly
        with pytest.raises(RigConnectionError):
            rig.read(timeout_s=0.1)
        with pytest.raises(RigConnectionError, match="unplugged"):
            rig.info()
        assert any(e.kind == "disconnect" for e in rig.poll_events())
        assert not rig.is_connected
    finally:
        rig.close()  # no error when closing a lost port


def test_disconnect_while_idle(virtual_firmware: Make) -> None:
    fw = virtual_firmware()
    with Rig.open(fw.port) as rig:
        fw.disconnect()
        with pytest.raises(RigConnectionError):
            for _ in range(50):
                rig.info()
                time.sleep(0.02)


def test_stall_then_resume(virtual_firmware: Make) -> None:
    fw = virtual_firmware(faults=FaultConfig(stall_at_s=5.0, stall_s=2.0))
    with Rig.open(fw.port) as rig:
        rig.start()
        got: list[TimedSample] = []
        with pytest.raises(RigTimeoutError, match="no samples"):
            for s in rig.samples(timeout_s=1.0):
                got.append(s)
        assert 400 <= len(got) <= 520  # 5 s at 100 Hz, then nothing
        got += collect(rig, n=200, timeout_s=10)
        rig.stop()
    assert np.all(seq_steps(got) == 1)  # speed 0: a stall delays, never drops


def test_inject_stall_times_out_command_then_recovers(virtual_firmware: Make) -> None:
    fw = virtual_firmware()
    with Rig.open(fw.port) as rig:
        fw.inject(stall_s=0.6)
        with pytest.raises(RigTimeoutError, match="no answer to 'led 1234'"):
            rig.command("led 1234", timeout_s=0.2)
        time.sleep(0.6)
        # the late `ok led_ms=1234` is recognised as stale, not taken as the answer to `rate`
        assert rig.command("rate 50").startswith("ok rate_hz=50")
        assert rig.info().led_ms == 1234
        assert any(e.kind == "stale_reply" for e in rig.poll_events())


def test_set_force_override(virtual_firmware: Make) -> None:
    quiet = FSRParams(noise_counts=0, hysteresis=0, creep=0, spread=0)
    fw = virtual_firmware(ManualProfile(1.0, 1.0), fsr_left=FSRSensor(quiet),
                          fsr_right=FSRSensor(quiet))
    with Rig.open(fw.port) as rig:
        fw.set_force(5.0, 12.0)
        got, _ = _stream(rig, mcu_span_s=0.5)
        fw.clear_force()
        got2, _ = _stream(rig, mcu_span_s=0.5)
    ideal = FSRSensor(quiet).ideal_counts([5.0, 12.0, 1.0])
    assert {(s.adc0, s.adc1) for s in got} == {(round(ideal[0]), round(ideal[1]))}
    assert {(s.adc0, s.adc1) for s in got2} == {(round(ideal[2]), round(ideal[2]))}
    np.testing.assert_array_equal(fw.truth.force_N[: len(got)], [[5.0, 12.0]] * len(got))


def _answers_after(link: RawLink, data: bytes, n: int, timeout_s: float = 5.0) -> list[p.Frame]:
    """Write ``data``; collect answers until ``n`` of them (then 0.2 s more for extras)."""
    link.ser.write(data)
    got: list[p.Frame] = []
    end = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < end:
        got += answers(link.read_frames(0.05))
    return got + answers(link.read_frames(0.2))


def test_line_handling_blank_lines_and_cr(virtual_firmware: Make) -> None:
    fw = virtual_firmware()
    link = RawLink(fw.port)
    try:
        got = _answers_after(link, b"\n\r\n   \ninfo\n", 1)
        assert len(got) == 1, "blank lines get no answer"
        assert isinstance(got[0], p.Reply) and got[0].text.startswith("gripforce")
        got = _answers_after(link, b"ra\rte 20\r\n", 1)
        assert [f.text for f in got] == ["ok rate_hz=20 period_us=50000"]  # type: ignore
        got = _answers_after(link, b"x" * 100 + b"\ninfo\n", 2)
        assert len(got) == 2
        assert isinstance(got[0], p.ErrorFrame) and got[0].code == p.ErrorCode.LINE_TOO_LONG
        assert isinstance(got[1], p.Reply) and got[1].text.startswith("gripforce")
    finally:
        link.close()


def test_hello_on_boot(virtual_firmware: Make) -> None:
    fw = VirtualFirmware(speed=0)
    try:
        import serial

        # open the pty before the firmware thread writes its HELLO
        fw_port = fw.start()
        ser = serial.serial_for_url(fw_port, timeout=0.2)
        dec = p.Decoder()
        # pyserial flushes input on open, so the HELLO may be gone: ask for the same text
        frames = dec.feed(ser.read(400))
        ser.write(b"info\n")
        end = time.monotonic() + 5
        while not any(isinstance(f, p.Reply) for f in frames) and time.monotonic() < end:
            frames += dec.feed(ser.read(400))
        texts = [f.text for f in frames if isinstance(f, (p.Hello, p.Reply))]
        assert texts and all(t == fw.info_text() for t in texts)
        assert "sim=1" in texts[0] and "proto=2" in texts[0]
        ser.close()
    finally:
        fw.stop()


def test_realtime_pacing(virtual_firmware: Make) -> None:
    """speed=1: samples come at the sample rate of the wall clock (the MCU clock's ppm error
    is checked exactly against the truth in test_mcu_clock_formula_and_adc_gap)."""
    fw = virtual_firmware(speed=1.0, clock_ppm=20_000.0)
    with Rig.open(fw.port) as rig:
        rig.start()
        t0 = time.monotonic()
        got = collect(rig, n=151, timeout_s=10)
        wall = time.monotonic() - t0
        rig.stop()
    assert 1.2 < wall < 5.0  # not faster than real time (slower only on a loaded machine)
    t_host = np.array([s.t_host_ns for s in got]) * 1e-9
    tr = fw.truth
    # each sample reaches the host shortly after its true tick time (true time = wall time)
    lag = (t_host - t_host[0]) - (tr.t_true_s[: len(got)] - tr.t_true_s[0])
    # the smallest lag (least disturbed by host scheduling) stays put: a wrong speed would
    # drift by 0.5 s or more over these 1.5 s
    third = len(lag) // 3
    assert abs(lag[-third:].min() - lag[:third].min()) < 0.15
    assert np.all(np.diff(t_mcu_unwrapped(got)) == 10_000)


def test_realtime_overflow_when_host_does_not_read(virtual_firmware: Make) -> None:
    """speed=1 and a host that stops reading: the ring overflows and the firmware says so."""
    fw = virtual_firmware(speed=1.0, ring_size=32)
    with Rig.open(fw.port, queue_size=50) as rig:
        rig.set_rate(1000)
        rig.start()
        # the reader blocks at 50 queued; the pty fills (20..70 kB); then the ring overflows
        deadline = time.monotonic() + 15
        while fw.stats.samples_dropped < 300 and time.monotonic() < deadline:
            time.sleep(0.05)
        # says which step failed if the ring did not overflow in time (seen once, not repeated)
        assert fw.stats.samples_dropped >= 300, (
            f"no overflow within 15 s: {fw.stats}, {len(rig.read(timeout_s=0.0))} queued")
        got = rig.read(timeout_s=0.0)
        got += collect(rig, n=500, timeout_s=10)
        stop = rig.stop()
        got += rig.read(timeout_s=0.0)
        events = rig.poll_events()
        stats = rig.stats
    steps = seq_steps(got)
    missing = int((steps - 1).sum())
    assert missing >= 300
    assert stop["samples"] == len(got)
    # samples dropped after the last one sent show in the stop reply only (no gap follows)
    assert missing <= stop["overflows"]
    assert stats.samples_missing == missing
    gap_after = np.flatnonzero(steps != 1) + 1
    assert all(got[i].overflow for i in gap_after)
    assert stats.overflow_flags == len(gap_after)
    over = [e for e in events if e.kind == "overflow"]
    assert over and np.array_equal(np.cumsum([e.detail["dropped"] for e in over]),
                                   [e.detail["total"] for e in over])
    assert fw.stats.samples_dropped == stop["overflows"]


def test_faultconfig_and_args_validated() -> None:
    with pytest.raises(ValueError, match="corrupt_rate"):
        FaultConfig(corrupt_rate=2.0)
    with pytest.raises(ValueError, match="rate_hz"):
        VirtualFirmware(rate_hz=5)
    with pytest.raises(ValueError, match="speed"):
        VirtualFirmware(speed=-1)


def test_context_manager_and_stop_closes_port(virtual_firmware: Callable[..., Any]) -> None:
    with VirtualFirmware(speed=0) as fw:
        port = fw.port
        with Rig.open(port) as rig:
            rig.start()
            collect(rig, n=10, timeout_s=5)
        assert not fw.is_streaming  # Rig.__exit__ stopped the stream
    assert fw.error is None
    with pytest.raises(RigConnectionError):
        Rig.open(port, boot_timeout_s=0.5)
