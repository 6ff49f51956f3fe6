"""`rig ports`, `rig info` and `rig simulate`: serial ports, the device, the virtual rig.

Library code: rig/device.py (Rig), rig/sim/firmware.py (VirtualFirmware).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import typer

from dataset.errors import UsageError
from rig.cli._common import err, print_json, say

#: USB vendor ids of boards and bridges an UNO shows up with.
_ARDUINO_VIDS = {0x2341: "Arduino", 0x2A03: "Arduino", 0x1A86: "CH340", 0x0403: "FTDI",
                 0x10C4: "CP210x"}

simulate_app = typer.Typer(
    name="simulate",
    help="The virtual rig: a Python firmware speaking the gripforce protocol on a "
    "pseudo-terminal (and, as subcommands, whole synthetic sessions). Example: rig simulate "
    "--seed 3. With --board uno-bootloader, a blank simulated UNO with its bootloader instead "
    "(simavr), reset whenever a host opens the port, to flash: rig simulate --board "
    "uno-bootloader, then rig flash --tool avrdude --port <the path it prints>.",
    invoke_without_command=True,
    no_args_is_help=False,
)


def list_ports() -> list[dict[str, Any]]:
    """Serial ports on this machine (``serial.tools.list_ports``), one dict each:
    device, description, hwid, vid, pid, serial_number, likely_rig (an UNO-like USB id)."""
    from serial.tools import list_ports as lp

    out = []
    for info in sorted(lp.comports(), key=lambda i: i.device):
        out.append({
            "device": info.device,
            "description": info.description or "",
            "hwid": info.hwid or "",
            "vid": info.vid,
            "pid": info.pid,
            "serial_number": info.serial_number,
            "likely_rig": info.vid in _ARDUINO_VIDS,
        })
    return out


def ports(
    as_json: bool = typer.Option(False, "--json", help="Print the list as JSON."),
) -> None:
    """List serial ports (device, USB id, description); an UNO-like board is marked with *.

    Example: rig ports
    """
    found = list_ports()
    if as_json:
        print_json(found)
    else:
        for p in found:
            mark = "*" if p["likely_rig"] else " "
            typer.echo(f"{mark} {p['device']}\t{p['hwid']}\t{p['description']}")
    err(f"{len(found)} port{'s' if len(found) != 1 else ''} found"
        + (" (* = looks like an Arduino UNO)" if any(p["likely_rig"] for p in found) else ""))
    if not found:
        err("no serial ports: is the UNO plugged in? Try another USB cable, or use the virtual "
            "rig: rig simulate")


def info(
    port: str = typer.Option(..., "--port", "-p", help="Serial port or URL, e.g. /dev/ttyACM0."),
    baud: int = typer.Option(115200, "--baud", help="Baud rate of a real port."),
    timeout_s: float = typer.Option(3.0, "--timeout", help="Seconds to wait for the boot."),
    as_json: bool = typer.Option(False, "--json", help="Print the device info as JSON."),
) -> None:
    """Open the port, wait for the firmware and print what it says about itself.

    Example: rig info --port /dev/ttyACM0 --json
    """
    from rig.device import Rig

    if not timeout_s > 0:
        raise UsageError(f"--timeout must be > 0 s, got {timeout_s}")
    with Rig.open(port, baud=baud, boot_timeout_s=timeout_s) as rig:
        dev = rig.info()
    if as_json:
        d = asdict(dev)
        d["port"] = port
        print_json(d)
        return
    rows = [("port", port), ("firmware", dev.firmware_version),
            ("protocol", str(dev.protocol_version)), ("rate_hz", str(dev.rate_hz)),
            ("led_ms", str(dev.led_ms)), ("led_pin", str(dev.led_pin)),
            ("baud", "none (pseudo-terminal)" if dev.baud == 0 else str(dev.baud)),
            ("build", dev.build)]
    known = {"fw", "proto", "rate_hz", "led_ms", "led_pin", "baud", "build"}
    rows += [(k, v) for k, v in dev.fields.items() if k not in known]
    for k, v in rows:
        typer.echo(f"{k:<10} {v}")


@simulate_app.callback()
def simulate(
    ctx: typer.Context,
    profile: Path | None = typer.Option(
        None, "--profile", help="Force profile CSV (t_s,left_N,right_N); default: built-in."),
    seed: int = typer.Option(0, "--seed", help="Seed of the profile, sensors and faults."),
    ppm: float = typer.Option(250.0, "--ppm", help="MCU clock error in ppm."),
    speed: float = typer.Option(
        1.0, "--speed", help="1 = real time, 0 = as fast as the host reads."),
    corrupt_rate: float = typer.Option(
        0.0, "--corrupt-rate", help="Probability that a sample byte is corrupted (0..1)."),
    drop_rate: float = typer.Option(
        0.0, "--drop-rate", help="Probability that a sample byte is lost on the link (0..1)."),
    stall_at: float | None = typer.Option(
        None, "--stall-at", help="Stop sending for --stall-s seconds at this simulated time "
        "(s since the start), like a USB hiccup."),
    stall_s: float = typer.Option(
        2.0, "--stall-s", help="Length of the --stall-at stall (wall seconds at --speed 0)."),
    disconnect_at: float | None = typer.Option(
        None, "--disconnect-at", help="Close the port at this simulated time (s since the "
        "start), like pulling the cable; the simulator then exits."),
    rate_hz: int = typer.Option(100, "--rate", help="Initial sample rate, 10..1000 Hz."),
    duration_s: float | None = typer.Option(
        None, "--duration", help="Serve this many wall seconds, then exit (default: Ctrl-C)."),
    board: str = typer.Option(
        "virtual", "--board",
        help="virtual: the Python virtual firmware; uno-bootloader: a blank UNO with its "
        "bootloader in simavr, to flash with `rig flash --tool avrdude --port <path>`."),
    protocol: str | None = typer.Option(
        None, "--protocol", help="Play a participant who follows a grip protocol ('builtin' "
        "or a CSV t_s,target_N,phase) with a lag and an error, from the first sample streamed "
        "(as `rig record --protocol` shows it); instead of --profile."),
    protocol_seconds: float = typer.Option(
        100.0, "--protocol-seconds", help="Length of the built-in protocol, s (match rig "
        "record's --duration)."),
) -> None:
    """Serve the virtual firmware on a pseudo-terminal: prints the port path on stdout, then
    runs until Ctrl-C. Open it like a real port (rig info --port <path>, rig record ...).

    Example: rig simulate --seed 3 --ppm 300

    With --board uno-bootloader it serves a simulated UNO instead: an ATmega328P in simavr
    whose flash holds only Optiboot, reset each time a host opens the port (as DTR does).
    Flash it, then talk to the firmware:

      rig simulate --board uno-bootloader   (prints e.g. /dev/pts/4)

      rig flash --tool avrdude --port /dev/pts/4 && rig info --port /dev/pts/4
    """
    if ctx.invoked_subcommand is not None:
        return
    if board not in ("virtual", "uno-bootloader"):
        raise UsageError(f"unknown --board {board!r}: use virtual or uno-bootloader")
    if board == "uno-bootloader":
        _check_uno_options(profile, seed, ppm, corrupt_rate, rate_hz)
        _serve_uno(speed, duration_s)
        return
    opts = _VirtualOptions(
        profile=profile, seed=seed, ppm=ppm, speed=speed, corrupt_rate=corrupt_rate,
        drop_rate=drop_rate, stall_at=stall_at, stall_s=stall_s, disconnect_at=disconnect_at,
        rate_hz=rate_hz, duration_s=duration_s, protocol=protocol,
        protocol_seconds=protocol_seconds,
    )
    problems = _virtual_option_problems(opts)
    if problems:
        raise UsageError("; ".join(problems))
    _serve_virtual(_virtual_profile(profile, seed, protocol, protocol_seconds), opts)


def _check_uno_options(
    profile: Path | None, seed: int, ppm: float, corrupt_rate: float, rate_hz: int
) -> None:
    """Refuse the virtual rig's options on ``--board uno-bootloader``."""
    given = [name for name, value, default in (
        ("--profile", profile, None), ("--seed", seed, 0), ("--ppm", ppm, 250.0),
        ("--corrupt-rate", corrupt_rate, 0.0), ("--rate", rate_hz, 100)) if value != default]
    if given:
        raise UsageError(f"{', '.join(given)} apply to the virtual rig, not to --board "
                         "uno-bootloader (its firmware is whatever you flash)")


