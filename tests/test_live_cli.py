"""`rig live` on a synthetic session's video: the causal path frame by frame equals `rig
predict`'s causal column; real time with --realtime; its LSL outlet; a camera stream that
dies mid-run; clear errors.

One module-scoped fixture builds a 10 s 640x360 session, its episode and a small causal
model (ridge, 3 EM iterations), about a minute on 2 cores.
"""

from __future__ import annotations

import csv
import os
import shutil
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from helpers.benchmarks import load_benchmark
from helpers.processes import kill_running

from rig.cli import run

RIG = Path(sys.executable).parent / "rig"
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict[str, Path]:
    calibrate_memory = load_benchmark("bench_estimators").calibrate_memory

    from dataset.build import build_episode
    from dataset.split import SplitConfig, make_split
    from rig.sim.session import simulate_session

    d = tmp_path_factory.mktemp("live")
    s = d / "s1"
    simulate_session(s, duration_s=10.0, seed=1, resolution=(640, 360), camera_lead_s=1.0)
    cal = calibrate_memory(1, d / "cal1.json")
    ep = d / "ep1.h5"
    build_episode(s / "recording.h5", s / "video.mov", cal, ep)
    split = d / "split.json"
    make_split([ep], SplitConfig(test_seconds=3.0, guard_seconds=0.5, seed=0)).save(split)
    model = d / "model"
    rc = run(["train", str(split), "-o", str(model), "--models", "ridge", "--em-iter", "3",
              "--filter", "causal"])
    assert rc == 0
    return {"dir": d, "video": s / "video.mov", "model": model, "split": split}


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _col(rows: list[dict[str, str]], key: str) -> np.ndarray:
    return np.array([float(r[key]) if r[key] != "" else np.nan for r in rows])


@pytest.mark.slow
def test_live_file_equals_predict_causal_column(trained, tmp_path, capsys) -> None:
    """Every frame of the video through `rig live --camera FILE` (no --realtime: nothing
    dropped) gives the CSV of `rig predict`'s causal fused column, frame for frame."""
    pred, live = tmp_path / "pred.csv", tmp_path / "live.csv"
    assert run(["predict", str(trained["model"]), "--video", str(trained["video"]),
                "-o", str(pred)]) == 0
    overlay = tmp_path / "overlay.mp4"
    rc = run(["live", str(trained["model"]), "--camera", str(trained["video"]), "-o", str(live),
              "--overlay", str(overlay)])
    err = capsys.readouterr().err
    assert rc == 0, err
    p, q = _rows(pred), _rows(live)
    assert len(p) == len(q) > 600
    assert [int(r["frame"]) for r in q] == list(range(len(p)))
    for key in ("fused_N", "spatial_N", "stacked_N", "temporal_dN"):
        a, b = _col(p, key), _col(q, key)
        assert np.array_equal(np.isnan(a), np.isnan(b)), key
        np.testing.assert_allclose(b[np.isfinite(b)], a[np.isfinite(a)], rtol=2e-5, atol=2e-6,
                                   err_msg=key)
    assert np.isfinite(_col(q, "fused_N")).mean() > 0.9
    assert "0 dropped" in err
    import cv2

    cap = cv2.VideoCapture(str(overlay))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == len(q)
    cap.release()
    # never overwrites
    assert run(["live", str(trained["model"]), "--camera", str(trained["video"]),
                "-o", str(live)]) == 2
    assert "exists" in capsys.readouterr().err


