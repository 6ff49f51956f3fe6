"""A small, second synthetic session generator: the dataset builder's tests and accuracy
benchmark check ``rig dataset build`` against its known truth.

Independent of rig.sim.session on purpose (it renders its own tiny videos with a known LED
switch time and known true force), so the dataset builder can be checked against a second
implementation. It reuses rig.sim.camera's exposure maths and H.264 writer.

Clocks: the camera clock is the true clock (t = 0 at the first frame's exposure start). The
MCU clock runs at ``1 + ppm * 1e-6`` times true speed: ``t_mcu_us = m0 + t_true * 1e6 * (1 +
ppm 1e-6)``. The LED lights at the first sample tick and goes off at the first tick
``led_ms`` later, as the firmware does.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dataset.calibration import Calibration, Circuit, SensorCurve, conductance_to_counts

GAIN_S = 4e-5  # siemens at 1 N
EXPONENT = 1.1
BREAK_COUNTS = 20.0


@dataclass
class SynthSession:
    dir: Path
    video: Path
    recording: Path
    calibration: Path
    exposure_s: float
    led_on_video_s: float
    led_off_video_s: float | None
    scale: float  # video s per MCU s
    offset_s: float
    t_frames_s: np.ndarray  # (F,)
    force_frames_N: np.ndarray  # (F, 2) true force averaged over each exposure
    led_roi: tuple[int, int, int, int]
    sample_t_mcu_us: np.ndarray  # (N,) every sample tick (including dropped ones)
    sample_force_N: np.ndarray  # (N, 2) true force at each tick


def force_profile(t_s: np.ndarray, seed: int) -> np.ndarray:
    """(N, 2) true force (N): clench cycles (0.3..2.5 Hz) with rests, 0..~15 N."""
    rng = np.random.default_rng(seed)
    t = np.asarray(t_s, dtype=np.float64)
    out = np.zeros((t.size, 2))
    for s in range(2):
        f = np.zeros_like(t)
        for _ in range(4):
            fr = rng.uniform(0.2, 2.5)
            f += rng.uniform(0.5, 2.0) * np.sin(2 * np.pi * fr * t + rng.uniform(0, 6.3))
        env = 0.5 + 0.5 * np.sin(2 * np.pi * 0.09 * t + rng.uniform(0, 6.3))
        out[:, s] = np.clip(6.0 + f * 1.2, 0.0, None) * (0.3 + 0.9 * env) * (1 + 0.08 * s)
    return out


def curve_for(sensor: str, sensor_id: str = "") -> SensorCurve:
    circuit = Circuit()
    params = {"gain_S": GAIN_S, "exponent": EXPONENT, "saturation_S": None}
    lo = float(conductance_to_counts(GAIN_S * 0.3**EXPONENT))
    hi = float(conductance_to_counts(GAIN_S * 30.0**EXPONENT))
    return SensorCurve(
        sensor=sensor, model="power_law", params=params, circuit=circuit,
        break_counts=BREAK_COUNTS, saturation_counts=1023.0, range_counts=(lo, hi),
        range_N=(0.3, 30.0), sensor_id=sensor_id,
    )


def write_calibration(path: Path, sensors: tuple[str, ...] = ("left", "right"),
                      ids: dict[str, str] | None = None) -> Path:
    ids = ids or {}
    cal = Calibration(sensors={s: curve_for(s, ids.get(s, "")) for s in sensors})
    cal.save(path)
    return path


def force_to_counts(force_N: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    c = conductance_to_counts(GAIN_S * np.power(np.maximum(force_N, 0), EXPONENT))
    c = c + rng.normal(0, noise, c.shape) if noise > 0 else c
    return np.clip(np.round(c), 0, 1023).astype(np.int64)


class H264Writer:
    """BGR frames -> H.264 .mov at exactly 60000/1001 fps via ffmpeg (B-frames, like a DSLR)."""

    def __init__(self, path: Path, size: tuple[int, int], crf: int = 18) -> None:
        import subprocess

        w, h = size
        cmd = [
            "ffmpeg", "-hide_banner", "-loglevel", "error", "-nostdin", "-f", "rawvideo",
            "-pix_fmt", "bgr24", "-s", f"{w}x{h}", "-r", "60000/1001", "-i", "pipe:0",
            "-c:v", "libx264", "-preset", "veryfast", "-crf", str(crf), "-g", "30", "-bf", "2",
            "-pix_fmt", "yuv420p", "-r", "60000/1001", "-video_track_timescale", "60000",
            "-f", "mov", str(path),
        ]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE)

    def write(self, frame: np.ndarray) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(np.ascontiguousarray(frame).tobytes())

    def __enter__(self) -> H264Writer:
        return self

    def __exit__(self, *exc: object) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        err = self.proc.stderr.read() if self.proc.stderr else b""
        if self.proc.stderr:
            self.proc.stderr.close()
        if self.proc.wait() != 0:
            raise RuntimeError(f"ffmpeg failed: {err.decode(errors='replace')}")


def make_session(
    out_dir: Path,
    *,
    seed: int = 0,
    ppm: float = 250.0,
    camera_early_s: float = 1.3,
    led_ms: int = 4000,
    tail_s: float = 0.6,
    record_tail_s: float = 0.3,
    exposure_s: float = 1001 / 60000,
    size: tuple[int, int] = (160, 120),
    with_led: bool = True,
    adc_noise: float = 0.3,
    drop: tuple[int, int] | None = None,
    video_led_ms: int | None = None,
    rate_hz: int = 100,
    distractor: bool = True,
) -> SynthSession:
    """Render a session into ``out_dir``: video.mov, recording.h5, cal.json (+ truth)."""
    from dataset.recording import RecordingWriter
    from rig.sim.camera import exposure_overlap, frame_times_s

    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    k = 1 + ppm * 1e-6
    t_on_true = camera_early_s + rng.uniform(0, 0.05)  # LED on, true (= video) time
    m0 = int(rng.integers(1_000_000, 50_000_000))  # MCU time at true 0 (its boot was earlier)
    s0 = int(round(m0 + t_on_true * 1e6 * k))  # first sample tick = LED on
    period_us = 1_000_000 // rate_hz
    n_samples = int((led_ms / 1000 + record_tail_s) * rate_hz)
    t_mcu = s0 + np.arange(n_samples, dtype=np.int64) * period_us
    off_mcu = s0 + led_ms * 1000
    led = t_mcu < off_mcu
    t_true = (t_mcu - m0) * 1e-6 / k
    scale = 1 / k
    offset = -m0 * 1e-6 / k
    # The video's LED: true switch times (optionally another session's spacing).
    v_led_ms = led_ms if video_led_ms is None else video_led_ms
    on_v = t_on_true
    off_v = (s0 + v_led_ms * 1000 - m0) * 1e-6 / k
    duration = on_v + v_led_ms / 1000 + tail_s
    nf = int(duration * 60000 / 1001)
    tf = frame_times_s(nf)
    # Force.
    force_true = force_profile(t_true, seed)
    counts = force_to_counts(force_true, rng, adc_noise)
    sub = np.linspace(0, exposure_s, 17)
    ff = np.stack([force_profile(tf + s, seed) for s in sub]).mean(axis=0)
    # Recording (through the real writer).
    rec_path = out_dir / "recording.h5"
    keep = np.ones(n_samples, bool)
    if drop is not None:
        keep[drop[0] : drop[1]] = False
    with RecordingWriter(rec_path, attrs={"rate_hz": rate_hz, "led_ms": led_ms}) as w:
        idx = np.flatnonzero(keep)
        w.append(
            idx % 65536, t_mcu[idx] % (1 << 32), counts[idx], led[idx].astype(np.int64),
            (t_true[idx] * 1e9).astype(np.int64) + 10**12,
        )
    # Video.
    W, H = size
    lx, ly, r = int(W * 0.8), int(H * 0.2), max(2, W // 60)
    yy, xx = np.mgrid[0:H, 0:W]
    blob = np.clip(1.5 - np.hypot(xx - lx, yy - ly) / r, 0, 1)  # soft disc
    lit = exposure_overlap(tf, exposure_s, on_v, off_v) if with_led else np.zeros(nf)
    base = np.full((H, W, 3), (40, 45, 50), np.float32)
    vid = out_dir / "video.mov"
    bank = rng.normal(0, 1.5, (16, H, W, 3)).astype(np.float32)  # sensor noise, re-used
    with H264Writer(vid, (W, H)) as vw:
        for i in range(nf):
            img = base * (1 + 0.05 * np.sin(2 * np.pi * 0.1 * tf[i]))
            if distractor:  # a skin-coloured "hand" that moves and swells with force
                cx = int(W * 0.35 + W * 0.1 * np.sin(2 * np.pi * 0.7 * tf[i]))
                half = int(W * 0.08 + ff[i].mean() * W * 0.004)
                img[H // 2 - half : H // 2 + half, cx - half : cx + half] = (90, 120, 190)
            img[..., 1] += 190 * lit[i] * blob
            img[..., 0] += 40 * lit[i] * blob
            img += bank[int(rng.integers(0, len(bank)))]
            vw.write(np.clip(img, 0, 255).astype(np.uint8))
    cal = write_calibration(out_dir / "cal.json")
    roi = (lx - 2 * r, ly - 2 * r, 4 * r, 4 * r)
    (out_dir / "truth.json").write_text(json.dumps({"on": on_v, "off": off_v, "scale": scale}))
    return SynthSession(
        dir=out_dir, video=vid, recording=rec_path, calibration=cal, exposure_s=exposure_s,
        led_on_video_s=on_v, led_off_video_s=off_v if off_v < tf[-1] else None,
        scale=scale, offset_s=offset, t_frames_s=tf, force_frames_N=ff, led_roi=roi,
        sample_t_mcu_us=t_mcu, sample_force_N=force_true,
    )


def score(s: SynthSession, result) -> dict[str, float]:
    """Errors of a build against the session's truth.

    ``label_pipeline_pct``: labels computed from the *true* per-sample force through the
    fitted sync and the exposure averaging (calibration error excluded), max abs error over
    valid frames in % of the force range; ``label_full_pct``: the episode's own labels
    (ADC quantisation and noise through the calibration included).
    """
    from dataset.episode import Episode
    from dataset.labels import frame_labels

    ep = Episode.open(result.out)
    sync = result.sync
    f_range = float(np.ptp(s.force_frames_N))
    lab = frame_labels(
        frame_t_video_s=ep.t_video_s, exposure_s=ep.exposure_s,
        sample_t_video_s=sync.mcu_to_video_s(s.sample_t_mcu_us), force=s.sample_force_N,
        sample_flags=np.zeros(s.sample_force_N.shape, np.uint8),
        led_on_video_s=sync.led_on_video_s, led_off_video_s=sync.led_off_video_s,
        fps=ep.fps, max_gap_s=0.015,
    )
    v = ep.valid & lab.valid
    pipe = np.abs(lab.force_N[v] - s.force_frames_N[v]).max() / f_range * 100
    full = np.abs(ep.force_N[v] - s.force_frames_N[v]).max() / f_range * 100
    off_err = (
        float("nan") if sync.led_off_video_s is None or s.led_off_video_s is None
        else (sync.led_off_video_s - s.led_off_video_s) * 1e3
    )
    return {
        "on_err_ms": (sync.led_on_video_s - s.led_on_video_s) * 1e3,
        "off_err_ms": off_err,
        "drift_err_ppm": (sync.scale - s.scale) * 1e6,
        "label_pipeline_pct": float(pipe),
        "label_full_pct": float(full),
        "valid_frames": int(v.sum()),
    }
