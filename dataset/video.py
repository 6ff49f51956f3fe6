"""Opening a video file for reading: the checks every reader of a user's video needs.

A missing path, a folder, an empty file, a file FFmpeg cannot decode and a video that ends
long before the frame count its container states (a truncated copy) are refused in one line
(:class:`UsageError` / :class:`FormatError`, exit 2) naming the path and what to do.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dataset.errors import FormatError, UsageError

#: What to do about a video that cannot be read.
VIDEO_HINT = "give the camera's video file (copy it again if it was cut short)"


def open_video(path: str | os.PathLike[str]) -> Any:  # -> cv2.VideoCapture
    """An opened ``cv2.VideoCapture`` of ``path``, or a one-line error."""
    import cv2

    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{p} is a folder, not a video; {VIDEO_HINT}")
    if not p.is_file():
        raise UsageError(f"video {str(p)!r} does not exist; check the path")
    if p.stat().st_size == 0:
        raise FormatError(f"video {str(p)!r} is an empty file; {VIDEO_HINT}")
    cap = cv2.VideoCapture(str(p))
    if not cap.isOpened():
        cap.release()
        raise FormatError(
            f"cannot read video {str(p)!r}: not a video OpenCV/FFmpeg can decode; {VIDEO_HINT}"
        )
    return cap


def check_complete(path: str | os.PathLike[str], decoded: int, stated: int) -> None:
    """FormatError when fewer than ``stated`` frames (the container's frame count, 0 when it
    does not say) could be decoded, beyond a 1 % (at least 2 frames) margin for containers
    whose count is an estimate: the file was cut short or is damaged."""
    if stated > 0 and decoded < stated - max(2, stated // 100):
        raise FormatError(
            f"video {str(path)!r} ends after {decoded} of its {stated} frames (truncated or "
            f"damaged); {VIDEO_HINT}"
        )


@dataclass(frozen=True)
class VideoInfo:
    """What the container says about a video, checked by :func:`probe_video`."""

    width: int
    height: int
    fps: float
    n_frames: int

    def describe(self) -> str:
        return f"{self.width}x{self.height} at {self.fps:.3f} fps"


def probe_video(path: str | os.PathLike[str]) -> VideoInfo:
    """Open ``path``, decode its first frame and the last one its container states (so a copy
    cut short is refused before any work), and return its size, rate and frame count. A
    one-line error for anything that is not a readable video of at least 2 frames."""
    import cv2

    cap = open_video(path)
    try:
        info = VideoInfo(
            width=int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            height=int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
            fps=float(cap.get(cv2.CAP_PROP_FPS)),
            n_frames=int(cap.get(cv2.CAP_PROP_FRAME_COUNT)),
        )
        ok, _ = cap.read()
        if not ok:
            raise FormatError(f"video {str(path)!r} has no decodable frame; {VIDEO_HINT}")
        if info.n_frames < 2:
            raise FormatError(
                f"{str(path)!r} holds {max(info.n_frames, 1)} frame, not a video; {VIDEO_HINT}"
            )
        # a seek past what can be decoded stops at the last decodable frame (or fails)
        cap.set(cv2.CAP_PROP_POS_FRAMES, info.n_frames - 1)
        ok, _ = cap.read()
        check_complete(path, int(cap.get(cv2.CAP_PROP_POS_FRAMES)) if ok else 0, info.n_frames)
    finally:
        cap.release()
    return info
