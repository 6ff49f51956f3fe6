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
def test_live_and_predict_blank_the_frames_without_a_hand(trained, tmp_path, capsys) -> None:
    """Frames in which no stream finds the hand (here blacked out) have no estimate in
    either path: the filter steps on through them, but its prediction alone is not
    written, by `rig live` as by `rig predict`."""
    import cv2

    cap = cv2.VideoCapture(str(trained["video"]))
    fps = cap.get(cv2.CAP_PROP_FPS)
    video = tmp_path / "gaps.mp4"
    out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), fps, (640, 360))
    dark = set(range(300, 310)) | {450}
    k = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        out.write(np.zeros_like(frame) if k in dark else frame)
        k += 1
    cap.release()
    out.release()
    pred, live = tmp_path / "pred.csv", tmp_path / "live.csv"
    assert run(["predict", str(trained["model"]), "--video", str(video), "-o", str(pred)]) == 0
    assert run(["live", str(trained["model"]), "--camera", str(video), "-o", str(live)]) == 0
    capsys.readouterr()
    p, q = _rows(pred), _rows(live)
    assert len(p) == len(q) == k
    for key in ("fused_N", "spatial_N", "stacked_N", "temporal_dN"):
        a, b = _col(p, key), _col(q, key)
        assert np.isnan(b[sorted(dark)]).all(), key
        assert np.array_equal(np.isnan(a), np.isnan(b)), key
        np.testing.assert_allclose(b[np.isfinite(b)], a[np.isfinite(a)], rtol=2e-5, atol=2e-6,
                                   err_msg=key)
    assert np.isfinite(_col(q, "fused_N")[320:440]).all()  # the filter picked up again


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


#: frames dropped in the gap test: two before the first force estimate, then gaps of 5, 1
#: and 12 frames (12 is what a loaded machine drops at 59.94 fps), and every other frame
GAPS = (10, 11, *range(100, 105), 150, *range(200, 212), 250, 252, 254)


def _gap_run(model, frames, n: int) -> tuple[list, list, dict]:
    """The first ``n`` frames with ``GAPS`` left out, pushed with their indices: estimates,
    the featurizer's rows, and the Kalman covariances (frame -> (predicted, updated))."""
    from estimators.live import CausalPredictor

    pred = CausalPredictor(model, 60000 / 1001)
    feats: list = []
    push = pred.featurizer.push
    pred.featurizer.push = lambda img: feats.append(push(img)) or feats[-1]
    ests, cov = [], {}
    for i in range(n):
        img = next(frames)
        if i in GAPS:
            continue
        ests.append(pred.push(img, i))
        if pred.kalman_covariance is not None:
            cov[i] = pred.kalman_covariance
    return ests, feats, cov


def _episode_with_failed_frames(feats: list, seen: list[int], n: int, fps: float):
    """An EpisodeData of ``n`` frames: the featurizer's rows at ``seen``, and rows in which
    no stream found anything at the others (what ``rig predict`` has for a failed frame)."""
    from estimators.features import RawFeatures
    from estimators.train import EpisodeData

    sp0, tf0, _, _, g0, _, cm0 = feats[0]
    raw = RawFeatures(
        spatial_fine=np.zeros((n, sp0.size), np.int64),
        temporal_fine=np.zeros((n, tf0.size), np.int64),
        ok_spatial=np.zeros(n, bool), ok_temporal=np.zeros(n, bool),
        geometry=np.full((n, g0.size), np.nan), reason=np.full(n, 9, np.uint8),
        colour_map=None if cm0 is None else np.full((n, cm0.size), np.nan, np.float32),
    )
    for i, (sp, tf, ok_s, ok_t, geom, reason, cm) in zip(seen, feats, strict=True):
        raw.spatial_fine[i], raw.temporal_fine[i] = sp, tf
        raw.ok_spatial[i], raw.ok_temporal[i], raw.geometry[i] = ok_s, ok_t, geom
        raw.reason[i] = reason
        if cm is not None:
            raw.colour_map[i] = cm
    return EpisodeData(name="gaps", fps=fps, raw=raw, force_mean_N=np.full(n, np.nan),
                       dforce_raw_N=np.full(n, np.nan), usable=np.zeros(n, bool), train=[],
                       test=[(0, n)])


