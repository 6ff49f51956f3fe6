"""Lab Streaming Layer outlets: the FSR samples of ``rig record --lsl`` and the estimates of
``rig live --lsl``.

An outlet is a side branch: it may drop, the HDF5 recording may not. :class:`OutletSink` is
what a producer (the recorder loop, the live pipeline) hands its data to: ``put()`` never
blocks (a bounded queue; when it is full the chunk is dropped and counted), and a thread of
its own converts, stamps and pushes the chunks to liblsl. Any error inside that thread ends
the outlet (``error`` says why) and leaves the producer untouched.

Timestamps are on the LSL clock (``pylsl.local_clock()``: the host's monotonic clock, the one
the recorder stamps arrival times with). The FSR samples are stamped from the MCU clock
through :class:`ClockMap` (offset and drift from the lower envelope of the host arrival
times), so neither the jitter of USB and of the reading loop's batches nor a reading thread
starved on a loaded machine reaches the stamps.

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
    """MCU time (us, unwrapped) -> host/LSL time (s): the lower envelope of the arrivals.

    A sample taken at MCU time ``x`` arrives at host time ``h = c + (1 + r) x + d``: an offset,
    the MCU clock's drift ``r`` (a ceramic resonator: a few hundred ppm, at most 5000) and a
    transport delay ``d >= 0`` that is small most of the time and sometimes large (USB
    frames, the reader's batches, a reading thread that a loaded machine starves for a tenth
    of a second: docs/results.md). A sample's time is ``c + (1 + r) x``, of which its arrival
    is only an upper bound. So, as NTP's clock filters and the clock-skew estimators of
    network measurement do, the map follows the least-delayed arrivals, never the typical
    ones:

    1. Points: every ``block_s`` of MCU time, the sample with the smallest ``h - x`` (the
       open block's running minimum included), over the last ``window_s``.
    2. Line: of the lines below every point, the one closest to the points on average (the
       linear programme of Moon, Skelly and Towsley, "Estimation and removal of clock skew
       from network delay measurements", 1999), with two priors on the drift: it is bounded
       to ``max_drift_ppm`` (a resonator's tolerance, the one ``rig dataset build`` allows),
       and shrunk towards the nominal clock by ``prior_s`` (a line may lie ``prior_s * |r|``
       further above the points on average to have a drift of zero), which holds it at zero
       until the points span about ``2 * prior_s`` and then lets the points decide. The
       solution is an edge of the points' lower convex hull (or the nominal clock, or the
       bound); late points lie above the hull and do not enter it.
    3. Rejection: points more than ``reject_s`` (or five times the median height, if that is
       more) above that line are left out, so a late block at either end of the window
       (where every point is on the hull) moves nothing. The closed blocks are fitted in
       full once a second of MCU time (``REFRESH_S``); in between, each new block is checked
       against that fit and appended to its hull.

    ``to_host_s`` maps MCU times with the current line. ``stamp`` is what an outlet uses: the
    batch goes into the map first (a sample waits for nothing later than its own batch),
    then each sample gets the line's time, held monotonic (a stamp advances by at least half
    its MCU interval, so a line that drops is caught up at half speed, never by a step back)
    and causal (never after the sample's own arrival). One late batch changes neither the
    line nor the stamps (tests/test_live_lsl.py).
    """

    #: MCU seconds between full fits of the closed blocks (in between, blocks are appended)
    REFRESH_S = 1.0

    def __init__(self, *, block_s: float = 0.1, window_s: float = 60.0,
                 max_drift_ppm: float = 5000.0, reject_s: float = 0.005,
                 prior_s: float = 0.75) -> None:
        if not block_s > 0 or not window_s > block_s:
            raise UsageError(f"ClockMap needs 0 < block_s < window_s, got {block_s}, {window_s}")
        if not max_drift_ppm >= 0 or not reject_s > 0 or not prior_s >= 0:
            raise UsageError("ClockMap needs max_drift_ppm >= 0, reject_s > 0, prior_s >= 0")
        self.block_s = float(block_s)
        self.window_s = float(window_s)
        self.max_drift = float(max_drift_ppm) * 1e-6
        self.reject_s = float(reject_s)
        self.prior_s = float(prior_s)
        self._mcu0: float | None = None  # reference, seconds (keeps the fit well conditioned)
        self._blocks: list[tuple[float, float]] = []  # closed blocks: (x, h - x) minima, s
        self._cur: tuple[float, float] | None = None  # the open block's minimum
        self._cur_block = -1
        self.slope = 1.0
        self.offset_s = 0.0  # host = offset_s + slope * (mcu - mcu0)
        self.rejected = 0  # points left out of the latest fit
        self._closed: dict | None = None  # the closed blocks' part of the fit (_refresh)
        self._last: tuple[float, float] | None = None  # (x, stamp) of the last stamp

    def update(self, t_mcu_us: np.ndarray, t_host_s: np.ndarray) -> None:
        """Feed samples' MCU times (us, unwrapped) and their host arrival times (s)."""
        m = np.asarray(t_mcu_us, dtype=np.float64).reshape(-1) * 1e-6
        h = np.asarray(t_host_s, dtype=np.float64).reshape(-1)
        if m.size == 0:
            return
        if self._mcu0 is None:
            self._mcu0 = float(m[0])
        x = m - self._mcu0
        for xi, yi in zip(x.tolist(), (h - x).tolist(), strict=True):
            if self._cur is not None and xi < self._cur[0] - self.block_s:
                self._blocks, self._cur, self._cur_block = [], None, -1  # the MCU was reset
                self._closed = None
            b = int(xi // self.block_s)
            if b != self._cur_block:
                if self._cur is not None:
                    self._close(self._cur)
                self._cur_block, self._cur = b, (xi, yi)
            elif yi < self._cur[1]:
                self._cur = (xi, yi)
        self._fit()

    def _close(self, pt: tuple[float, float]) -> None:
        """A block's minimum is final: into the window, and into the closed blocks' fit
        (in full about once a second, else appended to its hull)."""
        self._blocks.append(pt)
        st = self._closed
        if st is None or pt[0] - st["t"] >= self.REFRESH_S:
            while self._blocks and pt[0] - self._blocks[0][0] > self.window_s:
                self._blocks.pop(0)
            self._refresh()
        elif _below(st, pt):
            _push_hull(st["hx"], st["hy"], pt)
            st["sum_x"] += pt[0]
            st["n"] += 1
        else:
            st["rejected"] += 1

    def _refresh(self) -> None:
        """The closed blocks' part of the fit: their line, which of them are kept (not far
        above it), the lower hull of those."""
        pts = np.array(self._blocks, np.float64).reshape(-1, 2)
        x, y = pts[:, 0], pts[:, 1]
        r, c = _envelope(x, y, _lower_hull(x, y), float(np.mean(x)), self.max_drift,
                         self.prior_s)
        gap = y - (c + r * x)
        limit = max(self.reject_s, 5 * float(np.median(gap)))
        keep = gap <= limit
        xk, yk = x[keep], y[keep]
        hull = _lower_hull(xk, yk)
        self._closed = {"t": float(x[-1]), "line": (r, c, limit), "hx": xk[hull].tolist(),
                        "hy": yk[hull].tolist(), "sum_x": float(np.sum(xk)), "n": int(xk.size),
                        "rejected": int((~keep).sum())}

    def _fit(self) -> None:
        """The line from the closed blocks' hull and the open block's minimum."""
        st, cur = self._closed, self._cur
        if st is None:
            self.slope, self.offset_s, self.rejected = 1.0, cur[1], 0
            return
        hx, hy = list(st["hx"]), list(st["hy"])
        sum_x, n, rejected = st["sum_x"], st["n"], st["rejected"]
        if _below(st, cur):
            _push_hull(hx, hy, cur)
            sum_x, n = sum_x + cur[0], n + 1
        else:
            rejected += 1
        r, c = _envelope(np.array(hx), np.array(hy), list(range(len(hx))), sum_x / n,
                         self.max_drift, self.prior_s)
        self.slope, self.offset_s, self.rejected = 1.0 + r, c, rejected

    def to_host_s(self, t_mcu_us: np.ndarray) -> np.ndarray:
        """Host/LSL times (s) of MCU times (us, unwrapped) with the current line."""
        if self._mcu0 is None:
            raise UsageError("ClockMap.to_host_s before any update()")
        x = np.asarray(t_mcu_us, dtype=np.float64) * 1e-6 - self._mcu0
        return self.offset_s + self.slope * x

    def stamp(self, t_mcu_us: np.ndarray, t_host_s: np.ndarray) -> np.ndarray:
        """Feed a batch and return its samples' stamps (s): the line's times, monotonic and
        never after each sample's arrival (see the class doc)."""
        self.update(t_mcu_us, t_host_s)
        line = self.to_host_s(t_mcu_us).reshape(-1)
        x = np.asarray(t_mcu_us, dtype=np.float64).reshape(-1) * 1e-6 - self._mcu0
        h = np.asarray(t_host_s, dtype=np.float64).reshape(-1)
        out = np.empty(line.size)
        last = self._last
        for i in range(line.size):
            s = line[i]
            if last is not None:
                s = max(s, last[1] + 0.5 * max(x[i] - last[0], 0.0))
            s = min(s, h[i])
            if last is not None:
                s = max(s, last[1])
            out[i] = s
            last = (x[i], s)
        self._last = last
        return out

    @property
    def drift_ppm(self) -> float:
        """Host seconds per MCU second, minus one, in parts per million."""
        return (self.slope - 1.0) * 1e6


def _below(st: dict, pt: tuple[float, float]) -> bool:
    """``pt`` is not far above the closed blocks' line (``ClockMap._refresh``)."""
    r, c, limit = st["line"]
    return pt[1] - (c + r * pt[0]) <= limit


def _push_hull(hx: list[float], hy: list[float], pt: tuple[float, float]) -> None:
    """Append ``pt`` (right of every vertex) to the lower hull ``hx, hy`` in place."""
    x, y = pt
    while len(hx) >= 2 and (hx[-1] - hx[-2]) * (y - hy[-2]) - (hy[-1] - hy[-2]) * (x - hx[-2]) <= 0:
        hx.pop()
        hy.pop()
    hx.append(x)
    hy.append(y)


def _lower_hull(x: np.ndarray, y: np.ndarray) -> list[int]:
    """Indices of the lower convex hull of points sorted by ``x`` (Andrew's monotone chain)."""
    hull: list[int] = []
    for i in range(len(x)):
        while len(hull) >= 2:
            a, b = hull[-2], hull[-1]
            # drop b unless it lies strictly below the segment a -> i
            if (x[b] - x[a]) * (y[i] - y[a]) - (y[b] - y[a]) * (x[i] - x[a]) <= 0:
                hull.pop()
            else:
                break
        hull.append(i)
    return hull


def _envelope(x: np.ndarray, y: np.ndarray, hull: list[int], mean_x: float, max_drift: float,
              prior_s: float) -> tuple[float, float]:
    """``(r, c)``: the line ``y = c + r x`` below every point with ``|r| <= max_drift``
    minimising the points' mean height above it plus ``prior_s * |r|`` (see ClockMap);
    ``hull``: the points' lower hull, ``mean_x`` their mean MCU time."""
    hx, hy = x[hull], y[hull]
    if hx.size == 1:
        return 0.0, float(hy[0])
    cands = np.concatenate([np.diff(hy) / np.maximum(np.diff(hx), 1e-12),
                            [0.0, -max_drift, max_drift]])
    cands = np.clip(cands, -max_drift, max_drift)
    # c(r) = min(y - r x) (on the hull); cost = mean(y) - c(r) - r mean(x) + prior |r|
    c = np.min(hy[None, :] - cands[:, None] * hx[None, :], axis=1)
    cost = -c - cands * mean_x + prior_s * np.abs(cands)
    k = int(np.argmin(cost))
    return float(cands[k]), float(c[k])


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
            "clock": "LSL local_clock, mapped from the MCU clock (offset and drift from the "
                     "lower envelope of the host arrival times)",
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
        stamps = self.clock.stamp(t_mcu, rows[:, 3] * 1e-9)
        counts = rows[:, 1:3]
        values = (np.asarray(self.to_newtons(counts), float) if self.to_newtons is not None
                  else counts.astype(float))
        return values, stamps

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
