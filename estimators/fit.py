"""Fitting: the stages of ``ForceModel.fit`` on the training ranges of in-memory episodes.

In order: the temporal stream (``fit_temporal_stream``), the fingertip colour map
(``fit_colour_map``), the spatial streams with the temporal integrals and the colour
estimate stacked in (``temporal_integrals``, ``fit_spatial_streams``) and the Kalman fusion
(``fit_fusion``). Each stage takes and returns explicit per-episode arrays.

Model selection is time-blocked cross-validation inside the training rows only
(estimators.models); the Kalman filter's Q and R are learned on the *out-of-fold* training
predictions; test rows are never read: poisoning them leaves the fitted model bit-identical
(tests/test_est_split_discipline.py).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from dataset.errors import UsageError
from estimators.config import TrainConfig
from estimators.features import reason_code
from estimators.fusion import ADC_FULL_SCALE, KalmanFusion, selection_note
from estimators.models import StreamModel
from estimators.preprocess import HAND_IMPLAUSIBLE
from estimators.rows import EpisodeData, StreamRows, _lead, leaky_integrals, training_hash


def _on_frames(
    values: np.ndarray, where: list[tuple[int, np.ndarray]], episodes: list[EpisodeData]
) -> list[np.ndarray]:
    """Rows gathered from the episodes (``where``: episode index, frame indices per block,
    in gathering order) back on each episode's frame axis (F,), NaN elsewhere."""
    out = [np.full(len(ep.raw), np.nan) for ep in episodes]
    pos = 0
    for ei, idx in where:
        out[ei][idx] = values[pos : pos + idx.size]
        pos += idx.size
    return out


def _colour_gaps(episodes: list[EpisodeData]) -> tuple[int, int]:
    """(preprocessed training frames without a colour row, preprocessed training frames),
    from the first colour row on (the frames before the hand-tracking reference have none,
    by design)."""
    missing = marked = 0
    for ep in episodes:
        cm, geom = ep.raw.colour_map, ep.raw.geometry
        if cm is None:
            continue
        have = np.flatnonzero(np.isfinite(cm[:, 0]))
        first = int(have[0]) if have.size else len(cm)
        for a, b in ep.train:
            a = max(a, first)
            if a >= b:
                continue
            has_marker = np.isfinite(geom[a:b, 0])
            marked += int(has_marker.sum())
            missing += int((has_marker & ~np.isfinite(cm[a:b, 0])).sum())
    return missing, marked


#: How long a grip must be held to count as sustained (``sustained_force_N``), s.
HOLD_S = 1.0


def sustained_force_N(
    force_N: np.ndarray, ranges: list[tuple[int, int]], fps: float, hold_s: float = HOLD_S
) -> float:
    """The largest force held for ``hold_s`` inside ``ranges``: the maximum over every window
    of that length of the window's smallest label (a window with a missing label does not
    count); 0 when no range is that long. Blanching lags force (0.3 s in the synthetic
    scene), so only sustained grips show the colour a strong grip settles at."""
    from scipy.ndimage import minimum_filter1d

    w = max(1, int(round(hold_s * fps)))
    best = 0.0
    for a, b in ranges:
        seg = np.asarray(force_N[a:b], float)
        if seg.size < w:
            continue
        seg = np.where(np.isfinite(seg), seg, -np.inf)
        lo = minimum_filter1d(seg, w, mode="constant", cval=-np.inf)
        best = max(best, float(lo.max()))
    return best


def _implausible_hands(ep: EpisodeData) -> tuple[int, int]:
    """(training frames marked with the hand check's failure, training frames)."""
    code = reason_code(HAND_IMPLAUSIBLE)
    n_bad = sum(int((ep.raw.reason[a:b] == code).sum()) for a, b in ep.train)
    return n_bad, sum(b - a for a, b in ep.train)