@pytest.mark.slow
def test_live_dropped_frames_reach_the_filters(trained) -> None:
    """Frames left out of the video (pushed with their indices) are frames in which no
    stream found anything: (1) the Kalman estimate equals the causal filter run over all
    frames with the dropped ones as missing observations, and its predicted variance grows
    over each gap; (2) every estimate equals the batch path's (``predict_episode``, what
    `rig predict` runs) on the same features with failed rows at the dropped frames; (3) the
    frame after a gap has no temporal observation (a new flow pair), the next one has."""
    from estimators.features import read_video_frames
    from estimators.fusion import F, _first_force, _initial_state, kalman_filter
    from estimators.train import ForceModel

    model = ForceModel.load(trained["model"])
    frames, fps, _ = read_video_frames(trained["video"])
    n = 300
    ests, feats, cov = _gap_run(model, iter(frames), n)
    seen = [e.frame for e in ests]
    assert seen == [i for i in range(n) if i not in GAPS]
    assert [e.dropped_before for e in ests if e.dropped_before] == [2, 5, 1, 12, 1, 1, 1]

    def full(key: str) -> np.ndarray:
        out = np.full(n, np.nan)
        out[seen] = [getattr(e, key) for e in ests]
        return out

    # (1) the filter over every frame, the dropped ones NaN rows (explicit missing)
    fu = model.fusion
    f_in = full("spatial_N" if model.config.kalman_input == "spatial" else "stacked_N")
    z = np.column_stack([f_in, full("temporal_dN")])
    res = kalman_filter(z, fu.Q_, fu.R_, *_initial_state(z, fu.R_, fu.diffuse_var))
    ref = res.x_filt[:, 0].copy()
    ref[: _first_force(z)] = np.nan
    ref = np.maximum(ref, 0.0) if model.spatial.y_range_[0] >= 0 else ref
    got = full("fused_N")
    assert np.array_equal(np.isnan(got[seen]), np.isnan(ref[seen]))
    ok = np.isfinite(got)
    assert ok.sum() > 200 and _first_force(z) < 100
    np.testing.assert_allclose(got[ok], ref[ok], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(full("fused_dN")[ok], res.x_filt[ok, 1], rtol=1e-9, atol=1e-9)
    # without the missing rows (the gaps ignored) the filter gives other numbers: the check
    # above tells the two apart
    zc = z[seen]
    naive = kalman_filter(zc, fu.Q_, fu.R_, *_initial_state(zc, fu.R_, fu.diffuse_var))
    after = [seen.index(g) for g in (105, 151, 212)]
    assert np.all(np.abs(naive.x_filt[after, 1] - res.x_filt[[105, 151, 212], 1]) > 1e-6)
    for a, b in ((100, 105), (150, 151), (200, 212)):
        v = res.P_pred[a - 1 : b + 1, 0, 0]
        assert np.all(np.diff(v[1:]) > 0), (a, v)  # grows at every dropped frame
        P_pred, _ = cov[b]
        np.testing.assert_allclose(P_pred, res.P_pred[b], rtol=1e-9)
        # b - a + 1 steps of the process model from the last frame seen, not one
        P, one = cov[a - 1][1], None
        for _ in range(b - a + 1):
            P = F @ P @ F.T + fu.Q_
            one = P if one is None else one
        np.testing.assert_allclose(P_pred, P, rtol=1e-9)
        assert P_pred[0, 0] > one[0, 0] * (1 + 1e-6)
    # (2) the batch path on the same features, the dropped frames failed
    ep = _episode_with_failed_frames(feats, seen, n, fps)
    batch = model.predict_episode(ep, [(0, n)])
    for key in ("spatial_N", "stacked_N", "temporal_dN", "fused_N", "fused_dN"):
        a, b = batch[key][seen], full(key)[seen]
        if key == "fused_dN":  # live gives it from the first force estimate on
            a, b = a[ok[seen]], b[ok[seen]]
        assert np.array_equal(np.isnan(a), np.isnan(b)), key
        np.testing.assert_allclose(b[np.isfinite(b)], a[np.isfinite(a)], rtol=1e-9,
                                   atol=1e-9, err_msg=key)
    # (3) no flow across a gap: the frame after one has no temporal observation
    by_frame = {e.frame: e for e in ests}
    for g in (105, 151, 212, 251, 253, 255):
        assert not by_frame[g].ok_temporal and np.isnan(by_frame[g].temporal_dN), g
    for g in (106, 152, 213, 256):
        assert by_frame[g].ok_temporal, g
    print(f"gaps: predicted force variance at the frame after 12 dropped "
          f"{cov[212][0][0, 0]:.4g} N^2, at an ordinary frame (230) "
          f"{cov[230][0][0, 0]:.4g} N^2; max |live - batch| fused "
          f"{np.nanmax(np.abs(batch['fused_N'][seen] - got[seen])):.2g} N")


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
