"""The autopilots a scenario can fly: the paper's dual fpid-lqr (Fig. 6) and its baselines.

Structure of fpid-lqr (written down in the README):

    outer  altitude fuzzy-PID:  e_h = h_ref - h,   de_h = -h'        ->  flight-path angle
                                                                         reference d_gamma (rad)
    outer  airspeed fuzzy-PID:  e_v = vt_dem - vt, de_v filtered      ->  forward-speed reference
                                                                         offset du_ref (ft/s)
                        vt_dem: vt_ref reached at a limited rate (rate_limit in the profile)
    inner  LQR:  [elevator, throttle] = trim + u_ss - K ([u w q theta] - x_ss)

where (x_ss, u_ss) is the equilibrium of the linear [u w q theta] model (u' = w' = q' = 0)
with forward speed u_trim + du_ref and flight-path angle gamma_trim + d_gamma, linearised
gamma = theta - alpha: x_ss = [u_trim + du_ref, w_trim + dw, 0, theta_trim + dtheta], all four
unknowns (dw, dtheta, d_elevator, d_throttle) = N [du_ref, d_gamma] from one 4x4 solve at
start-up (the classic reference feedforward N of LQR tracking). Without it the LQR would track
a reference that is not an equilibrium with a standing error, a speed change would tilt the
flight path, and the outer integrators would have to soak both up.

The LQR stabilises the short period and damps the phugoid about trim and tracks the state
reference; the fuzzy-PIDs' integrators give zero steady-state error in altitude and
airspeed. Altitude acts through the elevator channel (the flight path), airspeed through
the throttle channel (forward speed; the LQR's throttle row carries it). The outer
integrators freeze in the direction that would push a saturated actuator further.

Baselines: pid-lqr (same structure, fixed gains K0), fpid (the paper's comparison: fuzzy-PID
straight to the elevator and the throttle, no LQR), pid (fpid with fixed gains), jsbsim-ap
(the c172x's stock altitude hold with a PI throttle for airspeed).
"""

from __future__ import annotations

import math

import numpy as np

from autopilot.controllers import fast
from autopilot.controllers.fuzzy import default_surface
from autopilot.controllers.fuzzy_pid import FuzzyPID
from autopilot.controllers.lqr import LQRDesign, design_inner_loop
from autopilot.controllers.pid import PID, PIDGains
from autopilot.errors import ConfigError
from autopilot.plant.linearise import LongitudinalModel
from autopilot.profile import AircraftProfile, LoopGains

__all__ = ["build_autopilot", "DualLQRFuzzyPID", "DirectFuzzyPID", "JSBSimAltitudeHold",
           "GAIN_FIELDS"]

GAIN_FIELDS = ("alt_kp", "alt_ki", "alt_kd", "spd_kp", "spd_ki", "spd_kd")


def _loop(g: LoopGains, *, fuzzy: bool, dt: float, name: str, tau_d: float = 0.0) -> PID:
    k0 = PIDGains(g.kp, g.ki, g.kd)
    if fuzzy:
        return FuzzyPID(k0=k0, s=PIDGains(g.kp_span, g.ki_span, g.kd_span), e_scale=g.e_scale,
                        de_scale=g.de_scale, dt=dt, u_min=g.out_min, u_max=g.out_max,
                        tau_d=tau_d, name=name)
    return PID(gains=k0, dt=dt, u_min=g.out_min, u_max=g.out_max, tau_d=tau_d, name=name)


