"""Whole synthetic sessions: video decodes right, truth agrees with the real recording."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from dataset.errors import UsageError
from rig.sim.camera import probe_video
from rig.sim.session import parse_resolution, plan_session, simulate_session

SIZE = (320, 180)
DUR_S = 2.0
LEAD_S = 41 * 1001 / 60000 + 0.4 / 120  # the LED lights 40 % into frame 41


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("sess") / "s"
    res = simulate_session(out, duration_s=DUR_S, seed=5, resolution=SIZE,
                           camera_lead_s=LEAD_S, preview=True)
    return out, res


def _read_all(path: Path) -> tuple[list[np.ndarray], list[float]]:
    cap = cv2.VideoCapture(str(path))
    frames, pos = [], []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
        pos.append(cap.get(cv2.CAP_PROP_POS_MSEC))
    cap.release()
    return frames, pos


@pytest.mark.slow
def test_video_decodes_at_stated_rate_and_count(session) -> None:
    out, res = session
    fps, n, w, h = probe_video(out / "video.mov")
    assert fps == pytest.approx(60000 / 1001, abs=1e-6)
    assert (w, h) == SIZE
    frames, pos_ms = _read_all(out / "video.mov")
    assert n == res.n_frames == len(frames)
    # every frame's presentation time is n * 1001/60 ms
    np.testing.assert_allclose(pos_ms[:50], np.arange(50) * 1001 / 60, atol=0.01)
    with h5py.File(out / "truth.h5") as t:
        np.testing.assert_allclose(t["frames/t_video_s"][:], np.arange(n) * 1001 / 60000)
        assert t["frames/force_N"].shape == (n, 2)
    assert (out / "contact-sheet.png").is_file()


def test_truth_agrees_with_recording_sample_by_sample(session) -> None:
    out, res = session
    with h5py.File(out / "recording.h5") as r, h5py.File(out / "truth.h5") as t:
        assert t.attrs["schema"] == "gripforce.truth" and t.attrs["schema_version"] == 1
        assert r.attrs["schema"] == "gripforce.recording"
        n = r["fsr/t_mcu_us"].shape[0]
        assert n == t["mcu/t_mcu_us"].shape[0] == res.n_samples
        assert n >= int((DUR_S + 1.0) * 100) - 1
        np.testing.assert_array_equal(r["fsr/t_mcu_us"][:], t["mcu/t_mcu_us"][:])
        np.testing.assert_array_equal(r["fsr/adc"][:], t["mcu/counts"][:])
        np.testing.assert_array_equal(r["fsr/seq"][:], t["mcu/seq"][:] % 65536)
        np.testing.assert_array_equal(r["fsr/led"][:], t["mcu/led"][:])
        # the clock relation maps the LED edges seen by the MCU onto the video's
        off, sc = t.attrs["video_from_mcu_offset_s"], t.attrs["video_from_mcu_scale"]
        t_mcu = t["mcu/t_mcu_us"][:]
        led = t["mcu/led"][:]
        assert off + sc * t_mcu[0] * 1e-6 == pytest.approx(t.attrs["led_on_video_s"], abs=1e-9)
        assert t.attrs["led_on_video_s"] == pytest.approx(LEAD_S, abs=1e-9)
        first_off = t_mcu[np.flatnonzero(~led)[0]]
        assert off + sc * first_off * 1e-6 >= t.attrs["led_off_video_s"] - 1e-9
        assert sc == pytest.approx(1 / (1 + t.attrs["mcu_clock_ppm"] * 1e-6))
        # true force at the frames follows the same profile as the MCU samples
        tv_mcu = t["mcu/t_video_s"][:]
        f_frames = t["frames/force_N"][:]
        tv_f = t["frames/t_video_s"][:] + t["frames"].attrs["exposure_s"] / 2
        interp = np.interp(tv_f, tv_mcu, t["mcu/force_N"][:, 0])
        inside = (tv_f > tv_mcu[0] + 0.05) & (tv_f < tv_mcu[-1] - 0.05)
        assert np.max(np.abs(interp[inside] - f_frames[inside, 0])) < 0.35


def test_led_edges_in_decoded_video_match_exposure_overlap(session) -> None:
    out, _ = session
    frames, _ = _read_all(out / "video.mov")
    with h5py.File(out / "truth.h5") as t:
        led = t["frames/led"][:]
        lx, ly = t.attrs["led_px"]
    r = 3
    roi = np.array([f[int(ly) - r:int(ly) + r + 1, int(lx) - r:int(lx) + r + 1, 1].mean()
                    for f in frames])
    on, off = roi[led > 0.999].mean(), roi[led < 0.001].mean()
    assert on - off > 60
    level = (roi - off) / (on - off)
    partial = np.flatnonzero((led > 0.05) & (led < 0.95))
    assert partial.size >= 1
    for i in partial:  # the switching frames: brightness in proportion to the overlap
        assert level[i] == pytest.approx(led[i], abs=0.15), (i, led[i], level[i])
    assert np.all(np.abs(level[led < 0.001]) < 0.1)


def test_deterministic_by_seed(session, tmp_path) -> None:
    out, res = session
    res2 = simulate_session(tmp_path / "again", duration_s=DUR_S, seed=5, resolution=SIZE,
                            camera_lead_s=LEAD_S)
    a, _ = _read_all(out / "video.mov")
    b, _ = _read_all(res2.video_path)
    assert len(a) == len(b)
    for i in (0, len(a) // 2, len(a) - 1):
        np.testing.assert_array_equal(a[i], b[i])
    with h5py.File(out / "truth.h5") as t1, h5py.File(res2.truth_path) as t2:
        np.testing.assert_array_equal(t1["frames/force_N"][:], t2["frames/force_N"][:])
        np.testing.assert_array_equal(t1["mcu/force_N"][:], t2["mcu/force_N"][:])
        np.testing.assert_array_equal(t1["mcu/counts"][:], t2["mcu/counts"][:])
    p1, p2 = plan_session(5, 100.0), plan_session(6, 100.0)
    assert p1 == plan_session(5, 100.0) and p1 != p2
    assert 1.0 <= p1.camera_lead_s <= 10.0


def test_refuses_to_clobber_and_bad_resolution(session) -> None:
    out, _ = session
    with pytest.raises(UsageError, match="exist already"):
        simulate_session(out, duration_s=1.0, resolution=SIZE)
    with pytest.raises(UsageError, match="resolution"):
        parse_resolution("640*360")
    assert parse_resolution("1920x1080") == (1920, 1080)


def test_cli_session_command(tmp_path) -> None:
    from rig.cli.simulate_session import add_session_command

    app = typer.Typer()
    group = typer.Typer()
    add_session_command(group)
    app.add_typer(group, name="simulate")
    out = tmp_path / "cli"
    result = CliRunner().invoke(app, ["simulate", "session", "-o", str(out), "--duration", "1",
                                      "--seed", "3", "--resolution", "320x180", "--json",
                                      "--scene", "compression_px=2.5"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout[result.stdout.index("{"):])
    assert doc["n_frames"] > 60 and Path(doc["video_path"]).is_file()
    with h5py.File(doc["truth_path"]) as t:
        assert json.loads(t.attrs["scene_params"])["compression_px"] == 2.5
    bad = CliRunner().invoke(app, ["simulate", "session", "-o", str(tmp_path / "x"),
                                   "--resolution", "big"])
    assert bad.exit_code != 0


def test_register_adds_session_to_the_simulate_group() -> None:
    from rig.cli import hw
    from rig.cli import simulate_session as mod

    app = typer.Typer()
    hw.register(app)
    mod.register(app)
    result = CliRunner().invoke(app, ["simulate", "session", "--help"])
    assert result.exit_code == 0, result.output
    assert "contact-sheet.png" in result.output and "--resolution" in result.output