@dataclass(frozen=True)
class _VirtualOptions:
    """The options of `rig simulate` for the virtual rig (see its help)."""

    profile: Path | None
    seed: int
    ppm: float
    speed: float
    corrupt_rate: float
    drop_rate: float
    stall_at: float | None
    stall_s: float
    disconnect_at: float | None
    rate_hz: int
    duration_s: float | None
    protocol: str | None
    protocol_seconds: float


def _virtual_option_problems(o: _VirtualOptions) -> list[str]:
    """Every bad value among the virtual rig's options, one message each."""
    problems = []
    if not (o.speed >= 0 and math.isfinite(o.speed)):
        problems.append(f"--speed must be >= 0, got {o.speed}")
    for flag, rate in (("--corrupt-rate", o.corrupt_rate), ("--drop-rate", o.drop_rate)):
        if not 0.0 <= rate <= 1.0:
            problems.append(f"{flag} must be 0..1, got {rate}")
    for flag, v in (("--stall-at", o.stall_at), ("--disconnect-at", o.disconnect_at)):
        if v is not None and not (v >= 0 and math.isfinite(v)):
            problems.append(f"{flag} must be >= 0 s, got {v}")
    if not (o.stall_s >= 0 and math.isfinite(o.stall_s)):
        problems.append(f"--stall-s must be >= 0 s, got {o.stall_s}")
    if not 10 <= o.rate_hz <= 1000:
        problems.append(f"--rate must be 10..1000 Hz, got {o.rate_hz}")
    if not abs(o.ppm) < 1e5:
        problems.append(f"--ppm must be within +/-100000, got {o.ppm}")
    if o.duration_s is not None and not o.duration_s > 0:
        problems.append(f"--duration must be > 0 s, got {o.duration_s}")
    if o.protocol is not None and o.profile is not None:
        problems.append("give --profile or --protocol, not both")
    if not o.protocol_seconds > 0:
        problems.append(f"--protocol-seconds must be > 0, got {o.protocol_seconds}")
    return problems


