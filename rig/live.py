"""``rig live``: grip force from a camera as it happens.

A capture thread reads frames (OpenCV: a camera index, a stream URL, or a video file) and
hands the newest one to the estimating loop through a one-frame slot: when the loop is still
busy with the previous frame, the waiting one is replaced and counted as dropped. Latency
therefore never grows past about one frame's processing time, whatever the load; the cost is
that a dropped frame is a frame the causal path did not see. Frames keep their index in the
source (a dropped one leaves a gap), and the predictor is told it: its Kalman filter
predicts across the gap and the temporal stream does not read the motion over several frame
periods as one frame's (``estimators.live.CausalPredictor.skip``). A camera that loses
frames inside its driver, before OpenCV hands them over, leaves no gap in the index and is
not seen.

A video file is played as fast as the loop goes (every frame, nothing dropped: the same
frames ``rig predict`` reads), or with ``realtime=True`` at its own frame rate, each frame
due at its presentation time (``CAP_PROP_POS_MSEC``) after the start: a camera stand-in for
tests and demos.

Each frame's estimate (:class:`estimators.live.CausalPredictor`) goes to the sinks: the CSV
(the columns of ``rig predict``'s, plus the capture time and the latency), the overlay video,
an LSL outlet (spatial, temporal, fused; stamped with the frame's capture time on the LSL
clock) and the live view. "Latency" is the time from a frame's capture (for a file with
``realtime``: its scheduled presentation time) to its estimate being ready.
"""

from __future__ import annotations

import contextlib
import csv
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dataset.errors import UsageError
from rig.errors import RigConnectionError

#: CSV columns (``rig predict``'s names where they are the same quantity).
CSV_COLUMNS = ("frame", "t_s", "t_capture_s", "latency_ms", "spatial_N", "stacked_N",
               "temporal_dN", "fused_N", "ok_spatial", "spatial_colour_only", "ok_temporal",
               "reason")


class CameraLostError(RigConnectionError):
    """The camera or stream stopped delivering frames mid-run."""


@dataclass(frozen=True)
class Frame:
    """A captured frame: its index in the source, presentation time (s from the source's
    start), capture time on the LSL/monotonic clock (s), and the image (BGR uint8)."""

    index: int
    t_s: float
    t_capture_s: float
    image: np.ndarray


def parse_source(camera: str) -> int | str:
    """``--camera``: an index (``0``), a URL (``rtsp://...``, ``tcp://...``) or a file."""
    v = str(camera).strip()
    if not v:
        raise UsageError("--camera is empty; give a camera index (0), a stream URL or a file")
    if v.isdigit():
        return int(v)
    if "://" in v:
        return v
    if not Path(v).is_file():
        raise UsageError(f"--camera {v!r}: no such file, and not a camera index or a URL "
                         "(e.g. 0, rtsp://host/stream, recording.mov)")
    return v


