#!/usr/bin/env python3
"""Measure the firmware in the simavr harness: link limit, timestamp and sampling jitter.

Usage (after `make -C firmware all && make -C firmware/sim all`, from the repository root):
    .venv/bin/python firmware/sim/measure.py

Prints, for the real firmware ELF running in gf_sim:
- period jitter of the MCU timestamps (t_mcu_us) and of the actual conversion starts (the
  simulated instants the firmware's timer ISR started each A0 conversion, from the ADC log),
  at 100 Hz and 600 Hz;
- the highest integer sample rate that streams without overflow for 60 s of MCU time (binary
  search; short runs overstate it, the 32-sample ring hides a small deficit for a while), and
  the delivered rate and overflow reports at 1000 Hz.
"""

from __future__ import annotations

import select
import signal
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from rig.device import Rig

REPO = Path(__file__).resolve().parents[2]

ELF = REPO / "firmware" / "build" / "gripforce.elf"
SIM = REPO / "firmware" / "sim" / "build" / "gf_sim"


class Harness:
    def __init__(self, workdir: Path, *, adc_log: bool = False) -> None:
        self.adc = workdir / "adc.log"
        args = [str(SIM), str(ELF), "--speed", "0", "--mv", "2500,1250"]
        if adc_log:
            args += ["--adc-log", str(self.adc)]
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE)
        assert self.proc.stdout is not None
        select.select([self.proc.stdout], [], [], 10)
        self.port = self.proc.stdout.readline().decode().split()[1]

    def close(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(10)


def stream(port: str, rate_hz: int, mcu_s: float) -> tuple[list, dict, list]:
    with Rig.open(port) as rig:
        rig.set_rate(rate_hz)
        rig.start()
        got: list = []
        while not got or (got[-1].t_mcu_us - got[0].t_mcu_us) % 2**32 < mcu_s * 1e6:
            got += rig.read(timeout_s=0.5)
        stop = rig.stop()
        got += rig.read(timeout_s=0.1)
        events = [e for e in rig.poll_events() if e.kind == "overflow"]
    return got, stop, events


def jitter(rate_hz: int, work: Path) -> None:
    h = Harness(work, adc_log=True)
    try:
        got, _, _ = stream(h.port, rate_hz, 20.0)
    finally:
        h.close()
    t = np.array([s.t_mcu_us for s in got], dtype=np.int64)
    dt = np.diff(t) % 2**32
    period = np.median(dt)
    adc = np.loadtxt(h.adc, dtype=np.int64, ndmin=2)
    a0 = adc[adc[:, 1] == 0, 0]
    a0 = a0[-len(got) - 1:]  # the stream's conversions (the last ones in the log)
    a0 = a0[np.searchsorted(a0, a0[-1] - (len(got) - 1) * period * 1000 - 50_000):]
    n = np.arange(len(a0))
    fit = np.polyfit(n, a0 / 1000.0, 1)
    resid = a0 / 1000.0 - np.polyval(fit, n)
    print(f"{rate_hz:5d} Hz: {len(got)} samples; t_mcu_us period {period:.0f} us, jitter "
          f"max|dt-period| = {np.abs(dt - period).max():.0f} us; conversion-start jitter "
          f"(peak-peak vs an ideal clock) = {np.ptp(resid):.2f} us, consecutive "
          f"max|dt-period| = {np.abs(np.diff(a0) / 1000.0 - period).max():.2f} us")


def overflows(port: str, rate_hz: int, mcu_s: float) -> int:
    got, stop, _ = stream(port, rate_hz, mcu_s)
    return stop["overflows"]


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for rate in (100, 600):
            jitter(rate, work)
        h = Harness(work)
        try:
            lo, hi = 600, 680  # lo streams cleanly, hi overflows
            assert overflows(h.port, lo, 60.0) == 0 and overflows(h.port, hi, 60.0) > 0
            while hi - lo > 1:
                mid = (lo + hi) // 2
                if overflows(h.port, mid, 60.0) == 0:
                    lo = mid
                else:
                    hi = mid
            print(f"highest rate without overflow over 60 s: {lo} Hz (overflows at {hi} Hz)")
            got, stop, events = stream(h.port, 1000, 5.0)
            ticks = stop["samples"] + stop["overflows"]
            print(f" 1000 Hz for 5 s: {stop['samples']} samples delivered, {stop['overflows']} "
                  f"dropped ({stop['samples'] / ticks * 1000:.0f} samples/s), "
                  f"{len(events)} OVERFLOW error frames")
        finally:
            h.close()


if __name__ == "__main__":
    main()
