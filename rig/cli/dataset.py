"""`rig dataset`: build episodes (LED sync + labels), inspect them, split them.

Library code: dataset/build.py, dataset/episode.py, dataset/split.py.
"""

from __future__ import annotations

from pathlib import Path

import typer

from dataset.errors import UsageError
from rig.cli._common import err, print_json, say

dataset_app = typer.Typer(
    name="dataset",
    help="Build episodes from a recording + video, inspect them, make train/test splits.",
    no_args_is_help=True,
    rich_markup_mode="rich",
)


@dataset_app.command("build")
def build(
    recording: Path | None = typer.Option(
        None, "--recording", "-r", help="Raw recording (rig record)."),
    recordings: Path | None = typer.Option(
        None, "--recordings", help="Folder of coded recordings: use the one whose LED code "
        "the video shows (instead of --recording)."),
    video: Path = typer.Option(..., "--video", "-v", help="The camera's video of the session."),
    calibration: Path | None = typer.Option(
        None, "--calibration", "-c", help="Calibration JSON (rig calibrate)."
    ),
    output: Path = typer.Option(..., "--output", "-o", help="Episode file to write (.h5)."),
    led_roi: str | None = typer.Option(
        None, "--led-roi", help="x,y,w,h pixel box around the LED (default: found automatically)."
    ),
    raw: bool = typer.Option(False, "--raw", help="Label in ADC counts, no calibration."),
    exposure_ms: float = typer.Option(
        1000 / 120, "--exposure-ms", help="Camera shutter time in ms (1/120 s = 8.33 ms)."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON on stdout."),
) -> None:
    """Align a recording to its video through the LED and write an episode.

    Example: rig dataset build --recording s01.h5 --video MVI_0001.MOV --calibration cal.json
    -o ep01.h5  (or --recordings sessions/ to find the recording by the video's LED code)
    """
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from dataset.build import build_episode
    from rig.cli._common import err_console

    kw = dict(led_roi=led_roi, raw=raw, exposure_s=exposure_ms * 1e-3, recordings_dir=recordings)
    if not err_console.is_terminal:
        res = build_episode(recording, video, calibration, output, **kw)
    else:
        with Progress(
            TextColumn("reading video"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
            TimeRemainingColumn(), console=err_console, transient=True,
        ) as bar:
            task = bar.add_task("video", total=None)

            def progress(done: int, total: int) -> None:
                bar.update(task, completed=done, total=total or None)

            res = build_episode(recording, video, calibration, output, progress=progress, **kw)
    s = res.sync
    if recordings is not None:
        say(f"recording {res.recording} matches the video's LED code")
    if s.sync_mode == "coded":
        say(
            f"LED {'found' if res.auto_roi else 'given'} at {res.roi.as_text()}; coded sync, "
            f"session {s.session_id}: marks {s.marks_matched[0]}..{s.marks_matched[1]} "
            f"matched, {s.n_edges} edges fitted ({s.n_rejected} rejected), residual RMS "
            f"{(s.residual_rms_s or 0) * 1e3:.2f} ms; offset {s.offset_s:.6f} s, drift "
            f"{s.drift_ppm:+.1f} ppm"
        )
    else:
        say(
            f"LED {'found' if res.auto_roi else 'given'} at {res.roi.as_text()}; on at "
            f"{s.led_on_video_s:.4f} s"
            + (f", off at {s.led_off_video_s:.4f} s" if s.led_off_video_s is not None else "")
            + f"; clock {s.mode}: offset {s.offset_s:.6f} s, drift {s.drift_ppm:+.1f} ppm"
        )
    for w in res.warnings:
        say(f"[yellow]warning[/yellow]: {w}")
    say(
        f"{res.n_frames} frames, {res.n_valid} valid; labels {res.label_range[0]:.2f}.."
        f"{res.label_range[1]:.2f} {res.label_units}; {res.timings_s['total']:.1f} s"
    )
    err(f"wrote {res.out}")
    if as_json:
        print_json(res.summary())


@dataset_app.command("inspect")
def inspect(
    episode: Path = typer.Argument(..., help="Episode file (.h5)."),
    plot: Path | None = typer.Option(None, "--plot", help="Write a PNG: LED trace + force."),
    as_json: bool = typer.Option(False, "--json", help="Print everything as JSON on stdout."),
) -> None:
    """Show an episode's sync result, label ranges and validity; optionally plot it.

    Example: rig dataset inspect ep01.h5 --plot ep01.png
    """
    from dataset.episode import Episode
    from dataset.plots import plot_episode

    ep = Episode.open(episode)
    d = ep.summary()
    if plot is not None:
        if plot.exists():
            raise UsageError(f"{plot} already exists; choose another name or delete it")
        plot_episode(ep, plot)
        err(f"wrote {plot}")
    if as_json:
        print_json(d)
        return
    s = ep.sync
    off = s.get("led_off_video_s")
    lines = [
        f"episode      {d['path']}",
        f"frames       {d['n_frames']} at {d['fps']:.3f} fps ({d['duration_s']:.2f} s), "
        f"{d['n_valid']} valid",
        f"sync         {s.get('mode')}: offset {s.get('offset_s', 0):.6f} s, drift "
        f"{s.get('drift_ppm', 0):+.2f} ppm",
        f"LED          on {s.get('led_on_video_s', float('nan')):.4f} s"
        + (f", off {off:.4f} s" if off is not None else ", no off edge")
        + f", ROI {d['led_roi']}",
        "force mean   " + (
            f"{d['force_mean_range'][0]:.3f}..{d['force_mean_range'][1]:.3f} {d['label_units']}"
            if d["force_mean_range"][0] is not None else "no valid frames"
        ),
        "invalid      " + ", ".join(f"{k}: {v}" for k, v in d["invalid_frames"].items() if v),
        f"video        {d['video']}",
    ]
    import sys

    sys.stdout.write("\n".join(lines) + "\n")


@dataset_app.command("split")
def split(
    episodes: list[Path] = typer.Argument(..., help="Episode files."),
    output: Path = typer.Option(..., "--output", "-o", help="Split JSON to write."),
    test_seconds: float = typer.Option(25.0, "--test-seconds", help="Test block length (s)."),
    guard_seconds: float = typer.Option(1.0, "--guard-seconds", help="Guard gap each side (s)."),
    seed: int = typer.Option(0, "--seed", help="Seed for the block placement."),
    by: str = typer.Option("block", "--by", help="block (per episode) or episode (whole)."),
    test_episodes: int | None = typer.Option(
        None, "--test-episodes", help="With --by episode: how many to hold out (default 1/4)."
    ),
    place: str = typer.Option(
        "seeded", "--place", help="Block placement: seeded (uniform at random, the default) or "
        "coverage (the positions whose test labels lie least outside the training range)."),
    as_json: bool = typer.Option(False, "--json", help="Print the split on stdout too."),
) -> None:
    """Make contiguous train/test ranges (never random frames) and record why.

    Prints each test block's coverage: the share of its frames whose label lies inside the
    range of the training labels (a model must extrapolate on the rest); warns above 2 %.

    Example: rig dataset split episodes/*.h5 -o split.json --test-seconds 25 --seed 1
    """
    from dataset.split import SplitConfig, coverage_warnings, make_split

    by_map = {"block": "block", "blocks": "block", "episode": "episode", "episodes": "episode"}
    if by not in by_map:
        raise UsageError(f"--by must be block or episode, got {by!r}")
    if output.exists():
        raise UsageError(f"{output} already exists; choose another name or delete it")
    cfg = SplitConfig(test_seconds=test_seconds, guard_seconds=guard_seconds, seed=seed,
                      by=by_map[by], test_episodes=test_episodes, place=place)
    sp = make_split([str(p) for p in episodes], cfg)
    sp.save(output)
    for e in sp.episodes:
        n_test = sum(b - a for a, b in e.test)
        n_train = sum(b - a for a, b in e.train)
        say(f"{e.path.name}: train {n_train} frames, test {n_test} frames {e.test}")
        for c in e.coverage:
            left, right = c["above_max_share"]
            say(f"  coverage {100 * (1 - c['outside_share']):.1f} % of the block's "
                f"{c['n_valid']} valid frames inside the training range "
                f"{c['train_range'][0]:.2f}..{c['train_range'][1]:.2f}; above the training "
                f"maximum: left {100 * left:.1f} %, right {100 * right:.1f} %")
    for w in coverage_warnings(sp):
        say(f"[yellow]warning[/yellow]: {w}")
    err(f"wrote {output}")
    if as_json:
        print_json(sp.to_dict(output.resolve().parent))


def register(app: typer.Typer) -> None:
    """Add this module's commands to the `rig` app."""
    app.add_typer(dataset_app, name="dataset")
