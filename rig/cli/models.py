"""`rig train`, `rig evaluate`, `rig predict`: the two-stream video force estimators."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from rig.cli import _common


@contextmanager
def _progress() -> Iterator[Callable[[str, int], Callable[[int, int | None], None]]]:
    """A rich progress bar factory on stderr: one task per video."""
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} frames"),
        TimeRemainingColumn(),
        console=_common.err_console,
        transient=False,
    ) as prog:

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
            f"{r.name}: r2 spatial {m['spatial']['r2']:.3f}, temporal cumsum "
            f"{m['temporal_cumsum']['r2']:.3f}, stacked {m['stacked']['r2']:.3f}, "
            f"fused {m['fused']['r2']:.3f} "
            f"(smoothed {m['fused_smooth']['r2']:.3f}); fused RMSE "
            f"{m['fused']['rmse_N']:.3f} N"
        )
        f = m["fused"]
        _common.say(
            f"  on the {f['n_covered']} of {f['n_frames']} test frames inside the training "
            f"labels' range: r2 spatial {m['spatial']['r2_covered']:.3f}, fused "
            f"{f['r2_covered']:.3f}"
        )
        note = beyond_training(r, model)
        if note:
            _common.err(note)
    _common.say(f"report written to {output}")
    if json_out:
        _common.print_json(summary)

def predict_cmd(
    model_dir: Path = typer.Argument(..., help="Model directory (rig train)."),
    video: Path = typer.Option(..., "--video", help="Video file to estimate force from."),
    output: Path = typer.Option(..., "-o", "--output", help="CSV file to write."),
    force: bool = typer.Option(
        False, "--force", help="Estimate even when the video's size or frame rate differs "
        "from the training videos' (the numbers are then not to be trusted).",
    ),
) -> None:
    """Estimate grip force from a video alone; one CSV row per frame.

    Frames in which no stream found the hand get empty force cells.

    Example: rig predict model/ --video MVI_0001.MOV -o forces.csv
    """
    from dataset.errors import UsageError
    from dataset.video import probe_video
    from estimators.predict import (
        predict_video,
        summary_counts,
        video_mismatch,
        write_forces_csv,
    )
    from estimators.train import ForceModel

    if output.exists():
        raise UsageError(f"{str(output)!r} exists; choose another -o or remove it")
    info = probe_video(video)
    model = ForceModel.load(model_dir)
    why = video_mismatch(model, info.width, info.height, info.fps)
    if why and not force:
        raise UsageError(f"{video}: {why}; record at the training settings or pass --force "
                         "to estimate anyway")
    if why:
        _common.say(f"[yellow]warning[/yellow]: {video}: {why}; the estimates are not to "
                    "be trusted")
    with _progress() as factory:
        res = predict_video(model, video, progress=factory(video.name, info.n_frames))
    write_forces_csv(res, output)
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


def register(app: typer.Typer) -> None:
    """Add this module's commands to the `rig` app."""
    app.command("train")(train_cmd)
    app.command("evaluate")(evaluate_cmd)
    app.command("predict")(predict_cmd)