class _Base:
    """An autopilot: step(u, w, q, theta, h, vt, h_ref, vt_ref) -> (elevator, throttle,
    alt_kp, alt_ki, alt_kd, spd_kp, spd_ki, spd_kd) every frame.

    `step` is the compiled kernel (autopilot.controllers.fast); `step_reference` is the same
    law on the Python PID objects `alt` and `spd`, the reference it is tested against.
    """

    name = ""
    alt: PID
    spd: PID
    _kernel = None

    def gains(self) -> tuple[float, float, float, float, float, float]:
        a, s = self.alt, self.spd
        return (a.kp, a.ki, a.kd, s.kp, s.ki, s.kd)

    def _compile(self, extra_params: list[float], extra_state: list[float]) -> None:
        surf = default_surface()
        self._tab = np.ascontiguousarray(surf.values.reshape(surf.n * surf.n, 3))
        self._grid_n = surf.n
        self._inv_h = surf._inv_h
        pa = fast.loop_params(self.alt) + fast.loop_params(self.spd) + extra_params
        st = [0.0] * (2 * fast.LOOP_STATE) + extra_state
        for o, pid in ((0, self.alt), (fast.LOOP_STATE, self.spd)):
            st[o + 4], st[o + 5], st[o + 6] = pid.kp, pid.ki, pid.kd
        self._pa = np.array(pa, dtype=float)
        self._st = np.array(st, dtype=float)

    def step(self, u, w, q, theta, h, vt, h_ref, vt_ref):
        return self._kernel(self._st, self._pa, self._tab, self._grid_n, self._inv_h, u, w, q, theta,
                            h, vt, h_ref, vt_ref)


class DualLQRFuzzyPID(_Base):
    """fpid-lqr (fuzzy=True) and pid-lqr (fuzzy=False): see the module docstring."""

    def __init__(self, profile: AircraftProfile, model: LongitudinalModel, *, dt: float,
                 fuzzy: bool = True) -> None:
        self.name = "fpid-lqr" if fuzzy else "pid-lqr"
        g = profile.loops["fpid_lqr"]
        self.alt = _loop(g["altitude"], fuzzy=fuzzy, dt=dt, name=f"{self.name} altitude")
        self.spd = _loop(g["airspeed"], fuzzy=fuzzy, dt=dt, name=f"{self.name} airspeed", tau_d=0.5)
        self._dem_step = g["airspeed"].rate_limit * dt
        self._vt_dem = model.trim.vt_fps
        self.design: LQRDesign = _design(profile, model)
        t = model.trim
        self.u0, self.w0, self.th0 = t.u_fps, t.w_fps, t.theta_rad
        self.thr0 = t.throttle
        lo, hi = profile.elevator_limits
        # The FCS sums command and pitch trim and clips the sum: limit the command to match.
        self.el_min, self.el_max = lo - t.elevator, hi - t.elevator
        self.thr_min, self.thr_max = profile.throttle_limits
        K = self.design.K
        self._k = [float(v) for v in K.ravel()]
        # Reference feedforward: [dw, dtheta, d_elevator, d_throttle] = N [du_ref, d_gamma].
        F, G = model.F[:4, :4], model.G[:4, :]
        vt2 = t.u_fps ** 2 + t.w_fps ** 2
        L = np.zeros((4, 4))
        L[:3] = np.column_stack([F[:3, 1], F[:3, 3], G[:3, :]])
        L[3] = [-t.u_fps / vt2, 1.0, 0.0, 0.0]          # dtheta - dalpha = d_gamma
        rhs = np.zeros((4, 2))
        rhs[:3, 0] = -F[:3, 0]
        rhs[3] = [-t.w_fps / vt2, 1.0]
        self.N = np.linalg.solve(L, rhs)
        self._n = [float(v) for v in self.N.ravel()]
        # Sign of d(actuator)/d(outer output), for the anti-windup hold direction.
        n_ = self.N
        d_el_d_gamma = n_[2, 1] + K[0, 1] * n_[0, 1] + K[0, 3] * n_[1, 1]
        d_thr_d_u = n_[3, 0] + K[1, 0] + K[1, 1] * n_[0, 0] + K[1, 3] * n_[1, 0]
        self._alt_sign = 1 if d_el_d_gamma > 0 else -1
        self._spd_sign = 1 if d_thr_d_u > 0 else -1
        self._kernel = fast.dual_step
        self._compile(self._k + self._n + [self.u0, self.w0, self.th0, self.thr0, self.el_min,
                                           self.el_max, self.thr_min, self.thr_max,
                                           float(self._alt_sign), float(self._spd_sign),
                                           self._dem_step],
                      [self._vt_dem, 0.0, 0.0])
        self._el_sat = 0
        self._thr_sat = 0

    def step_reference(self, u: float, w: float, q: float, theta: float, h: float, vt: float,
                       h_ref: float, vt_ref: float) -> tuple[float, ...]:
        """One frame: state (absolute) and references in, elevator (about trim), throttle
        and the six gains out."""
        hdot = u * math.sin(theta) - w * math.cos(theta)
        dga = self.alt.step(h_ref - h, de=-hdot, hold=self._alt_sign * self._el_sat)
        # The airspeed demand moves toward the reference at a limited rate (TECS limits its
        # demands the same way): a stepped demand would make the LQR dive for speed.
        vr = self._vt_dem
        step = self._dem_step
        if vt_ref > vr + step:
            vr += step
        elif vt_ref < vr - step:
            vr -= step
        else:
            vr = vt_ref
        self._vt_dem = vr
        du = self.spd.step(vr - vt, hold=self._spd_sign * self._thr_sat)
        k = self._k
        nn = self._n
        x0 = u - self.u0 - du
        x1 = w - self.w0 - (nn[0] * du + nn[1] * dga)
        x3 = theta - self.th0 - (nn[2] * du + nn[3] * dga)
        el = nn[4] * du + nn[5] * dga - (k[0] * x0 + k[1] * x1 + k[2] * q + k[3] * x3)
        thr = self.thr0 + nn[6] * du + nn[7] * dga - (k[4] * x0 + k[5] * x1 + k[6] * q + k[7] * x3)
        if el > self.el_max:
            el, self._el_sat = self.el_max, 1
        elif el < self.el_min:
            el, self._el_sat = self.el_min, -1
        else:
            self._el_sat = 0
        if thr > self.thr_max:
            thr, self._thr_sat = self.thr_max, 1
        elif thr < self.thr_min:
            thr, self._thr_sat = self.thr_min, -1
        else:
            self._thr_sat = 0
        return (el, thr) + self.gains()


