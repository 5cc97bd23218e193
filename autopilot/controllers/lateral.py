"""The lateral-directional hold every closed-loop run flies: wings level, heading, yaw damping.

The experiment is longitudinal, so the harness holds the other axes for it, the same way for
every controller (the comparison stays fair):

    heading PI:   phi_ref = clip(kp e_psi + ki integral(e_psi), +/-bank_demand_max)
                  e_psi = psi_ref - psi wrapped to (-pi, pi]; the integrator freezes while
                  the bank demand is at its limit in the same direction
    LQR:          [aileron, rudder] = trim + u_ss - K ([v p r phi] - x_ss)
                  (x_ss, u_ss) = N phi_ref: the linear model's steady coordinated turn at
                  that bank (v = 0, v' = p' = r' = phi' = 0)

Why an LQR: it is designed on JSBSim's own lateral linearisation at the run's trim
(`autopilot.plant.lateral`) the same way the paper's inner loop is designed on the
longitudinal one, so it needs no per-point tuning; one cost on [v p r phi] and [aileron
rudder] gives the roll-rate damping (p), the wing leveller (phi), the yaw damper (r) and the
turn coordination (v, sideslip) at once, with the aileron-rudder coupling of the model taken
into account. The heading is left to a PI outside it because it is a pure integrator of r
and its bank demand must be limited explicitly.

The law is one numba kernel, `lateral_step`, over state and parameters in named slots; the
plain-Python reference is ``lateral_step.py_func`` (the tests compare the two bit for bit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot.controllers.lqr import lqr_gain
from autopilot.errors import ConfigError
from autopilot.kernel_cache import kernel
from autopilot.plant.lateral import LateralModel
from autopilot.profile import AircraftProfile

__all__ = ["LateralHold", "LateralDesign", "design_lateral", "lateral_step", "P_SLOTS", "S_SLOTS"]

# Parameter slots.
(K_AV, K_AP, K_AR, K_APHI, K_RV, K_RP, K_RR, K_RPHI,      # LQR gain rows aileron, rudder
 N_P, N_R, N_A, N_RUD,                                    # steady turn per rad of bank
 PSI_REF, KP_PSI, KI_PSI, BANK_MAX, DT,
 AIL0, RUD0, AIL_MIN, AIL_MAX, RUD_MIN, RUD_MAX) = range(23)
P_SLOTS = 23
# State slots.
(INTEG, PHI_REF) = range(2)
S_SLOTS = 2

_TWO_PI = 2.0 * math.pi


@kernel
def lateral_step(st, pa, v, p, r, phi, psi):
    """One frame of the lateral hold: returns (aileron, rudder, phi_ref), commands absolute.

    A non-finite state gives NaN commands (the loop ends the run on a NaN command).
    """
    e = psi - pa[PSI_REF]
    e = -((e + math.pi) % _TWO_PI - math.pi)          # psi_ref - psi in [-pi, pi)
    lim = pa[BANK_MAX]
    phi_ref = pa[KP_PSI] * e + st[INTEG]
    di = pa[KI_PSI] * e * pa[DT]
    # Anti-windup: integrate only while the demand is inside its limit or moving back.
    if (phi_ref < lim or di < 0.0) and (phi_ref > -lim or di > 0.0):
        st[INTEG] += di
        phi_ref += di
    if phi_ref > lim:
        phi_ref = lim
    elif phi_ref < -lim:
        phi_ref = -lim
    st[PHI_REF] = phi_ref
    x0 = v
    x1 = p - pa[N_P] * phi_ref
    x2 = r - pa[N_R] * phi_ref
    x3 = phi - phi_ref
    ail = pa[AIL0] + pa[N_A] * phi_ref - (pa[K_AV] * x0 + pa[K_AP] * x1 + pa[K_AR] * x2
                                          + pa[K_APHI] * x3)
    rud = pa[RUD0] + pa[N_RUD] * phi_ref - (pa[K_RV] * x0 + pa[K_RP] * x1 + pa[K_RR] * x2
                                            + pa[K_RPHI] * x3)
    if ail != ail or rud != rud:
        return np.nan, np.nan, phi_ref
    ail = min(max(ail, pa[AIL_MIN]), pa[AIL_MAX])
    rud = min(max(rud, pa[RUD_MIN]), pa[RUD_MAX])
    return ail, rud, phi_ref


@dataclass(frozen=True)
class LateralDesign:
    """The lateral hold's design at one trim.

    Attributes
    ----------
    K : (2, 4) ndarray
        Rows aileron, rudder; columns v, p, r, phi.
    N : (4,) ndarray
        Steady coordinated turn per rad of bank: p, r (rad/s), aileron, rudder (norm).
    Q : (4, 4) ndarray, R : (2, 2) ndarray
    closed_loop_eigenvalues : (4,) ndarray
        Of [v p r phi] under the LQR.
    """

    K: np.ndarray
    N: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    closed_loop_eigenvalues: np.ndarray

    def as_dict(self) -> dict:
        return {"states": ["v", "p", "r", "phi"], "inputs": ["aileron", "rudder"],
                "K": self.K.tolist(), "N": self.N.tolist(), "Q": self.Q.tolist(),
                "R": self.R.tolist(),
                "closed_loop_eigenvalues": [[float(e.real), float(e.imag)]
                                            for e in self.closed_loop_eigenvalues]}


def design_lateral(model: LateralModel, q_diag, r_diag, *, source: str = "lateral") -> LateralDesign:
    """LQR on [v p r phi] of the lateral model, and the steady-turn feedforward N."""
    F = model.F[:4, :4]
    G = model.G[:4, :]
    Q = np.diag(np.asarray(q_diag, dtype=float))
    R = np.diag(np.asarray(r_diag, dtype=float))
    try:
        K, _, E = lqr_gain(F, G, Q, R)
    except (ConfigError, ValueError, np.linalg.LinAlgError) as exc:
        raise ConfigError(f"{source}: lateral.q = {list(q_diag)}, lateral.r = {list(r_diag)}: "
                          f"no stabilising lateral LQR ({exc})") from None
    # Steady coordinated turn at unit bank: F [0 p r 1] + G [a d] = 0 for p, r, a, d.
    L = np.column_stack([F[:, 1], F[:, 2], G[:, 0], G[:, 1]])
    N = np.linalg.solve(L, -F[:, 3])
    return LateralDesign(K=K, N=N, Q=Q, R=R, closed_loop_eigenvalues=E)


class LateralHold:
    """The lateral hold of one run: validated parameters, the kernel's state, its design.

    ``step(v, p, r, phi, psi)`` returns (aileron, rudder, phi_ref), absolute commands.
    """

    def __init__(self, profile: AircraftProfile, model: LateralModel, *, dt: float,
                 heading_rad: float, trim=None) -> None:
        g = profile.lateral
        self.design = design_lateral(model, g.q, g.r, source=str(profile.path))
        # The aileron and rudder the aircraft is trimmed with: the design trim's, or those of
        # the steady flight the autopilot engages in (issue 10).
        t = model.trim if trim is None else trim
        K, N = self.design.K, self.design.N
        pa = np.zeros(P_SLOTS)
        pa[K_AV:K_RPHI + 1] = K.ravel()
        pa[N_P:N_RUD + 1] = N
        pa[PSI_REF] = heading_rad
        pa[KP_PSI] = g.heading_kp
        pa[KI_PSI] = g.heading_ki
        pa[BANK_MAX] = math.radians(g.bank_demand_max_deg)
        pa[DT] = dt
        pa[AIL0], pa[RUD0] = t.aileron, t.rudder
        pa[AIL_MIN], pa[AIL_MAX] = profile.aileron_limits
        pa[RUD_MIN], pa[RUD_MAX] = profile.rudder_limits
        self.params = pa
        self.state = np.zeros(S_SLOTS)
        self.heading_rad = heading_rad

    @property
    def phi_ref_rad(self) -> float:
        return float(self.state[PHI_REF])

    def step(self, v: float, p: float, r: float, phi: float, psi: float) -> tuple[float, float, float]:
        return lateral_step(self.state, self.params, v, p, r, phi, psi)
