"""`rig calibrate fit | reference | show` and the CLI's refusals, through rig.cli.run.

Recordings are written in tmp_path with dataset.recording.RecordingWriter from the virtual FSR
model (a staircase of loads for `fit`, a smooth load-cell trace for `reference`).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from dataset.calibration import Calibration, counts_to_newtons
from dataset.recording import RecordingWriter
from rig.cli import run
from rig.sim.fsr import make_sensor_pair

LOADS = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0, 15.0)
HOLD_S = 4.0
MOVE_S = 1.0


def _write(path, force_N, t_s, sensors):
    """force_N: (N, 2) left/right; writes a recording sampled at the times t_s (100 Hz)."""
    c = np.stack([s.counts_series(force_N[:, i], t_s) for i, s in enumerate(sensors)], axis=1)
    n = t_s.size
    t_us = 5_000_000 + np.round(t_s * 1e6).astype(np.int64)
    with RecordingWriter(path, attrs={"rate_hz": 100}) as w:
        w.append(np.arange(n) & 0xFFFF, t_us & 0xFFFFFFFF, c, np.ones(n, dtype=int),
                 np.arange(n, dtype=np.int64) * 10_000_000)
    return c


def _staircase(loads=LOADS):
    """Up and down through the loads on the left sensor, twice as much on the right."""
    seq = list(loads) + list(reversed(loads[:-1]))
    rows, segs = [], []
    t0 = 0.0
    for load in seq:
        segs.append((t0, t0 + MOVE_S + HOLD_S, load))
        rows.append((t0 + MOVE_S + 0.2, t0 + MOVE_S + HOLD_S - 0.1, load))
        t0 += MOVE_S + HOLD_S
    t = np.arange(0.0, t0, 0.01)
    f = np.zeros(t.size)
    prev = 0.0
    for a, _b, load in segs:  # linear move over MOVE_S, then hold
        m = (t >= a) & (t < a + MOVE_S)
        f[m] = prev + (load - prev) * (t[m] - a) / MOVE_S
        h = (t >= a + MOVE_S) & (t < a + MOVE_S + HOLD_S)
        f[h] = load
        prev = load
    return t, np.stack([f, 0.5 * f], axis=1), rows


@pytest.fixture(scope="module")
def steps(tmp_path_factory):
    d = tmp_path_factory.mktemp("steps")
    sensors = make_sensor_pair(7, hysteresis=0.0, creep=0.0)
    t, f, rows = _staircase()
    _write(d / "steps.h5", f, t, sensors)
    table = d / "loads.csv"
    lines = ["# loads on the left sensor; right got half", "t_start_s,t_end_s,load_N,sensor"]
    lines += [f"{a:.2f},{b:.2f},{v},left" for a, b, v in rows]
    lines += [f"{a:.2f},{b:.2f},{v / 2},right" for a, b, v in rows]
    table.write_text("\n".join(lines) + "\n")
    return d, sensors


def test_fit_from_recording_and_loads_table(steps, tmp_path, capsys):
    d, sensors = steps
    out = tmp_path / "cal.json"
    rc = run(["calibrate", "fit", str(d / "steps.h5"), "--loads", str(d / "loads.csv"),
              "--sensor", "both", "--sensor-id", "left=L1", "--sensor-id", "right=R1",
              "-o", str(out), "--json"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    summary = json.loads(cap.out)
    assert set(summary["sensors"]) == {"left", "right"}
    assert "wrote" in cap.err and "leave-one-load-out" in cap.err
    cal = Calibration.load(out)
    assert cal.curve("left", sensor_id="L1").range_N == (0.5, 15.0)
    assert cal.curve("right").range_N == (0.25, 7.5)
    assert cal.source["method"] == "recording"
    for name, s, fs in (("left", sensors[0], 15.0), ("right", sensors[1], 7.5)):
        test = np.array([0.8, 3.0, 7.0]) * fs / 15
        f, _ = counts_to_newtons(s.ideal_counts(test), cal.curve(name))
        assert np.max(np.abs(f - test)) < 0.01 * fs
    # never clobbers
    rc = run(["calibrate", "fit", str(d / "steps.h5"), "--loads", str(d / "loads.csv"),
              "-o", str(out)])
    assert rc == 2 and "already exists" in capsys.readouterr().err
    # show
    assert run(["calibrate", "show", str(out)]) == 0
    shown = capsys.readouterr().out
    assert "left: id=L1" in shown and "right: id=R1" in shown


def test_fit_refuses_a_sensor_that_never_responds(tmp_path, capsys):
    left, right = make_sensor_pair(3, hysteresis=0.0, creep=0.0)
    t, f, rows = _staircase()
    f[:, 1] = 0.0  # the right FSR is not connected
    _write(tmp_path / "s.h5", f, t, (left, right))
    table = tmp_path / "l.csv"
    table.write_text("t_start_s,t_end_s,load_N\n" + "".join(f"{a},{b},{v}\n" for a, b, v in rows))
    rc = run(["calibrate", "fit", str(tmp_path / "s.h5"), "--loads", str(table), "--sensor",
              "right", "-o", str(tmp_path / "c.json")])
    err = capsys.readouterr().err
    assert rc == 2 and "error: the right sensor never responded" in err
    assert not (tmp_path / "c.json").exists()


def test_fit_refuses_bad_inputs(tmp_path, steps, capsys):
    d, _ = steps
    bad = tmp_path / "bad.csv"
    bad.write_text("start,end,load\n1,2,3\n")
    rc = run(["calibrate", "fit", str(d / "steps.h5"), "--loads", str(bad), "-o",
              str(tmp_path / "c.json")])
    assert rc == 2 and "missing column(s) load_N, t_end_s, t_start_s" in capsys.readouterr().err
    only_left = tmp_path / "left.csv"
    only_left.write_text("t_start_s,t_end_s,load_N,sensor\n1.2,4.9,0,left\n")
    rc = run(["calibrate", "fit", str(d / "steps.h5"), "--loads", str(only_left), "--sensor",
              "right", "-o", str(tmp_path / "c.json")])
    assert rc == 2 and "no rows for the right sensor" in capsys.readouterr().err
    rc = run(["calibrate", "fit", str(bad), "--loads", str(d / "loads.csv"), "-o",
              str(tmp_path / "c.json")])
    assert rc == 2 and "not a gripforce recording" in capsys.readouterr().err
    few = tmp_path / "few.csv"
    few.write_text("t_start_s,t_end_s,load_N\n1.2,4.9,0\n6.2,9.9,0.5\n11.2,14.9,1\n")
    rc = run(["calibrate", "fit", str(d / "steps.h5"), "--loads", str(few), "-o",
              str(tmp_path / "c.json")])
    assert rc == 2 and "too few loads" in capsys.readouterr().err


def test_interactive_needs_port_and_output(capsys):
    assert run(["calibrate", "-o", "x.json"]) == 2
    assert "error: --port is required" in capsys.readouterr().err
    assert run(["calibrate", "--port", "/dev/null-nothing"]) == 2
    assert "-o/--output is required" in capsys.readouterr().err


def _clenches(t, seed):
    """A smooth random grip between rest and ~15 N (knots every 1.5 s, monotone PCHIP)."""
    from scipy.interpolate import PchipInterpolator

    rng = np.random.default_rng(seed)
    tk = np.arange(t[0] - 1.5, t[-1] + 3.0, 1.5)
    fk = rng.uniform(0.0, 15.0, tk.size)
    fk[rng.random(tk.size) < 0.25] = 0.0
    return np.clip(PchipInterpolator(tk, fk)(t), 0.0, None)


def test_reference_mode(tmp_path, capsys):
    left, right = make_sensor_pair(11, hysteresis=0.0, creep=0.0)
    t = np.arange(0.0, 60.0, 0.01)
    f = _clenches(t, seed=2)
    _write(tmp_path / "r.h5", np.stack([f, f * 0], axis=1), t, (left, right))
    lag = 12.345  # the load cell started logging 12.345 s before the recording
    t_ref = np.arange(0.0, 75.0, 0.01)
    f_ref = np.interp(t_ref - lag, t, f) + np.random.default_rng(0).normal(0, 0.01, t_ref.size)
    ref = tmp_path / "ref.csv"
    ref.write_text("t_s,force_N\n" + "".join(f"{a:.3f},{b:.4f}\n" for a, b in zip(t_ref, f_ref,
                                                                                   strict=True)))
    out = tmp_path / "cal.json"
    rc = run(["calibrate", "reference", str(tmp_path / "r.h5"), "--reference", str(ref),
              "--sensor", "left", "-o", str(out)])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "reference aligned: lag +12.34" in cap.err
    cal = Calibration.load(out)
    assert cal.source["lag_s"] == pytest.approx(lag, abs=0.02)
    test = np.array([1.0, 4.0, 8.0, 12.0])
    force, _ = counts_to_newtons(left.ideal_counts(test), cal.curve("left"))
    assert np.max(np.abs(force - test)) < 0.01 * 15
    with pytest.raises(Exception, match="no curve for the right sensor"):
        cal.curve("right")
