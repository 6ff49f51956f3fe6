"""`rig train`, `rig evaluate`, `rig predict`: the two-stream video force estimators."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from rig.cli import _common


def _frame_bars() -> Progress:
    """The rich progress display of the feature extraction on stderr: a bar per task, its
    frames done and the time left."""
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} frames"),
        TimeRemainingColumn(),
        console=_common.err_console,
        transient=False,
    )


@contextmanager
def _progress() -> Iterator[Callable[[str, int], Callable[[int, int | None], None]]]:
    """A rich progress bar factory on stderr: one task per video."""
    with _frame_bars() as prog:

        def factory(name: str, total: int) -> Callable[[int, int | None], None]:
            task = prog.add_task(f"features {name}", total=total or None)

            def update(done: int, tot: int | None) -> None:
                prog.update(task, completed=done, total=tot or total or None)

            return update

        yield factory


def train_cmd(
    split: Path = typer.Argument(..., help="Split JSON (rig dataset split)."),
    output: Path = typer.Option(..., "-o", "--output", help="New model directory."),
    filter_mode: str = typer.Option(
        "zero_phase", "--filter", help="Low-pass of features/labels: zero_phase or causal."
    ),
    flow: str = typer.Option("dis", "--flow", help="Optical flow: dis or farneback."),
    em_iter: int = typer.Option(20, "--em-iter", help="EM iterations for Kalman Q and R."),
    models: str = typer.Option(
        "ridge,knn,extra_trees,hist_gb",
        "--models",
        help="Comma-separated model families searched per stream.",
    ),
    spatial_delta: int = typer.Option(
        10,
        "--spatial-delta",
        help="Spatial lag compensation: feature change over N frames "
        "(0 = the paper's spatial stream).",
    ),
    spatial_lead: int = typer.Option(
        18,
        "--spatial-lead",
        help="Offline lag compensation: frame k uses the spatial "
        "features of k + N (0 = off; forced to 0 with --filter causal).",
    ),
    kalman_fit: str = typer.Option(
        "auto", "--kalman-fit", help="Kalman Q, R: em (the paper), supervised, or auto."
    ),
    kalman_input: str = typer.Option(
        "spatial",
        "--kalman-input",
        help="What the Kalman filter observes as the force: spatial (the spatial stream "
        "alone, the paper's fusion of two independent streams) or stacked (the spatial "
        "model with the temporal integrals, which already holds the temporal stream).",
    ),
    colour_map: bool = typer.Option(
        True,
        "--colour-map/--no-colour-map",
        help="Stack a PLS model of the fingertip colour map (a grid of cell colours that "
        "follows the hand) into the spatial stream (not in the paper).",
    ),
    colour_cutoff: float = typer.Option(
        10.0,
        "--colour-cutoff",
        help="Low-pass cut-off of the colour map's cells, Hz (0: the 3 Hz of the other "
        "features, the paper's).",
        min=0.0,
    ),
    temporal_leads: str = typer.Option(
        "0",
        "--temporal-leads",
        help="Offline: the temporal stream's lead candidates, frames, comma-separated "
        "(frame k uses the flow of k + lead; the CV picks one; 0,1,2,3 searches; forced "
        "to 0 with --filter causal).",
    ),
    preset: str = typer.Option(
        "default",
        "--preset",
        help="default (the project's pipeline, set by the options above) or paper (the "
        "paper's method as published: fixed-threshold skin, HSV and flow histograms, one "
        "ensemble per stream, the Kalman filter from the paper's initial Q and R refined "
        "by EM; no colour map, stacking or leads: the options --spatial-delta, "
        "--spatial-lead, --kalman-fit, --kalman-input, --colour-map, --colour-cutoff and "
        "--temporal-leads are then ignored).",
    ),
    no_cache: bool = _common.NO_CACHE_OPTION,
    workers: int = _common.WORKERS_OPTION,
    cluster: str | None = _common.CLUSTER_OPTION,
    ship_videos: bool = _common.SHIP_VIDEOS_OPTION,
    json_out: bool = typer.Option(False, "--json", help="Print the manifest as JSON."),
) -> None:
    """Train the spatial and temporal models and the Kalman fusion on a split's train ranges.

    Example: rig train split.json -o model/  (the paper's method: --preset paper)
    """
    cfg = _train_config(
        split, output, filter_mode=filter_mode, flow=flow, em_iter=em_iter, models=models,
        spatial_delta=spatial_delta, spatial_lead=spatial_lead, kalman_fit=kalman_fit,
        kalman_input=kalman_input, colour_map=colour_map, colour_cutoff=colour_cutoff,
        temporal_leads=temporal_leads, preset=preset,
    )
    model, path = _train_on_split(split, output, cfg, no_cache=no_cache, workers=workers,
                                  cluster=cluster, ship_videos=ship_videos)
    _report_training(model.manifest(), path, json_out)


#: The flag of `rig train` for each setting TrainConfig checks against its choices.
_TRAIN_FLAGS = {
    "filter_mode": "--filter",
    "features.temporal.method": "--flow",
    "kalman_fit": "--kalman-fit",
    "kalman_input": "--kalman-input",
    "candidates": "--models",
}


def _parse_leads(temporal_leads: str) -> tuple[int, ...]:
    """The frames of ``--temporal-leads`` (whole, >= 0)."""
    from dataset.errors import UsageError

    try:
        leads = tuple(int(v) for v in temporal_leads.split(",") if v.strip())
        if any(k < 0 for k in leads):
            raise ValueError
    except ValueError:
        raise UsageError(
            f"bad option: --temporal-leads wants whole frames like 0,1,2,3, got "
            f"{temporal_leads!r}"
        ) from None
    return leads


def _train_config(
    split: Path,
    output: Path,
    *,
    filter_mode: str,
    flow: str,
    em_iter: int,
    models: str,
    spatial_delta: int,
    spatial_lead: int,
    kalman_fit: str,
    kalman_input: str,
    colour_map: bool,
    colour_cutoff: float,
    temporal_leads: str,
    preset: str,
) -> Any:
    """Check the output folder, the split file and the options of `rig train`, and build its
    ``TrainConfig``."""
    from dataset.errors import ChoiceError, UsageError, check_choice
    from dataset.split import Split
    from estimators.features import FeatureParams
    from estimators.temporal import TemporalParams
    from estimators.train import PRESETS, TrainConfig, check_model_output, paper_preset

    check_model_output(output)
    Split.load(split, verify=False)  # a bad split file is refused before the progress bar

    families = tuple(m.strip() for m in models.split(",") if m.strip())
    leads = _parse_leads(temporal_leads)
    try:
        check_choice("--preset", (preset,), PRESETS)
        cfg = TrainConfig(
            features=FeatureParams(temporal=TemporalParams(method=flow)),
            filter_mode=filter_mode,
            kalman_em_iter=em_iter,
            candidates=families,
            spatial_delta_frames=spatial_delta,
            spatial_lead_frames=0 if filter_mode == "causal" else spatial_lead,
            kalman_fit=kalman_fit,
            kalman_input=kalman_input,
            colour_map=colour_map,
            colour_cutoff_hz=colour_cutoff or None,
            temporal_lead_candidates=leads or (0,),
        )
    except ChoiceError as exc:
        # the rule lives in TrainConfig; the message names the flag the user typed
        flag = _TRAIN_FLAGS.get(exc.field, exc.field)
        raise UsageError(
            f"bad option: {flag} takes {', '.join(exc.allowed)}, got "
            + ", ".join(map(repr, exc.got))
        ) from exc
    except UsageError as exc:
        raise UsageError(f"bad option: {exc}") from exc
    if preset == "paper":
        cfg = paper_preset(cfg)
    return cfg


def _train_on_split(
    split: Path, output: Path, cfg: Any, *, no_cache: bool, workers: int,
    cluster: str | None, ship_videos: bool,
) -> tuple[Any, Path]:
    """Train ``cfg`` on the split's train ranges (locally or on the cluster): the model and
    the folder it was written to."""
    from estimators.train import train_from_split

    grid = _common.connect_cluster(cluster, ship_videos)
    try:
        with _progress() as factory:
            return train_from_split(
                split,
                output,
                cfg,
                progress=factory,
                on_message=_common.err,
                cache=not no_cache,
                workers=workers or None,
                cluster=grid,
            )
    finally:
        if grid is not None:
            grid.close()


def _report_training(man: dict[str, Any], path: Path, json_out: bool) -> None:
    """One line per trained stream (its chosen models and CV error), then where the model is;
    with ``--json`` the manifest on stdout."""
    titles = {"spatial_alone": "spatial alone"}
    if "spatial_alone" in man["models"]:
        titles["spatial"] = "spatial + temporal integrals"
    for s in ("colour", "spatial_alone", "spatial", "temporal"):
        if s not in man["models"]:
            continue
        m = man["models"][s]
        _common.say(
            f"{titles.get(s, s)}: chose {m['chosen']} (weights {m['ensemble_weights']}), "
            f"CV MSE {m['cv_mse']['ensemble']:.4g}"
        )
    _common.say(f"model written to {path}")
    if json_out:
        _common.print_json(man)


def evaluate_cmd(
    model_dir: Path = typer.Argument(..., help="Model directory (rig train)."),
    split: Path = typer.Argument(..., help="Split JSON whose test ranges are scored."),
    output: Path = typer.Option(..., "-o", "--output", help="Report directory."),
    no_plots: bool = typer.Option(False, "--no-plots", help="Skip the PNG plots."),
    no_cache: bool = _common.NO_CACHE_OPTION,
    workers: int = _common.WORKERS_OPTION,
    cluster: str | None = _common.CLUSTER_OPTION,
    ship_videos: bool = _common.SHIP_VIDEOS_OPTION,
    json_out: bool = typer.Option(False, "--json", help="Print the metrics as JSON."),
    force: bool = typer.Option(
        False, "--force", help="Replace the report already in the -o folder."
    ),
) -> None:
    """Score a model on the test ranges: report.md, metrics.csv, metrics.json, plots.

    Example: rig evaluate model/ split.json -o report/
    """
    from dataset.split import Split
    from estimators.evaluate import (
        beyond_training,
        check_report_output,
        check_split_for_model,
        evaluate_episode,
        fmt,
        training_label_range,
        write_report,
    )
    from estimators.train import ForceModel, load_split_episodes

    check_report_output(output, force=force)
    model = ForceModel.load(model_dir)
    check_split_for_model(model, Split.load(split, verify=False))
    grid = _common.connect_cluster(cluster, ship_videos)
    try:
        with _progress() as factory:
            eps = load_split_episodes(
                split, model.config.features, progress=factory, cache=not no_cache,
                workers=workers or None, cluster=grid,
            )
    finally:
        if grid is not None:
            grid.close()
    train_range = training_label_range(eps)
    results = [evaluate_episode(model, ep, train_range) for ep in eps]
    summary = write_report(results, model, output, plots=not no_plots)
    for r in results:
        m = r.metrics
        _common.say(
            f"{r.name}: r2 spatial {fmt(m['spatial']['r2'])}, temporal cumsum "
            f"{fmt(m['temporal_cumsum']['r2'])}, stacked {fmt(m['stacked']['r2'])}, "
            f"fused {fmt(m['fused']['r2'])} "
            f"(smoothed {fmt(m['fused_smooth']['r2'])}); fused RMSE "
            f"{fmt(m['fused']['rmse_N'])}{' N' * bool(m['fused']['n_frames'])}"
        )
        f = max((m["fused"], m["fused_smooth"]), key=lambda s: s["n_frames"])
        _common.say(
            f"  on the {f['n_covered']} of {f['n_frames']} test frames inside the training "
            f"labels' range: r2 spatial {fmt(m['spatial']['r2_covered'])}, fused "
            f"{fmt(m['fused']['r2_covered'])}"
        )
        none = [k for k in ("spatial", "stacked", "fused") if m[k]["n_frames"] == 0]
        if none:
            _common.err(f"{r.name}: no {', '.join(none)} estimate on any test frame (n/a): "
                        "the model's preprocessing found no marker with fingertip skin in "
                        "any frame of the block")
        note = beyond_training(r, model)
        if note:
            _common.err(note)
    _common.say(f"report written to {output}")
    if json_out:
        _common.print_json(summary)

#: What ``rig predict --videos DIR`` takes for a video (the name's ending, any case).
VIDEO_SUFFIXES = (".avi", ".m2ts", ".m4v", ".mkv", ".mov", ".mp4", ".mts")


def predict_cmd(
    model_dir: Path = typer.Argument(..., help="Model directory (rig train)."),
    video: Path | None = typer.Option(
        None, "--video", help="Video file to estimate force from."),
    videos: Path | None = typer.Option(
        None, "--videos", metavar="DIR", help="Every video in this folder (" +
        ", ".join(VIDEO_SUFFIXES) + ", any case; not its subfolders): one CSV per video "
        "in the -o folder, named after the video."),
    episode: Path | None = typer.Option(
        None, "--episode", metavar="EP.h5", help="An episode's video (rig dataset build), "
        "through the episode's feature cache: the one rig train writes and reads."),
    output: Path = typer.Option(
        ..., "-o", "--output", help="CSV file to write (with --videos: the folder of the "
        "CSVs, created if needed)."),
    force: bool = typer.Option(
        False, "--force", help="Estimate even when a video's size or frame rate differs "
        "from the training videos' (the numbers are then not to be trusted).",
    ),
    skip_existing: bool = typer.Option(
        False, "--skip-existing", help="With --videos: leave out the videos whose CSV is "
        "in the -o folder already (a CSV is only ever put there complete), to finish an "
        "interrupted batch."),
    no_cache: bool = _common.NO_CACHE_OPTION,
    workers: int = _common.WORKERS_OPTION,
    cluster: str | None = _common.CLUSTER_OPTION,
    ship_videos: bool = _common.SHIP_VIDEOS_OPTION,
) -> None:
    """Estimate grip force from a video alone; one CSV row per frame.

    Frames in which no stream found the hand get empty force cells. An existing CSV is
    never overwritten.

    Example: rig predict model/ --video MVI_0001.MOV -o forces.csv  (a folder: --videos DIR)
    """
    from dataset.errors import UsageError

    given = [f for f, v in (("--video", video), ("--videos", videos), ("--episode", episode))
             if v is not None]
    if not given:
        raise UsageError("rig predict needs what to estimate from: --video FILE, --videos DIR "
                         "(every video in a folder) or --episode EP.h5")
    if len(given) > 1:
        raise UsageError(f"{' and '.join(given)} are exclusive; give only one of them")
    if videos is not None:
        _predict_batch(model_dir, videos, output, force=force, workers=workers,
                       cluster=cluster, ship_videos=ship_videos, skip_existing=skip_existing)
        return
    if skip_existing:
        raise UsageError("--skip-existing goes with --videos DIR (a batch); with "
                         f"{given[0]} an existing CSV is refused, never overwritten")
    _predict_one(model_dir, video, episode, output, force=force, cache=not no_cache,
                 workers=workers, cluster=cluster, ship_videos=ship_videos)


def _mismatch(model: Any, video: Path, info: Any, force: bool) -> None:
    """Refuse a video whose size or rate is not the training videos' (warn with --force)."""
    from dataset.errors import UsageError
    from estimators.predict import video_mismatch

    why = video_mismatch(model, info.width, info.height, info.fps)
    if why and not force:
        raise UsageError(f"{video}: {why}; record at the training settings or pass --force "
                         "to estimate anyway")
    if why:
        _common.say(f"[yellow]warning[/yellow]: {video}: {why}; the estimates are not to "
                    "be trusted")


def _predict_one(
    model_dir: Path, video: Path | None, episode: Path | None, output: Path, *, force: bool,
    cache: bool, workers: int, cluster: str | None, ship_videos: bool,
) -> None:
    """`rig predict --video FILE` or `--episode EP.h5`."""
    from dataset.episode import Episode
    from dataset.errors import UsageError
    from dataset.video import probe_video
    from estimators.parts import VideoFrames
    from estimators.predict import predict_episode_file, predict_video, write_forces_csv
    from estimators.train import ForceModel

    if output.exists():
        raise UsageError(f"{str(output)!r} exists; choose another -o or remove it")
    src: Any = None
    if episode is not None:
        video = Episode.open(episode).video_path
        info = probe_video(video)
    else:
        assert video is not None
        src = VideoFrames(video)  # probes: an unreadable or truncated video is refused here
        info = src.info
    model = ForceModel.load(model_dir)
    _mismatch(model, video, info, force)
    grid = _common.connect_cluster(cluster, ship_videos)
    try:
        with _progress() as factory:
            cb = factory(video.name, info.n_frames)
            if episode is not None:
                res = predict_episode_file(model, episode, progress=cb, workers=workers or None,
                                           cluster=grid, cache=cache)
            else:
                res = predict_video(model, src, progress=cb, workers=workers or None,
                                    cluster=grid)
    finally:
        if grid is not None:
            grid.close()
    write_forces_csv(res, output)
    _report_predicted(res, output, video)


def _report_predicted(res: dict[str, Any], output: Path, video: Path) -> None:
    """The CSV's counts in one line (and a warning when no frame has a hand)."""
    from estimators.predict import summary_counts

    c = summary_counts(res)
    n = c["frames"]

    def pct(k: int) -> str:
        return f"{100 * k / n:.1f}%" if n else "0%"

    note = (
        f", {c['colour_only']} of them from the colour map alone (no skin found in the "
        "fingertip ROI)" if c["colour_only"] else ""
    )
    _common.say(
        f"{n} frames written to {output}: {c['spatial']} ({pct(c['spatial'])}) with a "
        f"spatial estimate{note}, {c['fused']} ({pct(c['fused'])}) with a fused estimate, "
        f"{c['empty']} with empty force cells (no hand found)"
    )
    if n and c["empty"] == n:
        _common.say(f"[yellow]warning[/yellow]: no hand found in any frame of {video}: "
                    "every force cell is empty")


def batch_plan(videos: Path, output: Path,
               skip_existing: bool = False) -> tuple[list[tuple[Path, Path]], int]:
    """The (video, CSV) pairs of `rig predict --videos DIR -o OUTDIR` still to do, and how
    many were left out, checked before any work: DIR a folder holding videos, OUTDIR a folder
    (or a new one), no two videos writing the same CSV and no CSV there already (with
    ``skip_existing``: those videos are left out)."""
    from dataset.errors import UsageError

    if not videos.exists():
        raise UsageError(f"folder {str(videos)!r} (--videos) does not exist; check the path")
    if not videos.is_dir():
        raise UsageError(f"{str(videos)!r} is a file, not a folder; give a video with --video "
                         "or a folder of videos with --videos")
    found = sorted(p for p in videos.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES
                   and p.is_file() and not p.name.startswith("."))
    if not found:
        raise UsageError(f"no videos ({', '.join(VIDEO_SUFFIXES)}) in {str(videos)!r}; give "
                         "the folder that holds the videos")
    if output.exists() and not output.is_dir():
        raise UsageError(f"{str(output)!r} is a file; with --videos, -o names the folder of "
                         "the CSVs: choose another -o")
    pairs: list[tuple[Path, Path]] = []
    by_csv: dict[str, Path] = {}
    for v in found:
        csv = output / f"{v.stem}.csv"
        if csv.name in by_csv:
            raise UsageError(f"{by_csv[csv.name].name!r} and {v.name!r} would both write "
                             f"{csv.name}; move one of them to another folder")
        by_csv[csv.name] = v
        pairs.append((v, csv))
    there = [c.name for _, c in pairs if c.exists() or c.is_symlink()]
    if there and skip_existing:
        todo = [(v, c) for v, c in pairs if c.name not in there]
        return todo, len(pairs) - len(todo)
    if there:
        names = ", ".join(there[:3]) + (", ..." if len(there) > 3 else "")
        raise UsageError(f"{len(there)} of the {len(pairs)} CSVs exist already in "
                         f"{str(output)!r} ({names}); remove them, choose another -o (a CSV "
                         "is never overwritten) or pass --skip-existing to finish the batch")
    return pairs, 0


def _predict_batch(
    model_dir: Path, videos: Path, output: Path, *, force: bool, workers: int,
    cluster: str | None, ship_videos: bool, skip_existing: bool = False,
) -> None:
    """`rig predict --videos DIR -o OUTDIR`: every check first (the folders, the outputs,
    the model, every video's size and rate), then the videos' features (locally one after
    the other, or all as a cluster's tasks), each CSV written as soon as its video is done."""
    from estimators.parts import VideoFrames
    from estimators.predict import predict_videos, write_forces_csv
    from estimators.train import ForceModel

    pairs, skipped = batch_plan(videos, output, skip_existing)
    if skipped:
        _common.say(f"{skipped} video{'s' * (skipped != 1)} left out: "
                    f"{'their CSVs are' if skipped != 1 else 'its CSV is'} in {output} already")
    if not pairs:
        _common.say("nothing to do")
        return
    model = ForceModel.load(model_dir)
    srcs = []
    for v, _ in pairs:
        src = VideoFrames(v)  # probes: an unreadable or truncated video is refused here
        _mismatch(model, v, src.info, force)
        srcs.append(src)
    output.mkdir(parents=True, exist_ok=True)
    grid = _common.connect_cluster(cluster, ship_videos)
    try:
        with _batch_progress([len(s) for s in srcs]) as bars:

            def written(k: int, res: dict[str, Any]) -> None:
                bars.finish(k)
                write_forces_csv(res, pairs[k][1])
                _report_predicted(res, pairs[k][1], pairs[k][0])

            predict_videos(model, srcs, written, workers=workers or None, cluster=grid,
                           progress=[bars.video(k, v.name) for k, (v, _) in enumerate(pairs)])
    finally:
        if grid is not None:
            grid.close()
    _common.say(f"{len(pairs)} CSV{'s' * (len(pairs) != 1)} written to {output}")


class _Bars:
    """The bars of a batch: one for all videos' frames, and one per video while it runs."""

    def __init__(self, prog: Progress, totals: list[int]) -> None:
        self.prog, self.totals = prog, totals
        self.done = [0] * len(totals)
        self.tasks: dict[int, Any] = {}
        self.overall = prog.add_task(f"features, {len(totals)} videos", total=sum(totals))

    def video(self, k: int, name: str) -> Callable[[int, int | None], None]:
        def update(done: int, total: int | None) -> None:
            if k not in self.tasks:
                self.tasks[k] = self.prog.add_task(f"  {name}", total=total or self.totals[k])
            self.prog.update(self.tasks[k], completed=done, total=total or self.totals[k])
            self.done[k] = done
            self.prog.update(self.overall, completed=sum(self.done))

        return update

    def finish(self, k: int) -> None:
        self.done[k] = max(self.done[k], self.totals[k])
        self.prog.update(self.overall, completed=sum(self.done))
        if k in self.tasks:
            self.prog.remove_task(self.tasks.pop(k))


@contextmanager
def _batch_progress(totals: list[int]) -> Iterator[_Bars]:
    with _frame_bars() as prog:
        yield _Bars(prog, totals)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the `rig` app."""
    app.command("train")(train_cmd)
    app.command("evaluate")(evaluate_cmd)
    app.command("predict")(predict_cmd)
