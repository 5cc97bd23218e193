"""Numerical linearisation of JSBSim about a trim into the paper's M x' = A x + B u (eq. 1).

How the numbers are obtained (all from the nonlinear JSBSim model, nothing typed in):

1. Accelerations at a state. The state x = [u w q theta h] and the inputs are written as
   initial conditions and JSBSim is run with integration suspended and the trim flag set, so
   that actuators (the c172x's lag and hysteresis) pass their input through, as in trim.
   JSBSim computes alpha-dot from the previous frame's accelerations, so the suspended run
   is repeated until the accelerations converge: the fixed point is the true x' = f(x, u).
   Central differences of f give J = df/dx and Jb = df/du (the paper's M^-1 A, M^-1 B).
2. The w-dot derivatives. The first iterates of step 1 are evaluated at different alpha-dot
   with the state fixed, so (a_2 - a_1) / (alphadot_2 - alphadot_1) is JSBSim's own
   sensitivity of the accelerations to alpha-dot; with alphadot = (u w' - w u') / Vt^2 this
   gives X_w', Z_w', M_w' (the small u' coupling, w/u of the w' one, is left out so M keeps
   the paper's form; it is still inside J, so M^-1 A equals J exactly).
3. The engine. The C172's fixed-pitch propeller makes rpm (and the piston engine's
   manifold and power lags) states with time constants of seconds; the paper's model has
   none, and thrust reacts to the throttle only through them. So the engine is taken as
   quasi-steady, as JSBSim's FGLinearization does by settling the engine at each
   perturbation: before each evaluation the engine runs to its steady state at the perturbed
   state and input, the airframe being put back at that state every step (200 steps of
   0.05 s; converged to 1e-3 relative on the c172p and c172x).
4. M = [[m, -X_w', 0, 0, 0], [0, m - Z_w', 0, 0, 0], [0, -M_w', Iyy, 0, 0], I2] with m and
   Iyy read from JSBSim, and A = M J, B = M Jb: the dimensional derivatives (lbf, lbf ft).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import control
import numpy as np

from autopilot.errors import TrimError
from autopilot.plant.session import JSBSimSession, native_stdout_to_log
from autopilot.plant import native, properties as jp
from autopilot.plant.trim import IC_ORDER, TrimPoint, ic_values, set_state, trim as trim_at

__all__ = ["LongitudinalModel", "Mode", "linearise", "STATES", "STATE_UNITS", "INPUTS",
           "INPUT_UNITS", "OUTPUTS"]

STATES = ("u", "w", "q", "theta", "h")
STATE_UNITS = ("ft/s", "ft/s", "rad/s", "rad", "ft")
INPUTS = ("elevator", "throttle")
INPUT_UNITS = ("norm", "norm")
# The stated output matrix C of eq. (3): what the sensors measure (pitch-rate gyro, attitude,
# pitot true airspeed linearised about trim, barometric altitude).
OUTPUTS = ("q", "theta", "vt", "h")

# Perturbation sizes for the central differences, per state and input.
_DX = np.array([0.5, 0.5, 0.005, 0.002, 20.0])
_DU = np.array([0.01, 0.01])
_ACCEL = (jp.ACCELERATIONS_UDOT_FT_SEC2, jp.ACCELERATIONS_WDOT_FT_SEC2,
          jp.ACCELERATIONS_QDOT_RAD_SEC2, jp.VELOCITIES_THETADOT_RAD_SEC, jp.VELOCITIES_H_DOT_FPS)


@dataclass(frozen=True)
class Mode:
    """One oscillatory mode of M^-1 A."""

    name: str
    eigenvalue: complex
    wn_rad_s: float
    zeta: float

    @property
    def period_s(self) -> float:
        wd = abs(self.eigenvalue.imag)
        return 2 * math.pi / wd if wd > 0 else math.inf


@dataclass(frozen=True)
class LongitudinalModel:
    """The paper's longitudinal model M x' = A x + B u about a trim (eq. 1).

    Attributes
    ----------
    M : (5, 5) ndarray
        Mass matrix: m, Iyy (slug, slug ft^2) and the w-dot derivatives.
    A : (5, 5) ndarray
        Dimensional stability derivatives (rows: X force lbf, Z force lbf, pitch moment
        lbf ft, theta kinematics, h kinematics) per unit of each state.
    B : (5, 2) ndarray
        Dimensional control derivatives per unit of normalised elevator and throttle command.
    C : (4, 5) ndarray
        The stated output matrix of eq. (3): rows q, theta, vt (linearised), h.
    """

    trim: TrimPoint
    M: np.ndarray
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    mass_slug: float
    iyy_slug_ft2: float
    states: tuple[str, ...] = STATES
    state_units: tuple[str, ...] = STATE_UNITS
    inputs: tuple[str, ...] = INPUTS
    input_units: tuple[str, ...] = INPUT_UNITS
    outputs: tuple[str, ...] = OUTPUTS
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def F(self) -> np.ndarray:
        """M^-1 A, (5, 5): x' = F x + G u."""
        if "F" not in self._cache:
            self._cache["F"] = np.linalg.solve(self.M, self.A)
        return self._cache["F"]

    @property
    def G(self) -> np.ndarray:
        """M^-1 B, (5, 2)."""
        if "G" not in self._cache:
            self._cache["G"] = np.linalg.solve(self.M, self.B)
        return self._cache["G"]

    @property
    def controllability(self) -> np.ndarray:
        """Eq. (2) for x' = F x + G u: [G, FG, ..., F^4 G], (5, 10)."""
        return control.ctrb(self.F, self.G)

    @property
    def observability(self) -> np.ndarray:
        """Eq. (3) for the stated C: [C; CF; ...; CF^4], (20, 5)."""
        return control.obsv(self.F, self.C)

    @property
    def controllability_rank(self) -> int:
        return int(np.linalg.matrix_rank(self.controllability))

    @property
    def observability_rank(self) -> int:
        return int(np.linalg.matrix_rank(self.observability))

    @property
    def eigenvalues(self) -> np.ndarray:
        return np.linalg.eigvals(self.F)

    def modes(self) -> dict[str, Mode]:
        """The short-period (the faster) and phugoid (the slower) oscillatory modes."""
        return longitudinal_modes(self.eigenvalues)

    def as_dict(self) -> dict:
        """JSON-ready: names, units, matrices as lists of rows."""
        return {"states": list(self.states), "state_units": list(self.state_units),
                "inputs": list(self.inputs), "input_units": list(self.input_units),
                "outputs": list(self.outputs),
                "M": self.M.tolist(), "A": self.A.tolist(), "B": self.B.tolist(),
                "C": self.C.tolist(), "mass_slug": self.mass_slug,
                "iyy_slug_ft2": self.iyy_slug_ft2}


