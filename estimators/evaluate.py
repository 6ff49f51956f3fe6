"""Evaluation on the test ranges: the paper's table per episode, metrics.csv, report.md, plots.

Rows per episode (scored on the test frames whose label is usable):

- ``spatial``: the spatial stream's force, from the picture alone (the paper's spatial
  stream);
- ``temporal_cumsum``: the temporal stream alone, integrated: the cumulative sum of its
  predicted force differences over the test block, started from the *true* force at the
  block's first frame (as the paper's temporal-stream curve; this one reference value is the
  only label it sees, and only for this row);
- ``stacked``: the spatial model that also takes the leaky integrals of the temporal stream's
  prediction (the first stage of the fusion; the Kalman filter observes it). For models
  without the integrals it equals ``spatial``;
- ``fused``: the causal Kalman filter (what an online estimator would output);
- ``fused_smooth``: the RTS smoother (offline).

Metrics: MSE (N^2) and r2 (the paper's table), RMSE in N and in % of the episode's force range
(max - min of its usable labels), and MSE in ADC counts^2 to compare with the paper's figures:
truth and estimate are mapped through the inverse of the episode's calibration curves (the
mean of the left and right curves' counts at that force), so the unit is what the paper's
raw-count labels would have been. Without a calibration (raw builds) the labels already are
counts and the ADC column equals the MSE column.

Covered frames: each metric is also given on the test frames whose label lies inside the
range of the training labels (all episodes' usable train frames pooled, as training pools
them: :func:`training_label_range`), as ``*_covered`` (``n_covered`` frames). The difference
is what the out-of-range part of a test block costs (see `rig dataset split`'s coverage).

Error by force band (``force_bands``): the scored frames of each episode in ``N_BANDS`` equal
bands of the true force, from 0 to the episode's largest test label, with the mean error
(estimate - truth: a regression reads low where its training rows were few) and the RMSE of
the spatial and fused estimates; in ``report.md`` and ``metrics.json``.
"""

from __future__ import annotations

import csv
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from estimators.fusion import selection_note
from estimators.train import HOLD_S, EpisodeData, ForceModel, sustained_force_N

STREAMS = ("spatial", "temporal_cumsum", "stacked", "fused", "fused_smooth")
STREAM_TITLES = {
    "spatial": "Spatial stream",
    "temporal_cumsum": "Temporal stream (cumulative sum)",
    "stacked": "Spatial + temporal integrals (stacked)",
    "fused": "Fused (Kalman filter, causal)",
    "fused_smooth": "Fused (RTS smoother, offline)",
}


def r2_score(y: np.ndarray, p: np.ndarray) -> float:
    """Coefficient of determination (1 - SSE / SST); NaN for fewer than 2 rows."""
    if y.size < 2:
        return float("nan")
    sst = float(np.sum((y - y.mean()) ** 2))
    return 1.0 - float(np.sum((y - p) ** 2)) / sst if sst > 0 else float("nan")


def newtons_to_counts_fn(calibration: dict | None):
    """A function N -> ADC counts (mean of both sensors' inverse curves), or None."""
    if not calibration:
        return None
    try:
        from dataset.calibration import Calibration, SensorCurve  # noqa: F401

        sensors = calibration.get("sensors", {})
        counts = np.arange(0, 1024, dtype=float)
        tables = []
        for name in ("left", "right"):
            if name not in sensors:
                return None
            curve = SensorCurve.from_dict(sensors[name], where=name)
            f = np.asarray(curve.force_N(counts), float)
            f = np.maximum.accumulate(np.nan_to_num(f, nan=0.0))
            tables.append(f)
    except Exception:  # a calibration this code cannot invert: no ADC column
        return None

    def conv(force_N: np.ndarray) -> np.ndarray:
        return np.mean([np.interp(force_N, t, counts) for t in tables], axis=0)

    return conv


N_BANDS = 5
BAND_STREAMS = ("spatial", "fused")


