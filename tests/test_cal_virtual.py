"""Calibration through the real command path: VirtualFirmware (speed 0) + rig.device.Rig.

The prompt callback applies each load on the virtual rig (VirtualFirmware.set_force), the
session streams and settles through Rig, and the curve is checked on loads that were not
used in the fit, measured the same way. The hobbyist conversion's error is printed side by
side (also in benchmarks/bench_calibration.py --rig).
"""

from __future__ import annotations

import numpy as np
import pytest

from dataset.calibration import counts_to_newtons, hobbyist_counts_to_newtons
from dataset.errors import CalibrationError
from dataset.settling import SettleCriterion
from rig.calibrate import PromptRequest, SessionConfig, calibrate_port, measure, run_session
from rig.device import Rig
from rig.sim.firmware import VirtualFirmware
from rig.sim.fsr import FSRParams, FSRSensor

TEST_LOADS = (0.7, 1.5, 3.0, 7.0, 12.0)
SETTLE = SettleCriterion(window_s=1.5, max_wait_s=20.0)


def _prompt(fw, log=None):
    def prompt(req: PromptRequest) -> None:
        if log is not None:
            log.append(req.message)
        f = [0.0, 0.0]
        f[0 if req.sensor == "left" else 1] = req.load_N
        fw.set_force(*f)

    return prompt


def _calibrate_and_test(params, seed):
    left = FSRSensor(params, seed=seed)
    right = FSRSensor(params, seed=seed + 100)
    with VirtualFirmware(speed=0, seed=seed, fsr_left=left, fsr_right=right) as fw, \
            Rig.open(fw.port) as rig:
        res = run_session(rig, SessionConfig(settle=SETTLE), prompt=_prompt(fw))
        counts = []
        for load in (0.0, *TEST_LOADS):  # from rest, going up
            fw.set_force(load, 0.0)
            counts.append(measure(rig, sensor="left", load_N=load, direction="up",
                                  settle=SETTLE).point.counts_mean)
    return res.calibration.curve("left"), np.array(counts[1:])


def _report(capsys, title, curve, c):
    loads = np.array(TEST_LOADS)
    f, flags = counts_to_newtons(c, curve)
    hob = hobbyist_counts_to_newtons(c)
    fs = curve.full_scale_N
    with capsys.disabled():
        print(f"\n[cal] {title}: model {curve.model}, full scale {fs:g} N")
        print("[cal]   load N   calibrated N (err %FS)   hobbyist N (err %FS)")
        for v, a, b in zip(loads, f, hob, strict=True):
            print(f"[cal]   {v:6.2f}   {a:8.3f} ({100 * (a - v) / fs:+6.2f}%)      "
                  f"{b:8.3f} ({100 * (b - v) / fs:+6.1f}%)")
        print(f"[cal]   max |err|: calibrated {100 * np.max(np.abs(f - loads)) / fs:.2f}% FS, "
              f"hobbyist {100 * np.max(np.abs(hob - loads)) / fs:.1f}% FS")
    return f - loads, flags, hob - loads


def test_virtual_rig_ideal_fsr_within_1pct_full_scale(capsys):
    params = FSRParams(hysteresis=0.0, creep=0.0)
    curve, c = _calibrate_and_test(params, seed=1)
    err, flags, err_hob = _report(capsys, "virtual rig, hysteresis+creep off", curve, c)
    assert np.max(np.abs(err)) <= 0.01 * curve.full_scale_N
    assert not flags.any()
    assert np.max(np.abs(err_hob)) > 5 * np.max(np.abs(err))  # the gain is real
    assert curve.info["hysteresis"]["max_fraction"] < 0.01


def test_virtual_rig_full_fsr_within_hysteresis_band(capsys):
    params = FSRParams()
    curve, c = _calibrate_and_test(params, seed=2)
    err, _, _ = _report(capsys, "virtual rig, full FSR model", curve, c)
    loads = np.array(TEST_LOADS)
    assert np.all(np.abs(err) <= params.hysteresis * loads + 0.005 * curve.full_scale_N)
    h = curve.info["hysteresis"]
    assert 0.5 * params.hysteresis <= h["max_fraction"] <= 2.0 * params.hysteresis
    assert all(p["settled"] for p in curve.info["points"])


def test_calibrate_port_refuses_a_disconnected_sensor(tmp_path):
    dead = FSRSensor(FSRParams(g_1N_S=1e-12, g_off_S=1e-12), seed=3)
    with VirtualFirmware(speed=0, fsr_right=dead, fsr_left=FSRSensor(seed=4)) as fw:
        log: list[str] = []
        cfg = SessionConfig(sensors=("right",), loads_N=(0.0, 1.0, 2.0, 5.0, 10.0),
                            down_pass=False, settle=SettleCriterion(window_s=0.5))
        with pytest.raises(CalibrationError, match="right sensor never responded"):
            calibrate_port(fw.port, cfg, prompt=_prompt(fw, log))
    assert log[1] == "place 1.00 N (102 g) on the right sensor, press Enter when it rests"


def test_device_lost_mid_session_is_reported_not_masked():
    from rig.errors import RigConnectionError

    with VirtualFirmware(speed=0, seed=5) as fw, Rig.open(fw.port) as rig:
        def prompt(req: PromptRequest) -> None:
            fw.set_force(req.load_N, 0.0)
            if req.index == 3:
                fw.disconnect()

        with pytest.raises(RigConnectionError):
            run_session(rig, SessionConfig(settle=SettleCriterion(window_s=0.5)), prompt=prompt)


