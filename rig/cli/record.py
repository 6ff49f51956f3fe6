"""`rig record` (stream the rig into a crash-safe HDF5 recording) and `rig inspect`.

Library code: rig/recorder.py (the loop), dataset/recording.py (the file format).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import typer
from rich.console import Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from dataset.errors import UsageError
from dataset.recording import RecordingWriteError
from rig.cli._common import err, err_console, print_json

_SPARK = "▁▂▃▄▅▆▇█"
#: full scale of the bars: 10-bit ADC codes, or newtons with a calibration
_FULL_COUNTS = 1023
_FULL_N = 20.0


def sparkline(values: np.ndarray, *, width: int = 32, lo: float = 0.0, hi: float = 1023.0) -> str:
    """A one-line sparkline of the last ``width`` values scaled from ``lo`` to ``hi``."""
    v = np.asarray(values, dtype=float)[-width:]
    if v.size == 0:
        return ""
    span = hi - lo if hi > lo else 1.0
    idx = np.clip(((v - lo) / span * (len(_SPARK) - 1)).round(), 0, len(_SPARK) - 1)
    return "".join(_SPARK[int(i)] for i in idx)


def bar(fraction: float, *, width: int = 20) -> str:
    """A horizontal bar ``width`` characters wide, ``fraction`` in [0, 1] filled."""
    f = min(max(float(fraction), 0.0), 1.0)
    n = round(f * width)
    return "█" * n + "·" * (width - n)


def render_status(status: Any, output: str) -> Group:
    """The live view of one :class:`rig.recorder.RecordStatus`."""
    el = status.elapsed_s
    head = Text()
    head.append("● REC ", style="bold red")
    head.append(f"{output}  ")
    head.append(f"elapsed {int(el // 60):02d}:{el % 60:04.1f}")
    head.append(f"  (MCU {status.mcu_elapsed_s:.1f} s")
    head.append(f" of {status.duration_s:g} s)" if status.duration_s else ")")
    if status.led is None:
        head.append("   LED -")
    elif status.led:
        head.append("   LED ", style="")
        head.append("● on", style="bold green")
    else:
        head.append("   LED ○ off")
    health = Text(
        f"samples {status.n_samples}   rate {status.rate_hz:7.1f} Hz"
        + (f"   camera {status.camera_frames} frames" if status.camera_frames else "")
        + f"\ngaps {status.gaps} ({status.samples_missing} missing)   "
        f"CRC errors {status.crc_errors}   junk {status.junk_bytes} B   "
        f"overflows {status.overflows}   stalls {status.stalls}"
    )
    table = Table.grid(padding=(0, 2))
    for _ in range(4):
        table.add_column()
    hist = status.history_adc
    for i, name in enumerate(("left (A0)", "right (A1)")):
        if status.last_adc is None:
            table.add_row(name, "-", "", "")
            continue
        counts = status.last_adc[i]
        if status.force_N is not None:
            value = f"{status.force_N[i]:6.2f} N ({counts:4d})"
            frac = status.force_N[i] / _FULL_N
        else:
            value = f"{counts:4d} counts"
            frac = counts / _FULL_COUNTS
        table.add_row(name, value, bar(frac), sparkline(hist[:, i]) if hist.size else "")
    parts: list[Any] = [head, health, table]
    guide = getattr(status, "guide", None)
    if guide is not None:
        parts.append(render_guide(guide, status.force_N))
    if status.stalled:
        parts.append(Text(f"STALLED: no sample for {status.stall_s:.1f} s", style="bold yellow"))
    return Group(*parts)


def render_guide(guide: dict[str, Any], force_N: tuple[float, float] | None) -> Table:
    """The protocol's part of the live view: the target to follow and the force beside it."""
    t = Table.grid(padding=(0, 2))
    for _ in range(3):
        t.add_column()
    target = guide["target_N"]
    phase = Text(f"{guide['phase']}", style="bold cyan")
    if guide.get("next_phase"):
        phase.append(f"  ({guide['phase_left_s']:.1f} s, then {guide['next_phase']})",
                      style="")
    t.add_row(Text("TARGET", style="bold cyan"), f"{target:6.2f} N", bar(target / _FULL_N))
    if force_N is not None:
        mean = 0.5 * (force_N[0] + force_N[1])
        t.add_row("you (mean)", f"{mean:6.2f} N", bar(mean / _FULL_N))
    else:
        t.add_row("you (mean)", "- (give --calibration to see newtons)", "")
    t.add_row("phase", phase, f"protocol ends in {guide['protocol_left_s']:.0f} s")
    return t


