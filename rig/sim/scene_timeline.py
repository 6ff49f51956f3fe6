"""The virtual camera's numbers: the scene's geometry, :class:`SceneParams` (the difficulty
settings), the force responses (blanching, compression, lag) and :func:`build_timeline`, the
per-frame state that :class:`rig.sim.scene.Scene` renders.

Units as in :mod:`rig.sim.scene`: millimetres relative to the marker centre, pixels at 1080p.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
from scipy.signal import lfilter

from dataset.errors import UsageError
from rig.sim.camera import CameraParams, exposure_overlap, flicker_gain

#: Image scale at 1920x1080: pixels per millimetre at the tool's distance.
PX_PER_MM_1080 = 7.0
#: Marker centre in the 1080p frame (pixels); the tool lies along the horizontal through it.
MARKER_1080 = (700.0, 560.0)
#: Half the distance between the two sensor faces (grip_width / 2 in cad/tweezers.scad), mm.
HALF_GRIP_MM = 10.0
#: FSR thickness on each face, mm (datasheet 0.45 mm).
FSR_MM = 0.45
#: Tool geometry along x relative to the marker (pad_x = 55 of a 75 mm body), mm.
TOOL_REAR_MM = -55.0
TOOL_TIP_MM = 20.0
LED_X_MM = 13.0  # led_x - pad_x
MARKER_R_MM = 5.0
LED_R_MM = 2.5


@dataclass(frozen=True, kw_only=True)
class SceneParams:
    """Every difficulty setting of the synthetic scene, with its default.

    These defaults are the measuring stick for the estimators: they aim at what a real session
    looks like, not at what is easy. Strengths in px are pixels at 1920x1080 (scaled with the
    resolution); 0 disables an effect. See docs/scene.md for what each one does.
    """

    # --- fingertip blanching (skin colour under pressure) ---
    # Overall scale of the blanching colour change (1 = default strength, 0 = none).
    blanch_strength: float = 1.0
    # Relative saturation drop of the pressed skin at full blanching.
    blanch_saturation_drop: float = 0.30
    # Relative value (brightness) increase at full blanching.
    blanch_value_gain: float = 0.07
    # Hue shift of blanched skin towards yellow (degrees of hue) at full blanching.
    blanch_hue_shift_deg: float = 3.0
    # Force at which the core contact zone reaches 63 % of its blanching (1 - exp(-F/F0)), N.
    blanch_core_force_N: float = 2.5
    # Same for the wider halo around the contact (the blanched area grows with force), N.
    blanch_halo_force_N: float = 8.0
    # Time constant of the first-order lag between force and colour (perfusion), s.
    blanch_tau_s: float = 0.30
    # --- soft-tissue compression (fingertips move towards the middle line) ---
    # Displacement of the fingertip's dorsal side towards the middle line at saturation, px.
    compression_px: float = 4.0
    # Force constant of the saturating compression d = d_max * (1 - exp(-F/F0)), N.
    compression_force_N: float = 5.0
    # Viscoelastic lag of the tissue, s.
    compression_tau_s: float = 0.04
    # Fraction of the fingertip displacement followed by the middle phalanx (PIP..DIP);
    # the proximal phalanx fades to 0 at the knuckle.
    segment_follow: float = 0.6
    # --- motion that carries no force ---
    # RMS slow drift of the whole hand, px.
    hand_drift_px: float = 5.0
    # RMS slow rotation of the whole hand about the grip, degrees.
    hand_rotation_deg: float = 1.5
    # Upper frequency of the slow drift and rotation, Hz (components from 1/100 of it).
    drift_max_hz: float = 0.3
    # RMS physiological tremor of the hand (8-12 Hz band), px.
    tremor_px: float = 0.35
    # RMS camera-stand vibration of the whole image, px.
    vibration_px: float = 0.2
    # Centre frequency of the stand's vibration, Hz (aliased at 59.94 fps if above 30 Hz).
    vibration_hz: float = 14.0
    # --- lighting ---
    # RMS slow drift of the overall light level (relative).
    light_drift: float = 0.03
    # RMS slow change of colour temperature (relative red/blue gain change).
    color_temp_drift: float = 0.015
    # Mains frequency of the room lights, Hz (50: Europe/Russia, where the paper was made).
    mains_hz: float = 50.0
    # Depth of the lights' flicker at twice the mains frequency (0 = DC lighting).
    flicker_depth: float = 0.06
    # --- variety per seed ---
    # Vary skin tone, hand size and pose, desk, tool colour and light direction by seed.
    vary_by_seed: bool = True
    # Put an object whose hue is close to skin on the desk near the hand.
    skin_like_object: bool = True

    def __post_init__(self) -> None:
        bad = [f.name for f in fields(self)
               if not isinstance(getattr(self, f.name), bool)
               and isinstance(getattr(self, f.name), int | float)
               and not getattr(self, f.name) >= 0]
        if bad:
            raise UsageError(f"scene parameters must be >= 0: {', '.join(bad)}")
        for name in ("blanch_core_force_N", "blanch_halo_force_N", "compression_force_N"):
            if getattr(self, name) <= 0:
                raise UsageError(f"{name} must be > 0 N, got {getattr(self, name)}")
        if self.blanch_saturation_drop >= 1:
            raise UsageError("blanch_saturation_drop must be < 1, got "
                             f"{self.blanch_saturation_drop}")
        if self.flicker_depth >= 1:
            raise UsageError(f"flicker_depth must be < 1, got {self.flicker_depth}")

    def to_json(self) -> str:
        """The parameters as a JSON object (stored in truth.h5)."""
        return json.dumps(asdict(self), sort_keys=True)

    def with_overrides(self, items: list[str]) -> SceneParams:
        """A copy with ``["name=value", ...]`` applied (the CLI's ``--scene``); UsageError
        names an unknown setting or a bad value."""
        known = {f.name: f for f in fields(self)}
        changes: dict[str, object] = {}
        for item in items:
            name, sep, text = item.partition("=")
            name = name.strip().replace("-", "_")
            if not sep or name not in known:
                raise UsageError(f"--scene wants NAME=VALUE with NAME one of "
                                 f"{', '.join(sorted(known))}; got {item!r}")
            cur = getattr(self, name)
            try:
                if isinstance(cur, bool):
                    low = text.strip().lower()
                    if low not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                        raise ValueError(text)
                    changes[name] = low in ("true", "1", "yes", "on")
                else:
                    changes[name] = float(text)
            except ValueError:
                raise UsageError(f"--scene {name} needs a {type(cur).__name__}, got {text!r}"
                                 ) from None
        return replace(self, **changes)


def blanch_response(force_N: np.ndarray, force0_N: float) -> np.ndarray:
    """Static blanching response in [0, 1): ``1 - exp(-F / F0)`` (negative force -> 0)."""
    return 1.0 - np.exp(-np.maximum(np.asarray(force_N, dtype=np.float64), 0.0) / force0_N)


def compression_response_px(force_N: np.ndarray, params: SceneParams) -> np.ndarray:
    """Static tissue compression (px at 1080p): ``d_max * (1 - exp(-F / F0))``."""
    return params.compression_px * blanch_response(force_N, params.compression_force_N)


def first_order_lag(x: np.ndarray, dt_s: float, tau_s: float) -> np.ndarray:
    """First-order low-pass along axis 0 (exact discretisation), starting at steady state."""
    x = np.asarray(x, dtype=np.float64)
    if tau_s <= 0:
        return x.copy()
    a = 1.0 - math.exp(-dt_s / tau_s)
    zi = (1.0 - a) * x[:1]
    y, _ = lfilter([a], [1.0, -(1.0 - a)], x, axis=0, zi=zi)
    return y


# --------------------------------------------------------------------------------------------
# per-frame state
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SceneTimeline:
    """Everything that changes from frame to frame, for all F frames (vectorised).

    Arrays: ``t_video_s`` (F,) exposure starts; ``force_N`` (F,2) true force averaged over
    each exposure; ``blanch`` (F,2,2) [finger (index, thumb), zone (core, halo)] in [0,1];
    ``compression_px`` (F,2) per finger at 1080p; ``hand`` (F,3) = dx_px, dy_px, rot_deg;
    ``camera`` (F,2) vibration dx, dy px; ``gain_bgr`` (F,3) light gains; ``led`` (F,) LED
    brightness = fraction of the exposure with the LED on.
    """

    t_video_s: np.ndarray
    force_N: np.ndarray
    blanch: np.ndarray
    compression_px: np.ndarray
    hand: np.ndarray
    camera: np.ndarray
    gain_bgr: np.ndarray
    led: np.ndarray

    @property
    def n_frames(self) -> int:
        return int(self.t_video_s.size)


def _band_noise(rng: np.random.Generator, t_s: np.ndarray, rms: float, f_lo: float,
                f_hi: float, n: int = 24, tilt: float = 1.0) -> np.ndarray:
    """Smooth random signal: a sum of ``n`` sinusoids with log-uniform frequencies in
    [f_lo, f_hi], amplitudes ~ f^-tilt, random phases; scaled to ``rms``. Shape of t_s."""
    if rms == 0:
        return np.zeros_like(t_s)
    f = np.exp(rng.uniform(math.log(f_lo), math.log(f_hi), size=n))
    ph = rng.uniform(0, 2 * math.pi, size=n)
    amp = f ** (-tilt) * rng.uniform(0.5, 1.0, size=n)
    amp *= rms * math.sqrt(2.0) / math.sqrt(np.sum(amp ** 2))
    out = np.zeros_like(t_s, dtype=np.float64)
    for fi, pi, ai in zip(f, ph, amp, strict=True):
        out += ai * np.sin(2 * math.pi * fi * t_s + pi)
    return out


def build_timeline(params: SceneParams, camera: CameraParams, *, seed: int,
                   t_video_s: np.ndarray, force_of_video_time, led_on_s: float | None,
                   led_off_s: float | None, fine_dt_s: float = 1e-3,
                   led_dark_s: np.ndarray | None = None) -> SceneTimeline:
    """Per-frame scene state.

    ``force_of_video_time(t)`` maps (N,) camera-clock times to (N,2) true force (left=index,
    right=thumb). The LED is on in ``[led_on_s, led_off_s)`` on the camera clock (None: never
    on / never off), except during the (K, 2) ``[start, end)`` intervals of ``led_dark_s``
    (the coded sync's marks). Deterministic in ``seed``.
    """
    t = np.asarray(t_video_s, dtype=np.float64)
    n = t.size
    rng = np.random.default_rng([int(seed), 0x5CE7E])
    exp_s = camera.exposure_s
    # force averaged over each exposure window (8 sub-samples)
    sub = (np.arange(8) + 0.5) / 8 * exp_s
    tt = (t[:, None] + sub[None, :]).ravel()
    f_exp = np.asarray(force_of_video_time(tt), dtype=np.float64).reshape(n, 8, 2).mean(axis=1)
    # lagged responses on a fine grid, sampled at mid-exposure
    t_end = (t[-1] if n else 0.0) + exp_s + fine_dt_s
    tf = np.arange(0.0, t_end + fine_dt_s, fine_dt_s)
    ff = np.asarray(force_of_video_time(tf), dtype=np.float64).reshape(-1, 2)
    tmid = t + exp_s / 2
    blanch = np.zeros((n, 2, 2))
    s = params.blanch_strength
    for z, f0 in enumerate((params.blanch_core_force_N, params.blanch_halo_force_N)):
        b = first_order_lag(blanch_response(ff, f0), fine_dt_s, params.blanch_tau_s)
        for k in range(2):
            blanch[:, k, z] = s * np.interp(tmid, tf, b[:, k])
    comp_f = first_order_lag(compression_response_px(ff, params), fine_dt_s,
                             params.compression_tau_s)
    comp = np.stack([np.interp(tmid, tf, comp_f[:, k]) for k in range(2)], axis=1)
    # hand motion: slow drift + tremor (px at 1080p, degrees)
    fmax = max(params.drift_max_hz, 1e-3)
    hand = np.stack([
        _band_noise(rng, t, params.hand_drift_px, fmax / 100, fmax)
        + _band_noise(rng, t, params.tremor_px, 8.0, 12.0, tilt=0.0),
        _band_noise(rng, t, params.hand_drift_px, fmax / 100, fmax)
        + _band_noise(rng, t, params.tremor_px, 8.0, 12.0, tilt=0.0),
        _band_noise(rng, t, params.hand_rotation_deg, fmax / 100, fmax)
        + _band_noise(rng, t, params.tremor_px * 0.03, 8.0, 12.0, tilt=0.0),
    ], axis=1)
    vib_lo, vib_hi = params.vibration_hz * 0.8, params.vibration_hz * 1.25
    cam = np.stack([_band_noise(rng, t, params.vibration_px, vib_lo, vib_hi, tilt=0.0),
                    _band_noise(rng, t, params.vibration_px, vib_lo, vib_hi, tilt=0.0)], axis=1)
    # lighting: slow level drift, colour temperature drift, mains flicker over the exposure
    level = 1.0 + _band_noise(rng, t, params.light_drift, 0.003, 0.05)
    ct = _band_noise(rng, t, params.color_temp_drift, 0.002, 0.03)
    flick = flicker_gain(t, exp_s, params.mains_hz, params.flicker_depth,
                         phase=float(rng.uniform(0, 2 * math.pi)))
    g = level * flick
    gain = np.stack([g * (1 - ct), g, g * (1 + ct)], axis=1)
    led = np.zeros(n) if led_on_s is None else exposure_overlap(t, exp_s, led_on_s, led_off_s)
    if led_on_s is not None and led_dark_s is not None:
        for d0, d1 in np.asarray(led_dark_s, dtype=np.float64).reshape(-1, 2):
            near = (t + exp_s > d0) & (t < d1)
            led[near] -= exposure_overlap(t[near], exp_s, d0, d1)
        led = np.clip(led, 0.0, 1.0)
    return SceneTimeline(t_video_s=t, force_N=f_exp, blanch=blanch, compression_px=comp,
                         hand=hand, camera=cam, gain_bgr=gain, led=led)