def longitudinal_modes(eigenvalues) -> dict[str, Mode]:
    """Name the complex pairs of a longitudinal spectrum: fastest short period, slowest phugoid."""
    pairs = sorted((ev for ev in eigenvalues if ev.imag > 1e-9), key=abs)
    out: dict[str, Mode] = {}
    if not pairs:
        return out
    for name, ev in (("phugoid", pairs[0]), ("short_period", pairs[-1])):
        wn = abs(ev)
        out[name] = Mode(name=name, eigenvalue=complex(ev), wn_rad_s=float(wn), zeta=float(-ev.real / wn))
    return out


def suspended_accelerations(fdm, names, *, iterations: int = 30,
                            history: list | None = None) -> np.ndarray:
    """The properties `names` (accelerations) at the state and inputs just written as initial
    conditions: JSBSim run with integration suspended and the trim flag set (actuators pass
    their input through, as in trim), repeated until the values converge, since JSBSim takes
    alpha-dot (and beta-dot) from the previous frame. `history` receives (alpha-dot, values)
    of every iterate (the w-dot derivatives are identified from them)."""
    fdm.set_trim_status(True)
    fdm.run_ic()
    fdm.suspend_integration()
    prev = None
    try:
        for _ in range(iterations):
            fdm.run()
            a = np.array([fdm[n] for n in names])
            if history is not None:
                history.append((fdm[jp.AERO_ALPHADOT_RAD_SEC], a))
            if prev is not None and np.all(np.abs(a - prev) <= 1e-12 * (1 + np.abs(a))):
                break
            prev = a
    finally:
        fdm.resume_integration()
        fdm.set_trim_status(False)
    return a