def status_line(status: Any) -> str:
    """One line of status for logs (no terminal)."""
    led = "-" if status.led is None else ("on" if status.led else "off")
    chans = "-"
    if status.last_adc is not None:
        if status.force_N is not None:
            chans = f"left={status.force_N[0]:.2f} N right={status.force_N[1]:.2f} N"
        else:
            chans = f"left={status.last_adc[0]} right={status.last_adc[1]}"
    guide = getattr(status, "guide", None)
    target = "" if guide is None else f" target={guide['target_N']:.2f} N ({guide['phase']})"
    return (
        f"t={status.elapsed_s:.1f} s samples={status.n_samples} rate={status.rate_hz:.1f} Hz "
        f"LED={led} gaps={status.gaps} missing={status.samples_missing} "
        f"crc={status.crc_errors} stalls={status.stalls} {chans}{target}"
    )


def _parse_camera(value: str) -> int | None:
    v = value.strip().lower()
    if v in ("", "none", "off"):
        return None
    try:
        index = int(v)
    except ValueError:
        raise UsageError(
            f"--camera must be a camera index (0, 1, ...) or 'none', got {value!r}"
        ) from None
    if index < 0:
        raise UsageError(f"--camera must be >= 0 or 'none', got {value!r}")
    return index


def record_cmd(
    port: str = typer.Option(..., "--port", "-p", help="Serial port or URL of the rig (pty too)."),
    output: Path = typer.Option(..., "--output", "-o", help="Recording to write (.h5)."),
    duration: float | None = typer.Option(
        None, "--duration", "-d", help="Stop after this many seconds (MCU clock). Default: Ctrl-C."
    ),
    led_ms: int = typer.Option(100_000, "--led-ms", help="LED on-time from the first sample, ms."),
    rate: int = typer.Option(100, "--rate", help="Sample rate, 10..1000 Hz."),
    sync: str = typer.Option(
        "coded", "--sync",
        help="LED sync: 'coded' (dark marks coding the session, docs/sync.md) or 'pulse' "
        "(one on/off pulse, as in the paper).",
    ),
    subject: str = typer.Option("", "--subject", help="Subject id, stored in the file."),
    notes: str = typer.Option("", "--notes", help="Free-text notes, stored in the file."),
    camera: str = typer.Option(
        "none", "--camera", help="Webcam index to capture beside the recording, or 'none'."
    ),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing output file."),
    calibration: Path | None = typer.Option(
        None, "--calibration", help="Calibration JSON: show the live force in newtons."
    ),
    protocol: str | None = typer.Option(
        None, "--protocol", help="Guide the participant: a grip protocol, 'builtin' or a CSV "
        "file (t_s,target_N,phase). The live view shows the target force beside the "
        "participant's; targets and phase changes are stored as events. Without --duration "
        "the recording ends with the protocol."),
    protocol_seed: int = typer.Option(
        0, "--protocol-seed", help="Seed of the built-in protocol's order and timing."),
    max_samples: int | None = typer.Option(
        None, "--max-samples", help="Stop after this many samples.", hidden=True
    ),
    min_free_mb: float = typer.Option(
        64.0, "--min-free-mb", help="Stop cleanly when less disk space is free, MiB.",
        hidden=True,
    ),
    lsl: bool = typer.Option(
        False, "--lsl", help="Also publish the samples as a Lab Streaming Layer stream (newtons "
        "with --calibration, else counts; stamped from the MCU clock). It never slows the file."
    ),
    lsl_name: str = typer.Option("gripforce-fsr", "--lsl-name", help="LSL stream name."),
) -> None:
    """Record the rig's two FSR channels to a crash-safe HDF5 file until Ctrl-C or --duration.

    With --protocol the participant follows a target force shown in the live view (the
    built-in protocol: holds at 2-14 N, clench cycles and ramps, every level in every third of
    the session, so any test block's range is also in the training frames).

    Example: rig record --port /dev/ttyACM0 -o s01.h5 --subject s01 --duration 120

    Example: rig record -p /dev/ttyACM0 -o s02.h5 --calibration cal.json --protocol builtin

    With --lsl, LabRecorder (or any LSL inlet) sees a 2-channel stream of type Force named
    gripforce-fsr (docs/live.md).
    """
    from rig.recorder import RecordConfig

    guide, duration, led_ms = _load_guide(protocol, protocol_seed, duration, led_ms)
    config = RecordConfig(
        port=port,
        output=output,
        duration_s=duration,
        max_samples=max_samples,
        rate_hz=rate,
        led_ms=led_ms,
        sync=sync,
        subject=subject,
        notes=notes,
        camera=_parse_camera(camera),
        force=force,
        calibration=calibration,
        min_free_bytes=int(min_free_mb * 2**20),
        protocol=guide,
    )
    outlet = None
    if lsl:
        from rig.lsl import FsrOutlet, newtons_function

        outlet = FsrOutlet(name=lsl_name, to_newtons=newtons_function(calibration))
    result = _record_until_signal(config, output.name, outlet)
    _report_record(result, outlet, lsl_name)


