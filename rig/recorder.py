"""``rig record``: stream the rig into a ``gripforce.recording`` file that survives crashes.

:func:`record` opens the rig, checks its firmware, sets the rate, starts the stream (the LED goes
on at the first sample), writes samples and events through :class:`dataset.recording.
RecordingWriter` (buffered, flushed at least twice a second) and stops on

- ``stop`` (a ``threading.Event``; the CLI sets it on Ctrl-C / SIGTERM) -> ``"stopped"``,
- ``duration_s`` of MCU time (host time + 1 s as a fallback when the stream stalls) or
  ``max_samples`` -> ``"duration"`` / ``"max_samples"``,
- device loss (port error, EOF, the simulator closing its pty) -> ``"device_lost"``,
- the disk filling up (free space below ``min_free_bytes``) -> ``"disk_full"``.

Whatever the reason, the file is closed in ``finally`` with every sample received before the end
(``complete = True``, ``end_reason``). A SIGKILL loses at most the last flush interval.
"""

from __future__ import annotations

import contextlib
import os
import platform
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from dataset.errors import UsageError
from dataset.recording import RecordingWriter
from dataset.synccode import SYNC_CODED, SYNC_PULSE
from rig.errors import FirmwareMismatchError, RigError
from rig.record_loop import HISTORY_LEN, RecordLoop
from rig.record_types import END_REASONS, RecordConfig, RecordResult, RecordStatus

__all__ = [
    "END_REASONS",
    "HISTORY_LEN",
    "SUPPORTED_FIRMWARE_MAJOR",
    "RecordConfig",
    "RecordLoop",
    "RecordResult",
    "RecordStatus",
    "check_firmware",
    "choose_sync",
    "draw_session_id",
    "record",
]

#: Firmware major versions this host can record from.
SUPPORTED_FIRMWARE_MAJOR = (1,)


def _load_calibration(path: str | os.PathLike[str] | None) -> Callable[[np.ndarray], Any] | None:
    """A function (2,) counts -> (left_N, right_N), or None without a calibration."""
    if path is None:
        return None
    if not Path(path).is_file():
        raise UsageError(f"--calibration {path}: no such file")
    try:
        from dataset import calibration as calmod  # written by the calibration helper
    except ImportError as exc:  # pragma: no cover - until dataset/calibration.py exists
        raise UsageError(
            "--calibration needs dataset/calibration.py, which is not available in this build"
        ) from exc
    cal = calmod.Calibration.load(path)
    missing = [k for k in ("left", "right") if k not in cal.sensors]
    if missing:
        raise UsageError(f"calibration {path} has no curve for sensor(s) {', '.join(missing)}")

    def convert(counts: np.ndarray) -> tuple[float, float]:
        force, _flags = cal.apply(np.asarray(counts, dtype=np.int64).reshape(1, 2))
        return float(force[0, 0]), float(force[0, 1])

    return convert


def check_firmware(info: Any) -> None:
    """Raise FirmwareMismatchError unless the firmware's major version is supported."""
    version = str(getattr(info, "firmware_version", ""))
    try:
        major = int(version.split(".")[0])
    except ValueError:
        major = -1
    if major not in SUPPORTED_FIRMWARE_MAJOR:
        raise FirmwareMismatchError(
            f"firmware {version or '(unknown)'} is not supported by this host (needs "
            f"{' or '.join(f'{m}.x' for m in SUPPORTED_FIRMWARE_MAJOR)}); flash the firmware "
            "that matches this gripforce version with 'rig flash'"
        )


def choose_sync(requested: str, protocol_version: int) -> tuple[str, str]:
    """The sync mode to record with and a note when it differs from the one requested.

    The coded sync needs protocol 2; protocol 1 firmware records the single pulse."""
    if requested == SYNC_CODED and protocol_version < 2:
        return SYNC_PULSE, (
            f"the firmware speaks protocol {protocol_version}, which has no coded sync: "
            "recording with the single LED pulse (flash the current firmware for the coded "
            "sync)")
    return requested, ""


def draw_session_id() -> int:
    """A random 32-bit session id (``secrets``: independent of any seeded generator)."""
    import secrets

    return secrets.randbits(32)


def _open_rig(config: RecordConfig) -> Any:
    from rig.device import Rig  # imported late: the recorder's pure parts need no pyserial

    return Rig.open(config.port, baud=config.baud)