class DirectFuzzyPID(_Base):
    """fpid (fuzzy=True) and pid (fuzzy=False): the outer loops straight to the actuators."""

    def __init__(self, profile: AircraftProfile, model: LongitudinalModel, *, dt: float,
                 fuzzy: bool = True) -> None:
        self.name = "fpid" if fuzzy else "pid"
        g = profile.loops["fpid"]
        self.alt = _loop(g["altitude"], fuzzy=fuzzy, dt=dt, name=f"{self.name} altitude")
        self.spd = _loop(g["airspeed"], fuzzy=fuzzy, dt=dt, name=f"{self.name} airspeed", tau_d=0.5)
        t = model.trim
        self.thr0 = t.throttle
        lo, hi = profile.elevator_limits
        self.el_min, self.el_max = lo - t.elevator, hi - t.elevator
        self.thr_min, self.thr_max = profile.throttle_limits
        self._kernel = fast.direct_step
        self._compile([self.thr0, self.el_min, self.el_max, self.thr_min, self.thr_max], [])

    def step_reference(self, u, w, q, theta, h, vt, h_ref, vt_ref):
        hdot = u * math.sin(theta) - w * math.cos(theta)
        # The altitude loop's output is nose-up elevator, the negative of JSBSim's command.
        el = -self.alt.step(h_ref - h, de=-hdot)
        thr = self.thr0 + self.spd.step(vt_ref - vt)
        el = min(max(el, self.el_min), self.el_max)
        thr = min(max(thr, self.thr_min), self.thr_max)
        return (el, thr) + self.gains()


