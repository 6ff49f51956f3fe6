"""Build an episode from a recording, a video and a calibration (``rig dataset build``).

1. Read the recording (``dataset.recording``) and, unless ``raw``, convert its ADC counts to
   newtons with the calibration (``dataset.calibration``; a file without a curve for each of
   the two sensors, or for other sensor ids than the recording names, is refused).
2. One sequential pass over the video (``dataset.led.scan_video``): frame times from
   ``CAP_PROP_POS_MSEC``; the LED region found automatically (or ``led_roi``) and its green
   brightness per frame.
3. LED edges to a fraction of a frame and the clock fit. Pulse recordings: the two edges
   (``dataset.led.find_led_edges``) and the spacing check (``dataset.sync.fit_clock``). Coded
   recordings: every mark (``dataset.led.find_led_marks``), matched to the recording's schedule
   by its pattern and fitted over all edges (``dataset.sync.fit_coded``). With
   ``recordings_dir`` the recording is the one whose schedule the video's marks match.
4. Labels per frame (``dataset.labels.frame_labels``) and the episode file
   (``dataset.episode.write_episode``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dataset.errors import FormatError, SyncError, UsageError
from dataset.labels import Labels, frame_labels, raw_count_flags
from dataset.led import (
    CodedMarks,
    FinderConfig,
    LedEdges,
    Roi,
    VideoScan,
    find_led_edges,
    find_led_marks,
    scan_video,
)
from dataset.sync import (
    MIN_MATCHED_MARKS,
    MarkMatch,
    SyncResult,
    fit_clock,
    fit_coded,
    match_marks,
)
from dataset.video import probe_video

#: Default exposure: a 180-degree shutter at 59.94 fps (1/120 s), the usual video setting and
#: the virtual camera's default. Pass the real shutter time: sub-frame timing depends on it.
DEFAULT_EXPOSURE_S = 1 / 120


@dataclass(frozen=True, kw_only=True)
class BuildResult:
    """What :func:`build_episode` did."""

    out: Path
    content_sha256: str
    n_frames: int
    n_valid: int
    fps: float
    sync: SyncResult
    #: The pulse's two edges (LedEdges) or every switch of the coded sync (CodedMarks).
    edges: LedEdges | CodedMarks
    roi: Roi
    auto_roi: bool
    label_units: str
    label_range: tuple[float, float]
    warnings: tuple[str, ...] = field(default_factory=tuple)
    timings_s: dict[str, float] = field(default_factory=dict)
    #: The recording used (the one found in ``recordings_dir``, or the one given).
    recording: Path | None = None

    def summary(self) -> dict[str, Any]:
        return {
            "out": str(self.out),
            "recording": None if self.recording is None else str(self.recording),
            "content_sha256": self.content_sha256,
            "n_frames": self.n_frames,
            "n_valid": self.n_valid,
            "fps": self.fps,
            "sync": self.sync.to_dict(),
            "led_roi": self.roi.as_text(),
            "auto_roi": self.auto_roi,
            "label_units": self.label_units,
            "label_range": list(self.label_range),
            "warnings": list(self.warnings),
            "timings_s": self.timings_s,
        }


def _load_recording(path: Path):  # -> dataset.recording.Recording
    from dataset.recording import Recording

    rec = Recording.open(path)
    if rec.n_samples < 2:
        raise FormatError(f"{path}: the recording has {rec.n_samples} samples; nothing to label")
    return rec


def _led_ms(rec: Any) -> float:
    v = rec.attrs.get("led_ms")
    try:
        led_ms = float(v)
    except (TypeError, ValueError):
        raise FormatError(
            f"{rec.path}: recording has no usable 'led_ms' attribute ({v!r})"
        ) from None
    if not led_ms > 0:
        raise FormatError(f"{rec.path}: led_ms must be > 0, got {led_ms}")
    return led_ms


def _calibrated_force(rec: Any, calibration: Path) -> tuple[np.ndarray, np.ndarray, dict]:
    import json

    from dataset.calibration import SENSOR_CHANNEL, Calibration, counts_to_newtons

    cal = Calibration.load(calibration)
    adc = np.asarray(rec.adc)
    force = np.empty(adc.shape, dtype=np.float64)
    flags = np.empty(adc.shape, dtype=np.uint8)
    for name, ch in SENSOR_CHANNEL.items():
        sid = rec.attrs.get(f"sensor_id_{name}") or rec.attrs.get(f"{name}_sensor_id")
        curve = cal.curve(name, sensor_id=str(sid) if sid else None)
        force[:, ch], flags[:, ch] = counts_to_newtons(adc[:, ch], curve)
    return force, flags, json.loads(calibration.read_text(encoding="utf-8"))


def _rec_marks_s(rec: Any) -> np.ndarray:
    return rec.coded_marks_mcu_us() * 1e-6


def find_matching_recording(
    marks: CodedMarks, directory: Path, *, video_name: str = "the video"
) -> tuple[Path, Any, MarkMatch]:
    """The coded recording in ``directory`` (``*.h5``, not recursive) whose mark schedule the
    video's marks match; raises :class:`SyncError` when none or more than one does."""
    from dataset.recording import Recording

    if not directory.is_dir():
        raise UsageError(f"--recordings {directory}: not a directory")
    found: list[tuple[Path, Any, MarkMatch]] = []
    tried = 0
    pulse = 0
    for path in sorted(directory.glob("*.h5")):
        try:
            rec = Recording.open(path)
        except FormatError:
            continue  # episodes and other files live there too
        if rec.sync_mode != "coded" or rec.mark_ticks is None or rec.n_samples < 2:
            pulse += 1
            continue
        tried += 1
        m = match_marks(marks.marks_video_s, _rec_marks_s(rec))
        if m.accepted():
            found.append((path, rec, m))
    if not found:
        extra = f" ({pulse} pulse-sync recordings cannot be matched by code)" if pulse else ""
        raise SyncError(
            f"none of the {tried} coded recordings in {directory} matches the LED code of "
            f"{video_name} ({marks.marks_video_s.shape[0]} marks seen){extra}; pass "
            "--recording FILE if it is stored elsewhere"
        )
    if len(found) > 1:
        names = ", ".join(p.name for p, _, _ in found)
        raise SyncError(f"several recordings in {directory} match {video_name}: {names}; "
                        "pass --recording FILE")
    return found[0]


