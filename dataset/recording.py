"""The raw recording format, schema ``gripforce.recording`` version 2 (docs/formats/recording.md).

One HDF5 file per session, written by ``rig record`` while the rig streams:

- ``fsr/seq`` (N,) u16: the sample number as sent (wraps 65535 -> 0),
- ``fsr/t_mcu_us`` (N,) i8: MCU tick time in microseconds, unwrapped from the wire's u32,
- ``fsr/adc`` (N, 2) u16: ADC codes of A0 (left) and A1 (right),
- ``fsr/led`` (N,) bool and ``fsr/flags`` (N,) u8: the sample flags (bit 0 LED, bit 1 overflow),
- ``fsr/t_host_ns`` (N,) i8: host ``time.monotonic_ns()`` when the sample's bytes were read,
- ``events`` (E,) compound (kind, t_host_ns, t_mcu_us, detail JSON): start/stop, LED on/off on
  the MCU clock, sequence gaps, CRC errors, stalls, device loss,
- ``camera/t_host_ns`` (F,) i8 (optional): host time of each webcam frame.
- ``sync/mark_ticks`` (M, 2) i8 (version 2, coded sync only): the dark marks the firmware was
  told to play, ``[dark_start_tick, dark_end_tick)`` in sample ticks since the first sample
  (:func:`dataset.synccode.mark_schedule_ticks` of the root attrs ``session_id``,
  ``sync_period_us`` and ``led_ms``). Root attrs ``sync_mode`` ("coded" or "pulse") and
  ``session_id`` (u32) say how the LED was driven. Version 1 files (no such attrs) are pulse.

Crash safety: samples are buffered in memory and appended to chunked, resizable, uncompressed
datasets in blocks; each block is followed by an HDF5 flush, and a block is written at least every
``flush_interval_s`` (default 0.5 s). Between flushes the library touches nothing on disk, so a
SIGKILL loses at most the samples since the last flush. A file that was not closed has the root
attr ``complete = False``; :meth:`Recording.open` trims it to the rows present in every dataset.

This module is pure file I/O plus the wrap-around helpers; it imports nothing from ``rig``.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from dataset.errors import FormatError, GripforceError, UsageError
from dataset.jsonutil import json_default

SCHEMA = "gripforce.recording"
SCHEMA_VERSION = 2
#: Versions this reader reads (1: before the coded sync; same layout without ``sync/``).
READABLE_VERSIONS = (1, 2)

#: t_mcu_us value of an event whose MCU time is not known (unwrapped MCU times are >= 0).
NO_MCU_TIME = -1

#: Event kinds written by the recorder (readers must accept unknown kinds).
EVENT_KINDS = (
    "start",  # stream started; detail: the start reply's fields
    "led_on",  # first sample with the LED flag; t_mcu_us = its tick
    "led_off",  # first sample without it after led_on (or the stop, t_mcu_us = -1)
    "gap",  # samples missing before this one; detail: index, expected_seq, got_seq, missing
    "crc_error",  # frames dropped by the decoder; detail: count
    "junk",  # bytes that were not part of a frame; detail: count
    "overflow",  # the firmware's ring buffer overflowed; detail: message
    "unknown_frame",  # a frame type this host does not know
    "stall",  # no sample for stall_s while streaming; detail: since_s
    "stall_end",  # samples again after a stall; detail: duration_s
    "device_lost",  # the port went away; detail: message
    "disk_low",  # free space fell below the margin; detail: free_bytes, margin_bytes
    "stop",  # stream stopped; detail: reason, the stop reply's fields
    # one sample whose LED flag differs from both its neighbours (consecutive seq): the
    # firmware's schedule cannot do that, so it is a corruption; its two edges are ignored by
    # led_edges_mcu_us. t_mcu_us = the lone sample's tick; detail: seq, led (its
    # flag), next_t_mcu_us (the tick of the sample after it, the second edge)
    "led_glitch",
)

_FSR_FIELDS: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "seq": (np.dtype("<u2"), ()),
    "t_mcu_us": (np.dtype("<i8"), ()),
    "adc": (np.dtype("<u2"), (2,)),
    "led": (np.dtype(bool), ()),
    "flags": (np.dtype("u1"), ()),
    "t_host_ns": (np.dtype("<i8"), ()),
}

EVENT_DTYPE = np.dtype(
    [
        ("kind", h5py.string_dtype("utf-8")),
        ("t_host_ns", "<i8"),
        ("t_mcu_us", "<i8"),
        ("detail", h5py.string_dtype("utf-8")),
    ]
)

#: Rows per chunk of the sample datasets (8192 rows: 82 s at 100 Hz, 8 s at 1000 Hz).
CHUNK_ROWS = 8192
#: Rows per chunk of the events table and the camera timestamps.
EVENT_CHUNK_ROWS = 256


_BROKEN_WRITERS: list[Any] = []


class RecordingWriteError(GripforceError, OSError):
    """Writing the recording failed (I/O error); the writer gave the file up.

    ``hdf5_broken`` is True when the HDF5 library itself failed a write: h5py 3.16 / HDF5 2.0
    then crash when such a file is closed or at interpreter exit, so a command line tool should
    leave with ``os._exit`` after reporting (the file on disk is as the last flush left it)."""

    exit_code = 1
    hdf5_broken = False


class DiskSpaceError(RecordingWriteError):
    """The disk holding the recording is (almost) full; the file was closed before that."""


# ----------------------------------------------------------------------------------------------
# wrap-around helpers (pure)


def unwrap(
    raw: np.ndarray | Sequence[int], bits: int, *, previous: int | None = None
) -> np.ndarray:
    """Unwrap a counter that wraps at ``2**bits`` into a monotonic-ish int64 sequence.

    Each step is taken as the signed difference modulo ``2**bits`` (so steps must be smaller than
    half the range: 35 min for a u32 microsecond clock). ``previous`` is the unwrapped value just
    before ``raw[0]`` (for streaming use); without it the first value is kept as is.

    Args:
        raw: (N,) integers in ``[0, 2**bits)``.
        bits: counter width, e.g. 32 for ``t_mcu_us``, 16 for ``seq``.
        previous: unwrapped value preceding ``raw[0]``, or None.

    Returns:
        (N,) int64 unwrapped values.
    """
    raw = np.asarray(raw, dtype=np.int64)
    if raw.ndim != 1:
        raise ValueError(f"unwrap expects a 1-D array, got shape {raw.shape}")
    if raw.size == 0:
        return raw.copy()
    modulus = 1 << bits
    half = modulus >> 1
    if np.any((raw < 0) | (raw >= modulus)):
        raise ValueError(f"values outside [0, 2**{bits})")
    if previous is None:
        first = raw[0]
    else:
        step0 = (raw[0] - (previous % modulus) + half) % modulus - half
        first = previous + step0
    steps = (np.diff(raw) + half) % modulus - half
    out = np.empty(raw.size, dtype=np.int64)
    out[0] = first
    np.cumsum(steps, out=out[1:])
    out[1:] += first
    return out


def unwrap_t_mcu_us(raw: np.ndarray | Sequence[int], *, previous: int | None = None) -> np.ndarray:
    """Unwrap the wire's u32 ``t_mcu_us`` (wraps every 71.6 min) to int64 microseconds."""
    return unwrap(raw, 32, previous=previous)