def _spatial_coverage(ep: EpisodeData) -> tuple[int, int]:
    """(training frames with skin in the fingertip ROI, training frames with a marker)."""
    n_roi = n_marked = 0
    for a, b in ep.train:
        marked = np.isfinite(ep.raw.geometry[a:b, 0])
        n_marked += int(marked.sum())
        n_roi += int((marked & ep.raw.ok_spatial[a:b]).sum())
    return n_roi, n_marked


def kalman_choice(fusion: KalmanFusion, units: str = "N") -> str:
    """One line on the Kalman fit: the method used and, when ``auto`` compared two, the
    training-block MSE (in ``units`` squared) that decided."""
    note = selection_note(fusion.to_dict(), units)
    return f"Kalman fusion: Q and R by {fusion.method_}" + (f" ({note})" if note else "")


Say = Callable[[str], None]


@dataclass
class Gathered:
    """A stream's usable training rows pooled over the episodes: inputs ``X``, labels ``y``,
    the CV block of each row and ``where`` (episode index, frame indices per block, in
    gathering order)."""

    X: np.ndarray
    y: np.ndarray
    blocks: np.ndarray
    where: list[tuple[int, np.ndarray]]


def gather(
    episodes: list[EpisodeData], X: list[np.ndarray | None], y: list[np.ndarray]
) -> Gathered:
    """The rows of every training range where the label and all inputs are finite (``X``,
    ``y``: per episode, on its frame axis; an episode whose ``X`` is None has none); one CV
    block per training range."""
    Xl, yl, bl, where = [], [], [], []
    for ei, ep in enumerate(episodes):
        Xe, ye = X[ei], y[ei]
        if Xe is None:
            continue
        for a, b in ep.train:
            m = np.isfinite(ye[a:b]) & np.isfinite(Xe[a:b]).all(axis=1)
            Xl.append(Xe[a:b][m])
            yl.append(ye[a:b][m])
            bl.append(np.full(m.sum(), len(bl)))
            where.append((ei, np.arange(a, b)[m]))
    return Gathered(np.concatenate(Xl), np.concatenate(yl), np.concatenate(bl), where)


def stream_model(cfg: TrainConfig, candidates: tuple[str, ...]) -> StreamModel:
    """An unfitted StreamModel searching ``candidates`` with the configuration's CV."""
    return StreamModel(
        candidates=candidates,
        n_folds=cfg.n_folds,
        guard=cfg.cv_guard_frames,
        random_state=cfg.seed,
        n_jobs=cfg.n_jobs,
    )


def _too_few(n: int, tag: str) -> UsageError:
    return UsageError(
        f"too few usable training frames ({n} {tag}); record longer "
        "sessions or check the episode's valid mask"
    )


@dataclass
class LedStream:
    """A stream fitted with its inputs led by the lead its CV chose."""

    model: StreamModel
    lead: int
    #: the model's out-of-fold training predictions on each episode's frame axis
    oof: list[np.ndarray]
    n_rows: int
    #: ensemble CV MSE by lead (str)
    cv_by_lead: dict[str, float]


