"""A whole synthetic session in one call: video + recording + truth, from one force profile.

``simulate_session(out_dir, duration_s=100, seed=0)`` writes

- ``video.mov``: what the camera saw (H.264, yuv420p, exactly 60000/1001 fps), rendered by
  :mod:`rig.sim.scene`; the camera starts recording ``camera_lead_s`` (1..10 s, by seed)
  before the MCU stream, and stops a little after it;
- ``recording.h5``: made by the real recorder (:func:`rig.recorder.record`) talking to the
  real :class:`rig.sim.firmware.VirtualFirmware` over a pty, run faster than real time;
- ``truth.h5``: schema ``gripforce.truth`` v1 (docs/formats/truth.md): true force at every MCU
  sample and averaged over every frame's exposure, the true clock relation
  ``t_video_s = offset + scale * t_mcu_us * 1e-6``, the LED edges on both clocks, the FSR and
  scene parameters and the seed.

The force profile is anchored at the start of the MCU stream (the first sample, when the LED
lights): the hand exerts ``profile(t)`` at ``t`` seconds after the LED came on, on the true
clock; before the stream the hand rests at ``profile(0)`` and after the profile's end at its
last value. So the video and the forces are deterministic in the seed even though the
firmware's clock origin depends on how long the host took to open the port.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import h5py
import numpy as np

from dataset.errors import UsageError
from rig.sim.camera import (
    FRAME_PERIOD_S,
    CameraParams,
    VideoWriter,
    frame_times_s,
    n_frames_for,
    probe_video,
)
from rig.sim.scene import Scene, SceneParams, SceneTimeline, build_timeline

TRUTH_SCHEMA = "gripforce.truth"
TRUTH_VERSION = 1
#: Default resolution of synthetic sessions (fast enough for `make demo` on 2 cores).
DEFAULT_RESOLUTION = (640, 360)

ProgressFn = Callable[[str, int, int], None]


class _StreamAligned:
    """Wrap a profile so that its time 0 is the firmware's first sample (LED on).

    The firmware only evaluates the profile at sample ticks; the first call fixes the origin.
    Times are clamped to ``[0, duration_s]`` (rest before, last value after)."""

    def __init__(self, base, duration_s: float | None) -> None:
        self.base = base
        self.end_s = duration_s
        self.origin_s: float | None = None
        self.duration_s: float | None = None

    def __call__(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=np.float64).ravel()
        if self.origin_s is None:
            self.origin_s = float(t[0])
        return self.base(_clamp(t - self.origin_s, self.end_s))


def stream_aligned(base) -> _StreamAligned:
    """``base`` with its time 0 at the firmware's first streamed sample (the LED lights with
    it), held at its last value after its end: a participant who starts when the LED does."""
    return _StreamAligned(base, getattr(base, "duration_s", None))


def _clamp(t: np.ndarray, end_s: float | None) -> np.ndarray:
    return np.clip(t, 0.0, end_s) if end_s is not None else np.maximum(t, 0.0)


@dataclass(frozen=True, kw_only=True)
class SessionPlan:
    """The random choices of a session, all drawn from the seed."""

    seed: int
    duration_s: float
    # seconds the camera records before the MCU stream starts (LED on), 1..10
    camera_lead_s: float
    # seconds the recording continues after the LED goes off (so the off edge is recorded)
    post_s: float
    # seconds the camera keeps recording after the MCU stream stops
    camera_tail_s: float
    # MCU clock error (ceramic resonator), ppm
    mcu_clock_ppm: float
    # MCU time at the firmware's true time 0 (uptime when the port was opened), us
    t_mcu0_us: int
    rate_hz: int
    led_ms: int
    # LED sync mode ("coded" or "pulse") and the session id the recorder sends
    sync: str = "coded"
    session_id: int = 0

    @property
    def video_duration_s(self) -> float:
        return self.camera_lead_s + self.duration_s + self.post_s + self.camera_tail_s


def plan_session(seed: int, duration_s: float, rate_hz: int = 100,
                 sync: str = "coded") -> SessionPlan:
    """Draw the session's lead, clock error, ... from ``seed`` (deterministic)."""
    rng = np.random.default_rng([int(seed), 0x5E5510])
    # the session id comes from its own stream, so the other draws stay as they were
    session_id = int(np.random.default_rng([int(seed), 0x51D]).integers(0, 2**32))
    return SessionPlan(
        sync=sync, session_id=session_id,
        seed=int(seed), duration_s=float(duration_s),
        camera_lead_s=float(rng.uniform(1.0, 10.0)),
        post_s=1.0,
        camera_tail_s=float(rng.uniform(0.5, 2.0)),
        mcu_clock_ppm=float(np.clip(rng.normal(0.0, 350.0), -1200.0, 1200.0)),
        t_mcu0_us=int(rng.uniform(0.3e6, 2.5e6)),
        rate_hz=int(rate_hz),
        led_ms=int(round(duration_s * 1000)),
    )


