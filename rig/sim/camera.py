"""The virtual camera: frame clock, exposure maths, sensor noise and H.264 encoding.

The camera runs on its own clock: frame ``n`` starts its exposure at ``n * 1001 / 60000`` s
(59.94 fps, like the Canon EOS Rebel SL2 of the paper) and integrates light for
``exposure_s``. Everything that varies within a frame (force, LED, mains flicker) is averaged
over that exposure window, which is where the LED's sub-frame information comes from.

Encoding pipes raw BGR frames into Debian's ``ffmpeg`` (libx264, yuv420p, ``.mov``) running in
its own process, fed from a writer thread so rendering and encoding overlap.
"""

from __future__ import annotations

import contextlib
import queue
import shutil
import subprocess
import tempfile
import threading
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

from dataset.errors import UsageError
from rig.errors import RigError

#: The camera's frame rate, exactly (NTSC-style 59.94 fps).
FPS = Fraction(60000, 1001)
#: Frame period in seconds (1001/60000 s = 16.683 ms).
FRAME_PERIOD_S = 1001 / 60000


@dataclass(frozen=True, kw_only=True)
class CameraParams:
    """What the camera adds to the scene. Defaults resemble a DSLR at 1/120 s, ISO ~400."""

    # Exposure (shutter) time per frame in seconds; must be shorter than a frame period.
    exposure_s: float = 1 / 120
    # Standard deviation of additive sensor noise in 8-bit counts (0 disables).
    noise_sigma: float = 2.0
    # Gaussian blur sigma in output pixels applied to the static layers (lens + demosaicing).
    blur_sigma_px: float = 0.6
    # libx264 constant rate factor (lower = better quality, bigger file).
    crf: int = 20
    # libx264 preset (speed/size trade-off).
    preset: str = "veryfast"
    # Keyframe interval in frames (Canon-like long GOP with B-frames).
    gop: int = 30

    def __post_init__(self) -> None:
        if not 0 < self.exposure_s <= FRAME_PERIOD_S:
            raise UsageError(
                f"exposure_s must be in (0, {FRAME_PERIOD_S:.5f}] s, got {self.exposure_s}"
            )
        if self.noise_sigma < 0:
            raise UsageError(f"noise_sigma must be >= 0, got {self.noise_sigma}")
        if self.blur_sigma_px < 0:
            raise UsageError(f"blur_sigma_px must be >= 0, got {self.blur_sigma_px}")
        if not 0 <= self.crf <= 51:
            raise UsageError(f"crf must be 0..51, got {self.crf}")
        if self.gop < 1:
            raise UsageError(f"gop must be >= 1, got {self.gop}")


def frame_times_s(n_frames: int) -> np.ndarray:
    """Exposure start of frames 0..n-1 on the camera clock, seconds, shape (n,)."""
    return np.arange(n_frames, dtype=np.float64) * (1001 / 60000)


def n_frames_for(duration_s: float) -> int:
    """Number of frames whose exposure starts within ``duration_s`` seconds of video."""
    return int(np.floor(duration_s * 60000 / 1001 + 1e-9))


def exposure_overlap(
    t_start_s: np.ndarray, exposure_s: float, on_s: float, off_s: float | None
) -> np.ndarray:
    """Fraction of each exposure window during which a light is on.

    ``t_start_s`` (F,) exposure starts; the light is on in ``[on_s, off_s)`` (``off_s=None``:
    never goes off). Returns (F,) values in [0, 1]: the sub-frame brightness of the LED.
    """
    t0 = np.asarray(t_start_s, dtype=np.float64)
    t1 = t0 + exposure_s
    hi = t1 if off_s is None else np.minimum(t1, off_s)
    lo = np.maximum(t0, on_s)
    return np.clip((hi - lo) / exposure_s, 0.0, 1.0)


def flicker_gain(
    t_start_s: np.ndarray, exposure_s: float, mains_hz: float, depth: float, phase: float = 0.0
) -> np.ndarray:
    """Mean relative light level over each exposure for mains-powered lighting.

    The lamp's output is ``1 + depth * cos(2*pi*2*mains_hz*t + phase)`` (it flickers at twice
    the mains frequency); integrating it over ``[t, t + exposure_s]`` gives what each frame
    sees. At 59.94 fps a 50 Hz supply (100 Hz flicker) aliases to a 19.88 Hz ripple; a 60 Hz
    supply with a 1/120 s exposure integrates whole periods and cancels. Returns (F,).
    """
    t0 = np.asarray(t_start_s, dtype=np.float64)
    if depth == 0 or mains_hz <= 0:
        return np.ones_like(t0)
    w = 2 * np.pi * 2 * mains_hz
    avg = (np.sin(w * (t0 + exposure_s) + phase) - np.sin(w * t0 + phase)) / (w * exposure_s)
    return 1.0 + depth * avg