def unwrap_seq(
    seq: np.ndarray | Sequence[int],
    t_mcu_us: np.ndarray | Sequence[int] | None = None,
    rate_hz: float | None = None,
    *,
    previous: int | None = None,
    previous_t_mcu_us: int | None = None,
) -> np.ndarray:
    """Unwrap the u16 sample number to int64 (sample index since the stream's start).

    Without times, each step is the signed difference modulo 65536, which is wrong for gaps of
    more than 32768 samples. With the unwrapped MCU times ``t_mcu_us`` and the nominal ``rate_hz``,
    each step is the value congruent to the wire step (mod 65536) closest to the step the clock
    predicts, so gaps of any length are counted right.

    Args:
        seq: (N,) raw sequence numbers, u16.
        t_mcu_us: (N,) unwrapped MCU times in microseconds, or None.
        rate_hz: nominal sample rate (needed with ``t_mcu_us``).
        previous, previous_t_mcu_us: the unwrapped seq and MCU time just before ``seq[0]``.

    Returns:
        (N,) int64 unwrapped sample numbers.
    """
    seq = np.asarray(seq, dtype=np.int64)
    if t_mcu_us is None or rate_hz is None:
        return unwrap(seq, 16, previous=previous)
    t = np.asarray(t_mcu_us, dtype=np.int64)
    if t.shape != seq.shape:
        raise ValueError(f"seq {seq.shape} and t_mcu_us {t.shape} differ in shape")
    if seq.size == 0:
        return seq.copy()
    if previous is None:
        seq_all, t_all, base = seq, t, int(seq[0])
    else:
        if previous_t_mcu_us is None:
            raise ValueError("previous needs previous_t_mcu_us")
        seq_all = np.concatenate([[previous % 65536], seq])
        t_all = np.concatenate([[previous_t_mcu_us], t])
        base = int(previous)
    wire = np.diff(seq_all) % 65536
    predicted = np.diff(t_all) * (rate_hz * 1e-6)
    # the multiple of 65536 that brings the wire step closest to the predicted step
    k = np.round((predicted - wire) / 65536.0).astype(np.int64)
    steps = wire + 65536 * np.maximum(k, 0)
    out = np.empty(seq_all.size, dtype=np.int64)
    out[0] = base
    np.cumsum(steps, out=out[1:])
    out[1:] += base
    return out if previous is None else out[1:]


def find_gaps(seq_unwrapped: np.ndarray, *, first_seq: int | None = None) -> np.ndarray:
    """Sequence gaps in unwrapped sample numbers.

    Args:
        seq_unwrapped: (N,) increasing sample numbers.
        first_seq: the number the stream started with (0 after ``start``); samples lost before
            the first one received then count as a gap at index 0. None: unknown.

    Returns:
        (G, 2) int64 rows ``(index, missing)``: the sample at ``index`` follows ``missing`` lost
        samples.
    """
    s = np.asarray(seq_unwrapped, dtype=np.int64)
    rows = np.zeros((0, 2), dtype=np.int64)
    if s.size == 0:
        return rows
    if first_seq is not None and s[0] > first_seq:
        rows = np.array([[0, s[0] - first_seq]], dtype=np.int64)
    if s.size < 2:
        return rows
    d = np.diff(s) - 1
    idx = np.flatnonzero(d > 0) + 1
    return np.concatenate([rows, np.stack([idx, d[idx - 1]], axis=1).astype(np.int64)])


# ----------------------------------------------------------------------------------------------
# events


@dataclass(frozen=True, kw_only=True)
class Event:
    """One row of the events table.

    ``t_host_ns`` is ``time.monotonic_ns()`` on the recording host; ``t_mcu_us`` the unwrapped MCU
    time or ``NO_MCU_TIME`` (-1); ``detail`` a JSON-able dict.
    """

    kind: str
    t_host_ns: int
    t_mcu_us: int = NO_MCU_TIME
    detail: dict[str, Any] = field(default_factory=dict)


def _to_str(v: Any) -> str:
    return v.decode("utf-8") if isinstance(v, bytes) else str(v)


# ----------------------------------------------------------------------------------------------
# writer