@dataclass(frozen=True)
class SessionResult:
    """Paths and key figures of a simulated session."""

    out_dir: Path
    video_path: Path
    recording_path: Path
    truth_path: Path
    n_frames: int
    n_samples: int
    video_from_mcu_offset_s: float
    video_from_mcu_scale: float
    led_on_video_s: float
    led_off_video_s: float
    render_fps: float
    preview_path: Path | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}


def parse_resolution(text: str) -> tuple[int, int]:
    """'WxH' -> (w, h); raises UsageError naming the expected form."""
    try:
        w_s, h_s = text.lower().split("x")
        w, h = int(w_s), int(h_s)
    except ValueError:
        raise UsageError(f"--resolution must look like 1920x1080, got {text!r}") from None
    if w < 160 or h < 90 or w % 2 or h % 2 or w > 7680 or h > 4320:
        raise UsageError(f"--resolution must be even, 160x90..7680x4320, got {text!r}")
    return w, h


def _record(plan: SessionPlan, profile, rec_path: Path, fsr_pair, progress: ProgressFn | None,
            faults=None):
    """Run the real recorder against the virtual firmware (speed 0, ``faults`` injected);
    return its truth log."""
    from rig.recorder import RecordConfig, record
    from rig.sim.firmware import VirtualFirmware

    total = int(round((plan.duration_s + plan.post_s) * plan.rate_hz))

    def on_status(st) -> None:
        if progress is not None:
            n = getattr(st, "n_samples", None)
            if n is None:
                n = getattr(st, "samples", 0)
            progress("recording", int(min(n, total)), total)

    with VirtualFirmware(profile, seed=plan.seed, clock_ppm=plan.mcu_clock_ppm,
                         t_mcu0_us=plan.t_mcu0_us, rate_hz=plan.rate_hz, led_ms=plan.led_ms,
                         speed=0.0, fsr_left=fsr_pair[0], fsr_right=fsr_pair[1],
                         faults=faults) as fw:
        cfg = RecordConfig(port=fw.port, output=rec_path,
                           duration_s=plan.duration_s + plan.post_s, rate_hz=plan.rate_hz,
                           led_ms=plan.led_ms, subject=f"virtual-seed-{plan.seed}",
                           sync=plan.sync, session_id=plan.session_id,
                           notes="rig simulate session (virtual firmware, speed 0)")
        result = record(cfg, on_status=on_status)
        truth = fw.truth
    if not result.ok:
        from rig.errors import RigError
        raise RigError(f"virtual recording ended early ({result.end_reason}): {result.message}")
    if progress is not None:
        progress("recording", total, total)
    return truth