def record(
    config: RecordConfig,
    *,
    stop: threading.Event | None = None,
    on_status: Callable[[RecordStatus], None] | None = None,
    rig_factory: Callable[[RecordConfig], Any] | None = None,
    outlet: Any | None = None,
) -> RecordResult:
    """Record until stopped, the duration or sample limit, device loss or a full disk.

    Args:
        config: what to record.
        stop: set it (from any thread or a signal handler) to end the recording cleanly.
        on_status: called with a :class:`RecordStatus` about every ``config.status_interval_s``
            (and once at the end) from the recording thread; keep it fast.
        rig_factory: opens the rig (default ``rig.device.Rig.open(config.port)``); for tests.
        outlet: a side branch fed every written batch (``rig.lsl.FsrOutlet``: ``open(rate_hz=,
            file_name=, attrs=)``, ``put(batch)`` that never blocks, ``close()``). Its errors
            end the outlet, never the recording.

    Returns:
        The :class:`RecordResult`; ``result.ok`` is False after device loss or a full disk (the
        file is valid and closed either way).

    Raises:
        UsageError: the output exists (without ``force``), bad arguments, no camera.
        DiskSpaceError: not enough free space before anything was recorded.
        RigError: the rig cannot be opened or answers wrongly before the recording starts.
    """
    _check_output(config)
    to_newtons = _load_calibration(config.calibration)
    stop = stop or threading.Event()
    camera = _open_camera(config)
    writer: RecordingWriter | None = None
    rig = None
    try:
        rig = (rig_factory or _open_rig)(config)
        info = rig.info()
        check_firmware(info)
        if int(info.rate_hz) != config.rate_hz:
            rig.set_rate(config.rate_hz)
        sync_mode, sync_note = choose_sync(config.sync, int(info.protocol_version))
        session_id = (draw_session_id() if config.session_id is None
                      else int(config.session_id))
        writer = _open_writer(config, _recording_attrs(config, info, sync_mode, session_id),
                              camera)
        loop = RecordLoop(config, rig, writer, camera, stop, on_status, to_newtons)
        loop.outlet = outlet
        loop.firmware_version = str(info.firmware_version)
        loop.sync_mode, loop.session_id = sync_mode, session_id
        if sync_note:
            loop.messages.append(sync_note)
            writer.set_attrs(sync_note=sync_note)
        return loop.run()
    finally:
        _close_all(camera, rig, writer)


def _check_output(config: RecordConfig) -> None:
    """Refuse an existing output (without ``force``) or one in a missing folder."""
    out = config.output_path
    if out.exists() and not config.force:
        raise UsageError(
            f"{out} exists; refusing to overwrite it. Choose another name or use --force."
        )
    if not out.parent.is_dir():
        raise UsageError(f"cannot write {out}: directory {out.parent} does not exist")


def _open_camera(config: RecordConfig) -> Any | None:
    """The webcam capture of ``config.camera`` (not started yet), or None without one."""
    if config.camera is None:
        return None
    from rig.camera import CameraCapture

    return CameraCapture(config.camera, config.video_path, force=config.force)


def _recording_attrs(
    config: RecordConfig, info: Any, sync_mode: str, session_id: int
) -> dict[str, Any]:
    """The recording file's attributes: the request, the firmware's info, the host."""
    return {
        "sync_mode": sync_mode,
        "session_id": session_id,
        "sync_requested": config.sync,
        "port": str(config.port),
        "rate_hz": int(config.rate_hz),
        "led_ms": int(config.led_ms),
        "subject": config.subject,
        "notes": config.notes,
        "firmware_version": str(info.firmware_version),
        "protocol_version": int(info.protocol_version),
        "firmware_build": str(getattr(info, "build", "")),
        "firmware_info": str(getattr(info, "text", "")),
        "led_pin": int(getattr(info, "led_pin", -1)),
        "baud": int(getattr(info, "baud", config.baud)),
        "host": platform.node(),
        "recorder": "gripforce " + _version(),
        "duration_s_requested": -1.0 if config.duration_s is None else config.duration_s,
        "max_samples_requested": -1 if config.max_samples is None else config.max_samples,
        "calibration_file": "" if config.calibration is None else str(config.calibration),
        "camera": "" if config.camera is None else str(config.camera),
        "grip_protocol": "" if config.protocol is None else str(config.protocol.name),
    }


def _open_writer(config: RecordConfig, attrs: dict[str, Any], camera: Any | None
                 ) -> RecordingWriter:
    """Create the recording file; start the camera (when there is one) and note its video."""
    writer = RecordingWriter(
        config.output_path,
        attrs=attrs,
        force=config.force,
        flush_interval_s=config.flush_interval_s,
        min_free_bytes=config.min_free_bytes,
        camera=camera is not None,
    )
    if camera is not None:
        camera.start()
        writer.set_attrs(
            video_file=config.video_path.name,
            video_fps=camera.fps,
            video_size=list(camera.frame_size),
        )
    return writer


def _close_all(camera: Any | None, rig: Any | None, writer: RecordingWriter | None) -> None:
    """Stop the camera, stop and close the rig, close a writer left open (an error)."""
    if camera is not None:
        camera.stop()
    if rig is not None:
        with contextlib.suppress(RigError, OSError):
            if getattr(rig, "is_streaming", False):
                rig.stop()
        with contextlib.suppress(RigError, OSError):
            rig.close()
    if writer is not None and not writer.closed:
        writer.close(reason="error")


def _version() -> str:
    try:
        from rig import __version__

        return str(__version__)
    except ImportError:  # pragma: no cover
        return "?"
