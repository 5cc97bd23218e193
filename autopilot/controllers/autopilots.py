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

import functools

import numpy as np

from autopilot.controllers import fast
from autopilot.controllers.fuzzy import FuzzySurface, config_surface
from autopilot.controllers.fuzzy_pid import FuzzyPID
from autopilot.controllers.lqr import LQRDesign, design_inner_loop
from autopilot.controllers.pid import PID, PIDGains
from autopilot.errors import ConfigError
from autopilot.plant.linearise import LongitudinalModel
from autopilot.profile import AircraftProfile, LoopGains
from autopilot.plant import properties as jp

__all__ = ["build_autopilot", "DualLQRFuzzyPID", "DirectFuzzyPID", "JSBSimAltitudeHold",
           "GAIN_FIELDS", "profile_surface"]

GAIN_FIELDS = ("alt_kp", "alt_ki", "alt_kd", "spd_kp", "spd_ki", "spd_kd")


def _loop(g: LoopGains, *, fuzzy: bool, dt: float, name: str,
          surface: FuzzySurface | None = None) -> PID:
    k0 = PIDGains(g.kp, g.ki, g.kd)
    if fuzzy:
        return FuzzyPID(k0=k0, s=PIDGains(g.kp_span, g.ki_span, g.kd_span), e_scale=g.e_scale,
                        de_scale=g.de_scale, dt=dt, u_min=g.out_min, u_max=g.out_max,
                        tau_d=g.tau_d_s, surface=surface, name=name)
    return PID(gains=k0, dt=dt, u_min=g.out_min, u_max=g.out_max, tau_d=g.tau_d_s, name=name)


def _surface_table(loops) -> tuple[np.ndarray, list[int]]:
    """The surfaces the loops hold, stacked (each once), and the row each loop's starts at."""
    surfaces: list[FuzzySurface] = []
    rows = []
    for pid in loops:
        surface = getattr(pid, "surface", None)
        if surface is None:
            rows.append(0)
            continue
        k = next((k for k, s in enumerate(surfaces) if s is surface), len(surfaces))
        if k == len(surfaces):
            surfaces.append(surface)
        rows.append(sum(s.n * s.n for s in surfaces[:k]))
    if not surfaces:
        return fast.NO_SURFACE, rows
    if len(surfaces) == 1:
        return surfaces[0].table, rows
    tab = np.concatenate([s.table for s in surfaces])
    tab.flags.writeable = False
    return tab, rows


class _Base:
    """An autopilot: step(u, w, q, theta, h, vt, h_ref, vt_ref) -> (elevator, throttle,
    alt_kp, alt_ki, alt_kd, spd_kp, spd_ki, spd_kd) every frame.

    `step` is the compiled kernel of autopilot.controllers.fast over the arrays ``_st`` and
    ``_pa``; the loops `alt` and `spd` hold views of them (``alt.integrator``, `gains` read
    the one store). `step_reference` is the same kernel as plain Python (`fast.reference`).
    """

    name = ""
    alt: PID
    spd: PID
    _kernel = None

    def gains(self) -> tuple[float, float, float, float, float, float]:
        """The six gains of the last step: altitude kp ki kd, airspeed kp ki kd."""
        a, s = self.alt, self.spd
        return (a.kp, a.ki, a.kd, s.kp, s.ki, s.kd)

    def _compile(self, kernel, n_params: int, n_state: int) -> None:
        """Lay the loops and this autopilot's slots out in one state and one parameter array,
        with the fuzzy surfaces the loops hold."""
        self._kernel = kernel
        self._tab, rows = _surface_table((self.alt, self.spd))
        self._pa = np.zeros(n_params)
        self._st = np.zeros(n_state)
        for pid, p, o, row in ((self.alt, fast.ALT_P, fast.ALT_S, rows[0]),
                               (self.spd, fast.SPD_P, fast.SPD_S, rows[1])):
            pid._bind(self._st[o:o + fast.LOOP_STATE], self._pa[p:p + fast.LOOP_PARAMS],
                      self._tab)
            pid._pa[fast.TAB_ROW] = float(row)

    def step(self, u, w, q, theta, h, vt, h_ref, vt_ref, hdot_ref=0.0):
        return self._kernel(self._st, self._pa, self._tab, u, w, q, theta, h, vt, h_ref, vt_ref,
                            hdot_ref)

    def step_reference(self, u, w, q, theta, h, vt, h_ref, vt_ref, hdot_ref=0.0):
        """`step` as plain Python, the same source, on the same state."""
        return fast.reference(self._kernel)(self._st, self._pa, self._tab, u, w, q, theta, h,
                                            vt, h_ref, vt_ref, hdot_ref)


