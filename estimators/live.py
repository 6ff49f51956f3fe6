"""The causal path frame by frame: what ``rig live`` runs on a camera.

:class:`CausalPredictor` takes one frame at a time and gives that frame's estimates at once,
from that frame and the ones before it only. It is ``ForceModel.predict_episode`` over one
range (what ``rig predict`` runs on a whole video) written as a recursion, step for step:

- the per-frame statistics (``FrameFeaturizer.push``, the same object ``extract_frames``
  uses);
- the learned histogram limits (``spatial_features``, ``temporal_features``,
  ``colour_features`` on the one row);
- the causal low-pass per run of good frames (``StreamingLowpass``, equal to
  ``lowpass(mode="causal")``: restarted in steady state at a run's first frame), the
  backward feature changes over ``spatial_delta_frames`` inside the run;
- the stream models (``StreamModel.predict`` on one row), the leaky integrals of the
  temporal prediction restarted at every run of finite values, the colour-model fallback;
- the Kalman filter (``estimators.fusion.kalman_filter`` one step at a time, from the prior
  that ``KalmanFusion.fuse`` uses; the frames before the first force estimate are held until
  it comes, since the prior's level is that estimate).

A frame the source dropped (``push(frame, index)`` with a gap in the indices, or ``skip``)
counts as a frame in which no stream found anything: the Kalman filter predicts across it
and the runs of good frames (the temporal stream's flow pair among them) start again after
it; ``CausalPredictor.skip`` says why.

So on a recorded video, ``fused_N`` here and ``rig predict``'s ``fused_N`` agree frame for
frame (tests/test_live_cli.py), provided the model was trained with the causal filter
(``rig train --filter causal``). A model trained with the offline filter looks ahead (leads,
zero-phase filtering, anti-causal integrals), so it is refused here.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import sklearn

from dataset.errors import UsageError
from estimators.colourmap import colour_features
from estimators.features import REASONS, FrameFeaturizer
from estimators.filtering import StreamingLowpass
from estimators.fusion import F, _initial_state, kalman_filter
from estimators.spatial import spatial_features
from estimators.temporal import temporal_features
from estimators.train import ForceModel


@dataclass(frozen=True)
class FrameEstimate:
    """One frame's estimates (NaN: no estimate) and why a stream has none."""

    frame: int
    spatial_N: float
    stacked_N: float
    temporal_dN: float
    fused_N: float
    fused_dN: float
    ok_spatial: bool
    ok_temporal: bool
    spatial_colour_only: bool
    # "" when the fused force exists, else why not (the preprocessing's failure reason, or
    # "waiting for the first force estimate")
    reason: str
    # frames the source dropped just before this one (see ``CausalPredictor.skip``)
    dropped_before: int = 0


class _RunFilter:
    """Causal low-pass of a feature row, restarted when a run of good rows breaks."""

    def __init__(self, fps: float, cutoff_hz: float, order: int) -> None:
        self.lp = StreamingLowpass(fps, cutoff_hz=cutoff_hz, order=order)
        self.in_run = False

    def reset(self) -> None:
        """End the run (a failed or a dropped frame)."""
        self.lp.reset()
        self.in_run = False

    def step(self, x: np.ndarray, ok: bool) -> np.ndarray:
        if not ok:
            self.reset()
            return np.full(x.shape, np.nan)
        self.in_run = True
        return self.lp.step(x)


class _RunDeltas:
    """``x[k] - x[max(k - n, run start)]`` (the causal ``_deltas`` of estimators.rows)."""

    def __init__(self, n: int) -> None:
        self.hist: deque[np.ndarray] = deque(maxlen=n + 1)

    def step(self, x: np.ndarray, ok: bool) -> np.ndarray:
        if not ok:
            self.hist.clear()
            return np.full(x.shape, np.nan)
        self.hist.append(x)
        return x - self.hist[0]


class _Kalman:
    """``KalmanFusion.fuse`` (causal) one frame at a time."""

    def __init__(self, fusion) -> None:  # noqa: ANN001 - a fitted KalmanFusion
        if not hasattr(fusion, "Q_"):
            raise UsageError("the model's Kalman fusion is not fitted")
        self.Q, self.R, self.diffuse = fusion.Q_, fusion.R_, fusion.diffuse_var
        self.held: list[np.ndarray] = []  # rows before the first force estimate
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        # the state's covariance predicted for the latest frame, before its update (None
        # before the first force estimate)
        self.P_pred: np.ndarray | None = None

    def step(self, z: np.ndarray) -> tuple[float, float]:
        """(force, force difference) of this frame; force NaN before the first estimate.
        A row of NaN (no stream, or a dropped frame) is one step of the process model."""
        if self.x is None:
            self.held.append(z)
            if not np.isfinite(z[0]):
                return float("nan"), float("nan")
            zs = np.array(self.held)
            x0, P0 = _initial_state(zs, self.R, self.diffuse)
            res = kalman_filter(zs, self.Q, self.R, x0, P0)
            self.x, self.P, self.P_pred = res.x_filt[-1], res.P_filt[-1], res.P_pred[-1]
            self.held = []
        else:
            xp = F @ self.x  # x = F x
            Pp = F @ self.P @ F.T + self.Q  # P = F P F' + Q
            res = kalman_filter(z[None, :], self.Q, self.R, xp, Pp)
            self.x, self.P, self.P_pred = res.x_filt[0], res.P_filt[0], Pp
        return float(self.x[0]), float(self.x[1])