def force_bands(
    y: np.ndarray, p: np.ndarray, n_bands: int = N_BANDS, *, train_y: np.ndarray | None = None
) -> list[dict[str, float]]:
    """Frames, mean error (p - y) and RMSE of ``p`` in ``n_bands`` equal bands of ``y`` from
    0 (or a negative minimum) to ``y.max()``; rows where either is NaN are left out, and a band
    without frames has NaN error. ``train_y``: training labels, counted in the same bands
    (``train_frames``; labels outside the bands count in the end bands)."""
    y, p = np.asarray(y, float), np.asarray(p, float)
    m = np.isfinite(y) & np.isfinite(p)
    y, p = y[m], p[m]
    if y.size == 0:
        return []
    hi = float(y.max())
    lo = min(0.0, float(y.min()))
    edges = np.linspace(lo, hi if hi > lo else lo + 1.0, n_bands + 1)
    idx = np.clip(np.searchsorted(edges, y, side="right") - 1, 0, n_bands - 1)
    tr = None
    if train_y is not None:
        ty = np.asarray(train_y, float)
        ty = ty[np.isfinite(ty)]
        tr = np.bincount(
            np.clip(np.searchsorted(edges, ty, side="right") - 1, 0, n_bands - 1),
            minlength=n_bands,
        )
    out = []
    for i in range(n_bands):
        e = p[idx == i] - y[idx == i]
        out.append({
            "lo_N": float(edges[i]),
            "hi_N": float(edges[i + 1]),
            "n_frames": int(e.size),
            "mean_error_N": float(e.mean()) if e.size else float("nan"),
            "rmse_N": float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
            **({"train_frames": int(tr[i])} if tr is not None else {}),
        })
    return out


@dataclass
class EpisodeResult:
    """Per-frame truth and estimates over one episode's test ranges."""

    name: str
    t_s: np.ndarray
    truth_N: np.ndarray
    usable: np.ndarray
    estimates: dict[str, np.ndarray]
    metrics: dict[str, dict[str, float]]
    # scored test frames whose spatial estimate is the colour model's alone (no ROI skin)
    spatial_colour_only: int = 0
    # stream -> force_bands() of its scored frames (BAND_STREAMS)
    bands: dict[str, list[dict[str, float]]] | None = None
    # the largest force the test ranges hold as long as the training rows' figure was taken
    # over (training_hold; sustained_force_N)
    sustained_test_N: float = float("nan")


def training_hold(model: ForceModel) -> tuple[float | None, float]:
    """(the largest force the model's training rows held, or None for a model saved before
    it was recorded; for how long, s)."""
    tr = model.info.get("training") or {}
    return tr.get("sustained_force_N"), float(tr.get("hold_s", HOLD_S))


def beyond_training(result: EpisodeResult, model: ForceModel) -> str | None:
    """A one-line note when the episode's test ranges hold a force well above anything the
    model's training rows held as long (the estimate reads low there), else None (also for
    models saved before the training rows' figure was recorded)."""
    tr, hold = training_hold(model)
    te = result.sustained_test_N
    if tr is None or not np.isfinite(te) or te <= tr + max(1.0, 0.1 * tr):
        return None
    u = model.info.get("label_units", "N")
    return (
        f"{result.name}: the test frames hold {te:.1f} {u} for {hold:g} s, the training rows "
        f"never more than {tr:.1f} {u} that long; estimates of sustained strong grips read low "
        "(see the error by force band)"
    )


def training_label_range(episodes: list[EpisodeData]) -> tuple[float, float]:
    """(min, max) of the usable training labels of all episodes, pooled (NaN if none)."""
    ys = []
    for ep in episodes:
        m = np.zeros(len(ep.raw), bool)
        for a, b in ep.train:
            m[a:b] = True
        m &= ep.usable & np.isfinite(ep.force_mean_N)
        ys.append(ep.force_mean_N[m])
    y = np.concatenate(ys) if ys else np.zeros(0)
    return (float(y.min()), float(y.max())) if y.size else (float("nan"), float("nan"))


def _scores(y: np.ndarray, p: np.ndarray, to_counts, units: str) -> tuple[float, float, float]:
    """(MSE, r2, MSE in ADC counts^2) of estimates ``p`` against truth ``y``."""
    if y.size == 0:
        return float("nan"), float("nan"), float("nan")
    mse = float(np.mean((y - p) ** 2))
    if units != "N":
        mse_adc = mse
    elif to_counts is not None:
        mse_adc = float(np.mean((to_counts(y) - to_counts(p)) ** 2))
    else:
        mse_adc = float("nan")
    return mse, r2_score(y, p), mse_adc