def build_episode(
    recording: str | os.PathLike[str] | None,
    video: str | os.PathLike[str],
    calibration: str | os.PathLike[str] | None,
    out: str | os.PathLike[str],
    led_roi: Roi | str | None = None,
    raw: bool = False,
    progress: Callable[[int, int], None] | None = None,
    *,
    exposure_s: float = DEFAULT_EXPOSURE_S,
    tolerance_ppm: float = 5000.0,
    finder: FinderConfig | None = None,
    recordings_dir: str | os.PathLike[str] | None = None,
) -> BuildResult:
    """Build one episode file (see the module docstring). Returns a :class:`BuildResult`.

    Pass either ``recording`` or ``recordings_dir`` (a folder of coded recordings: the one
    whose LED code the video shows is used).

    ``progress(frames_done, frames_total)`` is called during the video pass.
    Raises UsageError / FormatError / CalibrationError / SyncError (all exit 2 in the CLI).
    """
    t0 = time.perf_counter()
    if (recording is None) == (recordings_dir is None):
        raise UsageError("pass one of --recording FILE or --recordings DIR")
    video, out = Path(video), Path(out)
    if out.exists():
        raise UsageError(f"{out} already exists; choose another name or delete it")
    if not out.parent.is_dir():
        raise UsageError(f"cannot write {out}: directory {out.parent} does not exist")
    if raw and calibration is not None:
        raise UsageError("--raw builds ADC-count labels without calibration; drop --calibration")
    if not raw and calibration is None:
        raise UsageError("pass --calibration cal.json (or --raw for ADC-count labels)")
    if isinstance(led_roi, str):
        led_roi = Roi.parse(led_roi)
    probe_video(video)  # missing, unreadable or cut short: refused before any work

    if recordings_dir is not None and not Path(recordings_dir).is_dir():
        raise UsageError(f"--recordings {recordings_dir}: not a directory")
    if recording is not None:
        recording = Path(recording)
        rec = _load_recording(recording)
        t_rec = time.perf_counter()
        scan: VideoScan = scan_video(video, roi=led_roi, finder=finder, progress=progress)
    else:
        scan = scan_video(video, roi=led_roi, finder=finder, progress=progress)
        t_rec = time.perf_counter()
    t_scan = time.perf_counter()
    if scan.n_frames >= 2:
        period = float(np.median(np.diff(scan.t_video_s)))
    else:
        raise FormatError(f"{video}: only {scan.n_frames} frame(s)")
    if not 0 < exposure_s <= period * 1.001:
        raise UsageError(
            f"exposure must be in (0, {period * 1e3:.2f}] ms (one frame), got {exposure_s * 1e3:g}"
        )
    where = f"the LED region {scan.roi.as_text()} of {video.name}"
    match: MarkMatch | None = None
    marks: CodedMarks | None = None
    if recording is None:
        marks = find_led_marks(scan.brightness, scan.t_video_s, exposure_s, where=where)
        recording, rec, match = find_matching_recording(marks, Path(recordings_dir),
                                                        video_name=video.name)
        if rec.n_samples < 2:
            raise FormatError(f"{recording}: the recording has {rec.n_samples} samples")
    led_ms = _led_ms(rec)
    on_mcu_us, off_mcu_us = rec.led_edges_mcu_us()
    if raw:
        force = np.asarray(rec.adc, dtype=np.float64)
        flags = raw_count_flags(rec.adc)
        cal_json = None
        units = "adc_counts"
    else:
        assert calibration is not None
        force, flags, cal_json = _calibrated_force(rec, Path(calibration))
        units = "N"
    rate_hz = rec.rate_hz or 100.0
    order_ok = np.all(np.diff(rec.t_mcu_us) > 0)
    if not order_ok:
        raise FormatError(f"{recording}: t_mcu_us is not strictly increasing")
    if rec.sync_mode == "coded":
        labels, sync, edges = _coded_sync_labels(
            rec, scan, marks, match, force, flags, exposure_s, period, where, rate_hz,
            on_mcu_us, off_mcu_us, led_ms)
        t_lab = time.perf_counter()
    else:
        labels, sync, edges = _pulse_sync_labels(
            rec, scan, force, flags, exposure_s, period, where, rate_hz, on_mcu_us,
            off_mcu_us, led_ms, tolerance_ppm)
        t_lab = time.perf_counter()
    return _write(out, scan, labels, sync, edges, rec, recording, video, exposure_s, period,
                  units, cal_json, t0, t_rec, t_scan, t_lab)