class JSBSimAltitudeHold(_Base):
    """jsbsim-ap: the c172x's own ap/altitude_hold flies the elevator; a PI flies the throttle.

    The stock altitude hold writes ap/elevator_cmd, summed in the FCS with our elevator
    command (kept at zero) and the pitch trim; the loop reads it back for the log.
    """

    name = "jsbsim-ap"
    PROPERTIES = ("ap/altitude_hold", "ap/altitude_setpoint", "ap/elevator_cmd")

    def __init__(self, profile: AircraftProfile, model: LongitudinalModel, *, dt: float) -> None:
        if "jsbsim_ap" not in profile.loops:
            raise ConfigError(f"{profile.path}: jsbsim-ap needs a [jsbsim_ap.airspeed] table")
        self.spd = _loop(profile.loops["jsbsim_ap"]["airspeed"], fuzzy=False, dt=dt,
                         name="jsbsim-ap airspeed", tau_d=0.5)
        self.alt = PID(gains=PIDGains(0.0, 0.0, 0.0), dt=dt, name="jsbsim-ap altitude (stock)")
        self.thr0 = model.trim.throttle
        self.thr_min, self.thr_max = profile.throttle_limits
        self.fdm = None

    def attach(self, fdm) -> None:
        self.fdm = fdm
        # The stock hold compares its setpoint with position/h-agl-ft: convert from MSL.
        self.terrain_ft = fdm["position/h-sl-ft"] - fdm["position/h-agl-ft"]
        fdm["ap/altitude_hold"] = 1.0

    def step(self, u, w, q, theta, h, vt, h_ref, vt_ref):
        self.fdm["ap/altitude_setpoint"] = h_ref - self.terrain_ft
        thr = self.thr0 + self.spd.step(vt_ref - vt)
        return (0.0, min(max(thr, self.thr_min), self.thr_max)) + self.gains()

    step_reference = step


def _design(profile, model) -> LQRDesign:
    """The LQR of the profile's weights; a Riccati solve that fails names the profile and weights."""
    import warnings

    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore")   # the failure is said once, below
            return design_inner_loop(model, profile.lqr_q, profile.lqr_r)
    except Exception as exc:   # control/slycot/scipy raise their own types (ValueError, LinAlgError)
        why = " ".join(str(exc).split()) or type(exc).__name__
        raise ConfigError(f"{profile.path}: lqr.q = {list(profile.lqr_q)!r}, lqr.r = "
                          f"{list(profile.lqr_r)!r}: the LQR cannot be designed with these weights "
                          f"at this trim ({why}); expected weights that give a stabilising "
                          "solution (q >= 0 with the states observable through it, r > 0)") from None


def build_autopilot(name: str, profile: AircraftProfile, model: LongitudinalModel, *, dt: float):
    """The autopilot called `name` for this profile and linearised model."""
    if name == "fpid-lqr":
        return DualLQRFuzzyPID(profile, model, dt=dt, fuzzy=True)
    if name == "pid-lqr":
        return DualLQRFuzzyPID(profile, model, dt=dt, fuzzy=False)
    if name == "fpid":
        return DirectFuzzyPID(profile, model, dt=dt, fuzzy=True)
    if name == "pid":
        return DirectFuzzyPID(profile, model, dt=dt, fuzzy=False)
    if name == "jsbsim-ap":
        if profile.model != "c172x":
            raise ConfigError(f"controller 'jsbsim-ap': JSBSim's stock altitude hold exists only "
                              f"on the c172x, not on {profile.name!r}")
        return JSBSimAltitudeHold(profile, model, dt=dt)
    if name == "tecs":
        from autopilot.controllers.tecs import TECS
        return TECS(profile, model, dt=dt)
    if name == "cascade-pid":
        from autopilot.controllers.cascade import CascadePID
        return CascadePID(profile, model, dt=dt)
    raise ConfigError(f"controller {name!r}: expected one of fpid-lqr, pid-lqr, fpid, pid, jsbsim-ap, "
                      f"tecs, cascade-pid")
