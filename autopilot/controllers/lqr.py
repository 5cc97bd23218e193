"""LQR inner loop (eq. 4-6): state feedback on [u w q theta] about trim."""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np

from autopilot.errors import ConfigError
from autopilot.plant.linearise import LongitudinalModel

__all__ = ["LQRDesign", "lqr_gain", "design_inner_loop", "INNER_STATES"]

INNER_STATES = ("u", "w", "q", "theta")


@dataclass(frozen=True)
class LQRDesign:
    """The inner-loop design: u = -K (x - x_ref) on x = [u w q theta] (deviation from trim).

    Attributes
    ----------
    K : (2, 4) ndarray
        Rows elevator, throttle; columns u, w, q, theta.
    Q : (4, 4) ndarray, R : (2, 2) ndarray
        The weights of eq. (4).
    P : (4, 4) ndarray
        The solution of the Riccati equation (6).
    closed_loop_eigenvalues : (4,) ndarray
    """

    K: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray
    closed_loop_eigenvalues: np.ndarray

    def as_dict(self) -> dict:
        return {"states": list(INNER_STATES), "inputs": ["elevator", "throttle"],
                "K": self.K.tolist(), "Q": self.Q.tolist(), "R": self.R.tolist(),
                "closed_loop_eigenvalues": [[float(e.real), float(e.imag)] for e in self.closed_loop_eigenvalues]}


def _check(name: str, M: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    M = np.asarray(M, dtype=float)
    if M.shape != shape:
        raise ConfigError(f"Incompatible dimensions of {name} matrix; expected {shape} but found {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ConfigError(f"{name} matrix has non-finite entries")
    return M


def lqr_gain(A, B, Q, R) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K, P, closed-loop eigenvalues of the continuous LQR (eq. 5-6), from python-control.

    Parameters
    ----------
    A : (n, n) array_like
    B : (n, m) array_like
    Q : (n, n) array_like, symmetric positive semi-definite
    R : (m, m) array_like, symmetric positive definite
    """
    A = np.asarray(A, dtype=float)
    n = A.shape[0]
    A = _check("A", A, (n, n))
    B = _check("B", B, (n, np.asarray(B).shape[1] if np.ndim(B) == 2 else -1))
    m = B.shape[1]
    Q = _check("Q", Q, (n, n))
    R = _check("R", R, (m, m))
    # A pure function of its inputs' bits: a campaign designs the same LQR at every run of an
    # operating point (issue 14), so the Riccati solution is remembered, by content.
    key = (A.shape, B.shape, A.tobytes(), B.tobytes(), Q.tobytes(), R.tobytes())
    hit = _LQR_MEMO.get(key)
    if hit is None:
        K, P, E = control.lqr(A, B, Q, R)
        K = np.asarray(K)
        if not np.all(np.real(E) < 0):
            raise ConfigError(f"the LQR closed loop is not stable: eigenvalues {E}")
        if len(_LQR_MEMO) >= 512:
            _LQR_MEMO.clear()
        hit = _LQR_MEMO[key] = (K.copy(), np.asarray(P).copy(), np.asarray(E).copy())
    return hit[0].copy(), hit[1].copy(), hit[2].copy()


_LQR_MEMO: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def design_inner_loop(model: LongitudinalModel, q_diag, r_diag) -> LQRDesign:
    """Design the LQR on the [u w q theta] subsystem of x' = M^-1 A x + M^-1 B u.

    Altitude is left to the outer loop: it is a pure integrator that the cost would not see
    with a zero weight, and the fuzzy-PID closes it through the pitch reference.
    """
    F = model.F[:4, :4]
    G = model.G[:4, :]
    Q = np.diag(np.asarray(q_diag, dtype=float))
    R = np.diag(np.asarray(r_diag, dtype=float))
    K, P, E = lqr_gain(F, G, Q, R)
    return LQRDesign(K=K, Q=Q, R=R, P=P, closed_loop_eigenvalues=E)
