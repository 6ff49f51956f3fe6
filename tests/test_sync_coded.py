"""The coded LED sync: the schedule, mark matching, the robust fit, and whole builds of a
rig.sim.session session (real firmware protocol, real recorder, rendered H.264 video) including
partial videos, a mismatched recording and ``--recordings DIR``.

Accuracy figures are measured by benchmarks/bench_sync.py; the bounds here are loose ones
that a broken aligner would not meet.
"""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from dataset.build import build_episode
from dataset.errors import SyncError
from dataset.led import find_led_marks
from dataset.recording import Recording
from dataset.sync import fit_coded, match_marks, residual_steps
from dataset.synccode import (
    GAP_MIN_MS,
    MARK_MS,
    MIN_MARK_TICKS,
    led_flags_for_ticks,
    mark_schedule_ticks,
    xorshift32,
)

T = 1001 / 60000
E = 1 / 120


def test_xorshift32_reference_values() -> None:
    # Marsaglia's example generator with seed 2463534242
    x = 2463534242
    out = []
    for _ in range(3):
        x = xorshift32(x)
        out.append(x)
    assert out == [723471715, 2497366906, 2064144800]


@pytest.mark.parametrize(("period_us", "led_ms"), [(10_000, 100_000), (4000, 30_000),
                                                   (100_000, 60_000), (1000, 10_000)])
