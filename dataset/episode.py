"""The episode file: HDF5 schema "gripforce.episode" v1 (docs/formats/episode.md).

One video + one recording, aligned: per-frame times and labels, the sync result, the
calibration used, a link to the video (path relative to the episode file + sha256) and a copy
of the raw samples. :func:`write_episode` writes one (mode "w-", never clobbers);
:meth:`Episode.open` reads it back for the estimators.

``content_sha256`` (root attribute) is a hash of what a model learns from: the video's sha256,
the frame times, labels and valid mask. Splits record it and refuse episodes whose content
changed; caching features in the file later does not change it.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dataset.errors import FormatError, UsageError
from dataset.jsonutil import json_default
from dataset.schema import check_schema

SCHEMA = "gripforce.episode"
SCHEMA_VERSION = 1

#: Datasets under /frames, in the order they enter content_sha256.
HASHED_FRAME_FIELDS = ("t_video_s", "force_N", "force_mean_N", "dforce_N", "valid")


def file_sha256(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while True:
            b = fh.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def content_sha256(video_sha256: str, frames: dict[str, np.ndarray]) -> str:
    """Hash of the learnable content (see the module docstring)."""
    h = hashlib.sha256()
    h.update(video_sha256.encode())
    for name in HASHED_FRAME_FIELDS:
        a = np.ascontiguousarray(frames[name])
        h.update(name.encode())
        h.update(str(a.dtype.str).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


@dataclass(frozen=True, kw_only=True)
class EpisodeData:
    """Everything :func:`write_episode` stores."""

    #: Per-frame arrays (F rows): t_video_s, force_N (F,2), force_mean_N, dforce_N,
    #: dforce_raw_N, valid, invalid_reason, flags (F,2), led_brightness.
    frames: dict[str, np.ndarray]
    fps: float
    exposure_s: float
    width: int
    height: int
    #: "N" or "adc_counts" (raw builds).
    label_units: str
    video_path: Path
    video_sha256: str
    sync: dict[str, Any]
    led: dict[str, Any]
    #: The calibration file's JSON object (None for raw builds).
    calibration: dict[str, Any] | None
    #: Copy of the recording's samples: name -> array; and its attributes.
    raw: dict[str, np.ndarray]
    raw_attrs: dict[str, Any]
    recording_path: Path
    recording_sha256: str
    warnings: tuple[str, ...] = field(default_factory=tuple)
    software: str = "gripforce"


def _rel(path: Path, start: Path) -> str:
    return os.path.relpath(Path(path).resolve(), Path(start).resolve())


def write_episode(out: str | os.PathLike[str], data: EpisodeData) -> str:
    """Write an episode file; returns its content_sha256. Refuses to overwrite."""
    import h5py

    out = Path(out)
    frames = {k: np.asarray(v) for k, v in data.frames.items()}
    missing = [k for k in HASHED_FRAME_FIELDS if k not in frames]
    if missing:
        raise UsageError(f"episode frames lack {missing}")
    digest = content_sha256(data.video_sha256, frames)
    try:
        fh = h5py.File(out, "w-")
    except (FileExistsError, OSError) as exc:
        if out.exists():
            raise UsageError(f"{out} already exists; choose another name or delete it") from exc
        raise UsageError(f"cannot create {out}: {exc}") from exc
    with fh:
        a = fh.attrs
        a["schema"] = SCHEMA
        a["schema_version"] = SCHEMA_VERSION
        a["content_sha256"] = digest
        a["n_frames"] = int(frames["t_video_s"].size)
        a["fps"] = float(data.fps)
        a["exposure_s"] = float(data.exposure_s)
        a["width"] = int(data.width)
        a["height"] = int(data.height)
        a["label_units"] = data.label_units
        a["video_relpath"] = _rel(data.video_path, out.parent)
        a["video_sha256"] = data.video_sha256
        a["recording_relpath"] = _rel(data.recording_path, out.parent)
        a["recording_sha256"] = data.recording_sha256
        a["warnings"] = json.dumps(list(data.warnings))
        a["software"] = data.software
        from datetime import UTC, datetime

        a["created_utc"] = datetime.now(UTC).isoformat(timespec="seconds")
        g = fh.create_group("frames")
        for name, arr in frames.items():
            g.create_dataset(name, data=arr, compression="gzip" if arr.size > 4096 else None)
        s = fh.create_group("sync")
        s.attrs["json"] = json.dumps(data.sync, default=json_default)
        for k, v in data.sync.items():
            if isinstance(v, (int, float, str, bool)):
                s.attrs[k] = v
        led = fh.create_group("led")
        led.attrs["json"] = json.dumps(data.led, default=json_default)
        cal = fh.create_group("calibration")
        cal.attrs["json"] = json.dumps(data.calibration) if data.calibration is not None else ""
        r = fh.create_group("raw")
        for name, arr in data.raw.items():
            r.create_dataset(name, data=np.asarray(arr), compression="gzip")
        r.attrs["recording_attrs"] = json.dumps(data.raw_attrs, default=json_default)
    return digest


class Episode:
    """A read-only episode, loaded into memory (arrays are small: a few MB per 100 s).

    Attributes (F frames): ``t_video_s (F,)`` exposure start on the video clock,
    ``force_N (F, 2)`` left/right (units: ``label_units``, "N" or "adc_counts"; NaN where no
    samples cover the exposure), ``force_mean_N (F,)``, ``dforce_N (F,)`` filtered force
    difference per frame, ``dforce_raw_N (F,)`` unfiltered, ``valid (F,) bool``,
    ``invalid_reason (F,) uint8``, ``fps``, ``exposure_s``, ``video_path`` (absolute),
    ``sync`` / ``led`` / ``calibration`` dicts, ``attrs`` (root attributes),
    ``content_sha256``.
    """

    def __init__(self, path: Path, arrays: dict[str, np.ndarray], attrs: dict[str, Any],
                 sync: dict[str, Any], led: dict[str, Any], calibration: dict[str, Any] | None):
        self.path = path
        self.arrays = arrays
        self.attrs = attrs
        self.sync = sync
        self.led = led
        self.calibration = calibration
        self.t_video_s = arrays["t_video_s"]
        self.force_N = arrays["force_N"]
        self.force_mean_N = arrays["force_mean_N"]
        self.dforce_N = arrays["dforce_N"]
        self.dforce_raw_N = arrays.get("dforce_raw_N", np.full_like(self.dforce_N, np.nan))
        self.valid = arrays["valid"].astype(bool)
        self.invalid_reason = arrays.get("invalid_reason", np.zeros(self.valid.shape, np.uint8))
        self.fps = float(attrs["fps"])
        self.exposure_s = float(attrs.get("exposure_s", 1.0 / self.fps))
        self.label_units = str(attrs.get("label_units", "N"))
        self.content_sha256 = str(attrs["content_sha256"])
        self.video_sha256 = str(attrs["video_sha256"])
        self.video_path = (path.parent / str(attrs["video_relpath"])).resolve()

    def __len__(self) -> int:
        return int(self.t_video_s.size)

    @property
    def n_frames(self) -> int:
        return len(self)

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> Episode:
        """Read an episode; FormatError for anything that is not a readable v1 episode."""
        import h5py

        p = Path(path)
        if p.is_dir():
            raise UsageError(f"{p} is a folder, not an episode; give the .h5 file rig dataset "
                             "build wrote")
        if not p.is_file():
            raise UsageError(f"episode {str(p)!r} does not exist; check the path")
        try:
            fh = h5py.File(p, "r")
        except OSError as exc:
            raise FormatError(
                f"{p}: not a readable HDF5 file (truncated or damaged?); rebuild it with "
                "rig dataset build"
            ) from exc
        try:
            with fh:
                attrs = {k: _attr(v) for k, v in fh.attrs.items()}
                check_schema(p, attrs.get("schema"), attrs.get("schema_version"),
                             expected_name=SCHEMA, supported_versions=(SCHEMA_VERSION,),
                             what="episode", hint="build one with rig dataset build")
                problems = [f"missing frames/{k}" for k in HASHED_FRAME_FIELDS
                            if f"frames/{k}" not in fh]
                problems += [f"missing attribute {k}" for k in
                             ("fps", "content_sha256", "video_sha256", "video_relpath")
                             if k not in attrs]
                if problems:
                    raise FormatError(f"{p}: " + "; ".join(problems)
                                      + "; rebuild it with rig dataset build")
                arrays = {k: np.asarray(v[()]) for k, v in fh["frames"].items()}
                sync = _json_attr(fh, "sync")
                led = _json_attr(fh, "led")
                cal_txt = fh["calibration"].attrs.get("json", "") if "calibration" in fh else ""
                cal_txt = _attr(cal_txt)
                calibration = json.loads(cal_txt) if cal_txt else None
        except FormatError:
            raise
        except (OSError, KeyError, ValueError, TypeError) as exc:
            raise FormatError(
                f"{p}: damaged episode file ({exc}); rebuild it with rig dataset build"
            ) from exc
        n = arrays["t_video_s"].size
        bad = [k for k, v in arrays.items() if v.shape[0] != n]
        if bad:
            raise FormatError(f"{p}: frame arrays {bad} do not have {n} rows")
        return cls(p, arrays, attrs, sync, led, calibration)

    def raw(self) -> dict[str, np.ndarray]:
        """The copy of the recording's samples (read on demand)."""
        import h5py

        with h5py.File(self.path, "r") as fh:
            return {k: np.asarray(v[()]) for k, v in fh["raw"].items()}

    def summary(self) -> dict[str, Any]:
        """A JSON-able summary: sync result, label ranges, validity (what ``rig dataset
        inspect`` prints)."""
        from dataset.labels import REASON_NAMES

        v = self.valid
        fm = self.force_mean_N[v]
        reasons = {name: int(((self.invalid_reason & bit) > 0).sum()) for bit, name in
                   REASON_NAMES.items()}
        rng = [float(np.nanmin(fm)), float(np.nanmax(fm))] if fm.size else [None, None]
        return {
            "path": str(self.path),
            "n_frames": len(self),
            "fps": self.fps,
            "exposure_s": self.exposure_s,
            "duration_s": float(self.t_video_s[-1] - self.t_video_s[0] + 1 / self.fps),
            "n_valid": int(v.sum()),
            "invalid_frames": reasons,
            "label_units": self.label_units,
            "force_mean_range": rng,
            "force_range": [
                [float(np.nanmin(self.force_N[v, i])), float(np.nanmax(self.force_N[v, i]))]
                if v.any() else [None, None] for i in range(2)
            ],
            "dforce_range": [float(np.nanmin(self.dforce_N[v])), float(np.nanmax(self.dforce_N[v]))]
            if v.any() else [None, None],
            "sync": self.sync,
            "led_roi": self.led.get("roi"),
            "video": str(self.video_path),
            "video_sha256": self.video_sha256,
            "content_sha256": self.content_sha256,
            "warnings": self.attrs.get("warnings", "[]"),
        }

    def verify_content(self) -> None:
        """Recompute content_sha256 from the arrays; FormatError if it differs."""
        got = content_sha256(self.video_sha256, self.arrays)
        if got != self.content_sha256:
            raise FormatError(f"{self.path}: labels changed since the episode was written")

    def verify_video(self) -> None:
        """Check that the linked video exists and has the recorded sha256."""
        if not self.video_path.is_file():
            raise FormatError(
                f"{self.path}: video {self.video_path} not found (moved? the episode stores "
                f"the path relative to itself: {self.attrs['video_relpath']})"
            )
        got = file_sha256(self.video_path)
        if got != self.video_sha256:
            raise FormatError(f"{self.path}: video {self.video_path} changed since the build "
                              f"(sha256 {got[:12]} != {self.video_sha256[:12]})")

    def iter_frames(
        self, start: int = 0, stop: int | None = None, *, verify_video: bool = False
    ) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(index, frame_bgr)`` (uint8 H x W x 3) for frames ``start <= index < stop``.

        Decodes sequentially; each frame's presentation time is checked against
        ``t_video_s[index]`` (within half a frame), so a frame never gets another's label.
        """
        import cv2

        n = len(self)
        stop = n if stop is None else min(stop, n)
        if not 0 <= start <= stop:
            raise UsageError(f"frame range must satisfy 0 <= start <= stop <= {n}, got "
                             f"{start}, {stop}")
        if verify_video:
            self.verify_video()
        if start == stop:
            return
        if not self.video_path.is_file():
            raise FormatError(f"{self.path}: video {self.video_path} not found")
        half = 0.5 / self.fps
        cap = cv2.VideoCapture(str(self.video_path))
        try:
            seek = start > 0
            if seek:
                # Seek a little before and walk forward by timestamps (seeks can land early).
                cap.set(cv2.CAP_PROP_POS_FRAMES, max(0, start - 3))
            while True:
                ok, frame = cap.read()
                if not ok:
                    raise FormatError(
                        f"{self.video_path}: the video ended before frame {stop - 1}"
                    )
                t = cap.get(cv2.CAP_PROP_POS_MSEC) * 1e-3
                i = int(np.searchsorted(self.t_video_s, t - half))
                if i >= n or abs(self.t_video_s[i] - t) > half:
                    raise FormatError(
                        f"{self.video_path}: a frame at {t:.4f} s matches no episode frame; "
                        "is this the video the episode was built from?"
                    )
                if seek:
                    seek = False
                    if i > start:  # landed past start: read from the beginning instead
                        cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                        continue
                if i < start:
                    continue
                yield i, frame
                if i + 1 >= stop:
                    return
        finally:
            cap.release()


def _attr(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def _json_attr(fh: Any, group: str) -> dict[str, Any]:
    if group not in fh:
        return {}
    txt = _attr(fh[group].attrs.get("json", ""))
    return json.loads(txt) if txt else {}
