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

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from dataset.errors import UsageError
from rig.sim import draw
from rig.sim.camera import CameraParams, NoiseBank
from rig.sim.scene_background import SceneBackground
from rig.sim.scene_timeline import (
    FSR_MM,
    HALF_GRIP_MM,
    LED_R_MM,
    LED_X_MM,
    MARKER_1080,
    MARKER_R_MM,
    PX_PER_MM_1080,
    TOOL_REAR_MM,
    TOOL_TIP_MM,
    SceneParams,
    SceneTimeline,
    blanch_response,
    build_timeline,
    compression_response_px,
    first_order_lag,
)

__all__ = [
    "FSR_MM",
    "HALF_GRIP_MM",
    "LED_R_MM",
    "LED_X_MM",
    "MARKER_1080",
    "MARKER_R_MM",
    "PX_PER_MM_1080",
    "TOOL_REAR_MM",
    "TOOL_TIP_MM",
    "Scene",
    "SceneBackground",
    "SceneParams",
    "SceneTimeline",
    "blanch_response",
    "build_timeline",
    "compression_response_px",
    "first_order_lag",
]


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

class Scene(SceneBackground):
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
