"""The host side of the rig: open a port, talk to the firmware, receive samples.

``Rig.open(url)`` works with anything ``serial.serial_for_url`` opens: a real port
(``/dev/ttyACM0``), the pty of the virtual firmware, ``socket://host:port``, ``spy://...``.
A reader thread only moves bytes into the pure :class:`rig.protocol.Decoder` and puts samples
into a bounded queue; commands are sent one at a time and each waits for its answer (the UNO's
RX buffer is 64 bytes). Example::

    with Rig.open("/dev/ttyACM0") as rig:
        rig.start()
        for s in rig.samples():
            print(s.seq, s.t_mcu_us, s.adc0, s.adc1, s.led)
"""

from __future__ import annotations

import contextlib
import errno
import os
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import serial

from dataset.errors import UsageError
from rig import protocol as p
from rig.errors import (
    DeviceError,
    FirmwareMismatchError,
    PortNotFoundError,
    RigConnectionError,
    RigError,
    RigTimeoutError,
)

#: Expected reply prefix per command word (a late answer to an earlier, timed-out command
#: is recognised and skipped instead of being taken as this command's answer).
_REPLY_PREFIX = {
    "info": "gripforce",
    "start": "ok start",
    "stop": "ok stop",
    "rate": "ok rate_hz=",
    "led": "ok led_ms=",
}


@dataclass(frozen=True)
class TimedSample:
    """A :class:`rig.protocol.Sample` plus ``t_host_ns``: ``time.monotonic_ns()`` when its
    bytes were read from the port."""

    seq: int
    t_mcu_us: int
    adc0: int
    adc1: int
    flags: int
    t_host_ns: int

    @property
    def led(self) -> bool:
        """The LED was on during this sample."""
        return bool(self.flags & p.FLAG_LED)

    @property
    def overflow(self) -> bool:
        """The firmware's ring buffer overflowed before this sample."""
        return bool(self.flags & p.FLAG_OVERFLOW)


@dataclass(frozen=True)
class DeviceInfo:
    """The parsed ``info`` reply (or HELLO). ``fields`` holds every key=value word."""

    firmware_version: str
    protocol_version: int
    rate_hz: int
    led_ms: int
    led_pin: int
    baud: int
    build: str
    text: str
    fields: dict[str, str] = field(default_factory=dict)

    @classmethod
    def parse(cls, text: str) -> DeviceInfo:
        """Parse ``gripforce fw=... proto=... rate_hz=... ...``; missing numbers become -1."""
        kv = p.parse_kv(text)

        def num(key: str) -> int:
            try:
                return int(kv.get(key, "-1"))
            except ValueError:
                return -1

        return cls(firmware_version=kv.get("fw", ""), protocol_version=num("proto"),
                   rate_hz=num("rate_hz"), led_ms=num("led_ms"), led_pin=num("led_pin"),
                   baud=num("baud"), build=kv.get("build", ""), text=text, fields=kv)

    @property
    def is_virtual(self) -> bool:
        """The device is the Python virtual firmware."""
        return self.fields.get("sim") == "1"

    @property
    def max_rate_hz(self) -> float:
        """Samples/s the link can carry (17-byte frames, 10 bits a byte); inf if unlimited
        (``baud=0``, e.g. a pseudo-terminal)."""
        if self.baud <= 0:
            return float("inf")
        return self.baud / (10 * p.SAMPLE_FRAME_LEN)


@dataclass(frozen=True)
class DeviceEvent:
    """Something worth logging: ``kind`` is one of ``"overflow"`` (detail: code, message,
    dropped, total), ``"crc_error"`` (count), ``"junk"`` (bytes), ``"gap"`` (expected_seq,
    got_seq, missing), ``"unknown_frame"`` (type, len), ``"hello"`` (text: the device
    rebooted), ``"stale_reply"`` (text), ``"disconnect"`` (error)."""

    kind: str
    t_host_ns: int
    detail: dict[str, Any] = field(default_factory=dict)


