"""A Python virtual firmware speaking the gripforce wire protocol on a pseudo-terminal.

It behaves like the UNO firmware (docs/PROTOCOL.md) closely enough for the host code and the
protocol test suite not to know the difference: a HELLO after "boot", one reply or error per
command line, samples on a timer of its own MCU clock (with a ppm error), A1 converted a little
after A0, the LED flag, a ring buffer that overflows honestly when the host does not read (in
real-time mode), and fault injection (corrupted bytes, a stall, a disconnect).

Timing modes (``speed``):
- ``speed > 0``: true time runs at ``speed`` x wall time (1 = real time);
- ``speed == 0``: as fast as the host reads. While streaming, true time jumps from tick to tick
  as soon as there is room in the output (back-pressure: samples are never dropped); while
  stopped it stands still, so a run is reproducible whatever the host's timing (a new stream
  starts one period after the last tick of the previous one). MCU timestamps always come from
  the simulated clock. Timed faults (``stall_at_s``, ``disconnect_at_s``) fire during streams.

The truth log (:attr:`VirtualFirmware.truth`) records every sample put on the wire: its true
time, MCU time, the true forces at both conversions and the counts.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import os
import select
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from dataset.synccode import MAX_SESSION_ID, mark_schedule_ticks
from rig import protocol as p
from rig.sim.firmware_types import (
    FW_VERSION,
    LED_MS_MAX,
    RATE_MAX_HZ,
    RATE_MIN_HZ,
    FaultConfig,
    FirmwareStats,
    Truth,
    period_us_for,
)
from rig.sim.fsr import FSRSensor, make_sensor_pair
from rig.sim.profiles import ForceProfile, builtin_profile

__all__ = [
    "FW_VERSION",
    "LED_MS_MAX",
    "RATE_MAX_HZ",
    "RATE_MIN_HZ",
    "FaultConfig",
    "FirmwareStats",
    "Truth",
    "VirtualFirmware",
    "period_us_for",
]

#: Output bytes generated ahead of the host in as-fast-as-possible mode.
_FAST_BUDGET_BYTES = 4096
#: Longest wait of the service loop (how quickly it notices stop()).
_POLL_S = 0.02


@dataclass
class _TruthBuffer:
    rows: list[tuple] = field(default_factory=list)


class _Disconnect(Exception):
    pass


class VirtualFirmware:
    """The gripforce firmware in Python, on a pty. Use as a context manager::

        with VirtualFirmware(builtin_profile(0), speed=0) as fw:
            with Rig.open(fw.port) as rig: ...

    ``profile`` maps true time to force (default ``builtin_profile(seed)``); ``clock_ppm`` is
    the MCU clock error; ``t_mcu0_us`` the MCU time at true time 0; ``adc_gap_us`` the delay
    of the A1 conversion after A0 on the MCU clock; ``ring_size`` the sample ring of the
    firmware (real-time mode only: beyond it samples are dropped and reported); ``baud`` the
    value reported by ``info`` (0: a pty has no baud limit); ``keep_truth`` disables the log
    for long-running servers.
    """

    def __init__(
        self,
        profile: ForceProfile | None = None,
        *,
        seed: int = 0,
        clock_ppm: float = 250.0,
        t_mcu0_us: int = 500,
        rate_hz: int = 100,
        led_ms: int = 100_000,
        speed: float = 1.0,
        fsr_left: FSRSensor | None = None,
        fsr_right: FSRSensor | None = None,
        faults: FaultConfig | None = None,
        adc_gap_us: float = 110.0,
        ring_size: int = 32,
        baud: int = 0,
        led_pin: int = 7,
        keep_truth: bool = True,
    ) -> None:
        if not (isinstance(rate_hz, int) and RATE_MIN_HZ <= rate_hz <= RATE_MAX_HZ):
            raise ValueError(
                f"rate_hz must be an int {RATE_MIN_HZ}..{RATE_MAX_HZ}, got {rate_hz!r}")
        if not (isinstance(led_ms, int) and 1 <= led_ms <= LED_MS_MAX):
            raise ValueError(f"led_ms must be an int 1..{LED_MS_MAX}, got {led_ms!r}")
        if not (speed >= 0 and np.isfinite(speed)):
            raise ValueError(f"speed must be >= 0 (0 = as fast as possible), got {speed!r}")
        if abs(clock_ppm) >= 1e5:
            raise ValueError(f"clock_ppm must be within +/-100000, got {clock_ppm!r}")
        if ring_size < 1:
            raise ValueError(f"ring_size must be >= 1, got {ring_size!r}")
        self.profile: ForceProfile = profile if profile is not None else builtin_profile(seed)
        self.seed = int(seed)
        self.clock_ppm = float(clock_ppm)
        self.t_mcu0_us = int(t_mcu0_us)
        self.speed = float(speed)
        self.adc_gap_us = float(adc_gap_us)
        self.ring_size = int(ring_size)
        self.baud = int(baud)
        self.led_pin = int(led_pin)
        self.keep_truth = keep_truth
        self.faults = faults if faults is not None else FaultConfig()
        if fsr_left is None or fsr_right is None:
            left, right = make_sensor_pair(seed)
            fsr_left = fsr_left or left
            fsr_right = fsr_right or right
        self.fsr_left, self.fsr_right = fsr_left, fsr_right
        self.stats = FirmwareStats()
        self._rng = np.random.default_rng([self.seed, 0x465457])
        self._rate_hz = rate_hz
        self._led_ms_default = led_ms
        self._lock = threading.Lock()
        self._override: tuple[float, float] | None = None
        self._truth = _TruthBuffer()
        self._halt = threading.Event()
        self._thread: threading.Thread | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self.port: str | None = None
        self._disconnected = threading.Event()
        self._error: BaseException | None = None
        # stream state
        self._streaming = False
        self._stream_index = -1
        self._t0_mcu_us = 0.0
        self._period_us = 0.0
        self._led_off_mcu_us = 0.0
        self._dark_ticks = np.zeros((0, 2), np.int64)
        self._next_mark = 0
        self._reset_stream_counters()
        # output
        self._out: deque[tuple[bytes, bool]] = deque()
        self._out_head = b""
        self._out_bytes = 0
        self._out_samples = 0
        self._rx = bytearray()
        self._rx_discard = False
        self._last_corrupted = False
        # clock
        self._wall0 = 0.0
        self._sim_now = 0.0
        self._stall_done = False
        self._stall_until_wall = 0.0

    # ---------------------------------------------------------------- public API

    def start(self) -> str:
        """Open the pty, boot (queue the HELLO) and serve in a thread. Returns the port path."""
        if self._thread is not None:
            raise RuntimeError("VirtualFirmware already started")
        master, slave = os.openpty()
        tty.setraw(slave)
        fl = fcntl.fcntl(master, fcntl.F_GETFL)
        fcntl.fcntl(master, fcntl.F_SETFL, fl | os.O_NONBLOCK)
        self._master, self._slave = master, slave
        self.port = os.ttyname(slave)
        self._wall0 = time.monotonic()
        self._queue(p.encode_hello(self._info_text()), sample=False)
        self._thread = threading.Thread(target=self._serve, name="virtual-firmware", daemon=True)
        self._thread.start()
        return self.port

    def stop(self) -> None:
        """Stop serving and close the pty (the host then sees the port fail)."""
        self._halt.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self._close_fds()

    def __enter__(self) -> VirtualFirmware:
        if self._thread is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def disconnect(self) -> None:
        """Close the pty master now, like pulling the USB cable (the thread ends)."""
        if not self._disconnected.is_set():
            self.stats.disconnects += 1
        self._halt.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self._disconnected.set()
        self._close_fds()

    @property
    def disconnected(self) -> bool:
        """True once the link was cut (by :meth:`disconnect` or a disconnect fault)."""
        return self._disconnected.is_set()

    @property
    def error(self) -> BaseException | None:
        """An unexpected exception that ended the service thread, if any."""
        return self._error

    def set_force(self, left_N: float, right_N: float) -> None:
        """Override the profile with a constant force (e.g. calibration weights)."""
        if not (left_N >= 0 and right_N >= 0):
            raise ValueError(f"forces must be >= 0 N, got {left_N!r}, {right_N!r}")
        with self._lock:
            self._override = (float(left_N), float(right_N))

    def clear_force(self) -> None:
        """Go back to the profile."""
        with self._lock:
            self._override = None

    def inject(self, *, corrupt_rate: float | None = None, stall_s: float | None = None,
               disconnect: bool = False) -> None:
        """Change faults at run time: a new corruption rate, a stall starting now, or a
        disconnect now."""
        if corrupt_rate is not None:
            with self._lock:
                self.faults = dataclasses.replace(self.faults, corrupt_rate=corrupt_rate)
        if stall_s is not None:
            if stall_s < 0:
                raise ValueError(f"stall_s must be >= 0, got {stall_s!r}")
            # takes effect at once: nothing is written from now on until the stall ends
            wall = stall_s / self.speed if self.speed > 0 else stall_s
            self._stall_until_wall = time.monotonic() + wall
            self.stats.stalls += 1 if stall_s else 0
        if disconnect:
            self.disconnect()

    @property
    def is_streaming(self) -> bool:
        """The firmware is streaming samples."""
        return self._streaming

    @property
    def rate_hz(self) -> int:
        """The current sample rate."""
        return self._rate_hz

    def mcu_time_us(self, t_true_s: float | np.ndarray) -> np.ndarray:
        """The MCU clock (unwrapped, float) at true time ``t_true_s``."""
        return self.t_mcu0_us + np.asarray(t_true_s, dtype=np.float64) * 1e6 * self._clock_scale

    def now_s(self) -> float:
        """The current true (simulated) time in seconds since start()."""
        with self._lock:
            return self._clock_peek()

    @property
    def truth(self) -> Truth:
        """A copy of the truth log so far (see :class:`Truth`)."""
        with self._lock:
            rows = list(self._truth.rows)
        n = len(rows)
        if n == 0:
            return Truth(np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 2)),
                         np.zeros((0, 2), np.int64), np.zeros(0, np.int64), np.zeros(0, bool),
                         np.zeros(0, bool), np.zeros(0, np.int64))
        cols = list(zip(*rows, strict=True))
        return Truth(
            t_true_s=np.array(cols[0], dtype=np.float64),
            t_mcu_us=np.array(cols[1], dtype=np.int64),
            force_N=np.stack([np.array(cols[2]), np.array(cols[3])], axis=1),
            counts=np.stack([np.array(cols[4]), np.array(cols[5])], axis=1).astype(np.int64),
            seq=np.array(cols[6], dtype=np.int64),
            led=np.array(cols[7], dtype=bool),
            corrupted=np.array(cols[8], dtype=bool),
            stream=np.array(cols[9], dtype=np.int64),
        )

    def info_text(self) -> str:
        """The text of the ``info`` reply / HELLO frame."""
        return self._info_text()

    # ---------------------------------------------------------------- clock

    @property
    def _clock_scale(self) -> float:
        return 1.0 + self.clock_ppm * 1e-6

    def _clock_peek(self) -> float:
        if self.speed > 0:
            return (time.monotonic() - self._wall0) * self.speed
        return self._sim_now

    def _clock(self) -> float:
        # speed 0: true time only moves with the ticks of a stream (frozen while stopped), so a
        # run is reproducible whatever the host's timing
        return self._clock_peek()

    def _true_of_mcu(self, t_mcu_us: float) -> float:
        return (t_mcu_us - self.t_mcu0_us) / (1e6 * self._clock_scale)

    # ---------------------------------------------------------------- service loop

    def _serve(self) -> None:
        try:
            while not self._halt.is_set():
                now = self._clock()
                self._check_faults(now)
                self._read_commands(now)
                if self._streaming:
                    self._generate(now)
                self._flush()
                self._wait(now)
        except _Disconnect:
            if self._master is not None:  # not a stop(): the link was cut
                self.stats.disconnects += 1
            self._disconnected.set()
            self._close_fds()
        except BaseException as e:  # pragma: no cover - surfaced via .error
            self._error = e
            self._disconnected.set()
            self._close_fds()

    def _check_faults(self, now: float) -> None:
        f = self.faults
        if f.disconnect_at_s is not None and now >= f.disconnect_at_s:
            raise _Disconnect
        stall: float | None = None
        if not self._stall_done and f.stall_at_s is not None and now >= f.stall_at_s:
            self._stall_done = True
            stall = f.stall_s
            self.stats.stalls += 1 if stall else 0
        if stall:
            wall = stall / self.speed if self.speed > 0 else stall
            self._stall_until_wall = time.monotonic() + wall

    def _stalled(self) -> bool:
        return time.monotonic() < self._stall_until_wall

    def _wait(self, now: float) -> None:
        if self._master is None:
            raise _Disconnect
        timeout = _POLL_S
        if self._streaming:
            if self.speed > 0:
                t_next = self._tick_true(self._k)
                timeout = min(max((t_next - now) / self.speed, 0.0), _POLL_S)
            elif self._out_bytes < _FAST_BUDGET_BYTES and not self._stalled():
                timeout = 0.0
        want_write = self._out_bytes > 0 and not self._stalled()
        try:
            select.select([self._master], [self._master] if want_write else [], [], timeout)
        except (OSError, ValueError) as e:
            raise _Disconnect from e

    # ---------------------------------------------------------------- output

    def _queue(self, frame: bytes, *, sample: bool) -> None:
        corrupt_rate = self.faults.corrupt_rate
        corrupted = False
        if corrupt_rate > 0 and (sample or self.faults.corrupt_replies):
            hits = self._rng.random(len(frame)) < corrupt_rate
            if hits.any():
                b = bytearray(frame)
                for i in np.flatnonzero(hits):
                    b[i] = (b[i] + int(self._rng.integers(1, 256))) % 256
                frame = bytes(b)
                corrupted = True
                self.stats.frames_corrupted += 1
                self.stats.bytes_corrupted += int(hits.sum())
        if self.faults.drop_rate > 0 and sample:
            lost = self._rng.random(len(frame)) < self.faults.drop_rate
            if lost.any():
                frame = bytes(b for b, x in zip(frame, lost, strict=True) if not x)
                self.stats.frames_dropped_bytes += 1
                self.stats.bytes_dropped += int(lost.sum())
                corrupted = True
        if corrupted and sample:
            self.stats.frames_damaged += 1
        self._out.append((frame, sample))
        self._out_bytes += len(frame)
        if sample:
            self._out_samples += 1
        self._last_corrupted = corrupted

    def _flush(self) -> None:
        if self._master is None:
            raise _Disconnect
        if self._stalled():
            return
        while self._out or self._out_head:
            if not self._out_head:
                frame, sample = self._out.popleft()
                self._out_head = frame
                if sample:
                    self._out_samples -= 1
            try:
                n = os.write(self._master, self._out_head)
            except BlockingIOError:
                return
            except OSError as e:
                if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    return
                raise _Disconnect from e
            self._out_head = self._out_head[n:]
            self._out_bytes -= n
            self.stats.bytes_out += n

    # ---------------------------------------------------------------- commands

    def _read_commands(self, now: float) -> None:
        if self._master is None:
            raise _Disconnect
        while True:
            try:
                data = os.read(self._master, 1024)
            except BlockingIOError:
                return
            except OSError as e:
                if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    return
                if e.errno == errno.EIO:  # no slave open: nothing to read
                    return
                raise _Disconnect from e
            if not data:
                return
            for byte in data:
                if byte == 0x0D:
                    continue  # a carriage return is ignored wherever it is
                if byte == 0x0A:
                    if self._rx_discard:
                        self._rx_discard = False
                        self._answer_error(p.ErrorCode.LINE_TOO_LONG,
                                           f"line too long (max {p.MAX_COMMAND_LEN} chars)")
                    else:
                        self._handle(self._rx.decode("ascii", errors="replace"), now)
                    self._rx.clear()
                elif not self._rx_discard:
                    self._rx.append(byte)
                    if len(self._rx) >= p.MAX_COMMAND_LEN:
                        self._rx_discard = True
                        self._rx.clear()

    def _answer(self, text: str) -> None:
        self._queue(p.encode_reply(text), sample=False)

    def _answer_error(self, code: p.ErrorCode, message: str) -> None:
        self._queue(p.encode_error(code, message), sample=False)

    def _info_text(self) -> str:
        return (f"gripforce fw={FW_VERSION} proto={p.PROTOCOL_VERSION} rate_hz={self._rate_hz} "
                f"led_ms={self._led_ms_default} led_pin={self.led_pin} baud={self.baud} "
                f"adc_bits={self.fsr_left.params.adc_bits} period_us={self.period_us} "
                f"ring={self.ring_size} build=virtual sim=1")

    @property
    def period_us(self) -> int:
        """Sample period on the MCU clock: Timer1 at 4 us per count, like the UNO firmware."""
        return period_us_for(self._rate_hz)

    @staticmethod
    def _int_arg(word: str, lo: int, hi: int) -> int | None:
        if not word.isdigit() or len(word) > 10:
            return None
        v = int(word)
        return v if lo <= v <= hi else None

    def _handle(self, line: str, now: float) -> None:
        words = line.split()
        if not words:
            return  # empty lines are ignored (a host may send one to clear a partial line)
        self.stats.commands += 1
        cmd, args = words[0], words[1:]
        E = p.ErrorCode
        if len(words) > 4:
            return self._answer_error(E.BAD_ARGUMENT, "bad argument: too many words")
        if cmd == "info":
            if args:
                return self._answer_error(E.BAD_ARGUMENT, "info takes no argument")
            return self._answer(self._info_text())
        if cmd == "start":
            if len(args) > 2:
                return self._answer_error(E.BAD_ARGUMENT,
                                          "usage: start [led_ms [session_id]]")
            led_ms = self._led_ms_default
            session_id = None
            if args:
                v = self._int_arg(args[0], 1, LED_MS_MAX)
                if v is None:
                    return self._answer_error(
                        E.BAD_ARGUMENT, f"led_ms must be 1..{LED_MS_MAX}, got {args[0][:12]}")
                led_ms = v
            if len(args) == 2:
                session_id = self._int_arg(args[1], 0, MAX_SESSION_ID)
                if session_id is None:
                    return self._answer_error(
                        E.BAD_ARGUMENT,
                        f"session_id must be 0..{MAX_SESSION_ID}, got {args[1][:12]}")
            if self._streaming:
                return self._answer_error(E.BUSY, "busy: already streaming, send stop first")
            sync = "pulse" if session_id is None else f"coded session_id={session_id}"
            self._answer(f"ok start rate_hz={self._rate_hz} led_ms={led_ms} "
                         f"period_us={self.period_us} sync={sync}")
            self._begin_stream(now, led_ms, session_id)
            return None
        if cmd == "stop":
            if args:
                return self._answer_error(E.BAD_ARGUMENT, "stop takes no argument")
            sent, dropped = (self._stream_sent, self._stream_dropped) if self._streaming \
                else (0, 0)
            self._streaming = False
            return self._answer(f"ok stop samples={sent} overflows={dropped}")
        if cmd == "rate":
            if len(args) != 1:
                return self._answer_error(E.BAD_ARGUMENT, "usage: rate <hz>")
            v = self._int_arg(args[0], RATE_MIN_HZ, RATE_MAX_HZ)
            if v is None:
                return self._answer_error(
                    E.BAD_ARGUMENT,
                    f"rate must be {RATE_MIN_HZ}..{RATE_MAX_HZ} Hz, got {args[0][:12]}")
            if self._streaming:
                return self._answer_error(E.BUSY, "busy: streaming, send stop first")
            self._rate_hz = v
            return self._answer(f"ok rate_hz={v} period_us={self.period_us}")
        if cmd == "led":
            if len(args) != 1:
                return self._answer_error(E.BAD_ARGUMENT, "usage: led <ms>")
            v = self._int_arg(args[0], 1, LED_MS_MAX)
            if v is None:
                return self._answer_error(
                    E.BAD_ARGUMENT, f"led ms must be 1..{LED_MS_MAX}, got {args[0][:12]}")
            self._led_ms_default = v
            return self._answer(f"ok led_ms={v}")
        return self._answer_error(E.UNKNOWN_COMMAND, f"unknown command {cmd[:16]!r}")

    # ---------------------------------------------------------------- sampling

    def _begin_stream(self, now: float, led_ms: int, session_id: int | None = None) -> None:
        self._streaming = True
        self._stream_index += 1
        self._period_us = float(self.period_us)
        # the timer starts with the command; its first interrupt comes one period later
        self._t0_mcu_us = float(self.mcu_time_us(now)) + self._period_us
        self._led_off_mcu_us = self._t0_mcu_us + led_ms * 1000.0
        # coded sync: the ticks at which the LED is dark for a mark (dataset/synccode.py)
        self._dark_ticks: np.ndarray = np.zeros((0, 2), np.int64)
        if session_id is not None:
            self._dark_ticks = mark_schedule_ticks(session_id, self.period_us, led_ms)
        self._next_mark = 0
        self._reset_stream_counters()

    def _led_at_tick(self, k: int, t_mcu: float) -> bool:
        """The LED state of tick ``k`` (pulse window, minus the coded marks)."""
        if not t_mcu < self._led_off_mcu_us:
            return False
        marks = self._dark_ticks
        while self._next_mark < len(marks) and marks[self._next_mark, 1] <= k:
            self._next_mark += 1
        return not (self._next_mark < len(marks) and marks[self._next_mark, 0] <= k)

    def _reset_stream_counters(self) -> None:
        """Per-stream counters, zero at boot and at every `start`."""
        self._k = 0
        self._seq = 0
        self._stream_sent = 0
        self._stream_dropped = 0
        self._drop_report = 0
        self._overflow_flag = False
        self._last_overflow_report_s = -1.0

    def _tick_true(self, k: int) -> float:
        return self._true_of_mcu(self._t0_mcu_us + k * self._period_us)

    def _generate(self, now: float) -> None:
        f = self.faults
        while self._streaming:
            t_tick = self._tick_true(self._k)
            if self.speed > 0:
                if t_tick > now:
                    break
            else:
                if self._out_bytes >= _FAST_BUDGET_BYTES or self._stalled():
                    break
                if f.disconnect_at_s is not None and t_tick >= f.disconnect_at_s:
                    raise _Disconnect
                if not self._stall_done and f.stall_at_s is not None and t_tick >= f.stall_at_s:
                    self._sim_now = t_tick
                    self._check_faults(t_tick)
                    break
                self._sim_now = t_tick
            self._tick(t_tick)

    def _tick(self, t_tick: float) -> None:
        k = self._k
        t_mcu = self._t0_mcu_us + k * self._period_us
        seq = self._seq
        self._k += 1
        self._seq = (seq + 1) % p.SEQ_MODULO
        if self.speed > 0 and self._out_samples >= self.ring_size:
            # the UART drains the ring while ticks come: write what the pty takes first (this
            # thread may have been late, and the ticks it catches up on must not be dropped
            # when the link has room)
            self._flush()
        if self.speed > 0 and self._out_samples >= self.ring_size:
            # the host is not reading: the ring buffer is full, this sample is lost
            self._stream_dropped += 1
            self._drop_report += 1
            self._overflow_flag = True
            self.stats.samples_dropped += 1
            return
        if self._drop_report and (self._last_overflow_report_s < 0
                                  or t_tick - self._last_overflow_report_s >= 0.1):
            self._queue(p.encode_error(
                p.ErrorCode.OVERFLOW,
                f"overflow dropped={self._drop_report} total={self._stream_dropped}"),
                sample=False)
            self._drop_report = 0
            self._last_overflow_report_s = t_tick
        t_a1 = t_tick + self.adc_gap_us * 1e-6 / self._clock_scale
        with self._lock:
            override = self._override
        if override is not None:
            f_left, f_right = override
        else:
            fr = np.asarray(self.profile(np.array([t_tick, t_a1])), dtype=np.float64)
            f_left, f_right = float(fr[0, 0]), float(fr[1, 1])
        c0 = self.fsr_left.counts(f_left, t_tick)
        c1 = self.fsr_right.counts(f_right, t_a1)
        led = self._led_at_tick(k, t_mcu)
        flags = (p.FLAG_LED if led else 0) | (p.FLAG_OVERFLOW if self._overflow_flag else 0)
        self._overflow_flag = False
        if self._stream_index == 0 and seq == self.faults.led_flip_at_seq:
            flags ^= p.FLAG_LED
            self.stats.led_flips += 1
        t_mcu_int = int(round(t_mcu))
        self._queue(p.encode_sample(p.Sample(seq, t_mcu_int % p.T_MCU_MODULO, c0, c1, flags)),
                    sample=True)
        self._stream_sent += 1
        self.stats.samples_sent += 1
        if self.keep_truth:
            row = (t_tick, t_mcu_int, f_left, f_right, c0, c1, seq, led, self._last_corrupted,
                   self._stream_index)
            with self._lock:
                self._truth.rows.append(row)

    # ---------------------------------------------------------------- teardown

    def _close_fds(self) -> None:
        for name in ("_master", "_slave"):
            fd = getattr(self, name)
            if fd is not None:
                setattr(self, name, None)
                with contextlib.suppress(OSError):
                    os.close(fd)