class CausalPredictor:
    """Frame in, estimates out: ``push(frame_bgr) -> FrameEstimate`` (see the module doc)."""

    def __init__(self, model: ForceModel, fps: float, *, threads: int | None = None) -> None:
        cfg = model.config
        if cfg.filter_mode != "causal":
            raise UsageError(
                "this model was trained with the offline (zero_phase) filter, which looks ahead "
                "in time; live estimation needs a causal model: train one with "
                "'rig train SPLIT -o MODEL --filter causal'"
            )
        if not fps > 0:
            raise UsageError(f"frame rate must be > 0 fps, got {fps}")
        self.model = model
        self.cfg = cfg
        self.fps = float(fps)
        if threads is None:  # the flow beside the other streams where there is a second core
            from estimators.parts import default_workers

            threads = 2 if default_workers() >= 2 else 1
        self.featurizer = FrameFeaturizer(cfg.features, threads=threads)
        self.n = 0
        self._f_s = _RunFilter(fps, cfg.cutoff_hz, cfg.filter_order)
        self._f_t = _RunFilter(fps, cfg.cutoff_hz, cfg.filter_order)
        cc = cfg.colour_filter(fps)
        self._f_c = _RunFilter(fps, cc.cutoff_hz, cc.filter_order)
        self._d_s = _RunDeltas(cfg.spatial_delta_frames)
        self._d_c = _RunDeltas(cfg.spatial_delta_frames)
        taus = cfg.spatial_integral_tau_s
        self._lam = np.array([np.exp(-1.0 / (t * fps)) for t in taus], float)
        self._li: np.ndarray | None = None  # leaky integrals, None outside a run
        self._kf = _Kalman(model.fusion)
        self._clip0 = model.spatial.y_range_[0] >= 0

    @staticmethod
    def _one(est, x: np.ndarray) -> float:  # noqa: ANN001 - a StreamModel
        # one row: scikit-learn's input checks cost more than the prediction; StreamModel
        # passes only finite rows on, so skipping them changes no number
        with sklearn.config_context(assume_finite=True, skip_parameter_validation=True):
            return float(est.predict(x[None, :])[0])

    def close(self) -> None:
        """Stop the featurizer's second thread (the predictor is not used after)."""
        self.featurizer.close()

    def skip(self, n: int) -> None:
        """``n`` frames the source dropped (the pipeline was behind, or a file's frame came
        too late): each is a frame whose every stream failed, as ``rig predict`` treats a
        frame in which nothing was found.

        - The Kalman filter takes ``n`` steps of its process model with no observation, so
          its state moves on by ``n`` force differences and its variance grows by ``n``
          steps of Q (``P = F P F' + Q`` each), as if those frames had been seen and failed.
        - The temporal stream starts a new flow pair: the frame after the gap has no
          temporal observation, and the one after it the flow of two consecutive frames
          again. The flow from the last frame seen to the next one spans ``n + 1`` frame
          periods; read as one frame's, it would give a force difference ``n + 1`` times too
          large, and it is not simply that difference scaled: the magnitudes leave the
          learned histogram limits (vectors outside them are dropped), large motions are
          where the flow is least accurate, and the motion over the gap need not be uniform.
          A temporal observation is skipped instead (the filter covers it with the spatial
          stream and its prediction), which is what the training rows contain around a
          failed frame.
        - Every run of good frames ends, as at a failed frame: the features' causal low-pass
          filters restart in steady state at the next good frame, the backward feature
          changes and the leaky integrals of the temporal prediction start again. Their time
          constants are in frames at the training rate; carrying their memory over a gap
          would stretch them, and the rows would no longer be of the kind the stream models
          were trained on.

        What needs no change: the preprocessing searches the whole frame when the marker is
        not near its last position, and its skin model adapts per frame seen (an appearance
        model, not a motion one); the colour map aligns every frame to its reference frame
        (not to the previous one), and its mm scale counts frames with a marker.

        So the estimates after a gap are what the batch path (``ForceModel.predict_episode``,
        the one ``rig predict`` runs) gives on the same frames' features with a row for each
        dropped frame in which no stream found anything (tests/test_live_cli.py). ``n <= 0``
        does nothing.
        """
        n = int(n)
        if n <= 0:
            return
        self.featurizer.tex.reset()
        for f in (self._f_s, self._f_t, self._f_c):
            f.reset()
        self._d_s.hist.clear()
        self._d_c.hist.clear()
        self._li = None
        nothing = np.array([np.nan, np.nan])
        for _ in range(n):
            self._kf.step(nothing)
        self.n += n

    @property
    def kalman_covariance(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(predicted, updated) covariance (2, 2) of the latest frame's state (force, force
        difference), or None before the first force estimate."""
        kf = self._kf
        if kf.P is None or kf.P_pred is None:
            return None
        return kf.P_pred.copy(), kf.P.copy()

    def push(self, frame_bgr: np.ndarray, index: int | None = None) -> FrameEstimate:
        """Estimates of the next frame (BGR uint8). ``index``: the frame's index in the
        source; frames between the last one pushed and this one are dropped ones
        (``skip``). Without it, the frame follows the last one."""
        m, cfg, fp = self.model, self.cfg, self.cfg.features
        gap = 0
        if index is not None:
            if int(index) < self.n:
                raise UsageError(f"frame {int(index)} pushed after frame {self.n - 1}: frames "
                                 "must come in the source's order")
            gap = int(index) - self.n
            self.skip(gap)
        sf, tf, ok_s_raw, ok_t_raw, _geom, reason, cm = self.featurizer.push(frame_bgr)
        k = self.n
        self.n += 1
        # -- spatial features: limits, causal low-pass per run, backward deltas
        xs = spatial_features(sf[None, :], m.limits.spatial, fp.spatial)[0]
        ok_s = bool(ok_s_raw) and bool(np.isfinite(xs).all())
        xs = self._f_s.step(xs, ok_s)
        if cfg.spatial_delta_frames > 0:
            xs = np.concatenate([xs, self._d_s.step(xs, ok_s)])
        # -- temporal features and the temporal stream
        xt = temporal_features(tf[None, :], m.limits.temporal, fp.temporal)[0]
        ok_t = bool(ok_t_raw) and bool(np.isfinite(xt).all())
        xt = self._f_t.step(xt, ok_t)
        d = self._one(m.temporal, xt)
        # -- the spatial model's inputs: leaky integrals of d, the colour model's estimate
        x_s = x_alone = xs
        if len(self._lam):
            if np.isfinite(d):
                prev = self._li
                # y[k] = lam y[k-1] + d[k]; y = d at a run's first frame
                self._li = np.full(len(self._lam), d) if prev is None else d + self._lam * prev
                li = self._li
            else:
                self._li = None
                li = np.full(len(self._lam), np.nan)
            x_s = np.concatenate([x_s, li])
        colour = float("nan")
        if m.colour is not None:
            if cm is None:
                raise UsageError("this model uses the fingertip colour map; its features have none")
            xc = colour_features(np.asarray(cm, np.float64)[None, :])[0]
            ok_c = bool(np.isfinite(xc).all())
            xc = self._f_c.step(xc, ok_c)
            if cfg.colour_deltas and cfg.spatial_delta_frames > 0:
                xc = np.concatenate([xc, self._d_c.step(xc, ok_c)])
            colour = self._one(m.colour, xc)
            x_s = np.concatenate([x_s, [colour]])
            x_alone = np.concatenate([x_alone, [colour]])
        stacked = self._one(m.spatial, x_s)
        alone = self._one(m.spatial_alone, x_alone) if m.spatial_alone is not None else stacked
        colour_only = False
        if (m.colour is not None and cfg.spatial_colour_fallback and np.isnan(stacked)
                and np.isfinite(colour) and not np.isfinite(xs).all()):
            stacked = alone = float(np.clip(colour, *m.spatial.y_range_))
            colour_only = True
        f_in = alone if cfg.kalman_input == "spatial" else stacked
        fused, fused_d = self._kf.step(np.array([f_in, d], float))
        if self._clip0 and np.isfinite(fused):
            fused = max(fused, 0.0)
        if not (ok_s_raw or ok_t_raw or colour_only):
            # no stream found the hand: no number, as rig predict writes (the filter has
            # stepped on; its prediction alone is not evidence)
            alone = stacked = d = fused = float("nan")
        why = ""
        if not np.isfinite(fused):
            if reason:
                why = REASONS.get(int(reason), "other")
            elif not ok_s and not colour_only:
                why = "no skin in the fingertip region"
            else:
                why = "waiting for the first force estimate"
        return FrameEstimate(
            frame=k, spatial_N=alone, stacked_N=stacked, temporal_dN=d, fused_N=fused,
            fused_dN=fused_d, ok_spatial=ok_s, ok_temporal=ok_t,
            spatial_colour_only=colour_only, reason=why, dropped_before=gap,
        )
