"""The unscented Kalman filter of the paper's Table 1 on the linear longitudinal model (eq. 8-9).

State x = [u_fps, w_fps, q_rad_s, theta_rad, h_ft] (n = 5: eq. 7's four states plus the
altitude), input u = [elevator, throttle] as absolute JSBSim normalised commands. The process
model is the caller's continuous linear model about a trim, F = M^-1 A (5, 5) and
G = M^-1 B (5, 2), discretised once by a zero-order hold at the frame period (eq. 8)::

    x_k = x_trim + Ad (x_{k-1} - x_trim) + Bd (u - u_trim)

and the measurement model is the sensors' h (eq. 9, nonlinear for the pitot airspeed
vt = sqrt(u^2 + w^2); see ``autopilot.estimation.sensors``).

Table 1 is the scaled unscented transform with kappa = 0, beta = 2, 1e-4 <= alpha <= 1,
lambda = alpha^2 (n + kappa) - n, weights Wm0 = lambda / (n + lambda),
Wc0 = Wm0 + 1 - alpha^2 + beta, Wi = 1 / (2 (n + lambda)), and sigma points
x +- the columns of sqrt((n + lambda) P), the lower Cholesky factor (filterpy's choice, so the
points match it). Table 1 also divides the columns by 2 (n + lambda): that is a typo (it
would put the points at the wrong spread and break the weights' moment matching), so it is
not done. The measurement sigma points are redrawn from the predicted (x, P) after the
prediction, as filterpy 2.0 does, so that Q enters the innovation and cross covariances.

Two choices make the filter numerically sound at any alpha in Table 1's range:

- The transform works on sigma-point *deviations* d_i from the centre point, not on absolute
  points. With alpha = 1e-4 the weights are about 1e7 while h is about 5000 ft: the
  textbook form (filterpy's) puts about 2e-5 ft of rounding into the mean at every
  transform, 3e-3 ft after 600 frames; the deviation form stays below 1e-12 (eq. 8 is
  linear, so f(x + d) - f(x) = Ad d exactly; h's deviation is computed without
  cancellation by ``measurement_deviation``).
- P is re-symmetrised after every step, every covariance is checked by its Cholesky factor,
  and a failed factorisation raises ``EstimatorError`` instead of producing NaN.

The filter has the textbook attributes (x, P, Q, R, K, S), ``step(z, u)`` for the closed
loop, and the verbs ``predict(u)`` and ``update(z)``. ``step`` is the one implementation of
the filter: `autopilot.estimation.kernels.ukf_frame` (numba), whose plain-Python version is
the same source (``compiled=False``; tested bit for bit). ``predict`` and ``update`` are a
second formulation in numpy array algebra (a Cholesky by LAPACK, the transform as matrix
products), kept as an oracle: the tests check ``step`` against them to 1e-12 and them against
filterpy. Kernel status codes are `kernels.Status`, with their messages in
`kernels.STATUS_MESSAGES`.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import numpy as np
import scipy.linalg

from autopilot.errors import EstimatorError
from autopilot.estimation import kernels
from autopilot.estimation.kernels import Status
from autopilot.estimation.sensors import (
    DEFAULT_CHANNELS,
    channel_codes,
    ideal_measurement,
    measurement_deviation,
)

__all__ = [
    "ALPHA_RANGE",
    "sigma_lambda",
    "sigma_weights",
    "sigma_points",
    "sigma_deviations",
    "unscented_transform",
    "cross_covariance",
    "discretise_zoh",
    "UnscentedKalmanFilter",
    "Status",
    
]

ALPHA_RANGE: tuple[float, float] = (1e-4, 1.0)
"""Table 1's range of the sigma-point spread alpha."""

N_STATES = 5
N_INPUTS = 2



# --------------------------------------------------------------------------------------
# Table 1 as pure functions
# --------------------------------------------------------------------------------------

def _check_alpha(alpha: float) -> float:
    lo, hi = ALPHA_RANGE
    if not (isinstance(alpha, (int, float)) and lo <= alpha <= hi):
        raise EstimatorError(f"alpha must be within [{lo:g}, {hi:g}] (Table 1); got {alpha!r}")
    return float(alpha)


