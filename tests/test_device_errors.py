"""rig.device: opening ports, clear errors with remedies, queue behaviour, context manager."""

from __future__ import annotations

import errno
import os
import threading
import time
import tty
from collections.abc import Callable

import numpy as np
import pytest
import serial
from helpers.protocol_suite import collect, seq_steps

from dataset.errors import UsageError
from rig import protocol as p
from rig.device import DeviceInfo, Rig
from rig.errors import (
    DeviceError,
    FirmwareMismatchError,
    PortNotFoundError,
    RigConnectionError,
    RigTimeoutError,
)
from rig.sim.firmware import VirtualFirmware

Make = Callable[..., VirtualFirmware]


def test_port_not_found() -> None:
    with pytest.raises(PortNotFoundError) as exc:
        Rig.open("/dev/ttyNOPE9")
    assert str(exc.value) == "no such port '/dev/ttyNOPE9'. Run 'rig ports' to list ports"
    assert exc.value.exit_code == 2
    assert isinstance(exc.value, ConnectionError)


def test_bad_url_is_usage_error() -> None:
    with pytest.raises(UsageError, match="bad port URL 'nope://x'"):
        Rig.open("nope://x")


def test_permission_denied_hint(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    dev = tmp_path / "ttyFAKE"
    dev.write_text("")

    def deny(url: str, **kw: object) -> None:
        raise serial.SerialException(errno.EACCES, f"could not open port {url}: Permission denied")

    monkeypatch.setattr(serial, "serial_for_url", deny)
    with pytest.raises(RigConnectionError) as exc:
        Rig.open(str(dev))
    msg = str(exc.value)
    assert "permission denied" in msg and "dialout" in msg and "rig ports" in msg
    assert exc.value.exit_code == 1


def test_busy_port(virtual_firmware: Make) -> None:
    fw = virtual_firmware()
    with Rig.open(fw.port), pytest.raises(RigConnectionError, match="busy"):
        Rig.open(fw.port)


def test_no_answer_says_flash(tmp_path) -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        t0 = time.monotonic()
        with pytest.raises(RigTimeoutError) as exc:
            Rig.open(os.ttyname(slave), boot_timeout_s=0.6, reply_timeout_s=0.2)
        assert time.monotonic() - t0 < 2.0
        assert "is the gripforce firmware flashed? Run 'rig flash'" in str(exc.value)
        # it retried `info` while waiting for the boot
        os.set_blocking(master, False)
        sent = os.read(master, 1000)
        assert sent.count(b"info\n") >= 2
    finally:
        os.close(master)
        os.close(slave)


def test_other_firmware_talking_text() -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    stop = threading.Event()

    def chatter() -> None:
        while not stop.is_set():
            try:
                os.write(master, b"Hello from some other sketch 123\r\n")
            except OSError:
                return
            time.sleep(0.02)

    th = threading.Thread(target=chatter, daemon=True)
    th.start()
    try:
        with pytest.raises(RigTimeoutError, match="another firmware or a wrong baud rate"):
            Rig.open(os.ttyname(slave), boot_timeout_s=0.5, reply_timeout_s=0.2)
    finally:
        stop.set()
        th.join()
        os.close(master)
        os.close(slave)


def test_loop_url_echo_is_not_a_device() -> None:
    with pytest.raises(RigTimeoutError):
        Rig.open("loop://", boot_timeout_s=0.3, reply_timeout_s=0.1)


class _Proto3(VirtualFirmware):
    def _info_text(self) -> str:
        return super()._info_text().replace("proto=2", "proto=3").replace("fw=1.1.0", "fw=3.0.0")


def test_wrong_protocol_version() -> None:
    with _Proto3(speed=0) as fw, pytest.raises(FirmwareMismatchError) as exc:
        Rig.open(fw.port)
    msg = str(exc.value)
    assert "protocol 3" in msg and "speaks protocol 2" in msg and "rig flash" in msg
    assert exc.value.exit_code == 2


def test_device_error_carries_code(virtual_firmware: Make) -> None:
    fw = virtual_firmware()
    with Rig.open(fw.port) as rig:
        with pytest.raises(DeviceError) as exc:
            rig.command("rate 5")
        assert exc.value.code == p.ErrorCode.BAD_ARGUMENT and exc.value.command == "rate 5"
        assert "BAD_ARGUMENT" in str(exc.value)
        with pytest.raises(UsageError, match="rate must be 10..1000 Hz, got 5000"):
            rig.set_rate(5000)
        with pytest.raises(UsageError, match="led_ms"):
            rig.start(led_ms=0)
        rig.start()
        with pytest.raises(DeviceError) as exc:
            rig.start()
        assert exc.value.code == p.ErrorCode.BUSY
        assert rig.is_streaming


def test_context_manager_stops_and_closes(virtual_firmware: Make) -> None:
    fw = virtual_firmware()
    with Rig.open(fw.port) as rig:
        rig.start()
        assert fw.is_streaming or collect(rig, n=1, timeout_s=5)
    assert not fw.is_streaming
    assert not rig.is_connected
    rig.close()  # idempotent
    rig.read(timeout_s=0.0)  # what was still queued
    with pytest.raises(RigConnectionError, match="is closed"):
        rig.read(timeout_s=1.0)
    assert "closed" in repr(rig)


def test_bounded_queue_back_pressure_never_drops(virtual_firmware: Make) -> None:
    """With a tiny queue the reader waits (back-pressure to the device), stop() still works."""
    fw = virtual_firmware()
    with Rig.open(fw.port, queue_size=10) as rig:
        rig.start()
        time.sleep(0.3)
        assert rig.pending <= 10
        got = collect(rig, n=2000, timeout_s=30)
        time.sleep(0.2)
        stop = rig.stop()  # its reply is behind a full queue: must not deadlock
        got += rig.read(timeout_s=0.0)
    assert stop == {"samples": len(got), "overflows": 0}
    assert np.all(seq_steps(got) == 1)


def test_read_max_samples_and_samples_iterator(virtual_firmware: Make) -> None:
    fw = virtual_firmware()
    with Rig.open(fw.port) as rig:
        rig.start()
        first = collect(rig, n=1, timeout_s=5)
        deadline = time.monotonic() + 10
        while rig.pending < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(rig.read(timeout_s=1.0, max_samples=3)) == 3
        assert 1 <= len(rig.read(timeout_s=1.0, max_samples=5)) <= 5
        it = rig.samples(timeout_s=1.0)
        s = [next(it) for _ in range(100)]
        assert np.all(seq_steps(s) == 1)
        assert s[0].t_host_ns >= first[0].t_host_ns
        rig.stop()
        rig.read(timeout_s=0.0)
        with pytest.raises(RigTimeoutError, match="no samples"):
            next(rig.samples(timeout_s=0.2))


def test_device_info_parse() -> None:
    text = ("gripforce fw=1.0.0 proto=1 rate_hz=100 led_ms=100000 led_pin=7 baud=115200 "
            "adc_bits=10 build=2026-12-14T03:00:00 future=thing")
    info = DeviceInfo.parse(text)
    assert info.firmware_version == "1.0.0" and info.protocol_version == 1
    assert info.baud == 115200 and info.build == "2026-12-14T03:00:00"
    assert info.fields["future"] == "thing" and not info.is_virtual
    assert info.max_rate_hz == pytest.approx(677.6, abs=0.1)
    bare = DeviceInfo.parse("gripforce")
    assert bare.protocol_version == -1 and bare.max_rate_hz == float("inf") or bare.baud == -1


def test_set_rate_and_led_update_info_cache(virtual_firmware: Make) -> None:
    fw = virtual_firmware()
    with Rig.open(fw.port) as rig:
        rig.set_rate(500)
        rig.set_led_ms(2500)
        assert rig.info_cache is not None
        assert rig.info_cache.rate_hz == 500 and rig.info_cache.led_ms == 2500
        assert rig.info_cache.fields["rate_hz"] == "500"
        assert rig.info() == rig.info_cache


class _EofSerial:
    """A port whose device vanished but which returns b"" instead of raising."""

    timeout = 0.05
    in_waiting = 0

    def __init__(self, data: bytes) -> None:
        self._data = data

    def read(self, n: int) -> bytes:
        out, self._data = self._data, b""
        return out

    def write(self, data: bytes) -> int:
        return len(data)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


def test_empty_reads_count_as_disconnect() -> None:
    wire = b"".join(p.encode_sample(p.Sample(i, 1000 * i, 1, 2, 1)) for i in range(5))
    rig = Rig(_EofSerial(wire), "fake://eof")  # type: ignore[arg-type]
    try:
        time.sleep(0.3)  # the reader has read the samples, then seen 50 instant empty reads
        assert not rig.is_connected
        got = rig.read(timeout_s=1.0)
        assert [s.seq for s in got] == [0, 1, 2, 3, 4]  # received samples first
        with pytest.raises(RigConnectionError, match="no data"):
            rig.read(timeout_s=1.0)
    finally:
        rig.close()