class _SteppingFirmware(VirtualFirmware):
    """A rig that applies the next load itself at every `start` (what --yes is for)."""

    def __init__(self, loads, **kw):
        super().__init__(**kw)
        self._loads = list(loads)

    def _begin_stream(self, now, led_ms, session_id=None):
        self.set_force(self._loads.pop(0) if self._loads else 0.0, 0.0)
        super()._begin_stream(now, led_ms, session_id)


def test_cli_scripted_session_on_the_virtual_rig(tmp_path, capsys):
    import json

    from dataset.calibration import Calibration
    from rig.cli import run

    loads = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0, 15.0)
    steps = list(loads) + list(reversed(loads[:-1]))
    params = FSRParams(hysteresis=0.0, creep=0.0)
    left = FSRSensor(params, seed=8)
    out = tmp_path / "cal.json"
    with _SteppingFirmware(steps, speed=0, seed=8, fsr_left=left) as fw:
        rc = run(["calibrate", "--port", fw.port, "--sensor", "left", "--loads",
                  ",".join(f"{v:g}" for v in loads), "--yes", "--settle-s", "0.5",
                  "--sensor-id", "FSR-X", "-o", str(out), "--json"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "[1/13] remove every load from the left sensor" in cap.err
    assert "[5/13] place 5.00 N (510 g) on the left sensor" in cap.err
    assert json.loads(cap.out)["sensors"]["left"]["model"] in ("power_law", "pchip_loglog")
    cal = Calibration.load(out)
    curve = cal.curve("left", sensor_id="FSR-X")
    assert cal.source["port"] == fw.port and "fw=" in cal.source["firmware"]
    test = np.array([0.8, 3.0, 7.0, 12.0])
    f, _ = counts_to_newtons(left.ideal_counts(test), curve)
    assert np.max(np.abs(f - test)) <= 0.01 * 15


def test_cli_interactive_waits_for_enter(tmp_path, capsys, monkeypatch):
    import io

    from rig.cli import run

    loads = (0.0, 1.0, 2.0, 5.0, 10.0)
    params = FSRParams(hysteresis=0.0, creep=0.0)
    # one Enter per step (5 up, 4 down), then stdin ends
    monkeypatch.setattr("sys.stdin", io.StringIO("\n" * 9))
    with _SteppingFirmware(list(loads) + list(reversed(loads[:-1])), speed=0,
                           fsr_left=FSRSensor(params, seed=9)) as fw:
        rc = run(["calibrate", "--port", fw.port, "--loads", "0,1,2,5,10", "--settle-s", "0.5",
                  "-o", str(tmp_path / "a.json")])
    assert rc == 0, capsys.readouterr().err
    # stdin closed before the session ends: a clear refusal, no file
    monkeypatch.setattr("sys.stdin", io.StringIO("\n" * 3))
    with _SteppingFirmware(list(loads), speed=0, fsr_left=FSRSensor(params, seed=9)) as fw:
        rc = run(["calibrate", "--port", fw.port, "--loads", "0,1,2,5,10", "--settle-s", "0.5",
                  "-o", str(tmp_path / "b.json")])
    assert rc == 2 and "stdin closed" in capsys.readouterr().err
    assert not (tmp_path / "b.json").exists()


def test_fit_from_a_recording_made_by_the_recorder(tmp_path, capsys):
    """rig record on the virtual rig (a staircase profile), then rig calibrate fit."""
    from dataset.calibration import Calibration
    from rig.cli import run
    from rig.recorder import RecordConfig, record
    from rig.sim.profiles import TabulatedProfile

    loads = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0, 15.0)
    seq = list(loads) + list(reversed(loads[:-1]))
    hold_s, move_s, lead_s = 3.0, 0.5, 2.0
    t_knots, f_knots, windows = [0.0], [0.0], []
    t = lead_s
    for v in seq:
        t_knots += [t + move_s, t + move_s + hold_s]
        f_knots += [v, v]
        windows.append((t + move_s + 0.1, t + move_s + hold_s - 0.1, v))
        t += move_s + hold_s
    f = np.array(f_knots)
    profile = TabulatedProfile(np.array(t_knots), np.stack([f, 0.5 * f], axis=1))
    params = FSRParams(hysteresis=0.0, creep=0.0)
    left = FSRSensor(params, seed=12)
    rec = tmp_path / "steps.h5"
    with VirtualFirmware(profile, speed=0, seed=12, fsr_left=left) as fw:
        res = record(RecordConfig(port=fw.port, output=rec, duration_s=t + 0.5))
        t0 = float(fw.truth.t_true_s[0])  # true time of the first recorded sample
    assert res.ok
    table = tmp_path / "loads.csv"
    table.write_text("t_start_s,t_end_s,load_N\n" + "".join(
        f"{a - t0:.3f},{b - t0:.3f},{v}\n" for a, b, v in windows))
    out = tmp_path / "cal.json"
    rc = run(["calibrate", "fit", str(rec), "--loads", str(table), "--settle-s", "1", "-o",
              str(out)])
    assert rc == 0, capsys.readouterr().err
    curve = Calibration.load(out).curve("left")
    test = np.array([0.8, 3.0, 7.0, 12.0])
    force, _ = counts_to_newtons(left.ideal_counts(test), curve)
    assert np.max(np.abs(force - test)) <= 0.01 * 15
    assert all(p["settled"] for p in curve.info["points"])
