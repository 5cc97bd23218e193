"""Numerical linearisation of JSBSim's lateral-directional axes about the same trim.

The paper's autopilot is longitudinal, but JSBSim flies six degrees of freedom, and the C172
is spiral-unstable: power changes bring torque and P-factor yaw, and a longitudinal autopilot
that pulls tightens the spiral. The harness therefore holds the other axes for every
controller (``autopilot.controllers.lateral``), designed on this model the way the inner loop
is designed on `LongitudinalModel`:

    x' = F x + G u,   x = [v p r phi psi] (ft/s, rad/s, rad/s, rad, rad),
                      u = [aileron rudder] (normalised commands, about their trim values)

The derivatives are JSBSim's own: the state and the commands are written as initial
conditions, JSBSim runs with integration suspended (actuators pass their input through, as
in trim) until the accelerations converge, and central differences give F and G. The engine
stays at its trimmed state: the lateral perturbations do not move it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from autopilot.plant.linearise import suspended_accelerations
from autopilot.plant.session import JSBSimSession, native_stdout_to_log
from autopilot.plant.trim import TrimPoint, set_state
from autopilot.plant import properties as jp

__all__ = ["LateralModel", "linearise_lateral", "LATERAL_STATES", "LATERAL_STATE_UNITS",
           "LATERAL_INPUTS"]

LATERAL_STATES = ("v", "p", "r", "phi", "psi")
LATERAL_STATE_UNITS = ("ft/s", "rad/s", "rad/s", "rad", "rad")
LATERAL_INPUTS = ("aileron", "rudder")

_DX = np.array([0.5, 0.005, 0.005, 0.005])   # v, p, r, phi (psi: no derivative depends on it)
_DU = np.array([0.01, 0.01])
_ACCEL = (jp.ACCELERATIONS_VDOT_FT_SEC2, jp.ACCELERATIONS_PDOT_RAD_SEC2,
          jp.ACCELERATIONS_RDOT_RAD_SEC2, jp.VELOCITIES_PHIDOT_RAD_SEC,
          jp.VELOCITIES_PSIDOT_RAD_SEC)


@dataclass(frozen=True)
class LateralModel:
    """x' = F x + G u of the lateral-directional axes about a trim.

    Attributes
    ----------
    F : (5, 5) ndarray
        Rows and columns v, p, r, phi, psi.
    G : (5, 2) ndarray
        Columns aileron, rudder (per unit of normalised command).
    """

    trim: TrimPoint
    F: np.ndarray
    G: np.ndarray
    states: tuple[str, ...] = LATERAL_STATES
    state_units: tuple[str, ...] = LATERAL_STATE_UNITS
    inputs: tuple[str, ...] = LATERAL_INPUTS

    @property
    def eigenvalues(self) -> np.ndarray:
        return np.linalg.eigvals(self.F)

    def modes(self) -> dict[str, complex]:
        """Dutch roll (the oscillatory pair), roll subsidence (the fastest real root) and
        spiral (the slowest non-zero real root; unstable when its real part is positive)."""
        ev = self.eigenvalues
        out: dict[str, complex] = {}
        pairs = [e for e in ev if e.imag > 1e-9]
        if pairs:
            out["dutch_roll"] = complex(max(pairs, key=abs))
        real = sorted((e for e in ev if abs(e.imag) <= 1e-9 and abs(e.real) > 1e-6),
                      key=lambda e: abs(e.real))
        if real:
            out["spiral"] = complex(real[0])
            out["roll_subsidence"] = complex(real[-1])
        return out

    def as_dict(self) -> dict:
        return {"states": list(self.states), "state_units": list(self.state_units),
                "inputs": list(self.inputs), "F": self.F.tolist(), "G": self.G.tolist(),
                "eigenvalues": [[float(e.real), float(e.imag)] for e in self.eigenvalues]}


def _accel(session: JSBSimSession, t: TrimPoint, xl: np.ndarray, ul: np.ndarray) -> np.ndarray:
    fdm = session.fdm
    p = session.profile
    set_state(fdm, t.x, v_fps=xl[0], p_rad_s=xl[1], r_rad_s=xl[2], phi_rad=xl[3],
              psi_rad=t.psi_rad)
    fdm[p.elevator_cmd] = 0.0
    fdm[p.throttle_cmd] = t.throttle
    fdm[p.aileron_cmd] = t.aileron + ul[0]
    fdm[p.rudder_cmd] = t.rudder + ul[1]
    return suspended_accelerations(fdm, _ACCEL)


def linearise_lateral(session: JSBSimSession, t: TrimPoint) -> LateralModel:
    """Linearise the session's aircraft's lateral-directional axes about trim t.

    The session's state is left perturbed and its aileron and rudder at trim: call this
    before `linearise`, which re-trims at the end.
    """
    with native_stdout_to_log():
        n, m = 5, 2
        F = np.zeros((n, n))
        G = np.zeros((n, m))
        x0 = np.zeros(4)
        u0 = np.zeros(2)
        for j in range(4):
            dx = np.zeros(4)
            dx[j] = _DX[j]
            F[:, j] = (_accel(session, t, x0 + dx, u0) - _accel(session, t, x0 - dx, u0)) / (2 * _DX[j])
        for j in range(m):
            du = np.zeros(m)
            du[j] = _DU[j]
            G[:, j] = (_accel(session, t, x0, u0 + du) - _accel(session, t, x0, u0 - du)) / (2 * _DU[j])
        fdm = session.fdm
        fdm[session.profile.aileron_cmd] = t.aileron
        fdm[session.profile.rudder_cmd] = t.rudder
    if not np.all(np.isfinite(F)) or not np.all(np.isfinite(G)):
        from autopilot.errors import TrimError

        raise TrimError(f"the lateral linearisation of {t.aircraft} at {t.altitude_ft:g} ft, "
                        f"{t.airspeed_kts:g} KCAS is not finite")
    # psi' = (q sin phi + r cos phi) / cos theta: exactly 1 / cos(theta) per unit r at trim,
    # and JSBSim's psidot is the same kinematics; keep the finite difference but clean the
    # psi column, which no derivative depends on.
    F[:, 4] = 0.0
    return LateralModel(trim=t, F=F, G=G)