@pytest.mark.slow
def test_live_realtime_drops_instead_of_lagging(trained, tmp_path, capsys) -> None:
    """--realtime plays the file at its frame rate (59.94 fps, 640x360). Checked whatever the
    machine's load: every frame of the file is estimated or counted as dropped, the run
    lasts the file's duration, the printed frame rate is the one of the CSV, and latency
    (scheduled presentation to estimate) does not build up: the last third's median stays
    below twice the first third's largest plus a few frame periods (a queue would grow it by
    the whole backlog, seconds here). Whether the machine keeps up (the file's rate, latency
    below 2 frame periods) is printed; benchmarks/bench_live.py measures it, docs/results.md
    logs it. With no frame dropped the CSV must be predict's causal column."""
    live = tmp_path / "live.csv"
    t0 = time.monotonic()
    rc = run(["live", str(trained["model"]), "--camera", str(trained["video"]), "--realtime",
              "-o", str(live), "--json"])
    wall = time.monotonic() - t0
    out = capsys.readouterr()
    assert rc == 0, out.err
    import json

    summary = json.loads(out.out)
    rows = _rows(live)
    lat = _col(rows, "latency_ms")
    frames = [int(r["frame"]) for r in rows]
    period_ms = 1e3 / summary["source_fps"]
    import cv2

    cap = cv2.VideoCapture(str(trained["video"]))
    n_file = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.release()
    keeps_up = summary["fps"] >= 0.95 * summary["source_fps"] and (
        np.percentile(lat, 95) < 2 * period_ms)
    print(f"live --realtime 640x360: {summary['frames']} of {n_file} frames estimated at "
          f"{summary['fps']:.2f} fps (file {summary['source_fps']:.3f}), {summary['dropped']} "
          f"dropped, latency median {np.median(lat):.1f} ms, p95 "
          f"{np.percentile(lat, 95):.1f} ms, max {lat.max():.1f} ms (2 periods "
          f"{2 * period_ms:.1f} ms); keeps up with the file: {'yes' if keeps_up else 'no'}")
    assert f"{summary['fps']:.1f} fps" in out.err  # the printed figure is the summary's
    assert len(rows) == summary["frames"]
    assert frames == sorted(frames) and len(set(frames)) == len(frames)
    assert abs(summary["frames"] + summary["dropped"] - n_file) <= 1
    duration_s = n_file / summary["source_fps"]
    assert wall < duration_s + 60  # real time plus start-up and the last frame's work
    k = len(lat) // 3
    if k >= 3:
        early, late = np.median(lat[:k]), np.median(lat[-k:])
        assert late < 2 * np.max(lat[:k]) + 4 * period_ms, (early, late)
    if summary["dropped"] == 0:
        pred = tmp_path / "pred.csv"
        assert run(["predict", str(trained["model"]), "--video", str(trained["video"]),
                    "-o", str(pred)]) == 0
        a, b = _col(_rows(pred), "fused_N"), _col(rows, "fused_N")
        assert np.array_equal(np.isnan(a), np.isnan(b))
        np.testing.assert_allclose(b[np.isfinite(b)], a[np.isfinite(a)], rtol=2e-5, atol=2e-6)


