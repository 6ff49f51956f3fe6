"""`rig live`: grip force from a camera as it happens (library code: rig/live.py,
estimators/live.py; LSL: rig/lsl.py)."""

from __future__ import annotations

import math
import signal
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
from rig.cli._common import err, err_console, print_json
from rig.cli.record import bar, sparkline


def render_live(st: Any, source: str, full_scale_N: float) -> Group:
    """The live view: current force per stream, sparkline, frame rate, latency, drops."""
    head = Text()
    head.append("● LIVE ", style="bold green")
    head.append(f"{source}  frames {st.frames}  ")
    head.append(f"{st.fps:5.1f} fps (source {st.source_fps:.2f})  ")
    head.append(f"latency {st.latency_ms:5.1f} ms (p95 {st.latency_p95_ms:5.1f})  ")
    head.append(f"dropped {st.dropped}", style="bold yellow" if st.dropped else "")
    table = Table.grid(padding=(0, 2))
    for _ in range(4):
        table.add_column()
    last = st.last or {}
    for key, name, unit, hi in (("fused_N", "fused", "N", full_scale_N),
                                ("spatial_N", "spatial", "N", full_scale_N),
                                ("temporal_dN", "temporal", "N/frame", None)):
        v = last.get(key, float("nan"))
        hist = np.asarray(st.history.get(key, []), float)
        hist = hist[np.isfinite(hist)]
        if hi is None:
            span = float(np.max(np.abs(hist))) if hist.size else 1.0
            lo, top = -span, span
        else:
            lo, top = 0.0, hi
        shown = f"{v:7.3f} {unit}" if math.isfinite(v) else "      - "
        table.add_row(name, shown, bar(v / hi) if hi and math.isfinite(v) else " " * 20,
                      sparkline(hist, lo=lo, hi=top) if hist.size else "")
    parts: list[Any] = [head, table]
    if last and last.get("reason"):
        parts.append(Text(f"no estimate: {last['reason']}", style="yellow"))
    if st.lsl_consumers or st.lsl_dropped:
        parts.append(Text(f"LSL: {'consumer connected' if st.lsl_consumers else 'no consumer'}"
                          f", {st.lsl_dropped} dropped"))
    return Group(*parts)