def _load_guide(
    protocol: str | None, protocol_seed: int, duration: float | None, led_ms: int
) -> tuple[Any, float | None, int]:
    """The grip protocol of ``--protocol`` (None without it) and the duration and LED on-time
    it implies: the protocol's length without --duration, the LED on for the whole of it."""
    if protocol is None:
        return None, duration, led_ms
    from rig.grip_protocol import load_protocol

    guide = load_protocol(protocol, seed=protocol_seed,
                          duration_s=duration if duration is not None else 100.0)
    if duration is None:
        duration = guide.duration_s
    if led_ms < duration * 1000:
        led_ms = int(round(duration * 1000))
    return guide, duration, led_ms


def _record_until_signal(config: Any, name: str, outlet: Any | None) -> Any:
    """Record with the live view; the first SIGINT/SIGTERM stops the recording cleanly, a
    second one stops it harder. A broken HDF5 file exits at once (see :func:`_exit_now`)."""
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        if stop.is_set():  # a second Ctrl-C: stop harder (the file is still closed in finally)
            raise KeyboardInterrupt
        stop.set()

    in_main = threading.current_thread() is threading.main_thread()
    old: dict[int, Any] = {}
    if in_main:
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, on_signal)
    try:
        return _record_with_view(config, stop, name, outlet)
    except RecordingWriteError as exc:
        if exc.hdf5_broken:
            err(f"error: {exc}")
            _exit_now(1)
        raise
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _report_record(result: Any, outlet: Any | None, lsl_name: str) -> None:
    """The closing lines of `rig record` on stderr; exit 1 when the recording failed."""
    err(
        f"{result.n_samples} samples ({result.duration_s:.2f} s MCU time) written to "
        f"{result.path}: {result.gaps} gaps ({result.samples_missing} missing), "
        f"{result.crc_errors} CRC errors, {result.stalls} stalls; ended by {result.end_reason}"
    )
    if result.extra.get("session_id") is not None:
        err(f"sync {result.extra.get('sync_mode')}, session id {result.extra['session_id']}")
    if result.video_path is not None:
        err(f"{result.camera_frames} camera frames in {result.video_path}")
    if outlet is not None:
        lsl_err = result.extra.get("outlet_error")
        err(f"LSL stream {lsl_name!r}: {result.extra.get('outlet_dropped', 0)} chunks dropped"
            + (f"; {lsl_err}" if lsl_err else ""))
    if not result.ok:
        err(f"error: {result.message}")
        if result.hdf5_broken:
            _exit_now(1)
        raise typer.Exit(1)