def _virtual_profile(
    profile: Path | None, seed: int, protocol: str | None, protocol_seconds: float
) -> Any:
    """The force profile the virtual rig plays: a protocol follower, a CSV or the built-in."""
    from rig.sim.profiles import CsvProfile, builtin_profile

    if protocol is not None:
        from rig.grip_protocol import load_protocol
        from rig.sim.profiles import FollowerProfile
        from rig.sim.session import stream_aligned

        proto = load_protocol(protocol, seed=seed, duration_s=protocol_seconds)
        return stream_aligned(FollowerProfile(proto, seed, wobble=0.03))
    return (CsvProfile(profile, periodic=True) if profile is not None
            else builtin_profile(seed))


def _serve_virtual(prof: Any, o: _VirtualOptions) -> None:
    """Serve the virtual firmware on a pseudo-terminal until Ctrl-C, the duration or a
    disconnect, then print what it served and injected."""
    from rig.sim.firmware import FaultConfig, VirtualFirmware

    faults = FaultConfig(corrupt_rate=o.corrupt_rate, drop_rate=o.drop_rate,
                         stall_at_s=o.stall_at,
                         stall_s=o.stall_s if o.stall_at is not None else 0.0,
                         disconnect_at_s=o.disconnect_at)
    fw = VirtualFirmware(prof, seed=o.seed, clock_ppm=o.ppm, speed=o.speed, rate_hz=o.rate_hz,
                         faults=faults, keep_truth=False)
    port = fw.start()
    injecting = [name for name, on in (("corrupting bytes", o.corrupt_rate),
                                       ("dropping bytes", o.drop_rate),
                                       (f"a stall at {o.stall_at} s", o.stall_at is not None),
                                       (f"a disconnect at {o.disconnect_at} s",
                                        o.disconnect_at is not None)) if on]
    try:
        try:  # Ctrl-C at any moment from here on (even while the banner prints) ends cleanly
            typer.echo(port)
            say(f"virtual rig on [bold]{port}[/] (speed {o.speed:g}, clock {o.ppm:+g} ppm, seed "
                f"{o.seed}{''.join(', ' + x for x in injecting)}); "
                + ("Ctrl-C to stop" if o.duration_s is None else f"for {o.duration_s:g} s"))
            _wait_served(fw, o.duration_s)
        except KeyboardInterrupt:
            pass
    finally:
        fw.stop()
    st = fw.stats
    err(f"served {st.commands} commands, {st.samples_sent} samples"
        + (f", {st.samples_dropped} dropped (host too slow)" if st.samples_dropped else ""))
    err(injected_summary(st))