def live_cmd(
    model_dir: Path = typer.Argument(..., help="Model directory (rig train --filter causal)."),
    camera: str = typer.Option(
        "0", "--camera", "-c", help="Camera index (0, 1, ...), stream URL (rtsp://, tcp://...) "
        "or a video file."),
    realtime: bool = typer.Option(
        False, "--realtime", help="Play a video file at its own frame rate (dropping frames "
        "when behind, like a camera); without it every frame is estimated, as fast as it goes."),
    output: Path | None = typer.Option(
        None, "-o", "--output", help="CSV of what was shown: one row per estimated frame."),
    overlay: Path | None = typer.Option(
        None, "--overlay", help="Write the video with the force drawn on it (.mp4)."),
    lsl: bool = typer.Option(
        False, "--lsl", help="Publish spatial, temporal and fused force as a Lab Streaming "
        "Layer stream (type Force), stamped with each frame's capture time."),
    lsl_name: str = typer.Option("gripforce-live", "--lsl-name", help="LSL stream name."),
    full_scale: float = typer.Option(
        0.0, "--full-scale", help="Force of a full bar, N (0: the training labels' peak)."),
    stall_s: float = typer.Option(
        5.0, "--stall", help="A camera that sends nothing for this long counts as lost, s."),
    max_frames: int | None = typer.Option(None, "--max-frames", hidden=True),
    as_json: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
) -> None:
    """Estimate grip force from a camera as it happens (the causal path of rig predict).

    Shows the force, frame rate, latency and dropped frames; Ctrl-C ends it.

    Example: rig live model/ --camera 0 -o forces.csv --lsl

    Example (a recorded video played as a camera): rig live model/ --camera MVI_0001.MOV
    --realtime --overlay forces.mp4
    """
    from estimators.live import CausalPredictor
    from estimators.train import ForceModel
    from rig.live import (
        CsvSink,
        FrameSource,
        OverlaySink,
        live_outlet,
        parse_source,
        source_warnings,
    )

    if not stall_s > 0:
        raise UsageError(f"--stall must be > 0 s, got {stall_s}")
    src = parse_source(camera)
    for p, opt in ((output, "-o"), (overlay, "--overlay")):
        if p is not None and p.exists():
            raise UsageError(f"{str(p)!r} exists; choose another {opt} or remove it")
    model = ForceModel.load(model_dir)
    source = FrameSource(src, realtime=realtime, stall_s=stall_s)
    sinks: list[Any] = []
    predictor = None
    try:
        fps = source.fps if source.fps > 0 else 30.0
        predictor = CausalPredictor(model, fps)
        first = source.peek()
        if first is None:
            raise UsageError(f"--camera {camera!r} gave no frame")
        size = (first.image.shape[1], first.image.shape[0])
        for w in source_warnings(model, model_dir, size, source.fps, first.image):
            err(f"warning: {w}")
        peak = float((model.info.get("training") or {}).get("peak_force_N") or 0.0)
        full = full_scale if full_scale > 0 else (peak or 10.0)
        csv_sink = CsvSink(output) if output is not None else None
        sinks.append(csv_sink)
        ov = OverlaySink(overlay, size, fps, full) if overlay is not None else None
        sinks.append(ov)
        outlet = live_outlet(lsl_name, fps, str(model_dir)).start() if lsl else None
        sinks.append(outlet)
        result = _run_with_view(predictor, source, csv_sink, ov, outlet, camera, full,
                                max_frames)
    finally:
        for s in sinks:
            if s is not None:
                s.close()
        source.close()
        if predictor is not None:
            predictor.close()
    lat = result.latency_ms
    lat_note = (f"latency median {np.median(lat):.1f} ms, p95 {np.percentile(lat, 95):.1f} ms, "
                f"max {np.max(lat):.1f} ms" if lat.size else "no frame estimated")
    err(f"{result.frames} frames estimated at {result.fps:.1f} fps "
        f"(source {source.fps:.3f} fps), {result.dropped} dropped; {lat_note}")
    if output is not None:
        err(f"wrote {output}")
    if overlay is not None:
        err(f"wrote {overlay}")
    if lsl:
        err(f"LSL stream {lsl_name!r}: {result.lsl_dropped} samples dropped")
    if as_json:
        print_json({
            "reason": result.reason, "message": result.message, "frames": result.frames,
            "dropped": result.dropped, "fps": result.fps, "source_fps": source.fps,
            "latency_ms": {"median": float(np.median(lat)) if lat.size else None,
                           "p95": float(np.percentile(lat, 95)) if lat.size else None,
                           "max": float(np.max(lat)) if lat.size else None},
            "lsl_dropped": result.lsl_dropped,
        })
    if result.reason == "camera_lost":
        err(f"error: {result.message}; what came before is written. Check the camera or "
            "stream and start rig live again")
        raise typer.Exit(1)


def _run_with_view(predictor: Any, source: Any, csv_sink: Any, ov: Any, outlet: Any,
                   name: str, full: float, max_frames: int | None) -> Any:
    """run_live with Ctrl-C as a clean stop, and the live view (terminal) or status lines."""
    from rig.live import run_live

    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    old: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, on_signal)
    kw = dict(csv_sink=csv_sink, overlay=ov, outlet=outlet, stop=stop, max_frames=max_frames)
    try:
        if err_console.is_terminal:
            view = Live(console=err_console, transient=False, auto_refresh=False)

            def on_live(st: Any) -> None:
                for m in st.messages:
                    view.console.print(m, markup=False, highlight=False)
                view.update(render_live(st, name, full), refresh=True)

            with view:
                return run_live(predictor, source, on_status=on_live, **kw)
        last = {"n": 0}

        def on_log(st: Any) -> None:  # a pipe or a log: a line every ~10 s
            for m in st.messages:
                err(m)
            if st.frames - last["n"] >= max(1, int(10 * (st.source_fps or 30))):
                last["n"] = st.frames
                f = (st.last or {}).get("fused_N", float("nan"))
                err(f"frames={st.frames} fps={st.fps:.1f} latency={st.latency_ms:.1f} ms "
                    f"dropped={st.dropped} fused={f:.3f} N")

        return run_live(predictor, source, on_status=on_log, **kw)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def register(app: typer.Typer) -> None:
    """Add `rig live` to the `rig` app."""
    app.command("live")(live_cmd)