def evaluate_episode(model: ForceModel, ep: EpisodeData,
                     train_range: tuple[float, float] | None = None) -> EpisodeResult:
    """Predict the episode's test ranges and score every stream (also on the covered frames,
    those whose label lies inside ``train_range``, see :func:`training_label_range`; without
    it the episode's own training labels' range)."""
    pred = model.predict_episode(ep, ep.test)
    n = len(ep.raw)
    cums = np.full(n, np.nan)
    for a, b in ep.test:
        d = np.nan_to_num(pred["temporal_dN"][a:b], nan=0.0)
        start = ep.force_mean_N[a] if np.isfinite(ep.force_mean_N[a]) else 0.0
        c = start + np.cumsum(d) - d[0]
        cums[a:b] = c
    est = {
        "spatial": pred["spatial_N"],
        "temporal_cumsum": cums,
        "stacked": pred["stacked_N"],
        "fused": pred["fused_N"],
        "fused_smooth": pred["fused_smooth_N"],
    }
    sel = np.zeros(n, bool)
    for a, b in ep.test:
        sel[a:b] = True
    use = sel & ep.usable & np.isfinite(ep.force_mean_N)
    y = ep.force_mean_N
    rng_N = float(np.ptp(y[ep.usable & np.isfinite(y)])) if np.any(ep.usable) else float("nan")
    to_counts = newtons_to_counts_fn(ep.calibration) if ep.label_units == "N" else None
    if train_range is None:
        train_range = training_label_range([ep])
    lo, hi = train_range
    with np.errstate(invalid="ignore"):
        covered = use & (y >= lo) & (y <= hi)
    metrics: dict[str, dict[str, float]] = {}
    for k, p in est.items():
        m = use & np.isfinite(p)
        yt, pt = y[m], p[m]
        mse = float(np.mean((yt - pt) ** 2)) if m.any() else float("nan")
        rmse = float(np.sqrt(mse))
        if ep.label_units != "N":
            mse_adc = mse
        elif to_counts is not None and m.any():
            mse_adc = float(np.mean((to_counts(yt) - to_counts(pt)) ** 2))
        else:
            mse_adc = float("nan")
        metrics[k] = {
            "n_frames": int(m.sum()),
            "coverage": float(m.sum() / max(use.sum(), 1)),
            "mse_N2": mse,
            "r2": r2_score(yt, pt),
            "rmse_N": rmse,
            "rmse_pct_range": 100 * rmse / rng_N if rng_N > 0 else float("nan"),
            "mse_adc": mse_adc,
        }
        mc = covered & np.isfinite(p)
        mse_c, r2_c, adc_c = _scores(y[mc], p[mc], to_counts, ep.label_units)
        metrics[k].update({"n_covered": int(mc.sum()), "mse_N2_covered": mse_c,
                           "r2_covered": r2_c, "mse_adc_covered": adc_c})
    t = np.arange(n) / ep.fps
    only = int((use & pred["spatial_colour_only"]).sum())
    trained = np.zeros(n, bool)
    for a, b in ep.train:
        trained[a:b] = True
    y_train = y[trained & ep.usable]
    bands = {k: force_bands(y[use], est[k][use], train_y=y_train) for k in BAND_STREAMS}
    sustained = sustained_force_N(
        np.where(ep.usable, y, np.nan), ep.test, ep.fps, hold_s=training_hold(model)[1]
    )
    return EpisodeResult(ep.name, t, y, use, est, metrics, only, bands, sustained)