def _coded_sync_labels(rec, scan, marks, match, force, flags, exposure_s, period, where,
                       rate_hz, on_mcu_us, off_mcu_us, led_ms):
    """Labels through the coded sync: every mark matched and fitted; a frame is valid
    wherever the recording covers it (the LED's window and marks do not matter)."""
    if marks is None:
        marks = find_led_marks(scan.brightness, scan.t_video_s, exposure_s, where=where)
    rec_marks = rec.coded_marks_mcu_us()
    if rec_marks.shape[0] >= MIN_MATCHED_MARKS:
        sync = fit_coded(video_edges=marks, rec_marks_mcu_us=rec_marks,
                         on_mcu_us=on_mcu_us, off_mcu_us=off_mcu_us, led_ms=led_ms,
                         frame_period_s=period, session_id=rec.session_id, match=match,
                         where=f"{where} and {rec.path.name}")
    else:
        sync = _short_coded_sync(rec, scan, marks, exposure_s, period, where, rate_hz,
                                 on_mcu_us, off_mcu_us, led_ms)
    bad = rec.led_schedule_mismatches()
    if bad.size:
        sync = _with_warning(sync, f"{bad.size} samples' LED flags differ from the stored "
                                   "schedule: the firmware did not play the code it was sent")
    labels = frame_labels(
        frame_t_video_s=scan.t_video_s,
        exposure_s=exposure_s,
        sample_t_video_s=sync.mcu_to_video_s(rec.t_mcu_us),
        force=force,
        sample_flags=flags,
        led_on_video_s=-np.inf,
        led_off_video_s=None,
        fps=1.0 / period,
        max_gap_s=1.5 / rate_hz,
    )
    return labels, sync, marks