def test_schedule_shape(period_us: int, led_ms: int) -> None:
    m = mark_schedule_ticks(123456789, period_us, led_ms)
    assert m.shape[0] >= (led_ms - 3000) / 2200
    dark_ms = (m[:, 1] - m[:, 0]) * period_us / 1000
    assert np.all(m[:, 1] - m[:, 0] >= MIN_MARK_TICKS)
    assert np.all(dark_ms >= MARK_MS[0] - period_us / 1000)  # ends rounded up to a tick
    assert np.all(dark_ms <= max(MARK_MS[-1] + period_us / 1000, MIN_MARK_TICKS * period_us / 1000))
    light_ms = (m[1:, 0] - m[:-1, 1]) * period_us / 1000
    assert np.all(light_ms >= GAP_MIN_MS - MIN_MARK_TICKS * period_us / 1000)
    assert m[0, 0] * period_us >= 2_500_000 - period_us
    assert m[-1, 1] * period_us <= led_ms * 1000 - 500_000
    flags = led_flags_for_ticks(led_ms * 1000 // period_us, 123456789, period_us, led_ms)
    assert (~flags).sum() == (m[:, 1] - m[:, 0]).sum()
    # a different session, a different schedule
    assert not np.array_equal(m[:5], mark_schedule_ticks(123456790, period_us, led_ms)[:5])


def _rec_marks_s(session_id: int) -> np.ndarray:
    return mark_schedule_ticks(session_id, 10_000, 100_000) * 0.01 + 3.0


def test_match_marks_partial_drifting_and_missing() -> None:
    rec = _rec_marks_s(42)
    scale, off = 1 + 480e-6, 17.25
    v = off + scale * rec[20:40]  # a 25 s stretch from the middle
    v = np.delete(v, [3, 11], axis=0)  # two marks not seen
    v += np.random.default_rng(0).normal(0, 2e-3, v.shape)
    m = match_marks(v, rec)
    assert m.accepted() and m.score == 18
    want = np.delete(np.arange(20, 40), [3, 11])
    np.testing.assert_array_equal(m.pairs[:, 1], want)
    # another session's schedule does not line up
    other = match_marks(v, _rec_marks_s(43))
    assert not other.accepted() and other.score <= 6


def _trace(dark_s: np.ndarray, on_s: float, off_s: float, n: int, seed: int = 1):
    """A brightness trace of an LED with marks, exposures [t, t + E], noise."""
    from rig.sim.camera import exposure_overlap

    t = np.arange(n) * T
    lit = exposure_overlap(t, E, on_s, off_s)
    for d0, d1 in dark_s:
        lit -= exposure_overlap(t, E, d0, d1)
    rng = np.random.default_rng(seed)
    return t, 40 + 150 * lit + rng.normal(0, 0.4, n)


def test_marks_timed_and_fitted_on_a_synthetic_trace() -> None:
    sid = 7
    ticks = mark_schedule_ticks(sid, 10_000, 60_000)
    scale, off = 1 - 350e-6, 2.0  # video s = off + scale * mcu s
    t0_mcu_us = 1_000_000
    rec_us = t0_mcu_us + ticks * 10_000
    dark_v = off + scale * rec_us * 1e-6
    on_v, off_v = off + scale * 1.0, off + scale * 61.0
    t, b = _trace(dark_v, on_v, off_v, int(64 / T))
    marks = find_led_marks(b, t, E)
    assert marks.marks_video_s.shape == dark_v.shape
    err = marks.marks_video_s - dark_v
    gap = np.array([marks.edges[i].in_gap for i in marks.mark_edges.ravel()]).reshape(err.shape)
    assert np.abs(err[~gap]).max() < 0.5e-3  # inside an exposure: a small fraction of E
    assert np.abs(err[gap]).max() <= (T - E) / 2 + 1e-3  # in a gap: its middle
    assert [e.role for e in marks.edges if e.role != "mark"] == ["start", "end"]
    s = fit_coded(video_edges=marks, rec_marks_mcu_us=rec_us, on_mcu_us=t0_mcu_us,
                  off_mcu_us=t0_mcu_us + 60_000_000, led_ms=60_000, frame_period_s=T,
                  session_id=sid)
    assert s.sync_mode == "coded" and s.n_edges == 2 * len(ticks) + 2
    assert abs(s.drift_ppm - (scale - 1) * 1e6) < 3
    t_mcu = np.linspace(0, 62, 50) * 1e6
    assert np.abs(s.mcu_to_video_s(t_mcu) - (off + scale * t_mcu * 1e-6)).max() < 0.3e-3
    assert not s.residual_steps
    # a wrong session is refused with a clear message
    with pytest.raises(SyncError, match="does not match the recording"):
        fit_coded(video_edges=marks, rec_marks_mcu_us=t0_mcu_us
                  + mark_schedule_ticks(8, 10_000, 60_000) * 10_000,
                  on_mcu_us=t0_mcu_us, off_mcu_us=None, led_ms=60_000, frame_period_s=T,
                  session_id=8)


def test_a_dropped_frame_shows_as_a_step() -> None:
    t = np.arange(80) * 0.7
    r = np.where(t > 30.0, T, 0.0) + np.random.default_rng(2).normal(0, 2e-4, t.size)
    steps = residual_steps(t, r, min_step_s=0.4 * T)
    assert len(steps) == 1
    where, step = steps[0]
    assert 29.0 < where < 31.5 and abs(step - T) < 1e-3


def test_a_dropped_frame_in_a_trace_is_reported_and_the_larger_side_fitted() -> None:
    """A video that lost a frame at 20 s of 60: every later frame comes one period early.
    The fit starts from the line most edges agree with (not a compromise tilted across the
    step), reports the step and follows the larger side."""
    sid = 7
    ticks = mark_schedule_ticks(sid, 10_000, 60_000)
    scale, off = 1 - 350e-6, 2.0
    t0_mcu_us = 1_000_000
    rec_us = t0_mcu_us + ticks * 10_000
    dark_v = off + scale * rec_us * 1e-6
    t, b = _trace(dark_v, off + scale * 1.0, off + scale * 61.0, int(64 / T))
    drop = int(20.0 / T)
    b, t = np.delete(b, drop), t[:-1]
    marks = find_led_marks(b, t, E)
    s = fit_coded(video_edges=marks, rec_marks_mcu_us=rec_us, on_mcu_us=t0_mcu_us,
                  off_mcu_us=t0_mcu_us + 60_000_000, led_ms=60_000, frame_period_s=T,
                  session_id=sid)
    assert len(s.residual_steps) == 1
    where, step = s.residual_steps[0]
    assert 19.0 < where < 21.5 and abs(abs(step) - T) < 1e-3
    assert abs(s.drift_ppm - (scale - 1) * 1e6) < 3
    # after the drop (the larger side): labels right to a fraction of a millisecond against
    # the video's frames, which come one period early there
    t_mcu = np.linspace(22.0, 58.0, 30) * 1e6
    assert np.abs(s.mcu_to_video_s(t_mcu) - (off - T + scale * t_mcu * 1e-6)).max() < 0.3e-3
    assert any("dropped or duplicated" in w for w in s.warnings)


# ------------------------------------------------------------------ whole builds on a session

session = pytest.importorskip("rig.sim.session")

DUR_S = 45.0


@pytest.fixture(scope="module")
def coded(tmp_path_factory):
    d = tmp_path_factory.mktemp("coded")
    res = session.simulate_session(d / "s", duration_s=DUR_S, seed=21, resolution=(320, 180),
                                   camera_lead_s=2.0)
    with h5py.File(res.truth_path, "r") as f:
        truth = dict(f.attrs)
        truth["end_v"] = float(f["mcu/t_video_s"][-1])
    return d, res, truth


def _map_err_ms(sync, truth, n_frames: int, first: int = 0) -> float:
    t_v = (first + np.arange(n_frames)) * T
    off, scale = float(truth["video_from_mcu_offset_s"]), float(truth["video_from_mcu_scale"])
    t_mcu_us = (t_v - off) / scale * 1e6
    return float(np.abs(sync.offset_s + first * T + sync.scale * t_mcu_us * 1e-6 - t_v).max()
                 * 1e3)


@pytest.mark.slow
def test_full_and_partial_videos(coded) -> None:
    d, res, truth = coded
    rec = Recording.open(res.recording_path)
    assert rec.sync_mode == "coded" and rec.led_schedule_mismatches().size == 0
    r = build_episode(res.recording_path, res.video_path, None, d / "full.h5", raw=True)
    assert r.sync.sync_mode == "coded" and r.sync.n_rejected <= 2
    assert r.sync.marks_matched == (0, len(rec.mark_ticks) - 1)
    assert _map_err_ms(r.sync, truth, r.n_frames) < 1.0
    # 45 s at 320x180 (a small, noisy LED): far looser than the 100 s 640x360 benchmark
    assert abs(r.sync.drift_ppm - (truth["video_from_mcu_scale"] - 1) * 1e6) < 40
    # valid wherever the recording covers the frame: dark marks do not invalidate
    with h5py.File(r.out, "r") as f:
        valid = f["frames/valid"][()]
    t_v = np.arange(r.n_frames) * T
    inside = (t_v >= truth["led_on_video_s"] + 0.05) & (t_v + E <= truth["end_v"] - 0.05)
    assert valid[inside].mean() > 0.99 and not valid[t_v + E > truth["end_v"] + 0.02].any()
    on = float(truth["led_on_video_s"])
    end = truth["end_v"]
    n = r.n_frames
    late = int(np.ceil((on + 15.0) / T))
    early = int((end - 15.0) / T)
    mid = int(((on + end) / 2 - 7.5) / T)
    for name, first, count in (("late", late, n - late), ("early", 0, early),
                               ("mid", mid, int(15.0 / T))):
        v = d / f"{name}.mov"
        session.cut_video(res.video_path, v, first, count)
        rc = build_episode(res.recording_path, v, None, d / f"{name}.h5", raw=True)
        assert _map_err_ms(rc.sync, truth, rc.n_frames, first) < 2.0, name
        if name == "late":
            assert rc.sync.marks_matched[0] > 5
        if name == "early":
            assert rc.sync.marks_matched[1] < len(rec.mark_ticks) - 5


@pytest.mark.slow
def test_wrong_recording_refused_and_recordings_dir(coded, tmp_path, capsys) -> None:
    from rig.cli import run as cli_main
    from rig.recorder import RecordConfig, record
    from rig.sim.firmware import VirtualFirmware

    d, res, _ = coded
    recs = tmp_path / "recs"
    recs.mkdir()
    for name, sid, sync in (("other.h5", 99, "coded"), ("pulse.h5", 5, "pulse")):
        with VirtualFirmware(None, speed=0.0, led_ms=int(DUR_S * 1000)) as fw:
            record(RecordConfig(port=fw.port, output=recs / name, duration_s=DUR_S + 1,
                                led_ms=int(DUR_S * 1000), session_id=sid, sync=sync))
    with pytest.raises(SyncError, match="does not match the recording"):
        build_episode(recs / "other.h5", res.video_path, None, tmp_path / "bad.h5", raw=True)
    assert not (tmp_path / "bad.h5").exists()
    # the CLI: a one-line error and exit status 2
    code = cli_main(["dataset", "build", "--recording", str(recs / "other.h5"), "--video",
                     str(res.video_path), "--raw", "-o", str(tmp_path / "bad2.h5")])
    err = capsys.readouterr().err
    assert code == 2 and "does not match" in err and "Traceback" not in err
    (recs / "right.h5").write_bytes(res.recording_path.read_bytes())
    code = cli_main(["dataset", "build", "--recordings", str(recs), "--video",
                     str(res.video_path), "--raw", "-o", str(tmp_path / "ep.h5")])
    out = capsys.readouterr()
    assert code == 0, out.err
    assert "right.h5 matches the video's LED code" in out.out + out.err
    (recs / "right.h5").unlink()
    code = cli_main(["dataset", "build", "--recordings", str(recs), "--video",
                     str(res.video_path), "--raw", "-o", str(tmp_path / "ep3.h5")])
    assert code == 2 and "none of the 1 coded recordings" in capsys.readouterr().err
