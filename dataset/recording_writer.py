"""The writer of the raw recording format (``gripforce.recording``, see :mod:`dataset.recording`).

:class:`RecordingWriter` appends samples, events and camera frame times to a crash-safe HDF5
file: blocks of rows are written and flushed at least every ``flush_interval_s``, and a file
that was not closed keeps ``complete = False``. Its errors are :class:`RecordingWriteError` and
:class:`DiskSpaceError`. :mod:`dataset.recording` re-exports all three.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import time
from collections.abc import Iterable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from dataset.errors import GripforceError, UsageError
from dataset.jsonutil import json_default
from dataset.recording_format import (
    CHUNK_ROWS,
    EVENT_CHUNK_ROWS,
    EVENT_DTYPE,
    FSR_FIELDS,
    NO_MCU_TIME,
    SCHEMA,
    SCHEMA_VERSION,
    Event,
    unwrap,
    unwrap_seq,
    unwrap_t_mcu_us,
)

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
        for name, (dtype, tail) in FSR_FIELDS.items():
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
        self._buf: dict[str, list[np.ndarray]] = {name: [] for name in FSR_FIELDS}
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