class FrameSource:
    """Frames from OpenCV in a thread; the newest one waits in a one-frame slot.

    ``realtime`` (files): deliver each frame at its presentation time. ``drop``: replace a
    waiting frame (cameras, realtime files); otherwise the reader waits for the loop (files
    played as fast as possible: no frame is lost). ``stall_s``: a camera that gives no frame
    for this long counts as lost.
    """

    def __init__(self, source: int | str, *, realtime: bool = False,
                 stall_s: float = 5.0) -> None:
        import cv2

        self.source = source
        self.is_file = isinstance(source, str) and "://" not in source
        self.realtime = bool(realtime) and self.is_file
        self.drop = (not self.is_file) or self.realtime
        self.stall_s = float(stall_s)
        self.cap = cv2.VideoCapture(source)
        if not self.cap.isOpened():
            what = "camera" if isinstance(source, int) else "video" if self.is_file else "stream"
            raise UsageError(f"cannot open {what} {source!r}; check it with 'ffprobe' or try "
                             "another --camera index")
        self.fps = float(self.cap.get(cv2.CAP_PROP_FPS) or 0.0)
        w = int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.size = (w, h)
        self.dropped = 0
        self.n_read = 0
        self.ended: str | None = None  # "end" (file done) or an error text
        self._slot: queue.Queue = queue.Queue(maxsize=1)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._first: Frame | None = None

    def peek(self) -> Frame | None:
        """The first frame, read before the thread starts (size and view checks)."""
        if self._first is None:
            self._first = self._read(0, time.monotonic())
        return self._first

    def _read(self, index: int, t0: float,
              late: Callable[[float], bool] | None = None) -> Frame | None | bool:
        """The next frame; None at the end; False when ``late(pts)`` says it is already
        too late to show (grabbed, not converted: a camera would not have delivered it)."""
        import cv2

        if not self.cap.grab():
            return None
        pos = float(self.cap.get(cv2.CAP_PROP_POS_MSEC)) * 1e-3
        if self.is_file and self.fps > 0 and not pos > 0:
            pos = index / self.fps
        if late is not None and late(pos):
            return False
        ok, img = self.cap.retrieve()
        if not ok or img is None:
            return None
        return Frame(index, pos if self.is_file else time.monotonic() - t0, time.monotonic(), img)

    def start(self) -> FrameSource:
        self._thread = threading.Thread(target=self._run, daemon=True, name="gripforce-camera")
        self._thread.start()
        return self

    def _put(self, fr: Frame) -> None:
        if self.drop:
            with contextlib.suppress(queue.Empty):
                self._slot.get_nowait()
                self.dropped += 1
            self._slot.put_nowait(fr)
            return
        while not self._stop.is_set():
            try:
                self._slot.put(fr, timeout=0.1)
                return
            except queue.Full:
                continue

    def _run(self) -> None:
        try:
            t_start = time.monotonic()
            first = self._first
            i = 0
            pts0: float | None = None
            period = 1.0 / self.fps if self.fps > 0 else 1.0 / 30

            def late(pts: float) -> bool:
                # realtime file: a frame whose presentation time is a period past is skipped
                # (the decoder fell behind; a camera would have dropped it)
                return pts0 is not None and time.monotonic() > t_start + (pts - pts0) + period

            while not self._stop.is_set():
                if first is not None and i == 0:
                    fr = first
                else:
                    fr = self._read(i, t_start, late if self.realtime else None)
                if fr is False:
                    self.n_read += 1
                    self.dropped += 1
                    i += 1
                    continue
                if fr is None:
                    self.ended = "end" if self.is_file else (
                        f"the camera {self.source!r} stopped delivering frames after "
                        f"{self.n_read} frames")
                    break
                if self.realtime:
                    if pts0 is None:
                        pts0, t_start = fr.t_s, time.monotonic()
                    due = t_start + (fr.t_s - pts0)
                    delay = due - time.monotonic()
                    if delay > 0:
                        self._stop.wait(delay)
                    fr = Frame(fr.index, fr.t_s, due, fr.image)
                elif self.is_file:
                    fr = Frame(fr.index, fr.t_s, time.monotonic(), fr.image)
                self.n_read += 1
                i += 1
                self._put(fr)
        except Exception as exc:  # the loop reports it and ends cleanly
            self.ended = f"the camera {self.source!r} failed: {exc}"
        finally:
            self._put_end()

    def _put_end(self) -> None:
        # a None after the last frame (blocking: the loop takes every frame first)
        while not self._stop.is_set():
            try:
                self._slot.put(None, timeout=0.1)
                return
            except queue.Full:
                if self.drop:
                    with contextlib.suppress(queue.Empty):
                        self._slot.get_nowait()
                        self.dropped += 1

    def frames(self, stop: threading.Event | None = None) -> Iterator[Frame]:
        """Frames as the loop can take them; ends at the end of a file or when ``stop`` is
        set; raises CameraLostError when a camera stops or stalls."""
        last = time.monotonic()
        while stop is None or not stop.is_set():
            try:
                fr = self._slot.get(timeout=0.1)
            except queue.Empty:
                if self.is_file or time.monotonic() - last < self.stall_s:
                    continue  # a file has no stall: a realtime one may be skipping late frames
                self.ended = (f"no frame from the camera {self.source!r} for "
                              f"{self.stall_s:g} s (after {self.n_read} frames)")
                raise CameraLostError(self.ended) from None
            if fr is None:
                if self.ended and self.ended != "end":
                    raise CameraLostError(self.ended)
                return
            last = time.monotonic()
            yield fr

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            with contextlib.suppress(queue.Empty):
                while True:
                    self._slot.get_nowait()
            self._thread.join(timeout=2.0)
        self.cap.release()