def _feedforward(model: LongitudinalModel) -> np.ndarray:
    """N: [dw, dtheta, d_elevator, d_throttle] = N [du_ref, d_gamma], the equilibrium of the
    linear [u w q theta] model at a forward-speed and flight-path offset (4 x 2)."""
    t = model.trim
    F, G = model.F[:4, :4], model.G[:4, :]
    vt2 = t.u_fps ** 2 + t.w_fps ** 2
    L = np.zeros((4, 4))
    L[:3] = np.column_stack([F[:3, 1], F[:3, 3], G[:3, :]])
    L[3] = [-t.u_fps / vt2, 1.0, 0.0, 0.0]          # dtheta - dalpha = d_gamma
    rhs = np.zeros((4, 2))
    rhs[:3, 0] = -F[:3, 0]
    rhs[3] = [-t.w_fps / vt2, 1.0]
    return np.linalg.solve(L, rhs)


class DualLQRFuzzyPID(_Base):
    """fpid-lqr (fuzzy=True) and pid-lqr (fuzzy=False): see the module docstring.

    ``surface``: the fuzzy surface of both loops (default: Table 3's, `default_surface`;
    `build_autopilot` passes the profile's [fuzzy] one).
    """

    #: Bumpless engagement (controllers/engage.py): the outer integrators carry the steady
    #: flight-path and forward-speed offsets, so they carry the steady commands.
    ENGAGE_SLOTS = (fast.ALT_S + fast.INTEG, fast.SPD_S + fast.INTEG)
    #: The command limits engage may lift while it solves (when one binds at the start).
    ENGAGE_LIMITS = ((fast.D_EL_MIN, fast.D_EL_MAX), (fast.D_THR_MIN, fast.D_THR_MAX))

    def __init__(self, profile: AircraftProfile, model: LongitudinalModel, *, dt: float,
                 fuzzy: bool = True, surface: FuzzySurface | None = None) -> None:
        self.name = "fpid-lqr" if fuzzy else "pid-lqr"
        g = profile.loops["fpid_lqr"]
        self.alt = _loop(g["altitude"], fuzzy=fuzzy, dt=dt, name=f"{self.name} altitude",
                         surface=surface)
        self.spd = _loop(g["airspeed"], fuzzy=fuzzy, dt=dt, name=f"{self.name} airspeed",
                         surface=surface)
        self.design: LQRDesign = _design(profile, model)
        t = model.trim
        self.u0, self.w0, self.th0 = t.u_fps, t.w_fps, t.theta_rad
        self.thr0 = t.throttle
        self.design_trim_elevator = t.elevator
        self.gain_schedule = None
        lo, hi = profile.elevator_limits
        # The FCS sums command and pitch trim and clips the sum: limit the command to match.
        self.el_min, self.el_max = lo - t.elevator, hi - t.elevator
        self.thr_min, self.thr_max = profile.throttle_limits
        K = self.design.K
        self.N = N = _feedforward(model)
        # Sign of d(actuator)/d(outer output), for the anti-windup hold direction.
        d_el_d_gamma = N[2, 1] + K[0, 1] * N[0, 1] + K[0, 3] * N[1, 1]
        d_thr_d_u = N[3, 0] + K[1, 0] + K[1, 1] * N[0, 0] + K[1, 3] * N[1, 0]
        self._compile(fast.dual_step, fast.DUAL_PARAMS, fast.DUAL_STATE)
        pa = self._pa
        pa[fast.D_K:fast.D_K + 8] = K.ravel()
        pa[fast.D_N:fast.D_N + 8] = N.ravel()
        pa[fast.D_U0], pa[fast.D_W0], pa[fast.D_TH0], pa[fast.D_THR0] = (
            self.u0, self.w0, self.th0, self.thr0)
        pa[fast.D_EL_MIN], pa[fast.D_EL_MAX] = self.el_min, self.el_max
        pa[fast.D_THR_MIN], pa[fast.D_THR_MAX] = self.thr_min, self.thr_max
        pa[fast.D_ALT_SIGN] = 1.0 if d_el_d_gamma > 0 else -1.0
        pa[fast.D_SPD_SIGN] = 1.0 if d_thr_d_u > 0 else -1.0
        pa[fast.D_DEM_STEP] = g["airspeed"].rate_limit * dt
        self._st[fast.D_VT_DEM] = t.vt_fps

    def use_schedule(self, sched) -> None:
        """Fly with a gain schedule (autopilot.controllers.schedule.GainSchedule): `schedule`
        then writes K, N and the trim references of the flight condition into the slots.

        The scheduled elevator trim is taken about this design's pitch trim, which the run
        keeps. `schedule` becomes the compiled kernel bound to this autopilot's arrays (a
        call costs what numba's dispatch of two floats does).
        """
        self.gain_schedule = sched
        tab = np.array(sched.table, dtype=np.float64)
        tab[:, -1] -= self.design_trim_elevator
        tab.setflags(write=False)
        v, h = sched.kcas, sched.altitude_ft
        pa = self._pa
        pa[fast.D_S_V0], pa[fast.D_S_NV] = v[0], len(v)
        pa[fast.D_S_INV_DV] = (len(v) - 1) / (v[-1] - v[0]) if len(v) > 1 else 0.0
        pa[fast.D_S_H0], pa[fast.D_S_NH] = h[0], len(h)
        pa[fast.D_S_INV_DH] = (len(h) - 1) / (h[-1] - h[0]) if len(h) > 1 else 0.0
        self._sched_table = tab
        self.schedule = functools.partial(fast.schedule_step, pa, tab)

    def schedule(self, vc_kts: float, h_ft: float) -> None:
        """Interpolate the gain schedule at this calibrated airspeed and altitude (after
        `use_schedule`, which replaces this method by the bound kernel)."""
        raise ConfigError(f"{self.name}: no gain schedule to interpolate (use_schedule first)")

    def schedule_reference(self, vc_kts: float, h_ft: float) -> None:
        """`schedule` as plain Python, the same source, on the same slots."""
        fast.reference(fast.schedule_step)(self._pa, self._sched_table, vc_kts, h_ft)

    def start_at(self, vt_fps: float) -> None:
        """Engage at another airspeed than the design trim's: the demand starts from it."""
        self._st[fast.D_VT_DEM] = vt_fps

    @property
    def vt_demand_fps(self) -> float:
        """The rate-limited airspeed demand of the last step, ft/s TAS."""
        return float(self._st[fast.D_VT_DEM])


