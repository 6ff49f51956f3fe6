"""Model selection: time-blocked folds with guards, ensemble selection, the stream model."""

from __future__ import annotations

import numpy as np
import pytest

from dataset.errors import UsageError
from estimators.models import StreamModel, ensemble_selection, time_blocked_folds


def test_time_blocked_folds_are_contiguous_and_guarded() -> None:
    blocks = np.repeat([0, 1], [300, 200])
    folds = time_blocked_folds(blocks, 5, guard=10)
    assert len(folds) == 5
    seen = np.concatenate([te for _, te in folds])
    assert np.array_equal(np.sort(seen), np.arange(500))  # every row held out exactly once
    for tr, te in folds:
        assert not np.intersect1d(tr, te).size
        for b in (0, 1):
            t_b = te[blocks[te] == b]
            assert np.all(np.diff(t_b) == 1)  # one contiguous piece per block
            tr_b = tr[blocks[tr] == b]
            d = np.abs(tr_b[:, None] - t_b[None, :]).min()
            assert d > 10  # guard rows removed


def test_folds_reject_bad_input() -> None:
    with pytest.raises(UsageError):
        time_blocked_folds(np.zeros(10, int), 1, 0)
    with pytest.raises(UsageError):
        time_blocked_folds(np.array([0, 1, 0, 1]), 2, 0)


def test_ensemble_selection_prefers_the_better_model() -> None:
    rng = np.random.default_rng(0)
    y = rng.normal(size=500)
    w = ensemble_selection({"good": y + rng.normal(0, 0.1, 500),
                            "bad": y + rng.normal(0, 1.0, 500)}, y)
    assert w["good"] > 0.8 and abs(sum(w.values()) - 1) < 1e-12


def _smooth_series(n: int, rng: np.random.Generator) -> np.ndarray:
    t = np.arange(n)
    return 5 + 3 * np.sin(2 * np.pi * t / 300) + 2 * np.sin(2 * np.pi * t / 77 + 1)


def test_stream_model_fits_and_reports() -> None:
    rng = np.random.default_rng(1)
    n = 1500
    y = _smooth_series(n, rng)
    X = np.column_stack([y + rng.normal(0, 0.3, n), y**2 / 10 + rng.normal(0, 0.3, n),
                         rng.normal(size=(n, 4))])
    m = StreamModel(candidates=("ridge", "knn"), n_folds=4, guard=20).fit(
        X[:1000], y[:1000], np.zeros(1000, int))
    pred = m.predict(X[1000:])
    r2 = 1 - np.mean((pred - y[1000:]) ** 2) / np.var(y[1000:])
    assert r2 > 0.9
    s = m.summary()
    assert set(s["cv_mse"]) == {"ridge", "knn", "ensemble"}
    assert s["cv_mse"]["ensemble"] <= min(s["cv_mse"]["ridge"], s["cv_mse"]["knn"]) + 1e-12
    assert np.isfinite(m.oof_).all()
    Xn = X[1000:1003].copy()
    Xn[1, 2] = np.nan
    assert np.isnan(m.predict(Xn)[1]) and np.isfinite(m.predict(Xn)[[0, 2]]).all()


def test_pls_on_the_saturating_label_fits_a_saturating_cue() -> None:
    from sklearn.base import clone

    from estimators.models import SaturatingTarget, candidate_models

    rng = np.random.default_rng(0)
    f = rng.uniform(0, 15, 2000)
    cue = 1 - np.exp(-f / 8)  # e.g. blanching: saturates with force
    X = np.column_stack([cue, rng.normal(size=(2000, 20))]) + rng.normal(0, 0.01, (2000, 21))
    mse = {}
    for name in ("pls8", "pls8_sat"):
        m = clone(candidate_models()[name]).fit(X[:1500], f[:1500])
        p = m.predict(X[1500:])
        assert p.shape == (500,)
        mse[name] = float(np.mean((p - f[1500:]) ** 2))
    assert mse["pls8_sat"] < 0.2 * mse["pls8"]
    t = SaturatingTarget(8.0)
    y = np.array([[0.0], [1.0], [5.0], [14.0]])
    assert np.allclose(t.inverse_transform(t.transform(y)), y)
    assert np.isfinite(t.inverse_transform(np.array([[1.5]]))).all()  # capped, never inf


def test_last_column_is_the_stacked_input_as_it_is() -> None:
    from estimators.models import LastColumn, StreamModel

    rng = np.random.default_rng(0)
    y = rng.normal(5, 2, 600)
    good = y + rng.normal(0, 0.3, 600)  # a good stacked estimate in the last column
    X = np.column_stack([rng.normal(size=(600, 3)), good])
    np.testing.assert_array_equal(LastColumn().fit(X, y).predict(X), good)
    sm = StreamModel(candidates=("ridge", "colour_estimate"), n_folds=3, guard=5).fit(X, y)
    assert sm.weights_.get("colour_estimate", 0) > 0  # the CV keeps it...
    assert sm.cv_mse_["colour_estimate"] == pytest.approx(np.mean((good - y) ** 2), rel=0.05)
    X[:, -1] = rng.normal(5, 2, 600)  # ...and drops it when it is noise
    sm = StreamModel(candidates=("ridge", "colour_estimate"), n_folds=3, guard=5).fit(X, y)
    assert "colour_estimate" not in sm.weights_


def test_a_force_is_never_predicted_below_zero() -> None:
    # labels >= 0 (a force) with a linear cue that runs below the lowest label on test rows
    rng = np.random.default_rng(3)
    x = rng.uniform(0, 10, 600)
    X = np.column_stack([x, rng.normal(0, 1, 600)])
    model = StreamModel(candidates=("ridge",), n_folds=3, guard=5).fit(X, x)
    assert model.y_range_ == pytest.approx((0.0, x.max() + 0.1 * np.ptp(x)))
    low = model.predict(np.array([[-5.0, 0.0], [-1.0, 0.0], [5.0, 0.0]]))
    assert low[0] == 0.0 and low[1] == 0.0 and low[2] == pytest.approx(5.0, abs=0.05)
    assert np.nanmin(model.oof_) >= 0.0
    # a signed label (the temporal stream's force difference) keeps 10 % below its lowest
    signed = StreamModel(candidates=("ridge",), n_folds=3, guard=5).fit(X, x - 5)
    lo, hi = signed.y_range_
    assert lo == pytest.approx((x - 5).min() - 0.1 * np.ptp(x), rel=1e-9)
    assert signed.predict(np.array([[-50.0, 0.0]]))[0] == pytest.approx(lo)
    # labels far from 0 keep their 10 % margin
    lifted = StreamModel(candidates=("ridge",), n_folds=3, guard=5).fit(X, x + 20)
    assert lifted.y_range_[0] == pytest.approx((x + 20).min() - 0.1 * np.ptp(x))


@pytest.mark.slow
def test_a_forest_gives_the_same_bits_every_training() -> None:
    # a forest predicting in parallel added its trees up in the threads' finishing order, so
    # the out-of-fold estimates (and with them the ensemble's near-ties) moved between runs
    rng = np.random.default_rng(4)
    X = rng.normal(size=(3000, 20))
    y = X[:, 0] + np.sin(X[:, 1]) + rng.normal(0, 0.3, 3000)
    fits = [
        StreamModel(candidates=("extra_trees", "ridge"), n_folds=3, guard=5, n_jobs=2).fit(X, y)
        for _ in range(4)
    ]
    for other in fits[1:]:
        assert np.array_equal(other.oof_, fits[0].oof_)
        assert np.array_equal(other.predict(X[:500]), fits[0].predict(X[:500]))