class _Probe:
    """Evaluates JSBSim's state derivative at a given state and input."""

    def __init__(self, session: JSBSimSession, t: TrimPoint) -> None:
        self.s = session
        self.fdm = session.fdm
        self.t = t
        p = session.profile
        self.el, self.th = p.elevator_cmd, p.throttle_cmd
        self._held = None       # native.bind_held's binding; False where it does not bind

    def _apply(self, x, u) -> None:
        fdm = self.fdm
        set_state(fdm, x)
        fdm[self.el] = u[0]
        fdm[self.th] = u[1]

    def accel(self, x, u, *, iterations: int = 30, history: list | None = None) -> np.ndarray:
        """x' = f(x, u) at the fixed point of JSBSim's alpha-dot iteration, engine rpm frozen."""
        self._apply(x, u)
        return suspended_accelerations(self.fdm, _ACCEL, iterations=iterations, history=history)

    def settle_engine(self, x, u, *, steps: int = 200, dt_s: float = 0.05) -> None:
        """Run the engine to its steady state at (x, u) with the airframe held at x.

        The 200 steps are most of a linearisation's time: where `autopilot.plant.native`
        binds, one compiled call makes the same C++ calls with the same values as the Python
        loop below (its initial conditions, the two commands, ``RunIC()``, ``Run()``), so the
        same bits (tests/test_native.py), without the Python API's 14 crossings a step.
        """
        fdm = self.fdm
        fdm.set_dt(dt_s)
        try:
            if self._held is None:
                p = self.s.profile
                self._held = native.bind_held(fdm, [self.s.node(n) for n in IC_ORDER]
                                              + [self.s.node(p.elevator_cmd),
                                                 self.s.node(p.throttle_cmd)]) or False
            if self._held:
                values = np.array(ic_values(x) + (u[0], u[1]), dtype=np.float64)
                native.run_held(self._held.jsb, values, steps)
                return
            for _ in range(steps):
                self._apply(x, u)
                fdm.run_ic()
                fdm.run()
        finally:
            fdm.set_dt(self.s.dt_s)

    def f(self, x, u, **kw) -> np.ndarray:
        """x' = f(x, u) with the engine quasi-steady."""
        self.settle_engine(x, u)
        return self.accel(x, u, **kw)


def linearise(session: JSBSimSession, t: TrimPoint, *, retrim: bool = True) -> LongitudinalModel:
    """Linearise the session's aircraft about trim t into the paper's form (eq. 1).

    The session is left re-trimmed at t afterwards; with ``retrim=False`` it is left
    perturbed (for a session closed next: the trim is a fixed cost of its own, and the
    model is the same either way).
    """
    with native_stdout_to_log():
        return _linearise(session, t, retrim=retrim)


def _linearise(session: JSBSimSession, t: TrimPoint, *, retrim: bool) -> LongitudinalModel:
    probe = _Probe(session, t)
    x0 = np.array(t.x)
    u0 = np.array([0.0, t.throttle])    # elevator about the pitch trim; throttle absolute
    n, m = 5, 2
    J = np.zeros((n, n))
    Jb = np.zeros((n, m))
    for j in range(n):
        dx = np.zeros(n)
        dx[j] = _DX[j]
        J[:, j] = (probe.f(x0 + dx, u0) - probe.f(x0 - dx, u0)) / (2 * _DX[j])
    for j in range(m):
        du = np.zeros(m)
        du[j] = _DU[j]
        Jb[:, j] = (probe.f(x0, u0 + du) - probe.f(x0, u0 - du)) / (2 * _DU[j])

    # w-dot derivatives from the alpha-dot iteration at a w-perturbed state (step 2).
    hist: list = []
    probe.f(x0 + np.array([0, 2.0, 0, 0, 0]), u0, history=hist)
    (ad1, a1), (ad2, a2) = hist[0], hist[1]
    if abs(ad2 - ad1) < 1e-9:
        raise TrimError(f"cannot identify the w-dot derivatives of {t.aircraft}: alpha-dot did not move")
    d_accel_d_alphadot = (a2 - a1) / (ad2 - ad1)
    vt2 = t.u_fps ** 2 + t.w_fps ** 2
    d_accel_d_wdot = d_accel_d_alphadot * t.u_fps / vt2

    mass = session.fdm[jp.INERTIA_MASS_SLUGS]
    iyy = session.fdm[jp.INERTIA_IYY_SLUGS_FT2]
    x_wdot = mass * d_accel_d_wdot[0]
    z_wdot = mass * d_accel_d_wdot[1]
    m_wdot = iyy * d_accel_d_wdot[2]
    M = np.eye(n)
    M[0, 0], M[0, 1] = mass, -x_wdot
    M[1, 1] = mass - z_wdot
    M[2, 1], M[2, 2] = -m_wdot, iyy
    # Dividing out the w-dot coupling on the kinematic rows would be wrong: those rows of J
    # (theta' = q, h') do not depend on w', so M rows 4-5 stay identity.
    A = M @ J
    B = M @ Jb
    vt = math.sqrt(vt2)
    C = np.zeros((4, n))
    C[0, 2] = 1.0
    C[1, 3] = 1.0
    C[2, 0], C[2, 1] = t.u_fps / vt, t.w_fps / vt
    C[3, 4] = 1.0

    if retrim:      # leave the session as the caller gave it: trimmed at t
        trim_at(session, altitude_ft=t.altitude_ft, airspeed_kts=t.airspeed_kts, gamma_deg=t.gamma_deg)
    return LongitudinalModel(trim=t, M=M, A=A, B=B, C=C, mass_slug=mass, iyy_slug_ft2=iyy)