def _short_coded_sync(rec, scan, marks, exposure_s, period, where, rate_hz, on_mcu_us,
                      off_mcu_us, led_ms) -> SyncResult:
    """A coded session too short for its marks to identify it (under about 10 s): aligned
    by the LED window's start and end, as in the pulse mode (with its spacing check)."""
    from dataclasses import replace

    start = [e for e in marks.edges if e.role == "start"]
    end = [e for e in marks.edges if e.role == "end"]
    if not start:
        raise SyncError(
            f"{rec.path.name} has only {rec.mark_ticks.shape[0]} sync marks (too short a "
            f"session to be matched by its code) and {where} does not show the LED light up"
        )
    sync = fit_clock(
        on_mcu_us=on_mcu_us,
        off_mcu_us=off_mcu_us,
        on_video_s=start[0].t_video_s,
        off_video_s=end[-1].t_video_s if end else None,
        led_ms=led_ms,
        frame_period_s=period,
        video_end_s=float(scan.t_video_s[-1] + exposure_s),
        mcu_end_us=int(rec.t_mcu_us[-1]),
        sample_period_s=1.0 / rate_hz,
    )
    note = (f"only {rec.mark_ticks.shape[0]} sync marks (a short session): aligned by the "
            "LED window's start and end")
    return replace(sync, sync_mode="coded", session_id=rec.session_id,
                   warnings=(*sync.warnings, note))


def _with_warning(sync: SyncResult, text: str) -> SyncResult:
    from dataclasses import replace

    return replace(sync, warnings=(*sync.warnings, text))


def _pulse_sync_labels(rec, scan, force, flags, exposure_s, period, where, rate_hz, on_mcu_us,
                       off_mcu_us, led_ms, tolerance_ppm):
    """Labels through the paper's pulse: its two edges, valid inside the LED window."""
    edges = find_led_edges(scan.brightness, scan.t_video_s, exposure_s, where=where)
    sync = fit_clock(
        on_mcu_us=on_mcu_us,
        off_mcu_us=off_mcu_us,
        on_video_s=edges.on.t_video_s,
        off_video_s=None if edges.off is None else edges.off.t_video_s,
        led_ms=led_ms,
        frame_period_s=period,
        video_end_s=float(scan.t_video_s[-1] + exposure_s),
        mcu_end_us=int(rec.t_mcu_us[-1]),
        tolerance_ppm=tolerance_ppm,
        sample_period_s=1.0 / rate_hz,
    )
    sample_t_video = sync.mcu_to_video_s(rec.t_mcu_us)
    led_off_video = sync.mcu_to_video_s(off_mcu_us).item() if off_mcu_us is not None else None
    if edges.off is not None:
        led_off_video = edges.off.t_video_s
    labels: Labels = frame_labels(
        frame_t_video_s=scan.t_video_s,
        exposure_s=exposure_s,
        sample_t_video_s=sample_t_video,
        force=force,
        sample_flags=flags,
        led_on_video_s=edges.on.t_video_s,
        led_off_video_s=led_off_video,
        fps=1.0 / period,
        max_gap_s=1.5 / rate_hz,
    )
    return labels, sync, edges


