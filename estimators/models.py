"""Per-stream regressors with honest model selection (the auto-sklearn replacement).

``StreamModel(...).fit(X, y, blocks)``:

1. Time-blocked cross-validation *inside the training rows only*: the rows of every training
   run (``blocks``: a block id per row, e.g. "episode 0, training range 1") are cut into
   ``n_folds`` contiguous folds by time; each fold is predicted by models fitted on the other
   folds with ``guard`` rows on both sides of the held-out fold removed from their training
   set (neighbouring frames are near-duplicates, so random K-fold would be a leak).
2. Several model families are scored by their out-of-fold (OOF) MSE: ridge regression on
   standardised features, k-nearest neighbours, extra trees, histogram gradient boosting.
3. Ensemble selection (Caruana et al. 2004, what auto-sklearn builds its ensembles with):
   greedy forward selection with replacement over the candidates' OOF predictions, minimising
   the OOF MSE; the weights are how often each candidate was picked. This contains "the best
   single model" as a special case.
4. The selected candidates are refitted on all training rows; ``predict`` is the weighted
   average, clipped to the training labels' range +- 10 %, never below 0 when no label is
   negative (also inside CV). ``oof_`` keeps
   the ensemble's OOF predictions (used to fit the Kalman filter's covariances without
   training-set optimism). ``summary()`` goes into the model manifest.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin, TransformerMixin, clone
from sklearn.compose import TransformedTargetRegressor
from sklearn.ensemble import ExtraTreesRegressor, HistGradientBoostingRegressor
from sklearn.linear_model import RidgeCV
from sklearn.neighbors import KNeighborsRegressor
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.utils.validation import check_is_fitted

from dataset.errors import UsageError


class PLS1(RegressorMixin, BaseEstimator):
    """Partial least squares with one target, predicting (n,) (for thousands of correlated
    features, e.g. the colour map's cells: a few latent directions, fitted in one pass)."""

    def __init__(self, n_components: int = 8) -> None:
        self.n_components = n_components

    def fit(self, X: np.ndarray, y: np.ndarray) -> PLS1:
        from sklearn.cross_decomposition import PLSRegression

        k = int(min(self.n_components, X.shape[1], max(1, X.shape[0] - 1)))
        self.pls_ = PLSRegression(n_components=k, scale=False).fit(X, y)
        self.n_features_in_ = X.shape[1]
        return self

    def predict(self, X: np.ndarray) -> np.ndarray:
        check_is_fitted(self, "pls_")
        return np.asarray(self.pls_.predict(X), float).reshape(-1)


class SaturatingTarget(TransformerMixin, BaseEstimator):
    """Label transform ``g = 1 - exp(-f / f0)`` and its inverse (for a linear model of a cue
    that saturates with force, like blanching: linear in ``g``, not in ``f``). Labels below 0
    are treated as 0; the inverse is capped at ``10 * f0``."""

    def __init__(self, f0: float = 8.0) -> None:
        self.f0 = f0

    def fit(self, y: np.ndarray, _y: Any = None) -> SaturatingTarget:
        return self

    def transform(self, y: np.ndarray) -> np.ndarray:
        return 1.0 - np.exp(-np.maximum(np.asarray(y, float), 0.0) / self.f0)

    def inverse_transform(self, g: np.ndarray) -> np.ndarray:
        g = np.minimum(np.asarray(g, float), 1.0 - np.exp(-10.0))
        return -self.f0 * np.log1p(-g)


class LastColumn(RegressorMixin, BaseEstimator):
    """The last input column as the prediction, nothing fitted: a stacked model's own input
    offered to the ensemble selection (the colour model's out-of-fold estimate, so the
    ensemble can keep some of the linear colour model where trees saturate)."""

    def fit(self, X: np.ndarray, y: np.ndarray) -> LastColumn:
        self.n_features_in_ = np.asarray(X).shape[1]
        return self

    def predict(self, X: np.ndarray) -> np.ndarray:
        check_is_fitted(self, "n_features_in_")
        return np.asarray(X, float)[:, -1].copy()


def _pls_saturating(n_components: int, f0: float) -> BaseEstimator:
    return TransformedTargetRegressor(
        regressor=make_pipeline(StandardScaler(), PLS1(n_components)),
        transformer=SaturatingTarget(f0),
        check_inverse=False,
    )


def candidate_models(random_state: int = 0, n_jobs: int = 2) -> dict[str, BaseEstimator]:
    """The model families searched (name -> unfitted estimator); ``pls8`` / ``pls16`` are
    meant for very wide inputs (the colour map)."""
    return {
        "pls8": make_pipeline(StandardScaler(), PLS1(8)),
        "pls16": make_pipeline(StandardScaler(), PLS1(16)),
        # the same on the saturating label 1 - exp(-f / 8 N) (blanching-like cues)
        "pls8_sat": _pls_saturating(8, 8.0),
        "pls16_sat": _pls_saturating(16, 8.0),
        # the spatial stream's last input, the colour model's estimate, as it is
        "colour_estimate": LastColumn(),
        "ridge": make_pipeline(StandardScaler(), RidgeCV(alphas=np.logspace(-3, 4, 15))),
        "knn": make_pipeline(
            StandardScaler(), KNeighborsRegressor(n_neighbors=15, weights="distance")
        ),
        "extra_trees": ExtraTreesRegressor(
            n_estimators=100,
            min_samples_leaf=3,
            max_features=0.33,
            n_jobs=n_jobs,
            random_state=random_state,
        ),
        "hist_gb": HistGradientBoostingRegressor(
            max_iter=150,
            learning_rate=0.1,
            max_leaf_nodes=15,
            l2_regularization=1.0,
            random_state=random_state,
        ),
    }


def time_blocked_folds(
    blocks: np.ndarray, n_folds: int, guard: int
) -> list[tuple[np.ndarray, np.ndarray]]:
    """(train_idx, test_idx) pairs: each block is cut in ``n_folds`` contiguous pieces.

    Fold ``k`` holds out piece ``k`` of every block; its training rows exclude the held-out
    rows and ``guard`` rows either side of each held-out piece within the same block.
    Rows of one block must be contiguous and in time order.
    """
    blocks = np.asarray(blocks)
    n = blocks.shape[0]
    if n_folds < 2:
        raise UsageError(f"need at least 2 CV folds, got {n_folds}")
    fold = np.full(n, -1)
    excl = [np.zeros(n, bool) for _ in range(n_folds)]
    for b in np.unique(blocks):
        idx = np.flatnonzero(blocks == b)
        if np.any(np.diff(idx) != 1):
            raise UsageError("rows of a CV block must be contiguous")
        cuts = np.linspace(0, idx.size, n_folds + 1).round().astype(int)
        for k in range(n_folds):
            a, e = idx[0] + cuts[k], idx[0] + cuts[k + 1]
            fold[a:e] = k
            lo, hi = max(idx[0], a - guard), min(idx[-1] + 1, e + guard)
            excl[k][lo:hi] = True
    out = []
    for k in range(n_folds):
        test = np.flatnonzero(fold == k)
        train = np.flatnonzero(~excl[k])
        if test.size and train.size:
            out.append((train, test))
    if len(out) < 2:
        raise UsageError("too few training rows for time-blocked cross-validation")
    return out


def ensemble_selection(
    oof: dict[str, np.ndarray], y: np.ndarray, n_rounds: int = 25
) -> dict[str, float]:
    """Greedy ensemble selection with replacement; returns name -> weight (sums to 1)."""
    names = list(oof)
    P = np.column_stack([oof[n] for n in names])
    counts = np.zeros(len(names))
    current = np.zeros_like(y, dtype=float)
    for r in range(n_rounds):
        trial = (current[:, None] * r + P) / (r + 1)
        mse = np.mean((trial - y[:, None]) ** 2, axis=0)
        j = int(np.argmin(mse))
        counts[j] += 1
        current = trial[:, j]
    w = counts / counts.sum()
    return {n: float(v) for n, v in zip(names, w, strict=True) if v > 0}


def _predict(est: BaseEstimator, X: np.ndarray) -> np.ndarray:
    """``est.predict(X)`` in one thread: a forest predicting in parallel adds its trees up in
    whichever order the threads finish, so the last bits of its estimates, and with them the
    ensemble selection's near-ties, changed from one training to the next (fitting in
    parallel is reproducible: every tree has its own seed)."""
    if "n_jobs" in est.get_params(deep=False):
        est.set_params(n_jobs=1)
    return est.predict(X)


def _label_range(y: np.ndarray) -> tuple[float, float]:
    """The range a prediction is clipped to: the labels' range +- 10 %, but never below 0
    when no label is negative (a force is not)."""
    lo, hi = float(y.min()), float(y.max())
    span = hi - lo
    return (lo - 0.1 * span if lo < 0 else max(lo - 0.1 * span, 0.0), hi + 0.1 * span)


class StreamModel(RegressorMixin, BaseEstimator):
    """Model selection + ensemble for one stream (see the module docstring)."""

    def __init__(
        self,
        *,
        candidates: tuple[str, ...] = ("ridge", "knn", "extra_trees", "hist_gb"),
        n_folds: int = 5,
        guard: int = 60,
        n_rounds: int = 25,
        random_state: int = 0,
        n_jobs: int = 2,
    ) -> None:
        self.candidates = candidates
        self.n_folds = n_folds
        self.guard = guard
        self.n_rounds = n_rounds
        self.random_state = random_state
        self.n_jobs = n_jobs

    def fit(
        self,
        X: np.ndarray,
        y: np.ndarray,
        blocks: np.ndarray | None = None,
        *,
        on_progress: Callable[[str], None] | None = None,
    ) -> StreamModel:
        X = np.asarray(X, float)
        y = np.asarray(y, float)
        if X.ndim != 2 or y.shape != (X.shape[0],):
            raise UsageError(f"X must be (n, d) and y (n,), got {X.shape} and {y.shape}")
        if not (np.isfinite(X).all() and np.isfinite(y).all()):
            raise UsageError("training rows must be finite (drop failed frames first)")
        if blocks is None:
            blocks = np.zeros(X.shape[0], int)
        self.n_features_in_ = X.shape[1]
        pool = candidate_models(self.random_state, self.n_jobs)
        unknown = [c for c in self.candidates if c not in pool]
        if unknown:
            raise UsageError(f"unknown model families {unknown}; choose from {sorted(pool)}")
        folds = time_blocked_folds(np.asarray(blocks), self.n_folds, self.guard)
        covered = np.zeros(X.shape[0], bool)
        for _, te in folds:
            covered[te] = True
        oof: dict[str, np.ndarray] = {}
        cv_mse: dict[str, float] = {}
        for name in self.candidates:
            if on_progress:
                on_progress(f"cv {name}")
            pred = np.full(X.shape[0], np.nan)
            for tr, te in folds:
                m = clone(pool[name]).fit(X[tr], y[tr])
                pred[te] = np.clip(_predict(m, X[te]), *_label_range(y[tr]))
            oof[name] = pred[covered]
            cv_mse[name] = float(np.mean((pred[covered] - y[covered]) ** 2))
        self.weights_ = ensemble_selection(oof, y[covered], self.n_rounds)
        self.cv_mse_ = cv_mse
        ens = sum(w * oof[n] for n, w in self.weights_.items())
        self.cv_mse_["ensemble"] = float(np.mean((ens - y[covered]) ** 2))
        self.oof_ = np.full(X.shape[0], np.nan)
        self.oof_[covered] = ens
        self.estimators_ = {}
        for name in self.weights_:
            if on_progress:
                on_progress(f"fit {name}")
            self.estimators_[name] = clone(pool[name]).fit(X, y)
        self.n_features_in_ = X.shape[1]
        self.y_range_ = _label_range(y)
        return self

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Predict (n,) from (n, d); rows with a non-finite feature give NaN (failed)."""
        check_is_fitted(self, "estimators_")
        X = np.asarray(X, float)
        out = np.full(X.shape[0], np.nan)
        ok = np.isfinite(X).all(axis=1)
        if ok.any():
            out[ok] = sum(
                w * _predict(self.estimators_[n], X[ok]) for n, w in self.weights_.items()
            )
        # never extrapolate beyond the training labels' range (+-10 %): a linear model on
        # histogram bins that were almost always empty in training can explode on a test frame
        return np.clip(out, *self.y_range_)

    def summary(self) -> dict[str, Any]:
        """What was chosen and why (for the manifest)."""
        check_is_fitted(self, "estimators_")
        return {
            "candidates": list(self.candidates),
            "n_folds": self.n_folds,
            "guard_rows": self.guard,
            "cv_mse": self.cv_mse_,
            "ensemble_weights": self.weights_,
            "chosen": max(self.weights_, key=self.weights_.get),
        }
