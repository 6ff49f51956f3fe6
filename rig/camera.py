"""Optional webcam capture beside a recording (``rig record --camera 0``).

A thread reads frames with OpenCV ``VideoCapture(source)``, stamps each with the host clock
(``time.monotonic_ns()`` right after ``read()`` returns) and encodes it to a video file (MPEG-4
Part 2, ``mp4v``) next to the recording. The recorder collects the timestamps with
:meth:`CameraCapture.take_timestamps` and writes them to ``camera/t_host_ns`` in the HDF5 file,
so frame ``i`` of the video was read at ``camera/t_host_ns[i]``.

The main use case remains a separate camera with its own file, aligned by the LED; this is the
quick alternative for a webcam on the recording host.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from dataset.errors import UsageError
from rig.errors import RigConnectionError


class CameraNotFoundError(RigConnectionError, UsageError):
    """No camera could be opened at the requested index (bad input: exit 2)."""

    exit_code = 2


class CameraCapture:
    """Capture frames from a camera (or, for tests, a video file) in a background thread.

    Args:
        source: camera index (``VideoCapture(index)``) or a path/URL OpenCV can open.
        video_path: where to encode the frames (``.mp4``, codec mp4v); must not exist unless
            ``force``.
        fps: frame rate written into the video header; default the camera's, else 30.
        force: overwrite an existing video file.

    Raises:
        CameraNotFoundError: the source cannot be opened or delivers no frame.
    """

    def __init__(
        self,
        source: int | str,
        video_path: str | os.PathLike[str],
        *,
        fps: float | None = None,
        force: bool = False,
    ) -> None:
        self.source = source
        self.video_path = Path(video_path)
        if self.video_path.exists() and not force:
            raise UsageError(
                f"{self.video_path} exists; refusing to overwrite it. Use --force or another name."
            )
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        try:
            cap = cv2.VideoCapture(source)
            ok = cap.isOpened()
            first = cap.read() if ok else (False, None)
        finally:
            cv2.utils.logging.setLogLevel(level)
        if not ok or not first[0] or first[1] is None:
            cap.release()
            what = f"camera {source}" if isinstance(source, int) else repr(source)
            hint = (
                " (no /dev/video* device on this machine)"
                if isinstance(source, int) and not any(Path("/dev").glob("video*"))
                else ""
            )
            raise CameraNotFoundError(
                f"cannot open {what}{hint}. Check the camera index with another program, "
                "or record without --camera."
            )
        t_first_ns = time.monotonic_ns()
        self._cap = cap
        self._first = (t_first_ns, first[1])
        h, w = first[1].shape[:2]
        self.frame_size = (int(w), int(h))
        cam_fps = cap.get(cv2.CAP_PROP_FPS)
        self.fps = float(fps or (cam_fps if cam_fps and 1 <= cam_fps <= 1000 else 30.0))
        self._lock = threading.Lock()
        self._stamps: list[int] = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._writer: cv2.VideoWriter | None = None
        self.n_frames = 0
        self.error: str | None = None

    def start(self) -> None:
        """Create the video file and start the capture thread."""
        writer = cv2.VideoWriter(
            str(self.video_path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, self.frame_size
        )
        if not writer.isOpened():
            self._cap.release()
            raise UsageError(f"cannot create video file {self.video_path} (codec mp4v)")
        self._writer = writer
        self._thread = threading.Thread(target=self._run, name="camera", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        assert self._writer is not None
        t_ns, frame = self._first
        try:
            while True:
                self._writer.write(frame)
                with self._lock:
                    self._stamps.append(t_ns)
                    self.n_frames += 1
                if self._stop.is_set():
                    break
                ok, frame = self._cap.read()
                t_ns = time.monotonic_ns()
                if not ok or frame is None:
                    if isinstance(self.source, int):
                        self.error = f"camera {self.source} stopped delivering frames"
                    break
        except cv2.error as exc:  # pragma: no cover - depends on the device
            self.error = f"camera error: {exc}"

    def take_timestamps(self) -> np.ndarray:
        """Host timestamps (ns) of the frames written since the last call, (k,) int64."""
        with self._lock:
            out, self._stamps = self._stamps, []
        return np.asarray(out, dtype=np.int64)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stop(self) -> None:
        """Stop the thread, finish the video file and release the camera. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        with contextlib.suppress(cv2.error):
            self._cap.release()

    def __enter__(self) -> CameraCapture:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
