"""Stream fusion: the paper's Kalman filter over x = (f, df), with EM for Q and R.

State ``x_k = (f_k, df_k)``: force (label units, newtons) and its discrete difference
(newtons per frame). ``F = [[1, 1], [0, 1]]`` (force integrates its difference) and ``H = I``
(the spatial stream observes ``f``, the temporal stream observes ``df``).

Conventions (the same as pykalman's, so the EM can be checked against it): ``x0, P0`` are the
prior of the *first* state, before its observation; every later step is predict then update.
An observation component that is NaN (a failed stream on that frame) is skipped: the update
uses only the rows of ``H`` and ``R`` of the observed components, and a frame with neither
stream is a pure prediction.

The paper's initial covariances are in raw sensor units (0..1023 counts):
``R = diag(50000, 200)``, ``Q = diag(1, 1000)``. ``paper_initial_covariances(scale)`` scales them
by ``scale = (label range / 1023) ** 2`` into the label units. EM (``em``) then learns Q and R
from out-of-fold training predictions; the maths is written here and checked against
pykalman in tests/test_est_fusion.py. Causal filtering is for online use, the RTS smoother for
offline use.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dataset.errors import UsageError

#: State transition: f_{k+1} = f_k + df_k ; df_{k+1} = df_k.
F = np.array([[1.0, 1.0], [0.0, 1.0]])
#: Both streams observe the state directly.
H = np.eye(2)

PAPER_R_INIT_ADC = np.diag([50000.0, 200.0])
PAPER_Q_INIT_ADC = np.diag([1.0, 1000.0])
PAPER_R_FINAL_ADC = np.array([[2523.1, -15.3], [-15.3, 33.9]])
PAPER_Q_FINAL_ADC = np.array([[1.0, -3.5e-3], [-3.5e-3, 22.3]])
ADC_FULL_SCALE = 1023.0
# how Q and R are fitted: "em" (the paper), "supervised" (against the training labels), "auto"
KALMAN_FITS: tuple[str, ...] = ("auto", "em", "supervised")

_EIG_FLOOR = 1e-12


def paper_initial_covariances(scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The paper's initial ``(Q, R)`` (2, 2) multiplied by ``scale`` (ADC counts^2 -> label^2)."""
    if not scale > 0:
        raise UsageError(f"covariance scale must be > 0, got {scale}")
    return PAPER_Q_INIT_ADC * scale, PAPER_R_INIT_ADC * scale


@dataclass(frozen=True)
class FilterResult:
    """Forward pass output. Shapes: means (T, 2), covariances (T, 2, 2)."""

    x_pred: np.ndarray
    P_pred: np.ndarray
    x_filt: np.ndarray
    P_filt: np.ndarray
    loglik: float


def _sym_psd(M: np.ndarray) -> np.ndarray:
    M = 0.5 * (M + M.T)
    w, V = np.linalg.eigh(M)
    w = np.maximum(w, _EIG_FLOOR * max(1.0, float(np.max(np.abs(w)))))
    return (V * w) @ V.T


def _check_z(z: np.ndarray) -> np.ndarray:
    z = np.asarray(z, dtype=float)
    if z.ndim != 2 or z.shape[1] != 2:
        raise UsageError(f"observations must have shape (T, 2), got {z.shape}")
    return z


def kalman_filter(
    z: np.ndarray, Q: np.ndarray, R: np.ndarray, x0: np.ndarray, P0: np.ndarray
) -> FilterResult:
    """Forward Kalman filter over observations ``z`` (T, 2); NaN components are skipped."""
    z = _check_z(z)
    T = z.shape[0]
    x_pred = np.zeros((T, 2))
    P_pred = np.zeros((T, 2, 2))
    x_filt = np.zeros((T, 2))
    P_filt = np.zeros((T, 2, 2))
    x = np.asarray(x0, float).copy()
    P = np.asarray(P0, float).copy()
    I = np.eye(2)  # noqa: E741 - textbook name
    loglik = 0.0
    for k in range(T):
        if k > 0:
            x = F @ x  # x = F x
            P = F @ P @ F.T + Q  # P = F P F' + Q
        x_pred[k], P_pred[k] = x, P
        obs = np.isfinite(z[k])
        if obs.any():
            Hk = H[obs]
            Rk = R[np.ix_(obs, obs)]
            y = z[k, obs] - Hk @ x  # y = z - H x
            S = Hk @ P @ Hk.T + Rk  # S = H P H' + R
            K = np.linalg.solve(S.T, (P @ Hk.T).T).T  # K = P H' S^-1
            x = x + K @ y  # x = x + K y
            IKH = I - K @ Hk
            P = IKH @ P @ IKH.T + K @ Rk @ K.T  # Joseph form
            _, logdet = np.linalg.slogdet(S)
            loglik += -0.5 * (logdet + y @ np.linalg.solve(S, y) + obs.sum() * np.log(2 * np.pi))
        x_filt[k], P_filt[k] = x, P
    return FilterResult(x_pred, P_pred, x_filt, P_filt, float(loglik))