def write_report(
    results: list[EpisodeResult],
    model: ForceModel,
    out_dir: str | os.PathLike[str],
    *,
    plots: bool = True,
) -> dict[str, Any]:
    """metrics.csv, report.md, metrics.json and PNG plots into ``out_dir``; returns the JSON."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for r in results:
        for k in STREAMS:
            rows.append({"episode": r.name, "stream": k, **r.metrics[k]})
    with open(out / "metrics.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    summary = {
        "episodes": {r.name: r.metrics for r in results},
        "fused_beats_both": {
            r.name: bool(
                r.metrics["fused"]["mse_N2"]
                < min(r.metrics["spatial"]["mse_N2"], r.metrics["temporal_cumsum"]["mse_N2"])
            )
            for r in results
        },
        "spatial_colour_only_frames": {r.name: r.spatial_colour_only for r in results},
        "force_bands": {r.name: r.bands for r in results if r.bands is not None},
        # the largest force held for hold_s: by the model's training rows, by each test block
        "sustained_force_N": dict(
            zip(("training", "hold_s"), training_hold(model), strict=True),
            test={r.name: r.sustained_test_N for r in results},
        ),
        "models": model.summaries(),
        "kalman": model.fusion.to_dict(),
    }
    (out / "metrics.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    (out / "report.md").write_text(_markdown(results, model))
    if plots:
        _plots(results, out)
    return summary


def fmt(v: float, nd: int = 3) -> str:
    """A figure for a report: ``nd`` decimals, or n/a where there is none (NaN)."""
    return "n/a" if not np.isfinite(v) else f"{v:.{nd}f}"


def _markdown(results: list[EpisodeResult], model: ForceModel) -> str:
    lines = ["# Force estimation report", ""]
    lines += ["Test frames only (one contiguous block per episode, never seen in training).", ""]
    lines += _paper_table(results, model)
    lines += _colour_only_notes(results)
    lines += _band_section(results, model)
    lines += _units_section(results)
    lines += _models_section(model)
    return "\n".join(lines)


def _table_streams(model: ForceModel) -> list[str]:
    """The streams of the report's tables: without integrals the stacked row is the spatial
    one, left out."""
    return [k for k in STREAMS if k != "stacked" or model.spatial_alone is not None]


def _observes_stacked(model: ForceModel) -> bool:
    return model.spatial_alone is not None and model.config.kalman_input == "stacked"


def _paper_table(results: list[EpisodeResult], model: ForceModel) -> list[str]:
    """The paper's table on all test frames and on the covered ones, and what the Kalman
    filter observes."""
    names = [r.name for r in results]
    lines = ["## The paper's table (MSE in N^2, r2)", ""]
    head = "| |" + "|".join(f" {n} MSE | {n} r2 " for n in names) + "|"
    lines += [head, "|---|" + "---|---|" * len(names)]
    observes_stacked = _observes_stacked(model)
    for k in _table_streams(model):
        cells = "|".join(
            f" {fmt(r.metrics[k]['mse_N2'], 4)} | {fmt(r.metrics[k]['r2'])} " for r in results
        )
        title = STREAM_TITLES[k]
        if k == "stacked" and observes_stacked:
            title = "Spatial + temporal integrals (stacked; what the Kalman filter observes)"
        lines.append(f"| {title} |{cells}|")
    lines += [
        "",
        "On the covered test frames (label inside the training labels' range; "
        + ", ".join(f"{r.name} {r.metrics['fused']['n_covered']} of "
                    f"{r.metrics['fused']['n_frames']}" for r in results)
        + "):",
        "",
        head,
        "|---|" + "---|---|" * len(names),
    ]
    for k in _table_streams(model):
        cells = "|".join(
            f" {fmt(r.metrics[k]['mse_N2_covered'], 4)} | {fmt(r.metrics[k]['r2_covered'])} "
            for r in results
        )
        lines.append(f"| {STREAM_TITLES[k]} |{cells}|")
    return lines + ["", _kalman_note(model)]


def _kalman_note(model: ForceModel) -> str:
    """What the Kalman filter observes, and which of its estimates is the fused one."""
    observed = (
        "the stacked model (spatial + temporal integrals)"
        if _observes_stacked(model)
        else "the spatial stream"
    )
    return (
        f"The Kalman filter observes {observed} and the temporal stream's force difference. "
        + (
            "This model's features were filtered offline (zero phase), so the RTS smoother is "
            "its fused estimate of a recorded video; the causal filter is the paper's online "
            "filter run over the same estimates."
            if model.config.filter_mode == "zero_phase"
            else "This model's features were filtered causally: the causal filter's fused "
            "estimate is what an online run gets."
        )
    )


def _colour_only_notes(results: list[EpisodeResult]) -> list[str]:
    """One paragraph per episode whose spatial estimates were partly the colour model's."""
    lines: list[str] = []
    for r in results:
        if r.spatial_colour_only:
            lines += [
                "",
                f"{r.name}: the spatial estimate of {r.spatial_colour_only} of "
                f"{r.metrics['spatial']['n_frames']} scored frames is the colour model's alone "
                "(no skin was found in the fingertip ROI there).",
            ]
    return lines


