"""`rig flash`: build and upload the UNO firmware with PlatformIO or, offline, with avrdude."""

from __future__ import annotations

from pathlib import Path

import typer

from rig.cli._common import err, say


def register(app: typer.Typer) -> None:
    """Add `flash` to the `rig` app."""
    app.command("flash")(flash_command)


def flash_command(
    port: str | None = typer.Option(
        None, "--port", "-p",
        help="Serial port of the UNO (default: PlatformIO auto-detects; avrdude takes the one "
        "port that looks like an UNO)."),
    tool: str = typer.Option(
        "auto", "--tool",
        help="auto (PlatformIO if its AVR platform is installed, else avrdude), pio or avrdude."),
    hex_file: Path | None = typer.Option(
        None, "--hex", help="Flash this Intel HEX image with avrdude instead of building one."),
    verify: bool = typer.Option(
        True, "--verify/--no-verify",
        help="Read the flash back and compare it with the image (avrdude; PlatformIO always "
        "does)."),
    baud: int = typer.Option(115200, "--baud", help="Bootloader baud rate (UNO: 115200)."),
    attempts: int | None = typer.Option(
        None, "--attempts",
        help="How often avrdude tries to reach the bootloader (default: avrdude's 10, ~6 s "
        "each without an answer; needs avrdude 7)."),
    env: str = typer.Option("uno", "--env", help="PlatformIO environment from platformio.ini."),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Show avrdude's output."),
) -> None:
    """Build the firmware and upload it to the UNO, with PlatformIO or, offline, avrdude.

    --tool pio runs `pio run -t upload`; its first run downloads the AVR toolchain.

    --tool avrdude builds the hex with firmware/Makefile, writes it through the bootloader.

    avrdude resets the board into its bootloader with a DTR pulse, as the Arduino IDE does.

    Offline, it needs: sudo apt-get install avrdude gcc-avr avr-libc arduino-core-avr

    --tool auto (the default): PlatformIO if its AVR platform is installed, else avrdude.

    Example: rig flash --port /dev/ttyACM0

    Example: rig flash --tool avrdude --port /dev/ttyACM0 --verbose

    Example: rig flash --hex firmware/build/gripforce.hex --port /dev/ttyACM0

    Without a board: `rig simulate --board uno-bootloader` prints the port of a blank UNO.
    """
    from rig.flash import flash

    result = flash(port=port, env=env, tool=tool, hex_path=hex_file, verify=verify, baud=baud,
                   attempts=attempts,
                   on_step=lambda msg: say(f"[dim]{msg}[/dim]"),
                   on_output=(lambda text: err(text.rstrip())) if verbose else None)
    if result.tool == "pio":
        say(f"[green]flashed[/green] ({' '.join(result.command)})")
        return
    checked = "verified" if result.verified else "not verified"
    say(f"[green]flashed[/green] {result.bytes_written} bytes to {result.port} with avrdude in "
        f"{result.upload_s:.1f} s ({checked})")