def simulate_session(
    out_dir: str | Path,
    *,
    duration_s: float = 100.0,
    seed: int = 0,
    resolution: tuple[int, int] = DEFAULT_RESOLUTION,
    profile=None,
    preview: bool = False,
    progress: ProgressFn | None = None,
    scene_params: SceneParams | None = None,
    camera_params: CameraParams | None = None,
    rate_hz: int = 100,
    camera_lead_s: float | None = None,
    rig_seed: int | None = None,
    faults=None,
    sync: str = "coded",
) -> SessionResult:
    """Write video.mov, recording.h5 and truth.h5 of one synthetic session into ``out_dir``.

    Args:
        out_dir: directory (created if missing; existing session files are never clobbered).
        duration_s: length of the MCU recording (LED on-time = duration_s), seconds.
        seed: everything random (profile, sensors, clock, pose, look) follows from it.
        resolution: (width, height) of the video, even numbers.
        profile: force profile (callable t_s (N,) -> (N,2) N, time 0 = LED on); default
            ``builtin_profile(seed, duration_s)``.
        preview: also write ``contact-sheet.png`` (rest, mid-clench, peak frames).
        progress: ``progress(stage, done, total)`` callback ("recording", "rendering").
        scene_params, camera_params: difficulty settings (defaults: the measuring stick).
        rate_hz: MCU sample rate.
        camera_lead_s: override the seed's camera lead (seconds before the LED; tests).
        rig_seed: seed of the two FSR parts (default: ``seed``). Sessions recorded on the same
            bench rig share it, so one calibration serves them all.
        faults: a :class:`rig.sim.firmware.FaultConfig` for the virtual firmware (tests: what
            the recorder and the alignment do with damaged streams); default none.
        sync: the LED sync the recorder asks for: "coded" (dark marks coding the session id,
            drawn from the seed) or "pulse" (the paper's single pulse).

    Returns:
        A :class:`SessionResult` with the paths and the true clock relation.
    """
    from rig.sim.fsr import make_sensor_pair
    from rig.sim.profiles import builtin_profile

    if not duration_s > 0:
        raise UsageError(f"--duration must be > 0 s, got {duration_s}")
    out = Path(out_dir)
    paths = _session_paths(out)
    scene_params = scene_params or SceneParams()
    camera_params = camera_params or CameraParams()
    plan = _checked_plan(seed, duration_s, rate_hz, sync, camera_lead_s)
    base = profile if profile is not None else builtin_profile(seed, duration_s)
    end_s = getattr(base, "duration_s", None)
    fw_profile = _StreamAligned(base, end_s)
    rig_seed = int(seed if rig_seed is None else rig_seed)
    fsr_pair = make_sensor_pair(rig_seed)

    # 1) the recording (fast; the firmware's truth fixes the clocks)
    truth = _record(plan, fw_profile, paths["rec"], fsr_pair, progress, faults)
    clock = _recorded_clock(plan, truth, paths["rec"])

    # 2) the video
    n_frames = n_frames_for(plan.video_duration_s)
    t_v = frame_times_s(n_frames)

    def force_of_video_time(tv: np.ndarray) -> np.ndarray:
        return np.asarray(base(_clamp(np.asarray(tv) - plan.camera_lead_s, end_s)))

    scene = Scene(scene_params, camera_params, seed=seed, size=resolution)
    tl = build_timeline(scene_params, camera_params, seed=seed, t_video_s=t_v,
                        force_of_video_time=force_of_video_time, led_on_s=clock.led_on_v,
                        led_off_s=clock.led_off_v, led_dark_s=clock.dark_v)
    render_fps = _render_video(scene, tl, paths["video"], progress)

    # 3) the truth
    _write_truth(paths["truth"], plan=plan, tl=tl, truth=truth, stream0=clock.stream0,
                 scale=clock.scale, offset=clock.offset,
                 led=(clock.led_on_v, clock.led_off_v, clock.led_on_mcu_us,
                      clock.led_off_mcu_us),
                 scene=scene, fsr_pair=fsr_pair, profile=base,
                 dark=(clock.dark_mcu_us, clock.dark_v))
    with h5py.File(paths["truth"], "a") as f:
        f.attrs["rig_seed"] = rig_seed  # seed of the FSR parts (make_sensor_pair)
    preview_path = None
    if preview:
        preview_path = write_contact_sheet(scene, tl, out / "contact-sheet.png",
                                           t_lo=clock.led_on_v, t_hi=clock.led_off_v)
    return SessionResult(
        out_dir=out, video_path=paths["video"], recording_path=paths["rec"],
        truth_path=paths["truth"], n_frames=n_frames, n_samples=int(clock.stream0.sum()),
        video_from_mcu_offset_s=clock.offset, video_from_mcu_scale=clock.scale,
        led_on_video_s=clock.led_on_v, led_off_video_s=clock.led_off_v,
        render_fps=render_fps, preview_path=preview_path)