def _open_serial(url: str, baud: int) -> serial.SerialBase:
    """serial_for_url with errors that say what to do."""
    is_path = "://" not in url
    if is_path and not os.path.exists(url):
        raise PortNotFoundError(f"no such port '{url}'. Run 'rig ports' to list ports")
    try:
        kwargs: dict[str, Any] = {"baudrate": baud, "timeout": 0.05, "write_timeout": 2.0}
        if is_path and os.name == "posix":
            kwargs["exclusive"] = True
        return serial.serial_for_url(url, **kwargs)
    except serial.SerialException as e:
        code = e.errno if isinstance(e.errno, int) else None
        text = str(e)
        if code == errno.ENOENT:
            raise PortNotFoundError(f"no such port '{url}'. Run 'rig ports' to list ports"
                                    ) from e
        if code in (errno.EACCES, errno.EPERM) or "ermission denied" in text:
            raise RigConnectionError(
                f"could not open '{url}': permission denied. Add yourself to the dialout group "
                "(sudo usermod -aG dialout $USER, then log in again) or run 'rig ports'") from e
        if code in (errno.EBUSY, errno.EAGAIN, errno.EWOULDBLOCK) or "exclusively lock" in text:
            raise RigConnectionError(
                f"could not open '{url}': the port is busy (another program has it open: "
                "rig record, a serial monitor, ModemManager). Close it and try again") from e
        raise RigConnectionError(f"could not open '{url}': {text}") from e
    except ValueError as e:
        raise UsageError(f"bad port URL '{url}': {e}") from e


