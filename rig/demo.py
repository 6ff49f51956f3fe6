"""`rig demo`: the main job end to end on the virtual rig, no hardware.

Stages (each prints what it did):
1. two synthetic sessions like the paper's two videos (one bench rig, two recordings):
   video.mov + recording.h5 (the real recorder against the virtual firmware) + truth.h5;
2. calibration of both virtual sensors through the real command path (the demo plays the
   person who places the loads: it sets the virtual rig's force at each prompt);
3. `rig dataset build` for each session (LED sync, clock alignment, labels in newtons);
4. `rig dataset split` (one contiguous 25 s test block per episode, 1 s guards);
5. `rig train` twice: the project's pipeline and ``--preset paper`` (the paper's method as
   published), 6. `rig evaluate` of both (the paper-style tables side by side, in N^2 and in
   ADC counts^2, on all test frames and on the covered ones; the reports with plots).

Stages 3-6 run the very commands a user types (``rig.cli.run``), so the demo also shows
them; the command lines are printed before each stage.
"""

from __future__ import annotations

import datetime as _dt
import math
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from dataset.errors import GripforceError, UsageError

#: The demo's default resolution (the full camera resolution with ``--full``).
DEMO_RESOLUTION = (640, 360)
FULL_RESOLUTION = (1920, 1080)


@dataclass(frozen=True, kw_only=True)
class DemoConfig:
    """What `rig demo` runs."""

    # Output folder; must not exist yet or be empty (nothing is ever overwritten).
    out_dir: Path
    # Length of each session's recording (the LED on-time), seconds (the paper: 100 s).
    duration_s: float = 100.0
    # Video resolution (width, height).
    resolution: tuple[int, int] = DEMO_RESOLUTION
    # One seed per session (scene, hand, lighting, profile, clocks).
    session_seeds: tuple[int, ...] = (1, 2)
    # Seed of the virtual rig's two FSR parts (shared by all sessions, like one bench rig).
    rig_seed: int = 7
    # Calibration loads, newtons.
    loads_N: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0, 15.0)
    # Test block per episode and guard gap, seconds.
    test_seconds: float = 25.0
    guard_seconds: float = 1.0
    # Also train and evaluate the paper's method as published (rig train --preset paper).
    paper: bool = True
    # Force profile of the sessions (rig.sim.profiles.PROFILE_NAMES): "protocol" (default) or
    # "random" (the default before the grip protocol).
    profile: str = "protocol"

    def __post_init__(self) -> None:
        if not self.duration_s > 0:
            raise UsageError(f"--duration must be > 0 s, got {self.duration_s}")
        from rig.sim.profiles import PROFILE_NAMES

        if self.profile not in PROFILE_NAMES:
            raise UsageError(f"--profile must be one of {', '.join(PROFILE_NAMES)}, got "
                             f"{self.profile!r}")
        if len(self.session_seeds) < 1:
            raise UsageError("at least one session is needed")
        if self.test_seconds + 2 * self.guard_seconds >= self.duration_s:
            raise UsageError(
                f"--duration {self.duration_s:g} s is too short for a {self.test_seconds:g} s "
                f"test block with {self.guard_seconds:g} s guards"
            )


def default_out_dir() -> Path:
    """``demo-output/<UTC timestamp>``: a new folder per run, so nothing is overwritten."""
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%d-%H%M%S")
    return Path("demo-output") / stamp


def _cli(args: list[str], say: Callable[[str], None]) -> None:
    """Run one `rig` command line in-process, as a user would type it."""
    from rig.cli import run

    say(f"[dim]$ rig {' '.join(args)}[/]")
    code = run(args)
    if code != 0:
        raise GripforceError(f"demo stage failed: `rig {' '.join(args)}` exited {code}")


