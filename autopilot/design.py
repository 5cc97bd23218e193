"""Closed-loop design figures of an autopilot: its linear law, closed-loop modes and margins.

What is analysed (issue 9). The plant is the trimmed linear model x' = F x + G v of
`autopilot.plant.linearise` (F = M^-1 A, G = M^-1 B; x = [u w q theta h] and v = [elevator
throttle] as deviations from trim). The controller is the autopilot that flies, built by
`build_autopilot`, linearised about zero error:

- each fuzzy-PID becomes the PID with K = K0 + s dK(0, 0), the Table 3 surface at the
  centre (the terms dK(e, de) e are second order). For fpid-lqr this is exactly K0, the
  pid-lqr law (kd and its span are 0 in both loops); for fpid the altitude kd is
  kd0 + kd_span * dKd(0, 0) = kd0 - 0.215 kd_span, 7 % below pid's K0 on the c172p;
- the altitude loop reads e_h = h_ref - h and de_h = -h', with h' = u sin(theta) -
  w cos(theta) linearised about trim; the airspeed loop reads e_v = vt_ref - vt, vt =
  (u0 u + w0 w) / vt0 linearised, and its de is e_v through s / (tau_d s + 1) (the backward
  Euler filter of `PID`), a state only when the loop's kd is not 0;
- each integrator holds I' = Ki e (output units);
- fpid-lqr / pid-lqr: [elevator, throttle] = -K x4 + (N[2:] + K S) o with o = [du_ref,
  d_gamma] the outer outputs and S o = x_ss - x_trim (the module docstring of
  `autopilot.controllers.autopilots`); fpid / pid: elevator = -(altitude PID output)
  (nose-up), throttle = airspeed PID output.

Left out of the linear analysis, by construction: the output clips, the conditional
integration (anti-windup), the airspeed demand's rate limit (the reference reaches the
loop unlimited here), the fuzzy gain changes away from zero error, the 120 Hz sample and
hold (about dt / 2 = 4 ms of delay, against delay margins of 0.2 s and more) and, on the
c172x, the elevator actuator's hysteresis (0.05 rad). Its lag (60 rad/s), which the
linearisation passes through, can be put back (`elevator_lag_rad_s`).

Measured consequences (tests/test_design.py): the autopilots' own frame code flown on the
linear plant follows `closed_loop` to about 2 % of each state's peak; on JSBSim, pid follows
the linear altitude step within 2 %, while pid-lqr rises 2 x slower on the paper's +100 ft
step (the d_gamma clip of 0.06 rad caps the climb rate) and, on a 10 ft step no clip
touches, rises within 9 % but overshoots 10 % against 4 %. The law is not the cause (its
frame code follows the linear loop); with the throttle held at trim JSBSim follows the
linear loop within 1 %: the gap is the throttle channel, whose engine the linearisation
takes as quasi-steady, while the LQR moves the throttle with d_gamma (N: 1.85 per rad).

The closed loop is a python-control interconnection of the plant and the controller
(`closed_loop`); its eigenvalues are those of its A. Modes are named by their participation
factors (|W_ik V_ki|, normalised per mode; they do not depend on the states' units): the
short-period-like mode is the fastest complex pair whose participation in w and q (angle
of attack and pitch rate) exceeds its participation in u, h and the controller's states
(theta takes part in both the short period and the phugoid, so it is counted on neither
side); if the short period has split into two real roots, the two fastest real roots so
dominated are taken together (wn = sqrt(l1 l2), zeta = -(l1 + l2) / (2 wn) >= 1). The
other modes are named by their kind and their most participating state (real_u,
oscillatory_theta, ...).

Margins are loop-at-a-time at each actuator: the loop is broken at that actuator's input
to the plant with every other loop closed, T(s) = (plant input v_i -> controller output
v_i cmd), and L(s) = -T(s) so that the closed loop is the negative feedback 1 + L = 0
(`broken_loop`). Gain and phase margins and their crossovers are python-control's
`stability_margins(L)` (the gain margin nearest to 0 dB, which is below 0 dB when it is a
lower margin, i.e. when a gain reduction destabilises), from the crossings between
1e-4 rad/s and the frame's Nyquist frequency; the delay margin is the smallest PM_i / wgc_i
over the gain crossovers. Margins that do not exist (no crossing) are infinite, reported
as None in `as_dict`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import control
import numpy as np

from autopilot.controllers.autopilots import DirectFuzzyPID, DualLQRFuzzyPID, build_autopilot
from autopilot.controllers.pid import PID, PIDGains
from autopilot.errors import ConfigError
from autopilot.plant.linearise import LongitudinalModel, STATES
from autopilot.profile import AircraftProfile

__all__ = ["LinearLaw", "LoopMargins", "ClosedLoopMode", "DesignReport", "linear_law",
           "plant_system", "controller_system", "closed_loop", "broken_loop", "loop_margins",
           "closed_loop_modes", "check_linearisable", "design_report", "ACTUATORS", "LINEARISABLE"]

ACTUATORS = ("elevator", "throttle")
LINEARISABLE = ("fpid-lqr", "pid-lqr", "fpid", "pid")
# Plant outputs the controllers read (deviations from trim).
_PLANT_OUTPUTS = STATES + ("hdot", "vt")
_REFERENCES = ("h_ref", "vt_ref")
# Well below the slowest closed-loop mode of either aircraft (about 0.02 rad/s, the altitude
# integrator of fpid-lqr).
STATIC_BELOW_RAD_S = 1e-4


@dataclass(frozen=True)
class LinearLaw:
    """An autopilot linearised about zero error (see the module docstring).

    Attributes
    ----------
    controller : str
        Its name (fpid-lqr, pid-lqr, fpid, pid).
    altitude, airspeed : PIDGains
        The outer loops' gains at zero error (K0 for fixed-gain loops).
    airspeed_tau_d_s : float
        Time constant of the airspeed loop's derivative filter, s.
    K : (2, 4) ndarray or None
        The LQR inner-loop gain on [u w q theta] (rows elevator, throttle); None without LQR.
    N : (4, 2) ndarray or None
        The reference feedforward: [dw, dtheta, d_elevator, d_throttle] = N [du_ref, d_gamma].
    """

    controller: str
    altitude: PIDGains
    airspeed: PIDGains
    airspeed_tau_d_s: float
    K: np.ndarray | None = None
    N: np.ndarray | None = None

    @property
    def has_lqr(self) -> bool:
        return self.K is not None


@dataclass(frozen=True)
class LoopMargins:
    """Loop-at-a-time margins at one actuator, from `stability_margins` of L = -T.

    Attributes
    ----------
    gain_margin_db : float
        20 log10 GM of the margin nearest to 0 dB; negative for a lower gain margin; inf if
        the phase never crosses -180 deg.
    phase_margin_deg : float
        The smallest in magnitude over the gain crossovers; inf if |L| never crosses 1.
    delay_margin_s : float
        Smallest PM_i / wgc_i over the gain crossovers (negative if a PM_i is negative); inf
        without a gain crossover.
    phase_crossover_rad_s, gain_crossover_rad_s : float
        The frequencies of the gain and the phase margin (NaN where there is none).
    stability_margin : float
        The smallest distance of the Nyquist curve from -1 (1 / max |S|) in the band.
    """

    gain_margin_db: float
    phase_margin_deg: float
    delay_margin_s: float
    phase_crossover_rad_s: float
    gain_crossover_rad_s: float
    stability_margin: float

    def as_dict(self) -> dict[str, float | None]:
        return {k: _json_float(v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class ClosedLoopMode:
    """One mode of the closed loop: a complex pair (or a real root, or a split pair).

    Attributes
    ----------
    name : str
    eigenvalues : tuple of complex
        The pair's upper member, or the real root(s).
    wn_rad_s, zeta : float
        Natural frequency and damping ratio (a real root: wn = |l|, zeta = +-1).
    dominant : str
        The state with the largest participation.
    """

    name: str
    eigenvalues: tuple[complex, ...]
    wn_rad_s: float
    zeta: float
    dominant: str

    def as_dict(self) -> dict[str, Any]:
        return {"wn_rad_s": self.wn_rad_s, "zeta": self.zeta, "dominant": self.dominant,
                "eigenvalues": [[float(e.real), float(e.imag)] for e in self.eigenvalues]}


@dataclass(frozen=True)
class DesignReport:
    """The closed-loop design figures of one controller at one trim (issue 9).

    Attributes
    ----------
    controller, aircraft : str
    altitude_ft, airspeed_kts : float
        The trim the model was linearised about (KCAS).
    law : LinearLaw
    states : tuple of str
        The closed-loop states: the plant's, then the controller's.
    closed_loop_eigenvalues : (n,) ndarray
        Sorted by decreasing |l|.
    modes : dict of str to ClosedLoopMode
        "short_period" first (if found), then the others by decreasing wn.
    margins : dict of str to LoopMargins
        Keyed by actuator (elevator, throttle).
    elevator_lag_rad_s : float or None
        The elevator actuator added to the plant, if any.
    """

    controller: str
    aircraft: str
    altitude_ft: float
    airspeed_kts: float
    law: LinearLaw
    states: tuple[str, ...]
    closed_loop_eigenvalues: np.ndarray
    modes: dict[str, ClosedLoopMode]
    margins: dict[str, LoopMargins]
    elevator_lag_rad_s: float | None = None

    @property
    def short_period(self) -> ClosedLoopMode | None:
        return self.modes.get("short_period")

    @property
    def stable(self) -> bool:
        return bool(np.all(self.closed_loop_eigenvalues.real < 0))

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready; infinite margins are None."""
        law = self.law
        return {
            "controller": self.controller, "aircraft": self.aircraft,
            "operating_point": {"altitude_ft": self.altitude_ft, "airspeed_kts": self.airspeed_kts,
                                "airspeed_unit": "KCAS"},
            "elevator_lag_rad_s": self.elevator_lag_rad_s,
            "K": None if law.K is None else law.K.tolist(),
            "N": None if law.N is None else law.N.tolist(),
            "K_states": ["u", "w", "q", "theta"], "K_inputs": list(ACTUATORS),
            "N_rows": ["w", "theta", "elevator", "throttle"], "N_columns": ["du_ref", "d_gamma"],
            "outer_gains": {"altitude": _gains_dict(law.altitude),
                            "airspeed": _gains_dict(law.airspeed),
                            "airspeed_tau_d_s": law.airspeed_tau_d_s},
            "closed_loop_states": list(self.states),
            "closed_loop_eigenvalues": [[float(e.real), float(e.imag)]
                                        for e in self.closed_loop_eigenvalues],
            "stable": self.stable,
            "closed_loop_modes": {k: m.as_dict() for k, m in self.modes.items()},
            "margins": {k: m.as_dict() for k, m in self.margins.items()},
            "margin_convention": "L = -(actuator input to the plant -> controller's command for "
                                 "it), other loops closed; closed loop 1 + L = 0",
        }