class NoiseBank:
    """Pre-drawn sensor noise, re-used at random offsets (drawing 6M normals per frame is slow).

    Holds ``n`` noise fields slightly larger than the frame as separate positive and negative
    uint8 parts so that adding noise is two saturating uint8 operations.
    """

    def __init__(self, shape: tuple[int, int, int], sigma: float, rng: np.random.Generator,
                 n: int = 6, margin: int = 16) -> None:
        if n < 2:
            raise UsageError(f"NoiseBank needs n >= 2 fields, got {n}")
        h, w, c = shape
        self.shape = shape
        self.margin = margin
        self.enabled = sigma > 0
        self._last = -1
        self._pos: list[np.ndarray] = []
        self._neg: list[np.ndarray] = []
        if not self.enabled:
            return
        for _ in range(n):
            z = rng.standard_normal((h + margin, w + margin, c), dtype=np.float32) * sigma
            z = np.rint(z)
            self._pos.append(np.clip(z, 0, 255).astype(np.uint8))
            self._neg.append(np.clip(-z, 0, 255).astype(np.uint8))

    def apply(self, frame: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Add noise to ``frame`` (H,W,3 uint8) in place and return it."""
        if not self.enabled:
            return frame
        h, w, _ = self.shape
        # never the same field twice in a row: consecutive frames get independent noise (a
        # re-used field at another offset would look like coherent motion to optical flow)
        k = int(rng.integers(len(self._pos) - 1))
        k = k + 1 if k >= self._last else k
        self._last = k
        dy, dx = (int(v) for v in rng.integers(0, self.margin, size=2))
        cv2.add(frame, self._pos[k][dy:dy + h, dx:dx + w], dst=frame)
        cv2.subtract(frame, self._neg[k][dy:dy + h, dx:dx + w], dst=frame)
        return frame


def find_ffmpeg() -> str:
    """Path of the ffmpeg executable (Debian's, with libx264)."""
    exe = shutil.which("ffmpeg")
    if exe is None:
        raise RigError("ffmpeg not found: install it with `make install` (Debian package ffmpeg)")
    return exe


class VideoWriter:
    """Encode BGR frames to H.264 in a .mov at exactly 60000/1001 fps through ffmpeg.

    Frames are queued to a thread that writes them to ffmpeg's stdin, so the caller's
    rendering overlaps with the pipe and the encoder. Use as a context manager.
    """

    def __init__(self, path: str | Path, size: tuple[int, int], camera: CameraParams,
                 *, queue_frames: int = 8) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise UsageError(f"{self.path} exists already: choose another output or delete it")
        w, h = size
        if w % 2 or h % 2:
            raise UsageError(f"resolution must have even width and height for yuv420p, got {w}x{h}")
        self.size = (w, h)
        cmd = [
            find_ffmpeg(), "-hide_banner", "-loglevel", "error", "-nostdin",
            "-f", "rawvideo", "-pix_fmt", "bgr24", "-s", f"{w}x{h}", "-r", "60000/1001",
            "-i", "pipe:0",
            "-c:v", "libx264", "-preset", camera.preset, "-crf", str(camera.crf),
            "-profile:v", "high", "-g", str(camera.gop), "-bf", "2",
            "-pix_fmt", "yuv420p", "-r", "60000/1001", "-video_track_timescale", "60000",
            "-movflags", "+faststart", "-f", "mov", str(self.path),
        ]
        self._stderr = tempfile.TemporaryFile()  # noqa: SIM115 (closed in close()/abort())
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=self._stderr)
        self._queue: queue.Queue[bytes | None] = queue.Queue(maxsize=queue_frames)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._pump, name="ffmpeg-writer", daemon=True)
        self._thread.start()
        self.frames_written = 0

    def _pump(self) -> None:
        stdin = self._proc.stdin
        assert stdin is not None
        try:
            while True:
                item = self._queue.get()
                if item is None:
                    break
                stdin.write(item)
        except BaseException as exc:  # broken pipe: ffmpeg died; reported in close()
            self._error = exc
            while self._queue.get() is not None:  # drain so the producer never blocks
                pass
        finally:
            with contextlib.suppress(OSError):
                stdin.close()

    def write(self, frame: np.ndarray) -> None:
        """Queue one frame (H,W,3 uint8 BGR)."""
        h, w = frame.shape[:2]
        if (w, h) != self.size or frame.dtype != np.uint8:
            raise UsageError(f"frame must be {self.size[0]}x{self.size[1]} uint8, got {w}x{h}")
        self._queue.put(frame.tobytes())
        self.frames_written += 1

    def close(self) -> None:
        """Flush, wait for ffmpeg, raise RigError if encoding failed."""
        if self._proc.poll() is None or self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        self._proc.wait()
        self._stderr.seek(0)
        stderr = self._stderr.read()
        self._stderr.close()
        if self._proc.returncode != 0 or self._error is not None:
            msg = stderr.decode(errors="replace").strip().splitlines()
            tail = msg[-1] if msg else str(self._error)
            raise RigError(f"ffmpeg failed writing {self.path}: {tail}")

    def abort(self) -> None:
        """Stop ffmpeg without waiting for a clean file (used on errors/Ctrl-C)."""
        self._proc.kill()
        self._queue.put(None)
        self._thread.join(timeout=5)
        self._proc.wait()
        self._stderr.close()

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def probe_video(path: str | Path) -> tuple[float, int, int, int]:
    """(fps, frame count, width, height) of a video as OpenCV reports them."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise RigError(f"cannot open video {path}")
    try:
        return (
            float(cap.get(cv2.CAP_PROP_FPS)),
            int(cap.get(cv2.CAP_PROP_FRAME_COUNT)),
            int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        )
    finally:
        cap.release()
