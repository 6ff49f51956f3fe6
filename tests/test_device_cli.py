"""`rig ports`, `rig info`, `rig simulate`, `rig demo` through rig.cli.run (and one subprocess)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import pytest

from rig.cli import run
from rig.device import Rig
from rig.sim.firmware import VirtualFirmware

Make = Callable[..., VirtualFirmware]
RIG = Path(sys.executable).parent / "rig"


def _fake_port(device: str, vid: int | None, desc: str) -> SimpleNamespace:
    hwid = f"USB VID:PID={vid:04X}:0043" if vid else "n/a"
    return SimpleNamespace(device=device, description=desc, hwid=hwid, vid=vid,
                           pid=0x43 if vid else None, serial_number=None)


def test_ports_lists_and_counts(monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    from serial.tools import list_ports

    fake = [_fake_port("/dev/ttyS0", None, "n/a"),
            _fake_port("/dev/ttyACM0", 0x2341, "Arduino Uno")]
    monkeypatch.setattr(list_ports, "comports", lambda: fake)
    assert run(["ports"]) == 0
    out, errs = capsys.readouterr()
    lines = out.splitlines()
    assert lines[0].startswith("* /dev/ttyACM0") and "Arduino Uno" in lines[0]
    assert lines[1].startswith("  /dev/ttyS0")
    assert "2 ports found" in errs
    assert run(["ports", "--json"]) == 0
    out, _ = capsys.readouterr()
    got = json.loads(out)
    assert [p["device"] for p in got] == ["/dev/ttyACM0", "/dev/ttyS0"]
    assert got[0]["likely_rig"] and not got[1]["likely_rig"]


def test_ports_none(monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    from serial.tools import list_ports

    monkeypatch.setattr(list_ports, "comports", lambda: [])
    assert run(["ports"]) == 0
    out, errs = capsys.readouterr()
    assert out == "" and "0 ports found" in errs and "rig simulate" in errs


def test_info_text_and_json(virtual_firmware: Make, capsys) -> None:
    fw = virtual_firmware()
    assert run(["info", "--port", fw.port]) == 0
    out, _ = capsys.readouterr()
    assert "firmware   1.1.0" in out and "protocol   2" in out and "pseudo-terminal" in out
    assert run(["info", "--port", fw.port, "--json"]) == 0
    out, _ = capsys.readouterr()
    d = json.loads(out)
    assert d["protocol_version"] == 2 and d["port"] == fw.port and d["fields"]["sim"] == "1"


def test_info_errors_are_one_line_exit_2(capsys) -> None:
    assert run(["info", "--port", "/dev/ttyNOPE3"]) == 2
    _, errs = capsys.readouterr()
    assert errs.strip() == "error: no such port '/dev/ttyNOPE3'. Run 'rig ports' to list ports"
    assert run(["info"]) == 2  # --port is required
    capsys.readouterr()
    assert run(["info", "--port", "x", "--timeout", "0"]) == 2
    _, errs = capsys.readouterr()
    assert "--timeout must be > 0" in errs


def test_info_no_answer_exit_1(capsys) -> None:
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        assert run(["info", "--port", os.ttyname(slave), "--timeout", "0.4"]) == 1
        _, errs = capsys.readouterr()
        assert errs.startswith("error: no answer from") and "rig flash" in errs
        assert len(errs.strip().splitlines()) == 1
    finally:
        os.close(master)
        os.close(slave)


def test_simulate_serves_for_duration(capsys) -> None:
    assert run(["simulate", "--duration", "0.3", "--speed", "0", "--seed", "4"]) == 0
    out, errs = capsys.readouterr()
    assert out.strip().startswith("/dev/") and "virtual rig on" in errs


@pytest.mark.parametrize(("args", "needle"), [
    (["--rate", "5"], "--rate must be 10..1000 Hz, got 5"),
    (["--speed", "-1"], "--speed must be >= 0"),
    (["--corrupt-rate", "2"], "--corrupt-rate must be 0..1"),
    (["--profile", "/nonexistent.csv"], "no such profile file"),
])
def test_simulate_bad_input(args: list[str], needle: str, capsys) -> None:
    assert run(["simulate", *args, "--duration", "0.1"]) == 2
    _, errs = capsys.readouterr()
    assert needle in errs and len(errs.strip().splitlines()) == 1


def test_simulate_subprocess_until_ctrl_c(tmp_path) -> None:
    """The real console script: prints the port, serves a Rig, exits 0 on SIGINT."""
    profile = tmp_path / "p.csv"
    profile.write_text("t_s,left_N,right_N\n0,0,0\n1,10,5\n2,0,0\n")
    # SIGINT as at a terminal: a shell starts background jobs with SIGINT ignored, and the
    # child would inherit that (e.g. `make test &`)
    with subprocess.Popen([str(RIG), "simulate", "--speed", "0", "--profile", str(profile)],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)
                          ) as proc:
        try:
            port = proc.stdout.readline().strip()  # type: ignore[union-attr]
            assert port.startswith("/dev/")
            with Rig.open(port) as rig:
                assert rig.info().is_virtual
                rig.start()
                assert rig.read(timeout_s=2.0)
                rig.stop()
            proc.send_signal(signal.SIGINT)
            rc = proc.wait(timeout=20)
            errs = proc.stderr.read()  # type: ignore[union-attr]
            assert rc == 0, errs
            assert "served" in errs
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def test_demo_prints_a_table(capsys) -> None:
    t0 = time.monotonic()
    assert run(["demo", "--live", "--seconds", "1", "--speed", "0", "--every", "25"]) == 0
    assert time.monotonic() - t0 < 10
    out, errs = capsys.readouterr()
    lines = out.splitlines()
    assert lines[0].split()[:5] == ["seq", "t_mcu_s", "A0", "A1", "LED"]
    rows = [ln.split() for ln in lines[1:]]
    assert len(rows) >= 4
    assert [int(r[0]) for r in rows[:3]] == [0, 25, 50]
    assert rows[0][4] == "on"
    assert "gaps 0" in errs


def test_demo_bad_input(capsys) -> None:
    assert run(["demo", "--live", "--every", "0"]) == 2
    _, errs = capsys.readouterr()
    assert errs.strip() == "error: --every must be >= 1, got 0"