def _json_float(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _gains_dict(g: PIDGains) -> dict[str, float]:
    return {"kp": g.kp, "ki": g.ki, "kd": g.kd}


def _zero_error_gains(pid: PID) -> PIDGains:
    """The gains a (fuzzy) PID applies at e = de = 0: its linearisation there."""
    surface = getattr(pid, "surface", None)
    if surface is None:
        return pid.k0
    dkp, dki, dkd = surface.lookup(0.0, 0.0)
    k0, s = pid.k0, pid.s
    return PIDGains(k0.kp + s.kp * dkp, k0.ki + s.ki * dki, k0.kd + s.kd * dkd)


def linear_law(autopilot) -> LinearLaw:
    """The law of a built autopilot (`build_autopilot`) linearised about zero error.

    Raises
    ------
    ConfigError
        For an autopilot that has no linear law here (jsbsim-ap).
    """
    if isinstance(autopilot, DualLQRFuzzyPID):
        K, N = np.array(autopilot.design.K, dtype=float), np.array(autopilot.N, dtype=float)
    elif isinstance(autopilot, DirectFuzzyPID):
        K = N = None
    else:
        raise ConfigError(f"controller {getattr(autopilot, 'name', autopilot)!r} cannot be "
                          f"linearised here: expected one of {', '.join(LINEARISABLE)}")
    return LinearLaw(controller=autopilot.name, altitude=_zero_error_gains(autopilot.alt),
                     airspeed=_zero_error_gains(autopilot.spd),
                     airspeed_tau_d_s=float(autopilot.spd.tau_d), K=K, N=N)


def plant_system(model: LongitudinalModel, *,
                 elevator_lag_rad_s: float | None = None) -> control.StateSpace:
    """The trimmed plant x' = F x + G v with outputs [u w q theta h hdot vt] (deviations).

    hdot = u sin(theta) - w cos(theta) and vt = sqrt(u^2 + w^2) linearised about trim: what
    the controllers compute and read, not JSBSim's h-dot row of F (the tests compare the two).

    Parameters
    ----------
    model : LongitudinalModel
    elevator_lag_rad_s : float, optional
        Adds a first-order elevator actuator a / (s + a) as a sixth state
        ("elevator_actuator"): the c172x's <lag> 60 </lag>, which the linearisation passes
        through (its hysteresis of 0.05 rad is not linear and stays out).
    """
    t = model.trim
    n = len(STATES)
    C = np.zeros((n + 2, n))
    C[:n] = np.eye(n)
    st, ct = math.sin(t.theta_rad), math.cos(t.theta_rad)
    C[n] = [st, -ct, 0.0, t.u_fps * ct + t.w_fps * st, 0.0]
    C[n + 1] = model.C[model.outputs.index("vt")]
    A, B, states = model.F, model.G, list(STATES)
    if elevator_lag_rad_s is not None:
        a = float(elevator_lag_rad_s)
        if not (math.isfinite(a) and a > 0.0):
            raise ConfigError(f"elevator_lag_rad_s = {elevator_lag_rad_s!r}; expected a finite "
                              f"number > 0 (rad/s)")
        A = np.block([[model.F, model.G[:, :1]], [np.zeros((1, n)), -a * np.ones((1, 1))]])
        B = np.zeros((n + 1, 2))
        B[:n, 1] = model.G[:, 1]
        B[n, 0] = a
        C = np.hstack([C, np.zeros((n + 2, 1))])
        states.append("elevator_actuator")
    return control.ss(A, B, C, np.zeros((n + 2, 2)), name="plant", states=states,
                      inputs=list(ACTUATORS), outputs=list(_PLANT_OUTPUTS))


def controller_system(law: LinearLaw) -> control.StateSpace:
    """The linear controller: inputs [u w q theta h hdot vt h_ref vt_ref], outputs
    [elevator_cmd throttle_cmd] (deviations from trim), states the integrators (and the
    airspeed derivative filter when its kd is not 0).
    """
    a, v = law.altitude, law.airspeed
    ny = len(_PLANT_OUTPUTS)
    ih, iv = ny, ny + 1                       # input columns of h_ref, vt_ref
    col = {name: i for i, name in enumerate(_PLANT_OUTPUTS)}
    nin = ny + 2
    # Errors as rows over the inputs: e_h = h_ref - h, de_h = -hdot, e_v = vt_ref - vt.
    e_h = np.zeros(nin); e_h[ih] = 1.0; e_h[col["h"]] = -1.0
    de_h = np.zeros(nin); de_h[col["hdot"]] = -1.0
    e_v = np.zeros(nin); e_v[iv] = 1.0; e_v[col["vt"]] = -1.0
    filt = v.kd != 0.0
    if filt and not law.airspeed_tau_d_s > 0.0:
        raise ConfigError(f"{law.controller} airspeed: kd = {v.kd!r} with tau_d = "
                          f"{law.airspeed_tau_d_s!r}; expected tau_d > 0 for a linear model")
    states = ["alt_integrator", "spd_integrator"] + (["spd_de_filter"] if filt else [])
    nx = len(states)
    Ac = np.zeros((nx, nx)); Bc = np.zeros((nx, nin))
    Bc[0] = a.ki * e_h
    Bc[1] = v.ki * e_v
    # Outer outputs o = [spd, alt] = Co xc + Do y.
    Co = np.zeros((2, nx)); Do = np.zeros((2, nin))
    Co[0, 1] = 1.0
    Do[0] = v.kp * e_v
    Co[1, 0] = 1.0
    Do[1] = a.kp * e_h + a.kd * de_h
    if filt:
        # de = s / (tau s + 1) e_v: z' = (e_v - z) / tau, de = (e_v - z) / tau.
        tau = law.airspeed_tau_d_s
        Ac[2, 2] = -1.0 / tau
        Bc[2] = e_v / tau
        Co[0, 2] = -v.kd / tau
        Do[0] += v.kd * e_v / tau
    if law.has_lqr:
        K, N = law.K, law.N
        S = np.zeros((4, 2))                 # x_ss - x_trim = S [du_ref, d_gamma]
        S[0] = [1.0, 0.0]
        S[1] = N[0]
        S[3] = N[1]
        Mo = N[2:] + K @ S                   # (2, 2): actuators per outer output
        Kx = np.zeros((2, nin))
        Kx[:, [col["u"], col["w"], col["q"], col["theta"]]] = K
        C = Mo @ Co
        D = Mo @ Do - Kx
    else:
        # elevator = -(nose-up altitude output); throttle = airspeed output.
        Mo = np.array([[0.0, -1.0], [1.0, 0.0]])
        C = Mo @ Co
        D = Mo @ Do
    return control.ss(Ac, Bc, C, D, name="ctrl", states=states,
                      inputs=list(_PLANT_OUTPUTS + _REFERENCES),
                      outputs=[f"{n}_cmd" for n in ACTUATORS])


def _interconnect(model: LongitudinalModel, law: LinearLaw, *, open_at: str | None,
                  elevator_lag_rad_s: float | None, held: tuple[str, ...] = ()):
    P = plant_system(model, elevator_lag_rad_s=elevator_lag_rad_s)
    Cs = controller_system(law)
    conns = [[f"ctrl.{y}", f"plant.{y}"] for y in _PLANT_OUTPUTS]
    for act in ACTUATORS:
        if act != open_at and act not in held:
            conns.append([f"plant.{act}", f"ctrl.{act}_cmd"])
    if open_at is None:
        inplist = [f"ctrl.{r}" for r in _REFERENCES]
        outlist = [f"plant.{y}" for y in _PLANT_OUTPUTS] + [f"ctrl.{a}_cmd" for a in ACTUATORS]
        inputs = list(_REFERENCES)
        outputs = list(_PLANT_OUTPUTS) + [f"{a}_cmd" for a in ACTUATORS]
    else:
        inplist = [f"plant.{open_at}"]
        outlist = [f"ctrl.{open_at}_cmd"]
        inputs, outputs = [open_at], [f"{open_at}_cmd"]
    states = list(P.state_labels) + list(Cs.state_labels)
    return control.interconnect([P, Cs], connections=conns, inplist=inplist, outlist=outlist,
                                inputs=inputs, outputs=outputs, states=states,
                                check_unused=False,
                                name="closed_loop" if open_at is None else f"T_{open_at}")


def closed_loop(model: LongitudinalModel, law: LinearLaw, *,
                elevator_lag_rad_s: float | None = None,
                held: tuple[str, ...] = ()) -> control.StateSpace:
    """The whole linear loop: inputs [h_ref vt_ref], outputs [u w q theta h hdot vt
    elevator_cmd throttle_cmd] (deviations from trim); states the plant's then the
    controller's.

    Parameters
    ----------
    elevator_lag_rad_s : float, optional
        As in `plant_system`.
    held : tuple of str
        Actuators held at trim (their loop left open, as a scenario's [[override]] does).
    """
    for act in held:
        if act not in ACTUATORS:
            raise ConfigError(f"held = {held!r}: {act!r} is not one of {', '.join(ACTUATORS)}")
    return _interconnect(model, law, open_at=None, elevator_lag_rad_s=elevator_lag_rad_s,
                         held=tuple(held))


def broken_loop(model: LongitudinalModel, law: LinearLaw, actuator: str, *,
                elevator_lag_rad_s: float | None = None) -> control.StateSpace:
    """L(s) broken at `actuator` with the other loop closed, negative-feedback convention.

    L = -(plant input `actuator` -> the controller's command for it): the loop closes as
    v = v_cmd, i.e. 1 + L = 0, so `control.feedback(L, 1)` has the closed loop's poles.
    An actuator lag (`elevator_lag_rad_s`, see `plant_system`) is on the plant's side.
    """
    if actuator not in ACTUATORS:
        raise ConfigError(f"actuator = {actuator!r}; expected one of {', '.join(ACTUATORS)}")
    return -_interconnect(model, law, open_at=actuator, elevator_lag_rad_s=elevator_lag_rad_s)


def loop_margins(L, *, epsw_rad_s: float = STATIC_BELOW_RAD_S,
                 w_max_rad_s: float = math.inf) -> LoopMargins:
    """Gain (dB), phase (deg) and delay (s) margins of a SISO loop L(s), 1 + L = 0.

    The crossings are python-control's (`stability_margins(L, returnall=True)`); of those
    inside (epsw_rad_s, w_max_rad_s) the reported gain margin is the one nearest to 0 dB
    and the phase margin the smallest in magnitude, as `stability_margins` picks them.

    Parameters
    ----------
    L : control.LTI
        The broken-loop transfer function (negative-feedback convention).
    epsw_rad_s : float
        Crossings below this frequency are taken as static gain (`stability_margins`'
        epsw): the loops here hold a free integrator, whose phase at s = 0 makes the
        polynomial method report spurious crossings at w = 0.
    w_max_rad_s : float
        Crossings above this frequency are dropped (`design_report` passes the frame's
        Nyquist frequency pi / dt): a lag that takes the phase to -180 deg only as w -> inf
        gives root-finding crossings near 1e9 rad/s with |L| ~ 1e-15.
    """
    gms, pms, sms, wpcs, wgcs, _ = (np.atleast_1d(np.asarray(v, dtype=float)) for v in
                                    control.stability_margins(L, returnall=True, epsw=epsw_rad_s))
    inside_g = (wpcs > epsw_rad_s) & (wpcs < w_max_rad_s) & (gms > 0)
    gms, wpcs = gms[inside_g], wpcs[inside_g]
    inside_p = (wgcs > epsw_rad_s) & (wgcs < w_max_rad_s)
    pms, wgcs = pms[inside_p], wgcs[inside_p]
    if gms.size:
        k = int(np.argmin(np.abs(np.log(gms))))
        gm_db, wpc = 20.0 * math.log10(gms[k]), float(wpcs[k])
    else:
        gm_db, wpc = math.inf, math.nan
    if pms.size:
        k = int(np.argmin(np.abs(pms)))
        pm, wgc = float(pms[k]), float(wgcs[k])
        dm = float(np.min(np.radians(pms) / wgcs))
    else:
        pm, wgc, dm = math.inf, math.nan, math.inf
    # python-control reports no stability margin when |1 + L| is least at an end of the
    # axis; a grid over the band gives it then (and bounds it always).
    w = np.logspace(math.log10(epsw_rad_s), math.log10(min(w_max_rad_s, 1e4)), 2000)
    sm = float(np.min(np.abs(1.0 + _siso_response(L, w))))
    if sms.size:
        sm = min(sm, float(np.min(sms)))
    return LoopMargins(gain_margin_db=gm_db, phase_margin_deg=pm, delay_margin_s=dm,
                       phase_crossover_rad_s=wpc, gain_crossover_rad_s=wgc, stability_margin=sm)


def _siso_response(L, w_rad_s: np.ndarray) -> np.ndarray:
    """L(jw) of a SISO state space on a frequency grid: python-control's evaluation
    (``solve(jw I - A, B)``, then ``C x + D``) done for the whole grid in one batched solve,
    the same bits (tests/test_design.py) at a seventh of the time; python-control's own
    where a point is a pole.

    jw I - A is written directly: 0.0 - A everywhere (an imaginary part of +0.0) and w on
    the diagonal's imaginary part, which is what the product jw x I (its parts 0, w or +0.0,
    all exact) less A gives, element for element, for finite w > 0, without the 2000
    complex products and the temporary; any other grid is python-control's own evaluation."""
    if not isinstance(L, control.StateSpace) or L.nstates < 2 \
            or not np.all((w_rad_s > 0) & np.isfinite(w_rad_s)):
        return np.asarray(L(1j * w_rad_s)).ravel()
    A, B, C, D = (np.asarray(M) for M in (L.A, L.B, L.C, L.D))
    n, k = A.shape[0], w_rad_s.shape[0]
    M = np.empty((k, n, n), dtype=complex)
    M[:] = 0.0 - A
    M.reshape(k, n * n)[:, ::n + 1].imag = w_rad_s[:, None]
    try:
        X = np.linalg.solve(M, np.broadcast_to(B, (k,) + B.shape))
    except np.linalg.LinAlgError:
        return np.asarray(L(1j * w_rad_s)).ravel()
    return (C @ X + D)[:, 0, 0]


def _participation(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues and participation factors P[k, i] = |W_ik V_ki|, columns summing to 1."""
    lam, V = np.linalg.eig(A)
    W = np.linalg.inv(V)
    P = np.abs(V * W.T)
    return lam, P / P.sum(axis=0, keepdims=True)


def closed_loop_modes(A: np.ndarray, states: tuple[str, ...]) -> dict[str, ClosedLoopMode]:
    """Name the modes of a closed-loop A by their participation (see the module docstring).

    Parameters
    ----------
    A : (n, n) array_like
        Closed-loop state matrix; its first states include "w" and "q".
    states : tuple of str
        The names of its n states.
    """
    A = np.asarray(A, dtype=float)
    lam, P = _participation(A)
    iw, iq, ith = states.index("w"), states.index("q"), states.index("theta")
    sp_share = P[iw] + P[iq]
    sp_like = sp_share > 1.0 - sp_share - P[ith]
    dom = [states[int(np.argmax(P[:, i]))] for i in range(lam.size)]
    upper = [i for i in range(lam.size) if lam[i].imag > 1e-9]
    real = [i for i in range(lam.size) if abs(lam[i].imag) <= 1e-9]
    modes: dict[str, ClosedLoopMode] = {}
    used: set[int] = set()
    cand = [i for i in upper if sp_like[i]]
    if cand:
        i = max(cand, key=lambda j: abs(lam[j]))
        modes["short_period"] = _pair_mode("short_period", lam[i], dom[i])
        used.add(i)
    else:
        rc = sorted((i for i in real if sp_like[i]), key=lambda j: -abs(lam[j]))
        if len(rc) >= 2:
            l1, l2 = lam[rc[0]].real, lam[rc[1]].real
            wn = math.sqrt(abs(l1 * l2))
            modes["short_period"] = ClosedLoopMode(
                name="short_period", eigenvalues=(complex(l1), complex(l2)), wn_rad_s=wn,
                zeta=-(l1 + l2) / (2 * wn), dominant=dom[rc[0]])
            used.update(rc[:2])
    rest = [i for i in upper + real if i not in used]
    counts: dict[str, int] = {}
    for i in sorted(rest, key=lambda j: -abs(lam[j])):
        kind = "oscillatory" if lam[i].imag > 1e-9 else "real"
        base = f"{kind}_{dom[i]}"
        counts[base] = counts.get(base, 0) + 1
        name = base if counts[base] == 1 else f"{base}_{counts[base]}"
        modes[name] = (_pair_mode(name, lam[i], dom[i]) if kind == "oscillatory"
                       else _real_mode(name, lam[i].real, dom[i]))
    return modes


def _pair_mode(name: str, ev: complex, dominant: str) -> ClosedLoopMode:
    wn = abs(ev)
    return ClosedLoopMode(name=name, eigenvalues=(complex(ev),), wn_rad_s=float(wn),
                          zeta=float(-ev.real / wn), dominant=dominant)


def _real_mode(name: str, ev: float, dominant: str) -> ClosedLoopMode:
    wn = abs(ev)
    return ClosedLoopMode(name=name, eigenvalues=(complex(ev),), wn_rad_s=float(wn),
                          zeta=float(-math.copysign(1.0, ev)) if wn > 0 else 0.0,
                          dominant=dominant)


def check_linearisable(controller: str) -> None:
    """Raise ConfigError unless `controller` names an autopilot with a linear law here."""
    if controller == "jsbsim-ap":
        raise ConfigError("controller 'jsbsim-ap': JSBSim's stock altitude hold is XML inside "
                          "JSBSim and cannot be linearised here; expected one of "
                          f"{', '.join(LINEARISABLE)}")
    if controller not in LINEARISABLE:
        raise ConfigError(f"controller {controller!r}: expected one of {', '.join(LINEARISABLE)}")


def design_report(profile: AircraftProfile, model: LongitudinalModel, controller, *,
                  dt: float, elevator_lag_rad_s: float | None = None) -> DesignReport:
    """The design figures of `controller` (a name, or an autopilot from `build_autopilot`)
    on the trimmed `model`, built with frame period `dt` (s).

    Crossings above the frame's Nyquist frequency pi / dt are not margins of a loop sampled
    at dt (`loop_margins`). `elevator_lag_rad_s` adds an elevator actuator (`plant_system`).

    Raises
    ------
    ConfigError
        For an unknown controller or one without a linear law (jsbsim-ap).
    """
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ConfigError(f"dt = {dt!r}; expected a frame period > 0 (s)")
    if isinstance(controller, str):
        check_linearisable(controller)
        ap = build_autopilot(controller, profile, model, dt=dt)
    else:
        ap = controller
    law = linear_law(ap)
    # Every run logs its design report (design.json); a campaign's runs at one operating point
    # share one model object (autopilot.plant.cache), so the analysis is remembered on it,
    # keyed by everything it depends on: the law's exact gains (not its name: fpid-lqr's law
    # at zero error is pid-lqr's, bit for bit, and its analysis is the same computation on
    # the same numbers), dt, the lag. The model is one aircraft's.
    memo = getattr(model, "_cache", None)
    key = None
    if isinstance(memo, dict):
        key = ("design_analysis", repr(law.altitude), repr(law.airspeed),
               float(law.airspeed_tau_d_s).hex(), None if law.K is None else law.K.tobytes(),
               None if law.N is None else law.N.tobytes(), float(dt).hex(),
               elevator_lag_rad_s)
    analysis = memo.get(key) if key is not None else None
    if analysis is None:
        analysis = _analyse(model, law, dt=dt, elevator_lag_rad_s=elevator_lag_rad_s)
        if key is not None:
            memo[key] = analysis
    states, lam, modes, margins = analysis
    t = model.trim
    return DesignReport(controller=law.controller, aircraft=profile.name,
                        altitude_ft=float(t.altitude_ft), airspeed_kts=float(t.airspeed_kts),
                        law=law, states=states, closed_loop_eigenvalues=lam.copy(),
                        modes=dict(modes), margins=dict(margins),
                        elevator_lag_rad_s=elevator_lag_rad_s)


def _analyse(model: LongitudinalModel, law: LinearLaw, *, dt: float,
             elevator_lag_rad_s: float | None) -> tuple:
    """`design_report`'s figures of `law` on `model`: the closed loop's states, eigenvalues
    (by decreasing |l|), modes and each actuator's margins."""
    T = closed_loop(model, law, elevator_lag_rad_s=elevator_lag_rad_s)
    states = tuple(T.state_labels)
    lam = np.linalg.eigvals(T.A)
    lam = lam[np.lexsort((lam.imag, -np.abs(lam)))]
    modes = closed_loop_modes(T.A, states)
    w_max = math.pi / dt
    margins = {act: loop_margins(broken_loop(model, law, act, elevator_lag_rad_s=elevator_lag_rad_s),
                                 w_max_rad_s=w_max) for act in ACTUATORS}
    lam.flags.writeable = False
    return states, lam, modes, margins
