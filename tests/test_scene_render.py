"""The scene renderer: determinism, LED sub-frame brightness, force effects on the picture."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from dataset.errors import UsageError
from rig.sim.camera import (
    FRAME_PERIOD_S,
    CameraParams,
    exposure_overlap,
    flicker_gain,
    frame_times_s,
    n_frames_for,
)
from rig.sim.scene import (
    Scene,
    SceneParams,
    blanch_response,
    build_timeline,
    compression_response_px,
    first_order_lag,
)

SIZE = (480, 270)
#: No force-free changes at all: isolates one effect at a time.
STILL = SceneParams(hand_drift_px=0, hand_rotation_deg=0, tremor_px=0, vibration_px=0,
                    light_drift=0, color_temp_drift=0, flicker_depth=0)
QUIET = CameraParams(noise_sigma=0)


def _const_force(f_N: float):
    return lambda t: np.full((np.size(t), 2), float(f_N))


@pytest.fixture(scope="module")
def still_scene() -> Scene:
    return Scene(STILL, QUIET, seed=1, size=SIZE)


def test_frame_clock_and_overlap() -> None:
    t = frame_times_s(4)
    assert t[1] == pytest.approx(1001 / 60000) and t[3] == pytest.approx(3 * FRAME_PERIOD_S)
    assert n_frames_for(100.0) == 5994
    exp = 1 / 120
    on = t[2] + 0.25 * exp  # switches on a quarter into frame 2's exposure
    frac = exposure_overlap(t, exp, on, None)
    np.testing.assert_allclose(frac, [0, 0, 0.75, 1.0])
    off = t[3] + 0.4 * exp
    np.testing.assert_allclose(exposure_overlap(t, exp, on, off), [0, 0, 0.75, 0.4])
    # 60 Hz mains with a 1/120 s shutter integrates whole flicker periods: no flicker
    np.testing.assert_allclose(flicker_gain(frame_times_s(50), exp, 60.0, 0.2), 1.0, atol=1e-9)
    g50 = flicker_gain(frame_times_s(600), exp, 50.0, 0.2)
    assert 0.02 < g50.std() < 0.2 * 0.2


def test_responses_saturate_and_lag() -> None:
    f = np.linspace(0, 20, 50)
    b = blanch_response(f, 2.5)
    assert np.all(np.diff(b) > 0) and b[0] == 0 and b[-1] < 1
    d = compression_response_px(f, SceneParams())
    assert np.all(np.diff(d) > 0) and d[-1] < SceneParams().compression_px
    assert np.diff(d)[-1] < 0.2 * np.diff(d)[0]  # non-linear: stiffer at high force
    step = np.r_[np.zeros(100), np.ones(2000)]
    y = first_order_lag(step, 1e-3, 0.3)
    assert y[99] == 0 and y[100 + 300] == pytest.approx(1 - np.exp(-1), abs=0.01)


def test_params_validated() -> None:
    with pytest.raises(UsageError, match="compression_px"):
        SceneParams(compression_px=-1)
    with pytest.raises(UsageError, match="exposure_s"):
        CameraParams(exposure_s=0.05)
    with pytest.raises(UsageError, match="resolution"):
        Scene(size=(321, 180))


def test_deterministic_by_seed() -> None:
    t = frame_times_s(6)
    force = lambda tv: np.stack([5 + 5 * np.sin(tv * 9), 4 + 4 * np.sin(tv * 9)], 1)  # noqa: E731

    def frames(seed: int) -> list[np.ndarray]:
        sc = Scene(seed=seed, size=(320, 180))
        tl = build_timeline(sc.params, sc.camera, seed=seed, t_video_s=t,
                            force_of_video_time=force, led_on_s=0.03, led_off_s=None)
        return [sc.render(tl, i) for i in range(t.size)]

    a, b, c = frames(7), frames(7), frames(8)
    for fa, fb in zip(a, b, strict=True):
        np.testing.assert_array_equal(fa, fb)
    assert np.mean(np.abs(a[0].astype(int) - c[0].astype(int))) > 5  # another look entirely
    assert np.mean(np.abs(a[5].astype(int) - a[0].astype(int))) > 0.5  # frames do change


def test_led_partial_brightness_matches_exposure_overlap(still_scene: Scene) -> None:
    sc = still_scene
    t = frame_times_s(8)
    exp = sc.camera.exposure_s
    on = t[3] + 0.3 * exp  # the LED lights 30 % into frame 3's exposure: 70 % overlap
    off = t[6] + 0.55 * exp  # goes off 55 % into frame 6's exposure
    tl = build_timeline(sc.params, sc.camera, seed=1, t_video_s=t,
                        force_of_video_time=_const_force(0.0), led_on_s=on, led_off_s=off)
    fr = [sc.render(tl, i).astype(np.float64) for i in range(8)]
    x0, y0, x1, y1 = sc._led_roi
    roi = (slice(y0, y1), slice(x0, x1))
    dark, lit = fr[0][roi], fr[4][roi]
    # linear part of the glow: where the lit frame is not clipped
    m = (lit.max(axis=2) < 250) & ((lit - dark).sum(axis=2) > 6)
    assert m.sum() > 30

    def level(f: np.ndarray) -> float:
        return float((f[roi] - dark)[m].sum() / (lit - dark)[m].sum())

    assert level(fr[2]) == pytest.approx(0.0, abs=1e-9)
    assert level(fr[3]) == pytest.approx(0.70, abs=0.02)
    assert level(fr[5]) == pytest.approx(1.0, abs=1e-9)
    assert level(fr[6]) == pytest.approx(0.55, abs=0.02)
    assert level(fr[7]) == pytest.approx(0.0, abs=1e-9)


def _frames_at_forces(sc: Scene, forces: list[float]) -> list[np.ndarray]:
    out = []
    for f in forces:
        tl = build_timeline(sc.params, sc.camera, seed=1, t_video_s=frame_times_s(1),
                            force_of_video_time=_const_force(f), led_on_s=None, led_off_s=None)
        out.append(sc.render(tl, 0))
    return out


FORCES = [0.0, 1.0, 3.0, 6.0, 10.0, 15.0]


def test_blanching_monotone_in_force(still_scene: Scene) -> None:
    """Pressed fingertips lose red and saturation and gain value, more with more force."""
    sc = replace_scene_no_compression(still_scene)
    frames = _frames_at_forces(sc, FORCES)
    x0, y0, _, _ = sc._froi
    mv = sc._canvas_off[1]
    for name in ("index", "thumb"):
        sl, d_core, _ = sc._blanch_d[name]
        zone = np.abs(d_core).sum(axis=2) > 0.5 * np.abs(d_core).sum(axis=2).max()
        ys = slice(sl[0].start + y0 - mv, sl[0].stop + y0 - mv)
        xs = slice(sl[1].start + x0, sl[1].stop + x0)
        sat, val, red = [], [], []
        for fr in frames:
            patch = fr[ys, xs][zone]
            hsv = cv2.cvtColor(patch.reshape(-1, 1, 3), cv2.COLOR_BGR2HSV).reshape(-1, 3)
            sat.append(hsv[:, 1].astype(float).mean())
            val.append(hsv[:, 2].astype(float).mean())
            red.append(patch[:, 2].astype(float).mean() - patch[:, :2].astype(float).mean())
        assert np.all(np.diff(sat) < 0), (name, sat)
        assert np.all(np.diff(val) > 0), (name, val)
        assert np.all(np.diff(red) < 0), (name, red)
        assert sat[0] - sat[-1] > 10  # clearly visible at peak (8-bit saturation units)


def replace_scene_no_compression(sc: Scene) -> Scene:
    """The same scene with compression off (so colour is measured on unmoved pixels)."""
    return Scene(replace(sc.params, compression_px=0.0), sc.camera, seed=sc.seed, size=sc.size)


def test_fingertip_displacement_monotone_in_force() -> None:
    """Fingertips move towards the middle line (index down, thumb up), saturating in force."""
    params = replace(STILL, blanch_strength=0.0)
    sc = Scene(params, QUIET, seed=2, size=(640, 360))
    frames = _frames_at_forces(sc, FORCES)
    gray = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY).astype(np.float32) for f in frames]
    g = sc.hand_geometry
    shifts = {}
    for name, sgn, r in (("index", -1, g["ri"][0]), ("thumb", 1, g["rt"][0])):
        # the dorsal silhouette edge of the distal phalanx (nail side), away from the contact:
        # its position = centroid of the vertical intensity gradient in a band around it
        x0, _ = sc.px(g["tip_x"] + 1, 0)
        x1, _ = sc.px(g["tip_x"] + 9, 0)
        edge = g["face"] + 2 * r
        _, ya = sc.px(0, sgn * (edge - 3.5))
        _, yb = sc.px(0, sgn * (edge + 3.5))
        ys = slice(int(min(ya, yb)), int(max(ya, yb)))
        xs = slice(int(x0), int(x1))
        ref = gray[0][ys, xs]
        level = 0.5 * (np.median(ref[:3]) + np.median(ref[-3:]))  # half way desk <-> skin
        pos = []
        for gi in gray:
            prof = gi[ys, xs] - level
            cols = []
            for c in range(prof.shape[1]):  # sub-pixel crossing of the half level, per column
                p = prof[:, c]
                k = np.flatnonzero(np.sign(p[:-1]) != np.sign(p[1:]))
                if k.size:
                    j = k[0] if sgn < 0 else k[-1]
                    cols.append(j + p[j] / (p[j] - p[j + 1]))
            pos.append(float(np.median(cols)))
        shifts[name] = np.array(pos) - pos[0]
    idx, th = shifts["index"], -shifts["thumb"]  # both positive = towards the middle line
    peak = sc.params.compression_px * sc.s
    for d in (idx, th):
        assert np.all(np.diff(d) > 0), d
        assert 0.4 * peak < d[-1] < 1.2 * peak, (d, peak)  # a few px at 1080p at peak
        assert d[-1] - d[-2] < 0.5 * (d[2] - d[0])  # saturating: smaller steps at high force


def test_preshifted_background_matches_warping_the_frame() -> None:
    """The fast path (background pre-shifted on a grid) looks like warping the whole frame."""
    params = replace(SceneParams(), vibration_px=0.6)
    sc = Scene(params, QUIET, seed=4, size=(320, 180))
    assert sc._shift_bank is not None
    t = frame_times_s(5)
    tl = build_timeline(sc.params, sc.camera, seed=4, t_video_s=t,
                        force_of_video_time=_const_force(4.0), led_on_s=None, led_off_s=None)
    fast = [sc.render(tl, i).astype(float) for i in range(5)]
    sc._shift_bank = None
    slow = [sc.render(tl, i).astype(float) for i in range(5)]
    for a, b in zip(fast, slow, strict=True):
        inner = (slice(4, -4), slice(4, -4))
        assert np.mean(np.abs(a[inner] - b[inner])) < 1.0


def test_scene_overrides_from_the_command_line() -> None:
    p = SceneParams().with_overrides(["compression_px=2", "flicker-depth=0", "vary_by_seed=no"])
    assert p.compression_px == 2.0 and p.flicker_depth == 0.0 and p.vary_by_seed is False
    assert SceneParams().with_overrides([]) == SceneParams()
    with pytest.raises(UsageError, match="NAME=VALUE"):
        SceneParams().with_overrides(["no_such=1"])
    with pytest.raises(UsageError, match="float"):
        SceneParams().with_overrides(["tremor_px=lots"])
    with pytest.raises(UsageError, match=">= 0"):
        SceneParams().with_overrides(["tremor_px=-1"])
