"""The model: ``ForceModel`` (fit, prediction, summaries, manifest, save and load).

``ForceModel.save(dir)`` writes ``manifest.json`` (schema "gripforce.model" v2: feature
parameters, filter, limits, the chosen models and CV scores, Kalman Q/R, versions, training
data hash) and ``estimators.joblib`` (the fitted scikit-learn estimators); ``load`` refuses
any other schema version and checks the files against the manifest's checksums.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from collections.abc import Callable
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from dataset.errors import FormatError, UsageError
from dataset.jsonutil import json_default, read_json_file
from dataset.schema import check_schema
from estimators.config import TrainConfig
from estimators.fit import (
    fit_colour_map,
    fit_fusion,
    fit_spatial_streams,
    fit_temporal_stream,
    sustained_grips,
    temporal_integrals,
    training_info,
    warn_about_training_rows,
)
from estimators.fusion import KalmanFusion
from estimators.models import StreamModel
from estimators.rows import EpisodeData, Limits, leaky_integrals, learn_limits, stream_rows

MODEL_SCHEMA = "gripforce.model"
MODEL_SCHEMA_VERSION = 2


class ForceModel:
    """A trained two-stream estimator: limits, two StreamModels, the Kalman fusion."""

    def __init__(
        self,
        config: TrainConfig,
        limits: Limits | None = None,
        spatial: StreamModel | None = None,
        temporal: StreamModel | None = None,
        fusion: KalmanFusion | None = None,
        info: dict[str, Any] | None = None,
        colour: StreamModel | None = None,
        spatial_alone: StreamModel | None = None,
    ) -> None:
        """A fitted model from its parts, or ``ForceModel(config)`` to ``fit``."""
        self.config = config
        self.limits = limits
        # the spatial model with the temporal integrals stacked in (when spatial_integral_tau_s
        # is set), so it already combines the two streams
        self.spatial = spatial
        self.temporal = temporal
        self.fusion = fusion
        self.info = info if info is not None else {}
        self.colour = colour
        # the paper's spatial stream: the same inputs without the temporal integrals (None
        # when there are none to leave out)
        self.spatial_alone = spatial_alone

    # -- fitting ---------------------------------------------------------------------------
    def fit(
        self, episodes: list[EpisodeData], *, on_message: Callable[[str], None] | None = None
    ) -> ForceModel:
        """Fit every part on the training ranges of ``episodes`` (never their tests), stage by
        stage (estimators.fit); the colour and temporal leads are chosen among their
        candidates and set in ``config``. ``on_message`` gets the progress and the warnings
        about the training rows. Returns self."""
        say = on_message or (lambda _m: None)
        # rows are built without the leads (a config passed back in from a fitted model must
        # not add a lead twice)
        cfg = replace(self.config, colour_lead_frames=0, temporal_lead_frames=0)
        limits = learn_limits(episodes, cfg)
        rows = [stream_rows(ep, ep.train, limits, cfg) for ep in episodes]
        temporal = fit_temporal_stream(episodes, rows, cfg, say)
        cfg = replace(cfg, temporal_lead_frames=temporal.lead)
        X_s = [r.X_s for r in rows]
        n_base = X_s[0].shape[1]  # the spatial inputs before the temporal integrals
        integrals = temporal_integrals(episodes, temporal.oof, cfg)
        if integrals is not None:
            X_s = [np.concatenate([x, li], axis=1) for x, li in zip(X_s, integrals, strict=True)]
        columns = slice(n_base, X_s[0].shape[1])
        colour = fit_colour_map(episodes, rows, cfg, say)
        if colour is not None:
            cfg = replace(cfg, colour_lead_frames=colour.lead)
            # stacking on the colour model's out-of-fold predictions (honest noise level)
            X_s = [np.concatenate([x, c[:, None]], axis=1)
                   for x, c in zip(X_s, colour.oof, strict=True)]
        warn_about_training_rows(episodes, say)
        grips = sustained_grips(episodes, say)
        spatial = fit_spatial_streams(
            episodes, X_s, [r.y_s for r in rows], columns, colour is not None, cfg, say
        )
        label_range = cfg.label_range_N
        if label_range is None:
            label_range = spatial.label_ptp or 1.0
        fusion, em_range = fit_fusion(
            episodes, spatial.oof, temporal.oof, rows, label_range, cfg, say
        )
        self.info = training_info(
            episodes, spatial=spatial, temporal=temporal, colour=colour,
            label_range=label_range, em_range=em_range, grips=grips,
        )
        self.config, self.limits, self.fusion = cfg, limits, fusion
        self.spatial, self.spatial_alone = spatial.stacked, spatial.alone
        self.temporal = temporal.model
        self.colour = colour.model if colour is not None else None
        return self

    # -- prediction ------------------------------------------------------------------------
    def predict_episode(
        self, ep: EpisodeData, ranges: list[tuple[int, int]]
    ) -> dict[str, np.ndarray]:
        """Per-frame predictions (F,) over ``ranges`` (NaN elsewhere).

        Keys: ``spatial_N`` (the spatial stream alone, from the picture only),
        ``stacked_N`` (the spatial model with the temporal stream's integrals stacked in; equal
        to ``spatial_N`` without integrals; the Kalman filter observes the one
        ``config.kalman_input`` names),
        ``temporal_dN`` (N/frame), ``fused_N`` (causal Kalman
        filter), ``fused_smooth_N`` (RTS), ``fused_dN``, ``colour_N`` (the colour-map model
        alone, NaN without one), ``spatial_colour_only`` (bool: the frame's spatial estimates
        are the colour model's, because the fingertip ROI had no skin); each range is
        filtered independently. No force is below 0 N when no training label was; the causal
        ``fused_N`` is NaN before a range's first force estimate.
        """
        if self.spatial is None or self.temporal is None or self.fusion is None:
            raise UsageError("this ForceModel is not fitted; call fit() or ForceModel.load()")
        if self.colour is not None and ep.raw.colour_map is None:
            raise UsageError(
                f"{ep.name}: this model uses the fingertip colour map but the features have "
                "none; extract them with the model's feature parameters"
            )
        rows = stream_rows(ep, ranges, self.limits, self.config, labels=False)
        n = len(ep.raw)
        out = {
            k: np.full(n, np.nan)
            for k in (
                "spatial_N", "stacked_N", "temporal_dN", "fused_N", "fused_smooth_N", "fused_dN",
                "colour_N",
            )
        }
        out["temporal_dN"] = self.temporal.predict(rows.X_t)
        X_s = X_alone = rows.X_s
        taus = self.config.spatial_integral_tau_s
        if taus:
            li = leaky_integrals(
                out["temporal_dN"], ranges, ep.fps, taus, backward=self.config.integral_backward
            )
            X_s = np.concatenate([X_s, li], axis=1)
        if self.colour is not None:
            out["colour_N"] = self.colour.predict(rows.X_c)
            X_s = np.concatenate([X_s, out["colour_N"][:, None]], axis=1)
            X_alone = np.concatenate([X_alone, out["colour_N"][:, None]], axis=1)
        out["stacked_N"] = self.spatial.predict(X_s)
        alone = self.spatial_alone
        out["spatial_N"] = alone.predict(X_alone) if alone is not None else out["stacked_N"].copy()
        out["spatial_colour_only"] = np.zeros(n, bool)
        if self.colour is not None and self.config.spatial_colour_fallback:
            # no skin in the fingertip ROI, but a colour-map row: the colour model's estimate
            fb = np.isnan(out["stacked_N"]) & np.isfinite(out["colour_N"]) & ~np.isfinite(
                rows.X_s
            ).all(axis=1)
            for key in ("stacked_N", "spatial_N"):
                out[key][fb] = np.clip(out["colour_N"][fb], *self.spatial.y_range_)
            out["spatial_colour_only"] = fb
        f_in = out["spatial_N"] if self.config.kalman_input == "spatial" else out["stacked_N"]
        for a, b in ranges:
            x = self.fusion.fuse(f_in[a:b], out["temporal_dN"][a:b])
            xs = self.fusion.fuse(f_in[a:b], out["temporal_dN"][a:b], smooth=True)
            out["fused_N"][a:b] = x[:, 0]
            out["fused_dN"][a:b] = x[:, 1]
            out["fused_smooth_N"][a:b] = xs[:, 0]
        if self.spatial.y_range_[0] >= 0:  # no training force was negative (models.py)
            for key in ("fused_N", "fused_smooth_N"):
                np.maximum(out[key], 0.0, out=out[key])
        return out

    def summaries(self) -> dict[str, dict[str, Any]]:
        """The fitted models' summaries by role: ``spatial`` (what the Kalman filter
        observes), ``spatial_alone``, ``temporal`` and ``colour`` (the last two only when
        present)."""
        models = {"spatial": self.spatial, "spatial_alone": self.spatial_alone,
                  "temporal": self.temporal, "colour": self.colour}
        return {k: m.summary() for k, m in models.items() if m is not None}

    # -- persistence -----------------------------------------------------------------------
    def manifest(self) -> dict[str, Any]:
        import cv2
        import scipy
        import sklearn

        return {
            "schema": MODEL_SCHEMA,
            "schema_version": MODEL_SCHEMA_VERSION,
            "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
            "feature_params": self.config.features.to_dict(),
            "feature_key": self.config.features.key(),
            "filter": {
                "mode": self.config.filter_mode,
                "cutoff_hz": self.config.cutoff_hz,
                "order": self.config.filter_order,
                "per_run": True,
            },
            "train_config": {
                "candidates": list(self.config.candidates),
                "n_folds": self.config.n_folds,
                "cv_guard_frames": self.config.cv_guard_frames,
                "kalman_em_iter": self.config.kalman_em_iter,
                "spatial_delta_frames": self.config.spatial_delta_frames,
                "kalman_fit": self.config.kalman_fit,
                "kalman_input": self.config.kalman_input,
                "spatial_lead_frames": self.config.spatial_lead_frames,
                "spatial_integral_tau_s": list(self.config.spatial_integral_tau_s),
                "spatial_integral_backward": self.config.spatial_integral_backward,
                "colour_map": self.colour is not None,
                "colour_candidates": list(self.config.colour_candidates),
                "colour_cutoff_hz": self.config.colour_cutoff_hz,
                "colour_deltas": self.config.colour_deltas,
                "colour_lead_candidates": list(self.config.colour_lead_candidates),
                "colour_lead_frames": self.config.colour_lead_frames,
                "temporal_lead_candidates": list(self.config.temporal_lead_candidates),
                "temporal_lead_frames": self.config.temporal_lead_frames,
                "spatial_colour_estimate": self.config.spatial_colour_estimate,
                "spatial_colour_fallback": self.config.spatial_colour_fallback,
                "label_range_N": self.config.label_range_N,
                "seed": self.config.seed,
            },
            "limits": self.limits.to_dict(),
            "models": self.summaries(),
            "kalman": self.fusion.to_dict(),
            "versions": {
                "python": platform.python_version(),
                "numpy": np.__version__,
                "scipy": scipy.__version__,
                "scikit-learn": sklearn.__version__,
                "opencv": cv2.__version__,
            },
            **self.info,
        }

    def save(self, directory: str | os.PathLike[str]) -> Path:
        """Write the model directory (refuses a non-empty existing one)."""
        import joblib

        d = Path(directory)
        check_model_output(d)
        d.mkdir(parents=True, exist_ok=True)
        joblib.dump(
            {
                "spatial": self.spatial,
                "temporal": self.temporal,
                "colour": self.colour,
                "spatial_alone": self.spatial_alone,
            },
            d / "estimators.joblib",
        )
        man = self.manifest()
        # every other file of the directory, so that load can tell a damaged copy
        man["files"] = {
            f.name: {"sha256": _file_sha256(f), "bytes": f.stat().st_size}
            for f in sorted(d.iterdir())
            if f.is_file() and f.name != "manifest.json"
        }
        (d / "manifest.json").write_text(
            json.dumps(man, indent=2, sort_keys=True, default=json_default) + "\n"
        )
        return d

    @classmethod
    def load(cls, directory: str | os.PathLike[str]) -> ForceModel:
        """Read a model directory; FormatError (exit 2) for a manifest of another schema or
        version, and naming the damaged file when a file is missing, truncated or changed
        since ``save`` (the manifest's ``files`` checksums)."""
        import joblib

        d = Path(directory)
        mpath = d / "manifest.json"
        if not d.is_dir():
            raise UsageError(
                f"{str(d)!r} is not a model directory"
                + (" (a file)" if d.exists() else " (it does not exist)")
                + "; give the folder rig train wrote"
            )
        if not mpath.is_file():
            raise UsageError(
                f"{str(d)!r} is not a model directory (no manifest.json); train one with rig train"
            )
        man = read_json_file(mpath, "model manifest", DAMAGED_MODEL_HINT)
        if not isinstance(man, dict):
            man = {}
        # a model saved by an earlier gripforce is refused: nothing converts it
        check_schema(mpath, man.get("schema"), man.get("schema_version"),
                     expected_name=MODEL_SCHEMA, supported_versions=(MODEL_SCHEMA_VERSION,),
                     what="model manifest", key="key",
                     hint="retrain the model with rig train")
        _check_model_files(d, man)
        try:
            est = joblib.load(d / "estimators.joblib")
            return cls._from_manifest(man, est)
        except FormatError:
            raise
        except Exception as exc:  # a pickle or manifest damaged in ways no checksum covers
            raise FormatError(
                f"{d}: damaged model ({type(exc).__name__}: {exc}); {DAMAGED_MODEL_HINT}"
            ) from exc

    @classmethod
    def _from_manifest(cls, man: dict[str, Any], est: dict[str, Any]) -> ForceModel:
        """The model from its parsed manifest and unpickled estimators (KeyError, TypeError
        or ValueError when the manifest lacks a field)."""
        from estimators.features import FeatureParams

        tc = man["train_config"]
        cfg = TrainConfig(
            features=FeatureParams.from_dict(man["feature_params"]),
            filter_mode=man["filter"]["mode"],
            cutoff_hz=man["filter"]["cutoff_hz"],
            filter_order=man["filter"]["order"],
            candidates=tuple(tc["candidates"]),
            n_folds=tc["n_folds"],
            cv_guard_frames=tc["cv_guard_frames"],
            kalman_em_iter=tc["kalman_em_iter"],
            spatial_delta_frames=tc["spatial_delta_frames"],
            kalman_fit=tc["kalman_fit"],
            kalman_input=tc["kalman_input"],
            spatial_lead_frames=tc["spatial_lead_frames"],
            spatial_integral_tau_s=tuple(tc["spatial_integral_tau_s"]),
            spatial_integral_backward=tc["spatial_integral_backward"],
            colour_map=bool(tc["colour_map"]),
            colour_candidates=tuple(tc["colour_candidates"]),
            colour_cutoff_hz=tc["colour_cutoff_hz"],
            colour_deltas=bool(tc["colour_deltas"]),
            colour_lead_candidates=tuple(tc["colour_lead_candidates"]),
            colour_lead_frames=int(tc["colour_lead_frames"]),
            temporal_lead_candidates=tuple(tc["temporal_lead_candidates"]),
            temporal_lead_frames=int(tc["temporal_lead_frames"]),
            spatial_colour_estimate=bool(tc["spatial_colour_estimate"]),
            spatial_colour_fallback=bool(tc["spatial_colour_fallback"]),
            label_range_N=tc["label_range_N"],
            seed=tc["seed"],
        )
        k = man["kalman"]
        fusion = KalmanFusion(
            scale=k["scale"],
            n_iter=k["n_iter"],
            use_em=k["use_em"],
            method=k["method"],
            select_smooth=bool(k["select_smooth"]),
        )
        fusion.Q_, fusion.R_ = np.array(k["Q"]), np.array(k["R"])
        fusion.method_, fusion.train_mse_ = k["method_used"], k["train_mse"]
        fusion.train_mse_smooth_ = k["train_mse_smooth"]
        fusion.Q_init_, fusion.R_init_ = np.array(k["Q_init"]), np.array(k["R_init"])
        fusion.loglik_ = k["loglik"]
        lim = Limits(
            np.array(man["limits"]["spatial"], np.int64), np.array(man["limits"]["temporal"], float)
        )
        info = {
            key: man[key]
            for key in ("training_data_sha256", "training", "label_units", "split")
            if key in man
        }
        return cls(
            cfg, lim, est["spatial"], est["temporal"], fusion, info, est["colour"],
            est["spatial_alone"],
        )


def fit_force_model(
    episodes: list[EpisodeData],
    cfg: TrainConfig,
    *,
    on_progress: Callable[[str], None] | None = None,
) -> ForceModel:
    """Fit the whole estimator on the training ranges of ``episodes`` (never their tests):
    ``ForceModel(cfg).fit(episodes, on_message=on_progress)``."""
    return ForceModel(cfg).fit(episodes, on_message=on_progress)


def check_model_output(out: Path) -> None:
    """UsageError unless ``out`` can become a new model directory: it must not exist, or be
    an empty folder (checked before any work)."""
    if out.exists() and not out.is_dir():
        raise UsageError(
            f"{str(out)!r} exists and is a file, not a model directory; choose another -o"
        )
    if out.is_dir() and any(out.iterdir()):
        raise UsageError(
            f"model directory {str(out)!r} exists and is not empty; choose another -o or remove it"
        )


#: What to do about a model directory that fails its checks.
DAMAGED_MODEL_HINT = "copy the model directory again or retrain it with rig train"


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _check_model_files(d: Path, man: dict[str, Any]) -> None:
    """FormatError naming the first file of ``man["files"]`` that is missing or whose size or
    sha256 differs."""
    files = man.get("files")
    if not isinstance(files, dict):
        raise FormatError(f"{d / 'manifest.json'}: 'files' is not an object; {DAMAGED_MODEL_HINT}")
    for name, want in sorted(files.items()):
        f = d / name
        if not f.is_file():
            raise FormatError(f"{f}: model file missing; {DAMAGED_MODEL_HINT}")
        if not isinstance(want, dict) or not want:
            continue
        size = f.stat().st_size
        if "bytes" in want and size != want["bytes"]:
            raise FormatError(
                f"{f}: damaged model file ({size} bytes, the manifest says {want['bytes']}); "
                f"{DAMAGED_MODEL_HINT}"
            )
        if "sha256" in want and _file_sha256(f) != want["sha256"]:
            raise FormatError(
                f"{f}: damaged model file (sha256 differs from the manifest's); "
                f"{DAMAGED_MODEL_HINT}"
            )

