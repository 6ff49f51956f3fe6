"""Flash the UNO firmware with PlatformIO (`pio run -t upload`).

CI never flashes (it builds with firmware/Makefile and runs the ELF in simavr); this is for users
with a board on their desk. PlatformIO downloads the AVR toolchain on first use.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from dataset.errors import UsageError
from rig.errors import RigError

#: Where platformio.ini lives (a source checkout; flashing needs the sources).
FIRMWARE_DIR = Path(__file__).resolve().parent.parent / "firmware"

INSTALL_HINT = "pip install platformio"


class PlatformIONotFoundError(UsageError):
    """PlatformIO (`pio`) is not installed (bad environment for this command: exit 2)."""


@dataclass(frozen=True, kw_only=True)
class FlashResult:
    """What `flash` ran: the command line and its exit status (0 on success)."""

    command: tuple[str, ...]
    returncode: int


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


def upload_command(pio: str, *, port: str | None = None, env: str = "uno",
                   firmware_dir: Path = FIRMWARE_DIR) -> list[str]:
    """The `pio run -t upload` command line for ``env`` (and ``port`` if given)."""
    cmd = [pio, "run", "-d", str(firmware_dir), "-e", env, "-t", "upload"]
    if port:
        cmd += ["--upload-port", port]
    return cmd


def flash(*, port: str | None = None, env: str = "uno", firmware_dir: Path = FIRMWARE_DIR,
          pio: str | None = None) -> FlashResult:
    """Build and upload the firmware with PlatformIO; its output goes straight to the terminal.

    Raises PlatformIONotFoundError (exit 2) when PlatformIO is missing, UsageError (exit 2) when
    the firmware sources are not there, RigError (exit 1) when the upload fails.
    """
    if not env or not env.replace("_", "").replace("-", "").isalnum():
        raise UsageError(f"bad PlatformIO environment {env!r}: use a name from platformio.ini "
                         "such as 'uno'")
    ini = Path(firmware_dir) / "platformio.ini"
    if not ini.is_file():
        raise UsageError(f"{ini} not found: run `rig flash` from a gripforce source checkout")
    exe = pio or find_pio()
    if exe is None:
        raise PlatformIONotFoundError(
            f"PlatformIO is not installed: install it with `{INSTALL_HINT}` "
            "(it downloads the AVR toolchain on first use), then rerun `rig flash`")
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
                       "open")
    return FlashResult(command=tuple(cmd), returncode=proc.returncode)
