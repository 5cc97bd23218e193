"""The fuzzy-adaptive UKF of the paper's Table 2, read as a bounded, numerically sound filter.

How Table 2 is read
-------------------
Table 2 runs, each frame: the residual v_k = z_k - zhat_k; a "degree of divergence" (DOD)
made of a mean mu = (1/n) sum_i v_i and a covariance xi = v_k^T v_k / n; a fuzzy system with
inputs (mu, xi) whose output is a "softening factor" alpha; then R_k = R alpha^-2(k+1),
Q_k = Q alpha^-2(k+1), P_k|k-1 <- alpha^2k P_k|k-1, and the Table 1 update with
P_k|k-1 = alpha^2 sum Wc dX dX^T + Q, P_vv = alpha^2k sum Wc dZ dZ^T + alpha^-2 R,
P_xz = alpha^2k sum Wc dX dZ^T.

Those formulas are the fading-memory (exponentially weighted) Kalman filter written twice
over and garbled: alpha^-2(k+1) is the product of k + 1 per-frame factors alpha^-2, which
grows or vanishes without bound for any constant alpha != 1, and the mean and covariance mix
rad/s, rad, ft/s and ft in one sum. What is kept, and what is changed:

1. Innovation: v_k = z_k - zhat_k, as Table 2. It is whitened by the innovation covariance,
   e_k = L_S^-1 v_k with S = L_S L_S^T (the factor the gain already needs), so channels of
   different units weigh alike and a consistent filter gives e_k ~ N(0, I).
2. DOD, over a sliding window of the last N frames (``window_frames``) instead of one
   frame's components:

   - covariance  xi = sum_k |e_k - ebar|^2 / (m (N - 1)): the innovation spread over what
     the filter predicted; 1 when the filter is consistent;
   - mean        mu = sqrt(N / m) |ebar| / sqrt(xi): the window mean as a t-statistic, about
     1 for a white innovation of any level and large when the innovation is biased or slowly
     correlated (the estimate lags: the model diverges).

3. Fuzzy system: zero-order Sugeno, trapezoid sets (mu: Z M B; xi: L Z H VH), product AND,
   weighted average; two outputs from the same 3 x 4 rule table (``RULES_R``,
   ``RULES_FADING``, kept as data to read beside this text):

   - d in [-1, 1], the per-frame change of the measurement-noise factor. Table 2's R_k is a
     product of per-frame factors; here each frame multiplies it by exp(eta d) with
     eta = ``rate_per_s`` * dt, and the product is clipped to
     [``r_scale_min``, ``r_scale_max``] (default [1, 16]): R_k = s_k R, the *adaptive
     factor* s_k. Spread above prediction with no bias (the sensors got noisier) raises
     s_k; spread below it lowers s_k back towards its lower bound (the noise went back
     down); a biased window leaves it alone (the sensors are not to blame). The default
     lower bound 1 never trusts the sensors more than their nominal R: a spread below
     prediction more often means Q is too large than that the sensors beat their data.
   - f in [0, 1], the fading factor phi_k = 1 + f (``fading_max`` - 1) in
     [1, ``fading_max``], Table 2's alpha^2 of the Update row: P_k|k-1 = phi sum Wc dX dX^T
     + Q. Only a biased window (mu large) fades the memory, so the filter trusts the model
     less when the model, not the noise, diverges.

   Both outputs are convex combinations of the rule consequents, so d and f (hence phi)
   are bounded by construction, and the product s is bounded by its clip.
4. The factors computed at frame k apply from frame k + 1, so the innovation is whitened by
   the same S that the update used and one frame costs one Cholesky of P_k|k-1 and one of S
   (at 120 Hz the lag is 8 ms against a 1 s window). The measurement sigma points are redrawn
   from the faded P_k|k-1, which carries Table 2's alpha^2k factor into P_vv and P_xz.
5. Adaptation starts when the window is first full; before, s = phi = 1 and the AUKF is the
   UKF exactly. Q is not scaled: Table 2's Update row adds Q unscaled, and the fading factor
   already inflates the propagated spread.

Symbols: Table 1's sigma-point spread is ``alpha`` (as in ``ukf.py``); Table 2's softening
factor is split into ``adaptive_factor`` (s, on R) and ``fading_factor`` (phi, on P).

What it buys, and its limits (tests/test_aukf.py)
-------------------------------------------------
Sensor noise std doubled mid-run, pooled RMS estimate error AUKF / UKF after the change:
0.89-0.93 on a linear plant with the filter's own model, 0.75-0.78 on JSBSim's c172p flown
open loop with its linearisation as the model; 1.00 before the change in both. s settles
near 4, the true variance ratio, within about 2 s, and comes back to 1 about 2 s after the
noise does. On the c172p with Q eleven times too small (the model mismatch then dominates),
the fading factor is what helps: error ratio 0.77 before the noise step and 0.85 after it
with ``fading_max`` = 1.05, against 1.00 and 1.20 with fading off (raising R alone then
makes the lag worse). Limits: the innovation alone cannot tell
a noisier sensor from a zero-mean process disturbance (turbulence is read as sensor noise,
and the filter then lags); a large *persistent* unmodelled input keeps the window biased and
the memory fading, which trades lag for noise: an elevator offset of 0.1 (0.04 rad) unknown
to the filter, on the linear plant, made the AUKF's error 2.7 times the UKF's (1.02-1.03
times for an offset of 0.02); a bias state would be the cure, not a factor.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from autopilot.errors import EstimatorError
from autopilot.estimation import kernels
from autopilot.estimation.sensors import DEFAULT_CHANNELS
from autopilot.estimation.ukf import UnscentedKalmanFilter

__all__ = [
    "MU_SETS",
    "XI_SETS",
    "RULES_R",
    "RULES_FADING",
    "AdaptationConfig",
    "trapezoid",
    "fuzzy_adaptation",
    "AdaptiveUnscentedKalmanFilter",
]

_INF = math.inf

# Trapezoids (a, b, c, d): 0 below a, up to 1 at b, 1 to c, down to 0 at d. Adjacent sets
# cross at half height, so every input fires at least one rule and the firing sums to 1.
MU_SETS: tuple[tuple[float, float, float, float], ...] = (
    (-_INF, -_INF, 1.5, 2.5),   # Z: a white innovation (|t| below about 1.5)
    (1.5, 2.5, 2.5, 3.5),       # M: a bias begins to show
    (2.5, 3.5, _INF, _INF),     # B: biased or lagging: the model diverges
)
"""Fuzzy sets Z, M, B of the DOD mean mu (a t-statistic, about 1 when consistent)."""

XI_SETS: tuple[tuple[float, float, float, float], ...] = (
    (-_INF, -_INF, 0.6, 1.0),   # L: less spread than predicted
    (0.6, 1.0, 1.0, 1.5),       # Z: as predicted
    (1.0, 1.5, 1.5, 3.0),       # H: more than predicted
    (1.5, 3.0, _INF, _INF),     # VH: much more (noise std up by 1.7 or more)
)
"""Fuzzy sets L, Z, H, VH of the DOD covariance xi (1 when consistent)."""

# Rows: mu in Z, M, B; columns: xi in L, Z, H, VH.
RULES_R: tuple[tuple[float, ...], ...] = (
    (-1.0, 0.0, 0.5, 1.0),
    (-0.5, 0.0, 0.25, 0.5),
    (0.0, 0.0, 0.0, 0.0),
)
"""Consequent d (change of log R factor, in [-1, 1]) of each (mu, xi) rule."""

RULES_FADING: tuple[tuple[float, ...], ...] = (
    (0.0, 0.0, 0.0, 0.0),
    (0.25, 0.25, 0.25, 0.25),
    (1.0, 1.0, 1.0, 1.0),
)
"""Consequent f (fraction of the fading range, in [0, 1]) of each (mu, xi) rule."""


@dataclass(frozen=True)
class AdaptationConfig:
    """Bounds and rates of the fuzzy adaptation (Table 2, as read in the module docstring).

    Attributes
    ----------
    window_frames : int
        Sliding window of the DOD, in frames (120 = 1 s at 120 Hz).
    rate_per_s : float
        Largest rate of change of ln(s) per second (fuzzy output d = +-1).
    r_scale_min, r_scale_max : float
        Bounds of the adaptive factor s on R; 1 must lie within them.
    fading_max : float
        Upper bound of the fading factor phi on the predicted covariance (lower bound 1).
    """

    window_frames: int = 120
    rate_per_s: float = 1.0
    r_scale_min: float = 1.0
    r_scale_max: float = 16.0
    fading_max: float = 1.05

    def __post_init__(self) -> None:
        if not (isinstance(self.window_frames, int) and self.window_frames >= 2):
            raise EstimatorError(f"window_frames must be an int >= 2; got "
                                 f"{self.window_frames!r}")
        if not (math.isfinite(self.rate_per_s) and self.rate_per_s >= 0):
            raise EstimatorError(f"rate_per_s must be finite and >= 0; got "
                                 f"{self.rate_per_s!r}")
        if not (0 < self.r_scale_min <= 1.0 <= self.r_scale_max < _INF):
            raise EstimatorError(f"r_scale bounds must satisfy 0 < min <= 1 <= max < inf; "
                                 f"got [{self.r_scale_min!r}, {self.r_scale_max!r}]")
        if not (1.0 <= self.fading_max < _INF):
            raise EstimatorError(f"fading_max must be finite and >= 1; got "
                                 f"{self.fading_max!r}")


def trapezoid(x: float, abcd: Sequence[float]) -> float:
    """Membership of x in the trapezoid (a, b, c, d); a = b or c = d make a shoulder
    (`kernels.trapezoid`, the filter's own)."""
    a, b, c, d = (float(v) for v in abcd)
    return kernels.trapezoid(float(x), a, b, c, d)


# The sets and rules as the kernels read them.
_MF_MU = np.array(MU_SETS, dtype=np.float64)
_MF_XI = np.array(XI_SETS, dtype=np.float64)
_RULES_R = np.array(RULES_R, dtype=np.float64)
_RULES_F = np.array(RULES_FADING, dtype=np.float64)


def fuzzy_adaptation(mu: float, xi: float) -> tuple[float, float]:
    """The Sugeno system of Table 2's softening factor: (mu, xi) -> (d, f).

    The filter's own `kernels.fuzzy_rules` on `MU_SETS`, `XI_SETS`, `RULES_R` and
    `RULES_FADING`.

    Parameters
    ----------
    mu : float
        DOD mean (t-statistic of the whitened innovation window), >= 0.
    xi : float
        DOD covariance (innovation spread over prediction), >= 0.

    Returns
    -------
    d : float
        Change of the log R factor per unit rate, in [-1, 1] (0 for a NaN input: no rule
        fires, nothing changes).
    f : float
        Fraction of the fading range, in [0, 1].
    """
    return kernels.fuzzy_rules(float(mu), float(xi), _MF_MU, _MF_XI, _RULES_R, _RULES_F)


class AdaptiveUnscentedKalmanFilter(UnscentedKalmanFilter):
    """Table 2's fuzzy-adaptive UKF (module docstring) on the model of ``UnscentedKalmanFilter``.

    Parameters
    ----------
    F, G, dt_s, x_trim, u_trim, P0, Q, R, x0, alpha, beta, kappa, channels, compiled
        As ``UnscentedKalmanFilter``.
    adaptation : AdaptationConfig
        Window, rate and bounds of the adaptation.
    adaptive : bool
        False freezes s = phi = 1: the filter is then the plain UKF.

    Attributes
    ----------
    adaptive_factor : float
        s_k, the factor on R applied from the next frame, in [r_scale_min, r_scale_max].
    fading_factor : float
        phi_k, the factor on the predicted spread applied from the next frame, in
        [1, fading_max].
    dod_mean, dod_covariance : float
        The last DOD inputs mu and xi (0 and 1 until the window is full).
    innovation : (m,) ndarray
        The last innovation v_k = z_k - zhat_k.
    """

    _VIEWS = UnscentedKalmanFilter._VIEWS + ("_ring", "_fuzzy", "_memory", "_params",
                                             "_mf_mu", "_mf_xi", "_rules_r", "_rules_f",
                                             "_window")

    def __init__(self, F, G, *, dt_s: float, x_trim, u_trim, P0, Q, R, x0=None,
                 alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0,
                 channels: Sequence[str] = DEFAULT_CHANNELS, compiled: bool = True,
                 adaptation: AdaptationConfig = AdaptationConfig(),
                 adaptive: bool = True) -> None:
        if not isinstance(adaptation, AdaptationConfig):
            raise EstimatorError(f"adaptation must be an AdaptationConfig; got "
                                 f"{type(adaptation).__name__}")
        self.adaptation = adaptation
        self.adaptive = bool(adaptive)
        self._window_floats = adaptation.window_frames * len(tuple(channels))
        super().__init__(F, G, dt_s=dt_s, x_trim=x_trim, u_trim=u_trim, P0=P0, Q=Q, R=R,
                         x0=x0, alpha=alpha, beta=beta, kappa=kappa, channels=channels,
                         compiled=compiled)
        self._params[0] = adaptation.rate_per_s * self.dt_s   # eta: the log-rate per frame

    def _buffer_tails(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The adaptation's parts of the UKF's buffers (layout: autopilot.estimation.kernels):
        the ring, the fuzzy system and the memory, so that one frame takes the UKF's
        arguments."""
        a = self.adaptation
        ring = np.array([len(MU_SETS), len(XI_SETS), a.window_frames, 0, 0], dtype=np.int64)
        fuzzy = np.concatenate([
            [math.nan, a.r_scale_min, a.r_scale_max, a.fading_max],   # eta set after init
            np.ravel(MU_SETS), np.ravel(XI_SETS), np.ravel(RULES_R), np.ravel(RULES_FADING),
        ]).astype(np.float64)
        memory = np.zeros(4 + self._window_floats)
        memory[:4] = [1.0, 1.0, 0.0, 1.0]   # s, phi, mu, xi
        return ring, fuzzy, memory

    def _bind_views(self) -> None:
        super()._bind_views()
        n, p, m = self._n, self._p, self._m
        self._ring = kernels.ring_view(self._ints)
        self._fuzzy = self._model[kernels.model_size(n, p, m):]
        start = kernels.state_size(n, m)
        self._memory = self._state[start:start + 4 + self._window_floats]
        (self._params, self._mf_mu, self._mf_xi, self._rules_r,
         self._rules_f) = kernels.fuzzy_views(self._model, self._ints)
        self._window = kernels.memory_views(self._state, self._ints)[1]
        # The adaptation's window means: the scratch's last m floats, as `filter_frame` hands
        # them to `adapt_core`.
        self._ebar = kernels.scratch_view(self._state, self._ints)[-m:]

    @property
    def adaptive_factor(self) -> float:
        return float(self._memory[0])

    @property
    def fading_factor(self) -> float:
        return float(self._memory[1])

    @property
    def dod_mean(self) -> float:
        return float(self._memory[2])

    @property
    def dod_covariance(self) -> float:
        return float(self._memory[3])

    def _fading(self) -> float:
        return float(self._memory[1])

    def _r_scale(self) -> float:
        return float(self._memory[0])

    def _adapt(self, v: np.ndarray, Ls: np.ndarray) -> None:
        """Table 2's adaptation after a numpy `update` (module docstring): the kernel's own
        `kernels.adapt_core` on this filter's buffers."""
        if not self.adaptive:
            return
        kernels.adapt_core(np.ascontiguousarray(v), np.ascontiguousarray(Ls), self._window,
                           self._ring, self._memory[:4], self._params, self._mf_mu,
                           self._mf_xi, self._rules_r, self._rules_f, self._ebar)

    def _frame(self, z: np.ndarray, u: np.ndarray, x_new: np.ndarray) -> int:
        """One frame of Table 2: faded predict, R-scaled update, adaptation (see `step`);
        `kernels.aukf_frame`, compiled or as plain Python."""
        if not self.adaptive:
            return super()._frame(z, u, x_new)
        frame = kernels.aukf_frame if self.compiled else kernels.reference(kernels.aukf_frame)
        return frame(z, u, self._x, x_new, self._state, self._model, self._ints)
