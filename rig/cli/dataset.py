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


def _inspect_dict(ep) -> dict:
    import numpy as np

    from dataset.labels import REASON_NAMES

    v = ep.valid
    fm = ep.force_mean_N[v]
    reasons = {name: int(((ep.invalid_reason & bit) > 0).sum()) for bit, name in
               REASON_NAMES.items()}
    rng = [float(np.nanmin(fm)), float(np.nanmax(fm))] if fm.size else [None, None]
    return {
        "path": str(ep.path),
        "n_frames": len(ep),
        "fps": ep.fps,
        "exposure_s": ep.exposure_s,
        "duration_s": float(ep.t_video_s[-1] - ep.t_video_s[0] + 1 / ep.fps),
        "n_valid": int(v.sum()),
        "invalid_frames": reasons,
        "label_units": ep.label_units,
        "force_mean_range": rng,
        "force_range": [
            [float(np.nanmin(ep.force_N[v, i])), float(np.nanmax(ep.force_N[v, i]))]
            if v.any() else [None, None] for i in range(2)
        ],
        "dforce_range": [float(np.nanmin(ep.dforce_N[v])), float(np.nanmax(ep.dforce_N[v]))]
        if v.any() else [None, None],
        "sync": ep.sync,
        "led_roi": ep.led.get("roi"),
        "video": str(ep.video_path),
        "video_sha256": ep.video_sha256,
        "content_sha256": ep.content_sha256,
        "warnings": ep.attrs.get("warnings", "[]"),
    }


def _plot(ep, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    t = ep.t_video_s
    b = ep.arrays.get("led_brightness")
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    ax = axes[0]
    if b is not None:
        ax.plot(t, b, lw=0.8, color="g")
    for key, style in (("led_on_video_s", "--"), ("led_off_video_s", ":")):
        x = ep.sync.get(key)
        if x is not None:
            for a in axes:
                a.axvline(x, color="k", ls=style, lw=0.8)
    ax.set_ylabel("LED region luma")
    ax.set_title(f"{ep.path.name}: sync {ep.sync.get('mode')}, drift "
                 f"{ep.sync.get('drift_ppm', 0):+.1f} ppm")
    u = ep.label_units
    for i, name in enumerate(("left", "right")):
        axes[1].plot(t, ep.force_N[:, i], lw=0.8, label=name)
    valid_mean = np.where(ep.valid, ep.force_mean_N, np.nan)
    axes[1].plot(t, valid_mean, lw=1.0, color="k", label="mean (valid)")
    axes[1].set_ylabel(f"force [{u}]")
    axes[1].legend(loc="upper right", fontsize=8)
    axes[2].plot(t, ep.dforce_N, lw=0.8, color="tab:purple")
    axes[2].set_ylabel(f"filtered dforce [{u}/frame]")
    axes[2].set_xlabel("video time [s]")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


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

    ep = Episode.open(episode)
    d = _inspect_dict(ep)
    if plot is not None:
        if plot.exists():
            raise UsageError(f"{plot} already exists; choose another name or delete it")
        _plot(ep, plot)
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
    as_json: bool = typer.Option(False, "--json", help="Print the split on stdout too."),
) -> None:
    """Make contiguous train/test ranges (never random frames) and record why.

    Example: rig dataset split episodes/*.h5 -o split.json --test-seconds 25 --seed 1
    """
    from dataset.split import SplitConfig, make_split

    by_map = {"block": "block", "blocks": "block", "episode": "episode", "episodes": "episode"}
    if by not in by_map:
        raise UsageError(f"--by must be block or episode, got {by!r}")
    if output.exists():
        raise UsageError(f"{output} already exists; choose another name or delete it")
    cfg = SplitConfig(test_seconds=test_seconds, guard_seconds=guard_seconds, seed=seed,
                      by=by_map[by], test_episodes=test_episodes)
    sp = make_split([str(p) for p in episodes], cfg)
    sp.save(output)
    for e in sp.episodes:
        n_test = sum(b - a for a, b in e.test)
        n_train = sum(b - a for a, b in e.train)
        say(f"{e.path.name}: train {n_train} frames, test {n_test} frames {e.test}")
    err(f"wrote {output}")
    if as_json:
        print_json(sp.to_dict(output.resolve().parent))


def register(app: typer.Typer) -> None:
    """Add this module's commands to the `rig` app."""
    app.add_typer(dataset_app, name="dataset")
