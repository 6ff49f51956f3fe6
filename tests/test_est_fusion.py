"""Kalman fusion: step by step against filterpy, EM against pykalman, skipped streams."""

from __future__ import annotations

import warnings

import numpy as np
import pykalman
import pytest
from filterpy.kalman import KalmanFilter

from estimators import fusion


def _simulate(T: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(T)
    f = 5 + 4 * np.sin(2 * np.pi * t / 90.0) + 2 * np.sin(2 * np.pi * t / 37.0)
    df = np.diff(f, prepend=f[0])
    z = np.column_stack([f + rng.normal(0, 1.0, T), df + rng.normal(0, 0.05, T)])
    return f, z


def test_filter_matches_filterpy_step_by_step() -> None:
    _, z = _simulate(200, 1)
    Q = np.array([[1e-3, 1e-5], [1e-5, 1e-3]])
    R = np.array([[1.0, 0.01], [0.01, 0.0025]])
    x0 = np.array([z[0, 0], 0.0])
    P0 = np.diag([1.0, 0.01])
    ours = fusion.kalman_filter(z, Q, R, x0, P0)
    kf = KalmanFilter(dim_x=2, dim_z=2)
    kf.F, kf.H, kf.Q, kf.R = fusion.F.copy(), np.eye(2), Q.copy(), R.copy()
    kf.x, kf.P = x0.copy(), P0.copy()
    for k in range(z.shape[0]):
        if k > 0:
            kf.predict()
            assert np.linalg.norm(np.ravel(kf.x) - ours.x_pred[k]) < 1e-10
            assert np.linalg.norm(kf.P - ours.P_pred[k]) < 1e-10
        kf.update(z[k])
        assert np.linalg.norm(np.ravel(kf.x) - ours.x_filt[k]) < 1e-10
        assert np.linalg.norm(kf.P - ours.P_filt[k]) < 1e-10


def test_rts_matches_filterpy() -> None:
    _, z = _simulate(150, 2)
    Q = np.diag([1e-3, 1e-3])
    R = np.diag([1.0, 0.0025])
    x0 = np.array([z[0, 0], 0.0])
    P0 = np.diag([1.0, 0.01])
    res = fusion.kalman_filter(z, Q, R, x0, P0)
    x_s, P_s, _ = fusion.rts_smooth(res)
    kf = KalmanFilter(dim_x=2, dim_z=2)
    kf.F, kf.Q = fusion.F.copy(), Q
    xs_fp, Ps_fp, _, _ = kf.rts_smoother(res.x_filt[:, :, None], res.P_filt)
    assert np.allclose(x_s, xs_fp[:, :, 0], atol=1e-10)
    assert np.allclose(P_s, Ps_fp, atol=1e-10)


def test_skipped_stream_matches_one_row_update() -> None:
    _, z = _simulate(50, 3)
    z[10:20, 0] = np.nan  # spatial stream failed
    z[30:33, :] = np.nan  # both failed: pure prediction
    Q = np.diag([1e-3, 1e-3])
    R = np.array([[1.0, 0.01], [0.01, 0.0025]])
    x0, P0 = np.array([z[0, 0], 0.0]), np.diag([1.0, 0.01])
    ours = fusion.kalman_filter(z, Q, R, x0, P0)
    kf2 = KalmanFilter(dim_x=2, dim_z=2)
    kf2.F, kf2.Q, kf2.R, kf2.x, kf2.P = fusion.F.copy(), Q, R.copy(), x0.copy(), P0.copy()
    kf2.H = np.eye(2)
    kf1 = KalmanFilter(dim_x=2, dim_z=1)
    kf1.F, kf1.Q, kf1.R = fusion.F.copy(), Q, R[1:, 1:].copy()
    kf1.H = np.array([[0.0, 1.0]])
    for k in range(z.shape[0]):
        if k > 0:
            kf2.predict()
        if np.isfinite(z[k]).all():
            kf2.update(z[k])
        elif np.isfinite(z[k, 1]):
            kf1.x, kf1.P = kf2.x.copy(), kf2.P.copy()
            kf1.update(z[k, 1:])
            kf2.x, kf2.P = kf1.x.copy(), kf1.P.copy()
        assert np.linalg.norm(np.ravel(kf2.x) - ours.x_filt[k]) < 1e-9
    assert np.allclose(ours.x_filt[31], fusion.F @ ours.x_filt[30])


def test_em_matches_pykalman() -> None:
    _, z = _simulate(300, 4)
    Q0, R0 = fusion.paper_initial_covariances((15.0 / 1023) ** 2)
    x0, P0 = np.array([z[0, 0], 0.0]), np.diag(np.diag(R0))
    ours = fusion.em(z, Q0, R0, x0, P0, n_iter=5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pk = pykalman.KalmanFilter(
            transition_matrices=fusion.F,
            observation_matrices=np.eye(2),
            transition_covariance=Q0,
            observation_covariance=R0,
            initial_state_mean=x0,
            initial_state_covariance=P0,
            em_vars=["transition_covariance", "observation_covariance"],
        ).em(z, n_iter=5)
    assert np.allclose(ours.Q, pk.transition_covariance, rtol=1e-6, atol=1e-12)
    assert np.allclose(ours.R, pk.observation_covariance, rtol=1e-6, atol=1e-12)
    # EM never decreases the likelihood
    assert np.all(np.diff(ours.loglik) > -1e-6)


@pytest.mark.parametrize("method", ["em", "supervised", "auto"])
@pytest.mark.slow
def test_fusion_beats_spatial_alone(method: str) -> None:
    f, z = _simulate(2000, 5)
    df = np.diff(f, prepend=f[0])
    kf = fusion.KalmanFusion(scale=(15.0 / 1023) ** 2, method=method).fit(
        z[:1000, 0], z[:1000, 1], f[:1000], df[:1000]
    )
    assert kf.method_ in ("em", "supervised")
    if method != "auto":
        assert kf.method_ == method
    else:
        assert kf.train_mse_[kf.method_] == min(kf.train_mse_.values())
    fused = kf.fuse(z[1000:, 0], z[1000:, 1])
    smooth = kf.fuse(z[1000:, 0], z[1000:, 1], smooth=True)
    truth = f[1000:]
    mse_sp = np.mean((z[1000:, 0] - truth) ** 2)
    mse_f = np.mean((fused[:, 0] - truth) ** 2)
    mse_s = np.mean((smooth[:, 0] - truth) ** 2)
    assert mse_f < 0.5 * mse_sp
    assert mse_s < mse_f
    assert kf.R_[0, 0] == pytest.approx(1.0, rel=0.3)


def test_no_force_level_before_the_first_force_estimate() -> None:
    # the spatial stream starts 40 frames late (the colour map's reference frame), while the
    # force rises: the causal filter has no level to give there, the smoother carries the
    # first estimate back through the force differences instead of pinning frame 0 to it
    f, z = _simulate(2000, 7)
    df = np.diff(f, prepend=f[0])
    kf = fusion.KalmanFusion(scale=(15.0 / 1023) ** 2, method="supervised").fit(
        z[:1000, 0], z[:1000, 1], f[:1000], df[:1000]
    )
    zf = z[1000:1300, 0].copy()
    zf[:40] = np.nan
    truth = f[1000:1300]
    assert abs(truth[0] - truth[40]) > 3  # the force moves before the first estimate
    fused = kf.fuse(zf, z[1000:1300, 1])
    assert np.isnan(fused[:40, 0]).all() and np.isfinite(fused[40:, 0]).all()
    assert np.isfinite(fused[:, 1]).all()
    smooth = kf.fuse(zf, z[1000:1300, 1], smooth=True)[:, 0]
    assert np.isfinite(smooth).all()
    # (0.15 N RMSE; 0.36 N with frame 0 pinned to frame 40 at its own variance)
    assert np.sqrt(np.mean((smooth[:40] - truth[:40]) ** 2)) < 0.25
    # with the frame-0 prior of a frame that has its own estimate it would stick to frame 40
    x0, P0 = fusion._initial_state(np.column_stack([zf, z[1000:1300, 1]]), kf.R_, 1.0)
    assert P0[0, 0] == 1.0 and x0[0] == zf[40]
    # the training-block MSE that picks the fit scores the causal force as fuse() gives it
    args = (zf, z[1000:1300, 1], truth, df[1000:1300])
    for name in ("em", "supervised"):
        fit = fusion.KalmanFusion(scale=(15.0 / 1023) ** 2, method=name).fit(*args)
        got = fit.fuse(zf, z[1000:1300, 1])[:, 0]
        ok = np.isfinite(got)
        assert fit.train_mse_[name] == pytest.approx(np.mean((got[ok] - truth[ok]) ** 2))


def test_supervised_covariances_recover_the_noise() -> None:
    f, z = _simulate(5000, 6)
    df = np.diff(f, prepend=f[0])
    Q, R = fusion.supervised_covariances(z[:, 0], z[:, 1], f, df)
    assert R[0, 0] == pytest.approx(1.0, rel=0.1)
    assert R[1, 1] == pytest.approx(0.05**2, rel=0.1)
    assert Q[0, 0] < 5e-3  # second difference of a smooth force


@pytest.mark.slow
def test_auto_selects_by_the_smoother_for_offline_models() -> None:
    # a spatial estimate that lags the force by 15 frames (as blanching does) and a good force
    # difference: the causal filter does better with EM, the smoother with the supervised
    # covariances, so the two criteria pick differently
    f, _ = _simulate(1500, 0)
    rng = np.random.default_rng(0)
    df = np.diff(f, prepend=f[0])
    f_pred = np.r_[np.full(15, f[0]), f[:-15]] + rng.normal(0, 0.3, f.size)
    df_pred = df + rng.normal(0, 0.05, f.size)
    args = (f_pred[:1000], df_pred[:1000], f[:1000], df[:1000])
    scale = (15.0 / 1023) ** 2
    causal = fusion.KalmanFusion(scale=scale).fit(*args)
    smooth = fusion.KalmanFusion(scale=scale, select_smooth=True).fit(*args)
    assert causal.method_ == "em" and smooth.method_ == "supervised"
    assert causal.train_mse_ == pytest.approx(smooth.train_mse_)
    assert smooth.train_mse_smooth_["supervised"] < 0.5 * smooth.train_mse_smooth_["em"]
    d = smooth.to_dict()
    assert d["select_smooth"] is True and d["train_mse_smooth"] == smooth.train_mse_smooth_
    # what rig train says about it: the method used and the figures that chose it
    from estimators.train import kalman_choice

    line = kalman_choice(smooth)
    mse = smooth.train_mse_smooth_
    assert line == (
        "Kalman fusion: Q and R by supervised (chosen by the RTS smoother's training-block "
        f"MSE (N^2): em {mse['em']:.4g}, supervised {mse['supervised']:.4g})"
    )
    assert "the causal filter's" in kalman_choice(causal) and "by em" in kalman_choice(causal)
    em_only = fusion.KalmanFusion(scale=scale, method="em").fit(*args)
    assert kalman_choice(em_only, "counts") == "Kalman fusion: Q and R by em"