class Rig:
    """A connection to a gripforce firmware (real or virtual). Use :meth:`open`."""

    def __init__(self, ser: serial.SerialBase, url: str, *, reply_timeout_s: float = 1.0,
                 queue_size: int = 100_000) -> None:
        if queue_size < 1:
            raise UsageError(f"queue_size must be >= 1, got {queue_size}")
        self._ser = ser
        self.url = url
        self.reply_timeout_s = float(reply_timeout_s)
        self.queue_size = int(queue_size)
        self.info_cache: DeviceInfo | None = None
        self._decoder = p.Decoder()
        self._cond = threading.Condition()
        self._samples: deque[TimedSample] = deque()
        self._replies: deque[p.Reply | p.ErrorFrame | p.Hello] = deque()
        self._events: deque[DeviceEvent] = deque(maxlen=100_000)
        self._unbounded = 0  # >0 while a stop/close must not block on a full queue
        self._lost: BaseException | None = None
        self._lost_raised = False
        self._closing = False
        self._streaming = False
        self._cmd_lock = threading.Lock()
        self._write_lock = threading.Lock()
        self.hello: p.Hello | None = None
        self.open_stats = p.DecoderStats()
        self._reader = threading.Thread(target=self._read_loop, name=f"rig-reader {url}",
                                        daemon=True)
        self._reader.start()

    # ------------------------------------------------------------------ opening

    @classmethod
    def open(cls, url: str, *, baud: int = 115200, boot_timeout_s: float = 3.0,
             reply_timeout_s: float = 1.0, queue_size: int = 100_000) -> Rig:
        """Open ``url``, wait for the firmware (HELLO or an ``info`` answer) and check it.

        The UNO resets when the port opens (DTR) and its bootloader ignores the first ~1.5 s,
        so ``info`` is retried until ``boot_timeout_s``. A device found streaming (e.g. left
        running by a crashed host) is stopped. Raises PortNotFoundError, RigConnectionError
        (permission, busy), RigTimeoutError (no answer), FirmwareMismatchError.
        """
        ser = _open_serial(url, baud)
        rig = cls(ser, url, reply_timeout_s=reply_timeout_s, queue_size=queue_size)
        ok = False
        try:
            rig._handshake(boot_timeout_s)
            ok = True
        finally:
            if not ok:
                rig.close()
        return rig

    def _handshake(self, boot_timeout_s: float) -> None:
        deadline = time.monotonic() + boot_timeout_s
        # a newline ends any partial line an earlier session left in the firmware's buffer
        self._write(b"\n")
        info: DeviceInfo | None = None
        with self._cmd_lock:
            while info is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._write(p.encode_command("info"))
                wait_until = time.monotonic() + min(self.reply_timeout_s, left)
                while time.monotonic() < wait_until:
                    frame = self._wait_reply(wait_until - time.monotonic())
                    if frame is None:
                        break
                    if isinstance(frame, p.Hello):
                        # just booted: our earlier `info` went to the bootloader; ask again
                        if not frame.text.startswith("gripforce"):
                            self._mismatch(frame.text)
                        break
                    if isinstance(frame, p.Reply) and frame.text.startswith("gripforce"):
                        info = DeviceInfo.parse(frame.text)
                        break
                    self._event("stale_reply", {"text": _frame_text(frame)})
        if info is None:
            self._raise_if_lost()
            st = self._decoder.stats
            if st.bytes_in and not st.frames:
                raise RigTimeoutError(
                    f"'{self.url}' sent {st.bytes_in} bytes but no gripforce frame within "
                    f"{boot_timeout_s:g} s: another firmware or a wrong baud rate? Flash the "
                    "gripforce firmware with 'rig flash'")
            raise RigTimeoutError(
                f"no answer from '{self.url}' within {boot_timeout_s:g} s: is the gripforce "
                "firmware flashed? Run 'rig flash' (or 'rig ports' to check the port)")
        if info.protocol_version not in p.SUPPORTED_PROTOCOL_VERSIONS:
            self._mismatch(info.text)
        self.info_cache = info
        # the device may still stream for an earlier host that died without `stop` (a pty or
        # a board without the DTR reset): stop is idempotent, so always send it, then drop
        # whatever that old stream sent
        self.stop()
        with self._cond:
            self._samples.clear()
            self._decoder.reset_sequence()
            # counters and events start now: boot noise (bootloader bytes, an old stream, the
            # duplicate info answers) is not the business of whoever uses this Rig
            self.open_stats = self._decoder.stats.copy()
            self._decoder.stats = p.DecoderStats()
            self._decoder.take_events()
            self._events = deque((e for e in self._events if e.kind == "hello"),
                                 maxlen=self._events.maxlen)

    def _mismatch(self, text: str) -> None:
        kv = p.parse_kv(text)
        raise FirmwareMismatchError(
            f"'{self.url}' runs firmware {kv.get('fw', '?')} speaking protocol "
            f"{kv.get('proto', '?')!s}, this host speaks protocol {p.PROTOCOL_VERSION}: flash "
            f"the matching firmware with 'rig flash' (device said: {text[:60]!r})")

    # ------------------------------------------------------------------ reader thread

    def _read_loop(self) -> None:
        ser = self._ser
        timeout_s = ser.timeout if isinstance(ser.timeout, (int, float)) else 0.05
        fast_empty = 0
        try:
            while not self._closing:
                try:
                    n = ser.in_waiting
                except (OSError, serial.SerialException, AttributeError, TypeError):
                    n = 0
                t_read = time.monotonic()
                data = ser.read(min(max(n, 1), 65536))
                if not data:
                    # A vanished device may read as "ready, but no data" without an exception
                    # (pyserial raises for that on POSIX; other backends return b"" at once):
                    # many empty reads much faster than the read timeout mean end of file.
                    if time.monotonic() - t_read < 0.2 * timeout_s:
                        fast_empty += 1
                        if fast_empty >= 50:
                            raise RigConnectionError("the port keeps returning no data (EOF)")
                    else:
                        fast_empty = 0
                    continue
                fast_empty = 0
                self._dispatch(data, time.monotonic_ns())
        except Exception as e:  # the port failed: the device is gone
            if not self._closing:
                with self._cond:
                    self._lost = e
                    self._events.append(DeviceEvent("disconnect", time.monotonic_ns(),
                                                    {"error": str(e)}))
                    self._cond.notify_all()

    def _dispatch(self, data: bytes, t_ns: int) -> None:
        with self._cond:  # decode under the lock so `stats` snapshots are consistent
            frames = self._decoder.feed(data)
            for ev in self._decoder.take_events():
                self._events.append(DeviceEvent(ev.kind, t_ns, dict(ev.detail)))
            for f in frames:
                if isinstance(f, p.Sample):
                    while (len(self._samples) >= self.queue_size and not self._unbounded
                           and not self._closing):
                        # back-pressure: wake the consumer, wait for room (never drop a sample)
                        self._cond.notify_all()
                        self._cond.wait(0.1)
                    self._samples.append(TimedSample(f.seq, f.t_mcu_us, f.adc0, f.adc1,
                                                     f.flags, t_ns))
                elif isinstance(f, p.ErrorFrame) and f.code == p.ErrorCode.OVERFLOW:
                    kv = p.parse_kv(f.message)
                    self._events.append(DeviceEvent("overflow", t_ns, {
                        "code": f.code, "message": f.message,
                        "dropped": _int(kv.get("dropped")), "total": _int(kv.get("total"))}))
                else:
                    if isinstance(f, p.Hello):
                        self.hello = f
                        self._events.append(DeviceEvent("hello", t_ns, {"text": f.text}))
                    self._replies.append(f)
            self._cond.notify_all()

    def _event(self, kind: str, detail: dict[str, Any]) -> None:
        with self._cond:
            self._events.append(DeviceEvent(kind, time.monotonic_ns(), detail))

    # ------------------------------------------------------------------ commands

    def _write(self, data: bytes) -> None:
        self._raise_if_lost()
        try:
            with self._write_lock:
                self._ser.write(data)
                self._ser.flush()
        except (OSError, serial.SerialException) as e:
            raise RigConnectionError(
                f"lost the connection to '{self.url}' while writing ({e}): the device was "
                "unplugged or reset. Reconnect and open it again") from e

    def _wait_reply(self, timeout_s: float) -> p.Reply | p.ErrorFrame | p.Hello | None:
        deadline = time.monotonic() + max(timeout_s, 0.0)
        with self._cond:
            while not self._replies:
                if self._lost is not None:
                    return None
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            return self._replies.popleft()

    def command(self, line: str, *, timeout_s: float | None = None) -> str:
        """Send one command line and return its reply text.

        Raises DeviceError on an error frame, RigTimeoutError if nothing answers within
        ``timeout_s`` (default ``reply_timeout_s``), RigConnectionError if the device is gone.
        """
        # no length check here: the firmware answers LINE_TOO_LONG itself
        return self._command_raw(p.encode_command(line), line, timeout_s)

    def _command_raw(self, data: bytes, line: str, timeout_s: float | None) -> str:
        words = line.split()
        expect = _REPLY_PREFIX.get(words[0]) if words else None
        timeout = self.reply_timeout_s if timeout_s is None else float(timeout_s)
        with self._cmd_lock:
            self._raise_if_lost()
            with self._cond:
                for f in self._replies:
                    if isinstance(f, p.Reply) and f.text.startswith("gripforce"):
                        continue  # a duplicate info answer from the boot handshake
                    self._events.append(DeviceEvent("stale_reply", time.monotonic_ns(),
                                                    {"text": _frame_text(f)}))
                self._replies.clear()
            self._write(data)
            deadline = time.monotonic() + timeout
            while True:
                frame = self._wait_reply(deadline - time.monotonic())
                if frame is None:
                    self._raise_if_lost(during=line)
                    raise RigTimeoutError(
                        f"no answer to {line!r} from '{self.url}' within {timeout:g} s: the "
                        "device stalled or reset. Check the cable and open the port again")
                if isinstance(frame, p.ErrorFrame):
                    raise DeviceError(frame.code, f"{frame.name}: {frame.message}", line)
                if isinstance(frame, p.Hello):
                    # the device rebooted under us: this command was lost
                    raise RigConnectionError(
                        f"'{self.url}' rebooted while waiting for {line!r} (power or reset "
                        "problem?). Open the port again")
                if expect is not None and not frame.text.startswith(expect):
                    if not frame.text.startswith("gripforce"):
                        self._event("stale_reply", {"text": frame.text})
                    continue
                return frame.text

    def info(self) -> DeviceInfo:
        """Ask the device who it is."""
        info = DeviceInfo.parse(self.command("info"))
        self.info_cache = info
        return info

    def start(self, led_ms: int | None = None, session_id: int | None = None) -> dict[str, str]:
        """Start streaming; the LED is on for ``led_ms`` (default: the device's `led` value).

        With ``session_id`` (0..4294967295, needs ``led_ms`` and protocol 2) the LED plays the
        coded sync schedule of that session (dataset/synccode.py); without it the single pulse.
        Returns the start reply's keys (``rate_hz``, ``led_ms``, ``period_us``, ``sync``, ...).
        """
        if led_ms is not None and not 1 <= int(led_ms) <= 86_400_000:
            raise UsageError(f"led_ms must be 1..86400000 ms, got {led_ms}")
        line = "start" if led_ms is None else f"start {int(led_ms)}"
        if session_id is not None:
            if led_ms is None:
                raise UsageError("a coded start needs led_ms as well as the session id")
            if not 0 <= int(session_id) <= 0xFFFFFFFF:
                raise UsageError(f"session_id must be 0..4294967295, got {session_id}")
            proto = self.info_cache.protocol_version if self.info_cache else p.PROTOCOL_VERSION
            if proto < p.CODED_SYNC_VERSION:
                raise UsageError(
                    f"'{self.url}' speaks protocol {proto}, which has no coded sync: flash the "
                    "current firmware with 'rig flash', or record with --sync pulse")
            line += f" {int(session_id)}"
        with self._cond:
            self._unbounded = 0
        try:
            reply = self.command(line)
        except RigTimeoutError:
            # On a noisy link the reply itself may be what was lost (a bad CRC): samples
            # arriving now say that the stream started all the same.
            if not self._samples_arrive(max(0.5, self.reply_timeout_s)):
                raise
            self._event("start_reply_lost", {"command": line})
            reply = f"ok start reply_lost=1 sync={'pulse' if session_id is None else 'coded'}"
        self._streaming = True
        kv = p.parse_kv(reply)
        kv.setdefault("sync", "pulse")  # protocol 1 replies do not say
        return kv

    def _samples_arrive(self, timeout_s: float) -> bool:
        """Whether samples are (or come within ``timeout_s``) in the queue."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._samples:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def stop(self) -> dict[str, int]:
        """Stop streaming. Returns ``{"samples": N, "overflows": M}`` of that stream.

        Samples sent before the stop reply stay readable with :meth:`read`."""
        with self._cond:
            self._unbounded += 1  # the reply is behind the samples: let them all in
            self._cond.notify_all()
        try:
            text = self.command("stop")
        finally:
            with self._cond:
                self._unbounded -= 1
        self._streaming = False
        kv = p.parse_kv(text)
        return {"samples": _int(kv.get("samples")), "overflows": _int(kv.get("overflows"))}

    def set_rate(self, hz: int) -> None:
        """Sample rate, 10..1000 Hz (only while stopped)."""
        if not 10 <= int(hz) <= 1000:
            raise UsageError(f"rate must be 10..1000 Hz, got {hz}")
        self.command(f"rate {int(hz)}")
        if self.info_cache is not None:
            self.info_cache = _replace_info(self.info_cache, rate_hz=int(hz))

    def set_led_ms(self, ms: int) -> None:
        """Default LED on-time for the next start, 1..86400000 ms."""
        if not 1 <= int(ms) <= 86_400_000:
            raise UsageError(f"led_ms must be 1..86400000 ms, got {ms}")
        self.command(f"led {int(ms)}")
        if self.info_cache is not None:
            self.info_cache = _replace_info(self.info_cache, led_ms=int(ms))

    # ------------------------------------------------------------------ samples

    def read(self, timeout_s: float = 0.1, max_samples: int | None = None) -> list[TimedSample]:
        """Samples received so far (waits up to ``timeout_s`` for the first one; may return
        an empty list). When the device is lost, the samples already received are returned
        first, then the next call raises RigConnectionError."""
        deadline = time.monotonic() + max(timeout_s, 0.0)
        with self._cond:
            while not self._samples:
                if self._lost is not None:
                    self._lost_raised = True
                    raise self._lost_error()
                if self._closing:
                    raise RigConnectionError(f"'{self.url}' is closed: open it again")
                left = deadline - time.monotonic()
                if left <= 0:
                    return []
                self._cond.wait(left)
            n = len(self._samples) if max_samples is None else min(max_samples,
                                                                    len(self._samples))
            out = [self._samples.popleft() for _ in range(n)]
            self._cond.notify_all()
            return out

    def samples(self, timeout_s: float = 1.0) -> Iterator[TimedSample]:
        """Iterate over samples as they come. Raises RigTimeoutError if none arrives within
        ``timeout_s``, RigConnectionError when the device is lost (after the last sample)."""
        while True:
            batch = self.read(timeout_s)
            if not batch:
                raise RigTimeoutError(
                    f"no samples from '{self.url}' for {timeout_s:g} s: is the stream started "
                    "(start()) and the device still connected?")
            yield from batch

    @property
    def pending(self) -> int:
        """Samples received and not read yet."""
        with self._cond:
            return len(self._samples)

    @property
    def stats(self) -> p.DecoderStats:
        """A snapshot of the decoder counters (frames, crc_errors, junk_bytes, seq_gaps ...),
        counted from the end of :meth:`open` (the handshake's are in ``open_stats``)."""
        with self._cond:
            return self._decoder.stats.copy()

    def poll_events(self) -> list[DeviceEvent]:
        """Events since the last call, oldest first."""
        with self._cond:
            for ev in self._decoder.take_events():
                self._events.append(DeviceEvent(ev.kind, time.monotonic_ns(), dict(ev.detail)))
            out = list(self._events)
            self._events.clear()
            return out

    @property
    def is_streaming(self) -> bool:
        """A stream was started and not stopped by this host."""
        return self._streaming

    @property
    def is_connected(self) -> bool:
        """The port is open and has not failed."""
        return self._lost is None and not self._closing

    # ------------------------------------------------------------------ errors, closing

    def _lost_error(self) -> RigConnectionError:
        return RigConnectionError(
            f"lost the connection to '{self.url}' ({self._lost}): the device was unplugged or "
            "reset. Samples received before were kept; reconnect and start again")

    def _raise_if_lost(self, during: str | None = None) -> None:
        if self._lost is not None:
            err = self._lost_error()
            if during:
                err = RigConnectionError(f"{err} (while waiting for {during!r})")
            raise err from self._lost

    def close(self) -> None:
        """Stop the stream if this host started it, end the reader and close the port."""
        if self._closing:
            return
        try:
            if self._streaming and self._lost is None:
                with contextlib.suppress(RigError):
                    self.stop()
        finally:
            with self._cond:
                self._closing = True
                self._cond.notify_all()
            cancel = getattr(self._ser, "cancel_read", None)
            if cancel is not None:
                with contextlib.suppress(OSError, serial.SerialException):
                    cancel()
            if self._reader is not threading.current_thread():
                self._reader.join(timeout=2.0)
            with contextlib.suppress(OSError, serial.SerialException):
                self._ser.close()

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "lost" if self._lost else ("closed" if self._closing else "open")
        return f"<Rig {self.url!r} {state}{' streaming' if self._streaming else ''}>"


def _frame_text(f: p.Reply | p.ErrorFrame | p.Hello) -> str:
    if isinstance(f, p.ErrorFrame):
        return f"error {f.code}: {f.message}"
    return f.text


def _int(v: str | None) -> int:
    try:
        return int(v) if v is not None else -1
    except ValueError:
        return -1


def _replace_info(info: DeviceInfo, **changes: int) -> DeviceInfo:
    from dataclasses import replace

    fields = dict(info.fields)
    for k, v in changes.items():
        fields[k] = str(v)
    return replace(info, fields=fields, **changes)