# ------------------------------------------------------------------------------------------
# checks before the start
# ------------------------------------------------------------------------------------------


def training_videos(model_dir: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Size and frame rate of the model's training videos, from the episodes of the split
    it was trained on (its manifest names it; when they are still there); [] when unknown."""
    import json

    try:
        split = json.loads((Path(model_dir) / "manifest.json").read_text()).get("split")
    except (OSError, ValueError):
        return []
    if not split or not Path(split).is_file():
        return []
    try:
        from dataset.episode import Episode
        from dataset.split import Split

        out = []
        for es in Split.load(split, verify=False).episodes:
            ep = Episode.open(es.path)
            out.append({"name": Path(es.path).stem, "width": int(ep.attrs["width"]),
                        "height": int(ep.attrs["height"]), "fps": float(ep.fps)})
        return out
    except Exception:  # noqa: BLE001 - only a warning depends on it
        return []


def source_warnings(model: Any, model_dir: str | os.PathLike[str], size: tuple[int, int],
                    fps: float, first: np.ndarray | None) -> list[str]:
    """What differs between this camera and the model's training videos (size, frame rate,
    view: whether the preprocessing finds the marker and the hand in the first frame)."""
    warn = []
    vids = training_videos(model_dir)
    if vids:
        sizes = {(v["width"], v["height"]) for v in vids}
        rates = {round(v["fps"], 3) for v in vids}
        if tuple(size) not in sizes:
            warn.append(
                f"the camera gives {size[0]}x{size[1]} but the model was trained on "
                f"{', '.join(f'{w}x{h}' for w, h in sorted(sizes))} video; estimates are "
                "only as good as the view matches (set the camera to the training size)")
        if fps > 0 and all(abs(fps - r) > 0.01 * r for r in rates):
            warn.append(
                f"the camera runs at {fps:.3f} fps but the training videos at "
                f"{', '.join(f'{r:g}' for r in sorted(rates))} fps; the temporal stream "
                "(flow per frame) and the filters assume the training rate")
    else:
        warn.append("the training videos' size and frame rate are unknown (the model's split "
                    "or its episodes are not found): nothing to compare the camera with")
    if first is not None:
        from estimators.preprocess import Preprocessor

        g = Preprocessor(model.config.features.preprocess).process(first)
        if not g.ok:
            warn.append(f"first frame: {g.reason}; check that the tweezers' yellow marker and "
                        "the hand are in view as in the training videos")
    return warn


# ------------------------------------------------------------------------------------------
# sinks
# ------------------------------------------------------------------------------------------


def _cell(v: Any) -> str:
    if isinstance(v, (bool, np.bool_)):
        return str(int(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, str):
        return v
    return "" if not np.isfinite(v) else f"{float(v):.6g}"


def _new_output(path: str | os.PathLike[str], flag: str) -> Path:
    """``path`` as a Path, refused when it exists or its folder does not (``flag`` names the
    option that gave it)."""
    p = Path(path)
    if p.exists():
        raise UsageError(f"{str(p)!r} exists; choose another {flag} or remove it")
    if not p.parent.is_dir():
        raise UsageError(f"cannot write {p}: directory {p.parent} does not exist")
    return p


class CsvSink:
    """Rows as shown, flushed about once a second (never overwrites a file)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        p = _new_output(path, "-o")
        self.path = p
        self._fh = open(p, "x", newline="")  # noqa: SIM115 - closed in close()
        self._w = csv.writer(self._fh)
        self._w.writerow(CSV_COLUMNS)
        self._last_flush = time.monotonic()

    def add(self, row: dict[str, Any]) -> None:
        self._w.writerow([_cell(row[c]) for c in CSV_COLUMNS])
        now = time.monotonic()
        if now - self._last_flush >= 1.0:
            self._fh.flush()
            self._last_flush = now

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()