def fit_led_stream(
    episodes: list[EpisodeData],
    X: list[np.ndarray],
    y: list[np.ndarray],
    leads: tuple[int, ...],
    cfg: TrainConfig,
    say: Say,
    *,
    title: str,
    tag: str,
    candidates: tuple[str, ...],
    digits: int,
    min_rows: int = 0,
) -> LedStream:
    """Fit a stream with its rows ``X`` led by each of ``leads`` (shifted within runs, so the
    same rows for every lead) and keep the lead with the lowest ensemble CV MSE."""
    cv: dict[str, float] = {}
    best: tuple[StreamModel, int, list] | None = None
    for lead in leads:
        led = [
            _lead(Xe, np.isfinite(Xe).all(axis=1), ep.train, lead) if lead else Xe
            for Xe, ep in zip(X, episodes, strict=True)
        ]
        rows = gather(episodes, led, y)
        del led
        if rows.y.size < min_rows:
            raise _too_few(rows.y.size, tag)
        if best is None:
            say(f"{title}: {rows.y.size} frames x {rows.X.shape[1]} features")
        pre = f"{tag} (lead {lead}) " if len(leads) > 1 else f"{tag} "
        m = stream_model(cfg, candidates).fit(
            rows.X, rows.y, rows.blocks, on_progress=lambda msg, pre=pre: say(pre + msg)
        )
        where = rows.where
        del rows  # one copy of the rows at a time (the colour map's are wide)
        cv[str(lead)] = m.cv_mse_["ensemble"]
        if best is None or cv[str(lead)] < best[0].cv_mse_["ensemble"]:
            best = (m, lead, where)
    assert best is not None  # leads is never empty
    model, lead, where = best
    if len(cv) > 1:
        say(
            f"{title}: lead {lead} frames (CV MSE by lead: "
            + ", ".join(f"{k}: {v:.{digits}f}" for k, v in cv.items())
            + ")"
        )
    n_rows = sum(len(idx) for _, idx in where)
    return LedStream(model, lead, _on_frames(model.oof_, where, episodes), n_rows, cv)


def fit_temporal_stream(
    episodes: list[EpisodeData], rows: list[StreamRows], cfg: TrainConfig, say: Say
) -> LedStream:
    """The temporal stream (flow histograms -> force difference), its lead chosen by CV."""
    return fit_led_stream(
        episodes, [r.X_t for r in rows], [r.y_t for r in rows], cfg.temporal_leads, cfg, say,
        title="temporal stream", tag="temporal", candidates=cfg.candidates, digits=4,
        min_rows=100,
    )


def temporal_integrals(
    episodes: list[EpisodeData], oof_t: list[np.ndarray], cfg: TrainConfig
) -> list[np.ndarray] | None:
    """Per episode, the leaky integrals of the temporal stream's out-of-fold predictions
    (honest noise level) that the stacked spatial model takes; None without integrals."""
    if not cfg.spatial_integral_tau_s:
        return None
    return [
        leaky_integrals(
            oof, ep.train, ep.fps, cfg.spatial_integral_tau_s, backward=cfg.integral_backward
        )
        for oof, ep in zip(oof_t, episodes, strict=True)
    ]


def _warn_colour_rows(episodes: list[EpisodeData], cfg: TrainConfig, say: Say) -> None:
    """Name the training frames without a colour row and the frame rates too slow for the
    colour map's cut-off."""
    missing, marked = _colour_gaps(episodes)
    if missing:
        say(
            f"colour map: {missing} of {marked} preprocessed training frames have no "
            "colour row (the back of the hand was not tracked)"
            + (
                "; keep the back of the hand in view behind the fingertips"
                if missing > 0.2 * marked
                else ""
            )
        )
    capped = sorted({ep.fps for ep in episodes if cfg.colour_filter(ep.fps).cutoff_hz
                     < (cfg.colour_cutoff_hz or cfg.cutoff_hz)})
    if capped:
        say(
            f"colour map: the cut-off of {cfg.colour_cutoff_hz:g} Hz is above 0.4 of the "
            f"frame rate at {', '.join(f'{f:.4g}' for f in capped)} fps; those cells are "
            f"low-passed at {', '.join(f'{0.4 * f:.3g}' for f in capped)} Hz"
        )


def fit_colour_map(
    episodes: list[EpisodeData], rows: list[StreamRows], cfg: TrainConfig, say: Say
) -> LedStream | None:
    """The fingertip colour-map model (cells -> force), its lead chosen by CV; None when the
    configuration or an episode's features have no colour map."""
    X_c = [r.X_c for r in rows]
    if not cfg.colour_map or any(x is None for x in X_c):
        return None
    _warn_colour_rows(episodes, cfg, say)
    return fit_led_stream(
        episodes, X_c, [r.y_c for r in rows], cfg.colour_leads, cfg, say,  # type: ignore[arg-type]
        title="colour map", tag="colour map", candidates=cfg.colour_candidates, digits=3,
    )