def test_live_refuses_bad_input(trained, tmp_path, capsys) -> None:
    m = str(trained["model"])
    assert run(["live", m, "--camera", str(tmp_path / "nope.mov")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert run(["live", str(tmp_path), "--camera", str(trained["video"])]) == 2
    assert "not a model directory" in capsys.readouterr().err
    offline = tmp_path / "offline"
    shutil.copytree(trained["model"], offline)
    man = offline / "manifest.json"
    man.write_text(man.read_text().replace('"mode": "causal"', '"mode": "zero_phase"'))
    assert run(["live", str(offline), "--camera", str(trained["video"])]) == 2
    assert "--filter causal" in capsys.readouterr().err


def test_live_warns_about_a_different_camera(trained, tmp_path, capsys) -> None:
    """A 320x180 copy of the video at 30 fps: size and frame rate are warned about first."""
    small = tmp_path / "small.mp4"
    subprocess.run(["ffmpeg", "-loglevel", "error", "-i", str(trained["video"]), "-t", "1",
                    "-vf", "scale=320:180", "-r", "30", str(small)], check=True)
    rc = run(["live", str(trained["model"]), "--camera", str(small), "--max-frames", "5"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "320x180 but the model was trained on 640x360" in err
    assert "30.000 fps but the training videos at 59.94 fps" in err


@pytest.mark.slow
def test_live_lsl_and_a_camera_stream_that_dies(trained, tmp_path) -> None:
    """`rig live --lsl` on a TCP stream served by ffmpeg: an inlet sees 3 channels at the
    stream's rate, stamped with the capture times; killing ffmpeg ends rig live with a clear
    message (exit 1) and the CSV keeps every row estimated before."""
    import pylsl

    port = 20000 + os.getpid() % 20000
    url = f"tcp://127.0.0.1:{port}"
    ff = subprocess.Popen(
        ["ffmpeg", "-loglevel", "error", "-re", "-stream_loop", "-1", "-i",
         str(trained["video"]), "-c", "copy", "-f", "mpegts", f"{url}?listen=1"],
        stdin=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    name = f"gripforce-live-{os.getpid()}"
    out = tmp_path / "live.csv"
    live = None
    try:
        time.sleep(1.0)
        live = subprocess.Popen(
            [str(RIG), "live", str(trained["model"]), "--camera", url, "-o", str(out), "--lsl",
             "--lsl-name", name, "--stall", "3"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        found = []
        deadline = time.monotonic() + 180  # start-up on a loaded machine
        while not found and time.monotonic() < deadline and live.poll() is None:
            found = pylsl.resolve_byprop("name", name, 1, 0.5)
        assert found, live.communicate(timeout=30)[1] if live.poll() is not None else "no stream"
        inlet = pylsl.StreamInlet(found[0], max_buflen=60, processing_flags=0)
        inlet.open_stream(timeout=10.0)
        info = inlet.info(timeout=5.0)
        assert info.channel_count() == 3 and info.type() == "Force"
        assert info.nominal_srate() == pytest.approx(60000 / 1001, rel=1e-3)
        chans = [c.findtext("label") for c in ET.fromstring(info.as_xml()).find("desc/channels")]
        assert chans == ["spatial", "temporal", "fused"]
        samples, stamps, arrived = [], [], []
        t_end = time.monotonic() + 4.0
        while time.monotonic() < t_end:
            chunk, ts = inlet.pull_chunk(timeout=0.2)
            samples += chunk
            stamps += ts
            arrived += [pylsl.local_clock()] * len(ts)
        ff.kill()
        ff.wait(timeout=10)
        _, err = live.communicate(timeout=60)
    finally:
        kill_running(ff, live)
    assert live.returncode == 1, err
    assert "stopped delivering frames" in err or "no frame from the camera" in err
    assert "Traceback" not in err
    ts = np.asarray(stamps)
    assert len(ts) >= 3  # a loaded machine estimates a few frames/s, an idle one ~20-30
    assert np.all(np.diff(ts) > 0)
    lag = np.asarray(arrived) - ts  # capture time stamps: before arrival, not long before
    print(f"live --lsl: {len(ts)} samples in 4 s, arrival - stamp median "
          f"{np.median(lag) * 1e3:.1f} ms")
    assert np.all(lag > 0) and np.median(lag) < 0.5
    rows = _rows(out)
    assert len(rows) >= len(ts)
    # what the inlet got is what the CSV shows (float32 on the wire, 6 digits in the CSV)
    fused, csv_fused = np.asarray(samples)[:, 2], _col(rows, "fused_N")
    assert np.isnan(fused).sum() <= np.isnan(csv_fused).sum()
    for v in fused[np.isfinite(fused)]:
        assert np.min(np.abs(csv_fused[np.isfinite(csv_fused)] - v)) <= 1e-4 * max(1.0, abs(v))


@pytest.mark.slow
def test_live_ctrl_c_ends_cleanly(trained, tmp_path) -> None:
    """SIGINT (Ctrl-C) mid-run: exit 0, the summary printed, the CSV closed with its rows."""
    out = tmp_path / "live.csv"
    p = subprocess.Popen([str(RIG), "live", str(trained["model"]), "--camera",
                          str(trained["video"]), "--realtime", "-o", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and p.poll() is None:
            if out.exists() and len(out.read_text().splitlines()) > 3:
                break
            time.sleep(0.2)
        assert p.poll() is None, p.communicate()[1]
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0, err
    assert "frames estimated" in err and "Traceback" not in err
    rows = _rows(out)
    assert len(rows) >= 1 and all(r["frame"] != "" for r in rows)
