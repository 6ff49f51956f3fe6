"""`rig simulate session`: a whole synthetic session (video + recording + truth) in one go."""

from __future__ import annotations

from pathlib import Path

import typer

from rig.cli._common import err, err_console, print_json, say


def session(
    output: Path = typer.Option(..., "-o", "--output", help="Session directory to write."),
    duration: float = typer.Option(100.0, "--duration", help="MCU recording length, s."),
    seed: int = typer.Option(0, "--seed", help="Seed: profile, sensors, clocks, look."),
    rig_seed: int | None = typer.Option(
        None, "--rig-seed", help="Seed of the two FSR parts (default: --seed); sessions of one "
        "bench rig share it, so one calibration serves them all."),
    resolution: str = typer.Option("640x360", "--resolution", help="Video size WxH."),
    profile: str | None = typer.Option(
        None, "--profile", help="Force profile: protocol (default: a participant following the "
        "built-in grip protocol), random (the earlier default) or a CSV t_s,left_N,right_N."),
    preview: bool = typer.Option(
        False, "--preview", help="Also write contact-sheet.png (rest, mid-clench, peak)."),
    scene: list[str] = typer.Option(
        [], "--scene", help="Change a difficulty setting, NAME=VALUE (repeatable; see "
        "docs/scene.md), e.g. --scene compression_px=2 --scene flicker_depth=0."),
    sync: str = typer.Option(
        "coded", "--sync", help="LED sync: 'coded' (dark marks coding the session) or 'pulse' "
        "(one on/off pulse, as in the paper)."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON on stdout."),
) -> None:
    """Simulate a session: DIR/video.mov, DIR/recording.h5 (real recorder against the
    virtual firmware, faster than real time) and DIR/truth.h5 (the ground truth).

    Example: rig simulate session -o sessions/s01 --duration 100 --seed 1 --preview
    """
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from rig.sim.profiles import PROFILE_NAMES, CsvProfile, named_profile
    from rig.sim.scene import SceneParams
    from rig.sim.session import parse_resolution, simulate_session

    size = parse_resolution(resolution)
    params = SceneParams().with_overrides(scene)
    if profile is None or profile in PROFILE_NAMES:
        prof = named_profile(profile or PROFILE_NAMES[0], seed, duration)
    else:
        prof = CsvProfile(profile)
    kw = dict(duration_s=duration, seed=seed, resolution=size, profile=prof, preview=preview,
              scene_params=params, rig_seed=rig_seed, sync=sync)
    if not err_console.is_terminal:
        res = simulate_session(output, **kw)
    else:
        with Progress(TextColumn("{task.description:>10}"), BarColumn(),
                      TextColumn("{task.completed}/{task.total}"), TimeRemainingColumn(),
                      console=err_console, transient=True) as bar:
            tasks: dict[str, int] = {}

            def progress(stage: str, done: int, total: int) -> None:
                if stage not in tasks:
                    tasks[stage] = bar.add_task(stage, total=total)
                bar.update(tasks[stage], completed=done, total=total)

            res = simulate_session(output, progress=progress, **kw)
    say(f"{res.n_frames} frames at {size[0]}x{size[1]} ({res.render_fps:.0f} frames/s), "
        f"{res.n_samples} samples; LED on at {res.led_on_video_s:.4f} s, off at "
        f"{res.led_off_video_s:.4f} s of video")
    err(f"wrote {res.video_path}, {res.recording_path}, {res.truth_path}")
    if res.preview_path is not None:
        err(f"wrote {res.preview_path}")
    if as_json:
        print_json(res.to_dict())


def add_session_command(group: typer.Typer) -> None:
    """Add `session` to a typer group (the `simulate` group)."""
    group.command("session")(session)


def register(app: typer.Typer) -> None:
    """Add `rig simulate session` to the `simulate` group of rig.cli.hw (or, while that group
    does not exist yet, to a `simulate` group of our own)."""
    from rig.cli import hw

    group = getattr(hw, "simulate_app", None)
    if group is None:
        group = typer.Typer(name="simulate", help="The virtual rig.", no_args_is_help=True)
        app.add_typer(group, name="simulate")
    add_session_command(group)
