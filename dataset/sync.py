"""Clock alignment: map MCU time to video time from the LED edges.

Model: ``t_video_s = offset_s + scale * t_mcu_us * 1e-6``; ``drift_ppm = (scale - 1) * 1e6``
(video seconds per MCU second, minus one; an MCU clock running fast by +x ppm gives a drift of
about -x ppm). With both edges seen on both clocks the two-point fit is exact (the residuals
are zero by construction); the check that the two files belong together is the spacing test:
the video spacing of the edges must equal the MCU spacing within the clock tolerance plus two
frames, and the MCU spacing must match the recording's ``led_ms``.

When the off edge is missing from the video (the camera stopped first) or from the recording
(recording stopped first), only the offset is fitted from the on edge, ``scale`` stays 1
(drift 0) and a warning says so: at 500 ppm the mapping then drifts by 0.5 ms per second
after the on edge. If one side shows the off edge and the other side should have seen it
but did not, the files do not belong together: :class:`SyncError`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from dataset.errors import SyncError

MODE_FULL = "offset+drift"
MODE_OFFSET = "offset-only"


@dataclass(frozen=True, kw_only=True)
class SyncResult:
    """MCU-to-video clock mapping and the evidence for it."""

    #: Video time (s) of MCU time 0.
    offset_s: float
    #: Video seconds per MCU second.
    scale: float
    #: "offset+drift" or "offset-only".
    mode: str
    led_on_mcu_us: int
    led_off_mcu_us: int | None
    led_on_video_s: float
    led_off_video_s: float | None
    #: Model minus measured video time of each edge used (s): (on,) or (on, off).
    residuals_s: tuple[float, ...]
    #: Recording's nominal LED on time (ms, MCU clock).
    led_ms: float
    #: Edge spacing on each clock (s) when both are known.
    spacing_mcu_s: float | None = None
    spacing_video_s: float | None = None
    warnings: tuple[str, ...] = field(default_factory=tuple)
    #: "pulse" (the two edges above) or "coded" (every edge of the matched marks).
    sync_mode: str = "pulse"
    #: Coded sync: the recording's session id, the edges fitted / rejected as outliers, the
    #: marks of the recording's schedule the video covers (first, last index), and the
    #: residual RMS / max (s) of the fitted edges timed inside an exposure (an edge in the gap
    #: between exposures is only known to lie in that gap).
    session_id: int | None = None
    n_edges: int = 0
    n_rejected: int = 0
    marks_matched: tuple[int, int] | None = None
    residual_rms_s: float | None = None
    residual_max_s: float | None = None
    #: Coded sync: where the residuals step (a video that dropped or duplicated frames):
    #: (video time s, step s) of each step found.
    residual_steps: tuple[tuple[float, float], ...] = field(default_factory=tuple)
    #: Coded sync: frames the trace fit modelled (0: the edge fit stands, see
    #: :mod:`dataset.sync_trace`) and its standard deviation of the drift (ppm).
    trace_frames: int = 0
    drift_sd_ppm: float | None = None

    @property
    def drift_ppm(self) -> float:
        return (self.scale - 1.0) * 1e6

    def mcu_to_video_s(self, t_mcu_us: np.ndarray | int) -> np.ndarray:
        """Video-clock time (s) of MCU timestamps (us). Shape preserved."""
        t = np.asarray(t_mcu_us, dtype=np.float64)
        return self.offset_s + self.scale * (t * 1e-6)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["drift_ppm"] = self.drift_ppm
        d["residuals_s"] = list(self.residuals_s)
        d["warnings"] = list(self.warnings)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SyncResult:
        keys = {f for f in cls.__dataclass_fields__}
        kw = {k: v for k, v in d.items() if k in keys}
        kw["residuals_s"] = tuple(kw.get("residuals_s", ()))
        kw["warnings"] = tuple(kw.get("warnings", ()))
        if kw.get("marks_matched") is not None:
            kw["marks_matched"] = tuple(kw["marks_matched"])
        kw["residual_steps"] = tuple(tuple(x) for x in kw.get("residual_steps", ()))
        return cls(**kw)


def fit_clock(
    *,
    on_mcu_us: int,
    off_mcu_us: int | None,
    on_video_s: float,
    off_video_s: float | None,
    led_ms: float,
    frame_period_s: float,
    video_end_s: float,
    mcu_end_us: int,
    tolerance_ppm: float = 5000.0,
    sample_period_s: float = 0.01,
) -> SyncResult:
    """Fit offset and drift from the LED edges on both clocks (see the module docstring).

    ``video_end_s``: end of the last frame's exposure; ``mcu_end_us``: last sample's time;
    ``tolerance_ppm``: how far the two clocks may disagree (a ceramic resonator: 0.5%).
    """
    tol = tolerance_ppm * 1e-6
    slack_s = 2 * frame_period_s + 2 * sample_period_s
    led_s = led_ms * 1e-3
    spacing_mcu = _spacing_mcu(on_mcu_us, off_mcu_us, led_s, tol, sample_period_s)
    spacing_video = _spacing_video(on_video_s, off_video_s, spacing_mcu, led_s, led_ms=led_ms,
                                   tol=tol, slack_s=slack_s, tolerance_ppm=tolerance_ppm)
    if spacing_mcu is not None and spacing_video is not None:
        assert off_mcu_us is not None and off_video_s is not None
        scale = spacing_video / spacing_mcu
        offset = on_video_s - scale * on_mcu_us * 1e-6
        res_on = offset + scale * on_mcu_us * 1e-6 - on_video_s
        res_off = offset + scale * off_mcu_us * 1e-6 - off_video_s
        return SyncResult(
            offset_s=offset,
            scale=scale,
            mode=MODE_FULL,
            led_on_mcu_us=int(on_mcu_us),
            led_off_mcu_us=int(off_mcu_us),
            led_on_video_s=float(on_video_s),
            led_off_video_s=float(off_video_s),
            residuals_s=(float(res_on), float(res_off)),
            led_ms=float(led_ms),
            spacing_mcu_s=spacing_mcu,
            spacing_video_s=spacing_video,
        )
    warning = _offset_only_warning(
        spacing_mcu, spacing_video, on_video_s=on_video_s, on_mcu_us=on_mcu_us,
        video_end_s=video_end_s, mcu_end_us=mcu_end_us, led_ms=led_ms, tol=tol,
        slack_s=slack_s, tolerance_ppm=tolerance_ppm,
    )
    offset = on_video_s - on_mcu_us * 1e-6
    return SyncResult(
        offset_s=offset,
        scale=1.0,
        mode=MODE_OFFSET,
        led_on_mcu_us=int(on_mcu_us),
        led_off_mcu_us=None if off_mcu_us is None else int(off_mcu_us),
        led_on_video_s=float(on_video_s),
        led_off_video_s=None if off_video_s is None else float(off_video_s),
        residuals_s=(0.0,),
        led_ms=float(led_ms),
        spacing_mcu_s=spacing_mcu,
        spacing_video_s=spacing_video,
        warnings=(warning,),
    )


def _spacing_mismatch(what: str, led_ms: float) -> SyncError:
    """The error for LED spacings that do not agree between the video and the recording."""
    return SyncError(
        f"LED spacing inconsistent: {what}; are the video and the recording from the same "
        f"session? (led_ms={led_ms:g})"
    )


def _spacing_mcu(on_mcu_us: int, off_mcu_us: int | None, led_s: float, tol: float,
                 sample_period_s: float) -> float | None:
    """How long (s) the recording's LED was on, checked against its ``led_ms``; None without
    an off edge."""
    if off_mcu_us is None:
        return None
    spacing_mcu = (off_mcu_us - on_mcu_us) * 1e-6
    if abs(spacing_mcu - led_s) > tol * led_s + 2 * sample_period_s:
        raise SyncError(
            f"the recording's LED was on for {spacing_mcu:.3f} s but its led_ms says "
            f"{led_s:.3f} s: the recording is damaged or not from this firmware"
        )
    return spacing_mcu


def _spacing_video(on_video_s: float, off_video_s: float | None, spacing_mcu: float | None,
                   led_s: float, *, led_ms: float, tol: float, slack_s: float,
                   tolerance_ppm: float) -> float | None:
    """How long (s) the video's LED was on, checked against the recording's spacing (or
    ``led_s`` without one); None without an off edge."""
    if off_video_s is None:
        return None
    spacing_video = off_video_s - on_video_s
    expected = spacing_mcu if spacing_mcu is not None else led_s
    if abs(spacing_video - expected) > tol * expected + slack_s:
        raise _spacing_mismatch(
            f"the video's LED was on for {spacing_video:.3f} s, the recording's for "
            f"{expected:.3f} s (tolerance {tolerance_ppm:g} ppm)", led_ms
        )
    return spacing_video


def _offset_only_warning(spacing_mcu: float | None, spacing_video: float | None, *,
                         on_video_s: float, on_mcu_us: int, video_end_s: float,
                         mcu_end_us: int, led_ms: float, tol: float, slack_s: float,
                         tolerance_ppm: float) -> str:
    """With an off edge missing from one file or both: check that it really could not have
    been seen (a :class:`SyncError` if that file runs long enough to show it) and say why the
    fit is offset only."""
    led_s = led_ms * 1e-3
    if spacing_mcu is not None and spacing_video is None:
        latest = on_video_s + spacing_mcu * (1 + tol) + slack_s
        if video_end_s > latest:
            raise _spacing_mismatch(
                f"the recording's LED went off {spacing_mcu:.3f} s after it lit, but the video "
                f"runs {video_end_s - on_video_s:.3f} s past the on edge without an off edge",
                led_ms,
            )
        return ("the video ends before the LED went off: offset only, drift assumed 0 "
                f"(error grows by up to {tolerance_ppm * 1e-3:g} ms per s after the on edge)")
    rec_len = (mcu_end_us - on_mcu_us) * 1e-6
    if spacing_video is not None and spacing_mcu is None:
        if rec_len > spacing_video * (1 + tol) + slack_s:
            raise _spacing_mismatch(
                f"the video's LED went off {spacing_video:.3f} s after it lit, but the recording "
                f"runs {rec_len:.3f} s past its on edge with the LED still on", led_ms
            )
        return "the recording ends before the LED went off: offset only, drift assumed 0"
    if rec_len > led_s * (1 + tol) + slack_s and video_end_s - on_video_s > led_s * (
        1 + tol
    ) + slack_s:
        raise _spacing_mismatch(
            "neither file shows the LED going off although both run long enough", led_ms
        )
    return "no off edge in either file: offset only, drift assumed 0"


# ---------------------------------------------------------------------------------------------
# Coded sync: match the video's marks to the recording's schedule, fit every edge

#: Largest clock disagreement the mark matching allows (ppm): a ceramic resonator (500 ppm)
#: plus the camera's own clock error.
MATCH_TOLERANCE_PPM = 1000.0
#: Slack of a mark's position (s) and of its length (s) in the matching.
MATCH_SLACK_S = 0.025
MATCH_LENGTH_SLACK_S = 0.012
#: A match needs at least this many marks, and this fraction of the video's marks.
MIN_MATCHED_MARKS = 6
MIN_MATCHED_FRACTION = 0.5
#: The first line: pairs among this many edges timed inside an exposure, and the distance
#: (s) within which an edge agrees with a pair's line.
CONSENSUS_EDGES = 40
CONSENSUS_TOL_S = 1e-3
#: Residuals larger than this many sigma (after the robust fit) are outliers.
OUTLIER_SIGMA = 5.0
#: The trace fit may move the edge fit's line by at most this much at any edge (s); more,
#: and it is not trusted (the edge fit stands).
TRACE_MAX_SHIFT_S = 1e-3
#: Most residuals kept in SyncResult.residuals_s (evenly spaced over the edges).
MAX_STORED_RESIDUALS = 1000


@dataclass(frozen=True, kw_only=True)
class MarkMatch:
    """How the video's marks line up with a recording's schedule (:func:`match_marks`)."""

    #: (P, 2) index pairs (video mark, recording mark).
    pairs: np.ndarray
    #: Marks in the video, and the best score of another alignment (for ambiguity).
    n_video: int
    runner_up: int
    #: Video time minus MCU time (s) of the alignment (scale 1).
    offset_s: float

    @property
    def score(self) -> int:
        return int(self.pairs.shape[0])

    def accepted(self) -> bool:
        need = max(MIN_MATCHED_MARKS, int(np.ceil(MIN_MATCHED_FRACTION * self.n_video)))
        return self.score >= need and self.score >= 2 * self.runner_up


def match_marks(video_marks_s: np.ndarray, rec_marks_s: np.ndarray, *,
                tolerance_ppm: float = MATCH_TOLERANCE_PPM, max_anchors: int = 16) -> MarkMatch:
    """Find where the video's marks sit in the recording's schedule, by their pattern.

    ``video_marks_s``: (n, 2) dark start and end of each mark seen (video clock, s);
    ``rec_marks_s``: (M, 2) the same for the recording's schedule (MCU clock, s). For anchor
    marks spread over the video, every recording mark of a similar length is tried as its
    partner; an alignment scores the video marks that then land on a recording mark of the
    same length (within ``MATCH_SLACK_S`` plus ``tolerance_ppm`` of the distance from the
    anchor). Nothing assumes the video shows the first or last mark, nor every mark.
    """
    v = np.asarray(video_marks_s, dtype=np.float64).reshape(-1, 2)
    r = np.asarray(rec_marks_s, dtype=np.float64).reshape(-1, 2)
    n, m = v.shape[0], r.shape[0]
    empty = MarkMatch(pairs=np.zeros((0, 2), np.int64), n_video=n, runner_up=0, offset_s=0.0)
    if n == 0 or m == 0:
        return empty
    vs, vd = v[:, 0], v[:, 1] - v[:, 0]
    rs, rd = r[:, 0], r[:, 1] - r[:, 0]
    tol = tolerance_ppm * 1e-6
    results: list[tuple[int, float, int, int]] = []  # score, offset, anchor, partner
    for i in np.unique(np.linspace(0, n - 1, min(n, max_anchors)).round().astype(int)):
        ks = np.flatnonzero(np.abs(rd - vd[i]) <= MATCH_LENGTH_SLACK_S)
        if ks.size == 0:
            continue
        off = vs[i] - rs[ks]  # (K,)
        # for every candidate and video mark: the nearest recording mark
        want = vs[None, :] - off[:, None]  # (K, n) in MCU time
        idx = np.clip(np.searchsorted(rs, want), 1, m - 1)
        nearer = np.where(np.abs(rs[idx - 1] - want) < np.abs(rs[idx] - want), idx - 1, idx)
        err = np.abs(rs[nearer] - want)
        slack = MATCH_SLACK_S + tol * np.abs(vs[None, :] - vs[i])
        ok = (err <= slack) & (np.abs(rd[nearer] - vd[None, :]) <= MATCH_LENGTH_SLACK_S)
        scores = ok.sum(axis=1)
        for kk in np.argsort(scores)[::-1][:3]:
            results.append((int(scores[kk]), float(off[kk]), int(i), int(ks[kk])))
    if not results:
        return empty
    results.sort(key=lambda x: -x[0])
    best = results[0]
    runner = max((sc for sc, o, _, _ in results if abs(o - best[1]) > 0.2), default=0)
    # the pairs of the best alignment (one recording mark per video mark)
    score, off, i, _ = best
    want = vs - off
    idx = np.clip(np.searchsorted(rs, want), 1, m - 1) if m > 1 else np.zeros(n, np.int64)
    nearer = (np.where(np.abs(rs[idx - 1] - want) < np.abs(rs[idx] - want), idx - 1, idx)
              if m > 1 else idx)
    err = np.abs(rs[nearer] - want)
    slack = MATCH_SLACK_S + tol * np.abs(vs - vs[i])
    ok = (err <= slack) & (np.abs(rd[nearer] - vd) <= MATCH_LENGTH_SLACK_S)
    j = np.flatnonzero(ok)
    k = nearer[j]
    _, first = np.unique(k, return_index=True)  # a recording mark pairs with one video mark
    pairs = np.stack([j[first], k[first]], axis=1).astype(np.int64)
    return MarkMatch(pairs=pairs, n_video=n, runner_up=int(runner), offset_s=float(off))


def _weighted_line(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """Weighted least-squares ``y = a + b x``; returns (a, b)."""
    sw = np.sqrt(w)
    A = np.stack([sw, sw * x], axis=1)
    (a, b), *_ = np.linalg.lstsq(A, sw * y, rcond=None)
    return float(a), float(b)


def _consensus_line(xr: np.ndarray, y: np.ndarray, s: np.ndarray,
                    in_gap: np.ndarray) -> tuple[float, float]:
    """A first line ``y = a + b xr`` that most edges agree with: through each pair of up to
    :data:`CONSENSUS_EDGES` edges timed inside an exposure (evenly spaced), the one with the
    most edges within :data:`CONSENSUS_TOL_S`, refitted by weighted least squares over them.
    A video that dropped a frame halfway then starts from the larger side, not from a
    compromise tilted across the step; the weighted least-squares line of all edges when
    fewer than two are precise."""
    precise = np.flatnonzero(~in_gap)
    if precise.size < 2:
        return _weighted_line(xr, y, 1 / s**2)
    pick = precise[np.unique(np.linspace(0, precise.size - 1, min(precise.size,
                                                                  CONSENSUS_EDGES)).astype(int))]
    i, j = np.triu_indices(pick.size, k=1)
    i, j = pick[i], pick[j]
    dx = xr[j] - xr[i]
    ok = np.abs(dx) > 1e-9
    i, j, dx = i[ok], j[ok], dx[ok]
    if i.size == 0:
        return _weighted_line(xr, y, 1 / s**2)
    b = (y[j] - y[i]) / dx
    a = y[i] - b * xr[i]
    resid = np.abs(a[:, None] + b[:, None] * xr[precise][None, :] - y[precise][None, :])
    inl = resid <= CONSENSUS_TOL_S
    score = inl.sum(axis=1) - np.where(inl, resid, 0.0).sum(axis=1) / CONSENSUS_TOL_S / 1e3
    best = int(np.argmax(score))
    sel = precise[inl[best]]
    if sel.size < 2:
        return float(a[best]), float(b[best])
    return _weighted_line(xr[sel], y[sel], 1 / s[sel] ** 2)


def residual_steps(t_video_s: np.ndarray, residuals_s: np.ndarray, *, min_step_s: float,
                   min_side: int = 4) -> list[tuple[float, float]]:
    """Steps in a residual series (time-ordered): where the video's clock jumps against the
    recording's, as a dropped or duplicated frame does. Returns (video time, step s) pairs:
    the split into two levels with the least absolute deviation, kept when the levels' medians
    differ by ``min_step_s`` or more, then recursively on both sides."""
    t = np.asarray(t_video_s, dtype=np.float64)
    r = np.asarray(residuals_s, dtype=np.float64)
    order = np.argsort(t)
    t, r = t[order], r[order]
    out: list[tuple[float, float]] = []

    def split(lo: int, hi: int) -> None:
        if hi - lo < 2 * min_side:
            return
        # the split that best explains the residuals as two levels (least absolute deviations)
        best_cost, best_s = np.inf, -1
        for s in range(lo + min_side, hi - min_side + 1):
            a, b = r[lo:s], r[s:hi]
            cost = float(np.abs(a - np.median(a)).sum() + np.abs(b - np.median(b)).sum())
            if cost < best_cost:
                best_cost, best_s = cost, s
        if best_s < 0:
            return
        best = float(np.median(r[best_s:hi]) - np.median(r[lo:best_s]))
        if abs(best) < min_step_s:
            return
        out.append((float((t[best_s - 1] + t[best_s]) / 2), best))
        split(lo, best_s)
        split(best_s, hi)

    split(0, t.size)
    return sorted(out)


def fit_coded(
    *,
    video_edges,  # dataset.led.CodedMarks
    rec_marks_mcu_us: np.ndarray,
    on_mcu_us: int,
    off_mcu_us: int | None,
    led_ms: float,
    frame_period_s: float,
    session_id: int | None,
    match: MarkMatch | None = None,
    where: str = "the video",
    tolerance_ppm: float = MATCH_TOLERANCE_PPM,
) -> SyncResult:
    """Fit offset and drift over every edge of the matched marks (coded sync).

    The video's marks are matched to the recording's schedule (:func:`match_marks`; a pair
    whose patterns do not line up is refused with :class:`SyncError`), every matched edge
    (each mark's start and end, and the LED window's start and end when both files show them)
    is paired with its MCU tick, and ``t_video = offset + scale * t_mcu`` is fitted: from the
    line most edges agree with (:func:`_consensus_line`), by robust least squares
    (``scipy.optimize.least_squares``, Cauchy loss, each edge weighted by its timing
    uncertainty: an edge in the unexposed gap between exposures counts for little), then by
    weighted least squares over the edges within :data:`OUTLIER_SIGMA` of the robust fit.
    Steps in the residuals (dropped or duplicated frames) are reported as warnings; without
    one, the kept edges' frames then refine the line through the camera's exposure model
    (:func:`dataset.sync_trace.fit_trace`) when the marks carry their frames and exposure.
    """
    rec = np.asarray(rec_marks_mcu_us, dtype=np.int64).reshape(-1, 2)
    if match is None:
        match = match_marks(video_edges.marks_video_s, rec * 1e-6, tolerance_ppm=tolerance_ppm)
    if not match.accepted():
        sid = "" if session_id is None else f" (session_id {session_id})"
        raise SyncError(
            f"the LED code in {where} does not match the recording{sid}: at best "
            f"{match.score} of its {match.n_video} dark marks line up with the recording's "
            f"schedule (another alignment: {match.runner_up}); are the video and the recording "
            "from the same session?"
        )
    x, y, s, used = _paired_edges(video_edges, rec, match)
    x_ref = float(np.mean(x))
    a0, b0 = _consensus_line((x - x_ref) * 1e-6, y, s, np.array([e.in_gap for e in used]))
    x, y, s, used = _add_window_edges(video_edges.edges, x, y, s, used, x_ref=x_ref, a0=a0,
                                      b0=b0, on_mcu_us=on_mcu_us, off_mcu_us=off_mcu_us,
                                      frame_period_s=frame_period_s)
    xr = (x - x_ref) * 1e-6
    gap = np.array([e.in_gap for e in used])
    a, b, keep = _robust_line(xr, y, s, gap, np.array([e.lo_s for e in used]),
                              np.array([e.hi_s for e in used]), a0, b0)
    precise = s < 0.5 * frame_period_s / np.sqrt(3)  # not in an exposure gap
    res = a + b * xr - y  # model minus measured (s)
    steps = residual_steps(y[precise], res[precise], min_step_s=max(0.4 * frame_period_s, 1e-3))
    # one line through the frames only where the video's clock has no step
    trace = None if steps else _trace_fit(used, xr, keep, 2 * match.score, a, b,
                                          getattr(video_edges, "exposure_s", None))
    if trace is not None:
        a, b = trace.a, trace.b
        res = a + b * xr - y
    offset = a - b * x_ref * 1e-6
    warnings = [
        f"the edge residuals step by {step * 1e3:+.1f} ms near {t_s:.2f} s of video: the "
        "video dropped or duplicated frames there, labels on one side are off by that much"
        for t_s, step in steps
    ]
    fine = keep & ~gap  # the residual figures: edges timed inside an exposure
    n_rej = int((~keep).sum())
    if n_rej:
        warnings.append(f"{n_rej} of {keep.size} LED edges rejected as outliers")
    stored = res[keep]
    if stored.size > MAX_STORED_RESIDUALS:
        stored = stored[np.linspace(0, stored.size - 1, MAX_STORED_RESIDUALS).astype(int)]
    on_v = float(offset + b * on_mcu_us * 1e-6)
    off_v = None if off_mcu_us is None else float(offset + b * off_mcu_us * 1e-6)
    return SyncResult(
        offset_s=float(offset),
        scale=float(b),
        mode=MODE_FULL,
        led_on_mcu_us=int(on_mcu_us),
        led_off_mcu_us=None if off_mcu_us is None else int(off_mcu_us),
        led_on_video_s=on_v,
        led_off_video_s=off_v,
        residuals_s=tuple(float(r) for r in stored),
        led_ms=float(led_ms),
        warnings=tuple(warnings),
        sync_mode="coded",
        session_id=session_id,
        n_edges=int(keep.sum()),
        n_rejected=n_rej,
        marks_matched=(int(match.pairs[:, 1].min()), int(match.pairs[:, 1].max())),
        residual_rms_s=float(np.sqrt(np.mean(res[fine] ** 2))) if fine.any() else None,
        residual_max_s=float(np.abs(res[fine]).max()) if fine.any() else None,
        residual_steps=tuple((float(t_s), float(st)) for t_s, st in steps),
        trace_frames=0 if trace is None else trace.n_frames,
        drift_sd_ppm=None if trace is None else trace.drift_sd_ppm,
    )


def _trace_fit(used: list, xr: np.ndarray, keep: np.ndarray, n_paired: int, a: float,
               b: float, exposure_s: float | None):
    """The trace fit (:func:`dataset.sync_trace.fit_trace`) over the kept edges, from the
    edge fit's line: the first ``n_paired`` of ``used`` are the marks' (off, on) pairs, the
    rest window edges. None without an exposure or the edges' frames, and when it would move
    the line by more than :data:`TRACE_MAX_SHIFT_S` at any edge."""
    from dataset.sync_trace import fit_trace

    if exposure_s is None:
        return None
    groups: list[list[tuple[object, float]]] = []
    for i in range(0, n_paired, 2):
        g = [(used[j], float(xr[j])) for j in (i, i + 1) if keep[j]]
        if g:
            groups.append(g)
    groups += [[(used[j], float(xr[j]))] for j in range(n_paired, len(used)) if keep[j]]
    fit = fit_trace(groups, a0=a, b0=b, exposure_s=exposure_s)
    if fit is None or np.abs(fit.a + fit.b * xr - (a + b * xr)).max() > TRACE_MAX_SHIFT_S:
        return None
    return fit


def _paired_edges(video_edges, rec: np.ndarray, match: MarkMatch
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """Both edges of every matched mark: (MCU times us, video times s, sigmas s, the
    TimedEdge of each)."""
    edges = video_edges.edges
    xs: list[float] = []  # MCU us
    used: list = []  # the TimedEdge of each
    for j, k in match.pairs:
        e_off, e_on = video_edges.mark_edges[j]
        for ei, t_mcu in ((e_off, rec[k, 0]), (e_on, rec[k, 1])):
            xs.append(float(t_mcu))
            used.append(edges[ei])
    x = np.asarray(xs)
    y = np.array([e.t_video_s for e in used])
    s = np.array([e.sigma_s for e in used])
    return x, y, s, used


def _add_window_edges(edges, x: np.ndarray, y: np.ndarray, s: np.ndarray, used: list, *,
                      x_ref: float, a0: float, b0: float, on_mcu_us: int,
                      off_mcu_us: int | None, frame_period_s: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """The marks' edges plus the LED window's start and end edges that line up with the first
    guess ``t_video = a0 + b0 * (t_mcu - x_ref)`` (within half a frame and 3 sigma)."""
    used = list(used)
    for e in edges:
        t_mcu = {"start": on_mcu_us, "end": off_mcu_us}.get(e.role)
        if t_mcu is None:
            continue
        pred = a0 + b0 * (t_mcu - x_ref) * 1e-6
        if abs(pred - e.t_video_s) < 0.5 * frame_period_s + 3 * e.sigma_s:
            x = np.append(x, float(t_mcu))
            y = np.append(y, e.t_video_s)
            s = np.append(s, e.sigma_s)
            used.append(e)
    return x, y, s, used


def _robust_line(xr: np.ndarray, y: np.ndarray, s: np.ndarray, gap: np.ndarray,
                 lo: np.ndarray, hi: np.ndarray, a0: float, b0: float
                 ) -> tuple[float, float, np.ndarray]:
    """``y = a + b xr`` by Cauchy-loss least squares from ``(a0, b0)`` over the edges timed
    inside an exposure (all edges when fewer than 4 are), then weighted least squares over
    the edges within :data:`OUTLIER_SIGMA` of that line; refined with the in-gap edges
    (``gap``) as intervals ``[lo, hi]`` when two other edges or more are kept. The loss
    redescends, so edges far off (such as those past a dropped frame) stop pulling; the edges
    in a gap, uncertain by a few ms, would still pull a line across a step of one frame. An
    edge in a gap is an outlier when that line leaves its gap by more than
    :data:`OUTLIER_SIGMA` times the smallest edge sigma. Returns (a, b, kept)."""
    from scipy.optimize import least_squares

    floor = float(np.min(s))

    def fun(p: np.ndarray) -> np.ndarray:
        return (p[0] + p[1] * xr - y) / s

    sel = ~gap if (~gap).sum() >= 4 else np.ones(gap.size, bool)
    robust = least_squares(lambda p: fun(p)[sel], x0=[a0, b0], loss="cauchy", f_scale=2.0,
                           x_scale=[1e-3, 1e-6])
    pred = robust.x[0] + robust.x[1] * xr
    outside = np.maximum(lo - pred, 0.0) + np.maximum(pred - hi, 0.0)
    keep = np.where(gap, outside <= OUTLIER_SIGMA * floor, np.abs(fun(robust.x)) <= OUTLIER_SIGMA)
    if keep.sum() < 2:
        keep[:] = True
    a, b = _weighted_line(xr[keep], y[keep], 1 / s[keep] ** 2)
    if gap.any() and (~gap & keep).sum() >= 2:
        # Refine: an edge in an exposure gap only says "somewhere in this gap": a residual
        # of zero inside it, growing outside it; the other edges as before.
        def fun2(p: np.ndarray) -> np.ndarray:
            pred = p[0] + p[1] * xr
            out = (pred - y) / s
            outside = np.maximum(lo - pred, 0.0) + np.maximum(pred - hi, 0.0)
            return np.where(gap, outside / floor, out)[keep]

        ref = least_squares(fun2, x0=[a, b], loss="soft_l1", f_scale=2.0,
                            x_scale=[1e-3, 1e-6])
        a, b = float(ref.x[0]), float(ref.x[1])
    return a, b, keep
