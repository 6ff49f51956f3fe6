"""`rig demo`: the virtual rig end to end through the real device API (no hardware needed).

For now it starts the virtual firmware on a pseudo-terminal, opens it with ``Rig.open`` like a
real port and prints a few seconds of live samples as a table.
"""

from __future__ import annotations

import math
import time

import typer

from dataset.errors import UsageError
from rig.cli._common import err, say

_BAR = 24


def _bar(counts: int) -> str:
    n = round(min(max(counts, 0), 1023) / 1023 * _BAR)
    return "#" * n + "." * (_BAR - n)


def demo(
    seconds: float = typer.Option(3.0, "--seconds", help="How long to stream (wall seconds)."),
    rate_hz: int = typer.Option(100, "--rate", help="Sample rate, 10..1000 Hz."),
    every: int = typer.Option(10, "--every", help="Print one row per this many samples."),
    seed: int = typer.Option(0, "--seed", help="Seed of the virtual rig."),
    speed: float = typer.Option(1.0, "--speed", help="1 = real time, 0 = as fast as possible."),
) -> None:
    """Run the virtual rig and print live samples (seq, MCU time, A0, A1, LED) as a table.

    Example: rig demo --seconds 5 --every 20
    """
    from rig.device import Rig
    from rig.sim.firmware import VirtualFirmware

    problems = []
    if not (seconds > 0 and math.isfinite(seconds)):
        problems.append(f"--seconds must be > 0, got {seconds}")
    if not 10 <= rate_hz <= 1000:
        problems.append(f"--rate must be 10..1000 Hz, got {rate_hz}")
    if every < 1:
        problems.append(f"--every must be >= 1, got {every}")
    if not (speed >= 0 and math.isfinite(speed)):
        problems.append(f"--speed must be >= 0, got {speed}")
    if problems:
        raise UsageError("; ".join(problems))
    led_ms = max(1, int(seconds * 1000 * 2 / 3))
    with VirtualFirmware(seed=seed, speed=speed, keep_truth=False) as fw, \
            Rig.open(fw.port) as rig:
        info = rig.info()
        say(f"virtual rig on [bold]{fw.port}[/]: firmware {info.firmware_version}, protocol "
            f"{info.protocol_version}; streaming {rate_hz} Hz for {seconds:g} s "
            f"(LED on for the first {led_ms} ms)")
        rig.set_rate(rate_hz)
        typer.echo(f"{'seq':>6} {'t_mcu_s':>10} {'A0':>5} {'A1':>5} {'LED':>4}  "
                   f"{'left (A0)':<{_BAR}}  {'right (A1)':<{_BAR}}")
        rig.start(led_ms=led_ms)
        n = 0
        t_mcu0: int | None = None
        mcu_target_us = seconds * 1e6 if speed == 0 else None
        end = time.monotonic() + seconds
        done = False
        while not done:
            for s in rig.read(timeout_s=0.1):
                if t_mcu0 is None:
                    t_mcu0 = s.t_mcu_us
                if n % every == 0:
                    t = ((s.t_mcu_us - t_mcu0) % 2**32) * 1e-6
                    typer.echo(f"{s.seq:>6} {t:>10.3f} {s.adc0:>5} {s.adc1:>5} "
                               f"{'on' if s.led else 'off':>4}  {_bar(s.adc0)}  {_bar(s.adc1)}")
                n += 1
                if mcu_target_us is not None and (s.t_mcu_us - t_mcu0) % 2**32 >= mcu_target_us:
                    done = True
                    break
            if mcu_target_us is None and time.monotonic() >= end:
                done = True
        stop = rig.stop()
        st = rig.stats
    err(f"{n} samples read, {stop['samples']} sent; gaps {st.seq_gaps}, "
        f"CRC errors {st.crc_errors}, overflows {stop['overflows']}")


def register(app: typer.Typer) -> None:
    """Add this module's commands to the `rig` app."""
    app.command("demo")(demo)
