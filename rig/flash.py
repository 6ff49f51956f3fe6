"""Flash the UNO firmware: with PlatformIO, or offline with firmware/Makefile and avrdude.

Two tools, one result:

- ``pio``: ``pio run -t upload`` builds and uploads with PlatformIO, which downloads its AVR
  toolchain on first use (so it needs the internet once).
- ``avrdude``: builds ``firmware/build/gripforce.hex`` with ``firmware/Makefile`` (Debian's
  gcc-avr, avr-libc and arduino-core-avr, as CI does) and uploads it with avrdude through the
  UNO's bootloader (Optiboot: ``-c arduino``, 115200 baud), as the Arduino IDE does: avrdude
  pulses DTR to reset the board into its bootloader, writes, and reads the flash back to verify.
  Works offline. ``hex_path`` flashes a given image instead of building one.
- ``auto`` (the default): PlatformIO when its AVR platform is installed (it will not need to
  download anything), otherwise avrdude, otherwise PlatformIO (which downloads).

CI flashes the simulated UNO of firmware/sim/gf_uno (rig/sim/uno.py) with the avrdude path.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from dataset.errors import FormatError, UsageError
from rig.errors import PortNotFoundError, RigConnectionError, RigError

#: Where platformio.ini and the Makefile live (a source checkout; flashing needs the sources).
FIRMWARE_DIR = Path(__file__).resolve().parent.parent / "firmware"

INSTALL_HINT = "pip install platformio"
AVRDUDE_HINT = "sudo apt-get install avrdude"
BUILD_PKGS = "gcc-avr avr-libc arduino-core-avr"
ARDUINO_AVR = Path("/usr/share/arduino/hardware/arduino/avr")

TOOLS = ("auto", "pio", "avrdude")
#: The UNO: ATmega328P, Optiboot at 115200 baud, 32 KB flash of which the bootloader takes 512 B
#: (boards.txt: uno.upload.maximum_size).
MCU = "atmega328p"
UNO_BAUD = 115200
APP_FLASH_BYTES = 32256
#: Seconds avrdude gets for one upload (a real UNO takes 2-4 s; a board that does not answer
#: makes avrdude give up by itself after about 10 tries).
AVRDUDE_TIMEOUT_S = 120.0


class FlashToolNotFoundError(UsageError):
    """No flashing tool to run (bad environment for this command: exit 2)."""


class PlatformIONotFoundError(FlashToolNotFoundError):
    """PlatformIO (`pio`) is not installed."""


class AvrdudeNotFoundError(FlashToolNotFoundError):
    """avrdude is not installed."""


class BuildToolsNotFoundError(UsageError):
    """gcc-avr or the Arduino core, needed to build the hex, is missing (exit 2)."""


class HexFileError(FormatError):
    """The image to flash is not a sound Intel HEX file for the UNO (exit 2)."""


class FirmwareBuildError(RigError):
    """firmware/Makefile failed (exit 1)."""


class BoardNotAnsweringError(RigError):
    """Nothing on the port answered like the UNO's bootloader (exit 1)."""


@dataclass(frozen=True, kw_only=True)
class FlashResult:
    """What `flash` did: the command line, its exit status (0 on success), and for avrdude the
    image, the bytes written, whether they were read back and compared, and the upload time."""

    command: tuple[str, ...]
    returncode: int
    tool: str = "pio"
    port: str | None = None
    hex_path: Path | None = None
    bytes_written: int | None = None
    verified: bool = False
    upload_s: float | None = None
    output: str = ""


@dataclass(frozen=True)
class HexImage:
    """The data of an Intel HEX file: ``size`` bytes, the highest address + 1 in ``end``."""

    path: Path
    size: int
    end: int


# ------------------------------------------------------------------------------ tools


def find_pio() -> str | None:
    """Path of the PlatformIO CLI: `pio`/`platformio` on PATH or next to this Python, else None."""
    for name in ("pio", "platformio"):
        found = shutil.which(name)
        if found:
            return found
    for name in ("pio", "platformio"):
        candidate = Path(sys.executable).parent / name
        if candidate.is_file():
            return str(candidate)
    return None


