"""`rig simulate` injects dropped bytes, a stall and a disconnect from the command line and
says how many faults it injected; `rig inspect --json` of the recording made against it
reports the same: every damaged sample frame the link delivered is a missing sample of a gap,
the stall is a stall, the disconnect ends the recording (which stays readable)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from rig.cli import run

RIG = [sys.executable, "-c", "import sys; from rig.cli import main; sys.argv[0] = 'rig'; main()"]


@pytest.mark.slow
def test_injected_faults_match_what_the_recording_reports(tmp_path: Path, capsys) -> None:
    sim = subprocess.Popen(
        [*RIG, "simulate", "--speed", "0", "--seed", "2", "--drop-rate", "0.002",
         "--corrupt-rate", "0.001", "--stall-at", "5", "--stall-s", "1.5",
         "--disconnect-at", "10", "--duration", "120"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert sim.stdout is not None
        port = sim.stdout.readline().strip()
        assert port.startswith("/dev/"), port
        rec = tmp_path / "rec.h5"
        rc = run(["record", "--port", port, "-o", str(rec), "--duration", "60"])
        _, sim_err = sim.communicate(timeout=60)
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.wait()
    assert sim.returncode == 0, sim_err
    assert rc == 1  # the device was lost: the work failed, the samples are kept
    m = re.search(r"served \d+ commands, (\d+) samples", sim_err)
    inj = re.search(r"injected: (\d+) sample frames damaged \((\d+) with (\d+) corrupted bytes, "
                    r"(\d+) with (\d+) dropped bytes\), (\d+) stalls?, (\d+) disconnects?", sim_err)
    assert m and inj, sim_err
    sent = int(m.group(1))
    damaged, _, _, with_drops, dropped, stalls, disconnects = map(int, inj.groups())
    assert with_drops > 10 and dropped >= with_drops and stalls == 1 and disconnects == 1
    capsys.readouterr()

    assert run(["inspect", str(rec), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    # the injected stall is seen; a host starved of CPU for a second may see one more
    assert stalls <= s["stalls"] <= stalls + 1
    assert s["end_reason"] == "device_lost"
    assert s["crc_errors"] + s["junk_bytes"] > 0
    # each damaged frame is lost: a missing sample, or one of the samples still on their way
    # when the link was cut (sent, never delivered)
    undelivered = sent - s["samples"] - s["samples_missing"]
    assert 0 <= undelivered < 300
    assert s["samples_missing"] <= damaged <= s["samples_missing"] + undelivered