def _wait_served(fw: Any, duration_s: float | None) -> None:
    """Wait for the duration (None: forever), a disconnect or the firmware's error (raised)."""
    end = None if duration_s is None else time.monotonic() + duration_s
    while end is None or time.monotonic() < end:
        time.sleep(0.05 if end is None else min(0.05, max(end - time.monotonic(), 0)))
        if fw.error is not None:
            raise fw.error
        if fw.disconnected:
            say("the virtual rig disconnected (--disconnect-at)")
            break


def injected_summary(st: Any) -> str:
    """The faults a virtual firmware injected (its ``FirmwareStats``), in one line: what a
    user compares with ``rig inspect`` (each damaged sample frame is lost to the host, so it
    shows up as a missing sample of a gap, and as CRC errors or junk bytes)."""
    return (
        f"injected: {st.frames_damaged} sample frames damaged ({st.frames_corrupted} with "
        f"{st.bytes_corrupted} corrupted bytes, {st.frames_dropped_bytes} with "
        f"{st.bytes_dropped} dropped bytes), {st.stalls} stall{'s' if st.stalls != 1 else ''}, "
        f"{st.disconnects} disconnect{'s' if st.disconnects != 1 else ''}"
    )


def _serve_uno(speed: float, duration_s: float | None) -> None:
    """`rig simulate --board uno-bootloader`: run gf_uno, print its port, relay its events."""
    from rig.errors import RigError
    from rig.sim.uno import SimulatedUno

    if not (speed >= 0 and math.isfinite(speed)):
        raise UsageError(f"--speed must be >= 0, got {speed}")
    if duration_s is not None and not duration_s > 0:
        raise UsageError(f"--duration must be > 0 s, got {duration_s}")
    with SimulatedUno(speed=speed) as uno:
        try:  # Ctrl-C at any moment from here on ends cleanly
            typer.echo(uno.port)
            say(f"simulated UNO with its bootloader on [bold]{uno.port}[/] (speed {speed:g}); "
                f"flash it with: rig flash --tool avrdude --port {uno.port}; "
                + ("Ctrl-C to stop" if duration_s is None else f"for {duration_s:g} s"))
            shown = 0
            end = None if duration_s is None else time.monotonic() + duration_s
            while end is None or time.monotonic() < end:
                time.sleep(0.05)
                events = uno.events()
                for ev in events[shown:]:
                    if not ev.startswith("stopped"):
                        err(f"board: {ev}")
                shown = len(events)
                if not uno.running:
                    raise RigError(f"the simulated UNO stopped: {uno.log_tail()}")
        except KeyboardInterrupt:
            pass


def register(app: typer.Typer) -> None:
    """Add this module's commands to the `rig` app."""
    app.command("ports")(ports)
    app.command("info")(info)
    app.add_typer(simulate_app, name="simulate")