def _exit_now(code: int) -> None:
    """After a failed HDF5 write, leave without running the library's exit handlers (h5py 3.16
    / HDF5 2.0 crash closing such a file); the file on disk is as the last flush left it."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _record_with_view(
    config: Any, stop: threading.Event, name: str, outlet: Any | None = None
) -> Any:
    """Run the recorder with the live view (terminal) or plain status lines (log/pipe)."""
    from rig.recorder import record

    if err_console.is_terminal:
        live = Live(console=err_console, transient=False, auto_refresh=False)

        def on_live(status: Any) -> None:
            for m in status.messages:
                live.console.print(m, markup=False, highlight=False)
            live.update(render_status(status, name), refresh=True)

        with live:
            return record(config, stop=stop, on_status=on_live, outlet=outlet)

    last = {"t": 0.0}  # a log file or a pipe: messages at once, a status line every 10 s

    def on_log(status: Any) -> None:
        for m in status.messages:
            err(m)
        if status.elapsed_s - last["t"] >= 10.0:
            last["t"] = status.elapsed_s
            err(status_line(status))

    return record(config, stop=stop, on_status=on_log, outlet=outlet)


def inspect_cmd(
    path: Path = typer.Argument(..., help="A recording (.h5) made by `rig record`."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Summarise a recording: duration, samples, rate, gaps, errors, LED edges, schema version.

    Example: rig inspect s01.h5 --json
    """
    from dataset.recording import Recording

    s = Recording.open(path).summary()
    if as_json:
        print_json(s)
        return
    lines = [
        f"file            {s['path']}",
        f"schema          {s['schema']} v{s['schema_version']}"
        + ("" if s["complete"] else f"  (NOT closed cleanly: {s['recovered_note']})"),
        f"subject         {s['subject'] or '-'}   start {s['start_utc'] or '-'}",
        f"firmware        {s['firmware_version'] or '-'}",
        f"duration        {s['duration_s']:.3f} s (MCU clock), {s['host_duration_s']:.3f} s host",
        f"samples         {s['samples']}",
        f"rate            {_fmt(s['rate_hz_measured'])} Hz measured, "
        f"{_fmt(s['rate_hz_nominal'])} Hz nominal",
        f"gaps            {s['gaps']} ({s['samples_missing']} samples missing)",
        f"errors          {s['crc_errors']} CRC, {s['junk_bytes']} junk bytes, "
        f"{s['overflows']} overflows, {s['stalls']} stalls",
        f"LED on          {_fmt(s['led_on_s'])} s (t_mcu_us {_fmt(s['led_on_mcu_us'])})"
        + (f"  ({s['led_glitches']} one-sample LED flips ignored)" if s["led_glitches"] else ""),
        f"LED off         {_fmt(s['led_off_s'])} s (t_mcu_us {_fmt(s['led_off_mcu_us'])})",
        f"sync            {s['sync_mode']}, session_id {_fmt(s['session_id'])}"
        + ("" if s["sync_marks"] is None else f", {s['sync_marks']} marks"),
        f"ended by        {s['end_reason'] or '-'}",
    ]
    if s["camera_frames"] is not None:
        lines.append(f"camera frames   {s['camera_frames']}")
    typer.echo("\n".join(lines))


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the `rig` app."""
    app.command("record")(record_cmd)
    app.command("inspect")(inspect_cmd)