def _write(out, scan, labels, sync, edges, rec, recording, video, exposure_s, period, units,
           cal_json, t0, t_rec, t_scan, t_lab) -> BuildResult:
    from dataset.episode import EpisodeData, file_sha256, write_episode

    frames = {
        "t_video_s": scan.t_video_s,
        "force_N": labels.force_N,
        "force_mean_N": labels.force_mean_N,
        "dforce_N": labels.dforce_N,
        "dforce_raw_N": labels.dforce_raw_N,
        "valid": labels.valid,
        "invalid_reason": labels.invalid_reason,
        "flags": labels.flags,
        "led_brightness": scan.brightness,
    }
    led_info = _led_info(scan, edges, exposure_s)
    warnings = _build_warnings(scan, edges, sync, rec)
    raw_arrays = {
        "seq": rec.seq,
        "t_mcu_us": rec.t_mcu_us,
        "adc": rec.adc,
        "led": rec.led,
        "flags": rec.flags,
        "t_host_ns": rec.t_host_ns,
    }
    sync_d = sync.to_dict()
    sync_d["exposure_s"] = exposure_s
    if isinstance(edges, LedEdges):
        sync_d["led_on_frame"] = edges.on.frame
        sync_d["led_off_frame"] = None if edges.off is None else edges.off.frame
    data = EpisodeData(
        frames=frames,
        fps=1.0 / period,
        exposure_s=exposure_s,
        width=scan.width,
        height=scan.height,
        label_units=units,
        video_path=video,
        video_sha256=file_sha256(video),
        sync=sync_d,
        led=led_info,
        calibration=cal_json,
        raw=raw_arrays,
        raw_attrs=dict(rec.attrs),
        recording_path=recording,
        recording_sha256=file_sha256(recording),
        warnings=warnings,
    )
    digest = write_episode(out, data)
    t_end = time.perf_counter()
    fin = labels.force_mean_N[labels.valid]
    rng = (float(fin.min()), float(fin.max())) if fin.size else (float("nan"), float("nan"))
    return BuildResult(
        out=out,
        content_sha256=digest,
        n_frames=int(scan.n_frames),
        n_valid=int(labels.valid.sum()),
        fps=1.0 / period,
        sync=sync,
        edges=edges,
        roi=scan.roi,
        auto_roi=scan.auto_roi,
        label_units=units,
        label_range=rng,
        warnings=warnings,
        recording=recording,
        timings_s={
            "recording": t_rec - t0,
            "video_pass": t_scan - t_rec,
            "video_decode_cpu": scan.decode_s,
            "led_cpu": scan.led_s,
            "labels": t_lab - t_scan,
            "write": t_end - t_lab,
            "total": t_end - t0,
        },
    )


def _led_info(scan, edges, exposure_s: float) -> dict:
    """The episode's ``led`` attribute: where the LED was found, its levels and its edges (the
    pulse's two edges, or the coded marks' counts)."""
    led_info = {
        "roi": list(scan.roi.as_tuple()),
        "auto_roi": scan.auto_roi,
        "found_at_frame": scan.found_at_frame,
        "off_level": edges.off_level,
        "on_level": edges.on_level,
        "noise": edges.noise,
        "exposure_s": exposure_s,
        "blocks_used": scan.blocks_used,
        "block_px": scan.block_px,
    }
    if isinstance(edges, LedEdges):
        led_info["on"] = asdict(edges.on)
        led_info["off"] = None if edges.off is None else asdict(edges.off)
    else:
        led_info["marks"] = int(edges.marks_video_s.shape[0])
        led_info["edges"] = len(edges.edges)
        led_info["edges_in_gap"] = int(sum(e.in_gap for e in edges.edges))
    return led_info


def _build_warnings(scan, edges, sync, rec) -> tuple[str, ...]:
    """The video scan's, the LED edges' and the sync's warnings, then the recording's LED
    glitches and an unclean end."""
    warnings = tuple(scan.warnings) + tuple(edges.warnings) + tuple(sync.warnings)
    n_glitch = len(rec.events_of("led_glitch"))
    if n_glitch:
        warnings += (
            f"{n_glitch} one-sample LED flip{'s' if n_glitch > 1 else ''} in the recording "
            "(corrupted samples: the firmware never switches the LED for one sample) ignored "
            "by the alignment",
        )
    if not rec.complete:
        warnings += (f"recording was not closed cleanly: {rec.recovered_note}",)
    return warnings
