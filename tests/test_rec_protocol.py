"""Guided recording: `rig record --protocol` against `rig simulate --protocol` (a pseudo-terminal
served by the real console script), and the grip protocols themselves."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dataset.errors import FormatError, UsageError
from dataset.recording import Recording
from rig.cli import run
from rig.grip_protocol import (
    LEVELS_N,
    GripProtocol,
    ProtocolGuide,
    builtin_protocol,
    load_protocol,
)

RIG = Path(sys.executable).parent / "rig"


def short_protocol(path: Path) -> GripProtocol:
    """A 12 s protocol: rest, holds at 3 and 12 N, a rest between, written as CSV."""
    rows = [(0.0, 0.0, "rest"), (1.0, 0.0, "ramp to 12 N"), (1.8, 12.0, "hold 12 N"),
            (4.0, 12.0, "release"), (4.8, 0.0, "rest"), (6.0, 0.0, "ramp to 3 N"),
            (6.8, 3.0, "hold 3 N"), (9.0, 3.0, "release"), (9.8, 0.0, "rest"),
            (12.0, 0.0, "")]
    path.write_text("t_s,target_N,phase\n" + "".join(f"{t},{f},{n}\n" for t, f, n in rows))
    return GripProtocol.from_csv(path)


def test_record_follows_simulated_participant(tmp_path: Path, capsys) -> None:
    csv_path = tmp_path / "protocol.csv"
    proto = short_protocol(csv_path)
    with subprocess.Popen([str(RIG), "simulate", "--speed", "0", "--seed", "3", "--protocol",
                           str(csv_path)],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)
                          ) as proc:
        try:
            port = proc.stdout.readline().strip()  # type: ignore[union-attr]
            assert port.startswith("/dev/"), proc.stderr.read()  # type: ignore[union-attr]
            out = tmp_path / "guided.h5"
            rc = run(["record", "-p", port, "-o", str(out), "--protocol", str(csv_path)])
            assert rc == 0, capsys.readouterr().err
        finally:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=20)
    errs = capsys.readouterr().err
    assert "ended by duration" in errs  # the recording ends with the protocol (12 s)
    rec = Recording.open(out)
    assert rec.attrs["grip_protocol"] == "protocol"
    t0 = int(rec.t_mcu_us[0])
    t_s = (rec.t_mcu_us - t0) * 1e-6
    assert 11.9 < t_s[-1] <= 12.0
    ev = {k: [e for e in rec.events if e.kind == k]
          for k in ("protocol", "protocol_phase", "protocol_target")}
    assert len(ev["protocol"]) == 1
    assert [p[0] for p in ev["protocol"][0].detail["phases"]] == [ph.name for ph in proto.phases]
    # every phase change, at its start on the MCU clock, with its target
    phases = ev["protocol_phase"]
    assert [e.detail["phase"] for e in phases] == [ph.name for ph in proto.phases]
    for e, ph in zip(phases, proto.phases, strict=True):
        assert (e.t_mcu_us - t0) * 1e-6 == pytest.approx(ph.start_s, abs=1e-6)
        assert e.detail["target_N"] == pytest.approx(float(proto.target(ph.start_s)))
    # a target every 0.1 s over the whole protocol, equal to the protocol's
    tgt = ev["protocol_target"]
    tt = np.array([(e.t_mcu_us - t0) * 1e-6 for e in tgt])
    assert tt.size >= 120 and np.allclose(np.diff(tt), 0.1, atol=1e-5)
    np.testing.assert_allclose([e.detail["target_N"] for e in tgt], proto.target(tt), atol=1e-3)

    # the recorded force follows the targets (the simulated participant lags a little)
    adc = rec.adc.mean(axis=1).astype(float)

    def median_in(a: float, b: float) -> float:
        return float(np.median(adc[(t_s >= a) & (t_s < b)]))

    rest = [median_in(0.0, 0.9), median_in(5.2, 5.9), median_in(10.4, 11.6)]
    hold_12, hold_3 = median_in(2.5, 3.9), median_in(7.5, 8.9)
    # the FSR's divider compresses the top: 12 N reads well above 3 N, far less than 4x
    assert max(rest) < 0.2 * hold_3 and hold_3 + 80 < hold_12
    from scipy.stats import spearmanr

    target = proto.target(t_s)
    lags = range(0, 60)  # samples at 100 Hz
    corr = [spearmanr(target[: t_s.size - k], adc[k:])[0] for k in lags]
    best = int(np.argmax(corr))
    assert corr[best] > 0.9 and 0 < best < 50, (best, corr[best])  # follows, a little late


def test_protocol_csv_round_trip_and_errors(tmp_path: Path) -> None:
    p = builtin_protocol(seed=2, duration_s=60.0)
    path = p.to_csv(tmp_path / "b.csv")
    q = GripProtocol.from_csv(path)
    t = np.linspace(0, 60, 777)
    np.testing.assert_allclose(q.target(t), p.target(t), atol=1e-3)
    assert [ph.name for ph in q.phases] == [ph.name for ph in p.phases]
    with pytest.raises(UsageError, match="already exists"):
        p.to_csv(path)
    bad = tmp_path / "bad.csv"
    bad.write_text("time,force\n0,1\n")
    with pytest.raises(FormatError, match="t_s,target_N,phase"):
        GripProtocol.from_csv(bad)
    bad.write_text("t_s,target_N,phase\n0,1,rest\n1,x,hold\n")
    with pytest.raises(FormatError, match="line 3"):
        GripProtocol.from_csv(bad)
    with pytest.raises(UsageError, match="unknown protocol"):
        load_protocol("nonsense")
    with pytest.raises(UsageError, match="no such protocol file"):
        load_protocol(str(tmp_path / "missing.csv"))


def test_builtin_protocol_visits_every_level_in_every_third() -> None:
    for seed in (0, 1, 5):
        p = builtin_protocol(seed=seed, duration_s=100.0)
        assert p.duration_s == 100.0 and p.target(0.0) == 0.0 and p.target(100.0) == 0.0
        orders = []
        for k in range(3):  # the thirds of the session between its 1 s rests at both ends
            a, b = 1.0 + 98.0 * k / 3, 1.0 + 98.0 * (k + 1) / 3
            names = [ph.name for ph in p.phases if a - 0.01 <= ph.start_s < b - 0.01]
            for lv in LEVELS_N:
                assert f"hold {lv:g} N" in names, (seed, k, lv)
            assert {"slow cycles", "fast cycles", "rest"} <= set(names)
            orders.append([n for n in names if n.startswith("hold")])
        assert len({tuple(o) for o in orders}) > 1  # a seeded order, not one fixed sequence
    assert builtin_protocol(1).phases != builtin_protocol(2).phases


def test_guide_emits_phases_and_targets_once() -> None:
    p = builtin_protocol(seed=0, duration_s=30.0)
    g = ProtocolGuide(p)
    first = g.events(5.0)
    again = g.events(5.0)
    assert again == [] and first[0][0] in ("protocol_phase", "protocol_target")
    rest = g.events(31.0)
    targets = [e for e in first + rest if e[0] == "protocol_target"]
    assert len(targets) == 301  # 0.0 .. 30.0 s every 0.1 s
    assert len([e for e in first + rest if e[0] == "protocol_phase"]) == len(p.phases)
    st = g.status(12.3)
    assert st["target_N"] == pytest.approx(float(p.target(12.3)))
    assert st["phase"] == p.phase_at(12.3).name and g.status(40.0)["phase"] == "done"
