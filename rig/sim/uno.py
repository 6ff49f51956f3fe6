"""A simulated Arduino UNO with its bootloader, for flashing: firmware/sim/gf_uno on libsimavr.

The board is blank (its flash holds only Optiboot, the UNO's bootloader) and serves its UART on
a pseudo-terminal. Opening that pty resets it, the way a real UNO's DTR line does, so avrdude
(``rig flash --tool avrdude --port PTY``) reaches the bootloader and writes the firmware through
it; the bootloader then starts the firmware, which answers ``rig info --port PTY``::

    with SimulatedUno() as uno:
        flash(port=uno.port, tool="avrdude")
        uno.wait_event("application started")

The harness reports board events on its stderr ("gf_uno: reset (port opened)", "gf_uno:
application started (N bytes programmed)"); :meth:`SimulatedUno.events` reads them back.
Building the harness and the bootloader needs libsimavr-dev, libelf-dev, gcc-avr and
arduino-core-avr (``make install``); :func:`ensure_built` runs ``make -C firmware/sim``.
"""

from __future__ import annotations

import select
import shutil
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from dataset.errors import UsageError
from rig.errors import RigError

SIM_DIR = Path(__file__).resolve().parents[2] / "firmware" / "sim"
BINARY = SIM_DIR / "build" / "gf_uno"
BOOTLOADER = SIM_DIR / "build" / "optiboot_atmega328.hex"
BUILD_HINT = ("needs libsimavr-dev, libelf-dev, gcc-avr and arduino-core-avr: run `make "
              "install` in the gripforce checkout")


class SimulatedBoardError(UsageError):
    """The simulated board cannot be built or started here (environment: exit 2)."""


def ensure_built(sim_dir: Path = SIM_DIR) -> None:
    """Build gf_uno and its bootloader with ``make -C firmware/sim`` (a no-op when up to date).

    Raises SimulatedBoardError with make's last line when the build fails.
    """
    if not (sim_dir / "Makefile").is_file():
        raise SimulatedBoardError(f"{sim_dir / 'Makefile'} not found: the simulated UNO runs "
                                  "from a gripforce source checkout")
    if shutil.which("make") is None:
        raise SimulatedBoardError(f"`make` is not installed; the simulated UNO {BUILD_HINT}")
    proc = subprocess.run(["make", "-s", "-C", str(sim_dir), "all"], capture_output=True,
                          text=True, check=False)
    if proc.returncode != 0:
        lines = [ln for ln in (proc.stderr + proc.stdout).splitlines() if ln.strip()]
        last = lines[-1].strip() if lines else f"make exited with status {proc.returncode}"
        raise SimulatedBoardError(f"building the simulated UNO failed ({last}); it {BUILD_HINT}")


def read_pty_path(proc: subprocess.Popen[bytes], timeout_s: float) -> str | None:
    """The pty path a simavr harness (gf_uno, gf_sim) prints first on its stdout as ``PTY
    <path>``; None when it prints something else or nothing within ``timeout_s``."""
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    line = proc.stdout.readline().decode(errors="replace") if ready else ""
    if not line.startswith("PTY "):
        return None
    return line.split(None, 1)[1].strip()


def stop_process(proc: subprocess.Popen[bytes], timeout_s: float, error: Exception) -> int:
    """SIGTERM a harness process and wait for its exit status; after ``timeout_s`` kill it and
    raise ``error``. Its stdout is closed either way."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        rc = proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise error from None
    finally:
        if proc.stdout is not None:
            proc.stdout.close()
    return rc


class HarnessProcess:
    """A simavr harness process (gf_uno, gf_sim) in ``self.proc``, and how it stops."""

    proc: subprocess.Popen[bytes] | None

    def stop_error(self) -> Exception:
        """What :meth:`stop` raises when the harness outlives its SIGTERM."""
        raise NotImplementedError

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM the harness and wait; its exit status (None if it was not running)."""
        if self.proc is None:
            return None
        proc, self.proc = self.proc, None
        return stop_process(proc, timeout_s, self.stop_error())


@dataclass
class SimulatedUno(HarnessProcess):
    """One gf_uno process: a blank UNO with Optiboot on a pty.

    ``speed`` 1 = real time (uploads take as long as on a board), 0 = as fast as possible;
    ``mv`` the constant millivolts on A0/A1; ``linger_s`` how long (simulated) the board runs on
    after the last host closed the port; ``log_path`` where the harness's stderr (its events)
    goes (default: a temporary file; events are read from it).
    """

    speed: float = 1.0
    mv: tuple[int, int] = (2500, 1250)
    linger_s: float = 1.0
    bootloader: Path | None = None
    log_path: Path | None = None
    binary: Path = BINARY
    port: str = field(default="", init=False)

    def __post_init__(self) -> None:
        self.proc: subprocess.Popen[bytes] | None = None
        self._tmp: tempfile.TemporaryDirectory[str] | None = None

    def argv(self) -> list[str]:
        """The gf_uno command line."""
        return [str(self.binary), "--bootloader", str(self.bootloader or BOOTLOADER),
                "--speed", repr(float(self.speed)), "--mv", f"{self.mv[0]},{self.mv[1]}",
                "--linger", repr(float(self.linger_s))]

    def start(self, timeout_s: float = 10.0, *, build: bool = True) -> str:
        """Build if needed, start the board and return its pty path."""
        if build and self.binary == BINARY:
            ensure_built()
        if not Path(self.binary).is_file():
            raise SimulatedBoardError(f"{self.binary} not found; the simulated UNO {BUILD_HINT}")
        if self.log_path is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="gf_uno-")
            self.log_path = Path(self._tmp.name) / "gf_uno.log"
        with open(self.log_path, "wb") as log:
            # its own session: a Ctrl-C meant for the caller reaches the board through stop()
            self.proc = subprocess.Popen(self.argv(), stdout=subprocess.PIPE, stderr=log,
                                         start_new_session=True)
        port = read_pty_path(self.proc, timeout_s)
        if port is None:
            self.stop()
            raise SimulatedBoardError(f"the simulated UNO did not start: {self.log_tail()}")
        self.port = port
        return self.port

    def stop_error(self) -> Exception:
        return RigError("the simulated UNO did not stop within 10 s of SIGTERM")

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log(self) -> str:
        """Everything the harness wrote to its stderr so far."""
        try:
            return Path(self.log_path).read_text(errors="replace") if self.log_path else ""
        except OSError:
            return ""

    def log_tail(self) -> str:
        lines = [ln for ln in self.log().splitlines() if ln.strip()]
        return lines[-1] if lines else "no output"

    def events(self) -> list[str]:
        """The board events so far, without the "gf_uno: " prefix, oldest first."""
        return [ln.removeprefix("gf_uno: ") for ln in self.log().splitlines()
                if ln.startswith("gf_uno: ")]

    def wait_event(self, prefix: str, *, after: int = 0, timeout_s: float = 10.0) -> str:
        """Wait for an event starting with ``prefix`` among events[after:]; return it."""
        deadline = time.monotonic() + timeout_s
        while True:
            for ev in self.events()[after:]:
                if ev.startswith(prefix):
                    return ev
            if time.monotonic() > deadline or not self.running:
                raise RigError(f"the simulated UNO did not report {prefix!r} within "
                               f"{timeout_s:g} s; its events: {self.events()}")
            time.sleep(0.02)

    def __enter__(self) -> SimulatedUno:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
