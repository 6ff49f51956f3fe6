"""`rig flash`: build and upload the UNO firmware with PlatformIO."""

from __future__ import annotations

import typer

from rig.cli._common import say


def register(app: typer.Typer) -> None:
    """Add `flash` to the `rig` app."""
    app.command("flash")(flash_command)


def flash_command(
    port: str | None = typer.Option(
        None, "--port", "-p", help="Serial port of the UNO (default: PlatformIO auto-detects)."),
    env: str = typer.Option("uno", "--env", help="PlatformIO environment from platformio.ini."),
) -> None:
    """Build the firmware and upload it to the UNO with PlatformIO (`pio run -t upload`).

    Needs PlatformIO (`pip install platformio`); its first run downloads the AVR toolchain.

    Example: rig flash --port /dev/ttyACM0
    """
    from rig.flash import flash

    result = flash(port=port, env=env)
    say(f"[green]flashed[/green] ({' '.join(result.command)})")
