"""What the writer and the reader of a recording share (docs/formats/recording.md).

The schema name and versions, the layout of the ``fsr`` datasets and of the events table, the
:class:`Event` row, and the pure wrap-around helpers for the wire's counters (``seq`` wraps at
2**16, ``t_mcu_us`` at 2**32). :mod:`dataset.recording` re-exports all of it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import h5py
import numpy as np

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

#: Name -> (dtype, shape after the row axis) of each dataset in the ``fsr`` group.
FSR_FIELDS: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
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


def to_str(v: Any) -> str:
    """An HDF5 string attribute or field (bytes or str) as str."""
    return v.decode("utf-8") if isinstance(v, bytes) else str(v)