def rts_smooth(res: FilterResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel smoother. Returns ``(x_s (T,2), P_s (T,2,2), P_pair (T,2,2))``.

    ``P_pair[k] = Cov(x_k, x_{k-1} | all z)`` (``P_pair[0]`` is zero), as EM needs it.
    """
    T = res.x_filt.shape[0]
    x_s = res.x_filt.copy()
    P_s = res.P_filt.copy()
    P_pair = np.zeros((T, 2, 2))
    for k in range(T - 2, -1, -1):
        # J = P_filt F' P_pred[k+1]^-1
        J = np.linalg.solve(res.P_pred[k + 1].T, (res.P_filt[k] @ F.T).T).T
        x_s[k] = res.x_filt[k] + J @ (x_s[k + 1] - res.x_pred[k + 1])
        P_s[k] = res.P_filt[k] + J @ (P_s[k + 1] - res.P_pred[k + 1]) @ J.T
        P_pair[k + 1] = P_s[k + 1] @ J.T
    return x_s, P_s, P_pair


@dataclass(frozen=True)
class EMResult:
    """Learned covariances (2, 2) and the log-likelihood before each iteration."""

    Q: np.ndarray
    R: np.ndarray
    loglik: list[float] = field(default_factory=list)


def em(
    z: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    x0: np.ndarray,
    P0: np.ndarray,
    *,
    n_iter: int = 10,
) -> EMResult:
    """Expectation-maximisation of ``Q`` and ``R`` (F, H, x0, P0 fixed), ``n_iter`` iterations.

    M-step (Shumway and Stoffer; the same formulas as pykalman's ``em`` with
    ``em_vars=["transition_covariance", "observation_covariance"]``):
    ``R = mean_k [(z_k - H x_k)(.)' + H P_k H']`` over frames where both streams are observed,
    ``Q = mean_{k>=1} [e e' + P_k - P_{k,k-1} F' - F P_{k,k-1}' + F P_{k-1} F']`` with
    ``e = x_k - F x_{k-1}`` (smoothed moments).
    """
    z = _check_z(z)
    if z.shape[0] < 3:
        raise UsageError(f"EM needs at least 3 frames, got {z.shape[0]}")
    Q = np.asarray(Q, float).copy()
    R = np.asarray(R, float).copy()
    full = np.isfinite(z).all(axis=1)
    if full.sum() < 2:
        raise UsageError("EM needs frames where both streams are observed; none were")
    history: list[float] = []
    for _ in range(n_iter):
        res = kalman_filter(z, Q, R, x0, P0)
        history.append(res.loglik)
        x_s, P_s, P_pair = rts_smooth(res)
        # R: observation residuals on fully observed frames
        e_obs = z[full] - x_s[full] @ H.T
        R = (e_obs.T @ e_obs + np.einsum("ij,tjk,lk->il", H, P_s[full], H)) / full.sum()
        # Q: transition residuals
        e = x_s[1:] - x_s[:-1] @ F.T
        FPp = np.einsum("ij,tkj->tik", F, P_pair[1:])  # F P_{k,k-1}'
        Qsum = (
            e.T @ e
            + P_s[1:].sum(axis=0)
            - FPp.sum(axis=0).T
            - FPp.sum(axis=0)
            + np.einsum("ij,tjk,lk->il", F, P_s[:-1], F)
        )
        Q = Qsum / (z.shape[0] - 1)
        R, Q = _sym_psd(R), _sym_psd(Q)
    return EMResult(Q=Q, R=R, loglik=history)


def _initial_state(
    z: np.ndarray, R: np.ndarray, diffuse_var: float
) -> tuple[np.ndarray, np.ndarray]:
    """Prior of frame 0: the first force observation, with R's variance when frame 0 has it.
    When the first frames have no force estimate (a failed spatial stream, the colour map
    before its reference frame) the force's prior variance is ``diffuse_var``, so that frame
    0 is not pinned to a later frame's value."""
    has_f = np.isfinite(z[:, 0])
    f0 = z[has_f, 0]
    x0 = np.array([f0[0] if f0.size else 0.0, 0.0])
    P0 = np.diag(np.diag(R)).astype(float)
    if not has_f[0]:
        P0[0, 0] = max(float(diffuse_var), P0[0, 0])
    return x0, P0


def _first_force(z: np.ndarray) -> int:
    """Index of the first row of ``z`` with a force observation (len(z) if none)."""
    seen = np.flatnonzero(np.isfinite(z[:, 0]))
    return int(seen[0]) if seen.size else len(z)


def selection_note(k: dict, units: str = "N") -> str:
    """"chosen by the RTS smoother's training-block MSE (N^2): em <mse>, supervised <mse>"
    when the fit compared EM with the supervised covariances, "" otherwise; ``k`` is
    ``KalmanFusion.to_dict()`` (a model manifest keeps it)."""
    smooth = bool(k.get("select_smooth"))
    score = k.get("train_mse_smooth" if smooth else "train_mse") or {}
    if len(score) < 2:
        return ""
    which = "RTS smoother" if smooth else "causal filter"
    return f"chosen by the {which}'s training-block MSE ({units}^2): " + ", ".join(
        f"{name} {v:.4g}" for name, v in score.items()
    )


def supervised_covariances(
    f_pred: np.ndarray, df_pred: np.ndarray, f_true: np.ndarray, df_true: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(Q, R)`` estimated directly from labelled training frames (fully observed state).

    ``R`` = covariance of the prediction errors (f, df); ``Q`` = covariance of the state
    transition residuals ``x_{k+1} - F x_k`` of the true (f, df) sequence.
    """
    zp = np.column_stack([f_pred, df_pred]).astype(float)
    x = np.column_stack([f_true, df_true]).astype(float)
    e = zp - x
    e = e[np.isfinite(e).all(axis=1)]
    w = x[1:] - x[:-1] @ F.T
    w = w[np.isfinite(w).all(axis=1)]
    if e.shape[0] < 3 or w.shape[0] < 3:
        raise UsageError("too few labelled frames to estimate the Kalman covariances")
    return _sym_psd(w.T @ w / w.shape[0]), _sym_psd(e.T @ e / e.shape[0])


class KalmanFusion:
    """The paper's fusion filter with Q and R learned on training predictions.

    ``fit(f_pred, df_pred, f_true, df_true)`` with the (out-of-fold) stream predictions and
    the labels of one training block (T,) each. ``method``:

    - ``"em"``: the paper's way: EM from the paper's initial Q, R (scaled by ``scale``);
      unsupervised, it only sees the predictions;
    - ``"supervised"``: Q and R measured against the labels (``supervised_covariances``);
    - ``"auto"`` (default): both, then the one with the lower MSE against the training
      labels on that block (model selection inside the training data): the MSE of the causal
      filter, or of the RTS smoother with ``select_smooth`` (an offline model, whose fused
      estimate for a recorded video is the smoothed one).

    ``fuse(f_pred, df_pred, smooth=...)`` returns the fused state (T, 2).
    Attributes after fit: ``Q_``, ``R_`` (2, 2), ``Q_init_``, ``R_init_``, ``loglik_``,
    ``method_`` (what was used), ``train_mse_`` and ``train_mse_smooth_`` (method -> MSE of
    the causal filter / the RTS smoother on the training block).
    """

    def __init__(
        self,
        *,
        scale: float = 1.0,
        n_iter: int = 20,
        use_em: bool = True,
        method: str = "auto",
        select_smooth: bool = False,
    ) -> None:
        self.scale = scale
        self.n_iter = n_iter
        self.use_em = use_em
        self.method = method
        self.select_smooth = select_smooth

    def fit(
        self,
        f_pred: np.ndarray,
        df_pred: np.ndarray,
        f_true: np.ndarray | None = None,
        df_true: np.ndarray | None = None,
    ) -> KalmanFusion:
        """Learn Q, R from one training block's predictions (T,), (T,) and labels."""
        if self.method not in KALMAN_FITS:
            raise UsageError(
                f"Kalman fit method must be one of {', '.join(KALMAN_FITS)}, got {self.method!r}"
            )
        Q0, R0 = paper_initial_covariances(self.scale)
        self.Q_init_, self.R_init_ = Q0, R0
        z = np.column_stack([f_pred, df_pred]).astype(float)
        cands: dict[str, tuple[np.ndarray, np.ndarray, list[float]]] = {}
        if self.method in ("auto", "em"):
            if self.use_em and self.n_iter > 0:
                x0, P0 = _initial_state(z, R0, self.diffuse_var)
                out = em(z, Q0, R0, x0, P0, n_iter=self.n_iter)
                cands["em"] = (out.Q, out.R, out.loglik)
            else:
                cands["em"] = (Q0, R0, [])
        has_labels = f_true is not None and df_true is not None
        if self.method in ("auto", "supervised"):
            if not has_labels:
                raise UsageError("supervised Kalman covariances need the training labels")
            Qs, Rs = supervised_covariances(f_pred, df_pred, f_true, df_true)
            cands["supervised"] = (Qs, Rs, [])
        self.train_mse_: dict[str, float] = {}
        self.train_mse_smooth_: dict[str, float] = {}
        if has_labels:
            m = np.isfinite(f_true)
            ft = np.asarray(f_true, float)
            # scored as fuse() gives them: the causal force only from the first force estimate
            mc = m & (np.arange(len(z)) >= _first_force(z))
            for name, (Q, R, _) in cands.items():
                x0, P0 = _initial_state(z, R, self.diffuse_var)
                res = kalman_filter(z, Q, R, x0, P0)
                xs = rts_smooth(res)[0][:, 0]
                self.train_mse_[name] = float(np.mean((res.x_filt[mc, 0] - ft[mc]) ** 2))
                self.train_mse_smooth_[name] = float(np.mean((xs[m] - ft[m]) ** 2))
        if len(cands) == 1:
            self.method_ = next(iter(cands))
        else:
            score = self.train_mse_smooth_ if self.select_smooth else self.train_mse_
            self.method_ = min(score, key=score.get)
        self.Q_, self.R_, self.loglik_ = cands[self.method_]
        return self

    def fuse(self, f_pred: np.ndarray, df_pred: np.ndarray, *, smooth: bool = False) -> np.ndarray:
        """Fused state (T, 2) = (force, force difference); causal unless ``smooth``. The causal
        force is NaN before the first force estimate (it has no level to give there)."""
        if not hasattr(self, "Q_"):
            raise UsageError("KalmanFusion is not fitted; call fit() first")
        z = np.column_stack([f_pred, df_pred]).astype(float)
        if z.shape[0] == 0:
            return np.zeros((0, 2))
        x0, P0 = _initial_state(z, self.R_, self.diffuse_var)
        res = kalman_filter(z, self.Q_, self.R_, x0, P0)
        if smooth:
            # frames before the first force estimate get it back through the force differences
            return rts_smooth(res)[0]
        # the causal filter knows no force level before its first force estimate
        x = res.x_filt.copy()
        x[: _first_force(z), 0] = np.nan
        return x

    @property
    def diffuse_var(self) -> float:
        """Prior variance of a force not yet observed: the square of the label range."""
        return self.scale * ADC_FULL_SCALE**2

    def to_dict(self) -> dict:
        """JSON-able parameters for the model manifest."""
        return {
            "scale": self.scale,
            "n_iter": self.n_iter,
            "use_em": self.use_em,
            "method": self.method,
            "method_used": self.method_,
            "select_smooth": self.select_smooth,
            "train_mse": self.train_mse_,
            "train_mse_smooth": self.train_mse_smooth_,
            "Q_init": self.Q_init_.tolist(),
            "R_init": self.R_init_.tolist(),
            "Q": self.Q_.tolist(),
            "R": self.R_.tolist(),
            "loglik": [float(v) for v in self.loglik_],
        }
