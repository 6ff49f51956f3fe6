"""`rig flash`: `pio run -t upload`, or offline firmware/Makefile + avrdude; the tool choice,
the hex check and the one-line errors (missing tools, ports, a silent port, a bad image).

The upload itself through the simulated UNO's bootloader is in tests/test_fw_upload.py.
"""

from __future__ import annotations

import configparser
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

import rig.cli
from dataset.errors import UsageError
from rig.cli import flash as flash_cli
from rig.errors import PortNotFoundError, RigConnectionError, RigError
from rig.flash import (
    APP_FLASH_BYTES,
    FIRMWARE_DIR,
    BoardNotAnsweringError,
    BuildToolsNotFoundError,
    FlashToolNotFoundError,
    HexFileError,
    _avrdude_failure,
    avrdude_command,
    build_hex,
    choose_tool,
    flash,
    read_hex,
)

RIG = Path(sys.executable).parent / "rig"
AVRDUDE = shutil.which("avrdude")
needs_avrdude = pytest.mark.skipif(AVRDUDE is None, reason="avrdude not installed (make install)")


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


def test_flash_without_any_tool_says_how_to_install_both(no_pio, capsys):
    assert _run(["flash"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: no flashing tool found")
    assert "pip install platformio" in err and "apt-get install avrdude" in err
    assert err.count("\n") == 1 and "Traceback" not in err
    with pytest.raises(FlashToolNotFoundError):
        flash()
    assert _run(["flash", "--tool", "pio"]) == 2
    assert capsys.readouterr().err.startswith("error: PlatformIO is not installed")


def test_flash_without_avrdude_is_one_line_exit_2(no_pio, tmp_path, capsys):
    assert _run(["flash", "--tool", "avrdude", "--port", "/dev/ttyACM0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: avrdude is not installed")
    assert "apt-get install avrdude" in err and err.count("\n") == 1


def _make_hex(path: Path, records: list[tuple[int, int, bytes]], *, eof: bool = True) -> Path:
    lines = []
    for addr, rtype, data in records:
        rec = bytes([len(data), addr >> 8 & 0xFF, addr & 0xFF, rtype]) + data
        lines.append(":" + (rec + bytes([-sum(rec) & 0xFF])).hex().upper())
    if eof:
        lines.append(":00000001FF")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_read_hex_accepts_a_sound_image(tmp_path):
    image = read_hex(_make_hex(tmp_path / "ok.hex", [(0, 0, bytes(16)), (16, 0, b"\x01" * 8)]))
    assert (image.size, image.end) == (24, 24)


@pytest.mark.parametrize(("name", "mutate", "message"), [
    ("checksum", lambda t: t[:9] + ("FF" if t[9:11] != "FF" else "00") + t[11:],
     "bad checksum"),
    ("truncated", lambda t: t.rsplit(":00000001FF", 1)[0], "no end-of-file record"),
    ("garbage", lambda t: "hello world\n" + t, "not an Intel HEX record"),
    ("short", lambda t: t.replace(t[:11], ":10000000", 1), "record length"),
    ("after-eof", lambda t: t + ":0100000000FF\n", "after the end-of-file"),
])
def test_read_hex_rejects_damage_naming_the_line(tmp_path, name, mutate, message):
    good = _make_hex(tmp_path / "good.hex", [(0, 0, bytes(range(16)))])
    bad = tmp_path / f"{name}.hex"
    bad.write_text(mutate(good.read_text()))
    with pytest.raises(HexFileError, match=message) as exc:
        read_hex(bad)
    assert exc.value.exit_code == 2 and str(bad) in str(exc.value)


def test_read_hex_rejects_overlap_oversize_and_empty(tmp_path):
    with pytest.raises(HexFileError, match="given twice"):
        read_hex(_make_hex(tmp_path / "o.hex", [(0, 0, bytes(8)), (4, 0, bytes(8))]))
    # data at 0x7E00 would overwrite the bootloader (extended address record for the rest)
    with pytest.raises(HexFileError, match=f"past the {APP_FLASH_BYTES} bytes"):
        read_hex(_make_hex(tmp_path / "big.hex", [(0x7E00, 0, bytes(2))]))
    with pytest.raises(HexFileError, match="past the"):
        read_hex(_make_hex(tmp_path / "seg.hex", [(0, 2, b"\x10\x00"), (0, 0, bytes(2))]))
    with pytest.raises(HexFileError, match="no data"):
        read_hex(_make_hex(tmp_path / "empty.hex", []))
    with pytest.raises(HexFileError, match="not an Intel HEX file"):
        (tmp_path / "bin.hex").write_bytes(b"\x00\xff\xfe")
        read_hex(tmp_path / "bin.hex")


def test_tool_choice(tmp_path, monkeypatch):
    monkeypatch.setenv("PLATFORMIO_CORE_DIR", str(tmp_path / "pio-core"))
    # PlatformIO without its AVR platform would download: avrdude works offline
    assert choose_tool("auto", pio="/x/pio", avrdude="/x/avrdude") == "avrdude"
    (tmp_path / "pio-core" / "platforms" / "atmelavr").mkdir(parents=True)
    assert choose_tool("auto", pio="/x/pio", avrdude="/x/avrdude") == "pio"
    assert choose_tool("auto", hex_path=Path("a.hex"), pio="/x/pio") == "avrdude"
    assert choose_tool("avrdude", pio="/x/pio") == "avrdude"
    with pytest.raises(Exception, match="--hex needs --tool avrdude"):
        choose_tool("pio", hex_path=Path("a.hex"))
    with pytest.raises(Exception, match="unknown flashing tool 'esptool'"):
        choose_tool("esptool")


def test_avrdude_command_is_the_ides():
    cmd = avrdude_command("avrdude", port="/dev/ttyACM0", hex_path=Path("g.hex"))
    assert cmd == ["avrdude", "-p", "atmega328p", "-c", "arduino", "-P", "/dev/ttyACM0", "-b",
                   "115200", "-D", "-U", "flash:w:g.hex:i"]
    cmd = avrdude_command("avrdude", port="P", hex_path=Path("g.hex"), verify=False, attempts=2)
    assert "-V" in cmd and cmd[cmd.index("-x") + 1] == "attempts=2"


@pytest.mark.parametrize("argv", [
    ["flash", "--tool", "esptool"],
    ["flash", "--tool", "pio", "--hex", "x.hex"],
    ["flash", "--tool", "avrdude", "--baud", "0", "--port", "/dev/null"],
    ["flash", "--tool", "avrdude", "--attempts", "0", "--port", "/dev/null"],
    ["flash", "--tool", "avrdude", "--port", "--no-verify"],
])
def test_flash_bad_arguments_are_one_line_exit_2(argv, capsys):
    assert _run(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err


def test_avrdude_without_port_takes_the_one_uno(tmp_path, monkeypatch):
    from serial.tools import list_ports
    from serial.tools.list_ports_common import ListPortInfo

    hex_path = _make_hex(tmp_path / "fw.hex", [(0, 0, bytes(16))])
    ports: list[ListPortInfo] = []
    monkeypatch.setattr(list_ports, "comports", lambda: ports)
    with pytest.raises(UsageError, match="no serial port looks like an UNO: pass --port"):
        flash(tool="avrdude", hex_path=hex_path, avrdude="/bin/false")
    for dev in ("/dev/ttyACM7", "/dev/ttyUSB9"):
        info = ListPortInfo(dev)
        info.vid = 0x2341
        ports.append(info)
    with pytest.raises(UsageError, match="several ports look like an UNO"):
        flash(tool="avrdude", hex_path=hex_path, avrdude="/bin/false")
    ports.pop()
    # the one UNO-like port is used: it does not exist here, which is said as such
    with pytest.raises(UsageError, match="no such port '/dev/ttyACM7'"):
        flash(tool="avrdude", hex_path=hex_path, avrdude="/bin/false")


def test_build_without_the_toolchain_says_what_to_install(tmp_path):
    with pytest.raises(BuildToolsNotFoundError, match="apt-get install gcc-avr") as exc:
        build_hex(FIRMWARE_DIR, arduino_avr=tmp_path / "no-core")
    assert exc.value.exit_code == 2 and "--hex FILE" in str(exc.value)


def _rig_flash(*args: str, timeout_s: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(RIG), "flash", "--tool", "avrdude", *args], capture_output=True,
                          text=True, timeout=timeout_s, check=False)


@needs_avrdude
def test_flash_corrupted_hex_is_refused_before_the_board_is_touched(tmp_path):
    good = _make_hex(tmp_path / "fw.hex", [(a, 0, bytes(range(16))) for a in range(0, 256, 16)])
    text = good.read_text().splitlines()
    text[5] = text[5][:15] + ("0" if text[5][15] != "0" else "1") + text[5][16:]
    bad = tmp_path / "bad.hex"
    bad.write_text("\n".join(text) + "\n")
    master, slave = os.openpty()
    try:
        proc = _rig_flash("--hex", str(bad), "--port", os.ttyname(slave))
    finally:
        os.close(slave)
        os.close(master)
    assert proc.returncode == 2
    assert proc.stderr.startswith(f"error: {bad}:6: bad checksum")
    assert proc.stderr.count("\n") == 1 and "uploading" not in proc.stderr
    proc = _rig_flash("--hex", str(tmp_path / "missing.hex"), "--port", "/dev/null")
    assert proc.returncode == 2 and "not found" in proc.stderr


@needs_avrdude
def test_flash_to_a_missing_port_is_exit_2(tmp_path):
    hex_path = _make_hex(tmp_path / "fw.hex", [(0, 0, bytes(16))])
    proc = _rig_flash("--hex", str(hex_path), "--port", "/dev/ttyNOSUCH9")
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: no such port '/dev/ttyNOSUCH9'")
    assert proc.stderr.count("\n") == 1


@needs_avrdude
@pytest.mark.slow
def test_flash_to_a_port_with_nothing_behind_it(tmp_path):
    """A pty nobody answers on (a serial adapter with no board): the real avrdude gives up and
    rig says what to check, in one line, exit 1."""
    hex_path = _make_hex(tmp_path / "fw.hex", [(0, 0, bytes(16))])
    master, slave = os.openpty()
    try:
        t0 = time.monotonic()
        proc = _rig_flash("--hex", str(hex_path), "--port", os.ttyname(slave), "--attempts", "1")
        elapsed = time.monotonic() - t0
    finally:
        os.close(slave)
        os.close(master)
    assert proc.returncode == 1, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: no answer from a bootloader on /dev/pts/")
    assert "not responding" in last and "cable" in last and "reset button" in last
    assert "Traceback" not in proc.stderr
    assert elapsed < 40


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


@pytest.mark.parametrize(("output", "kind", "words"), [
    ('avrdude OS error: ioctl("TIOCMGET"): Inappropriate ioctl for device\n'
     "avrdude error: programmer is not responding\n"
     "avrdude warning: attempt 1 of 10: not in sync: resp=0x00\n",
     BoardNotAnsweringError, "no answer from a bootloader"),
    ("avrdude error: verification mismatch, first mismatch at byte 0x0040\n"
     "        0x0c != 0x0d\n", RigError, "differs from the image"),
    ("avrdude error: expected signature for ATmega328P is 1E 95 0F\n", RigError,
     "not an ATmega328P"),
    ("avrdude OS error: cannot open port /dev/ttyACM0: Permission denied\n",
     RigConnectionError, "dialout"),
    ("avrdude OS error: cannot open port /dev/ttyACM0: No such file or directory\n",
     PortNotFoundError, "cannot open"),
    ("avrdude error: something new\n", RigError, "--verbose"),
])
def test_avrdude_failures_say_what_to_check(output, kind, words):
    exc = _avrdude_failure(output, "/dev/ttyACM0", 115200)
    assert type(exc) is kind and words in str(exc)
    assert "TIOCM" not in str(exc) and "\n" not in str(exc)