class OverlaySink:
    """The video with the fused force drawn on it (mp4v), at the source's frame rate."""

    def __init__(self, path: str | os.PathLike[str], size: tuple[int, int], fps: float,
                 full_scale_N: float) -> None:
        import cv2

        p = _new_output(path, "--overlay")
        self.path = p
        self.size = tuple(int(v) for v in size)
        self.full = float(full_scale_N) if full_scale_N > 0 else 10.0
        self._vw = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"mp4v"),
                                   float(fps) if fps > 0 else 30.0, self.size)
        if not self._vw.isOpened():
            raise UsageError(f"cannot write the overlay video {p} (OpenCV has no mp4v writer?)")
        self.n = 0

    def add(self, image: np.ndarray, row: dict[str, Any]) -> None:
        import cv2

        img = image.copy()
        if (img.shape[1], img.shape[0]) != self.size:
            img = cv2.resize(img, self.size)
        h, w = img.shape[:2]
        f = row["fused_N"]
        text = f"fused {f:5.2f} N" if np.isfinite(f) else f"no estimate: {row['reason']}"
        cv2.rectangle(img, (0, 0), (w, 34), (0, 0, 0), -1)
        cv2.putText(img, text, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2)
        if np.isfinite(f):
            x1 = int(round(min(max(f / self.full, 0.0), 1.0) * (w - 16)))
            cv2.rectangle(img, (8, h - 18), (8 + x1, h - 6), (0, 200, 255), -1)
        self._vw.write(img)
        self.n += 1

    def close(self) -> None:
        self._vw.release()


def live_outlet(name: str, fps: float, model_dir: str) -> Any:
    """The LSL outlet of ``rig live --lsl``: spatial (N), temporal (N/frame), fused (N)."""
    from rig.lsl import LIVE_CHANNELS, LIVE_STREAM_TYPE, OutletSink, StreamSpec

    spec = StreamSpec(
        name=name, type=LIVE_STREAM_TYPE, channels=LIVE_CHANNELS, unit="N",
        rate_hz=float(fps) if fps > 0 else 0.0, source_id=f"gripforce-live-{name}",
        meta={"model": str(Path(model_dir).resolve().name),
              "clock": "LSL local_clock at each frame's capture",
              "temporal_unit": "N/frame (the force difference per frame)",
              "estimator": "gripforce causal path (features, stream models, Kalman filter)"},
    )

    def convert(rows: list[tuple[float, float, float, float]]) -> tuple[np.ndarray, np.ndarray]:
        a = np.asarray(rows, float).reshape(-1, 4)
        return a[:, 1:], a[:, 0]

    return OutletSink(spec, convert, maxsize=256)


# ------------------------------------------------------------------------------------------
# the loop
# ------------------------------------------------------------------------------------------


@dataclass
class LiveStatus:
    """A snapshot for the view: the newest estimate, recent history, rates and counters."""

    frames: int = 0
    dropped: int = 0
    fps: float = 0.0
    source_fps: float = 0.0
    latency_ms: float = float("nan")
    latency_p95_ms: float = float("nan")
    last: dict[str, Any] = field(default_factory=dict)
    history: dict[str, deque] = field(default_factory=dict)
    lsl_dropped: int = 0
    lsl_consumers: bool = False
    messages: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class LiveResult:
    """How a live run ended: ``reason`` is "end" (file), "stopped" (Ctrl-C) or "camera_lost"."""

    reason: str
    message: str
    frames: int
    dropped: int
    fps: float
    latency_ms: np.ndarray
    lsl_dropped: int = 0


