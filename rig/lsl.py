"""Lab Streaming Layer outlets: the FSR samples of ``rig record --lsl`` and the estimates of
``rig live --lsl``.

An outlet is a side branch: it may drop, the HDF5 recording may not. :class:`OutletSink` is
what a producer (the recorder loop, the live pipeline) hands its data to: ``put()`` never
blocks (a bounded queue; when it is full the chunk is dropped and counted), and a thread of
its own converts, stamps and pushes the chunks to liblsl. Any error inside that thread ends
the outlet (``error`` says why) and leaves the producer untouched.

Timestamps are on the LSL clock (``pylsl.local_clock()``: the host's monotonic clock, the one
the recorder stamps arrival times with). The FSR samples are stamped from the MCU clock
through :class:`ClockMap` (offset and drift fitted to the host arrival times), so the jitter
of USB and of the reading loop's batches does not reach the stamps.

Stream metadata follow LSL's conventions (``<desc><channels><channel>`` with ``label``,
``unit``, ``type``; ``<acquisition>`` with the manufacturer and model), so LabRecorder's XDF
files carry them.

Where liblsl sends its discovery packets is set by its configuration file (``LSLAPICFG``).
:data:`LOOPBACK_CONFIG` keeps everything on 127.0.0.1; tests and benchmarks use it.
"""

from __future__ import annotations

import contextlib
import os
import queue
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dataset.errors import UsageError

#: liblsl configuration that keeps discovery and data on the loopback interface.
LOOPBACK_CONFIG = Path(__file__).with_name("lsl_loopback.cfg")

#: Stream names and types (XDF-ready: LSL's content types are free text; these are the ones
#: LabRecorder users filter on).
FSR_STREAM_TYPE = "Force"
LIVE_STREAM_TYPE = "Force"
FSR_CHANNELS = ("left", "right")
LIVE_CHANNELS = ("spatial", "temporal", "fused")


def use_loopback_config(environ: dict[str, str] | None = None) -> Path:
    """Point ``LSLAPICFG`` at :data:`LOOPBACK_CONFIG` (before liblsl is first used)."""
    env = os.environ if environ is None else environ
    env["LSLAPICFG"] = str(LOOPBACK_CONFIG)
    return LOOPBACK_CONFIG


def import_pylsl() -> Any:
    """``pylsl``, or a UsageError saying how to get it (its wheel ships liblsl)."""
    try:
        import pylsl
    except (ImportError, RuntimeError, OSError) as exc:
        raise UsageError(
            f"--lsl needs pylsl with its liblsl ({exc}); install it with 'pip install pylsl'"
        ) from exc
    return pylsl


def local_clock() -> float:
    """The LSL clock, seconds (the host's monotonic clock)."""
    return float(import_pylsl().local_clock())