def _session_paths(out: Path) -> dict[str, Path]:
    """Create ``out``; the paths of its video, recording and truth, which must not exist."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {k: out / n for k, n in (("video", "video.mov"), ("rec", "recording.h5"),
                                     ("truth", "truth.h5"))}
    existing = [str(p) for p in paths.values() if p.exists()]
    if existing:
        raise UsageError(f"{', '.join(existing)} exist already: use an empty output directory")
    return paths


def _checked_plan(seed: int, duration_s: float, rate_hz: int, sync: str,
                  camera_lead_s: float | None) -> SessionPlan:
    """The seed's :class:`SessionPlan`, with ``camera_lead_s`` when given (checked)."""
    if sync not in ("coded", "pulse"):
        raise UsageError(f"--sync must be 'coded' or 'pulse', got {sync!r}")
    plan = plan_session(seed, duration_s, rate_hz, sync)
    if camera_lead_s is not None:
        if not camera_lead_s > 0:
            raise UsageError(f"camera_lead_s must be > 0, got {camera_lead_s}")
        plan = replace(plan, camera_lead_s=float(camera_lead_s))
    return plan


@dataclass(frozen=True)
class _RecordedClock:
    """How the recorded samples sit on the video's clock (see :func:`_recorded_clock`)."""

    stream0: np.ndarray  # the truth log's samples that the recording kept (bool mask)
    scale: float  # video seconds per MCU second
    offset: float  # video time of MCU time 0, s
    led_on_mcu_us: float
    led_off_mcu_us: float
    led_on_v: float  # the LED's on and off edges in video time, s
    led_off_v: float
    dark_mcu_us: np.ndarray  # (K, 2) the LED's dark marks, MCU us and video s
    dark_v: np.ndarray


def _recorded_clock(plan: SessionPlan, truth, rec_path: Path) -> _RecordedClock:
    """Match the recording's samples to the firmware's truth log and place the LED window
    and its dark marks on the video's clock."""
    # the samples the recorder kept (the firmware may have sent a few more before `stop`)
    with h5py.File(rec_path, "r") as rf:
        rec_t_mcu = rf["fsr/t_mcu_us"][:]
    stream0 = (truth.stream == truth.stream[0]) & np.isin(truth.t_mcu_us, rec_t_mcu)
    if int(stream0.sum()) != rec_t_mcu.size:
        from rig.errors import RigError
        raise RigError(f"recording.h5 has {rec_t_mcu.size} samples but only "
                       f"{int(stream0.sum())} match the firmware's truth log")
    t_true = truth.t_true_s[stream0]
    t_mcu = truth.t_mcu_us[stream0]
    scale = 1.0 / (1.0 + plan.mcu_clock_ppm * 1e-6)
    t_true_on = float(t_true[0])
    offset = plan.camera_lead_s - t_true_on - plan.t_mcu0_us * 1e-6 * scale
    led_on_mcu_us = float(t_mcu[0])
    led_off_mcu_us = led_on_mcu_us + plan.led_ms * 1000.0
    dark_mcu_us = _dark_intervals_mcu_us(t_mcu, truth.led[stream0], led_off_mcu_us)
    return _RecordedClock(
        stream0=stream0, scale=scale, offset=offset, led_on_mcu_us=led_on_mcu_us,
        led_off_mcu_us=led_off_mcu_us, led_on_v=offset + scale * led_on_mcu_us * 1e-6,
        led_off_v=offset + scale * led_off_mcu_us * 1e-6, dark_mcu_us=dark_mcu_us,
        dark_v=offset + scale * dark_mcu_us * 1e-6)


def _dark_intervals_mcu_us(t_mcu_us: np.ndarray, led: np.ndarray,
                           led_off_mcu_us: float) -> np.ndarray:
    """(K, 2) float MCU times ``[start, end)`` of the LED's dark marks inside its window.

    The LED switches at a sample tick, so a mark starts at the first sample without the LED
    flag and ends at the next sample with it."""
    led = np.asarray(led, dtype=bool)
    t = np.asarray(t_mcu_us, dtype=np.float64)
    change = np.flatnonzero(led[1:] != led[:-1]) + 1
    offs = [i for i in change if not led[i] and t[i] < led_off_mcu_us]
    out = []
    for i in offs:
        later = change[change > i]
        if later.size and led[later[0]]:
            out.append((t[i], t[later[0]]))
    return np.array(out, dtype=np.float64).reshape(-1, 2)


