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
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from dataset.errors import UsageError
from dataset.recording import (
    DiskSpaceError,
    RecordingWriteError,
    RecordingWriter,
    unwrap_t_mcu_us,
)
from dataset.synccode import (
    MAX_SESSION_ID,
    SYNC_CODED,
    SYNC_MODES,
    SYNC_PULSE,
    mark_schedule_ticks,
)
from rig.errors import FirmwareMismatchError, RigConnectionError, RigError

#: Firmware major versions this host can record from.
SUPPORTED_FIRMWARE_MAJOR = (1,)
#: Samples of history kept for the live view's sparkline.
HISTORY_LEN = 400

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
    out = config.output_path
    if out.exists() and not config.force:
        raise UsageError(
            f"{out} exists; refusing to overwrite it. Choose another name or use --force."
        )
    if not out.parent.is_dir():
        raise UsageError(f"cannot write {out}: directory {out.parent} does not exist")
    to_newtons = _load_calibration(config.calibration)
    stop = stop or threading.Event()

    camera = None
    if config.camera is not None:
        from rig.camera import CameraCapture

        camera = CameraCapture(config.camera, config.video_path, force=config.force)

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
        attrs: dict[str, Any] = {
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
        writer = RecordingWriter(
            out,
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
        loop = _Loop(config, rig, writer, camera, stop, on_status, to_newtons)
        loop.outlet = outlet
        loop.firmware_version = str(info.firmware_version)
        loop.sync_mode, loop.session_id = sync_mode, session_id
        if sync_note:
            loop.messages.append(sync_note)
            writer.set_attrs(sync_note=sync_note)
        return loop.run()
    finally:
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


class _Loop:
    """The recording loop and its counters (one instance per :func:`record`)."""

    def __init__(self, config, rig, writer, camera, stop, on_status, to_newtons) -> None:
        self.c: RecordConfig = config
        self.rig = rig
        self.w: RecordingWriter = writer
        self.camera = camera
        self.stop = stop
        self.on_status = on_status
        self.to_newtons = to_newtons
        self.crc_errors = 0
        self.junk_bytes = 0
        self.overflows = 0
        self.stalls = 0
        self.stalled_since: float | None = None
        self.messages: list[str] = []
        self.history: deque[tuple[int, int]] = deque(maxlen=HISTORY_LEN)
        self.rate_window: deque[tuple[float, int]] = deque()
        self.last_adc: tuple[int, int] | None = None
        self.last_led: bool | None = None
        self.t0 = time.monotonic()
        self.last_sample_host = self.t0
        self.last_status = 0.0
        self.firmware_version = ""
        self.sync_mode = SYNC_PULSE
        self.session_id = 0
        self.t_start_ns = time.monotonic_ns()
        self.device_reset = False
        self.hdf5_broken = False
        self.outlet: Any | None = None
        self.outlet_error: str | None = None
        self.guide = None
        if config.protocol is not None:
            from rig.grip_protocol import ProtocolGuide

            self.guide = ProtocolGuide(config.protocol)

    # -- helpers ------------------------------------------------------------------------------

    def _mcu_elapsed_s(self) -> float:
        w = self.w
        if w.first_t_mcu_us is None or w.last_t_mcu_us is None:
            return 0.0
        return (w.last_t_mcu_us - w.first_t_mcu_us) * 1e-6 + 1.0 / self.c.rate_hz

    def _limit(self, batch: list[Any]) -> tuple[list[Any], str | None]:
        """Cut ``batch`` at the duration / sample limit; return the kept part and a reason."""
        c, w = self.c, self.w
        reason = None
        if c.max_samples is not None and w.n_samples + len(batch) >= c.max_samples:
            batch = batch[: c.max_samples - w.n_samples]
            reason = "max_samples"
        if c.duration_s is not None and batch:
            t = unwrap_t_mcu_us([s.t_mcu_us for s in batch], previous=w.last_t_mcu_us)
            first = w.first_t_mcu_us if w.first_t_mcu_us is not None else int(t[0])
            limit_us = first + round(c.duration_s * 1e6)
            n = int(np.searchsorted(t, limit_us, side="left"))
            if n < len(batch):
                batch = batch[:n]
                reason = "duration"
        return batch, reason

    def _write(self, batch: list[Any]) -> None:
        if not batch:
            self.w.maybe_flush()
            return
        self.w.append_samples(batch)
        if self.outlet is not None:
            self._side(self.outlet.put, batch)
        last = batch[-1]
        self.last_adc = (int(last.adc0), int(last.adc1))
        self.last_led = bool(last.flags & 1)
        step = max(1, len(batch) // 20)
        for s in batch[::step]:
            self.history.append((int(s.adc0), int(s.adc1)))
        if self.guide is not None and self.w.first_t_mcu_us is not None:
            t0 = self.w.first_t_mcu_us
            for kind, ts, detail in self.guide.events((self.w.last_t_mcu_us - t0) * 1e-6):
                self.w.add_event(kind, t_mcu_us=t0 + round(ts * 1e6), **detail)

    def _side(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> None:
        """Call the outlet; an error (or one it reports) ends the outlet, not the recording."""
        try:
            fn(*args, **kwargs)
            err = getattr(self.outlet, "error", None)
        except Exception as exc:  # noqa: BLE001 - a side branch never stops the recording
            err = f"LSL outlet stopped: {exc}"
        if err and self.outlet_error is None:
            self.outlet_error = str(err)
            self.messages.append(f"{err} (the recording goes on)")
            if not self.w.closed:
                self.w.add_event("outlet_error", message=str(err))
            with contextlib.suppress(Exception):
                self.outlet.close()
            self.outlet = None

    def _file_attrs(self) -> dict[str, Any]:
        """The recording's root attributes as written so far (the outlet's metadata)."""
        try:
            return {k: v for k, v in self.w._f.attrs.items()}
        except Exception:  # noqa: BLE001 - metadata only
            return {}

    def _poll_events(self) -> None:
        poll = getattr(self.rig, "poll_events", None)
        if poll is None:
            return
        counts: dict[str, list[Any]] = {}
        for ev in poll():
            counts.setdefault(ev.kind, []).append(ev)
        for kind, evs in counts.items():
            if kind == "gap":  # the writer finds gaps itself, with their MCU time
                continue
            detail = dict(evs[0].detail or {})
            if kind == "disconnect":  # the loop writes device_lost when read() raises
                continue
            if kind == "crc_error":
                n = sum(int((e.detail or {}).get("count", 1)) for e in evs)
                self.crc_errors += n
                self.w.add_event(kind, t_host_ns=evs[0].t_host_ns, count=n)
            elif kind == "junk":
                n = sum(int((e.detail or {}).get("bytes", (e.detail or {}).get("count", 1)))
                        for e in evs)
                self.junk_bytes += n
                self.w.add_event(kind, t_host_ns=evs[0].t_host_ns, count=n)
            elif kind == "overflow":
                self.overflows += len(evs)
                for e in evs:
                    self.w.add_event(kind, t_host_ns=e.t_host_ns, **dict(e.detail or {}))
                self.messages.append(f"firmware overflow: {detail.get('message', detail)}")
            elif kind == "hello":  # the boot banner of Rig.open is older than the start
                for e in evs:
                    if e.t_host_ns >= self.t_start_ns:
                        self.w.add_event(kind, t_host_ns=e.t_host_ns, **dict(e.detail or {}))
                        self.device_reset = True
            else:
                for e in evs:
                    self.w.add_event(kind, t_host_ns=e.t_host_ns, **dict(e.detail or {}))

    def _sync_stats(self) -> None:
        """Take the decoder's counters when they are ahead of the events (events may be capped)."""
        st = getattr(self.rig, "stats", None)
        if st is None:
            return
        self.crc_errors = max(self.crc_errors, int(getattr(st, "crc_errors", 0)))
        self.junk_bytes = max(self.junk_bytes, int(getattr(st, "junk_bytes", 0)))

    def _stall_check(self, now: float, got: int) -> None:
        if got:
            if self.stalled_since is not None:
                dur = now - self.stalled_since + self.c.stall_s
                self.w.add_event("stall_end", duration_s=round(dur, 3))
                self.messages.append(f"samples again after {dur:.1f} s")
                self.stalled_since = None
            self.last_sample_host = now
        elif self.stalled_since is None and now - self.last_sample_host >= self.c.stall_s:
            self.stalled_since = now
            self.stalls += 1
            self.w.add_event(
                "stall",
                t_mcu_us=self.w.last_t_mcu_us,
                since_s=round(now - self.last_sample_host, 3),
                after_samples=self.w.n_samples,
            )
            self.messages.append(
                f"stall: no sample for {self.c.stall_s:g} s (after {self.w.n_samples} samples)"
            )

    def _status(self, now: float, *, force: bool = False) -> None:
        if self.on_status is None:
            return
        if not force and now - self.last_status < self.c.status_interval_s:
            return
        self.last_status = now
        w = self.w
        self.rate_window.append((now, w.n_samples))
        while len(self.rate_window) > 2 and now - self.rate_window[0][0] > 1.0:
            self.rate_window.popleft()
        (ta, na), (tb, nb) = self.rate_window[0], self.rate_window[-1]
        rate = (nb - na) / (tb - ta) if tb > ta else 0.0
        force_N = None
        if self.to_newtons is not None and self.last_adc is not None:
            force_N = self.to_newtons(np.asarray(self.last_adc))
        cam = self.camera.n_frames if self.camera is not None else 0
        msgs, self.messages = tuple(self.messages), []
        self._sync_stats()
        guide = None
        if self.guide is not None:
            t_s = 0.0
            if w.first_t_mcu_us is not None and w.last_t_mcu_us is not None:
                t_s = (w.last_t_mcu_us - w.first_t_mcu_us) * 1e-6
            guide = self.guide.status(t_s)
        self.on_status(
            RecordStatus(
                elapsed_s=now - self.t0,
                mcu_elapsed_s=self._mcu_elapsed_s(),
                n_samples=w.n_samples,
                rate_hz=rate,
                led=self.last_led,
                gaps=w.gaps,
                samples_missing=w.samples_missing,
                crc_errors=self.crc_errors,
                junk_bytes=self.junk_bytes,
                overflows=self.overflows,
                stalled=self.stalled_since is not None,
                stall_s=0.0 if self.stalled_since is None else now - self.last_sample_host,
                stalls=self.stalls,
                last_adc=self.last_adc,
                history_adc=np.asarray(self.history, dtype=np.int64).reshape(-1, 2),
                force_N=force_N,
                camera_frames=cam,
                messages=msgs,
                duration_s=self.c.duration_s,
                guide=guide,
            )
        )

    # -- the loop -----------------------------------------------------------------------------

    def run(self) -> RecordResult:
        c, w, rig = self.c, self.w, self.rig
        reason: str | None = None
        message = ""
        start_utc = datetime.now(UTC).isoformat(timespec="milliseconds")
        t_host_start_ns = time.monotonic_ns()
        w.set_attrs(start_utc=start_utc, t_host_start_ns=t_host_start_ns)
        self.t_start_ns = t_host_start_ns
        if self.sync_mode == SYNC_CODED:
            reply = rig.start(c.led_ms, session_id=self.session_id)
        else:
            reply = rig.start(c.led_ms)
        w.add_event("start", t_host_ns=t_host_start_ns, rate_hz=c.rate_hz, led_ms=c.led_ms,
                    start_utc=start_utc, sync=self.sync_mode, session_id=self.session_id)
        if self.sync_mode == SYNC_CODED:
            kv = reply if isinstance(reply, dict) else {}
            if kv.get("sync", SYNC_CODED) != SYNC_CODED:
                raise FirmwareMismatchError(
                    f"the firmware answered the coded start with sync={kv.get('sync')}: flash "
                    "the current firmware with 'rig flash', or record with --sync pulse")
            period_us = int(kv.get("period_us") or 4 * round(250_000 / c.rate_hz))
            w.set_sync_schedule(mark_schedule_ticks(self.session_id, period_us, c.led_ms),
                                period_us=period_us)
        if self.outlet is not None:
            self._side(self.outlet.open, rate_hz=float(c.rate_hz), file_name=w.path.name,
                       attrs=self._file_attrs())
        if self.guide is not None:
            w.add_event("protocol", t_host_ns=t_host_start_ns, **self.guide.header())
        self.t0 = time.monotonic()
        self.last_sample_host = self.t0
        host_limit = None if c.duration_s is None else c.duration_s + max(1.0, 0.01 * c.duration_s)
        stop_reply: dict[str, Any] = {}
        try:
            try:
                while reason is None:
                    if self.stop.is_set():
                        reason = "stopped"
                        break
                    try:
                        batch = rig.read(timeout_s=0.05)
                    except RigConnectionError as exc:
                        reason = "device_lost"
                        message = (
                            f"lost the rig on {c.port} after {w.n_samples} samples "
                            f"({self._mcu_elapsed_s():.1f} s): {exc}. The file {w.path} is closed "
                            "and keeps everything received; check the cable and record again."
                        )
                        w.add_event("device_lost", message=str(exc), after_samples=w.n_samples,
                                    received=self._decoder_stats().get("samples"))
                        break
                    batch, reason = self._limit(batch)
                    self._write(batch)
                    now = time.monotonic()
                    self._poll_events()
                    if self.device_reset and reason is None:
                        reason = "device_reset"
                        message = (
                            f"the rig on {c.port} rebooted during the recording (a new HELLO "
                            f"after {w.n_samples} samples): its stream stopped. The file "
                            f"{w.path} keeps everything before; check the power and USB cable."
                        )
                        self.messages.append("the device rebooted: recording stopped")
                        break
                    self._stall_check(now, len(batch))
                    if self.camera is not None:
                        stamps = self.camera.take_timestamps()
                        if stamps.size:
                            w.add_camera_frames(stamps)
                        if self.camera.error:
                            self.messages.append(self.camera.error)
                            w.add_event("camera_error", message=self.camera.error)
                            self.camera.error = None
                    if reason is None and host_limit is not None and now - self.t0 >= host_limit:
                        reason = "duration"
                    self._status(now)
            except KeyboardInterrupt:
                reason = "interrupted"
            if reason != "device_lost":
                stop_reply = self._stop_stream(keep=reason in ("stopped", "interrupted"))
        except RecordingWriteError as exc:  # the writer closed (or gave up) the file
            reason = "disk_full" if isinstance(exc, DiskSpaceError) else "write_error"
            message = str(exc)
            self.hdf5_broken = exc.hdf5_broken
            with contextlib.suppress(RigError, OSError):
                rig.stop()
        if self.stalled_since is not None and not w.closed:
            w.add_event("stall_end", duration_s=round(time.monotonic() - self.last_sample_host, 3))
        if self.camera is not None and not w.closed:
            self.camera.stop()
            stamps = self.camera.take_timestamps()
            if stamps.size:
                w.add_camera_frames(stamps)
        outlet_extra: dict[str, Any] = {}
        if self.outlet is not None:
            outlet_extra["outlet_dropped"] = int(getattr(self.outlet, "dropped", 0))
            self._side(self.outlet.close)
        if self.outlet_error is not None:
            outlet_extra["outlet_error"] = self.outlet_error
        self._status(time.monotonic(), force=True)
        if not w.closed:
            w.add_event("stop", reason=reason, **stop_reply)
            w.close(
                reason=reason,
                crc_errors=self.crc_errors,
                junk_bytes=self.junk_bytes,
                overflows=self.overflows,
                stalls=self.stalls,
                camera_frames=w.n_camera_frames,
                decoder_stats=self._decoder_stats(),
            )
        return RecordResult(
            path=w.path,
            end_reason=str(reason),
            message=message,
            n_samples=w.n_flushed,
            duration_s=self._mcu_elapsed_s(),
            elapsed_s=time.monotonic() - self.t0,
            gaps=w.gaps,
            samples_missing=w.samples_missing,
            crc_errors=self.crc_errors,
            junk_bytes=self.junk_bytes,
            overflows=self.overflows,
            stalls=self.stalls,
            camera_frames=w.n_camera_frames,
            video_path=None if self.camera is None else self.camera.video_path,
            firmware_version=self.firmware_version,
            extra={"decoder_stats": self._decoder_stats(), "sync_mode": self.sync_mode,
                   "session_id": self.session_id, **outlet_extra},
            hdf5_broken=self.hdf5_broken,
        )

    def _decoder_stats(self) -> dict[str, int]:
        st = getattr(self.rig, "stats", None)
        as_dict = getattr(st, "as_dict", None)
        return dict(as_dict()) if as_dict is not None else {}

    def _stop_stream(self, *, keep: bool) -> dict[str, Any]:
        """Stop the MCU; write the samples that arrived before its reply when ``keep``."""
        reply: dict[str, Any] = {}
        try:
            counts = self.rig.stop()
            reply = {f"mcu_{k}": v for k, v in dict(counts or {}).items()}
            tail = self.rig.read(timeout_s=0.0)
        except (RigError, OSError) as exc:
            reply = {"stop_error": str(exc)}
            tail = []
        if keep and tail:
            tail, _ = self._limit(tail)
            self._write(tail)
        self._poll_events()
        return reply