class RecordingWriter:
    """Append-only writer of a ``gripforce.recording`` v2 file (crash-safe, see module doc).

    Samples are given with their raw wire fields; the writer unwraps ``t_mcu_us``, finds sequence
    gaps and LED edges and writes them as events. Use as a context manager; :meth:`close` always
    leaves a valid file with ``complete = True``.

    Args:
        path: output file; must not exist unless ``force``.
        attrs: root attributes to store (firmware info, port, rate_hz, led_ms, subject, notes...).
            Values must be str, int, float or bool; dicts are stored as JSON text.
        force: overwrite an existing file.
        flush_interval_s: longest time buffered samples wait before being written and flushed.
        flush_rows: write as soon as this many samples are buffered.
        min_free_bytes: free-space margin. Checked at creation and before every flush; below it
            the writer raises :class:`DiskSpaceError` (after closing the file with what it has).
        camera: create the ``camera`` group for frame timestamps.
        first_seq: the sequence number the stream starts with (0 after ``start``), so samples
            lost before the first one received count as a gap; None to not assume one.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        attrs: Mapping[str, Any] | None = None,
        force: bool = False,
        flush_interval_s: float = 0.5,
        flush_rows: int = 20_000,
        min_free_bytes: int = 64 * 2**20,
        camera: bool = False,
        first_seq: int | None = 0,
    ) -> None:
        if not 0 < flush_interval_s <= 1.0:
            raise UsageError(f"flush_interval_s must be in (0, 1] s, got {flush_interval_s}")
        if flush_rows < 1:
            raise UsageError(f"flush_rows must be >= 1, got {flush_rows}")
        self.path = Path(path)
        self.flush_interval_s = float(flush_interval_s)
        self.flush_rows = int(flush_rows)
        self.min_free_bytes = int(min_free_bytes)
        if self.path.exists() and not force:
            raise UsageError(
                f"{self.path} exists; refusing to overwrite it. Choose another name or use --force."
            )
        if not self.path.parent.is_dir():
            raise UsageError(
                f"cannot write {self.path}: directory {self.path.parent} does not exist"
            )
        self.check_disk()  # before creating anything
        try:
            self._f = h5py.File(self.path, "w" if force else "w-")
        except (OSError, FileExistsError) as exc:
            raise UsageError(f"cannot create {self.path}: {exc}") from exc
        f = self._f
        f.attrs["schema"] = SCHEMA
        f.attrs["schema_version"] = SCHEMA_VERSION
        f.attrs["complete"] = False
        f.attrs["first_seq"] = -1 if first_seq is None else int(first_seq)
        f.attrs["created_utc"] = datetime.now(UTC).isoformat(timespec="milliseconds")
        for key, value in (attrs or {}).items():
            f.attrs[key] = _attr_value(value)
        g = f.create_group("fsr")
        self._ds: dict[str, h5py.Dataset] = {}
        for name, (dtype, tail) in _FSR_FIELDS.items():
            self._ds[name] = g.create_dataset(
                name,
                shape=(0, *tail),
                maxshape=(None, *tail),
                chunks=(CHUNK_ROWS, *tail),
                dtype=dtype,
            )
        self._ds["t_mcu_us"].attrs["unit"] = "us"
        self._ds["t_host_ns"].attrs["unit"] = "ns"
        self._ds["t_host_ns"].attrs["clock"] = "host time.monotonic_ns()"
        self._ds["adc"].attrs["columns"] = "adc0 (A0, left), adc1 (A1, right)"
        self._events = f.create_dataset(
            "events", shape=(0,), maxshape=(None,), chunks=(EVENT_CHUNK_ROWS,), dtype=EVENT_DTYPE
        )
        self._camera: h5py.Dataset | None = None
        if camera:
            cg = f.create_group("camera")
            self._camera = cg.create_dataset(
                "t_host_ns", shape=(0,), maxshape=(None,), chunks=(EVENT_CHUNK_ROWS * 4,),
                dtype="<i8",
            )
            self._camera.attrs["unit"] = "ns"
        f.flush()
        # buffered rows
        self._buf: dict[str, list[np.ndarray]] = {name: [] for name in _FSR_FIELDS}
        self._buf_rows = 0
        self._ev_buf: list[Event] = []
        self._cam_buf: list[int] = []
        # stream state
        self.n_samples = 0  # written + buffered
        self.n_written = 0  # written to the file
        self.n_flushed = 0  # written and flushed
        self.n_events = 0
        self.n_camera_frames = 0
        self.gaps = 0
        self.samples_missing = 0
        self._last_t_mcu: int | None = None
        self._last_seq: int | None = None  # unwrapped
        self._last_led: bool = False
        self._led_on_seen = False
        self.led_on_mcu_us: int | None = None
        self.led_off_mcu_us: int | None = None
        #: (unwrapped seq, t_mcu_us, new LED state, no sample lost before it) of the last edge
        self._prev_edge: tuple[int, int, bool, bool] | None = None
        self.led_glitches = 0
        self.first_t_mcu_us: int | None = None
        self.last_t_mcu_us: int | None = None
        self._rate_hz = float(f.attrs.get("rate_hz", 0) or 0) or None
        self._first_seq = first_seq
        self._last_flush = time.monotonic()
        self._closed = False

    # -- public API ---------------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        return self._closed

    def append(
        self,
        seq: np.ndarray | Sequence[int],
        t_mcu_us_raw: np.ndarray | Sequence[int],
        adc: np.ndarray | Sequence[Sequence[int]],
        flags: np.ndarray | Sequence[int],
        t_host_ns: np.ndarray | Sequence[int],
    ) -> None:
        """Buffer samples (raw wire fields) and flush when due.

        Args:
            seq: (n,) u16 sequence numbers.
            t_mcu_us_raw: (n,) u32 MCU times as sent (wrapping).
            adc: (n, 2) ADC codes.
            flags: (n,) sample flags (bit 0 LED).
            t_host_ns: (n,) host monotonic times in ns.
        """
        self._check_open()
        seq_a = np.asarray(seq, dtype=np.int64).reshape(-1)
        n = seq_a.size
        if n:
            t_raw = np.asarray(t_mcu_us_raw, dtype=np.int64).reshape(-1)
            adc_a = np.asarray(adc, dtype=np.int64).reshape(n, 2)
            flags_a = np.asarray(flags, dtype=np.int64).reshape(-1)
            host_a = np.asarray(t_host_ns, dtype=np.int64).reshape(-1)
            if not (t_raw.size == flags_a.size == host_a.size == n):
                raise ValueError("append: seq, t_mcu_us_raw, flags and t_host_ns differ in length")
            self._append_block(seq_a, t_raw, adc_a, flags_a, host_a)
        self.maybe_flush()

    def append_samples(self, samples: Iterable[Any]) -> None:
        """Buffer samples given as objects with ``seq, t_mcu_us, adc0, adc1, flags, t_host_ns``."""
        rows = [(s.seq, s.t_mcu_us, s.adc0, s.adc1, s.flags, s.t_host_ns) for s in samples]
        if not rows:
            self.maybe_flush()
            return
        a = np.asarray(rows, dtype=np.int64)
        self.append(a[:, 0], a[:, 1], a[:, 2:4], a[:, 4], a[:, 5])

    def add_event(
        self,
        kind: str,
        *,
        t_host_ns: int | None = None,
        t_mcu_us: int | None = None,
        **detail: Any,
    ) -> None:
        """Buffer one event (written with the next flush)."""
        self._check_open()
        self._ev_buf.append(
            Event(
                kind=str(kind),
                t_host_ns=time.monotonic_ns() if t_host_ns is None else int(t_host_ns),
                t_mcu_us=NO_MCU_TIME if t_mcu_us is None else int(t_mcu_us),
                detail=detail,
            )
        )
        self.n_events += 1

    def add_camera_frames(self, t_host_ns: Sequence[int] | np.ndarray) -> None:
        """Buffer host timestamps (ns) of webcam frames (needs ``camera=True``)."""
        self._check_open()
        if self._camera is None:
            raise UsageError("this recording was created without a camera group")
        values = [int(v) for v in np.asarray(t_host_ns, dtype=np.int64).reshape(-1)]
        self._cam_buf.extend(values)
        self.n_camera_frames += len(values)

    def set_sync_schedule(self, mark_ticks: np.ndarray, *, period_us: int) -> None:
        """Store the coded sync's planned marks (``sync/mark_ticks``, see the module doc)."""
        self._check_open()
        ticks = np.asarray(mark_ticks, dtype=np.int64).reshape(-1, 2)
        try:
            g = self._f.require_group("sync")
            ds = g.create_dataset("mark_ticks", data=ticks)
            ds.attrs["columns"] = "dark_start_tick, dark_end_tick (exclusive)"
            self._f.attrs["sync_period_us"] = int(period_us)
        except (OSError, RuntimeError, ValueError) as exc:
            raise self._write_failed(exc) from exc

    def set_attrs(self, **attrs: Any) -> None:
        """Set root attributes (e.g. the camera's video file name)."""
        self._check_open()
        for key, value in attrs.items():
            self._f.attrs[key] = _attr_value(value)

    def maybe_flush(self) -> bool:
        """Flush if the buffer is full or ``flush_interval_s`` passed since the last flush."""
        if self._closed:
            return False
        due = time.monotonic() - self._last_flush >= self.flush_interval_s
        if due or self._buf_rows >= self.flush_rows:
            self.flush()
            return True
        return False

    def flush(self) -> None:
        """Write the buffered rows in one resize+write per dataset, then flush the file.

        Checks the free disk space first; below ``min_free_bytes`` it writes what it has (the
        margin is there for that), closes the file and raises :class:`DiskSpaceError`.
        """
        self._check_open()
        low = self._free_bytes_low()
        if low is not None:
            self.add_event("disk_low", free_bytes=low, margin_bytes=self.min_free_bytes)
            self.close(reason="disk_low")
            raise DiskSpaceError(
                f"disk almost full: {low / 2**20:.0f} MiB free in {self.path.parent} "
                f"(margin {self.min_free_bytes / 2**20:.0f} MiB); recording stopped, "
                f"{self.n_written} samples kept in {self.path}. Free some space."
            )
        try:
            self._write_buffers()
        except (OSError, RuntimeError) as exc:  # h5py reports a failed write as RuntimeError
            raise self._write_failed(exc) from exc

    def _write_failed(self, exc: BaseException) -> RecordingWriteError:
        """Close the file after a failed write; the error to raise."""
        kept = self.n_flushed
        self._closed = True
        # h5py 3.16 / HDF5 2.0 crash (SIGSEGV) when the ids of a file whose write failed are
        # closed or freed. Keep them alive and untouched: the file on disk is what the last
        # successful flush left, like after a kill. A CLI should end with os._exit (see
        # RecordingWriteError.hdf5_broken) so that the library's exit handlers do not either.
        _BROKEN_WRITERS.append(self)
        text = str(exc)
        err: RecordingWriteError
        if getattr(exc, "errno", None) == errno.ENOSPC or "No space left" in text:
            err = DiskSpaceError(
                f"disk full while writing {self.path}; recording stopped, the {kept} samples "
                "flushed before are kept. Free some space."
            )
        else:
            first = text.splitlines()[0] if text else type(exc).__name__
            err = RecordingWriteError(
                f"cannot write {self.path} ({first}); recording stopped, the {kept} samples "
                "flushed before are kept"
            )
        err.hdf5_broken = True
        return err

    def close(self, *, reason: str | None = None, **attrs: Any) -> None:
        """Write everything buffered, mark the file complete and close it. Idempotent."""
        if self._closed:
            return
        try:
            self._write_buffers()
            f = self._f
            for key, value in attrs.items():
                f.attrs[key] = _attr_value(value)
            if reason is not None:
                f.attrs["end_reason"] = reason
            f.attrs["n_samples"] = self.n_written
            f.attrs["gaps"] = self.gaps
            f.attrs["samples_missing"] = self.samples_missing
            f.attrs["end_utc"] = datetime.now(UTC).isoformat(timespec="milliseconds")
            f.attrs["complete"] = True
            f.flush()
        except (OSError, RuntimeError) as exc:
            raise self._write_failed(exc) from exc
        self._closed = True
        try:
            self._f.close()
        except (OSError, RuntimeError) as exc:
            raise self._write_failed(exc) from exc

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        self.close(reason=None if exc is None else f"error: {exc_type.__name__}")

    def check_disk(self) -> None:
        """Raise :class:`DiskSpaceError` if less than ``min_free_bytes`` are free."""
        low = self._free_bytes_low()
        if low is not None:
            raise DiskSpaceError(
                f"not enough free disk space for {self.path}: {low / 2**20:.0f} MiB free in "
                f"{self.path.parent}, need at least {self.min_free_bytes / 2**20:.0f} MiB. "
                "Free some space or record elsewhere."
            )

    # -- internals ----------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise UsageError(f"recording {self.path} is closed")

    def _free_bytes_low(self) -> int | None:
        if self.min_free_bytes <= 0:
            return None
        free = shutil.disk_usage(self.path.parent).free
        return int(free) if free < self.min_free_bytes else None

    def _append_block(
        self,
        seq: np.ndarray,
        t_raw: np.ndarray,
        adc: np.ndarray,
        flags: np.ndarray,
        host: np.ndarray,
    ) -> None:
        t = unwrap_t_mcu_us(t_raw, previous=self._last_t_mcu)
        if self._rate_hz:
            s = unwrap_seq(
                seq,
                t,
                self._rate_hz,
                previous=self._last_seq,
                previous_t_mcu_us=self._last_t_mcu,
            )
        else:
            s = unwrap(seq, 16, previous=self._last_seq)
        # gaps (including one between the previous block and this one)
        if self._last_seq is not None:
            prev_s = self._last_seq
        elif self._first_seq is not None and s[0] >= self._first_seq:
            prev_s = self._first_seq - 1
        else:
            prev_s = s[0] - 1
        d = np.diff(np.concatenate([[prev_s], s])) - 1
        for i in np.flatnonzero(d > 0):
            missing = int(d[i])
            self.gaps += 1
            self.samples_missing += missing
            self.add_event(
                "gap",
                t_host_ns=int(host[i]),
                t_mcu_us=int(t[i]),
                index=self.n_samples + int(i),
                expected_seq=int((s[i] - missing) % 65536),
                got_seq=int(seq[i]),
                missing=missing,
            )
        # LED edges on the MCU clock
        led = (flags & 1).astype(bool)
        prev_led = np.concatenate([[self._last_led], led[:-1]])
        for i in np.flatnonzero(led != prev_led):
            uncertainty = self._edge_uncertainty_us(i, s, t)
            self._check_lone_flip(int(s[i]), int(t[i]), bool(led[i]), uncertainty, host[i])
            if led[i] and not self._led_on_seen:
                self._led_on_seen = True
                self.led_on_mcu_us = int(t[i])
                kind = "led_on"
            elif not led[i] and self.led_off_mcu_us is None:
                self.led_off_mcu_us = int(t[i])
                kind = "led_off"
            else:  # the coded sync's marks (or a second pulse): every switch is kept
                kind = "led_on" if led[i] else "led_off"
            self.add_event(
                kind,
                t_host_ns=int(host[i]),
                t_mcu_us=int(t[i]),
                index=self.n_samples + int(i),
                seq=int(seq[i]),
                uncertainty_us=uncertainty,
            )
        self._last_led = bool(led[-1])
        if self.first_t_mcu_us is None:
            self.first_t_mcu_us = int(t[0])
        self._last_t_mcu = int(t[-1])
        self.last_t_mcu_us = self._last_t_mcu
        self._last_seq = int(s[-1])
        n = seq.size
        self._buf["seq"].append((seq % 65536).astype("<u2"))
        self._buf["t_mcu_us"].append(t)
        self._buf["adc"].append(adc.astype("<u2"))
        self._buf["led"].append(led)
        self._buf["flags"].append(flags.astype("u1"))
        self._buf["t_host_ns"].append(host)
        self._buf_rows += n
        self.n_samples += n

    def _check_lone_flip(self, s: int, t: int, led: bool, uncertainty: int | None,
                         host_ns: Any) -> None:
        """Called at every LED edge (unwrapped seq ``s``, tick ``t``, the new ``led`` state):
        when the previous edge was the sample just before, with no sample lost on either side,
        that sample's flag was a lone flip: write an ``led_glitch`` event and take back the
        on/off times it set. The first LED-on edge never counts (with ``led_ms`` under one
        period the firmware lights the LED for the first sample alone)."""
        prev = self._prev_edge
        first_on = led and not self._led_on_seen
        self._prev_edge = (s, t, led, uncertainty == 0 and not first_on)
        if prev is None or not (prev[3] and uncertainty == 0 and s == prev[0] + 1):
            return
        lone_led = prev[2]
        if not lone_led and self.led_off_mcu_us == prev[1]:
            self.led_off_mcu_us = None
        if lone_led and self.led_on_mcu_us == prev[1]:
            self._led_on_seen = False
            self.led_on_mcu_us = None
        self.led_glitches += 1
        self.add_event("led_glitch", t_host_ns=int(host_ns), t_mcu_us=prev[1], seq=prev[0] % 65536,
                       led=lone_led, next_t_mcu_us=t)
        self._prev_edge = None

    def _edge_uncertainty_us(self, i: int, s: np.ndarray, t: np.ndarray) -> int | None:
        """How far before ``t[i]`` the LED may have switched: the span of the samples lost just
        before sample ``i`` (0 when none was lost: the LED switches at a tick). None if unknown."""
        if i > 0:
            s_prev, t_prev = int(s[i - 1]), int(t[i - 1])
        elif self._last_seq is not None and self._last_t_mcu is not None:
            s_prev, t_prev = self._last_seq, self._last_t_mcu
        elif self._first_seq is not None:  # the first sample received: the stream began earlier
            lost = int(s[i]) - self._first_seq
            if lost <= 0:
                return 0
            return round(lost * 1e6 / self._rate_hz) if self._rate_hz else None
        else:
            return None
        lost = int(s[i]) - s_prev - 1
        if lost <= 0:
            return 0
        return round(lost * (int(t[i]) - t_prev) / (int(s[i]) - s_prev))

    def _write_buffers(self) -> None:
        n = self._buf_rows
        if n:
            start = self.n_written
            for name, ds in self._ds.items():
                block = np.concatenate(self._buf[name])
                ds.resize(start + n, axis=0)
                ds[start : start + n] = block
                self._buf[name] = []
            self._buf_rows = 0
            self.n_written += n
        if self._ev_buf:
            rows = np.empty(len(self._ev_buf), dtype=EVENT_DTYPE)
            for i, ev in enumerate(self._ev_buf):
                rows[i] = (
                    ev.kind,
                    ev.t_host_ns,
                    ev.t_mcu_us,
                    json.dumps(ev.detail, sort_keys=True, default=json_default),
                )
            m = self._events.shape[0]
            self._events.resize(m + rows.size, axis=0)
            self._events[m:] = rows
            self._ev_buf = []
        if self._cam_buf and self._camera is not None:
            m = self._camera.shape[0]
            self._camera.resize(m + len(self._cam_buf), axis=0)
            self._camera[m:] = np.asarray(self._cam_buf, dtype=np.int64)
            self._cam_buf = []
        self._f.flush()
        self.n_flushed = self.n_written
        self._last_flush = time.monotonic()