def warn_about_training_rows(episodes: list[EpisodeData], say: Say) -> None:
    """Name the episodes whose training frames the hand check marked or whose fingertip ROI
    rarely had skin."""
    for ep in episodes:
        n_bad, n_train = _implausible_hands(ep)
        if n_bad > 0.01 * n_train:
            say(
                f"{ep.name}: {n_bad} of {n_train} training frames are marked "
                f"'{HAND_IMPLAUSIBLE}' (no skin model kept the hand apart from the background "
                "there) and have no spatial estimate; a plainer, less skin-coloured desk or "
                "cover helps"
            )
        n_roi, n_marked = _spatial_coverage(ep)
        if n_marked and n_roi < 0.5 * n_marked:
            say(
                f"{ep.name}: only {n_roi} of {n_marked} training frames with a marker have skin "
                "in the fingertip ROI, so the spatial stream learns little from this episode "
                "(the skin model may have taken the desk or another skin-coloured surface for "
                "skin); keep skin-coloured surfaces away from the hand or cover them"
            )


def sustained_grips(episodes: list[EpisodeData], say: Say) -> tuple[float, float]:
    """(the largest force the training rows hold for HOLD_S, their largest label); says so
    when no strong grip is sustained (the colour of one needs time to settle)."""
    units = episodes[0].label_units
    labels = [np.where(ep.usable, ep.force_mean_N, np.nan) for ep in episodes]
    sustained = max(
        sustained_force_N(y, ep.train, ep.fps) for y, ep in zip(labels, episodes, strict=True)
    )
    peak = max(
        (
            float(np.nanmax(y[a:b]))
            for y, ep in zip(labels, episodes, strict=True)
            for a, b in ep.train
            if np.isfinite(y[a:b]).any()
        ),
        default=0.0,
    )
    if peak > 0 and sustained < 0.75 * peak:
        say(
            f"training rows: no grip above {sustained:.1f} {units} is held for {HOLD_S:g} s "
            f"(their peaks reach {peak:.1f} {units}); the skin's colour lags force, so a "
            "sustained strong grip will read low. Record a few holds of a few seconds near the "
            "top of the force range"
        )
    return sustained, peak


@dataclass
class SpatialStreams:
    """The spatial models: ``stacked`` (with the temporal integrals, when there are any) and
    ``alone`` (the paper's spatial stream, without them; None when there are none)."""

    stacked: StreamModel
    alone: StreamModel | None
    #: out-of-fold training predictions of the one the Kalman filter observes, per episode
    oof: list[np.ndarray]
    n_rows: int
    #: the range (max - min) of the stacked model's training labels
    label_ptp: float


def fit_spatial_streams(
    episodes: list[EpisodeData],
    X_s: list[np.ndarray],
    y_s: list[np.ndarray],
    integrals: slice,
    colour: bool,
    cfg: TrainConfig,
    say: Say,
) -> SpatialStreams:
    """Fit the spatial model on ``X_s`` (per episode: the spatial features, the temporal
    integrals in the columns ``integrals``, then the colour estimate when ``colour``) and,
    when there are integrals, the same model without them."""
    rows = gather(episodes, list(X_s), y_s)
    if rows.y.size < 100:
        raise _too_few(rows.y.size, "spatial")
    say(f"spatial stream: {rows.y.size} frames x {rows.X.shape[1]} features")
    candidates = cfg.candidates
    if colour and cfg.spatial_colour_estimate:
        # the colour estimate (the last spatial input) is one more ensemble candidate
        candidates = (*cfg.candidates, "colour_estimate")
    stacked = stream_model(cfg, candidates).fit(
        rows.X, rows.y, rows.blocks, on_progress=lambda m: say(f"spatial {m}")
    )
    oof = _on_frames(stacked.oof_, rows.where, episodes)
    alone = None
    if integrals.stop > integrals.start:
        # the paper's spatial stream, for the report: the same inputs without the temporal
        # integrals (fitted on its own rows: those where the picture gave features)
        keep = np.r_[0 : integrals.start, integrals.stop : X_s[0].shape[1]]
        rows_a = gather(episodes, [x[:, keep] for x in X_s], y_s)
        say(f"spatial stream alone (no temporal integrals): {rows_a.y.size} frames")
        alone = stream_model(cfg, candidates).fit(
            rows_a.X, rows_a.y, rows_a.blocks, on_progress=lambda m: say(f"spatial alone {m}")
        )
        if cfg.kalman_input == "spatial":
            oof = _on_frames(alone.oof_, rows_a.where, episodes)
    return SpatialStreams(stacked, alone, oof, int(rows.y.size), float(np.ptp(rows.y)))