def find_avrdude() -> str | None:
    """Path of avrdude on PATH, else None."""
    return shutil.which("avrdude")


def pio_platform_installed() -> bool:
    """True if PlatformIO's atmelavr platform is installed (an upload needs no download)."""
    core = Path(os.environ.get("PLATFORMIO_CORE_DIR") or Path.home() / ".platformio")
    return (core / "platforms" / "atmelavr").is_dir()


def choose_tool(tool: str = "auto", *, hex_path: Path | None = None, pio: str | None = None,
                avrdude: str | None = None) -> str:
    """Which tool `flash` uses: ``tool`` itself, or for ``auto`` PlatformIO when its AVR platform
    is installed, else avrdude, else PlatformIO (it downloads); always avrdude with a hex.

    Raises UsageError for an unknown tool or --hex with PlatformIO, FlashToolNotFoundError when
    ``auto`` finds neither tool.
    """
    if tool not in TOOLS:
        raise UsageError(f"unknown flashing tool {tool!r}: use one of {', '.join(TOOLS)}")
    if tool == "pio" and hex_path is not None:
        raise UsageError("--hex needs --tool avrdude (PlatformIO uploads the image it builds)")
    if tool != "auto":
        return tool
    pio = pio or find_pio()
    avrdude = avrdude or find_avrdude()
    if hex_path is not None:
        return "avrdude"
    if pio and pio_platform_installed():
        return "pio"
    if avrdude:
        return "avrdude"
    if pio:
        return "pio"
    raise FlashToolNotFoundError(
        f"no flashing tool found: install avrdude (`{AVRDUDE_HINT} {BUILD_PKGS}`, works "
        f"offline) or PlatformIO (`{INSTALL_HINT}`, downloads its toolchain on first use), "
        "then rerun `rig flash`")


# ------------------------------------------------------------------------------ Intel HEX