def cut_video(src: str | Path, dst: str | Path, first_frame: int, n_frames: int,
              camera: CameraParams | None = None) -> int:
    """Copy frames ``first_frame .. first_frame + n_frames - 1`` of a session's video into a
    new video (decoded and encoded again with the scene's encoder settings, like a camera
    file trimmed in an editor). Frame ``i`` of the cut is frame ``first_frame + i`` of the
    source: its time is ``FRAME_PERIOD_S * first_frame`` earlier. Returns the frames written."""
    cap = cv2.VideoCapture(str(src))
    if not cap.isOpened():
        raise UsageError(f"cannot read {src}")
    try:
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        written = 0
        with VideoWriter(dst, (w, h), camera or CameraParams()) as vw:
            i = 0
            while written < n_frames:
                ok, frame = cap.read()
                if not ok:
                    break
                if i >= first_frame:
                    vw.write(frame)
                    written += 1
                i += 1
    finally:
        cap.release()
    return written


def _render_video(scene: Scene, tl: SceneTimeline, path: Path,
                  progress: ProgressFn | None) -> float:
    import time

    n = tl.n_frames
    t0 = time.perf_counter()
    with VideoWriter(path, scene.size, scene.camera) as vw:
        for i in range(n):
            vw.write(scene.render(tl, i))
            if progress is not None and (i % 30 == 0 or i == n - 1):
                progress("rendering", i + 1, n)
    rate = n / max(time.perf_counter() - t0, 1e-9)
    fps, count, w, h = probe_video(path)
    if abs(fps - 60000 / 1001) > 1e-6 or count != n or (w, h) != scene.size:
        from rig.errors import RigError
        raise RigError(f"{path}: OpenCV reads {count} frames at {fps:.6f} fps, {w}x{h}; "
                       f"expected {n} at 59.940060 fps, {scene.size[0]}x{scene.size[1]}")
    return rate


def _write_truth(path: Path, *, plan: SessionPlan, tl: SceneTimeline, truth, stream0,
                 scale: float, offset: float, led, scene: Scene, fsr_pair, profile,
                 dark) -> None:
    led_on_v, led_off_v, led_on_mcu, led_off_mcu = led
    with h5py.File(path, "w-") as f:
        f.attrs["schema"] = TRUTH_SCHEMA
        f.attrs["schema_version"] = TRUTH_VERSION
        f.attrs["seed"] = plan.seed
        f.attrs["duration_s"] = plan.duration_s
        f.attrs["rate_hz"] = plan.rate_hz
        f.attrs["led_ms"] = plan.led_ms
        f.attrs["mcu_clock_ppm"] = plan.mcu_clock_ppm
        f.attrs["t_mcu0_us"] = plan.t_mcu0_us
        f.attrs["camera_lead_s"] = plan.camera_lead_s
        f.attrs["video_from_mcu_offset_s"] = offset
        f.attrs["video_from_mcu_scale"] = scale
        f.attrs["led_on_video_s"] = led_on_v
        f.attrs["led_off_video_s"] = led_off_v
        f.attrs["led_on_mcu_us"] = led_on_mcu
        f.attrs["led_off_mcu_us"] = led_off_mcu
        f.attrs["sync_mode"] = plan.sync
        f.attrs["session_id"] = plan.session_id
        f.create_dataset("led_dark_mcu_us", data=dark[0])
        f.create_dataset("led_dark_video_s", data=dark[1])
        f.attrs["fps_num"] = 60000
        f.attrs["fps_den"] = 1001
        f.attrs["resolution"] = np.array(scene.size, dtype=np.int64)
        f.attrs["marker_px"] = np.array(scene.marker_px)
        f.attrs["led_px"] = np.array(scene.led_px)
        f.attrs["fsr_params"] = json.dumps({
            "left": {**asdict(fsr_pair[0].params), "gain": float(fsr_pair[0].gain)},
            "right": {**asdict(fsr_pair[1].params), "gain": float(fsr_pair[1].gain)},
        }, sort_keys=True, default=float)
        f.attrs["scene_params"] = scene.params.to_json()
        f.attrs["camera_params"] = json.dumps(asdict(scene.camera), sort_keys=True)
        f.attrs["profile"] = type(profile).__name__
        f.attrs["force_columns"] = "left (index finger), right (thumb)"
        fr = f.create_group("frames")
        fr.attrs["exposure_s"] = scene.camera.exposure_s
        fr.attrs["frame_period_s"] = FRAME_PERIOD_S
        fr.create_dataset("t_video_s", data=tl.t_video_s)
        fr.create_dataset("exposure_s", data=np.float64(scene.camera.exposure_s))
        fr.create_dataset("force_N", data=tl.force_N)
        fr.create_dataset("led", data=tl.led)
        fr.create_dataset("blanch", data=tl.blanch)
        fr.create_dataset("compression_px", data=tl.compression_px)
        fr.create_dataset("hand_motion", data=tl.hand)
        fr.create_dataset("camera_shake_px", data=tl.camera)
        fr.create_dataset("light_gain_bgr", data=tl.gain_bgr)
        mc = f.create_group("mcu")
        mc.create_dataset("t_mcu_us", data=truth.t_mcu_us[stream0].astype(np.int64))
        mc.create_dataset("t_true_s", data=truth.t_true_s[stream0])
        mc.create_dataset("t_video_s",
                          data=offset + scale * truth.t_mcu_us[stream0] * 1e-6)
        mc.create_dataset("force_N", data=truth.force_N[stream0])
        mc.create_dataset("counts", data=truth.counts[stream0].astype(np.int64))
        mc.create_dataset("seq", data=truth.seq[stream0].astype(np.int64))
        mc.create_dataset("led", data=truth.led[stream0])