def _band_section(results: list[EpisodeResult], model: ForceModel) -> list[str]:
    """The error by force band (nothing when no episode has bands)."""
    if not any(r.bands for r in results):
        return []
    lines = [
        "",
        "## Error by force band",
        "",
        "Mean error (estimate - truth) and RMSE, N, in equal bands of the true force, with "
        "the episode's training frames in the same band. A negative mean error at the top: "
        "the estimate reads low where the training rows had few such forces.",
        "",
    ]
    notes = [n for n in (beyond_training(r, model) for r in results) if n]
    lines += [f"- {n}" for n in notes] + ([""] if notes else [])
    lines += [
        "| episode | band (N) | test frames | training frames | "
        + " | ".join(f"{k} mean error | {k} RMSE" for k in BAND_STREAMS)
        + " |",
        "|---|---|---|---|" + "---|---|" * len(BAND_STREAMS),
    ]
    for r in results:
        for i, b in enumerate((r.bands or {}).get(BAND_STREAMS[0], [])):
            cells = " | ".join(
                f"{fmt(r.bands[k][i]['mean_error_N'], 2)} | {fmt(r.bands[k][i]['rmse_N'], 2)}"
                for k in BAND_STREAMS
            )
            lines.append(
                f"| {r.name} | {b['lo_N']:.1f}-{b['hi_N']:.1f} | {b['n_frames']} | "
                f"{b.get('train_frames', 'n/a')} | {cells} |"
            )
    return lines


