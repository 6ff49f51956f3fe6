"""`rig flash`: runs `pio run -t upload` for the firmware, clear errors without PlatformIO."""

from __future__ import annotations

import configparser
import sys
from pathlib import Path

import pytest

import rig.cli
from rig.cli import flash as flash_cli
from rig.flash import FIRMWARE_DIR, PlatformIONotFoundError, flash


def _run(argv: list[str]) -> int:
    """`rig.cli.run`, with `flash` wired in if rig/cli/__init__.py does not list it yet."""
    names = {c.name for c in rig.cli.app.registered_commands}
    if "flash" not in names:
        flash_cli.register(rig.cli.app)
    return rig.cli.run(argv)


@pytest.fixture
def fake_pio(tmp_path, monkeypatch):
    """A `pio` on PATH that records its arguments and exits with $FAKE_PIO_STATUS."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    log = tmp_path / "pio-args.txt"
    script = bin_dir / "pio"
    script.write_text(f'#!/bin/sh\nprintf "%s\\n" "$@" > {log}\nexit ${{FAKE_PIO_STATUS:-0}}\n')
    script.chmod(0o755)
    monkeypatch.setenv("PATH", str(bin_dir))
    monkeypatch.setattr(sys, "executable", str(tmp_path / "nopython" / "python"))
    return log


@pytest.fixture
def no_pio(tmp_path, monkeypatch):
    empty = tmp_path / "empty"
    empty.mkdir()
    monkeypatch.setenv("PATH", str(empty))
    monkeypatch.setattr(sys, "executable", str(tmp_path / "nopython" / "python"))


def test_flash_runs_pio_upload(fake_pio, capsys):
    assert _run(["flash", "--port", "/dev/ttyFAKE0"]) == 0
    args = fake_pio.read_text().split("\n")[:-1]
    assert args == ["run", "-d", str(FIRMWARE_DIR), "-e", "uno", "-t", "upload",
                    "--upload-port", "/dev/ttyFAKE0"]
    assert "flashed" in capsys.readouterr().err


def test_flash_without_port_lets_pio_detect(fake_pio):
    result = flash()
    assert result.returncode == 0
    assert "--upload-port" not in fake_pio.read_text()


def test_flash_upload_failure_is_exit_1(fake_pio, monkeypatch, capsys):
    monkeypatch.setenv("FAKE_PIO_STATUS", "3")
    assert _run(["flash", "--port", "/dev/ttyFAKE0"]) == 1
    err = capsys.readouterr().err
    assert "error:" in err and "status 3" in err and "/dev/ttyFAKE0" in err


def test_flash_without_platformio_says_how_to_install(no_pio, capsys):
    assert _run(["flash"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: PlatformIO is not installed")
    assert "pip install platformio" in err
    assert "Traceback" not in err
    with pytest.raises(PlatformIONotFoundError):
        flash()


def test_flash_bad_env_and_missing_sources(fake_pio, tmp_path, capsys):
    assert _run(["flash", "--env", "uno;rm"]) == 2
    assert "environment" in capsys.readouterr().err
    assert _run(["flash", "--help"]) == 0
    assert "rig flash --port" in capsys.readouterr().out
    with pytest.raises(Exception, match="platformio.ini"):
        flash(firmware_dir=tmp_path)


def test_platformio_ini_builds_the_makefile_sources():
    ini = configparser.ConfigParser()
    ini.read(FIRMWARE_DIR / "platformio.ini")
    env = ini["env:uno"]
    assert env["platform"] == "atmelavr" and env["board"] == "uno"
    assert env["framework"] == "arduino"
    src = FIRMWARE_DIR / ini["platformio"]["src_dir"]
    assert (src / "main.cpp").is_file()
    assert "$(wildcard src/*.cpp)" in (FIRMWARE_DIR / "Makefile").read_text()
    assert Path(src).resolve() == (FIRMWARE_DIR / "src").resolve()