def pick_preview_frames(tl: SceneTimeline, t_lo: float, t_hi: float) -> dict[str, int]:
    """Frame indices at rest, mid-clench (rising, ~half of the peak) and peak force."""
    fm = tl.force_N.mean(axis=1)
    ok = (tl.t_video_s >= t_lo) & (tl.t_video_s <= t_hi)
    idx = np.flatnonzero(ok) if ok.any() else np.arange(tl.n_frames)
    peak = int(idx[np.argmax(fm[idx])])
    rest = int(idx[np.argmin(fm[idx] + 1e-3 * np.abs(idx - peak) / max(tl.n_frames, 1))])
    target = 0.5 * fm[peak]
    rising = idx[:-1][np.diff(fm[idx]) > 0] if idx.size > 1 else idx
    cand = rising if rising.size else idx
    mid = int(cand[np.argmin(np.abs(fm[cand] - target))])
    return {"rest": rest, "mid-clench": mid, "peak": peak}


def write_contact_sheet(scene: Scene, tl: SceneTimeline, path: str | Path, *,
                        t_lo: float = 0.0, t_hi: float = math.inf, width: int = 1440) -> Path:
    """A PNG with the rest / mid-clench / peak frames and zoomed fingertip crops below."""
    picks = pick_preview_frames(tl, t_lo, t_hi)
    w, h = scene.size
    tile_w = width // 3
    tile_h = int(round(tile_w * h / w))
    tiles, zooms = [], []
    mx, my = scene.marker_px
    half = 30 * scene.ppmm
    for name, i in picks.items():
        frame = scene.render(tl, i)
        tile = cv2.resize(frame, (tile_w, tile_h), interpolation=cv2.INTER_AREA)
        label = f"{name}: {tl.force_N[i].mean():.1f} N, frame {i}"
        (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.55, 1)
        cv2.rectangle(tile, (0, 0), (tw + 14, th + 14), (30, 30, 30), -1)
        cv2.putText(tile, label, (7, th + 7), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255),
                    1, cv2.LINE_AA)
        tiles.append(tile)
        x0, x1 = int(max(0, mx - 0.8 * half)), int(min(w, mx + 1.2 * half))
        y0, y1 = int(max(0, my - 0.9 * half)), int(min(h, my + 0.9 * half))
        crop = frame[y0:y1, x0:x1]
        zh = int(round(tile_w * crop.shape[0] / crop.shape[1]))
        zooms.append(cv2.resize(crop, (tile_w, zh), interpolation=cv2.INTER_CUBIC))
    sheet = np.vstack([np.hstack(tiles), np.hstack(zooms)])
    path = Path(path)
    cv2.imwrite(str(path), sheet, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return path
