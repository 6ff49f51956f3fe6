"""Shared pieces of the firmware-in-the-loop tests (no tests in here).

`SimHarness` builds (if needed) and starts firmware/sim/build/gf_sim with the real firmware ELF
(firmware/build/gripforce.elf) and exposes the pty path it serves, its LED log and its ADC log.
"""

from __future__ import annotations

import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from rig.sim.uno import HarnessProcess, read_pty_path

REPO = Path(__file__).resolve().parents[2]
FIRMWARE_DIR = REPO / "firmware"
ELF = FIRMWARE_DIR / "build" / "gripforce.elf"
SIM = FIRMWARE_DIR / "sim" / "build" / "gf_sim"
F_CPU_HZ = 16_000_000
VREF_MV = 5000

_built = False


def ensure_built() -> None:
    """Run `make` for the firmware and the harness once per session (a no-op when up to date)."""
    global _built
    if _built:
        return
    for target in (FIRMWARE_DIR, FIRMWARE_DIR / "sim"):
        proc = subprocess.run(["make", "-s", "-C", str(target), "all"], capture_output=True,
                              text=True, check=False)
        if proc.returncode != 0:
            pytest.fail(f"building {target} failed (is `make install` done? it installs gcc-avr, "
                        f"arduino-core-avr, libsimavr-dev):\n{proc.stdout}\n{proc.stderr}")
    _built = True


def write_profile(path: Path, t_s: np.ndarray, mv0: np.ndarray, mv1: np.ndarray) -> Path:
    """Write a harness profile file: lines `t_s mv0 mv1` (simulated seconds, millivolts)."""
    data = np.column_stack([t_s, mv0, mv1])
    np.savetxt(path, data, fmt=["%.6f", "%.3f", "%.3f"], header="t_s mv0 mv1")
    return path


def expected_code(mv: np.ndarray) -> np.ndarray:
    """The 10-bit code simavr gives for ``mv`` millivolts at a 5000 mV reference."""
    return np.minimum(1023, (np.asarray(mv, dtype=np.int64) * 1023) // VREF_MV)


@dataclass
class SimHarness(HarnessProcess):
    """One gf_sim process. ``speed`` 0 = as fast as possible, 1 = real time."""

    workdir: Path
    speed: float = 0.0
    profile: Path | None = None
    mv: tuple[int, int] | None = None
    step: bool = False
    adc_log: bool = False
    reset_on_open: bool = True
    duration_s: float | None = None
    extra: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self.workdir = Path(self.workdir)
        self.led_log_path = self.workdir / "led.log"
        self.adc_log_path = self.workdir / "adc.log"
        self.stderr_path = self.workdir / "gf_sim.stderr"
        self.proc: subprocess.Popen[bytes] | None = None
        self.port = ""

    def argv(self) -> list[str]:
        args = [str(SIM), str(ELF), "--speed", repr(float(self.speed)), *self.extra,
                "--led-log", str(self.led_log_path)]
        if self.profile is not None:
            args += ["--profile", str(self.profile)]
        if self.mv is not None:
            args += ["--mv", f"{self.mv[0]},{self.mv[1]}"]
        if self.step:
            args.append("--step")
        if self.adc_log:
            args += ["--adc-log", str(self.adc_log_path)]
        if not self.reset_on_open:
            args.append("--no-reset-on-open")
        if self.duration_s is not None:
            args += ["--duration", repr(float(self.duration_s))]
        return args

    def start(self, timeout_s: float = 10.0) -> str:
        """Start gf_sim and return the pty path it printed."""
        ensure_built()
        self.workdir.mkdir(parents=True, exist_ok=True)
        with open(self.stderr_path, "wb") as err:
            self.proc = subprocess.Popen(self.argv(), stdout=subprocess.PIPE, stderr=err)
        port = read_pty_path(self.proc, timeout_s)
        if port is None:
            self.stop()
            pytest.fail(f"gf_sim did not print its pty; stderr: {self.stderr()}")
        self.port = port
        return self.port

    def stop_error(self) -> Exception:
        return AssertionError("gf_sim did not stop within 10 s of SIGTERM")

    def unplug(self) -> None:
        """Pull the cable: the harness closes its pty at once and exits."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGUSR1)

    def stderr(self) -> str:
        try:
            return self.stderr_path.read_text(errors="replace")
        except OSError:
            return ""

    def led_edges(self) -> np.ndarray:
        """(N, 2) int64: simulated time [ns] and new state of each LED (D7) change."""
        return _read_ints(self.led_log_path, 2)

    def adc_entries(self) -> np.ndarray:
        """(N, 4) int64: time [ns], channel, mV, expected code of each conversion start."""
        return _read_ints(self.adc_log_path, 4)

    def __enter__(self) -> SimHarness:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _read_ints(path: Path, cols: int) -> np.ndarray:
    if not path.exists() or path.stat().st_size == 0:
        return np.zeros((0, cols), dtype=np.int64)
    return np.loadtxt(path, dtype=np.int64, ndmin=2).reshape(-1, cols)


def wait_for(predicate, timeout_s: float = 5.0, poll_s: float = 0.02) -> bool:
    """Poll ``predicate()`` until true or timeout; returns its last value."""
    end = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() > end:
            return False
        time.sleep(poll_s)


def open_rig(port: str):
    """rig.device.Rig.open with the patience a loaded 2-core CI machine needs."""
    from rig.device import Rig

    return Rig.open(port, boot_timeout_s=6.0, reply_timeout_s=3.0)