class ClockMap:
    """MCU time (us, unwrapped) -> host/LSL time (s): offset and drift from arrival times.

    Host arrival times are the MCU times plus a transport delay that is never negative but
    jitters (USB frames, the reader's batches). Every ``block_s`` of MCU time the sample with
    the smallest ``host - mcu`` is kept (the least delayed one); a least-squares line through
    those minima over the last ``window_s`` gives the drift (slope) and the offset. Until two
    blocks exist the slope is 1 and the offset the smallest delay seen.

    ``to_host_s`` maps an array of MCU times with the current line. The line moves a little
    as blocks arrive; stamps move with it by much less than the arrival jitter (after a
    second, below 0.1 ms on the virtual rig: tests/test_live_lsl.py).
    """

    def __init__(self, *, block_s: float = 0.25, window_s: float = 60.0) -> None:
        if not block_s > 0 or not window_s > block_s:
            raise UsageError(f"ClockMap needs 0 < block_s < window_s, got {block_s}, {window_s}")
        self.block_s = float(block_s)
        self.window_s = float(window_s)
        self._mcu0: float | None = None  # reference, seconds (keeps the fit well conditioned)
        self._blocks: list[tuple[float, float]] = []  # (mcu - mcu0, host) minima, seconds
        self._cur: tuple[float, float] | None = None
        self._cur_block = -1
        self.slope = 1.0
        self.offset_s = 0.0  # host = offset_s + slope * (mcu - mcu0)

    def update(self, t_mcu_us: np.ndarray, t_host_s: np.ndarray) -> None:
        """Feed samples' MCU times (us, unwrapped) and their host arrival times (s)."""
        m = np.asarray(t_mcu_us, dtype=np.float64).reshape(-1) * 1e-6
        h = np.asarray(t_host_s, dtype=np.float64).reshape(-1)
        if m.size == 0:
            return
        if self._mcu0 is None:
            self._mcu0 = float(m[0])
            self.offset_s = float(np.min(h - (m - self._mcu0)))
        x = m - self._mcu0
        for xi, hi in zip(x, h, strict=True):
            b = int(xi // self.block_s)
            if b != self._cur_block:
                if self._cur is not None:
                    self._blocks.append(self._cur)
                self._cur_block, self._cur = b, (float(xi), float(hi))
            elif hi - xi < self._cur[1] - self._cur[0]:
                self._cur = (float(xi), float(hi))
        while self._blocks and self._blocks[-1][0] - self._blocks[0][0] > self.window_s:
            self._blocks.pop(0)
        self._fit()

    def _fit(self) -> None:
        pts = list(self._blocks) + ([self._cur] if self._cur is not None else [])
        if len(pts) < 2 or pts[-1][0] - pts[0][0] < self.block_s:
            if pts:
                self.offset_s = min(self.offset_s, min(h - x for x, h in pts))
            return
        x = np.array([p[0] for p in pts])
        h = np.array([p[1] for p in pts])
        slope, icpt = np.polyfit(x, h, 1)
        # the line through the minima, shifted down onto the lowest of them
        self.slope = float(slope)
        self.offset_s = float(icpt + np.min(h - (icpt + slope * x)))

    def to_host_s(self, t_mcu_us: np.ndarray) -> np.ndarray:
        """Host/LSL times (s) of MCU times (us, unwrapped) with the current line."""
        if self._mcu0 is None:
            raise UsageError("ClockMap.to_host_s before any update()")
        x = np.asarray(t_mcu_us, dtype=np.float64) * 1e-6 - self._mcu0
        return self.offset_s + self.slope * x

    @property
    def drift_ppm(self) -> float:
        """Host seconds per MCU second, minus one, in parts per million."""
        return (self.slope - 1.0) * 1e6


@dataclass(frozen=True, kw_only=True)
class StreamSpec:
    """What an outlet announces: name, type, channels (labels and unit), nominal rate."""

    name: str
    type: str
    channels: tuple[str, ...]
    unit: str
    rate_hz: float
    source_id: str
    # <desc> entries: flat key -> text (written as children of <desc>)
    meta: Mapping[str, str] = None  # type: ignore[assignment]
    channel_type: str = "Force"

    def stream_info(self) -> Any:
        """The ``pylsl.StreamInfo`` with the channel and acquisition metadata."""
        pylsl = import_pylsl()
        info = pylsl.StreamInfo(
            self.name, self.type, len(self.channels), float(self.rate_hz),
            pylsl.cf_float32, self.source_id,
        )
        desc = info.desc()
        chans = desc.append_child("channels")
        for label in self.channels:
            ch = chans.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("unit", self.unit)
            ch.append_child_value("type", self.channel_type)
        acq = desc.append_child("acquisition")
        acq.append_child_value("manufacturer", "gripforce")
        acq.append_child_value("model", self.type)
        for key, value in (self.meta or {}).items():
            desc.append_child_value(key, str(value))
        return info


class OutletSink:
    """Non-blocking hand-over to an LSL outlet run by a thread of its own.

    ``convert(item) -> (samples (n, channels), stamps (n,) LSL s)`` runs in that thread (the
    clock fit and newton conversion cost the producer nothing). ``put(item)`` returns at once;
    when ``maxsize`` items already wait, the item is dropped and counted in ``dropped``.
    ``close()`` pushes what waits (for at most ``drain_s``) and destroys the outlet.
    """

    def __init__(
        self,
        spec: StreamSpec,
        convert: Callable[[Any], tuple[np.ndarray, np.ndarray]],
        *,
        maxsize: int = 256,
        drain_s: float = 1.0,
    ) -> None:
        self.spec = spec
        self._convert = convert
        self._q: queue.Queue = queue.Queue(maxsize=maxsize)
        self._drain_s = float(drain_s)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._outlet: Any = None
        self.dropped = 0
        self.pushed = 0
        self.error: str | None = None
        # seconds the outlet stays up after its last push while an inlet is connected
        self.linger_s = 0.3

    def start(self) -> OutletSink:
        """Create the outlet (errors are UsageError, before anything else starts)."""
        pylsl = import_pylsl()
        try:
            self._outlet = pylsl.StreamOutlet(self.spec.stream_info(), chunk_size=0,
                                              max_buffered=60)
        except Exception as exc:  # liblsl raises RuntimeError and friends
            raise UsageError(f"cannot open the LSL outlet {self.spec.name!r}: {exc}") from exc
        self._thread = threading.Thread(target=self._run, daemon=True,
                                        name=f"gripforce-lsl-{self.spec.name}")
        self._thread.start()
        return self

    def put(self, item: Any) -> bool:
        """Hand over ``item``; False (and counted) when the queue is full or the outlet ended."""
        if self.error is not None or self._stop.is_set():
            self.dropped += 1
            return False
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self.dropped += 1
            return False
        return True

    def have_consumers(self) -> bool:
        """Some inlet is connected."""
        return bool(self._outlet is not None and self._outlet.have_consumers())

    def _push(self, item: Any) -> None:
        samples, stamps = self._convert(item)
        if len(samples) == 0:
            return
        self._outlet.push_chunk(np.ascontiguousarray(samples, np.float32).tolist(),
                                [float(t) for t in stamps])
        self.pushed += len(samples)

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                try:
                    item = self._q.get(timeout=0.1)
                except queue.Empty:
                    continue
                self._push(item)
            # drain what waits, for a little while
            deadline = local_clock() + self._drain_s
            while local_clock() < deadline:
                try:
                    item = self._q.get_nowait()
                except queue.Empty:
                    break
                self._push(item)
            if self.pushed and self._outlet.have_consumers():
                # let the last chunks leave before the outlet (and its buffer) is destroyed
                threading.Event().wait(self.linger_s)
        except Exception as exc:  # an outlet never takes the producer down
            self.error = f"LSL outlet {self.spec.name!r} stopped: {exc}"

    def close(self) -> None:
        """Push what waits and destroy the outlet (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self._drain_s + 1.0)
            self._thread = None
        if self._outlet is not None:
            with contextlib.suppress(Exception):
                del self._outlet
            self._outlet = None

    def __enter__(self) -> OutletSink:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# ------------------------------------------------------------------------------------------
# rig record --lsl: the FSR samples
# ------------------------------------------------------------------------------------------


class FsrOutlet:
    """``rig record --lsl``: the two FSR channels (newtons with a calibration, else counts)
    at the nominal rate, stamped from the MCU clock.

    The recorder calls :meth:`open` once the file exists (its attributes name it, and give
    the session id when the recording has one) and :meth:`put` with every batch of samples
    it writes; :meth:`close` at the end. ``to_newtons(counts (n, 2)) -> (n, 2) N`` or None.
    """

    def __init__(
        self,
        *,
        name: str = "gripforce-fsr",
        to_newtons: Callable[[np.ndarray], np.ndarray] | None = None,
        maxsize: int = 256,
    ) -> None:
        import_pylsl()  # a missing pylsl is an error before the recording starts
        self.name = name
        self.to_newtons = to_newtons
        self.maxsize = maxsize
        self.clock = ClockMap()
        self.sink: OutletSink | None = None
        self._last_t_raw: int | None = None
        self._t_unwrapped_base = 0

    def open(self, *, rate_hz: float, file_name: str, attrs: Mapping[str, Any]) -> None:
        """Create the outlet; ``attrs`` are the recording's root attributes."""
        meta = {
            "recording_file": file_name,
            "clock": "LSL local_clock, mapped from the MCU clock (offset and drift fitted to "
                     "the host arrival times)",
            "firmware_version": str(attrs.get("firmware_version", "")),
            "port": str(attrs.get("port", "")),
            "subject": str(attrs.get("subject", "")),
        }
        sid = session_id_of(attrs)
        if sid is not None:
            meta["session_id"] = sid
        src = f"gripforce-fsr-{sid}" if sid is not None else f"gripforce-fsr-{file_name}"
        spec = StreamSpec(
            name=self.name, type=FSR_STREAM_TYPE, channels=FSR_CHANNELS,
            unit="N" if self.to_newtons is not None else "counts", rate_hz=float(rate_hz),
            source_id=src, meta=meta,
        )
        self.sink = OutletSink(spec, self._convert, maxsize=self.maxsize).start()

    def _unwrap(self, t_raw: np.ndarray) -> np.ndarray:
        out = np.empty(t_raw.size, np.int64)
        for i, t in enumerate(t_raw.tolist()):
            if self._last_t_raw is not None and t < self._last_t_raw - 2**31:
                self._t_unwrapped_base += 2**32
            self._last_t_raw = t
            out[i] = t + self._t_unwrapped_base
        return out

    def _convert(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 4) int64 rows (t_mcu_us raw, adc0, adc1, t_host_ns) -> samples, LSL stamps."""
        t_mcu = self._unwrap(rows[:, 0])
        self.clock.update(t_mcu, rows[:, 3] * 1e-9)
        counts = rows[:, 1:3]
        values = (np.asarray(self.to_newtons(counts), float) if self.to_newtons is not None
                  else counts.astype(float))
        return values, self.clock.to_host_s(t_mcu)

    def put(self, samples: Sequence[Any]) -> None:
        """Hand over a batch of samples (``t_mcu_us, adc0, adc1, t_host_ns``); never blocks."""
        if self.sink is None or not samples:
            return
        rows = np.array([(s.t_mcu_us, s.adc0, s.adc1, s.t_host_ns) for s in samples], np.int64)
        self.sink.put(rows)

    @property
    def dropped(self) -> int:
        return 0 if self.sink is None else self.sink.dropped

    @property
    def error(self) -> str | None:
        return None if self.sink is None else self.sink.error

    def close(self) -> None:
        if self.sink is not None:
            self.sink.close()


def session_id_of(attrs: Mapping[str, Any]) -> str | None:
    """The recording's session id as text (``session_id`` attribute, 32-bit, shown in hex),
    or None when the recording has none."""
    for key in ("session_id", "sync_session_id"):
        if key in attrs:
            v = attrs[key]
            with contextlib.suppress(TypeError, ValueError):
                iv = int(v)
                if iv < 0:
                    return None
                return f"{iv:08x}"
            s = str(v).strip()
            return s or None
    return None


def newtons_function(
    calibration: str | os.PathLike[str] | None,
) -> Callable[[np.ndarray], np.ndarray] | None:
    """``counts (n, 2) -> force (n, 2) N`` from a calibration JSON, or None without one."""
    if calibration is None:
        return None
    from dataset.calibration import Calibration

    if not Path(calibration).is_file():
        raise UsageError(f"--calibration {calibration}: no such file")
    cal = Calibration.load(calibration)
    missing = [k for k in FSR_CHANNELS if k not in cal.sensors]
    if missing:
        raise UsageError(f"calibration {calibration} has no curve for sensor(s) "
                         f"{', '.join(missing)}")

    def convert(counts: np.ndarray) -> np.ndarray:
        force, _flags = cal.apply(np.asarray(counts, dtype=np.int64).reshape(-1, 2))
        return np.asarray(force, float)

    return convert
