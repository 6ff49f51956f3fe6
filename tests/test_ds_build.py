"""rig dataset build / inspect / split end to end on small synthetic sessions, and bad inputs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from dataset.build import build_episode
from dataset.episode import Episode
from dataset.errors import FormatError
from dataset.split import Split
from rig.cli import run
from rig.sim.minisession import make_session, write_calibration

E_FULL = 1001 / 60000


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    d = tmp_path_factory.mktemp("ds_session")
    return make_session(d / "s", seed=3, ppm=-320, camera_early_s=1.7, led_ms=5000,
                        size=(192, 108), exposure_s=E_FULL)


@pytest.fixture(scope="module")
def episode(session, tmp_path_factory):
    out = tmp_path_factory.mktemp("ds_ep") / "ep.h5"
    res = build_episode(session.recording, session.video, session.calibration, out,
                        exposure_s=E_FULL)
    return res


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    err = [ln for ln in err if ln.strip()]
    assert len(err) == 1, err
    assert err[0].startswith("error: ")
    return err[0]


def test_build_recovers_edges_and_labels(session, episode) -> None:
    s, r = session, episode
    assert r.auto_roi
    x, y, w, h = r.roi.as_tuple()
    assert x <= int(192 * 0.8) < x + w and y <= int(108 * 0.2) < y + h
    assert abs(r.sync.led_on_video_s - s.led_on_video_s) < 0.002
    assert abs(r.sync.led_off_video_s - s.led_off_video_s) < 0.002
    ep = Episode.open(r.out)
    assert len(ep) == s.t_frames_s.size
    assert np.allclose(ep.t_video_s, s.t_frames_s, atol=1e-6)
    v = ep.valid
    assert v.sum() > 0.5 * len(ep)
    assert not v[ep.t_video_s < s.led_on_video_s].any()
    err = np.abs(ep.force_N[v] - s.force_frames_N[v])
    assert err.max() < 0.01 * 15.0 + 0.1  # quantisation of the ADC at low force included
    assert ep.label_units == "N" and ep.calibration is not None
    raw = ep.raw()
    assert raw["adc"].shape[1] == 2 and raw["t_mcu_us"].dtype == np.int64
    ep.verify_video()
    ep.verify_content()


def test_iter_frames_matches_times(session, episode) -> None:
    ep = Episode.open(episode.out)
    got = [i for i, _ in ep.iter_frames(0, 5)]
    assert got == [0, 1, 2, 3, 4]
    got = [(i, f.shape) for i, f in ep.iter_frames(100, 103)]
    assert [i for i, _ in got] == [100, 101, 102] and got[0][1] == (108, 192, 3)
    # The LED is lit in the frames after the on edge.
    k = ep.sync["led_on_frame"]
    _, fr = next(ep.iter_frames(k + 2, k + 3))
    x, y, w, h = ep.led["roi"]
    _, fr0 = next(ep.iter_frames(k - 3, k - 2))
    assert fr[y : y + h, x : x + w, 1].mean() > fr0[y : y + h, x : x + w, 1].mean() + 30


def test_cli_build_inspect_split(session, tmp_path, capsys) -> None:
    out = tmp_path / "ep.h5"
    code = run(["dataset", "build", "--recording", str(session.recording), "--video",
                str(session.video), "--calibration", str(session.calibration), "-o", str(out),
                "--exposure-ms", str(E_FULL * 1e3), "--json"])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    d = json.loads(cap.out)
    assert d["sync"]["mode"] == "offset+drift" and d["n_frames"] > 300
    assert run(["dataset", "inspect", str(out), "--json", "--plot", str(tmp_path / "p.png")]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["n_valid"] > 0 and d["force_mean_range"][1] > 1.0
    assert (tmp_path / "p.png").stat().st_size > 10_000
    assert run(["dataset", "inspect", str(out)]) == 0
    assert "offset+drift" in capsys.readouterr().out
    # A raw build from the same inputs, then a split over both.
    raw = tmp_path / "raw.h5"
    assert run(["dataset", "build", "-r", str(session.recording), "-v", str(session.video),
                "-o", str(raw), "--raw", "--led-roi", ",".join(map(str, session.led_roi)),
                "--exposure-ms", str(E_FULL * 1e3)]) == 0
    ep = Episode.open(raw)
    assert ep.label_units == "adc_counts" and np.nanmax(ep.force_N) > 100
    capsys.readouterr()
    split = tmp_path / "split.json"
    assert run(["dataset", "split", str(out), str(raw), "-o", str(split), "--test-seconds",
                "1.5", "--guard-seconds", "0.2", "--seed", "4"]) == 0
    sp = Split.load(split)
    assert len(sp.episodes) == 2 and all(len(e.test) == 1 for e in sp.episodes)


def test_video_without_led(session, tmp_path, capsys) -> None:
    s2 = make_session(tmp_path / "noled", seed=4, led_ms=2000, camera_early_s=1.0,
                      with_led=False, size=(160, 96))
    code = run(["dataset", "build", "-r", str(s2.recording), "-v", str(s2.video), "-c",
                str(s2.calibration), "-o", str(tmp_path / "e.h5")])
    assert code == 2
    line = _one_error_line(capsys)
    assert "no LED found" in line and "searched the whole" in line and "--led-roi" in line


def test_recording_from_another_session(session, tmp_path, capsys) -> None:
    # Same scene, but the recording's LED stayed on 3 s (another session's led_ms).
    s2 = make_session(tmp_path / "other", seed=3, ppm=-320, camera_early_s=1.7, led_ms=3000,
                      size=(96, 64))
    code = run(["dataset", "build", "-r", str(s2.recording), "-v", str(session.video), "-c",
                str(session.calibration), "-o", str(tmp_path / "e.h5"),
                "--exposure-ms", str(E_FULL * 1e3)])
    assert code == 2
    assert "LED spacing inconsistent" in _one_error_line(capsys)


def test_truncated_recording(session, tmp_path, capsys) -> None:
    bad = tmp_path / "trunc.h5"
    data = session.recording.read_bytes()
    bad.write_bytes(data[: len(data) // 3])
    code = run(["dataset", "build", "-r", str(bad), "-v", str(session.video), "-c",
                str(session.calibration), "-o", str(tmp_path / "e.h5")])
    assert code == 2
    assert "trunc.h5" in _one_error_line(capsys)


def test_truncated_episode(episode, tmp_path, capsys) -> None:
    bad = tmp_path / "trunc_ep.h5"
    data = Path(episode.out).read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    assert run(["dataset", "inspect", str(bad)]) == 2
    assert "trunc_ep.h5" in _one_error_line(capsys)
    with pytest.raises(FormatError):
        Episode.open(bad)


def test_calibration_for_other_sensors(session, tmp_path, capsys) -> None:
    cal = write_calibration(tmp_path / "left_only.json", sensors=("left",))
    code = run(["dataset", "build", "-r", str(session.recording), "-v", str(session.video),
                "-c", str(cal), "-o", str(tmp_path / "e.h5")])
    assert code == 2
    assert "no curve for the right sensor" in _one_error_line(capsys)


def test_calibration_for_other_sensor_ids(session, tmp_path, capsys) -> None:
    rec = tmp_path / "rec_ids.h5"
    shutil.copy(session.recording, rec)
    with h5py.File(rec, "r+") as f:
        f.attrs["sensor_id_left"] = "FSR-A1"
        f.attrs["sensor_id_right"] = "FSR-A2"
    cal = write_calibration(tmp_path / "ids.json", ids={"left": "FSR-B7", "right": "FSR-B8"})
    code = run(["dataset", "build", "-r", str(rec), "-v", str(session.video), "-c", str(cal),
                "-o", str(tmp_path / "e.h5")])
    assert code == 2
    assert "sensor id" in _one_error_line(capsys)


def test_refuses_to_overwrite(episode, session, capsys) -> None:
    code = run(["dataset", "build", "-r", str(session.recording), "-v", str(session.video),
                "-c", str(session.calibration), "-o", str(episode.out)])
    assert code == 2
    assert "already exists" in _one_error_line(capsys)


def test_gap_in_recording_is_invalid_not_interpolated(tmp_path) -> None:
    s = make_session(tmp_path / "gap", seed=5, led_ms=3000, camera_early_s=1.0,
                     size=(160, 96), drop=(100, 130), exposure_s=E_FULL)
    r = build_episode(s.recording, s.video, s.calibration, tmp_path / "e.h5", exposure_s=E_FULL)
    ep = Episode.open(r.out)
    # Samples 100..129 are lost: 1.0 .. 1.3 s after the on edge (MCU clock ~ video clock).
    t_gap = s.led_on_video_s + np.array([1.0, 1.29])
    inside = (ep.t_video_s + E_FULL > t_gap[0] + 0.011) & (ep.t_video_s < t_gap[1] - 0.011)
    assert inside.sum() >= 15
    assert not ep.valid[inside].any() and np.isnan(ep.force_N[inside]).all()


def test_video_ending_before_led_off_gives_offset_only(tmp_path, capsys) -> None:
    s = make_session(tmp_path / "short", seed=8, ppm=400, led_ms=3000, camera_early_s=1.0,
                     tail_s=-1.0, size=(160, 96), exposure_s=E_FULL)
    out = tmp_path / "e.h5"
    code = run(["dataset", "build", "-r", str(s.recording), "-v", str(s.video), "-c",
                str(s.calibration), "-o", str(out), "--exposure-ms", str(E_FULL * 1e3)])
    assert code == 0
    assert "offset only" in capsys.readouterr().err
    ep = Episode.open(out)
    assert ep.sync["mode"] == "offset-only" and ep.sync["drift_ppm"] == 0.0
    assert abs(ep.sync["led_on_video_s"] - s.led_on_video_s) < 0.002
    assert "offset only" in ep.attrs["warnings"]


def test_led_roi_elsewhere_and_given(session, tmp_path, capsys) -> None:
    code = run(["dataset", "build", "-r", str(session.recording), "-v", str(session.video),
                "-c", str(session.calibration), "-o", str(tmp_path / "e.h5"),
                "--led-roi", "4,60,16,16"])
    assert code == 2
    line = _one_error_line(capsys)
    assert "no LED found in the LED region 4,60,16,16" in line
    r = build_episode(session.recording, session.video, session.calibration,
                      tmp_path / "given.h5", led_roi=",".join(map(str, session.led_roi)),
                      exposure_s=E_FULL)
    assert not r.auto_roi
    assert abs(r.sync.led_on_video_s - session.led_on_video_s) < 0.002


def test_search_gives_up_after_max_search_s(session) -> None:
    from dataset.errors import SyncError
    from dataset.led import FinderConfig, scan_video

    with pytest.raises(SyncError, match=r"no LED found in the first 1 s.*--led-roi"):
        scan_video(session.video, finder=FinderConfig(max_search_s=1.0))
