"""The interactive session logic (rig.calibrate) against an in-memory rig stand-in.

The stand-in has the part of rig.device.Rig that a session uses (start/stop/read) and produces
samples from the virtual FSR model on a 100 Hz MCU clock; the end-to-end test through the real
command path (VirtualFirmware + Rig) is in test_cal_virtual.py.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from dataset.calibration import counts_to_newtons
from dataset.errors import CalibrationError, UsageError
from dataset.settling import SettleCriterion
from rig.calibrate import (
    PromptRequest,
    SessionConfig,
    parse_loads,
    prompt_message,
    run_session,
    sensors_from_option,
)
from rig.errors import RigTimeoutError
from rig.sim.fsr import FSRParams, FSRSensor, make_sensor_pair


class MemoryRig:
    """start/stop/read like rig.device.Rig; samples from FSR models at rate_hz."""

    def __init__(self, left, right, *, rate_hz=100, batch=20, t0_us=0, human_s=1.5):
        self.sensors = (left, right)
        self.force = [0.0, 0.0]
        self.dt_us = 1_000_000 // rate_hz
        self.t_us = t0_us
        self.batch = batch
        self.human_s = human_s
        self.streaming = False
        self.starts = 0
        self.silent = False

    def set_force(self, left_N, right_N):
        self.force = [left_N, right_N]

    def start(self, led_ms=None):
        assert not self.streaming
        self.streaming = True
        self.starts += 1

    def stop(self):
        self.streaming = False
        self.t_us += int(self.human_s * 1e6)  # time passes while weights are moved
        return {"samples": 0, "overflows": 0}

    def read(self, timeout_s=0.1, max_samples=None):
        if not self.streaming or self.silent:
            return []
        out = []
        for _ in range(self.batch):
            self.t_us += self.dt_us
            t_s = self.t_us * 1e-6
            c = [s.counts(f, t_s) for s, f in zip(self.sensors, self.force, strict=True)]
            out.append(SimpleNamespace(t_mcu_us=self.t_us & 0xFFFFFFFF, adc0=c[0], adc1=c[1]))
        return out


def _driver(rig, log):
    def prompt(req: PromptRequest) -> None:
        log.append(req)
        f = [0.0, 0.0]
        f[0 if req.sensor == "left" else 1] = req.load_N
        rig.set_force(*f)

    return prompt


FAST = SettleCriterion(window_s=1.0, max_wait_s=10.0)


def test_prompt_text():
    assert prompt_message("left", 2.0, "up") == (
        "place 2.00 N (204 g) on the left sensor, press Enter when it rests"
    )
    assert prompt_message("right", 0.0, "down").startswith("going back down: remove every load")


def test_loads_and_sensor_options():
    assert parse_loads("0, 0.5,1,2,5,10,15") == (0, 0.5, 1, 2, 5, 10, 15)
    assert parse_loads("0,51g,102g,204g,1kg")[1] == pytest.approx(0.5, rel=1e-3)
    with pytest.raises(UsageError, match="strictly increasing"):
        parse_loads("0,1,1,2,5")
    with pytest.raises(UsageError, match="not a force"):
        parse_loads("0,1,two,5,10")
    with pytest.raises(CalibrationError, match="too few loads"):
        parse_loads("0,5,10")
    assert sensors_from_option("both") == ("left", "right")
    with pytest.raises(UsageError, match="left, right or both"):
        sensors_from_option("middle")


def test_session_both_sensors_up_and_down(capsys):
    left, right = make_sensor_pair(4, hysteresis=0.0, creep=0.0)
    rig = MemoryRig(left, right, t0_us=2**32 - 3_000_000)  # the u32 MCU clock wraps mid-session
    log: list[PromptRequest] = []
    cfg = SessionConfig(sensors=("left", "right"), settle=FAST, sensor_ids={"right": "R-2"})
    res = run_session(rig, cfg, prompt=_driver(rig, log))
    steps = [(r.load_N, r.direction) for r in log if r.sensor == "left"]
    assert steps == [(v, "up") for v in cfg.loads_N] + [
        (v, "down") for v in (10.0, 5.0, 2.0, 1.0, 0.5, 0.0)
    ]
    assert [r.index for r in log] == list(range(1, 27)) and log[0].total == 26
    assert rig.starts == 26 and not rig.streaming
    cal = res.calibration
    assert set(cal.sensors) == {"left", "right"} and cal.curve("right").sensor_id == "R-2"
    for name, sensor in (("left", left), ("right", right)):
        ms = res.measurements[name]
        assert all(m.point.settled for m in ms)
        # the settled window is what was asked for (1 s at 100 Hz)
        assert all(95 <= m.point.n_samples <= 101 for m in ms)
        test = np.array([0.8, 3.0, 7.0, 12.0])
        f, flags = counts_to_newtons(sensor.ideal_counts(test), cal.curve(name))
        assert np.max(np.abs(f - test)) < 0.01 * 15, (name, f - test)
        assert not flags.any()
    assert cal.source["method"] == "interactive"


def test_session_waits_longer_for_a_creeping_sensor():
    p = FSRParams(hysteresis=0.0, creep=0.5, creep_tau_s=0.3, noise_counts=0.3)
    s = FSRSensor(p, seed=1)
    rig = MemoryRig(s, FSRSensor(p, seed=2), human_s=0.0)
    cfg = SessionConfig(loads_N=(0.0, 0.5, 1.0, 2.0, 5.0), down_pass=False,
                        settle=SettleCriterion(window_s=1.0, max_drift_fraction=0.002,
                                               max_drift_counts=0.5, max_wait_s=20.0))
    res = run_session(rig, cfg, prompt=_driver(rig, []))
    times = [m.point.settle_time_s for m in res.measurements["left"]]
    # 0 N settles at once; under load the reading creeps, the session waits for it
    assert times[0] < 0.5
    assert max(times[1:]) > 2.0


def test_a_dead_sensor_is_refused():
    left, _ = make_sensor_pair(0, hysteresis=0.0, creep=0.0)
    dead = FSRSensor(FSRParams(g_1N_S=1e-12, g_off_S=1e-12, noise_counts=0.3), seed=9)
    rig = MemoryRig(left, dead)
    cfg = SessionConfig(sensors=("right",), settle=FAST, down_pass=False)
    with pytest.raises(CalibrationError, match="right sensor never responded"):
        run_session(rig, cfg, prompt=_driver(rig, []))


def test_a_silent_rig_times_out_with_a_message():
    left, right = make_sensor_pair(0)
    rig = MemoryRig(left, right)
    rig.silent = True
    cfg = SessionConfig(settle=FAST, no_data_timeout_s=0.3)
    with pytest.raises(RigTimeoutError, match="no samples from the rig"):
        run_session(rig, cfg, prompt=_driver(rig, []))
    assert not rig.streaming  # stopped in finally
