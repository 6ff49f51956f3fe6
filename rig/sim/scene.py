"""The virtual camera's view: a hand pinching the rigid tweezers on a cluttered desk.

Pure OpenCV drawing + numpy, no GPU. Everything static is rendered once per session
(desk, clutter, tool, yellow marker, LED body, the hand with its texture, shading and cast
shadow); each frame only (1) recolours the two fingertips (blanching), (2) remaps the finger
region (soft-tissue compression towards the tool's middle line), (3) warps the hand layer
rigidly (drift, rotation, tremor), (4) composites it over the background, (5) applies the
lighting drift/flicker gains, adds the LED glow, shakes the camera and adds sensor noise.

Geometry follows cad/tweezers.scad: the tool is a 75 x 20 mm block seen from its camera side,
mount (rear) on the left, tip on the right; the marker (10 mm) is centred between the two
FSR 402 pads (pad_x = 55 mm), the 5 mm LED sits on the middle line at led_x = 68 mm. The hand
comes from the right; the index finger presses the upper face (the *left* sensor, force column
0) and the thumb the lower face (the *right* sensor, column 1). Image y grows downwards.

Units: geometry in millimetres relative to the marker centre; at 1920x1080 one millimetre is
``PX_PER_MM_1080`` pixels; other resolutions scale with ``min(W/1920, H/1080)``. Motion and
displacement strengths in :class:`SceneParams` are given in pixels *at 1080p* and scaled too.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields, replace

import cv2
import numpy as np
from scipy.signal import lfilter

from dataset.errors import UsageError
from rig.sim import draw
from rig.sim.camera import CameraParams, NoiseBank, exposure_overlap, flicker_gain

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


@dataclass
class _Look:
    """Per-seed appearance choices."""

    skin_bgr: np.ndarray
    light_dir: np.ndarray
    light_bgr: np.ndarray
    desk: str
    tool_bgr: tuple[float, float, float]
    hand_scale: float
    hand_rot_deg: float
    hand_dx_mm: float
    pose_jitter: np.ndarray
    clutter_seed: int
    extras: dict = field(default_factory=dict)


def _choose_look(seed: int, vary: bool) -> _Look:
    rng = np.random.default_rng([int(seed), 0x100C])
    if not vary:
        rng = np.random.default_rng([0, 0x100C])
    # skin tone: from light to dark along a measured-ish locus (BGR 0..1), then hue jitter
    tones = np.array([[0.62, 0.72, 0.92], [0.50, 0.62, 0.84], [0.40, 0.52, 0.75],
                      [0.30, 0.40, 0.62], [0.20, 0.28, 0.45]], np.float32)
    u = float(np.clip(rng.beta(2.0, 3.0) * 4.0, 0, 3.999)) if vary else 1.0
    i = int(u)
    skin = tones[i] * (1 - (u - i)) + tones[min(i + 1, 4)] * (u - i)
    skin = skin * np.array([rng.uniform(0.93, 1.07), rng.uniform(0.96, 1.04), 1.0], np.float32)
    az = rng.uniform(-2.6, -0.6) if vary else -2.0  # light from the upper left-ish
    el = rng.uniform(0.55, 0.9)
    light = np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
    ct = rng.uniform(-0.08, 0.06)  # warm (negative blue) .. cool
    light_bgr = np.array([1 + ct, 1.0, 1 - ct * 0.8], np.float32)
    desk = str(rng.choice(["oak", "grey", "white", "walnut", "birch"]))
    tool = [(0.86, 0.86, 0.84), (0.25, 0.25, 0.26), (0.12, 0.12, 0.13), (0.62, 0.36, 0.16),
            (0.55, 0.58, 0.60)][int(rng.integers(5))]
    return _Look(
        skin_bgr=skin.astype(np.float32), light_dir=light / np.linalg.norm(light),
        light_bgr=light_bgr, desk=desk, tool_bgr=tool,
        hand_scale=float(rng.uniform(0.92, 1.08)) if vary else 1.0,
        hand_rot_deg=float(rng.uniform(-4, 4)) if vary else 0.0,
        hand_dx_mm=float(rng.uniform(-2.5, 2.5)) if vary else 0.0,
        pose_jitter=rng.uniform(-1, 1, size=(24, 2)) if vary else np.zeros((24, 2)),
        clutter_seed=int(rng.integers(2**31)),
    )


# --------------------------------------------------------------------------------------------
# the scene
# --------------------------------------------------------------------------------------------

class Scene:
    """Pre-rendered layers for one session and a fast per-frame renderer.

    ``Scene(params, camera, seed=..., size=(w, h))``; ``render(timeline, i)`` returns frame
    ``i`` as an (h, w, 3) uint8 BGR array (a new array each call).
    """

    def __init__(self, params: SceneParams | None = None, camera: CameraParams | None = None,
                 *, seed: int = 0, size: tuple[int, int] = (640, 360)) -> None:
        self.params = params or SceneParams()
        self.camera = camera or CameraParams()
        w, h = int(size[0]), int(size[1])
        if w < 160 or h < 90 or w % 2 or h % 2:
            raise UsageError(f"resolution must be even and at least 160x90, got {w}x{h}")
        self.size = (w, h)
        self.seed = int(seed)
        self.s = min(w / 1920, h / 1080)
        self.ox = (w - 1920 * self.s) / 2
        self.oy = (h - 1080 * self.s) / 2
        self.ppmm = PX_PER_MM_1080 * self.s
        self.look = _choose_look(seed, self.params.vary_by_seed)
        self.reset_noise()
        self.noise = NoiseBank((h, w, 3), self.camera.noise_sigma,
                               np.random.default_rng([self.seed, 0xBA4C]))
        self._build()

    # ---------------- coordinates
    def px(self, x_mm: float, y_mm: float) -> tuple[float, float]:
        """Frame pixel of a point given in mm relative to the marker centre (rest pose)."""
        return (MARKER_1080[0] * self.s + self.ox + x_mm * self.ppmm,
                MARKER_1080[1] * self.s + self.oy + y_mm * self.ppmm)

    @property
    def marker_px(self) -> tuple[float, float]:
        """Centre of the yellow marker in the frame, px."""
        return self.px(0.0, 0.0)

    @property
    def led_px(self) -> tuple[float, float]:
        """Centre of the LED in the frame, px."""
        return self.px(LED_X_MM, 0.0)

    # ---------------- build
    def _build(self) -> None:
        w, h = self.size
        rng = np.random.default_rng(self.look.clutter_seed)
        bg = self._desk(rng)
        self._clutter(bg, rng)
        self._tool(bg)
        bg = draw.blur(bg, self.camera.blur_sigma_px)
        self.background = np.clip(bg * 255.0, 0, 255).astype(np.uint8)
        self._hand(rng)
        self._led_layers()
        self._ramp = np.arange(256, dtype=np.float64)
        self._shift_bank = self._make_shift_bank()

    def _desk(self, rng) -> np.ndarray:
        w, h = self.size
        kind = self.look.desk
        s = self.s
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        if kind in ("oak", "walnut", "birch"):
            c1, c2 = {"oak": ((0.42, 0.60, 0.76), (0.30, 0.46, 0.63)),
                      "walnut": ((0.20, 0.28, 0.38), (0.12, 0.18, 0.26)),
                      "birch": ((0.62, 0.76, 0.86), (0.50, 0.64, 0.76))}[kind]
            warp = draw.fbm(rng, h, w, 260 * s, 3) * 40 * s
            period = 26 * s * (1 + 0.3 * draw.noise(rng, h, w, 400 * s))
            ang = rng.uniform(-0.15, 0.15)
            v = (yy * math.cos(ang) - xx * math.sin(ang)) + warp
            grain = 0.5 + 0.5 * np.sin(2 * math.pi * v / period)
            grain = grain ** 1.6
            streak = cv2.resize(rng.standard_normal((max(2, h // 2), max(2, w // 60)))
                                .astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
            t = np.clip(0.65 * grain + 0.12 * streak + 0.1 * draw.fbm(rng, h, w, 80 * s), 0, 1)
            img = np.dstack([c1[c] * (1 - t) + c2[c] * t for c in range(3)])
        else:
            base = {"grey": (0.47, 0.47, 0.45), "white": (0.80, 0.81, 0.79)}[kind]
            t = 0.025 * draw.fbm(rng, h, w, 6 * s, 2) + 0.03 * draw.fbm(rng, h, w, 300 * s, 2)
            img = np.dstack([np.full((h, w), base[c], np.float32) + t for c in range(3)])
        # illumination: gradient from the light direction + vignette
        ld = self.look.light_dir
        cx, cy = (xx - w / 2) / w, (yy - h / 2) / w
        illum = 1.0 - 0.35 * (cx * ld[0] + cy * ld[1]) - 0.45 * (cx ** 2 + cy ** 2)
        img = img * illum[..., None] * self.look.light_bgr
        return img.astype(np.float32)

    def _shadow(self, img, mask_u8, offset_px, sigma, strength) -> None:
        m = mask_u8.astype(np.float32) / 255.0
        mat = np.float32([[1, 0, offset_px[0]], [0, 1, offset_px[1]]])
        sh = cv2.warpAffine(m, mat, (m.shape[1], m.shape[0]))
        sh = draw.blur(sh, sigma) * strength
        img *= (1 - sh)[..., None]

    def _shadow_offset(self, height_mm: float) -> tuple[float, float]:
        ld = self.look.light_dir
        k = height_mm * self.ppmm / max(ld[2], 0.3)
        return (-ld[0] * k, -ld[1] * k)

    def _paste(self, img, mask_u8, color_img, shadow_mm: float = 3.0, shadow_sigma_mm=2.0,
               shadow_strength=0.45) -> None:
        """Composite a coloured object with an AA mask onto img, with a soft cast shadow."""
        if shadow_mm > 0:
            self._shadow(img, mask_u8, self._shadow_offset(shadow_mm),
                         shadow_sigma_mm * self.ppmm, shadow_strength)
        a = (mask_u8.astype(np.float32) / 255.0)[..., None]
        img *= 1 - a
        img += color_img * a

    def _shade_flat(self, mask_u8, color, bevel_mm=1.0, spec=0.15, tex=None):
        """Colour image of a flat-topped object with bevelled edges (plastic/metal look)."""
        h = draw.height_from_mask(mask_u8, bevel_mm * self.ppmm)
        n = draw.normals(h)
        lit = 0.55 + 0.5 * draw.lambert(n, self.look.light_dir)
        sp = spec * draw.specular(n, self.look.light_dir, 20)
        col = np.empty(mask_u8.shape + (3,), np.float32)
        col[:] = color
        if tex is not None:
            col *= tex[..., None]
        col = col * lit[..., None] * self.look.light_bgr + sp[..., None]
        return col

    def _clutter(self, img, rng) -> None:
        """The props on the desk around the rig, each drawing from ``rng`` in turn."""
        self._paper(img, rng)
        if self.params.skin_like_object:
            self._skin_like_object(img, rng)
        self._arduino(img, rng)
        self._wires(img, rng)
        self._pen(img, rng)
        self._mug(img, rng)

    def _paper(self, img, rng) -> None:
        """A sheet of paper with printed lines (lower left)."""
        w, h = self.size
        P = self.px
        mm = self.ppmm
        m = np.zeros((h, w), np.uint8)
        cx, cy = P(-95 + rng.uniform(-8, 8), 48 + rng.uniform(-6, 6))
        ang = math.radians(rng.uniform(-14, 4))
        hw, hh = 75 * mm, 55 * mm
        corners = [(cx + dx * math.cos(ang) - dy * math.sin(ang),
                    cy + dx * math.sin(ang) + dy * math.cos(ang))
                   for dx, dy in ((-hw, -hh), (hw, -hh), (hw, hh), (-hw, hh))]
        draw.poly(m, corners, 255)
        col = np.empty((h, w, 3), np.float32)
        col[:] = np.array([0.90, 0.91, 0.90]) * self.look.light_bgr
        ink = np.zeros((h, w), np.uint8)
        for k in range(14):
            y0 = -hh + 8 * mm + k * 6.5 * mm
            x0 = -hw + 10 * mm
            x = x0
            while x < hw - 12 * mm:
                wl = rng.uniform(4, 16) * mm
                a, b = (x, y0), (min(x + wl, hw - 12 * mm), y0)
                pa = (cx + a[0] * math.cos(ang) - a[1] * math.sin(ang),
                      cy + a[0] * math.sin(ang) + a[1] * math.cos(ang))
                pb = (cx + b[0] * math.cos(ang) - b[1] * math.sin(ang),
                      cy + b[0] * math.sin(ang) + b[1] * math.cos(ang))
                draw.line(ink, [pa, pb], 255, max(1.0, 0.8 * mm))
                x += wl + rng.uniform(1.5, 3) * mm
        inkf = draw.blur(ink.astype(np.float32) / 255.0, 0.3 * mm) * 0.45
        col *= (1 - inkf)[..., None]
        self._paste(img, m, col, shadow_mm=0.6, shadow_sigma_mm=1.0, shadow_strength=0.25)

    def _skin_like_object(self, img, rng) -> None:
        """The object whose hue is close to skin: a cork coaster or a cardboard box corner."""
        w, h = self.size
        P = self.px
        mm = self.ppmm
        m = np.zeros((h, w), np.uint8)
        kind = "cork" if rng.random() < 0.5 else "cardboard"
        if kind == "cork":
            c = P(rng.uniform(40, 70), rng.uniform(55, 62))
            draw.circle(m, c, 24 * mm, 255)
            tex = 1 + 0.18 * draw.fbm(rng, h, w, 1.2 * mm, 3)
            color = np.array([0.36, 0.52, 0.70]) * self.look.skin_bgr.mean() / 0.6
            col = self._shade_flat(m, np.clip(color, 0.15, 0.9), 0.8, 0.03, tex)
            self._paste(img, m, col, 2.5, 1.5, 0.4)
        else:
            c = P(rng.uniform(-10, 30), rng.uniform(52, 62))
            ang = math.radians(rng.uniform(-20, 20))
            hw, hh = 45 * mm, 30 * mm
            pts = [(c[0] + dx * math.cos(ang) - dy * math.sin(ang),
                    c[1] + dx * math.sin(ang) + dy * math.cos(ang))
                   for dx, dy in ((-hw, -hh), (hw, -hh), (hw, hh), (-hw, hh))]
            draw.poly(m, pts, 255)
            tex = 1 + 0.05 * draw.fbm(rng, h, w, 3 * mm, 2)
            col = self._shade_flat(m, (0.38, 0.55, 0.72), 1.5, 0.05, tex)
            self._paste(img, m, col, 6.0, 3.0, 0.5)
        self.look.extras["skin_like_object"] = kind

    def _arduino(self, img, rng) -> None:
        """An Arduino UNO partly in view (upper left)."""
        w, h = self.size
        P = self.px
        mm = self.ppmm
        m = np.zeros((h, w), np.uint8)
        ux, uy = P(-118 + rng.uniform(-5, 5), -62 + rng.uniform(-4, 4))
        bw, bh = 68.6 * mm, 53.3 * mm
        draw.poly(m, [(ux - bw / 2, uy - bh / 2), (ux + bw / 2, uy - bh / 2),
                  (ux + bw / 2, uy + bh / 2), (ux - bw / 2, uy + bh / 2)], 255)
        col = self._shade_flat(m, (0.52, 0.42, 0.05), 0.5, 0.25,
                               1 + 0.04 * draw.fbm(rng, h, w, 2 * mm, 2))
        self._paste(img, m, col, 3.0, 2.0, 0.5)
        parts = [((-20, -22), (30, 3), (0.08, 0.08, 0.08), 8),     # header top
                 ((-5, 22), (24, 3), (0.08, 0.08, 0.08), 8),        # header bottom
                 ((5, 5), (18, 6), (0.10, 0.10, 0.10), 3),          # ATmega
                 ((-34, -12), (14, 12), (0.72, 0.72, 0.74), 11),    # USB-B
                 ((-32, 14), (12, 9), (0.12, 0.12, 0.12), 11)]      # barrel jack
        for (dx, dy), (pw, ph), pc, height in parts:
            m = np.zeros((h, w), np.uint8)
            x0, y0 = ux + dx * mm, uy + dy * mm
            half_w, half_h = pw * mm / 2, ph * mm / 2
            draw.poly(m, [(x0 - half_w, y0 - half_h), (x0 + half_w, y0 - half_h),
                          (x0 + half_w, y0 + half_h), (x0 - half_w, y0 + half_h)], 255)
            col = self._shade_flat(m, pc, 0.6, 0.35)
            self._paste(img, m, col, height * 0.5, 1.0, 0.5)

    def _wires(self, img, rng) -> None:
        """A breadboard strip under the wires, and wires from the tool and the LED to the board."""
        w, h = self.size
        P = self.px
        mm = self.ppmm
        wires = [((0.1, 0.1, 0.75), (-40, -10.2)), ((0.12, 0.12, 0.12), (-40, 10.2)),
                 ((0.15, 0.55, 0.15), (-52, -2)), ((0.7, 0.45, 0.1), (-52, 2))]
        for color, (sx, sy) in wires:
            m = np.zeros((h, w), np.uint8)
            p0 = np.array(P(sx, sy))
            p3 = np.array(P(-98 + rng.uniform(-10, 10), -38 + rng.uniform(-4, 4)))
            p1 = p0 + np.array([-25, np.sign(sy + 0.01) * 10 + rng.uniform(-8, 8)]) * mm
            p2 = p3 + np.array([rng.uniform(0, 25), rng.uniform(10, 25)]) * mm
            tt = np.linspace(0, 1, 60)[:, None]
            curve = ((1 - tt) ** 3 * p0 + 3 * (1 - tt) ** 2 * tt * p1
                     + 3 * (1 - tt) * tt ** 2 * p2 + tt ** 3 * p3)
            draw.line(m, curve, 255, 1.6 * mm)
            col = self._shade_flat(m, color, 0.8, 0.4)
            self._paste(img, m, col, 4.0, 1.5, 0.45)

    def _pen(self, img, rng) -> None:
        """A pen (top, right of centre)."""
        w, h = self.size
        P = self.px
        mm = self.ppmm
        m = np.zeros((h, w), np.uint8)
        a = np.array(P(rng.uniform(10, 40), -66 + rng.uniform(-3, 3)))
        ang = math.radians(rng.uniform(-12, 12))
        b = a + np.array([math.cos(ang), math.sin(ang)]) * 135 * mm
        draw.capsule_chain(m, [a, b], [4.2 * mm, 4.2 * mm])
        pen = [(0.55, 0.18, 0.05), (0.1, 0.1, 0.1), (0.15, 0.12, 0.6)][int(rng.integers(3))]
        col = self._shade_flat(m, pen, 4.0, 0.5)
        self._paste(img, m, col, 4.0, 2.0, 0.5)

    def _mug(self, img, rng) -> None:
        """A mug in the upper right corner, mostly out of frame."""
        w, h = self.size
        P = self.px
        mm = self.ppmm
        m = np.zeros((h, w), np.uint8)
        mc = P(150 + rng.uniform(-5, 10), -75 + rng.uniform(-4, 4))
        draw.circle(m, mc, 42 * mm, 255)
        mug = [(0.85, 0.85, 0.85), (0.25, 0.2, 0.55), (0.5, 0.35, 0.15)][int(rng.integers(3))]
        col = self._shade_flat(m, mug, 6.0, 0.3)
        inner = np.zeros((h, w), np.uint8)
        draw.circle(inner, mc, 37 * mm, 255)
        fi = (draw.blur(inner.astype(np.float32), 1.0 * mm) / 255.0)[..., None]
        coffee = np.array([0.05, 0.09, 0.14], np.float32)
        col = col * (1 - fi) + coffee * fi
        self._paste(img, m, col, 18.0, 6.0, 0.55)

    def _tool(self, img) -> None:
        """The stand post, the rigid tweezers, FSRs with tails, marker, LED body."""
        w, h = self.size
        P = self.px
        mm = self.ppmm
        # stand post holding the rear end
        m = np.zeros((h, w), np.uint8)
        draw.poly(m, [P(-66, -17), P(-46, -17), P(-46, 17), P(-66, 17)], 255)
        col = self._shade_flat(m, (0.30, 0.31, 0.33), 1.5, 0.4,
                               1 + 0.03 * draw.fbm(np.random.default_rng(1), h, w, 1 * mm, 2))
        self._paste(img, m, col, 25.0, 5.0, 0.55)
        # tool body: 75 x 20 mm, rounded corners, with the window in the rear half
        body = np.zeros((h, w), np.uint8)
        r = 3.0
        x0, x1, y0, y1 = TOOL_REAR_MM, TOOL_TIP_MM, -HALF_GRIP_MM, HALF_GRIP_MM
        draw.poly(body, [P(x0 + r, y0), P(x1 - r, y0), P(x1, y0 + r), P(x1, y1 - r),
                     P(x1 - r, y1), P(x0 + r, y1), P(x0, y1 - r), P(x0, y0 + r)], 255)
        for cx, cy in ((x0 + r, y0 + r), (x1 - r, y0 + r), (x1 - r, y1 - r), (x0 + r, y1 - r)):
            draw.circle(body, P(cx, cy), r * mm, 255)
        win = np.zeros((h, w), np.uint8)
        draw.poly(win, [P(-35, -6), P(-17, -6), P(-17, 6), P(-35, 6)], 255)
        body = cv2.subtract(body, win)
        tex = 1 + 0.025 * np.sin(np.arange(h, dtype=np.float32)[:, None] * 2 * math.pi
                                 / max(2.5, 0.25 * mm * 4)) * np.ones((1, w), np.float32)
        col = self._shade_flat(body, self.look.tool_bgr, 1.2, 0.25, tex)
        self._paste(img, body, col, 12.0, 3.0, 0.5)
        # mount screws (M3 heads) in the rear
        for sx in (-50.0, -40.0):
            m = np.zeros((h, w), np.uint8)
            draw.circle(m, P(sx, 0), 2.8 * mm, 255)
            col = self._shade_flat(m, (0.55, 0.56, 0.58), 1.0, 0.6)
            self._paste(img, m, col, 0.5, 0.4, 0.4)
            draw.line(img, [P(sx - 1.5, 0), P(sx + 1.5, 0)], (0.1, 0.1, 0.1), 0.5 * mm)
        # FSR 402 edges on both faces (0.45 mm, black), and their tails to the rear
        for sgn in (-1, 1):
            m = np.zeros((h, w), np.uint8)
            yf = sgn * HALF_GRIP_MM
            yo = sgn * (HALF_GRIP_MM + FSR_MM + 0.25)
            draw.poly(m, [P(-9.4, yf), P(9.4, yf), P(9.4, yo), P(-9.4, yo)], 255)
            draw.poly(m, [P(-40, yf), P(-9, yf), P(-9, yf + sgn * 0.3), P(-40, yf + sgn * 0.3)],
                      255)
            col = np.empty((h, w, 3), np.float32)
            col[:] = (0.07, 0.07, 0.07)
            self._paste(img, m, col, 0.3, 0.3, 0.3)
        # marker recess: round yellow disc
        m = np.zeros((h, w), np.uint8)
        draw.circle(m, P(0, 0), MARKER_R_MM * mm, 255)
        yel = self._shade_flat(m, (0.08, 0.80, 0.93), 0.6, 0.35,
                               1 + 0.02 * draw.fbm(np.random.default_rng(2), h, w, 1 * mm, 2))
        ring = np.zeros((h, w), np.uint8)
        draw.circle(ring, P(0, 0), (MARKER_R_MM + 0.35) * mm, 255)
        dark = np.empty((h, w, 3), np.float32)
        dark[:] = np.array(self.look.tool_bgr) * 0.5
        self._paste(img, ring, dark, 0, 0, 0)
        self._paste(img, m, yel, 0, 0, 0)
        # LED body (5 mm dome, translucent green; its light is added per frame)
        m = np.zeros((h, w), np.uint8)
        draw.circle(m, P(LED_X_MM, 0), (LED_R_MM + 0.4) * mm, 255)
        col = self._shade_flat(m, (0.30, 0.45, 0.30), 0.5, 0.3)
        self._paste(img, m, col, 4.0, 1.5, 0.5)
        m = np.zeros((h, w), np.uint8)
        draw.circle(m, P(LED_X_MM, 0), LED_R_MM * mm, 255)
        hgt = draw.height_from_mask(m, LED_R_MM * mm)
        n = draw.normals(hgt)
        dome = (np.array([0.22, 0.50, 0.25], np.float32) * (0.5 + 0.5 * draw.lambert(
            n, self.look.light_dir))[..., None] + 0.9 * draw.specular(n, self.look.light_dir, 60)
            [..., None])
        self._paste(img, m, dome, 0, 0, 0)

    # ---------------- the hand
    def _hand_geometry(self) -> dict:
        """Joint positions (mm, relative to the marker) and radii of the hand parts."""
        lk = self.look
        sc = lk.hand_scale
        jit = lk.pose_jitter
        rot = math.radians(lk.hand_rot_deg)
        c, s = math.cos(rot), math.sin(rot)
        dx = lk.hand_dx_mm
        face = HALF_GRIP_MM + FSR_MM

        def body(x, y, k, amp=2.0):
            # hand-body points: scaled, rotated about the grip, jittered by seed
            x, y = sc * x, sc * y
            return (dx + c * x - s * y + amp * jit[k, 0], s * x + c * y + amp * jit[k, 1])

        ri = np.array([7.2, 7.8, 8.8, 10.0]) * sc
        rt = np.array([9.0, 9.6, 10.8, 14.0]) * sc
        tip_x = -7.5 * sc + dx
        index = [(tip_x, -(face + ri[0] - 0.35)), (tip_x + 22 * sc, -(face + ri[1] + 1.5)),
                 body(30, -36, 0), body(60, -33, 1, 1.0)]
        thumb = [(tip_x + 1.0, face + rt[0] - 0.35), (tip_x + 24 * sc, face + rt[1] + 1.6),
                 body(40, 32, 2), body(62, 40, 3, 1.0)]
        palm = [body(60, -42, 4), body(76, -46, 5), body(92, -44, 6), body(106, -38, 7),
                body(134, -30, 8), body(165, -26, 9), body(240, -27, 10, 0),
                body(240, 36, 11, 0), body(165, 40, 12), body(120, 47, 13), body(88, 52, 14),
                body(66, 54, 15), body(50, 44, 21), body(44, 30, 16), body(52, 14, 17),
                body(54, -2, 18),
                body(52, -16, 19), body(54, -26, 20)]
        knuckles = [body(63, -38, 4, 1.0), body(79, -41, 5, 1.0), body(94, -38, 6, 1.0),
                    body(107, -33, 7, 1.0)]
        return dict(index=index, ri=ri, thumb=thumb, rt=rt, palm=palm, knuckles=knuckles,
                    face=face, tip_x=tip_x)

    def _hand(self, rng) -> None:
        """Render the hand layer (premultiplied BGRA uint8 on a canvas with margins).

        One silhouette (union of palm, knuckles, index and thumb, smoothed so the joins look
        organic); one height field (max of the parts' rounded profiles + knuckle bumps and
        tendons) gives the shading; texture, creases, nails and veins are painted on top.
        The steps draw from ``rng`` in a fixed order (skin texture, creases, veins), so a seed
        gives the same hand.
        """
        w, h = self.size
        mm = self.ppmm
        mr, mv = int(math.ceil(60 * mm)), int(math.ceil(25 * mm))
        shape = (h + 2 * mv, w + mr)
        self._canvas_off = (0, mv)
        g = self._hand_geometry()
        self.hand_geometry = g
        palm_m, fingers, union = self._hand_masks(g, shape)
        n = draw.normals(self._hand_height(g, shape, palm_m, fingers, union))
        col = self._skin_colour(rng, g, shape, fingers, n)
        col = self._skin_marks(rng, g, shape, palm_m, fingers, col)
        col = self._nails(fingers, union, n, col)
        self._composite_hand(col, union.astype(np.float32) / 255.0)
        self._build_force_layers()

    def _canvas_px(self, x_mm: float, y_mm: float) -> tuple:
        """A point in mm -> its pixel on the hand canvas (the frame plus margins)."""
        p = self.px(x_mm, y_mm)
        return (p[0], p[1] + self._canvas_off[1])

    def _hand_masks(self, g: dict, shape: tuple[int, int]) -> tuple[np.ndarray, dict, np.ndarray]:
        """The palm mask, each finger's (mask, centre line, radii, dorsal sign), and the
        smoothed union silhouette with the pads cut flat at the tool's faces."""
        C, mm, hs = self._canvas_px, self.ppmm, self.look.hand_scale
        palm_m = np.zeros(shape, np.uint8)
        draw.poly(palm_m, [C(*p) for p in g["palm"]], 255)
        for k, kp in enumerate(g["knuckles"]):
            draw.circle(palm_m, C(*kp), (9.5 - 1.0 * k) * mm * hs, 255)
        fingers = {}
        for name, pts, radii, sgn in (("index", g["index"], g["ri"], -1),
                                      ("thumb", g["thumb"], g["rt"], 1)):
            m = np.zeros(shape, np.uint8)
            cp = [C(*p) for p in pts]
            draw.capsule_chain(m, cp, [r * mm for r in radii])
            fingers[name] = (m, cp, radii, sgn)
        union = np.maximum(palm_m, np.maximum(fingers["index"][0], fingers["thumb"][0]))
        union = (draw.blur(union.astype(np.float32), 1.5 * mm) > 110).astype(np.uint8) * 255
        # the pads pressed flat on the sensors: cut at the face lines near the tool
        face = g["face"]
        xcut = C(TOOL_TIP_MM + 4, 0)[0]
        y_up, y_dn = C(0, -face)[1], C(0, face)[1]
        cut = np.zeros(shape, np.uint8)
        draw.poly(cut, [(0, y_up), (xcut, y_up), (xcut, y_dn), (0, y_dn)], 255, aa=False)
        union = cv2.subtract(union, cut)
        return palm_m, fingers, cv2.GaussianBlur(union, (0, 0), 0.5)

    def _hand_height(self, g: dict, shape: tuple[int, int], palm_m: np.ndarray, fingers: dict,
                     union: np.ndarray) -> np.ndarray:
        """The height field: rounded parts, knuckle bumps and tendons, fingers standing proud."""
        C, mm = self._canvas_px, self.ppmm
        hgt = draw.height_from_mask(palm_m, 22.0 * mm)
        for kp_i, kp in enumerate(g["knuckles"]):
            b = np.zeros(shape, np.float32)
            draw.circle(b, C(kp[0] + 2, kp[1] + 3), 6 * mm, 1.0)
            hgt += draw.blur(b, 3.5 * mm) * (5.0 - 0.6 * kp_i) * mm
            tl = np.zeros(shape, np.float32)
            draw.line(tl, [C(kp[0] + 6, kp[1] + 6), C(165, -6 + 4 * kp_i)], 1.0, 2.5 * mm)
            hgt += draw.blur(tl, 2.0 * mm) * 1.0 * mm
        for m, _cp, radii, _sgn in fingers.values():
            hf = draw.height_from_mask(m, float(np.mean(radii[:3])) * mm)
            hf += 0.35 * float(np.mean(radii)) * mm * (m > 0)  # fingers stand proud
            hgt = np.maximum(hgt, hf)
        return draw.blur(hgt, 0.7 * mm) * (union > 0)

    def _skin_colour(self, rng, g: dict, shape: tuple[int, int], fingers: dict,
                     n: np.ndarray) -> np.ndarray:
        """Lit skin colour (float BGR): blotches, fine texture, pores, redder pulp and knuckles,
        subsurface-warm shadows and a little specular sheen."""
        C, mm, skin, light = self._canvas_px, self.ppmm, self.look.skin_bgr, self.look.light_dir
        ch, cw = shape
        lit = 0.30 + 0.78 * draw.lambert(n, light, wrap=0.35)
        spec = draw.specular(n, light, 18)
        blot = draw.fbm(rng, ch, cw, 9 * mm, 3)
        fine = draw.fbm(rng, ch, cw, 0.45 * mm, 2)
        pores = (rng.random((ch, cw)) < 0.012).astype(np.float32)
        pores = draw.blur(pores, 0.12 * mm) * 3
        red = np.zeros(shape, np.float32)  # redder: fingertip pulp, knuckles
        for _name, (_m, cp, radii, _sgn) in fingers.items():
            draw.circle(red, cp[0], radii[0] * mm * 1.2, 1.0)
        for kp in g["knuckles"]:
            draw.circle(red, C(kp[0] + 2, kp[1] + 3), 5 * mm, 0.6)
        red = draw.blur(red, 3 * mm) * 1.5 + 0.12 * blot
        col = np.dstack([
            skin[0] * (1 + 0.05 * fine - 0.10 * pores + 0.02 * blot - 0.03 * red),
            skin[1] * (1 + 0.05 * fine - 0.09 * pores + 0.01 * blot - 0.05 * red),
            skin[2] * (1 + 0.03 * fine - 0.08 * pores + 0.03 * blot + 0.08 * red),
        ]).astype(np.float32)
        gamma = np.array([1.25, 1.12, 0.88], np.float32)  # subsurface: shadows go warm
        col = col * (lit[..., None] ** gamma) * self.look.light_bgr
        col += (0.06 * spec)[..., None]
        return col

    def _skin_marks(self, rng, g: dict, shape: tuple[int, int], palm_m: np.ndarray,
                    fingers: dict, col: np.ndarray) -> np.ndarray:
        """Darken ``col`` by the creases at the knuckles and finger joints and by the veins on
        the dorsum."""
        C, mm = self._canvas_px, self.ppmm

        def creases(center, axis_dir, width_mm, n_lines, spacing_mm, side, dorsal=None):
            """Skin creases across a finger at a joint: a few irregular soft arcs, on the
            dorsal half when ``dorsal`` (unit vector towards the dorsal side) is given."""
            cm = np.zeros(shape, np.float32)
            u = np.asarray(axis_dir, float) / np.linalg.norm(axis_dir)
            nv = np.array([-u[1], u[0]])
            if dorsal is not None and nv @ dorsal < 0:
                nv = -nv
            for k in range(n_lines):
                off = (k - (n_lines - 1) / 2) * spacing_mm + rng.uniform(-0.3, 0.3)
                cc = np.asarray(center) + u * off * mm
                lo = rng.uniform(-0.2, 0.3) if dorsal is not None else rng.uniform(-0.9, -0.5)
                hi = rng.uniform(0.75, 0.95) if dorsal is not None else rng.uniform(0.5, 0.9)
                bend = rng.uniform(0.4, 1.0) * side
                pts = [cc + nv * t * width_mm * mm + u * bend * mm * t ** 2
                       for t in np.linspace(lo, hi, 9)]
                draw.line(cm, pts, rng.uniform(0.5, 1.0), max(1.0, 0.18 * mm))
            return draw.blur(cm, 0.3 * mm)

        dark = np.zeros(shape, np.float32)
        for kp in g["knuckles"]:
            dark += 0.24 * creases(C(kp[0] + 4, kp[1] + 6), (1, 0.9), 3.5, 3, 1.2, 1)
        for _name, (m, cp, radii, sgn) in fingers.items():
            mf = m.astype(np.float32) / 255.0
            dorsal = np.array([0.0, float(sgn)])  # index: up (-y), thumb: down (+y)
            for j in (1, 2):
                axis = np.subtract(cp[j + 1], cp[j - 1])
                dark += 0.34 * creases(cp[j], axis, radii[j], 3, 0.9, -sgn, dorsal) * mf
        # veins on the dorsum
        vm = np.zeros(shape, np.float32)
        for k in range(3):
            y0 = -22 + 15 * k + rng.uniform(-4, 4)
            pts = [C(95 + t, y0 + 5 * math.sin(t / 17 + k) + 0.08 * t) for t in range(0, 150, 5)]
            draw.line(vm, pts, 1.0, 1.5 * mm)
        vm = draw.blur(vm, 1.0 * mm) * (palm_m.astype(np.float32) / 255.0) * 0.12
        col *= (1 - dark)[..., None]
        col *= 1 - vm[..., None] * np.array([0.2, 0.9, 1.0], np.float32)
        return col

    def _nails(self, fingers: dict, union: np.ndarray, n: np.ndarray,
               col: np.ndarray) -> np.ndarray:
        """Paint the nails along the dorsal edge of each distal phalanx (seen from the side)
        and keep each finger's mask for the force layers (``_finger_masks``)."""
        mm, skin, light = self.ppmm, self.look.skin_bgr, self.look.light_dir
        self._finger_masks = {}
        for name, (m, cp, radii, sgn) in fingers.items():
            nail = np.zeros(union.shape, np.uint8)
            r0 = radii[0] * mm
            ax = np.subtract(cp[1], cp[0])
            ax /= np.linalg.norm(ax)
            nv = np.array([-ax[1], ax[0]])
            nv = nv if (nv[1] * sgn) > 0 else -nv  # dorsal side: away from the tool
            base_pt = np.asarray(cp[0]) + nv * r0 * 0.45 - ax * r0 * 0.55
            npts = [base_pt + ax * t * mm + nv * (0.5 * r0 * (1 - (t / 11 - 0.5) ** 2 * 1.2))
                    for t in np.linspace(0, 11, 8)]
            npts += [base_pt + ax * t * mm for t in np.linspace(11, 0, 8)]
            draw.poly(nail, npts, 255)
            nail = cv2.bitwise_and(nail, union)
            nf = draw.blur(nail.astype(np.float32) / 255.0, 0.25 * mm)
            # nail plate: pinker and glossier than the skin, whiter free edge at the tip end
            nail_col = skin * 0.78 + np.array([0.08, 0.10, 0.17], np.float32)
            free = np.zeros(union.shape, np.float32)
            draw.circle(free, np.asarray(cp[0]) - ax * r0 * 0.95 + nv * r0 * 0.5, 1.6 * mm, 1.0)
            free = draw.blur(free, 0.5 * mm)[..., None]
            ncol = nail_col * (0.6 + 0.45 * draw.lambert(n, light))[..., None]
            ncol = ncol * (1 - 0.5 * free) + 0.5 * free * np.array([0.75, 0.78, 0.82], np.float32)
            ncol += (0.22 * draw.specular(n, light, 40))[..., None]
            col = col * (1 - nf[..., None]) + ncol * nf[..., None]
            fm = cv2.bitwise_and(m, union)
            self._finger_masks[name] = (fm, cp, radii, nf, sgn)
        return col

    def _composite_hand(self, col: np.ndarray, alpha: np.ndarray) -> None:
        """The canvas: the hand through the camera's blur, premultiplied, over its cast shadow
        on the desk and tool (black, in the alpha only)."""
        mm = self.ppmm
        ch, cw = alpha.shape
        ofs = self._shadow_offset(14.0)
        sh = cv2.warpAffine(alpha, np.float32([[1, 0, ofs[0]], [0, 1, ofs[1]]]), (cw, ch))
        sh = draw.blur(sh, 6 * mm) * 0.5
        a_tot = alpha + (1 - alpha) * sh
        col = draw.blur(col, self.camera.blur_sigma_px)
        alpha_b = draw.blur(alpha, self.camera.blur_sigma_px)
        a_tot = np.maximum(a_tot, alpha_b)
        self._hand_col = col  # float colour (not premultiplied), for blanching deltas
        self._hand_alpha = alpha_b
        prem = np.clip(col * alpha_b[..., None] * 255.0, 0, 255)
        self.canvas = np.dstack([prem, np.clip(a_tot * 255.0, 0, 255)]).astype(np.uint8)

    def _build_force_layers(self) -> None:
        """Blanching colour deltas and compression displacement fields around the fingers."""
        mm = self.ppmm
        ch, cw = self.canvas.shape[:2]
        mv = self._canvas_off[1]
        p = self.params
        g = self.hand_geometry
        face = g["face"]
        # region of interest: both fingers from the tip to the knuckles
        x0 = int(max(0, self.px(g["tip_x"] - 14, 0)[0]))
        x1 = int(min(cw, self.px(95, 0)[0]))
        y0 = int(max(0, self.px(0, -58)[1] + mv))
        y1 = int(min(ch, self.px(0, 58)[1] + mv))
        self._froi = (x0, y0, x1, y1)
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        self._map_x = xx - x0
        self._map_y = yy - y0
        self._fields = {}
        self._anchor = {}
        self._contact_px = {}
        self._blanch_d = {}
        a = self._hand_alpha[y0:y1, x0:x1]
        colr = self._hand_col[y0:y1, x0:x1]
        # blanched colour (full strength) via HSV on float BGR
        hsv = cv2.cvtColor(np.clip(colr, 0, 1).astype(np.float32), cv2.COLOR_BGR2HSV)
        hsv2 = hsv.copy()
        hsv2[..., 0] = hsv[..., 0] + p.blanch_hue_shift_deg  # OpenCV float hue: degrees
        hsv2[..., 1] = hsv[..., 1] * (1 - p.blanch_saturation_drop)
        hsv2[..., 2] = np.clip(hsv[..., 2] * (1 + p.blanch_value_gain), 0, 1)
        blanched = cv2.cvtColor(hsv2, cv2.COLOR_HSV2BGR)
        delta = (blanched - np.clip(colr, 0, 1)) * a[..., None] * 255.0
        for name, (m, cp, radii, nf, sgn) in self._finger_masks.items():
            mf = m[y0:y1, x0:x1].astype(np.float32) / 255.0
            tip = np.asarray(cp[0])
            mcp = np.asarray(cp[3])
            y_face = self.px(0, sgn * face)[1] + mv
            # distance from the contact face, towards the dorsal side (px)
            dist_face = (y_face - yy) * (-sgn) if sgn < 0 else (yy - y_face)
            dist_face = np.maximum(dist_face, 0)
            # along-finger weight: 1 at the distal phalanx, segment_follow at the middle
            # phalanx, fading to 0 at the knuckle (MCP)
            along = np.hypot(xx - mcp[0], yy - mcp[1])
            l_tip = float(np.hypot(*(tip - mcp)))
            l_dip = float(np.hypot(*(np.asarray(cp[1]) - mcp)))
            l_pip = float(np.hypot(*(np.asarray(cp[2]) - mcp)))
            wa = np.interp(along, [0.0, l_pip, l_dip, l_tip],
                           [0.0, 0.35 * p.segment_follow, p.segment_follow, 1.0])
            # squash: zero at the contact face, full ~3.5 mm away from it (pulp thickness),
            # only where the finger lies over the sensor; elsewhere the segment just moves
            near = np.clip((xx - (tip[0] - radii[0] * mm)) / (1.0 * mm), 0, 1) * np.clip(
                (self.px(TOOL_TIP_MM + 2, 0)[0] - xx) / (3 * mm), 0, 1)
            squash = np.clip(dist_face / (3.5 * mm), 0, 1)
            wc = wa * (near * squash + (1 - near))
            # the field reaches a little beyond the silhouette so the outline itself moves
            kd = max(3, int(round(3.0 * mm)) | 1)
            support = draw.blur(cv2.dilate(mf, cv2.getStructuringElement(
                cv2.MORPH_ELLIPSE, (kd, kd))), 1.0 * mm)
            fld = (wc * np.clip(support * 1.5, 0, 1) * self.s).astype(np.float32)
            # displacement towards the middle line: index (+y), thumb (-y)
            self._fields[name] = fld * (-sgn)
            # the pad is pinned to the sensor by friction: where it touches, the hand's rigid
            # motion is undone (in y), fading out over 6 mm, so the finger shears instead
            anchor = near * np.clip(1 - dist_face / (6.0 * mm), 0, 1) * np.clip(
                support * 1.5, 0, 1)
            self._anchor[name] = anchor.astype(np.float32)
            self._contact_px[name] = (float(tip[0] + 0.5 * radii[0] * mm), float(y_face))
            # blanching zones: core = pad in contact (+ nail bed), halo = wider area
            xs = self.px(0, 0)[0]
            dx_mm = (xx - xs) / mm
            core = (np.clip(1 - dist_face / (3.0 * mm), 0, 1)
                    * np.clip(1 - (np.abs(dx_mm) / 9.0) ** 2, 0, 1))
            core = draw.blur(core.astype(np.float32), 0.8 * mm) * mf
            core = np.maximum(core, 0.8 * nf[y0:y1, x0:x1])
            halo = (np.clip(1 - dist_face / (8.0 * mm), 0, 1)
                    * np.clip(1 - (np.abs(dx_mm + 2.0) / 16.0) ** 2, 0, 1))
            halo = draw.blur(halo.astype(np.float32), 2.0 * mm) * mf
            halo = np.clip(halo - core, 0, 1) * 0.8
            # keep only the bounding box where the blanching zones are non-zero
            zone = np.maximum(core, halo) > 1e-3
            rows, cols = np.nonzero(zone)
            if rows.size == 0:
                continue
            by0, by1, bx0, bx1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
            sl = (slice(by0, by1), slice(bx0, bx1))
            self._blanch_d[name] = (
                sl,
                np.ascontiguousarray((delta[sl] * core[sl][..., None]).astype(np.float32)),
                np.ascontiguousarray((delta[sl] * halo[sl][..., None]).astype(np.float32)),
            )
        self._froi_base = self.canvas[y0:y1, x0:x1].copy()
        self._work = self.canvas.copy()
        # hand bounding box in the frame (rest), grown by the motion margin
        ys, xs = np.nonzero(self.canvas[..., 3] > 0)
        marg = 30 * mm
        w, h = self.size
        self._hand_roi = (int(max(0, xs.min() - marg)), int(max(0, ys.min() - mv - marg)),
                          w, int(min(h, ys.max() - mv + marg)))

    def _led_layers(self) -> None:
        """Additive glow of the lit LED (uint8 BGR patch): saturated core + bloom + halo."""
        w, h = self.size
        mm = self.ppmm
        r = int(math.ceil(16 * mm))
        cx, cy = self.led_px
        x0, y0 = int(max(0, math.floor(cx - r))), int(max(0, math.floor(cy - r)))
        x1, y1 = int(min(w, math.ceil(cx + r))), int(min(h, math.ceil(cy + r)))
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        d = np.hypot(xx - cx, yy - cy) / mm
        core = np.clip(1.2 - d / LED_R_MM, 0, 1) ** 0.7
        bloom = np.exp(-0.5 * (d / 2.6) ** 2)
        halo = np.exp(-0.5 * (d / 7.0) ** 2)
        glow = (core[..., None] * np.array([190, 255, 170], np.float32)
                + bloom[..., None] * np.array([60, 200, 40], np.float32)
                + halo[..., None] * np.array([12, 55, 8], np.float32))
        self._led_roi = (x0, y0, x1, y1)
        self.led_glow = np.clip(glow, 0, 255).astype(np.uint8)

    def _make_shift_bank(self, budget_bytes: int = 96 * 2**20):
        """The background pre-shifted on a grid (1/8 px, or 7 x 7 steps) covering +/-4 sigma
        of the stand's vibration, so that a frame needs no full-frame warp (None: it would
        not fit the memory budget; then the finished frame is warped instead)."""
        sigma = self.params.vibration_px * self.s
        if sigma == 0:
            return None
        step = max(0.125, 4 * sigma / 3)
        k = int(math.ceil(4 * sigma / step - 1e-9))
        n = 2 * k + 1
        if n * n * self.background.nbytes > budget_bytes:
            return None
        w, h = self.size
        bank = np.empty((n, n) + self.background.shape, np.uint8)
        for iy in range(n):
            for ix in range(n):
                m = np.float32([[1, 0, (ix - k) * step], [0, 1, (iy - k) * step]])
                cv2.warpAffine(self.background, m, (w, h), dst=bank[iy, ix],
                               flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        return step, k, bank

    # ---------------- per frame
    def hand_matrix(self, dx_px: float, dy_px: float, rot_deg: float) -> np.ndarray:
        """2x3 affine from hand-canvas to frame pixels for a hand displaced by (dx, dy) px at
        1080p and rotated by ``rot_deg`` about the marker centre."""
        px, py = self.px(0.0, 0.0)
        th = math.radians(rot_deg)
        c, s = math.cos(th), math.sin(th)
        mv = self._canvas_off[1]
        # frame = R (canvas - (0, mv) - pivot) + pivot + t
        tx = s * mv - (c * px - s * py) + px + dx_px * self.s
        ty = -c * mv - (s * px + c * py) + py + dy_px * self.s
        return np.array([[c, -s, tx], [s, c, ty]], np.float64)

    def render(self, tl: SceneTimeline, i: int, *, noise: bool = True) -> np.ndarray:
        """Frame ``i`` of ``tl`` as (h, w, 3) uint8 BGR."""
        w, h = self.size
        # 1) blanching + 2) compression on the finger ROI of the hand canvas
        x0, y0, x1, y1 = self._froi
        src = self._froi_base.copy()
        for k, name in enumerate(("index", "thumb")):
            if name not in self._blanch_d:
                continue
            sl, d_core, d_halo = self._blanch_d[name]
            bc, bh = (float(v) for v in tl.blanch[i, k])
            if bc == 0 and bh == 0:
                continue
            sub = src[sl]
            acc = sub[..., :3].astype(np.float32)
            cv2.scaleAdd(d_core, bc, acc, dst=acc)
            cv2.scaleAdd(d_halo, bh, acc, dst=acc)
            sub[..., :3] = np.clip(acc, 0, 255).astype(np.uint8)
        d_i, d_t = (float(v) for v in tl.compression_px[i])
        M = self.hand_matrix(*tl.hand[i])
        map_y = cv2.scaleAdd(self._fields["index"], -d_i, self._map_y)
        cv2.scaleAdd(self._fields["thumb"], -d_t, map_y, dst=map_y)
        mv = self._canvas_off[1]
        for name in ("index", "thumb"):
            cx, cy = self._contact_px[name]  # canvas coords; the rigid motion moves it by dy
            dy = M[1, 0] * cx + M[1, 1] * cy + M[1, 2] - (cy - mv)
            cv2.scaleAdd(self._anchor[name], float(dy), map_y, dst=map_y)
        self._work[y0:y1, x0:x1] = cv2.remap(src, self._map_x, map_y, cv2.INTER_LINEAR,
                                             borderMode=cv2.BORDER_REPLICATE)
        # 3) rigid hand motion into the frame's hand ROI (with the camera shake when the
        # background comes pre-shifted from the bank)
        vx, vy = (float(v) for v in tl.camera[i] * self.s)
        bank = self._shift_bank
        hx0, hy0, hx1, hy1 = self._hand_roi
        M[:, 2] -= (hx0, hy0)
        if bank is not None:
            M[:, 2] += (vx, vy)
        hand = cv2.warpAffine(self._work, M, (hx1 - hx0, hy1 - hy0), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        # 4) composite (premultiplied)
        if bank is not None:
            step, k, arr = bank
            ix = min(max(int(round(vx / step)), -k), k)
            iy = min(max(int(round(vy / step)), -k), k)
            frame = arr[iy + k, ix + k].copy()
        else:
            frame = self.background.copy()
        bg = frame[hy0:hy1, hx0:hx1]
        inv = cv2.bitwise_not(hand[..., 3])
        inv3 = cv2.merge((inv, inv, inv))
        cv2.multiply(bg, inv3, dst=bg, scale=1 / 255)
        cv2.add(bg, hand[..., :3], dst=bg)
        # 5) lighting gains, LED glow, camera shake, noise
        lut = np.clip(self._ramp[:, None] * tl.gain_bgr[i][None, :] + 0.5, 0, 255)
        frame = cv2.LUT(frame, lut.astype(np.uint8).reshape(256, 1, 3))
        led = float(tl.led[i])
        if led > 0:
            lx0, ly0, lx1, ly1 = self._led_roi
            patch = frame[ly0:ly1, lx0:lx1]
            cv2.addWeighted(patch, 1.0, self.led_glow, led, 0.0, dst=patch)
        if bank is None and (vx or vy):
            frame = cv2.warpAffine(frame, np.float32([[1, 0, vx], [0, 1, vy]]), (w, h),
                                   flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        if noise:
            self.noise.apply(frame, self._noise_rng)
        return frame

    def reset_noise(self) -> None:
        """Restart the noise sequence (so a re-render of the same frames is identical)."""
        self._noise_rng = np.random.default_rng([self.seed, 0x4015E])