def _units_section(results: list[EpisodeResult]) -> list[str]:
    """RMSE per episode and stream in N, % of range and the paper's ADC counts."""
    lines = ["", "## RMSE and the paper's units", ""]
    lines += [
        "| episode | stream | frames | RMSE (N) | RMSE (% of range) | MSE (ADC counts^2) |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        for k in STREAMS:
            m = r.metrics[k]
            lines.append(
                f"| {r.name} | {k} | {m['n_frames']} | {fmt(m['rmse_N'])} | "
                f"{fmt(m['rmse_pct_range'], 1)} | {fmt(m['mse_adc'], 1)} |"
            )
    return lines + [
        "",
        "Paper (raw ADC units): spatial 7350 / 17598, temporal 8332 / 567814, fused "
        "5795 / 15885 (MSE, videos 1 / 2); r2 0.905 / 0.878, 0.892 / -2.931, 0.925 / 0.890.",
        "",
    ]


def _models_section(model: ForceModel) -> list[str]:
    """The fitted models' ensembles and CV scores, the Kalman covariances, the plots."""
    lines = ["## Models", ""]
    streams = [("spatial", model.spatial), ("temporal", model.temporal)]
    if model.spatial_alone is not None:
        streams = [
            ("spatial alone", model.spatial_alone),
            ("spatial + temporal integrals (stacked)", model.spatial),
            ("temporal", model.temporal),
        ]
    if model.colour is not None:
        streams.insert(0, ("colour map (stacked into spatial)", model.colour))
    for s, m in streams:
        sm = m.summary()
        cv = ", ".join(f"{k} {v:.4g}" for k, v in sorted(sm["cv_mse"].items()))
        wt = ", ".join(f"{k} {v:.2f}" for k, v in sm["ensemble_weights"].items())
        lines.append(f"- {s}: ensemble weights {wt}; time-blocked CV MSE: {cv}")
    k = model.fusion.to_dict()
    units = model.info.get("label_units", "N")
    return lines + [
        f"- Kalman: Q = {np.round(np.array(k['Q']), 6).tolist()}, "
        f"R = {np.round(np.array(k['R']), 6).tolist()} ("
        + (
            "EM"
            if k.get("method_used") == "em"
            else "measured against the training labels"
        )
        + " on out-of-fold predictions"
        + (f"; {note}" if (note := selection_note(k, units)) else "")
        + ")",
        "",
        "Plots: `time_<episode>.png` (truth vs each stream vs fused), `scatter_<episode>.png`.",
        "",
    ]


def _plots(results: list[EpisodeResult], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for r in results:
        sel = np.isfinite(r.estimates["fused"])
        if not sel.any():
            continue
        idx = np.flatnonzero(sel)
        t = r.t_s[idx]
        fig, ax = plt.subplots(figsize=(11, 4.5))
        ax.plot(t, r.truth_N[idx], "k", lw=1.5, label="truth")
        ax.plot(t, r.estimates["spatial"][idx], lw=0.7, alpha=0.7, label="spatial")
        if not np.array_equal(r.estimates["stacked"], r.estimates["spatial"], equal_nan=True):
            ax.plot(t, r.estimates["stacked"][idx], lw=0.7, alpha=0.7, label="stacked")
        ax.plot(
            t, r.estimates["temporal_cumsum"][idx], lw=0.7, alpha=0.7, label="temporal (cumsum)"
        )
        ax.plot(t, r.estimates["fused"][idx], lw=1.2, label="fused (causal)")
        ax.plot(t, r.estimates["fused_smooth"][idx], lw=1.0, ls="--", label="fused (RTS)")
        ax.set_xlabel("video time (s)")
        ax.set_ylabel("mean force (N)")
        ax.set_title(f"{r.name}: test block")
        ax.legend(loc="upper right", fontsize=8)
        fig.tight_layout()
        fig.savefig(out / f"time_{r.name}.png", dpi=110)
        plt.close(fig)
        fig, axes = plt.subplots(1, 3, figsize=(12, 4), sharex=True, sharey=True)
        for ax, k in zip(axes, ("spatial", "temporal_cumsum", "fused"), strict=True):
            m = r.usable & np.isfinite(r.estimates[k])
            ax.plot(r.truth_N[m], r.estimates[k][m], ".", ms=2, alpha=0.4)
            lo, hi = np.nanmin(r.truth_N[m], initial=0), np.nanmax(r.truth_N[m], initial=1)
            ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
            ax.set_title(f"{k}: r2 {fmt(r.metrics[k]['r2'])}")
            ax.set_xlabel("truth (N)")
        axes[0].set_ylabel("estimate (N)")
        fig.tight_layout()
        fig.savefig(out / f"scatter_{r.name}.png", dpi=110)
        plt.close(fig)


#: The files ``write_report`` writes (besides the PNG plots).
REPORT_FILES = ("metrics.csv", "metrics.json", "report.md")


def check_report_output(out: Path, *, force: bool = False) -> None:
    """UsageError (before any work) unless ``out`` can take a report: a new or existing
    folder holding no report yet (with ``force`` an existing report is replaced)."""
    from dataset.errors import UsageError

    if out.exists() and not out.is_dir():
        raise UsageError(f"{str(out)!r} exists and is a file, not a report folder; "
                         "choose another -o")
    if force or not out.is_dir():
        return
    old = [n for n in REPORT_FILES if (out / n).exists()]
    if old:
        raise UsageError(f"{str(out)!r} already holds a report ({', '.join(old)}); choose "
                         "another -o or pass --force to replace it")


def check_split_for_model(model: ForceModel, split: Any) -> None:
    """UsageError when ``split`` (a ``dataset.split.Split``) gives an episode the model was
    trained on other training ranges than the manifest's ``training.episodes``: its test
    ranges could then hold frames the model learned from."""
    from dataset.errors import UsageError

    trained = {
        str(e.get("content_sha256")): [tuple(map(int, r)) for r in e.get("train", [])]
        for e in (model.info.get("training") or {}).get("episodes", [])
        if isinstance(e, dict)
    }
    for e in split.episodes:
        want = trained.get(e.content_sha256)
        if want is not None and sorted(want) != sorted(e.train):
            raise UsageError(
                f"{split.path}: the training ranges of {e.path.name} ({e.train}) differ from "
                f"the ones the model was trained on ({want}); evaluate with the split the "
                "model was trained on"
                + (f" ({model.info['split']})" if model.info.get("split") else "")
            )