def run_live(
    predictor: Any,
    source: FrameSource,
    *,
    csv_sink: CsvSink | None = None,
    overlay: OverlaySink | None = None,
    outlet: Any | None = None,
    stop: threading.Event | None = None,
    on_status: Callable[[LiveStatus], None] | None = None,
    status_interval_s: float = 0.1,
    max_frames: int | None = None,
) -> LiveResult:
    """Estimate every frame the source delivers until it ends, ``stop`` is set or the camera
    is lost; write each estimate to the sinks. The sinks are closed by the caller."""
    stop = stop or threading.Event()
    st = LiveStatus(source_fps=source.fps)
    st.history = {k: deque(maxlen=120) for k in ("fused_N", "spatial_N", "temporal_dN")}
    lat: list[float] = []
    times: deque[float] = deque(maxlen=121)
    reason, message = "end", ""
    last_status = 0.0
    source.start()
    try:
        for fr in source.frames(stop):
            est = predictor.push(fr.image, fr.index)
            t_ready = time.monotonic()
            lat_ms = (t_ready - fr.t_capture_s) * 1e3
            lat.append(lat_ms)
            times.append(t_ready)
            row = {
                "frame": fr.index, "t_s": fr.t_s, "t_capture_s": fr.t_capture_s,
                "latency_ms": lat_ms, "spatial_N": est.spatial_N, "stacked_N": est.stacked_N,
                "temporal_dN": est.temporal_dN, "fused_N": est.fused_N,
                "ok_spatial": est.ok_spatial, "spatial_colour_only": est.spatial_colour_only,
                "ok_temporal": est.ok_temporal, "reason": est.reason,
            }
            if csv_sink is not None:
                csv_sink.add(row)
            if overlay is not None:
                overlay.add(fr.image, row)
            if outlet is not None:
                outlet.put([(fr.t_capture_s, est.spatial_N, est.temporal_dN, est.fused_N)])
            st.frames += 1
            st.last = row
            for k, h in st.history.items():
                h.append(row[k])
            if max_frames is not None and st.frames >= max_frames:
                reason = "stopped"
                break
            if on_status is not None and t_ready - last_status >= status_interval_s:
                last_status = t_ready
                _fill(st, lat, times, source, outlet)
                on_status(st)
                st.messages = []
        if stop.is_set():
            reason = "stopped"
    except CameraLostError as exc:
        reason, message = "camera_lost", str(exc)
    except KeyboardInterrupt:
        reason = "stopped"
    finally:
        source.close()
    _fill(st, lat, times, source, outlet)
    if on_status is not None:
        on_status(st)
    return LiveResult(reason=reason, message=message, frames=st.frames, dropped=source.dropped,
                      fps=st.fps, latency_ms=np.asarray(lat, float),
                      lsl_dropped=0 if outlet is None else int(outlet.dropped))


def _fill(st: LiveStatus, lat: list[float], times: deque, source: FrameSource,
          outlet: Any | None) -> None:
    st.dropped = source.dropped
    if len(times) >= 2:
        st.fps = (len(times) - 1) / (times[-1] - times[0]) if times[-1] > times[0] else 0.0
    if lat:
        recent = np.asarray(lat[-120:])
        st.latency_ms = float(recent[-1])
        st.latency_p95_ms = float(np.percentile(recent, 95))
    if outlet is not None:
        st.lsl_dropped = int(outlet.dropped)
        st.lsl_consumers = bool(outlet.have_consumers())
        if outlet.error:
            st.messages.append(outlet.error)
