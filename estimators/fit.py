"""Fitting: the stages of ``fit_force_model`` on the training ranges of in-memory episodes.

Model selection is time-blocked cross-validation inside the training rows only
(estimators.models); the Kalman filter's Q and R are learned on the *out-of-fold* training
predictions; test rows are never read: poisoning them leaves the fitted model bit-identical
(tests/test_est_split_discipline.py).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from dataset.errors import UsageError
from estimators.config import TrainConfig
from estimators.features import reason_code
from estimators.fusion import ADC_FULL_SCALE, KalmanFusion, selection_note
from estimators.model import ForceModel
from estimators.models import StreamModel
from estimators.preprocess import HAND_IMPLAUSIBLE
from estimators.rows import (
    EpisodeData,
    _lead,
    leaky_integrals,
    learn_limits,
    stream_rows,
    training_hash,
)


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


def fit_force_model(
    episodes: list[EpisodeData],
    cfg: TrainConfig,
    *,
    on_progress: Callable[[str], None] | None = None,
) -> ForceModel:
    """Fit the whole estimator on the training ranges of ``episodes`` (never their tests)."""
    say = on_progress or (lambda _m: None)
    # the colour and temporal leads are chosen below among their candidates; rows are built
    # without them (a config passed back in from a fitted model must not add a lead twice)
    cfg = replace(cfg, colour_lead_frames=0, temporal_lead_frames=0)
    limits = learn_limits(episodes, cfg)
    per_ep_rows = [stream_rows(ep, ep.train, limits, cfg) for ep in episodes]
    common = {
        "candidates": cfg.candidates,
        "n_folds": cfg.n_folds,
        "guard": cfg.cv_guard_frames,
        "random_state": cfg.seed,
        "n_jobs": cfg.n_jobs,
    }

    def gather(key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
        Xl, yl, bl, where = [], [], [], []
        for ei, ep in enumerate(episodes):
            rows = per_ep_rows[ei]
            X = getattr(rows, "X_" + key)
            if X is None:
                continue
            y = getattr(rows, "y_" + key)
            for a, b in ep.train:
                m = np.isfinite(y[a:b]) & np.isfinite(X[a:b]).all(axis=1)
                Xl.append(X[a:b][m])
                yl.append(y[a:b][m])
                bl.append(np.full(m.sum(), len(bl)))
                where.append((ei, np.arange(a, b)[m]))
        return np.concatenate(Xl), np.concatenate(yl), np.concatenate(bl), where

    def choose_lead(
        key: str, leads: tuple[int, ...], title: str, tag: str, candidates: tuple[str, ...],
        digits: int, min_rows: int = 0,
    ) -> tuple[StreamModel, int, list, dict[str, float]]:
        """Fit the stream ``key`` ("t", "c") with its rows led by each of ``leads`` (shifted
        within runs, so the same rows for every lead), keep the lead with the lowest ensemble
        CV MSE and leave the rows led by it. Returns (model, lead, where, CV MSE by lead)."""
        unled = [getattr(r, "X_" + key) for r in per_ep_rows]

        def apply(lead: int) -> None:
            for ei, ep in enumerate(episodes):
                X = unled[ei]
                led = _lead(X, np.isfinite(X).all(axis=1), ep.train, lead) if lead else X
                setattr(per_ep_rows[ei], "X_" + key, led)

        cv: dict[str, float] = {}
        best: tuple[StreamModel, int, list] | None = None
        for lead in leads:
            apply(lead)
            X_, y_, b_, where = gather(key)
            if y_.size < min_rows:
                raise UsageError(
                    f"too few usable training frames ({y_.size} {tag}); record longer "
                    "sessions or check the episode's valid mask"
                )
            if best is None:
                say(f"{title}: {y_.size} frames x {X_.shape[1]} features")
            pre = f"{tag} (lead {lead}) " if len(leads) > 1 else f"{tag} "
            m = StreamModel(**{**common, "candidates": candidates}).fit(
                X_, y_, b_, on_progress=lambda msg, pre=pre: say(pre + msg)
            )
            del X_, y_, b_  # one copy of the rows at a time (the colour map's are wide)
            cv[str(lead)] = m.cv_mse_["ensemble"]
            if best is None or cv[str(lead)] < best[0].cv_mse_["ensemble"]:
                best = (m, lead, where)
        assert best is not None  # leads is never empty
        model, lead, where = best
        apply(lead)
        if len(cv) > 1:
            say(
                f"{title}: lead {lead} frames (CV MSE by lead: "
                + ", ".join(f"{k}: {v:.{digits}f}" for k, v in cv.items())
                + ")"
            )
        return model, lead, where, cv

    tm, best_t, where_t, t_lead_cv = choose_lead(
        "t", cfg.temporal_leads, "temporal stream", "temporal", cfg.candidates, 4, min_rows=100
    )
    cfg = replace(cfg, temporal_lead_frames=best_t)
    n_rows_t = sum(len(idx) for _, idx in where_t)
    oof_t = _on_frames(tm.oof_, where_t, episodes)
    n_base = per_ep_rows[0].X_s.shape[1]  # the spatial inputs before the temporal integrals
    if cfg.spatial_integral_tau_s:
        # stacking on the temporal stream's out-of-fold predictions (honest noise level)
        for ei, ep in enumerate(episodes):
            rows = per_ep_rows[ei]
            li = leaky_integrals(
                oof_t[ei], ep.train, ep.fps, cfg.spatial_integral_tau_s,
                backward=cfg.integral_backward,
            )
            rows.X_s = np.concatenate([rows.X_s, li], axis=1)
    cm = None
    if cfg.colour_map and all(r.X_c is not None for r in per_ep_rows):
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
        cm, best_lead, where_c, lead_cv = choose_lead(
            "c", cfg.colour_leads, "colour map", "colour map", cfg.colour_candidates, 3
        )
        cfg = replace(cfg, colour_lead_frames=best_lead)
        # stacking on the colour model's out-of-fold predictions (honest noise level)
        oof_c = _on_frames(cm.oof_, where_c, episodes)
        for ei, rows in enumerate(per_ep_rows):
            rows.X_s = np.concatenate([rows.X_s, oof_c[ei][:, None]], axis=1)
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
    # sustained strong grips in the training rows (the colour of one needs time to settle)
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
    Xs_, ys_, bs_, where_s = gather("s")
    if ys_.size < 100:
        raise UsageError(
            f"too few usable training frames ({ys_.size} spatial); record longer "
            "sessions or check the episode's valid mask"
        )
    say(f"spatial stream: {ys_.size} frames x {Xs_.shape[1]} features")
    spatial_common = common
    if cm is not None and cfg.spatial_colour_estimate:
        # the colour estimate (the last spatial input) is one more ensemble candidate
        spatial_common = {**common, "candidates": (*cfg.candidates, "colour_estimate")}
    sp = StreamModel(**spatial_common).fit(
        Xs_, ys_, bs_, on_progress=lambda m: say(f"spatial {m}")
    )
    sp_alone = None
    n_int = per_ep_rows[0].X_s.shape[1] - n_base - (cm is not None)
    if n_int > 0:
        # the paper's spatial stream, for the report: the same inputs without the temporal
        # integrals (fitted on its own rows: those where the picture gave features)
        keep = np.r_[0:n_base, n_base + n_int : per_ep_rows[0].X_s.shape[1]]
        for rows in per_ep_rows:
            rows.X_a = rows.X_s[:, keep]
        Xa_, ya_, ba_, where_a = gather("a")
        say(f"spatial stream alone (no temporal integrals): {ya_.size} frames")
        sp_alone = StreamModel(**spatial_common).fit(
            Xa_, ya_, ba_, on_progress=lambda m: say(f"spatial alone {m}")
        )
        del Xa_
    # out-of-fold spatial predictions back on the frame axis, per training range
    oof_s = _on_frames(sp.oof_, where_s, episodes)
    if cfg.kalman_input == "spatial" and sp_alone is not None:
        oof_s = _on_frames(sp_alone.oof_, where_a, episodes)
    label_range = cfg.label_range_N
    if label_range is None:
        label_range = float(np.ptp(ys_)) or 1.0
    scale = (label_range / ADC_FULL_SCALE) ** 2
    fusion = KalmanFusion(
        scale=scale,
        n_iter=cfg.kalman_em_iter,
        use_em=cfg.kalman_em_iter > 0,
        method=cfg.kalman_fit,
        # offline, the fused estimate of a recorded video is the RTS smoother's
        select_smooth=cfg.filter_mode == "zero_phase",
    )
    # EM on the training range with the most frames where both streams have an out-of-fold
    # estimate (the filter must not integrate across range gaps)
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
    rows = per_ep_rows[ei]
    fusion.fit(oof_s[ei][a:b], oof_t[ei][a:b], rows.y_s[a:b], rows.y_t[a:b])
    say(kalman_choice(fusion, units))
    info = {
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
            "rows_spatial": int(ys_.size),
            "rows_temporal": n_rows_t,
            "label_range_N": label_range,
            "kalman_em_range": [ei, a, b],
            # the largest force the training rows hold for HOLD_S, and their largest label
            "sustained_force_N": sustained,
            "hold_s": HOLD_S,
            "peak_force_N": peak,
        },
        "label_units": episodes[0].label_units,
    }
    if cm is not None:
        info["colour_lead_cv_mse"] = lead_cv
    info["temporal_lead_cv_mse"] = t_lead_cv
    return ForceModel(cfg, limits, sp, tm, fusion, info, cm, sp_alone)


def kalman_choice(fusion: KalmanFusion, units: str = "N") -> str:
    """One line on the Kalman fit: the method used and, when ``auto`` compared two, the
    training-block MSE (in ``units`` squared) that decided."""
    note = selection_note(fusion.to_dict(), units)
    return f"Kalman fusion: Q and R by {fusion.method_}" + (f" ({note})" if note else "")