def read_hex(path: Path, *, limit: int = APP_FLASH_BYTES) -> HexImage:
    """Check that ``path`` is a complete Intel HEX image that fits below ``limit`` (the UNO's
    application flash) and return its size. Raises UsageError (missing file) or HexFileError
    (bad record, checksum, overlap, no end record, too big), naming the line."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"hex file {path} not found: build one with `make -C firmware` or "
                         "leave out --hex to build and flash the firmware")
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as exc:
        raise HexFileError(f"{path} is not an Intel HEX file ({exc}): pass the .hex that "
                           "`make -C firmware` writes (firmware/build/gripforce.hex)") from exc
    fix = "rebuild it with `make -C firmware` or pass the right file"
    seen: set[int] = set()
    base = 0
    size = end = 0
    done = False
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line:
            continue
        where = f"{path}:{lineno}"
        if done:
            raise HexFileError(f"{where}: data after the end-of-file record: {fix}")
        if not line.startswith(":") or len(line) < 11 or len(line) % 2 == 0:
            raise HexFileError(f"{where}: not an Intel HEX record: {fix}")
        try:
            rec = bytes.fromhex(line[1:])
        except ValueError:
            raise HexFileError(f"{where}: not an Intel HEX record (bad hex digits): "
                               f"{fix}") from None
        count, rtype = rec[0], rec[3]
        if len(rec) != count + 5:
            raise HexFileError(f"{where}: record length {count} does not match the line: {fix}")
        if sum(rec) & 0xFF:
            raise HexFileError(f"{where}: bad checksum (the file is damaged): {fix}")
        if rtype == 0:
            addr = base + (rec[1] << 8 | rec[2])
            span = range(addr, addr + count)
            if seen.intersection(span):
                raise HexFileError(f"{where}: data at 0x{addr:04X} given twice: {fix}")
            seen.update(span)
            size += count
            end = max(end, addr + count)
        elif rtype == 1:
            done = True
        elif rtype in (2, 4):
            if count != 2:
                raise HexFileError(f"{where}: bad address record: {fix}")
            base = (rec[4] << 8 | rec[5]) << (4 if rtype == 2 else 16)
        elif rtype not in (3, 5):
            raise HexFileError(f"{where}: unknown record type {rtype:02X}: {fix}")
    if not done:
        raise HexFileError(f"{path}: no end-of-file record (the file is truncated): {fix}")
    if size == 0:
        raise HexFileError(f"{path} holds no data: {fix}")
    if end > limit:
        raise HexFileError(
            f"{path} ends at 0x{end:04X}, past the {limit} bytes of flash the UNO has next to "
            "its bootloader (it would overwrite it): flash a smaller image")
    return HexImage(path=path, size=size, end=end)


# ------------------------------------------------------------------------------ building


def build_hex(firmware_dir: Path = FIRMWARE_DIR, *, arduino_avr: Path = ARDUINO_AVR) -> Path:
    """Build the firmware with ``make -C firmware`` and return the hex. Raises
    BuildToolsNotFoundError (exit 2) without gcc-avr or the Arduino core, FirmwareBuildError
    (exit 1) when make fails."""
    firmware_dir = Path(firmware_dir)
    if not (firmware_dir / "Makefile").is_file():
        raise UsageError(f"{firmware_dir / 'Makefile'} not found: run `rig flash` from a "
                         "gripforce source checkout, or flash an image with --hex FILE")
    missing = [name for name in ("make", "avr-gcc", "avr-objcopy") if shutil.which(name) is None]
    if not (Path(arduino_avr) / "cores" / "arduino").is_dir():
        missing.append(f"the Arduino core ({arduino_avr})")
    if missing:
        raise BuildToolsNotFoundError(
            f"cannot build the firmware: {', '.join(missing)} not found. Install "
            f"`sudo apt-get install {BUILD_PKGS}` (or `make install`), or flash an image "
            "with --hex FILE")
    proc = subprocess.run(["make", "-s", "-C", str(firmware_dir), "all"], capture_output=True,
                          text=True, check=False)
    if proc.returncode != 0:
        lines = [ln for ln in (proc.stderr + proc.stdout).splitlines() if ln.strip()]
        last = lines[-1].strip() if lines else f"status {proc.returncode}"
        raise FirmwareBuildError(f"building the firmware failed (`make -C {firmware_dir}`: "
                                 f"{last}); run that command to see the whole output")
    return firmware_dir / "build" / "gripforce.hex"


# ------------------------------------------------------------------------------ uploading


def upload_command(pio: str, *, port: str | None = None, env: str = "uno",
                   firmware_dir: Path = FIRMWARE_DIR) -> list[str]:
    """The `pio run -t upload` command line for ``env`` (and ``port`` if given)."""
    cmd = [pio, "run", "-d", str(firmware_dir), "-e", env, "-t", "upload"]
    if port:
        cmd += ["--upload-port", port]
    return cmd


def avrdude_command(avrdude: str, *, port: str, hex_path: Path, baud: int = UNO_BAUD,
                    verify: bool = True, attempts: int | None = None) -> list[str]:
    """The avrdude command line the Arduino IDE runs for an UNO (platform.txt): the
    ``arduino`` (STK500v1/Optiboot) programmer, no chip erase (``-D``: the bootloader erases
    each page it writes) and, without ``verify``, ``-V``. ``attempts`` sets how often avrdude
    tries to reach the bootloader (``-x attempts=N``, avrdude 7; its default is 10, about 6 s
    each when nothing answers)."""
    cmd = [avrdude, "-p", MCU, "-c", "arduino", "-P", port, "-b", str(baud), "-D"]
    if not verify:
        cmd.append("-V")
    if attempts is not None:
        cmd += ["-x", f"attempts={attempts}"]
    return cmd + ["-U", f"flash:w:{hex_path}:i"]


def detect_port() -> str:
    """The one serial port that looks like an UNO; UsageError if there are none or several."""
    from serial.tools import list_ports

    vids = {0x2341, 0x2A03, 0x1A86, 0x0403, 0x10C4}  # Arduino, CH340, FTDI, CP210x
    found = sorted(p.device for p in list_ports.comports() if p.vid in vids)
    if len(found) == 1:
        return found[0]
    what = "no serial port looks like an UNO" if not found else \
        f"several ports look like an UNO ({', '.join(found)})"
    raise UsageError(f"{what}: pass --port (`rig ports` lists them)")


def _check_port(port: str) -> None:
    if port.startswith("/") and not os.path.exists(port):
        raise PortNotFoundError(f"no such port '{port}': is the board plugged in? Run "
                                "'rig ports' to list ports")


def _avrdude_failure(output: str, port: str, baud: int) -> RigError:
    """The error to raise for a failed avrdude run, from what avrdude printed."""
    lines = [ln.strip() for ln in output.splitlines()
             if "error" in ln.lower() and "TIOCM" not in ln]  # a pty has no modem lines
    first = lines[0] if lines else (output.strip().splitlines() or ["no output"])[-1]
    low = output.lower()
    if "not in sync" in low or "not responding" in low or "getsync" in low:
        return BoardNotAnsweringError(
            f"no answer from a bootloader on {port} ({first}): check that it is an UNO (Optiboot "
            f"at {baud} baud), that the USB cable carries data and that no other program (a "
            "serial monitor, rig record) has the port open; if the board does not reset by "
            "itself, press its reset button just as the upload starts")
    if "verification" in low and ("mismatch" in low or "error" in low):
        return RigError(f"the flash read back from {port} differs from the image ({first}): "
                        "flash again; if it persists, try another USB cable")
    if "signature" in low and ("expected" in low or "invalid" in low):
        return RigError(f"the board on {port} is not an ATmega328P UNO ({first}): check "
                        "the port (`rig ports`)")
    if "permission denied" in low:
        return RigConnectionError(
            f"avrdude may not open {port}: permission denied. Add yourself to the dialout group "
            "(sudo usermod -aG dialout $USER, then log in again)")
    if "can't open" in low or "cannot open" in low or "no such file" in low:
        return PortNotFoundError(f"avrdude cannot open {port} ({first}): check the port "
                                 "(`rig ports`) and that no other program has it open")
    return RigError(f"avrdude failed on {port} ({first}); run `rig flash --verbose` to see "
                    "its whole output")


def _flash_avrdude(*, port: str | None, hex_path: Path | None, verify: bool, baud: int,
                   attempts: int | None,
                   firmware_dir: Path, avrdude: str | None, on_step: Callable[[str], None],
                   on_output: Callable[[str], None]) -> FlashResult:
    exe = avrdude or find_avrdude()
    if exe is None:
        raise AvrdudeNotFoundError(
            f"avrdude is not installed: install it with `{AVRDUDE_HINT}` (Debian/Ubuntu; "
            "`brew install avrdude` on macOS), then rerun `rig flash`")
    if port is None:
        port = detect_port()
    _check_port(port)
    if hex_path is None:
        on_step(f"building the firmware (make -C {firmware_dir})")
        hex_path = build_hex(firmware_dir)
    image = read_hex(Path(hex_path))
    cmd = avrdude_command(exe, port=port, hex_path=image.path, baud=baud, verify=verify,
                          attempts=attempts)
    on_step(f"uploading {image.path} ({image.size} bytes) to {port} with avrdude")
    t0 = time.monotonic()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, errors="replace",
                              timeout=AVRDUDE_TIMEOUT_S, check=False)
    except OSError as exc:
        raise AvrdudeNotFoundError(f"cannot run avrdude ({exe}): {exc}; reinstall it with "
                                   f"`{AVRDUDE_HINT}`") from exc
    except subprocess.TimeoutExpired as exc:
        raise BoardNotAnsweringError(
            f"avrdude did not finish within {AVRDUDE_TIMEOUT_S:g} s on {port}: check the "
            "cable and the port (`rig ports`)") from exc
    upload_s = time.monotonic() - t0
    output = proc.stdout + proc.stderr
    on_output(output)
    if proc.returncode != 0:
        raise _avrdude_failure(output, port, baud)
    written = re.search(r"(\d+) bytes of flash written", output)
    verified = re.search(r"(\d+) bytes of flash verified", output)
    return FlashResult(command=tuple(cmd), returncode=0, tool="avrdude", port=port,
                       hex_path=image.path,
                       bytes_written=int(written.group(1)) if written else image.size,
                       verified=bool(verify and verified), upload_s=upload_s, output=output)


def _flash_pio(*, port: str | None, env: str, firmware_dir: Path, pio: str | None
               ) -> FlashResult:
    ini = Path(firmware_dir) / "platformio.ini"
    if not ini.is_file():
        raise UsageError(f"{ini} not found: run `rig flash` from a gripforce source checkout")
    exe = pio or find_pio()
    if exe is None:
        raise PlatformIONotFoundError(
            f"PlatformIO is not installed: install it with `{INSTALL_HINT}` "
            "(it downloads the AVR toolchain on first use), or flash offline with "
            "`rig flash --tool avrdude`")
    cmd = upload_command(exe, port=port, env=env, firmware_dir=Path(firmware_dir))
    try:
        proc = subprocess.run(cmd, check=False)
    except OSError as exc:
        raise PlatformIONotFoundError(
            f"cannot run PlatformIO ({exe}): {exc}; reinstall it with `{INSTALL_HINT}`") from exc
    if proc.returncode != 0:
        where = f" on {port}" if port else ""
        raise RigError(f"`pio run -t upload` failed with status {proc.returncode}{where}: check "
                       "the USB cable and the port (`--port`), and that no other program has it "
                       "open; offline, try `rig flash --tool avrdude`")
    return FlashResult(command=tuple(cmd), returncode=proc.returncode, tool="pio", port=port)


def flash(*, port: str | None = None, env: str = "uno", firmware_dir: Path = FIRMWARE_DIR,
          pio: str | None = None, tool: str = "auto", hex_path: Path | None = None,
          verify: bool = True, baud: int = UNO_BAUD, attempts: int | None = None,
          avrdude: str | None = None, on_step: Callable[[str], None] | None = None,
          on_output: Callable[[str], None] | None = None) -> FlashResult:
    """Build and upload the firmware with ``tool`` (see the module docstring).

    PlatformIO's output goes straight to the terminal; avrdude's is captured (in the result)
    and handed to ``on_output`` when it ends, failed or not. ``on_step`` gets one line per
    step (build, upload).
    Raises UsageError and its kin (exit 2) for bad arguments, a missing tool, a missing port or
    a bad hex file; RigError (exit 1) when the build or the upload fails, with
    BoardNotAnsweringError when nothing on the port answers like the bootloader.
    """
    problems = []
    if not env or not env.replace("_", "").replace("-", "").isalnum():
        problems.append(f"bad PlatformIO environment {env!r}: use a name from platformio.ini "
                        "such as 'uno'")
    if not 300 <= baud <= 2_000_000:
        problems.append(f"--baud must be 300..2000000, got {baud} (the UNO's bootloader "
                        f"talks at {UNO_BAUD})")
    if attempts is not None and not 1 <= attempts <= 100:
        problems.append(f"--attempts must be 1..100, got {attempts}")
    if port is not None and (not port.strip() or port.startswith("-")):
        problems.append(f"bad --port {port!r}: give the board's serial port, e.g. /dev/ttyACM0")
    if problems:
        raise UsageError("; ".join(problems))
    chosen = choose_tool(tool, hex_path=hex_path, pio=pio, avrdude=avrdude)
    step = on_step or (lambda _msg: None)
    out = on_output or (lambda _text: None)
    if chosen == "pio":
        if not verify or attempts is not None:
            raise UsageError(f"{'--no-verify' if not verify else '--attempts'} applies to "
                             "--tool avrdude, not to PlatformIO")
        return _flash_pio(port=port, env=env, firmware_dir=Path(firmware_dir), pio=pio)
    return _flash_avrdude(port=port, hex_path=hex_path, verify=verify, baud=baud,
                          attempts=attempts,
                          firmware_dir=Path(firmware_dir), avrdude=avrdude, on_step=step,
                          on_output=out)
