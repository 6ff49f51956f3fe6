"""The static background of the virtual camera's view: the desk, its clutter and the tool with
its marker and LED body, drawn once per session (:class:`rig.sim.scene.Scene` builds on it)."""

from __future__ import annotations

import math

import cv2
import numpy as np

from rig.sim import draw
from rig.sim.scene_timeline import (
    FSR_MM,
    HALF_GRIP_MM,
    LED_R_MM,
    LED_X_MM,
    MARKER_R_MM,
    TOOL_REAR_MM,
    TOOL_TIP_MM,
)


class SceneBackground:
    """The drawing of the desk, the clutter and the tool, and the shading helpers the hand
    uses too. A base of :class:`rig.sim.scene.Scene`: it reads the scene's ``size``, ``s``,
    ``ppmm``, ``look``, ``params`` and ``px``."""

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