class DirectFuzzyPID(_Base):
    """fpid (fuzzy=True) and pid (fuzzy=False): the outer loops straight to the actuators."""

    #: The altitude integrator carries the steady elevator, the airspeed one the throttle.
    ENGAGE_SLOTS = (fast.ALT_S + fast.INTEG, fast.SPD_S + fast.INTEG)
    ENGAGE_LIMITS = ((fast.F_EL_MIN, fast.F_EL_MAX), (fast.F_THR_MIN, fast.F_THR_MAX))

    def __init__(self, profile: AircraftProfile, model: LongitudinalModel, *, dt: float,
                 fuzzy: bool = True, surface: FuzzySurface | None = None) -> None:
        self.name = "fpid" if fuzzy else "pid"
        g = profile.loops["fpid"]
        self.alt = _loop(g["altitude"], fuzzy=fuzzy, dt=dt, name=f"{self.name} altitude",
                         surface=surface)
        self.spd = _loop(g["airspeed"], fuzzy=fuzzy, dt=dt, name=f"{self.name} airspeed",
                         surface=surface)
        t = model.trim
        self.thr0 = t.throttle
        lo, hi = profile.elevator_limits
        self.el_min, self.el_max = lo - t.elevator, hi - t.elevator
        self.thr_min, self.thr_max = profile.throttle_limits
        self._compile(fast.direct_step, fast.DIRECT_PARAMS, fast.DIRECT_STATE)
        pa = self._pa
        pa[fast.F_THR0], pa[fast.F_EL_MIN], pa[fast.F_EL_MAX] = self.thr0, self.el_min, self.el_max
        pa[fast.F_THR_MIN], pa[fast.F_THR_MAX] = self.thr_min, self.thr_max


