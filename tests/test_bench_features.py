"""benchmarks/bench_features.py's ``--contend``: the background load that measures a slow
machine state on purpose starts one busy process per core and leaves none behind."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers.benchmarks import BENCHMARKS, load_benchmark

BENCH = BENCHMARKS / "bench_features.py"


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds a process has used (Linux ``/proc``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def test_contention_runs_one_busy_process_per_core_and_stops_them():
    bench = load_benchmark("bench_features")
    with bench.Contention(0.5) as c:
        assert len(c.procs) == (os.cpu_count() or 1)
        time.sleep(1.0)
        assert all(p.poll() is None for p in c.procs)  # still running inside the block
        # and busy about half the time: a Python start alone uses a few hundredths of a second
        assert all(_cpu_s(p.pid) >= 0.15 for p in c.procs), [_cpu_s(p.pid) for p in c.procs]
    assert all(p.returncode is not None for p in c.procs)


def test_contention_stops_its_processes_when_the_run_fails():
    bench = load_benchmark("bench_features")
    c = bench.Contention(0.1)
    with pytest.raises(RuntimeError), c:
        raise RuntimeError("a benchmark failed")
    assert c.procs and all(p.returncode is not None for p in c.procs)


@pytest.mark.parametrize("fraction", [0.0, -0.1, 1.5])
def test_contention_refuses_a_fraction_outside_0_1(fraction):
    bench = load_benchmark("bench_features")
    with pytest.raises(ValueError, match="must be in"):
        bench.Contention(fraction)


@pytest.mark.parametrize("value", ["-0.1", "1.5"])
def test_the_benchmark_refuses_a_contention_outside_0_1_with_status_2(value):
    res = subprocess.run([sys.executable, str(BENCH), "--contend", value],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "--contend must be between 0 and 1" in res.stderr
    assert "Traceback" not in res.stderr