def fit_fusion(
    episodes: list[EpisodeData],
    oof_s: list[np.ndarray],
    oof_t: list[np.ndarray],
    rows: list[StreamRows],
    label_range: float,
    cfg: TrainConfig,
    say: Say,
) -> tuple[KalmanFusion, list[int]]:
    """The Kalman fusion's Q and R from the out-of-fold force (``oof_s``) and force-difference
    (``oof_t``) estimates, on the training range with the most frames where both exist (the
    filter must not integrate across range gaps). Returns it and that range [episode, a, b]."""
    fusion = KalmanFusion(
        scale=(label_range / ADC_FULL_SCALE) ** 2,
        n_iter=cfg.kalman_em_iter,
        use_em=cfg.kalman_em_iter > 0,
        method=cfg.kalman_fit,
        # offline, the fused estimate of a recorded video is the RTS smoother's
        select_smooth=cfg.filter_mode == "zero_phase",
    )

    def both(r: tuple[int, int, int]) -> int:
        ei, a, b = r
        return int((np.isfinite(oof_s[ei][a:b]) & np.isfinite(oof_t[ei][a:b])).sum())

    ranges = [(ei, a, b) for ei, ep in enumerate(episodes) for a, b in ep.train]
    best = max(ranges, key=lambda r: (both(r), r[2] - r[1]))
    if both(best) < 3:
        raise UsageError(
            "no training range has frames with both a spatial and a temporal estimate, so the "
            "Kalman fusion cannot be fitted; check the messages above about the fingertip ROI"
        )
    ei, a, b = best
    r = rows[ei]
    fusion.fit(oof_s[ei][a:b], oof_t[ei][a:b], r.y_s[a:b], r.y_t[a:b])
    say(kalman_choice(fusion, episodes[0].label_units))
    return fusion, [ei, a, b]


def training_info(
    episodes: list[EpisodeData],
    *,
    spatial: SpatialStreams,
    temporal: LedStream,
    colour: LedStream | None,
    label_range: float,
    em_range: list[int],
    grips: tuple[float, float],
) -> dict[str, Any]:
    """What the manifest records about the training data and the choices made on it."""
    sustained, peak = grips
    info: dict[str, Any] = {
        "training_data_sha256": training_hash(episodes),
        "training": {
            "episodes": [
                {
                    "name": ep.name,
                    "content_sha256": ep.content_sha256,
                    "train": [list(r) for r in ep.train],
                    # what rig predict compares a video with
                    "fps": ep.fps,
                    "width": ep.width,
                    "height": ep.height,
                }
                for ep in episodes
            ],
            "rows_spatial": spatial.n_rows,
            "rows_temporal": temporal.n_rows,
            "label_range_N": label_range,
            "kalman_em_range": em_range,
            # the largest force the training rows hold for HOLD_S, and their largest label
            "sustained_force_N": sustained,
            "hold_s": HOLD_S,
            "peak_force_N": peak,
        },
        "label_units": episodes[0].label_units,
    }
    if colour is not None:
        info["colour_lead_cv_mse"] = colour.cv_by_lead
    info["temporal_lead_cv_mse"] = temporal.cv_by_lead
    return info