def _attr_value(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, Mapping | list | tuple):
        return json.dumps(value, sort_keys=True, default=json_default)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bool | int | float | str | np.ndarray):
        return value
    return str(value)


# ----------------------------------------------------------------------------------------------
# reader


class Recording:
    """A ``gripforce.recording`` file loaded into memory (read-only). Use :meth:`open`.

    Attributes:
        path: the file.
        attrs: root attributes (dict).
        schema_version: int.
        complete: False if the recorder did not close the file (crash); the arrays are then
            trimmed to the rows present in every dataset and ``recovered_note`` says what was cut.
        seq: (N,) u16 raw sample numbers.
        t_mcu_us: (N,) int64 unwrapped MCU times in microseconds.
        adc: (N, 2) u16 ADC codes (left, right).
        led: (N,) bool; flags: (N,) u8.
        t_host_ns: (N,) int64 host monotonic times in ns.
        events: list of :class:`Event`.
        camera_t_host_ns: (F,) int64 or None.
    """

    def __init__(self) -> None:  # use Recording.open
        self.path = Path()
        self.attrs: dict[str, Any] = {}
        self.schema_version = SCHEMA_VERSION
        self.complete = True
        self.recovered_note = ""
        self.seq = np.zeros(0, "<u2")
        self.t_mcu_us = np.zeros(0, "<i8")
        self.adc = np.zeros((0, 2), "<u2")
        self.led = np.zeros(0, bool)
        self.mark_ticks: np.ndarray | None = None
        self.flags = np.zeros(0, "u1")
        self.t_host_ns = np.zeros(0, "<i8")
        self.events: list[Event] = []
        self.camera_t_host_ns: np.ndarray | None = None

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> Recording:
        """Read and validate a recording; raise FormatError listing every problem found."""
        path = Path(path)
        hint = "give the .h5 file rig record wrote"
        if path.is_dir():
            raise UsageError(f"{path} is a folder, not a recording; {hint}")
        if not path.is_file():
            raise UsageError(f"recording {path} does not exist; check the path")
        if not h5py.is_hdf5(path):
            raise FormatError(f"{path} is not a gripforce recording: not an HDF5 file; {hint}")
        try:
            f = h5py.File(path, "r")
        except OSError as exc:
            raise FormatError(
                f"{path}: cannot open as HDF5 ({exc}; truncated or damaged?); {hint}"
            ) from exc
        try:
            with f:
                return cls._from_file(path, f)
        except FormatError as exc:
            if "rig " in str(exc):
                raise
            raise FormatError(f"{exc}; {hint}") from exc
        except (OSError, KeyError, ValueError, TypeError) as exc:
            raise FormatError(f"{path}: damaged recording ({exc}); {hint}") from exc

    @classmethod
    def _from_file(cls, path: Path, f: h5py.File) -> Recording:
        problems: list[str] = []
        schema = _to_str(f.attrs.get("schema", ""))
        if schema != SCHEMA:
            got = f"schema {schema!r}" if schema else "no 'schema' attribute"
            raise FormatError(f"{path} is not a gripforce recording ({got}, expected {SCHEMA!r})")
        version = f.attrs.get("schema_version")
        try:
            version = int(version)
        except (TypeError, ValueError):
            problems.append(f"schema_version {version!r} is not an integer")
            version = -1
        if version not in READABLE_VERSIONS and version != -1:
            problems.append(
                f"schema_version {version} is not supported (this reader knows "
                f"{', '.join(map(str, READABLE_VERSIONS))}); update gripforce"
            )
        rec = cls()
        rec.path = path
        rec.schema_version = version
        rec.attrs = {k: _attr_py(v) for k, v in f.attrs.items()}
        rec.complete = bool(rec.attrs.get("complete", False))
        arrays: dict[str, np.ndarray] = {}
        for name, (dtype, tail) in _FSR_FIELDS.items():
            key = f"fsr/{name}"
            if key not in f:
                problems.append(f"missing dataset {key}")
                continue
            ds = f[key]
            if not isinstance(ds, h5py.Dataset):
                problems.append(f"{key} is not a dataset")
                continue
            if ds.dtype != dtype:
                problems.append(f"{key} has dtype {ds.dtype}, expected {dtype}")
            if ds.ndim != 1 + len(tail) or tuple(ds.shape[1:]) != tail:
                want = "(N, " + ", ".join(map(str, tail)) + ")" if tail else "(N,)"
                problems.append(f"{key} has shape {ds.shape}, expected {want}")
                continue
            try:
                arrays[name] = ds[()]
            except OSError as exc:
                problems.append(f"{key} cannot be read ({exc})")
        events: list[Event] = []
        if "events" not in f:
            problems.append("missing dataset events")
        else:
            ev = f["events"]
            names = set(ev.dtype.names or ())
            need = set(EVENT_DTYPE.names or ())
            if not need <= names:
                problems.append(f"events lacks fields {sorted(need - names)}")
            else:
                try:
                    for row in ev[()]:
                        try:
                            detail = json.loads(_to_str(row["detail"]) or "{}")
                        except json.JSONDecodeError:
                            detail = {"raw": _to_str(row["detail"])}
                            problems.append(f"events: detail is not JSON: {detail['raw']!r}")
                        events.append(
                            Event(
                                kind=_to_str(row["kind"]),
                                t_host_ns=int(row["t_host_ns"]),
                                t_mcu_us=int(row["t_mcu_us"]),
                                detail=detail,
                            )
                        )
                except OSError as exc:
                    problems.append(f"events cannot be read ({exc})")
        if "sync/mark_ticks" in f:
            mt = f["sync/mark_ticks"]
            if not isinstance(mt, h5py.Dataset) or mt.ndim != 2 or mt.shape[1] != 2:
                problems.append("sync/mark_ticks is not an (M, 2) dataset")
            else:
                rec.mark_ticks = mt[()].astype(np.int64)
        if "camera" in f:
            if "camera/t_host_ns" not in f:
                problems.append("camera group without camera/t_host_ns")
            else:
                rec.camera_t_host_ns = f["camera/t_host_ns"][()].astype(np.int64)
        lengths = {name: a.shape[0] for name, a in arrays.items()}
        if lengths and len(set(lengths.values())) > 1:
            if rec.complete:
                problems.append(f"fsr datasets differ in length: {lengths}")
            else:
                n = min(lengths.values())
                rec.recovered_note = f"datasets trimmed to {n} rows after an unclean end: {lengths}"
                arrays = {k: v[:n] for k, v in arrays.items()}
        if not rec.complete and "t_host_ns" in arrays and not problems:
            # rows allocated by a write that never reached the disk hold the fill value 0
            host = arrays["t_host_ns"]
            written = np.flatnonzero(host != 0)
            n = int(written[-1]) + 1 if written.size else 0
            if n < host.shape[0]:
                note = f"{host.shape[0] - n} unwritten rows at the end dropped"
                rec.recovered_note = f"{rec.recovered_note}; {note}" if rec.recovered_note else note
                arrays = {k: v[:n] for k, v in arrays.items()}
        if problems:
            raise FormatError(f"{path}: invalid gripforce recording: " + "; ".join(problems))
        rec.seq = arrays["seq"]
        rec.t_mcu_us = arrays["t_mcu_us"].astype(np.int64)
        rec.adc = arrays["adc"]
        rec.led = arrays["led"].astype(bool)
        rec.flags = arrays["flags"]
        rec.t_host_ns = arrays["t_host_ns"].astype(np.int64)
        rec.events = events
        if not rec.complete:
            why = "the recorder did not close this file (crash or kill)"
            rec.recovered_note = f"{why}; {rec.recovered_note}" if rec.recovered_note else why
        return rec

    # -- derived quantities -------------------------------------------------------------------

    @property
    def n_samples(self) -> int:
        return int(self.seq.shape[0])

    @property
    def rate_hz(self) -> float | None:
        """Nominal sample rate from the attrs (None if absent)."""
        v = self.attrs.get("rate_hz")
        try:
            return float(v) if v not in (None, "") else None
        except (TypeError, ValueError):
            return None

    def seq_unwrapped(self) -> np.ndarray:
        """(N,) int64 sample numbers since the start, wrap- and gap-aware (:func:`unwrap_seq`)."""
        return unwrap_seq(self.seq, self.t_mcu_us, self.rate_hz)

    def gaps(self) -> np.ndarray:
        """(G, 2) int64 ``(index, missing)`` sequence gaps (see :func:`find_gaps`), including
        samples lost before the first one received (the stream starts at attr ``first_seq``)."""
        try:
            first = int(self.attrs.get("first_seq", 0))
        except (TypeError, ValueError):
            first = 0
        return find_gaps(self.seq_unwrapped(), first_seq=None if first < 0 else first)

    def duration_s(self) -> float:
        """MCU time from the first to the last sample plus one sample period, in seconds."""
        if self.n_samples == 0:
            return 0.0
        span = (int(self.t_mcu_us[-1]) - int(self.t_mcu_us[0])) * 1e-6
        rate = self.rate_hz
        return span + (1.0 / rate if rate else 0.0)

    def measured_rate_hz(self) -> float | None:
        """Samples per second on the MCU clock (counting lost samples), or None."""
        if self.n_samples < 2:
            return None
        s = self.seq_unwrapped()
        span_s = (int(self.t_mcu_us[-1]) - int(self.t_mcu_us[0])) * 1e-6
        return float(s[-1] - s[0]) / span_s if span_s > 0 else None

    def events_of(self, kind: str) -> list[Event]:
        return [e for e in self.events if e.kind == kind]

    def led_glitch_times_us(self) -> set[int]:
        """MCU times of the LED edges that belong to a lone one-sample flip (``led_glitch``
        events: the lone sample's tick and the next one's); the alignment ignores them."""
        out: set[int] = set()
        for e in self.events_of("led_glitch"):
            out.add(int(e.t_mcu_us))
            nxt = e.detail.get("next_t_mcu_us") if isinstance(e.detail, dict) else None
            if isinstance(nxt, int):
                out.add(nxt)
        return out

    # -- sync -----------------------------------------------------------------------------------

    @property
    def sync_mode(self) -> str:
        """"coded" (the LED played the session's marks) or "pulse" (version 1 files too)."""
        return str(self.attrs.get("sync_mode") or "pulse")

    @property
    def session_id(self) -> int | None:
        """The session's 32-bit id (root attr ``session_id``), None in files without one."""
        v = self.attrs.get("session_id")
        try:
            return None if v is None or int(v) < 0 else int(v)
        except (TypeError, ValueError):
            return None

    @property
    def period_us(self) -> int | None:
        """The MCU sample period (us) the sync schedule was computed with."""
        v = self.attrs.get("sync_period_us")
        if v is None and self.rate_hz:
            v = 4 * round(250_000 / self.rate_hz)
        try:
            return None if v is None else int(v)
        except (TypeError, ValueError):
            return None

    def tick0_mcu_us(self) -> int:
        """MCU time (us) of the stream's tick 0 (the first sample, LED on), from the samples.

        Raises:
            FormatError: no samples or no period to count ticks with.
        """
        period = self.period_us
        if self.n_samples == 0 or not period:
            raise FormatError(f"{self.path}: no samples or sample period to place the sync ticks")
        return int(self.t_mcu_us[0]) - int(self.seq_unwrapped()[0]) * period

    def tick_index(self) -> np.ndarray:
        """(N,) int64 tick number of every sample since the stream's first tick."""
        period = self.period_us
        if not period:
            raise FormatError(f"{self.path}: no sample period to count ticks with")
        return np.rint((self.t_mcu_us - self.tick0_mcu_us()) / period).astype(np.int64)

    def coded_marks_mcu_us(self) -> np.ndarray:
        """(M, 2) int64 MCU times (us) of each mark's dark start and end (LED on again).

        Raises:
            FormatError: the recording is not a coded-sync recording.
        """
        if self.sync_mode != "coded" or self.mark_ticks is None:
            raise FormatError(
                f"{self.path}: not a coded-sync recording (sync_mode {self.sync_mode!r}); "
                "it can only be aligned by its LED pulse"
            )
        period = self.period_us
        assert period is not None
        return self.tick0_mcu_us() + self.mark_ticks * period

    def led_schedule_mismatches(self) -> np.ndarray:
        """Indices of samples whose LED flag differs from the stored schedule (coded files).

        The schedule says what the firmware was told to play; the flags say what it did. An
        empty array means they agree tick for tick over every sample received.
        """
        from dataset.synccode import led_flags_for_ticks

        sid = self.session_id
        period = self.period_us
        led_ms = self.attrs.get("led_ms")
        if self.sync_mode != "coded" or sid is None or not period or led_ms is None:
            raise FormatError(f"{self.path}: not a coded-sync recording")
        ticks = self.tick_index()
        want = led_flags_for_ticks(int(ticks[-1]) + 1, sid, period, int(led_ms))[ticks]
        stored = led_flags_for_ticks(int(ticks[-1]) + 1, None, period, int(led_ms))
        for a, b in self.mark_ticks if self.mark_ticks is not None else ():
            stored[a:b] = False
        if not np.array_equal(stored[ticks], want):
            raise FormatError(f"{self.path}: sync/mark_ticks differs from the schedule of "
                              f"session_id {sid}: the file was altered")
        return np.flatnonzero(self.led != want)

    def led_edges_mcu_us(self) -> tuple[int, int | None]:
        """MCU times (us, unwrapped) of the LED switching on and off.

        Taken from the ``led_on``/``led_off`` events, falling back to the per-sample LED flag.
        ``off`` is None when the LED was still on at the last sample (stopped early). In a
        coded-sync recording ``off`` is the end of the LED window, not a mark.

        Raises:
            FormatError: the recording never saw the LED on.
        """
        ignored = self.led_glitch_times_us()
        on = [e.t_mcu_us for e in self.events_of("led_on")
              if e.t_mcu_us != NO_MCU_TIME and e.t_mcu_us not in ignored]
        off = [e.t_mcu_us for e in self.events_of("led_off")
               if e.t_mcu_us != NO_MCU_TIME and e.t_mcu_us not in ignored]
        if self.sync_mode == "coded" and self.mark_ticks is not None and on:
            dark = set(int(t) for t in self.coded_marks_mcu_us()[:, 0])
            return on[0], next((t for t in off if t > on[0] and t not in dark), None)
        if on:
            on_us = on[0]
            later = [t for t in off if t > on_us]
            return on_us, (later[0] if later else None)
        idx = np.flatnonzero(self.led)
        if idx.size == 0:
            raise FormatError(f"{self.path}: no sample has the LED on; cannot find the LED edges")
        on_us = int(self.t_mcu_us[idx[0]])
        after = np.flatnonzero(~self.led[idx[0] :])
        off_us = int(self.t_mcu_us[idx[0] + after[0]]) if after.size else None
        return on_us, off_us

    def summary(self) -> dict[str, Any]:
        """A JSON-able summary (what ``rig inspect`` prints)."""
        counts: dict[str, int] = {}
        for e in self.events:
            n = int(e.detail.get("count", 1)) if isinstance(e.detail, dict) else 1
            counts[e.kind] = counts.get(e.kind, 0) + n
        # totals written at close win over the events (a decoder may cap its event list)
        for kind, attr in (("crc_error", "crc_errors"), ("junk", "junk_bytes"),
                           ("overflow", "overflows"), ("stall", "stalls")):
            try:
                total = int(self.attrs.get(attr, 0))
            except (TypeError, ValueError):
                total = 0
            if total > counts.get(kind, 0):
                counts[kind] = total
        gaps = self.gaps()
        try:
            on_us, off_us = self.led_edges_mcu_us()
        except FormatError:
            on_us, off_us = None, None
        t0 = int(self.t_mcu_us[0]) if self.n_samples else None
        host_span = (
            (int(self.t_host_ns[-1]) - int(self.t_host_ns[0])) * 1e-9 if self.n_samples > 1 else 0.0
        )
        rate = self.measured_rate_hz()
        stop = self.events_of("stop")
        return {
            "path": str(self.path),
            "schema": SCHEMA,
            "schema_version": self.schema_version,
            "complete": self.complete,
            "recovered_note": self.recovered_note,
            "end_reason": _to_str(self.attrs.get("end_reason", "")),
            "samples": self.n_samples,
            "duration_s": round(self.duration_s(), 6),
            "host_duration_s": round(host_span, 6),
            "rate_hz_nominal": self.rate_hz,
            "rate_hz_measured": None if rate is None else round(rate, 4),
            "gaps": int(gaps.shape[0]),
            "samples_missing": int(gaps[:, 1].sum()) if gaps.size else 0,
            "crc_errors": counts.get("crc_error", 0),
            "junk_bytes": counts.get("junk", 0),
            "overflows": counts.get("overflow", 0),
            "stalls": counts.get("stall", 0),
            "led_glitches": counts.get("led_glitch", 0),
            "led_on_mcu_us": on_us,
            "led_off_mcu_us": off_us,
            "sync_mode": self.sync_mode,
            "session_id": self.session_id,
            "sync_marks": None if self.mark_ticks is None else int(self.mark_ticks.shape[0]),
            "led_on_s": None if on_us is None or t0 is None else (on_us - t0) * 1e-6,
            "led_off_s": None if off_us is None or t0 is None else (off_us - t0) * 1e-6,
            "events": counts,
            "camera_frames": (
                None if self.camera_t_host_ns is None else int(self.camera_t_host_ns.size)
            ),
            "stopped_by": stop[-1].detail.get("reason") if stop else None,
            "firmware_version": _to_str(self.attrs.get("firmware_version", "")),
            "subject": _to_str(self.attrs.get("subject", "")),
            "start_utc": _to_str(self.attrs.get("start_utc", "")),
        }


def _attr_py(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v
