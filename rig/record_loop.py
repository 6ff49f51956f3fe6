"""The recording loop of :func:`rig.recorder.record`: read the rig, write the file, watch for
stalls, resets and the end, report the live status."""

from __future__ import annotations

import contextlib
import time
from collections import deque
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any

import numpy as np

from dataset.recording import (
    DiskSpaceError,
    RecordingWriteError,
    RecordingWriter,
    unwrap_t_mcu_us,
)
from dataset.synccode import SYNC_CODED, SYNC_PULSE, mark_schedule_ticks
from rig.errors import FirmwareMismatchError, RigConnectionError, RigError
from rig.record_types import RecordConfig, RecordResult, RecordStatus

#: Samples of history kept for the live view's sparkline.
HISTORY_LEN = 400


class RecordLoop:
    """The recording loop and its counters (one instance per :func:`rig.recorder.record`)."""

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
        # MCU time + 1 s (at least) on the host clock: the duration when the stream stalls
        self.host_limit = (None if config.duration_s is None
                           else config.duration_s + max(1.0, 0.01 * config.duration_s))
        # the MCU's counts in its reply to STOP (for the "stop" event)
        self.stop_reply: dict[str, Any] = {}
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
        self._start_stream()
        reason, message = self._read_until_end()
        outlet_extra = self._finish(reason)
        return self._result(reason, message, outlet_extra)

    def _start_stream(self) -> None:
        """Start the MCU's stream (coded or pulse sync) and note the start in the file."""
        c, w, rig = self.c, self.w, self.rig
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

    def _read_until_end(self) -> tuple[str | None, str]:
        """Read and write batches until a reason to end; stop the stream. The reason and the
        message that explains a failure ("" otherwise)."""
        reason: str | None = None
        message = ""
        try:
            try:
                while reason is None:
                    reason, message = self._step()
            except KeyboardInterrupt:
                reason = "interrupted"
            if reason != "device_lost":
                self.stop_reply = self._stop_stream(keep=reason in ("stopped", "interrupted"))
        except RecordingWriteError as exc:  # the writer closed (or gave up) the file
            reason = "disk_full" if isinstance(exc, DiskSpaceError) else "write_error"
            message = str(exc)
            self.hdf5_broken = exc.hdf5_broken
            with contextlib.suppress(RigError, OSError):
                self.rig.stop()
        return reason, message

    def _step(self) -> tuple[str | None, str]:
        """One read of the rig and what follows from it: the reason to end (None: go on) and
        its message."""
        c, w = self.c, self.w
        if self.stop.is_set():
            return "stopped", ""
        try:
            batch = self.rig.read(timeout_s=0.05)
        except RigConnectionError as exc:
            w.add_event("device_lost", message=str(exc), after_samples=w.n_samples,
                        received=self._decoder_stats().get("samples"))
            return "device_lost", (
                f"lost the rig on {c.port} after {w.n_samples} samples "
                f"({self._mcu_elapsed_s():.1f} s): {exc}. The file {w.path} is closed "
                "and keeps everything received; check the cable and record again."
            )
        batch, reason = self._limit(batch)
        self._write(batch)
        now = time.monotonic()
        self._poll_events()
        if self.device_reset and reason is None:
            self.messages.append("the device rebooted: recording stopped")
            return "device_reset", (
                f"the rig on {c.port} rebooted during the recording (a new HELLO "
                f"after {w.n_samples} samples): its stream stopped. The file "
                f"{w.path} keeps everything before; check the power and USB cable."
            )
        self._stall_check(now, len(batch))
        if self.camera is not None:
            self._take_camera_frames()
        if reason is None and self.host_limit is not None and now - self.t0 >= self.host_limit:
            reason = "duration"
        self._status(now)
        return reason, ""

    def _take_camera_frames(self) -> None:
        """Write the camera's new frame stamps; pass on its error once."""
        stamps = self.camera.take_timestamps()
        if stamps.size:
            self.w.add_camera_frames(stamps)
        if self.camera.error:
            self.messages.append(self.camera.error)
            self.w.add_event("camera_error", message=self.camera.error)
            self.camera.error = None

    def _finish(self, reason: str | None) -> dict[str, Any]:
        """Close the stall, the camera, the outlet and the file; the outlet's part of the
        result's ``extra``."""
        w = self.w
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
            w.add_event("stop", reason=reason, **self.stop_reply)
            w.close(
                reason=reason,
                crc_errors=self.crc_errors,
                junk_bytes=self.junk_bytes,
                overflows=self.overflows,
                stalls=self.stalls,
                camera_frames=w.n_camera_frames,
                decoder_stats=self._decoder_stats(),
            )
        return outlet_extra

    def _result(self, reason: str | None, message: str,
                outlet_extra: dict[str, Any]) -> RecordResult:
        w = self.w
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
