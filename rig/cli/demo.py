"""`rig demo`: the main job end to end on the virtual rig (no hardware needed).

By default it runs the whole pipeline (rig.demo: two synthetic sessions, calibration, dataset
build, split, train, evaluate). ``--live`` instead starts the virtual firmware on a
pseudo-terminal, opens it with ``Rig.open`` like a real port and prints live samples.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import typer

from dataset.errors import UsageError
from rig.cli._common import err, say

_BAR = 24


def _bar(counts: int) -> str:
    n = round(min(max(counts, 0), 1023) / 1023 * _BAR)
    return "#" * n + "." * (_BAR - n)


def demo(
    output: Path | None = typer.Option(
        None, "-o", "--output", help="New folder for everything the demo writes "
        "(default: demo-output/<UTC timestamp>)."),
    duration: float = typer.Option(100.0, "--duration", help="Length of each session, s."),
    resolution: str = typer.Option(
        "", "--resolution", help="Video size WxH (default 640x360; 1920x1080 with --full)."),
    full: bool = typer.Option(False, "--full", help="Full HD 1920x1080 video, like the paper "
                              "(about 3x longer: 20-30 minutes on 2 cores)."),
    seed: int = typer.Option(1, "--seed", help="Seed of the first session (the second: +1)."),
    rig_seed: int = typer.Option(7, "--rig-seed", help="Seed of the virtual rig's FSR parts."),
    profile: str = typer.Option(
        "protocol", "--profile", help="Force profile of the sessions: protocol (a participant "
        "following the built-in grip protocol) or random (the earlier default)."),
    paper: bool = typer.Option(
        True, "--paper/--no-paper", help="Also train and evaluate the paper's method as "
        "published (rig train --preset paper) and print its table."),
    live: bool = typer.Option(False, "--live", help="Only stream live samples from the virtual "
                              "rig through the device API and print them."),
    seconds: float = typer.Option(3.0, "--seconds", help="--live: how long to stream (s)."),
    rate_hz: int = typer.Option(100, "--rate", help="--live: sample rate, 10..1000 Hz."),
    every: int = typer.Option(10, "--every", help="--live: one row per this many samples."),
    speed: float = typer.Option(1.0, "--speed", help="--live: 1 = real time, 0 = fast."),
) -> None:
    """Run the whole pipeline on the virtual rig: two synthetic 100 s sessions, calibration of
    both sensors, dataset build, split, train (the project's pipeline and the paper's), evaluate;
    prints the paper-style tables.

    Example: rig demo            (about 5-10 minutes on 2 cores)
    Example: rig demo --live --seconds 5 --every 20
    """
    if live:
        _live_table(seconds, rate_hz, every, seed, speed)
        return
    from rig.demo import DEMO_RESOLUTION, FULL_RESOLUTION, DemoConfig, default_out_dir, run_demo
    from rig.sim.session import parse_resolution

    size = parse_resolution(resolution) if resolution else (
        FULL_RESOLUTION if full else DEMO_RESOLUTION)
    config = DemoConfig(out_dir=output or default_out_dir(), duration_s=duration,
                        resolution=size, session_seeds=(seed, seed + 1), rig_seed=rig_seed,
                        profile=profile, paper=paper)
    run_demo(config, say)


def _live_table(seconds: float, rate_hz: int, every: int, seed: int, speed: float) -> None:
    """Run the virtual rig and print live samples (seq, MCU time, A0, A1, LED) as a table."""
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