def sigma_lambda(n: int, *, alpha: float, kappa: float = 0.0) -> float:
    """Table 1's scaling lambda = alpha^2 (n + kappa) - n."""
    return alpha * alpha * (n + kappa) - n


def sigma_weights(n: int, *, alpha: float, beta: float = 2.0, kappa: float = 0.0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance weights of the 2n + 1 scaled sigma points (Table 1).

    Parameters
    ----------
    n : int
        State dimension.
    alpha : float
        Spread, 1e-4 <= alpha <= 1.
    beta : float
        Prior-knowledge parameter; 2 is optimal for a Gaussian.
    kappa : float
        Secondary scaling; Table 1 takes 0.

    Returns
    -------
    Wm, Wc : (2n + 1,) ndarray
        Wm0 = lambda / (n + lambda), Wc0 = Wm0 + 1 - alpha^2 + beta, and
        Wm_i = Wc_i = 1 / (2 (n + lambda)) for i = 1 .. 2n.
    """
    alpha = _check_alpha(alpha)
    lam = sigma_lambda(n, alpha=alpha, kappa=kappa)
    Wm = np.full(2 * n + 1, 1.0 / (2.0 * (n + lam)))
    Wc = Wm.copy()
    Wm[0] = lam / (n + lam)
    Wc[0] = Wm[0] + 1.0 - alpha * alpha + beta
    return Wm, Wc


def sigma_deviations(P: np.ndarray, *, alpha: float, kappa: float = 0.0) -> np.ndarray:
    """Sigma points minus their centre: 0, then +- the columns of sqrt((n + lambda) P).

    Parameters
    ----------
    P : (n, n) array_like
        Symmetric positive definite covariance.
    alpha, kappa : float
        Table 1's scaling parameters.

    Returns
    -------
    D : (2n + 1, n) ndarray
        Row 0 is zero, rows 1 .. n are +L[:, j] and rows n + 1 .. 2n are -L[:, j], with L the
        lower Cholesky factor of (n + lambda) P (filterpy's order and square root).

    Raises
    ------
    EstimatorError
        If P is not positive definite.
    """
    P = np.asarray(P, dtype=np.float64)
    n = P.shape[0]
    lam = sigma_lambda(n, alpha=_check_alpha(alpha), kappa=kappa)
    try:
        L = np.linalg.cholesky((n + lam) * P)
    except np.linalg.LinAlgError:
        raise EstimatorError("P is not positive definite (Cholesky of (n + lambda) P failed)"
                             ) from None
    return np.vstack([np.zeros(n), L.T, -L.T])


def sigma_points(x: np.ndarray, P: np.ndarray, *, alpha: float, kappa: float = 0.0
                 ) -> np.ndarray:
    """Table 1's 2n + 1 sigma points x, x + sqrt((n+lambda)P)_i, x - sqrt((n+lambda)P)_i.

    Parameters
    ----------
    x : (n,) array_like
        Mean.
    P : (n, n) array_like
        Symmetric positive definite covariance.
    alpha, kappa : float
        Table 1's scaling parameters.

    Returns
    -------
    X : (2n + 1, n) ndarray
        Rows in filterpy's order (centre, the n plus points, the n minus points).
    """
    x = np.asarray(x, dtype=np.float64)
    return x[None, :] + sigma_deviations(P, alpha=alpha, kappa=kappa)


def unscented_transform(sigmas: np.ndarray, Wm: np.ndarray, Wc: np.ndarray,
                        noise_cov: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean and covariance of transformed sigma points (Table 1, "Mean", "Covariance").

    ``sigmas`` may be absolute points or deviations from any fixed point: the covariance is
    the same and the mean shifts by that point. The filter passes deviations.

    Parameters
    ----------
    sigmas : (2n + 1, k) array_like
        Transformed sigma points.
    Wm, Wc : (2n + 1,) array_like
        Mean and covariance weights.
    noise_cov : (k, k) array_like, optional
        Additive noise covariance (Q or R).

    Returns
    -------
    mean : (k,) ndarray
    cov : (k, k) ndarray
        sum_i Wc_i (X_i - mean)(X_i - mean)^T + noise_cov.
    """
    sigmas = np.asarray(sigmas, dtype=np.float64)
    mean = Wm @ sigmas
    dev = sigmas - mean
    cov = dev.T @ (Wc[:, None] * dev)
    if noise_cov is not None:
        cov = cov + noise_cov
    return mean, cov


def cross_covariance(sigmas_x: np.ndarray, mean_x: np.ndarray, sigmas_z: np.ndarray,
                     mean_z: np.ndarray, Wc: np.ndarray) -> np.ndarray:
    """Table 1's cross covariance P_xz = sum_i Wc_i (X_i - x)(Z_i - z)^T.

    Parameters
    ----------
    sigmas_x : (2n + 1, n) array_like
    mean_x : (n,) array_like
    sigmas_z : (2n + 1, m) array_like
    mean_z : (m,) array_like
    Wc : (2n + 1,) array_like

    Returns
    -------
    Pxz : (n, m) ndarray
    """
    dx = np.asarray(sigmas_x, dtype=np.float64) - mean_x
    dz = np.asarray(sigmas_z, dtype=np.float64) - mean_z
    return dx.T @ (Wc[:, None] * dz)


def discretise_zoh(F: np.ndarray, G: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation of x' = F x + G u over one frame (for eq. 8).

    Parameters
    ----------
    F : (n, n) array_like
        Continuous state matrix M^-1 A.
    G : (n, p) array_like
        Continuous input matrix M^-1 B.
    dt_s : float
        Frame period.

    Returns
    -------
    Ad : (n, n) ndarray
        exp(F dt).
    Bd : (n, p) ndarray
        integral_0^dt exp(F s) ds G, from the exponential of the block matrix [[F, G], [0, 0]].
    """
    F = np.asarray(F, dtype=np.float64)
    G = np.asarray(G, dtype=np.float64)
    n, p = G.shape
    block = np.zeros((n + p, n + p))
    block[:n, :n] = F
    block[:n, n:] = G
    E = scipy.linalg.expm(block * dt_s)
    return E[:n, :n].copy(), E[:n, n:].copy()


# --------------------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------------------

def _as_array(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    """Return value as a float64 array of the given shape, or raise naming the mismatch."""
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise EstimatorError(f"{name} must be a numeric array of shape {shape}; got "
                             f"{type(value).__name__}") from None
    if a.shape != shape:
        raise EstimatorError(f"Incompatible dimensions of {name}; expected {shape} but found "
                             f"{a.shape}")
    if not np.all(np.isfinite(a)):
        raise EstimatorError(f"{name} must be finite; got {a.tolist()}")
    return a


def _as_spd(name: str, value, n: int) -> np.ndarray:
    """Return value as an (n, n) symmetric positive definite matrix, or raise."""
    a = _as_array(name, value, (n, n))
    # np.allclose(a, a.T, rtol=1e-10, atol=...) for a finite a, at a tenth of its cost.
    if not np.all(np.abs(a - a.T) <= 1e-14 * max(1.0, np.abs(a).max()) + 1e-10 * np.abs(a.T)):
        raise EstimatorError(f"{name} must be symmetric; got max |{name} - {name}^T| = "
                             f"{np.abs(a - a.T).max():.3g}")
    try:
        np.linalg.cholesky(a)
    except np.linalg.LinAlgError:
        raise EstimatorError(f"{name} must be positive definite; its smallest eigenvalue is "
                             f"{np.linalg.eigvalsh(a).min():.3g}") from None
    return 0.5 * (a + a.T)


# --------------------------------------------------------------------------------------
# The filter
# --------------------------------------------------------------------------------------

class UnscentedKalmanFilter:
    """Table 1's UKF on the linear longitudinal model, with a compiled per-frame step.

    Parameters
    ----------
    F : (5, 5) array_like
        Continuous state matrix M^-1 A about the trim (per second).
    G : (5, 2) array_like
        Continuous input matrix M^-1 B (state units per second per normalised command).
    dt_s : float
        Frame period; F and G are discretised once by a zero-order hold.
    x_trim : (5,) array_like
        Trim state [u_fps, w_fps, q_rad_s, theta_rad, h_ft].
    u_trim : (2,) array_like
        Trim input [elevator, throttle] (normalised commands).
    P0 : (5, 5) array_like
        Initial state covariance, symmetric positive definite.
    Q : (5, 5) array_like
        Process noise covariance per frame (state units squared), SPD.
    R : (m, m) array_like
        Measurement noise covariance (sensor units squared), SPD.
    x0 : (5,) array_like, optional
        Initial estimate; default x_trim.
    alpha : float
        Sigma-point spread, 1e-4 <= alpha <= 1 (Table 1). The default 1 makes every
        covariance weight positive.
    beta, kappa : float
        Table 1's 2 and 0.
    channels : sequence of str
        Measured channels, from ``sensors.SENSOR_CHANNELS``; default q, theta, vt, h.
    compiled : bool
        ``step`` runs the numba kernel (True) or the same kernel as plain Python (False).

    Attributes
    ----------
    x : (5,) ndarray
        Current estimate; a fresh array each frame (the old one is never written again).
    P : (5, 5) ndarray
        Current covariance, updated in place each frame (copy it to keep it).
    Q, R : ndarray
        Noise covariances; assign new SPD matrices of the same shape to retune.
    K : (5, m) ndarray
        Last Kalman gain (updated in place).
    S : (m, m) ndarray
        Last innovation covariance P_vv of Table 1 (updated in place).
    innovation : (m,) ndarray
        Last innovation v = z - z_pred (updated in place).
    z_pred : (m,) ndarray
        Last predicted measurement (updated in place).
    Ad, Bd : ndarray
        The discretised model of eq. 8.
    Wm, Wc : (11,) ndarray
        Table 1's weights.
    frame : int
        Updates done so far.
    """

    def __init__(self, F, G, *, dt_s: float, x_trim, u_trim, P0, Q, R, x0=None,
                 alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0,
                 channels: Sequence[str] = DEFAULT_CHANNELS, compiled: bool = True) -> None:
        n, p = N_STATES, N_INPUTS
        self.channels = tuple(channels)
        codes = channel_codes(self.channels)
        m = len(self.channels)
        if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0):
            raise EstimatorError(f"dt_s must be a finite number > 0; got {dt_s!r}")
        F = _as_array("F", F, (n, n))
        G = _as_array("G", G, (n, p))
        x_trim = _as_array("x_trim", x_trim, (n,))
        u_trim = _as_array("u_trim", u_trim, (p,))
        x = x_trim.copy() if x0 is None else _as_array("x0", x0, (n,))
        P0 = _as_spd("P0", P0, n)
        Q = _as_spd("Q", Q, n)
        R = _as_spd("R", R, m)
        self.alpha = _check_alpha(alpha)
        self.beta = float(beta)
        self.kappa = float(kappa)
        self.lambda_ = sigma_lambda(n, alpha=self.alpha, kappa=self.kappa)
        if not n + self.lambda_ > 0:
            raise EstimatorError(f"n + lambda must be > 0; got {n + self.lambda_!r} "
                                 f"(alpha={alpha!r}, kappa={kappa!r})")
        Wm, Wc = sigma_weights(n, alpha=self.alpha, beta=self.beta, kappa=self.kappa)
        Ad, Bd = discretise_zoh(F, G, dt_s)
        self.dt_s = float(dt_s)
        self.F, self.G = F, G
        self.compiled = bool(compiled)
        self.frame = 0
        self._n, self._m, self._p = n, m, p
        # Everything the kernel reads lives in three buffers (their layout:
        # autopilot.estimation.kernels), each with a subclass's part after the UKF's (and the
        # state with a frame's scratch last); the attributes are views.
        ints_tail, model_tail, state_tail = self._buffer_tails()
        self._ints = np.concatenate([[n, p, m], codes, ints_tail]).astype(np.int64)
        self._model = np.concatenate([np.zeros(kernels.model_size(n, p, m)), model_tail])
        self._state = np.concatenate([np.zeros(kernels.state_size(n, m)), state_tail,
                                      np.zeros(kernels.work_size(n, p, m))])
        self._bind_views()
        self.Ad[:], self.Bd[:], self.x_trim[:], self.u_trim[:] = Ad, Bd, x_trim, u_trim
        self._Q[:], self._R[:], self.Wm[:], self.Wc[:] = Q, R, Wm, Wc
        self._c2[0] = n + self.lambda_
        self._P[:] = P0
        self._x = x

    def _buffer_tails(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A subclass's parts of the ints, model and state buffers (the UKF has none)."""
        return np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0)

    def _bind_views(self) -> None:
        (self.Ad, self.Bd, self.x_trim, self.u_trim, self._Q, self._R, self.Wm, self.Wc,
         self._c2) = kernels.model_views(self._model, self._ints)
        self._P, self._K, self._S, self._v, self._z_pred = kernels.state_views(
            self._state, self._ints)

    # Pickling and deepcopy copy the buffers and rebuild the views onto the copies.
    _VIEWS = ("Ad", "Bd", "x_trim", "u_trim", "_Q", "_R", "Wm", "Wc", "_c2",
              "_P", "_K", "_S", "_v", "_z_pred")

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in self._VIEWS}

    def __setstate__(self, d: dict) -> None:
        self.__dict__.update(d)
        self._bind_views()

    @property
    def codes(self) -> np.ndarray:
        return self._ints[3:3 + self._m]

    @property
    def x(self) -> np.ndarray:
        return self._x

    @x.setter
    def x(self, value) -> None:
        self._x = _as_array("x", value, (self._n,))

    @property
    def P(self) -> np.ndarray:
        return self._P

    @P.setter
    def P(self, value) -> None:
        self._P[:] = _as_spd("P", value, self._n)

    # Q and R are properties so that a retune is checked like the constructor's matrices.
    @property
    def Q(self) -> np.ndarray:
        return self._Q

    @Q.setter
    def Q(self, value) -> None:
        self._Q[:] = _as_spd("Q", value, self._n)

    @property
    def R(self) -> np.ndarray:
        return self._R

    @R.setter
    def R(self, value) -> None:
        self._R[:] = _as_spd("R", value, self._m)

    @property
    def K(self) -> np.ndarray:
        return self._K

    @property
    def S(self) -> np.ndarray:
        return self._S

    @property
    def innovation(self) -> np.ndarray:
        return self._v

    @property
    def z_pred(self) -> np.ndarray:
        return self._z_pred

    @property
    def adaptive_factor(self) -> float:
        """Factor on R (Table 2's softening factor); always 1 for the plain UKF."""
        return 1.0

    @property
    def fading_factor(self) -> float:
        """Factor on the predicted spread (Table 2); always 1 for the plain UKF."""
        return 1.0

    # Hooks the adaptive filter overrides (Table 2); the plain UKF scales nothing.
    def _fading(self) -> float:
        return 1.0

    def _r_scale(self) -> float:
        return 1.0

    def _adapt(self, v: np.ndarray, Ls: np.ndarray) -> None:
        return None

    def fx(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The process model of eq. 8, f(x, u) = x_trim + Ad (x - x_trim) + Bd (u - u_trim)."""
        return self.x_trim + self.Ad @ (x - self.x_trim) + self.Bd @ (u - self.u_trim)

    def hx(self, x: np.ndarray) -> np.ndarray:
        """The measurement model of eq. 9 for the configured channels."""
        return ideal_measurement(x, self.channels)

    def _vector(self, name: str, value, size: int) -> np.ndarray:
        a = np.asarray(value, dtype=np.float64)
        if a.shape != (size,):
            raise EstimatorError(f"Incompatible dimensions of {name}; expected ({size},) but "
                                 f"found {a.shape}")
        return a

    def predict(self, u) -> None:
        """Propagate x and P through eq. 8 with input u (Table 1; the numpy formulation, an oracle).

        Parameters
        ----------
        u : (2,) array_like
            Input [elevator, throttle] applied over the frame (absolute normalised commands).
        """
        u = self._vector("u", u, self._p)
        if not np.all(np.isfinite(u)):
            self._raise(Status.BAD_U, u=u)
        try:
            D = sigma_deviations(self._P, alpha=self.alpha, kappa=self.kappa)
        except EstimatorError:
            self._raise(Status.BAD_P)
        fx = self.fx(self._x, u)
        # Eq. 8 is linear, so each sigma point moves by Ad d from f(x).
        mean, spread = unscented_transform(D @ self.Ad.T, self.Wm, self.Wc)
        P = self._fading() * spread + self._Q
        self._x = fx + mean
        self._P[:] = 0.5 * (P + P.T)

    def update(self, z) -> None:
        """Correct x and P with the measurement z (Table 1; the numpy formulation, an oracle).

        Parameters
        ----------
        z : (m,) array_like
            Sensor outputs in ``channels`` order.
        """
        z = self._vector("z", z, self._m)
        if not np.all(np.isfinite(z)):
            self._raise(Status.BAD_Z, z=z)
        try:
            D = sigma_deviations(self._P, alpha=self.alpha, kappa=self.kappa)
        except EstimatorError:
            self._raise(Status.BAD_P_PRED)
        DZ = measurement_deviation(self._x, D, self.channels)
        mz, S = unscented_transform(DZ, self.Wm, self.Wc, self._r_scale() * self._R)
        mx = self.Wm @ D
        Pxz = cross_covariance(D, mx, DZ, mz, self.Wc)
        try:
            Ls = np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            self._raise(Status.BAD_S)
        K = scipy.linalg.cho_solve((Ls, True), Pxz.T).T
        z_pred = self.hx(self._x) + mz
        v = z - z_pred
        P = self._P - K @ S @ K.T
        self._x = self._x + K @ v
        self._P[:] = 0.5 * (P + P.T)
        self._K[:], self._S[:], self._v[:], self._z_pred[:] = K, S, v, z_pred
        self.frame += 1
        self._adapt(v, Ls)

    def step(self, z, u) -> np.ndarray:
        """One closed-loop frame: predict with the last input u, then update with z.

        Parameters
        ----------
        z : (m,) array_like
            This frame's sensor outputs.
        u : (2,) array_like
            The input applied since the last frame.

        Returns
        -------
        x : (5,) ndarray
            The new estimate (also ``self.x``); never written again by the filter.
        """
        z = np.asarray(z, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        if z.shape != (self._m,) or u.shape != (self._p,):
            self._vector("z", z, self._m)
            self._vector("u", u, self._p)
        x_new = np.empty(self._n)
        status = self._frame(z, u, x_new)
        if status:
            self._raise(status, z=z, u=u)
        self._x = x_new
        self.frame += 1
        return x_new

    def _frame(self, z: np.ndarray, u: np.ndarray, x_new: np.ndarray) -> int:
        """One frame into x_new (`kernels.ukf_frame`, compiled or as plain Python); a
        non-zero status names what was wrong, and then x, P and the adaptation are as they
        were (`kernels.Status`: BAD_S leaves the S that failed and z_pred)."""
        frame = kernels.ukf_frame if self.compiled else kernels.reference(kernels.ukf_frame)
        return frame(z, u, self._x, x_new, self._state, self._model, self._ints)

    def _raise(self, status: int, *, z=None, u=None):
        """Raise the EstimatorError of a kernel status (`kernels.STATUS_MESSAGES`)."""
        raise EstimatorError(kernels.STATUS_MESSAGES[Status(status)].format(
            k=self.frame + 1, channels=self.channels,
            z=None if z is None else np.asarray(z).tolist(),
            u=None if u is None else np.asarray(u).tolist()))
