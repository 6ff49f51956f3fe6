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

This module is the reader (:class:`Recording`). The writer is in :mod:`dataset.recording_writer`,
the layout and wrap-around helpers both share in :mod:`dataset.recording_format`; every public
name of the two is re-exported here. Pure file I/O; nothing is imported from ``rig``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from dataset.errors import FormatError, UsageError
from dataset.recording_format import (
    CHUNK_ROWS,
    EVENT_CHUNK_ROWS,
    EVENT_DTYPE,
    EVENT_KINDS,
    FSR_FIELDS,
    NO_MCU_TIME,
    READABLE_VERSIONS,
    SCHEMA,
    SCHEMA_VERSION,
    Event,
    find_gaps,
    to_str,
    unwrap,
    unwrap_seq,
    unwrap_t_mcu_us,
)
from dataset.recording_writer import DiskSpaceError, RecordingWriteError, RecordingWriter
from dataset.schema import check_schema

__all__ = [
    "CHUNK_ROWS",
    "EVENT_CHUNK_ROWS",
    "EVENT_DTYPE",
    "EVENT_KINDS",
    "NO_MCU_TIME",
    "READABLE_VERSIONS",
    "SCHEMA",
    "SCHEMA_VERSION",
    "DiskSpaceError",
    "Event",
    "Recording",
    "RecordingWriteError",
    "RecordingWriter",
    "find_gaps",
    "unwrap",
    "unwrap_seq",
    "unwrap_t_mcu_us",
]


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
        rec = cls()
        rec.path = path
        rec.schema_version = _schema_version(path, f)
        rec.attrs = {k: _attr_py(v) for k, v in f.attrs.items()}
        rec.complete = bool(rec.attrs.get("complete", False))
        arrays = _read_fsr(f, problems)
        events = _read_events(f, problems)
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
        arrays, rec.recovered_note = _trim_unclean(arrays, rec.complete, problems)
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
            "end_reason": to_str(self.attrs.get("end_reason", "")),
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
            "firmware_version": to_str(self.attrs.get("firmware_version", "")),
            "subject": to_str(self.attrs.get("subject", "")),
            "start_utc": to_str(self.attrs.get("start_utc", "")),
        }


def _attr_py(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


def _schema_version(path: Path, f: h5py.File) -> int:
    """The file's schema version, after :func:`dataset.schema.check_schema`."""
    return check_schema(path, f.attrs.get("schema"), f.attrs.get("schema_version"),
                        expected_name=SCHEMA, supported_versions=READABLE_VERSIONS,
                        what="recording")


def _read_fsr(f: h5py.File, problems: list[str]) -> dict[str, np.ndarray]:
    """The ``fsr`` datasets that have the layout of :data:`FSR_FIELDS`, by name; what is
    missing or wrong is added to ``problems``."""
    arrays: dict[str, np.ndarray] = {}
    for name, (dtype, tail) in FSR_FIELDS.items():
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
    return arrays


def _read_events(f: h5py.File, problems: list[str]) -> list[Event]:
    """The events table as :class:`Event` rows; what is missing or unreadable is added to
    ``problems`` (a detail that is not JSON is kept as ``{"raw": text}``)."""
    events: list[Event] = []
    if "events" not in f:
        problems.append("missing dataset events")
        return events
    ev = f["events"]
    names = set(ev.dtype.names or ())
    need = set(EVENT_DTYPE.names or ())
    if not need <= names:
        problems.append(f"events lacks fields {sorted(need - names)}")
        return events
    try:
        for row in ev[()]:
            try:
                detail = json.loads(to_str(row["detail"]) or "{}")
            except json.JSONDecodeError:
                detail = {"raw": to_str(row["detail"])}
                problems.append(f"events: detail is not JSON: {detail['raw']!r}")
            events.append(
                Event(
                    kind=to_str(row["kind"]),
                    t_host_ns=int(row["t_host_ns"]),
                    t_mcu_us=int(row["t_mcu_us"]),
                    detail=detail,
                )
            )
    except OSError as exc:
        problems.append(f"events cannot be read ({exc})")
    return events


def _trim_unclean(arrays: dict[str, np.ndarray], complete: bool, problems: list[str]
                  ) -> tuple[dict[str, np.ndarray], str]:
    """(arrays, recovered note). Datasets of different lengths are a problem in a complete
    file; in one the recorder did not close they are trimmed to the shortest, and (when
    nothing else is wrong) rows at the end that were never written (host time 0) dropped."""
    note = ""
    lengths = {name: a.shape[0] for name, a in arrays.items()}
    if lengths and len(set(lengths.values())) > 1:
        if complete:
            problems.append(f"fsr datasets differ in length: {lengths}")
        else:
            n = min(lengths.values())
            note = f"datasets trimmed to {n} rows after an unclean end: {lengths}"
            arrays = {k: v[:n] for k, v in arrays.items()}
    if not complete and "t_host_ns" in arrays and not problems:
        # rows allocated by a write that never reached the disk hold the fill value 0
        host = arrays["t_host_ns"]
        written = np.flatnonzero(host != 0)
        n = int(written[-1]) + 1 if written.size else 0
        if n < host.shape[0]:
            dropped = f"{host.shape[0] - n} unwritten rows at the end dropped"
            note = f"{note}; {dropped}" if note else dropped
            arrays = {k: v[:n] for k, v in arrays.items()}
    return arrays, note
