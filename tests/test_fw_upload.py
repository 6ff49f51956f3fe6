"""Flashing end to end: `rig flash --tool avrdude` through Optiboot on the simulated UNO.

The board is firmware/sim/gf_uno (rig/sim/uno.py): an ATmega328P in simavr with the UNO's fuses
whose flash holds only Optiboot. The real avrdude writes the hex that firmware/Makefile builds
through the bootloader's SPM, reads it back, the bootloader starts it, and the protocol suite's
basic checks run against what was flashed; a second upload, with the default `--tool auto`
(avrdude without PlatformIO's AVR platform), goes over the firmware left streaming. The board
runs in real time, so the printed upload time compares with a real UNO's (about 2-4 s for this
size at 115200 baud; more when the machine is too busy for the simulation to keep up).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import helpers.protocol_suite as suite
import pytest
import serial
from helpers.firmware_sim import ensure_built

from rig import protocol as p
from rig.flash import read_hex
from rig.sim import uno as sim_uno
from rig.sim.uno import SimulatedUno

pytestmark = pytest.mark.firmware

RIG = Path(sys.executable).parent / "rig"
HEX = Path(__file__).resolve().parents[1] / "firmware" / "build" / "gripforce.hex"


def _hex_programmed_bytes(path: Path) -> int:
    """Bytes of the image that differ from erased flash (0xFF), as gf_uno counts them."""
    n = 0
    for line in path.read_text().split():
        rec = bytes.fromhex(line[1:])
        if rec[3] == 0:
            n += sum(b != 0xFF for b in rec[4:-1])
    return n


def _rig(*args: str, timeout_s: float = 120, env: dict[str, str] | None = None
         ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(RIG), *args], capture_output=True, text=True, timeout=timeout_s,
                          check=False, env=env)


def _flash(port: str, *tool: str, env: dict[str, str] | None = None) -> tuple[float, str]:
    """`rig flash [TOOL...] --port PORT`; its wall time and its stderr."""
    t0 = time.monotonic()
    proc = _rig("flash", *tool, "--port", port, env=env)
    elapsed = time.monotonic() - t0
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    return elapsed, proc.stderr


@pytest.fixture(scope="module")
def built() -> None:
    ensure_built()
    sim_uno.ensure_built()


def test_flash_blank_uno_then_protocol_suite(built, tmp_path, capsys) -> None:
    expected = _hex_programmed_bytes(HEX)
    with SimulatedUno(speed=1.0, log_path=tmp_path / "gf_uno.log") as uno:
        assert uno.wait_event("no application (blank flash)") and \
            uno.events()[0] == "reset (power-on)"
        # a blank board: nothing answers the protocol
        proc = _rig("info", "--port", uno.port, "--timeout", "2")
        assert proc.returncode != 0 and "rig flash" in proc.stderr, proc.stderr

        seen = len(uno.events())
        first_s, out = _flash(uno.port, "--tool", "avrdude")
        m = re.search(r"flashed (\d+) bytes to (\S+) with avrdude in ([\d.]+) s \(verified\)", out)
        assert m, out
        assert m.group(2) == uno.port
        upload_s = float(m.group(3))
        assert int(m.group(1)) == read_hex(HEX).size
        # avrdude's open reset the board into the bootloader; after the upload the bootloader
        # started what it wrote, byte for byte as many as the image holds
        assert "reset (port opened)" in uno.events()[seen:]
        assert uno.wait_event("application started", after=seen) == \
            f"application started ({expected} bytes programmed)"

        url = lambda: uno.port  # noqa: E731
        suite.test_suite_info(url)
        suite.test_suite_start_stop_ordering(url)
        suite.test_suite_no_gaps_long_stream(url, suite_long_stream_s=5.0, suite_timeout_s=60.0)

        # second upload over a running application, left streaming by a host that went away
        link = serial.Serial(uno.port, 115200, timeout=0.1)
        try:
            deadline = time.monotonic() + 10
            dec = p.Decoder()
            samples = 0
            link.write(b"\n")
            while samples < 20 and time.monotonic() < deadline:
                link.write(p.encode_command("start"))
                end = time.monotonic() + 1.0
                while samples < 20 and time.monotonic() < end:
                    samples += sum(isinstance(f, p.Sample) for f in dec.feed(link.read(256)))
            assert samples >= 20, "the flashed firmware did not stream"
        finally:
            link.close()
        seen = len(uno.events())
        # this time with the default tool: without PlatformIO's AVR platform, avrdude
        env = {**os.environ, "PLATFORMIO_CORE_DIR": str(tmp_path / "no-platformio")}
        second_s, out = _flash(uno.port, env=env)
        m2 = re.search(r"with avrdude in ([\d.]+) s \(verified\)", out)
        assert m2, out
        assert "reset (port opened)" in uno.events()[seen:]
        assert uno.wait_event("application started", after=seen) == \
            f"application started ({expected} bytes programmed)"
        suite.test_suite_info(url)
    assert "crashed" not in uno.log()
    with capsys.disabled():
        print(f"\n[flash] simulated UNO (real time): avrdude upload + verify of {m.group(1)} B "
              f"took {upload_s:.1f} s (rig flash in all {first_s:.1f} s); second upload over "
              f"the running firmware {float(m2.group(1)):.1f} s ({second_s:.1f} s); real UNO: "
              "~2-4 s")


def test_blank_uno_from_rig_simulate(built) -> None:
    """`rig simulate --board uno-bootloader` prints the port of a blank board."""
    with subprocess.Popen([str(RIG), "simulate", "--board", "uno-bootloader", "--duration", "20"],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as proc:
        assert proc.stdout is not None
        port = proc.stdout.readline().strip()
        assert port.startswith("/dev/"), port
        info = _rig("info", "--port", port, "--timeout", "2")
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert info.returncode == 1
    assert info.stderr.startswith("error: no answer from") and "rig flash" in info.stderr
    assert "board: reset (power-on)" in err and "board: reset (port opened)" in err
    assert "Traceback" not in err


def test_simulate_uno_rejects_virtual_rig_options() -> None:
    proc = _rig("simulate", "--board", "uno-bootloader", "--ppm", "10")
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "--ppm" in proc.stderr
    proc = _rig("simulate", "--board", "uno")
    assert proc.returncode == 2 and "uno-bootloader" in proc.stderr


def test_harness_refuses_a_bootloader_too_big_for_the_boot_section(built, tmp_path) -> None:
    # 16 bytes from 0x7FF8 run past the end of flash, as Debian's gcc-avr 5.4 build does
    data = bytes(range(16))
    rec = bytes([16, 0x7F, 0xF8, 0]) + data
    line = ":" + (rec + bytes([-sum(rec) & 0xFF])).hex().upper()
    big = tmp_path / "big.hex"
    big.write_text(f"{line}\n:00000001FF\n")
    proc = subprocess.run([str(sim_uno.BINARY), "--bootloader", str(big)], capture_output=True,
                          text=True, timeout=10, check=False)
    assert proc.returncode == 2
    assert "outside the boot section 0x7e00-0x7fff" in proc.stderr
    # and an image that fits, but gives a byte twice (its version word on top of code)
    rec2 = bytes([2, 0x7F, 0xFE, 0, 4, 4])
    line2 = ":" + (rec2 + bytes([-sum(rec2) & 0xFF])).hex().upper()
    rec3 = bytes([4, 0x7F, 0xFC, 0, 1, 2, 3, 4])
    line3 = ":" + (rec3 + bytes([-sum(rec3) & 0xFF])).hex().upper()
    big.write_text(f"{line3}\n{line2}\n:00000001FF\n")
    proc = subprocess.run([str(sim_uno.BINARY), "--bootloader", str(big)], capture_output=True,
                          text=True, timeout=10, check=False)
    assert proc.returncode == 2 and "given twice" in proc.stderr