class JSBSimAltitudeHold(_Base):
    """jsbsim-ap: the c172x's own ap/altitude_hold flies the elevator; a PI flies the throttle.

    The stock altitude hold writes ap/elevator_cmd, summed in the FCS with our elevator
    command (kept at zero) and the pitch trim; the loop reads it back for the log.
    """

    #: Only the throttle PI's integrator: the stock hold's own state lives in JSBSim's XML.
    ENGAGE_SLOTS = (fast.SPD_S + fast.INTEG,)
    ENGAGE_OUTPUTS = (1,)

    name = "jsbsim-ap"
    PROPERTIES = (jp.AP_ALTITUDE_HOLD, jp.AP_ALTITUDE_SETPOINT, jp.AP_ELEVATOR_CMD)

    def __init__(self, profile: AircraftProfile, model: LongitudinalModel, *, dt: float) -> None:
        if "jsbsim_ap" not in profile.loops:
            raise ConfigError(f"{profile.path}: jsbsim-ap needs a [jsbsim_ap.airspeed] table")
        self.spd = _loop(profile.loops["jsbsim_ap"]["airspeed"], fuzzy=False, dt=dt,
                         name="jsbsim-ap airspeed")
        self.alt = PID(gains=PIDGains(0.0, 0.0, 0.0), dt=dt, name="jsbsim-ap altitude (stock)")
        self.thr0 = model.trim.throttle
        self.thr_min, self.thr_max = profile.throttle_limits
        self._compile(fast.throttle_pi_step, fast.JSBSIM_AP_PARAMS, fast.JSBSIM_AP_STATE)
        pa = self._pa
        pa[fast.J_THR0], pa[fast.J_THR_MIN], pa[fast.J_THR_MAX] = (
            self.thr0, self.thr_min, self.thr_max)
        self.fdm = None

    def attach(self, fdm) -> None:
        self.fdm = fdm
        # The stock hold compares its setpoint with position/h-agl-ft: convert from MSL.
        self.terrain_ft = fdm[jp.POSITION_H_SL_FT] - fdm[jp.POSITION_H_AGL_FT]
        fdm[jp.AP_ALTITUDE_HOLD] = 1.0

    def step(self, u, w, q, theta, h, vt, h_ref, vt_ref, hdot_ref=0.0):
        self.fdm[jp.AP_ALTITUDE_SETPOINT] = h_ref - self.terrain_ft
        return self._kernel(self._st, self._pa, self._tab, vt, vt_ref)

    def step_reference(self, u, w, q, theta, h, vt, h_ref, vt_ref, hdot_ref=0.0):
        self.fdm[jp.AP_ALTITUDE_SETPOINT] = h_ref - self.terrain_ft
        return fast.reference(self._kernel)(self._st, self._pa, self._tab, vt, vt_ref)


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


def profile_surface(profile: AircraftProfile) -> FuzzySurface | None:
    """The fuzzy surface of the profile's [fuzzy] table (built once a process per table), or
    None for a profile without one: the loops then take `default_surface`, Table 3 on the
    default sets, the very same surface as before [fuzzy] existed."""
    fz = getattr(profile, "fuzzy", None)
    return None if fz is None else config_surface(fz)


def build_autopilot(name: str, profile: AircraftProfile, model: LongitudinalModel, *, dt: float):
    """The autopilot called `name` for this profile and linearised model (the fuzzy loops fly
    the profile's [fuzzy] surface, `profile_surface`)."""
    if name in ("fpid-lqr", "fpid"):
        cls = DualLQRFuzzyPID if name == "fpid-lqr" else DirectFuzzyPID
        surface = profile_surface(profile)
        try:
            return cls(profile, model, dt=dt, fuzzy=True, surface=surface)
        except ConfigError as exc:
            if surface is None:
                raise
            # A custom output partition moves the range of dK the spans were chosen for.
            raise ConfigError(f"{profile.path}: the [fuzzy] output sets give dK in "
                              f"[{surface.output_range[0]:.4g}, {surface.output_range[1]:.4g}]: "
                              f"{exc}") from None
    if name == "pid-lqr":
        return DualLQRFuzzyPID(profile, model, dt=dt, fuzzy=False)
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
