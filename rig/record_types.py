"""What :func:`rig.recorder.record` takes and gives: its configuration, the live status and the
result of a recording."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dataset.errors import UsageError
from dataset.synccode import MAX_SESSION_ID, SYNC_CODED, SYNC_MODES

END_REASONS = ("duration", "max_samples", "stopped", "interrupted", "device_lost",
               "device_reset", "disk_full", "write_error")


@dataclass(frozen=True, kw_only=True)
class RecordConfig:
    """What to record and where. Validated on construction (UsageError)."""

    # serial port URL (``/dev/ttyACM0``, a pty path, ``socket://``, ``spy://``...)
    port: str
    # output HDF5 file (``.h5``); never overwritten unless ``force``
    output: str | os.PathLike[str]
    # stop after this much MCU time, seconds (None: until stopped)
    duration_s: float | None = None
    # stop after this many samples (None: no limit)
    max_samples: int | None = None
    # sample rate, Hz (firmware range 10..1000)
    rate_hz: int = 100
    # LED on-time from the first sample, ms (firmware range 1..86400000)
    led_ms: int = 100_000
    # "coded" (the LED plays the session's dark marks, dataset/synccode.py) or "pulse" (one
    # on/off pulse, protocol 1 firmware); coded falls back to pulse on protocol 1 firmware
    sync: str = SYNC_CODED
    # the session's 32-bit id (stored as attr ``session_id``, sent to the firmware in the
    # coded mode); None: drawn at random
    session_id: int | None = None
    # free-text subject id and notes, stored as attrs
    subject: str = ""
    notes: str = ""
    # webcam index (or a video file/URL, for tests) to capture beside the recording; None: off
    camera: int | str | None = None
    # overwrite an existing output (and video) file
    force: bool = False
    # calibration JSON (``gripforce.calibration``) for newtons in the live status; None: counts
    calibration: str | os.PathLike[str] | None = None
    # serial baud rate (ignored by a pty)
    baud: int = 115_200
    # seconds without a sample that count as a stall (reported live and as an event)
    stall_s: float = 1.0
    # longest time samples wait in memory before being written and flushed, seconds
    flush_interval_s: float = 0.5
    # free-space margin on the output's disk, bytes (checked at start and before each flush)
    min_free_bytes: int = 64 * 2**20
    # seconds between on_status callbacks
    status_interval_s: float = 0.1
    # a grip protocol (rig.grip_protocol.GripProtocol) to guide the participant: its target
    # is in the live status, its targets and phase changes go into the events; None: off
    protocol: Any = None

    def __post_init__(self) -> None:
        if not str(self.port):
            raise UsageError("--port is required (e.g. /dev/ttyACM0; `rig ports` lists them)")
        if not str(self.output):
            raise UsageError("-o/--output is required")
        if self.duration_s is not None and not self.duration_s > 0:
            raise UsageError(f"--duration must be > 0 s, got {self.duration_s}")
        if self.max_samples is not None and self.max_samples < 1:
            raise UsageError(f"max_samples must be >= 1, got {self.max_samples}")
        if not 10 <= int(self.rate_hz) <= 1000 or int(self.rate_hz) != self.rate_hz:
            raise UsageError(f"--rate must be an integer 10..1000 Hz, got {self.rate_hz}")
        if not 1 <= int(self.led_ms) <= 86_400_000 or int(self.led_ms) != self.led_ms:
            raise UsageError(f"--led-ms must be an integer 1..86400000 ms, got {self.led_ms}")
        if self.sync not in SYNC_MODES:
            raise UsageError(f"--sync must be one of {', '.join(SYNC_MODES)}, got {self.sync!r}")
        if self.session_id is not None and not 0 <= int(self.session_id) <= MAX_SESSION_ID:
            raise UsageError(f"session id must be 0..{MAX_SESSION_ID}, got {self.session_id}")
        if not self.stall_s > 0:
            raise UsageError(f"stall_s must be > 0, got {self.stall_s}")
        if not 0 < self.flush_interval_s <= 1.0:
            raise UsageError(f"flush_interval_s must be in (0, 1] s, got {self.flush_interval_s}")
        if isinstance(self.camera, int) and self.camera < 0:
            raise UsageError(f"--camera must be an index >= 0 or 'none', got {self.camera}")

    @property
    def output_path(self) -> Path:
        return Path(self.output)

    @property
    def video_path(self) -> Path:
        """Where the webcam video goes: ``<output stem>.camera.mp4`` beside the recording."""
        p = self.output_path
        return p.with_name(p.stem + ".camera.mp4")


@dataclass(frozen=True, kw_only=True)
class RecordStatus:
    """A snapshot for the live view (``on_status``), about every ``status_interval_s``.

    ``history_adc`` is (K, 2) recent ADC codes (left, right), ``force_N`` the last sample in
    newtons when a calibration was given. ``messages`` are one-off lines to show (stalls, device
    errors) since the previous status.
    """

    elapsed_s: float
    mcu_elapsed_s: float
    n_samples: int
    rate_hz: float
    led: bool | None
    gaps: int
    samples_missing: int
    crc_errors: int
    junk_bytes: int
    overflows: int
    stalled: bool
    stall_s: float
    stalls: int
    last_adc: tuple[int, int] | None
    history_adc: np.ndarray
    force_N: tuple[float, float] | None
    camera_frames: int
    messages: tuple[str, ...] = ()
    duration_s: float | None = None
    # with a protocol: rig.grip_protocol.ProtocolGuide.status() at the last sample
    guide: dict[str, Any] | None = None


@dataclass(frozen=True, kw_only=True)
class RecordResult:
    """How a recording ended. ``ok`` is False for device loss and a full disk."""

    path: Path
    end_reason: str
    message: str
    n_samples: int
    duration_s: float
    elapsed_s: float
    gaps: int
    samples_missing: int
    crc_errors: int
    junk_bytes: int
    overflows: int
    stalls: int
    camera_frames: int = 0
    video_path: Path | None = None
    firmware_version: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    # HDF5 failed a write (see RecordingWriteError.hdf5_broken): a CLI should os._exit
    hdf5_broken: bool = False

    @property
    def ok(self) -> bool:
        return self.end_reason in ("duration", "max_samples", "stopped", "interrupted")