def _start_cli(args: list[str], log: Path) -> tuple[subprocess.Popen, Path]:
    """Start one `rig` command line in a child process, its output into ``log``."""
    code = "import sys; from rig.cli import run; sys.exit(run(sys.argv[1:]))"
    with open(log, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-c", code, *args], stdout=fh,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    return proc, log


def _finish_cli(args: list[str], run: tuple[subprocess.Popen, Path],
                say: Callable[[str], None]) -> None:
    """Wait for a command of :func:`_start_cli`, then print it and its output."""
    proc, log = run
    code = proc.wait()
    say(f"[dim]$ rig {' '.join(args)}[/]")
    text = log.read_text(errors="replace").rstrip("\n")
    if text:
        print(text, file=sys.stderr, flush=True)
    if code != 0:
        raise GripforceError(f"demo stage failed: `rig {' '.join(args)}` exited {code} "
                             f"(its output: {log})")


def calibrate_virtual_rig(
    out: Path, *, rig_seed: int, loads_N: tuple[float, ...], say: Callable[[str], None]
) -> Path:
    """Calibrate both sensors of the virtual rig with seed ``rig_seed``; returns cal.json."""
    from rig.calibrate import PromptRequest, SessionConfig, calibrate_port
    from rig.sim.firmware import VirtualFirmware
    from rig.sim.fsr import make_sensor_pair
    from rig.sim.profiles import ManualProfile

    profile = ManualProfile()
    left, right = make_sensor_pair(rig_seed)
    config = SessionConfig(
        sensors=("left", "right"),
        loads_N=loads_N,
        sensor_ids={"left": f"virtual-{rig_seed}-A0", "right": f"virtual-{rig_seed}-A1"},
    )

    def place_load(req: PromptRequest) -> None:
        # The person at the bench: put the load on the named sensor, nothing on the other.
        f = (req.load_N, 0.0) if req.sensor == "left" else (0.0, req.load_N)
        profile.set(*f)

    with VirtualFirmware(profile, seed=rig_seed, speed=0, fsr_left=left, fsr_right=right,
                         keep_truth=False) as fw:
        result = calibrate_port(fw.port, config, prompt=place_load)
    path = out / "cal.json"
    result.calibration.save(path)
    for name, curve in result.calibration.sensors.items():
        res = curve.info.get("residuals", {})
        hyst = curve.info.get("hysteresis", {})
        band = hyst.get("band_N")
        say(f"  {name}: model {curve.model}, calibrated {curve.range_N[0]:g}..{curve.range_N[1]:g}"
            f" N, fit RMS {res.get('rms_N', float('nan')):.3f} N"
            + (f", hysteresis band +/-{band:.2f} N" if band is not None else ""))
    return path


def run_demo(config: DemoConfig, say: Callable[[str], None]) -> Path:
    """Run every stage; returns the report folder."""
    from rig.sim.profiles import named_profile
    from rig.sim.session import simulate_session

    out = config.out_dir
    if out.exists() and any(out.iterdir()):
        raise UsageError(f"{out} exists and is not empty; choose another --output")
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    n = len(config.session_seeds)
    w, h = config.resolution

    say(f"[bold]1/6 sessions[/]: {n} synthetic sessions of {config.duration_s:g} s at {w}x{h} "
        f"into {out} (profile: {config.profile})")
    sessions = []
    for i, seed in enumerate(config.session_seeds, 1):
        t0 = time.perf_counter()
        res = simulate_session(out / f"session{i}", duration_s=config.duration_s, seed=seed,
                               resolution=config.resolution, rig_seed=config.rig_seed,
                               preview=(i == 1),
                               profile=named_profile(config.profile, seed, config.duration_s))
        sessions.append(res)
        say(f"  session{i} (seed {seed}): {res.n_frames} frames, {res.n_samples} samples, "
            f"MCU clock {1e6 * (1 / res.video_from_mcu_scale - 1):+.0f} ppm, camera started "
            f"{res.led_on_video_s:.2f} s before the LED ({time.perf_counter() - t0:.0f} s)")

    say("[bold]2/6 calibration[/]: both virtual sensors, loads "
        + ", ".join(f"{v:g}" for v in config.loads_N) + " N, up and down")
    t0 = time.perf_counter()
    cal = calibrate_virtual_rig(out, rig_seed=config.rig_seed, loads_N=config.loads_N, say=say)
    say(f"  wrote {cal} ({time.perf_counter() - t0:.0f} s)")

    say("[bold]3/6 dataset build[/]: LED sync, clock alignment, labels in newtons")
    episodes = []
    for i, res in enumerate(sessions, 1):
        ep = out / f"episode{i}.h5"
        _cli(["dataset", "build", "--recording", str(res.recording_path), "--video",
              str(res.video_path), "--calibration", str(cal), "-o", str(ep)], say)
        episodes.append(ep)

    say("[bold]4/6 split[/]: one contiguous test block per episode, guard gaps")
    split = out / "split.json"
    _cli(["dataset", "split", *map(str, episodes), "-o", str(split), "--test-seconds",
          f"{config.test_seconds:g}", "--guard-seconds", f"{config.guard_seconds:g}"], say)

    say("[bold]5/6 train[/]: spatial + temporal streams, Kalman fusion (train frames only)"
        + ("; then the paper's method as published (--preset paper)" if config.paper else ""))
    model = out / "model"
    paper_model = out / "model-paper"
    paper_args = ["train", str(split), "-o", str(paper_model), "--preset", "paper"]
    # the paper's training runs beside the project's (its feature extraction fills the cores
    # the project's model fitting leaves idle); its output is printed after the project's
    paper_run = _start_cli(paper_args, out / "train-paper.log") if config.paper else None
    try:
        _cli(["train", str(split), "-o", str(model)], say)
        if paper_run is not None:
            _finish_cli(paper_args, paper_run, say)
            paper_run = None
    finally:
        if paper_run is not None:
            paper_run[0].kill()
            paper_run[0].wait()

    say("[bold]6/6 evaluate[/]: test blocks only")
    report = out / "report"
    _cli(["evaluate", str(model), str(split), "-o", str(report)], say)
    if config.paper:
        _cli(["evaluate", str(paper_model), str(split), "-o", str(out / "report-paper")], say)
    print_paper_table(report / "metrics.csv", title="gripforce (rig train)")
    if config.paper:
        print_paper_table(out / "report-paper" / "metrics.csv",
                          title="the paper's method as published (rig train --preset paper)")
    say(f"[bold green]demo done[/] in {time.perf_counter() - t_start:.0f} s: report in "
        f"{report / 'report.md'}")
    return report


#: Rows of the paper's table, in its order: (metrics.csv stream name, label).
PAPER_ROWS = (
    ("spatial", "Spatial"),
    ("temporal_cumsum", "Temporal (cumulative sum)"),
    ("stacked", "Spatial + temporal integrals"),
    ("fused", "Fused (Kalman, causal)"),
    ("fused_smooth", "Fused (RTS smoother, offline)"),
)


#: Columns of the printed table per episode: (title, metrics.csv column, decimals).
TABLE_COLUMNS = (
    ("MSE (N^2)", "mse_N2", 3),
    ("MSE (ADC^2)", "mse_adc", 0),
    ("r2", "r2", 3),
    ("r2 covered", "r2_covered", 3),
)


def paper_table_rows(metrics_csv: Path) -> tuple[list[str], list[list[str]]]:
    """The paper's table (MSE in N^2 and in ADC counts^2, r2 per episode, and r2 on the
    covered test frames, one row per stream) from ``metrics.csv``."""
    import csv

    with open(metrics_csv, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    episodes = list(dict.fromkeys(r["episode"] for r in rows))
    by = {(r["episode"], r["stream"]): r for r in rows}
    header = ["stream"]
    for ep in episodes:
        header += [f"{ep} {title}" for title, _, _ in TABLE_COLUMNS]
    table = []
    for stream, label in PAPER_ROWS:
        line = [label]
        for ep in episodes:
            r = by.get((ep, stream))
            for _, key, nd in TABLE_COLUMNS:
                v = r.get(key, "") if r else ""
                x = float(v) if v not in ("", None) else None
                line.append("-" if x is None else "n/a" if math.isnan(x) else f"{x:.{nd}f}")
        table.append(line)
    covered, missing = [], []
    for ep in episodes:
        # the stream scored on the most test frames (all of them but where no stream could)
        scored = [r for (e, _), r in by.items() if e == ep and r.get("n_covered") not in
                  (None, "")]
        if scored:
            r = max(scored, key=lambda r: int(r["n_frames"]))
            covered.append(f"{ep} {r['n_covered']} of {r['n_frames']}")
        none = [label for stream, label in PAPER_ROWS
                if by.get((ep, stream)) and by[(ep, stream)].get("n_frames") == "0"]
        if none:
            missing.append(f"{ep}: {', '.join(none)}")
    pad = [""] * (len(header) - 1)
    if covered:
        table.append(["(covered test frames: " + ", ".join(covered) + ")"] + pad)
    if missing:
        table.append(["(n/a: no estimate on any test frame, " + "; ".join(missing) + ")"]
                     + pad)
    return header, table


def print_paper_table(metrics_csv: Path, title: str = "") -> None:
    """Print the paper-style table to stdout as aligned text (it is the demo's result)."""
    header, rows = paper_table_rows(metrics_csv)
    widths = [max(len(r[i]) for r in [header, *rows[:len(PAPER_ROWS)]])
              for i in range(len(header))]
    lines = [f"held-out test blocks (the paper's table layout){': ' + title if title else ''}:"]
    for r in [header, *rows[:len(PAPER_ROWS)]]:
        lines.append("  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                               for i, (c, w) in enumerate(zip(r, widths, strict=True))))
    lines += [r[0] for r in rows[len(PAPER_ROWS):]]
    print("\n".join(lines), flush=True)
