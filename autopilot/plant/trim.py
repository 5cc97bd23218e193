"""Steady wings-level trim of a JSBSim aircraft at an operating point."""

from __future__ import annotations

import logging
import math
import re
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import Iterator

import jsbsim

from autopilot.errors import ConfigError, TrimError
from autopilot.plant.session import JSBSimSession, native_stdout_to_log
from autopilot.profile import AircraftProfile
from autopilot.plant import properties as jp

__all__ = ["TrimPoint", "trim", "check_operating_point", "set_state", "ic_values", "IC_ORDER",
           "apply_mixture_schedule", "full_throttle_power_hp", "best_power_mixture"]

# Largest residual accelerations accepted as a trim: JSBSim's own trim converges far below.
_UDOT_TOL = 0.05    # ft/s^2
_WDOT_TOL = 0.05    # ft/s^2
_QDOT_TOL = 0.005   # rad/s^2


@dataclass(frozen=True)
class TrimPoint:
    """A trimmed operating point (all values read back from JSBSim after do_trim).

    elevator is fcs/pitch-trim-cmd-norm: JSBSim trims through the pitch trim, so the
    elevator command the autopilot writes is a deviation from it (zero at trim). aileron and
    rudder are the commands JSBSim's full trim leaves in the aileron and rudder command
    properties (they balance the propeller's torque and slipstream): the lateral hold's
    commands are deviations from them. psi_rad is the heading at trim.
    """

    aircraft: str
    altitude_ft: float
    airspeed_kts: float       # calibrated, as requested (ic/vc-kts)
    gamma_deg: float
    throttle: float
    elevator: float
    theta_rad: float
    alpha_rad: float
    u_fps: float
    w_fps: float
    q_rad_s: float
    h_ft: float
    vt_fps: float
    rpm: float
    udot_ft_s2: float
    wdot_ft_s2: float
    qdot_rad_s2: float
    aileron: float = 0.0
    rudder: float = 0.0
    psi_rad: float = 0.0
    mixture: float = 1.0      # fcs/mixture-pos-norm at trim: the profile's schedule or the model's own
    density_altitude_ft: float = 0.0

    @property
    def x(self) -> tuple[float, float, float, float, float]:
        """The paper's state at trim, [u w q theta h] (ft/s, ft/s, rad/s, rad, ft)."""
        return (self.u_fps, self.w_fps, self.q_rad_s, self.theta_rad, self.h_ft)

    def as_dict(self) -> dict[str, float | str]:
        return asdict(self)


def check_operating_point(profile: AircraftProfile, *, altitude_ft: float, airspeed_kts: float,
                          gamma_deg: float, source: str = "operating point",
                          prefix: str = "") -> None:
    """Refuse, before asking JSBSim, a point outside the profile's declared envelope.

    prefix goes before the key names in messages (a scenario's "trim.").
    """
    p = profile
    if not math.isfinite(altitude_ft) or altitude_ft < 0:
        raise ConfigError(f"{source}: {prefix}altitude_ft = {altitude_ft!r}: expected a finite altitude >= 0 ft")
    if altitude_ft > p.altitude_max_ft:
        raise ConfigError(f"{source}: {prefix}altitude_ft = {altitude_ft!r}: above the {p.name} envelope "
                          f"(altitude_max_ft = {p.altitude_max_ft:g})")
    if altitude_ft < p.h_min_agl_ft:
        # JSBSim's ground is at sea level here (no terrain is set): the first frame would end
        # the run as ground contact, after a trim that cannot stand on its wheels anyway.
        raise ConfigError(f"{source}: {prefix}altitude_ft = {altitude_ft!r}: below the {p.name} "
                          f"ground-contact floor (envelope.h_min_agl_ft = {p.h_min_agl_ft:g} ft "
                          f"above the ground at 0 ft): expected an altitude >= {p.h_min_agl_ft:g} ft")
    if not math.isfinite(airspeed_kts) or airspeed_kts <= 0:
        raise ConfigError(f"{source}: {prefix}airspeed_kts = {airspeed_kts!r}: expected a finite airspeed > 0 KCAS")
    if airspeed_kts < p.airspeed_min_kts:
        raise ConfigError(f"{source}: {prefix}airspeed_kts = {airspeed_kts!r}: too slow for the {p.name} "
                          f"envelope (airspeed_min_kts = {p.airspeed_min_kts:g} KCAS)")
    if airspeed_kts > p.airspeed_max_kts:
        raise ConfigError(f"{source}: {prefix}airspeed_kts = {airspeed_kts!r}: too fast for the {p.name} "
                          f"envelope (airspeed_max_kts = {p.airspeed_max_kts:g} KCAS)")
    if p.airspeed_by_altitude is not None:
        lo, hi = p.airspeed_by_altitude.at(altitude_ft)
        if airspeed_kts < lo:
            raise ConfigError(f"{source}: {prefix}airspeed_kts = {airspeed_kts!r}: too slow for the {p.name} "
                              f"envelope at {altitude_ft:g} ft ({lo:g} to {hi:g} KCAS, "
                              f"envelope.by_altitude)")
        if airspeed_kts > hi:
            raise ConfigError(f"{source}: {prefix}airspeed_kts = {airspeed_kts!r}: too fast for the {p.name} "
                              f"envelope at {altitude_ft:g} ft ({lo:g} to {hi:g} KCAS, "
                              f"envelope.by_altitude)")
    if not math.isfinite(gamma_deg) or abs(gamma_deg) > 10:
        raise ConfigError(f"{source}: {prefix}gamma_deg = {gamma_deg!r}: expected a flight-path angle within +/-10 deg")


#: The initial conditions `set_state` writes, in its order: attitude first, then body
#: velocities (the IC keeps body u, w when they come last).
IC_ORDER = (jp.IC_PHI_RAD, jp.IC_THETA_RAD, jp.IC_PSI_TRUE_RAD, jp.IC_H_SL_FT, jp.IC_U_FPS,
            jp.IC_V_FPS, jp.IC_W_FPS, jp.IC_P_RAD_SEC, jp.IC_Q_RAD_SEC, jp.IC_R_RAD_SEC)


def ic_values(x, *, phi_rad: float = 0.0, psi_rad: float = 0.0, v_fps: float = 0.0,
              p_rad_s: float = 0.0, r_rad_s: float = 0.0) -> tuple:
    """The values of `IC_ORDER` for state x = [u w q theta h] (wings level unless the
    lateral-directional state v, p, r, phi, psi is given)."""
    u, w, q, theta, h = x
    return (phi_rad, theta, psi_rad, h, u, v_fps, w, p_rad_s, q, r_rad_s)


def set_state(fdm, x, **lateral) -> None:
    """Write the initial conditions for state x = [u w q theta h] (`ic_values`; ``lateral``:
    its ``phi_rad psi_rad v_fps p_rad_s r_rad_s``)."""
    for name, value in zip(IC_ORDER, ic_values(x, **lateral)):
        fdm[name] = value


def trim(session: JSBSimSession, *, altitude_ft: float, airspeed_kts: float,
         gamma_deg: float = 0.0) -> TrimPoint:
    """Trim the session's aircraft in steady wings-level flight.

    Parameters
    ----------
    altitude_ft : float
        Altitude above sea level.
    airspeed_kts : float
        Calibrated airspeed in knots (JSBSim's ic/vc-kts).
    gamma_deg : float
        Flight-path angle (positive climbing).

    The profile's [mixture] schedule, if any, is written for JSBSim's density altitude at the
    point before JSBSim trims, and stays there for the run (apply_mixture_schedule).

    Raises
    ------
    ConfigError
        The point lies outside the profile's declared envelope (the rectangle and
        [envelope.by_altitude]), or the model overwrites the scheduled mixture command.
    TrimError
        JSBSim cannot trim there; the one-line message names the cause: lift (too slow),
        power (with the full-throttle hp), the mixture, or the ground (issue 10).
    """
    check_operating_point(session.profile, altitude_ft=altitude_ft, airspeed_kts=airspeed_kts,
                          gamma_deg=gamma_deg)
    fdm = session.fdm
    p = session.profile
    fdm[jp.IC_H_SL_FT] = altitude_ft
    fdm[jp.IC_VC_KTS] = airspeed_kts
    fdm[jp.IC_GAMMA_DEG] = gamma_deg
    fdm[jp.IC_PHI_DEG] = 0.0
    fdm[jp.IC_BETA_DEG] = 0.0
    fdm.run_ic()
    fdm[jp.PROPULSION_SET_RUNNING] = -1
    # After set-running, which leaves the mixture full rich: the schedule's value at this
    # density altitude, held through the trim and the run.
    mixture = apply_mixture_schedule(session)
    da_ft = fdm[jp.ATMOSPHERE_DENSITY_ALTITUDE]
    agl_ft = fdm[jp.POSITION_H_AGL_FT] if fdm[jp.GEAR_WOW] > 0 else None   # the gear on the ground
    where = f"{p.name} at {altitude_ft:g} ft, {airspeed_kts:g} KCAS, gamma {gamma_deg:g} deg"
    agl = fdm[jp.POSITION_H_AGL_FT]
    if agl < p.h_min_agl_ft - 1e-6:     # at the floor itself (50 ft MSL gives 49.99999...) is allowed
        raise ConfigError(f"operating point: altitude_ft = {altitude_ft!r}: {agl:g} ft above the "
                          f"ground there, below the {p.name} ground-contact floor "
                          f"(envelope.h_min_agl_ft = {p.h_min_agl_ft:g} ft)")
    try:
        with native_stdout_to_log() as said, _jsbsim_log_to(said):
            fdm.do_trim(1)
        failed = False
    except jsbsim.TrimFailureError:
        failed = True
    _check_mixture_held(session, mixture)
    if failed:
        cause = _which_side(session, said, altitude_ft, airspeed_kts, gamma_deg, da_ft, agl_ft)
        raise TrimError(f"JSBSim cannot trim the {where}: {cause}")
    t = _trim_point(p, fdm, altitude_ft, airspeed_kts, gamma_deg)
    # A trim is only as good as its residuals: never hand on a silent bad trim.
    if (abs(t.udot_ft_s2) > _UDOT_TOL or abs(t.wdot_ft_s2) > _WDOT_TOL
            or abs(t.qdot_rad_s2) > _QDOT_TOL or not all(map(math.isfinite, t.x))):
        raise TrimError(f"JSBSim's trim of the {where} left residual accelerations "
                        f"udot {t.udot_ft_s2:.3g} ft/s^2, wdot {t.wdot_ft_s2:.3g} ft/s^2, "
                        f"qdot {t.qdot_rad_s2:.3g} rad/s^2: "
                        f"{_which_side(session, [], altitude_ft, airspeed_kts, gamma_deg, da_ft, agl_ft)}")
    lo, hi = p.throttle_limits
    if t.throttle > hi:
        raise TrimError(f"the trim of the {where} needs throttle {t.throttle:.3f}, above "
                        f"throttle_max {hi:g}: power (the allowed throttle cannot balance the drag)")
    if t.throttle < lo:
        raise TrimError(f"the trim of the {where} needs throttle {t.throttle:.3f}, below "
                        f"throttle_min {lo:g}: too steep a descent for idle power")
    return t


def _trim_point(p: AircraftProfile, fdm, altitude_ft: float, airspeed_kts: float,
                gamma_deg: float) -> TrimPoint:
    """The TrimPoint JSBSim holds after `do_trim`."""
    return TrimPoint(
        aircraft=p.name, altitude_ft=float(altitude_ft), airspeed_kts=float(airspeed_kts),
        gamma_deg=float(gamma_deg),
        throttle=fdm[p.throttle_cmd], elevator=fdm[p.pitch_trim_cmd],
        theta_rad=fdm[jp.ATTITUDE_THETA_RAD], alpha_rad=fdm[jp.AERO_ALPHA_RAD],
        u_fps=fdm[jp.VELOCITIES_U_FPS], w_fps=fdm[jp.VELOCITIES_W_FPS],
        q_rad_s=fdm[jp.VELOCITIES_Q_RAD_SEC], h_ft=fdm[jp.POSITION_H_SL_FT],
        vt_fps=fdm[jp.VELOCITIES_VT_FPS], rpm=fdm[jp.PROPULSION_ENGINE_ENGINE_RPM],
        udot_ft_s2=fdm[jp.ACCELERATIONS_UDOT_FT_SEC2],
        wdot_ft_s2=fdm[jp.ACCELERATIONS_WDOT_FT_SEC2],
        qdot_rad_s2=fdm[jp.ACCELERATIONS_QDOT_RAD_SEC2],
        aileron=fdm[p.aileron_cmd], rudder=fdm[p.rudder_cmd],
        psi_rad=math.remainder(fdm[jp.ATTITUDE_PSI_RAD], 2 * math.pi) % (2 * math.pi),
        mixture=fdm[_MIXTURE_POS], density_altitude_ft=fdm[jp.ATMOSPHERE_DENSITY_ALTITUDE],
    )


class _ListHandler(logging.Handler):
    def __init__(self, sink: list[str]) -> None:
        super().__init__(logging.DEBUG)
        self.sink = sink

    def emit(self, record: logging.LogRecord) -> None:
        self.sink.append(record.getMessage())


@contextmanager
def _jsbsim_log_to(sink: list[str]) -> Iterator[None]:
    """Also collect what JSBSim says through its logger: its trim names the axis it could not
    trim there ("wdot doesn't appear to be trimmable"), not on stdout."""
    h = _ListHandler(sink)
    logger = logging.getLogger("autopilot.jsbsim")
    logger.addHandler(h)
    level = logger.level
    if logger.getEffectiveLevel() > logging.INFO:
        logger.setLevel(logging.INFO)
    try:
        yield
    finally:
        logger.removeHandler(h)
        logger.setLevel(level)


def apply_mixture_schedule(session: JSBSimSession) -> float | None:
    """Write the profile's scheduled mixture for the density altitude the session is at.

    trim() calls it once; the run holds that mixture (over the few hundred feet of an
    altitude step the best-power mixture moves by about 0.01). A loop that should follow the
    schedule through large altitude changes may call it every N frames. Returns the mixture
    written, or None when the profile has no [mixture] table.
    """
    sched = session.profile.mixture
    if sched is None:
        return None
    m = sched.at(session.fdm[jp.ATMOSPHERE_DENSITY_ALTITUDE])
    session.fdm[sched.command] = m
    return m


def _check_mixture_held(session: JSBSimSession, mixture: float | None) -> None:
    """Refuse a schedule whose command the model itself drives (an FCS output, not an input)."""
    if mixture is None:
        return
    p = session.profile
    held = session.fdm[p.mixture.command]
    if held != mixture:
        raise ConfigError(f"{p.path}: mixture.command = {p.mixture.command!r}: not an input of JSBSim "
                          f"model {p.model!r} (the model overwrote the scheduled {mixture:.3f} with "
                          f"{held:.3f} during the trim)")


_MIXTURE_CMD = jp.FCS_MIXTURE_CMD_NORM
_MIXTURE_POS = jp.FCS_MIXTURE_POS_NORM


def full_throttle_power_hp(session: JSBSimSession, *, altitude_ft: float, airspeed_kts: float,
                           mixture: float | None = None, duration_s: float = 3.0,
                           dt_s: float = 0.05) -> float:
    """Engine power (propulsion/engine/power-hp) at full throttle, settled with the airframe held.

    The airframe is put back at the point (level, at the calibrated airspeed) every step while
    the engine's rpm and manifold lags run to their steady state, as in the linearisation.
    mixture None keeps the model's own (the c172x's automatic mixture control); a number is
    written to fcs/mixture-cmd-norm every step. Leaves the session untrimmed.
    """
    fdm = session.fdm
    p = session.profile
    cmd = p.mixture.command if p.mixture is not None else _MIXTURE_CMD

    def at_point():
        fdm[jp.IC_H_SL_FT] = altitude_ft
        fdm[jp.IC_VC_KTS] = airspeed_kts
        fdm[jp.IC_GAMMA_DEG] = 0.0
        fdm[jp.IC_PHI_DEG] = 0.0
        fdm[jp.IC_BETA_DEG] = 0.0

    with native_stdout_to_log():
        at_point()
        fdm.run_ic()
        fdm[jp.PROPULSION_SET_RUNNING] = -1
        fdm.set_dt(dt_s)
        try:
            for _ in range(int(round(duration_s / dt_s))):
                at_point()
                fdm[p.throttle_cmd] = p.throttle_limits[1]
                if mixture is not None:
                    fdm[cmd] = mixture
                fdm.run_ic()
                fdm.run()
        finally:
            fdm.set_dt(session.dt_s)
    return fdm[jp.PROPULSION_ENGINE_POWER_HP]


def best_power_mixture(session: JSBSimSession, *, altitude_ft: float,
                       airspeed_kts: float) -> tuple[float, float]:
    """The mixture of most full-throttle power at a point, and that power: (mixture, hp).

    A sweep of 0.40-1.00 in steps of 0.05, refined in steps of 0.01 about the best. The
    mixture returned is the one the engine ran (fcs/mixture-pos-norm): on a model that drives
    its own mixture, the model's.
    """
    def hp(m):
        power = full_throttle_power_hp(session, altitude_ft=altitude_ft, airspeed_kts=airspeed_kts,
                                       mixture=m)
        # The mixture the engine got: a model that drives its own (the c172x) ignores m.
        return power, m, session.fdm[_MIXTURE_POS]
    coarse = [round(1.0 - 0.05 * i, 2) for i in range(13)]
    best = max((hp(m) for m in coarse), key=lambda r: r[0])
    fine = [round(best[1] + 0.01 * k, 2) for k in range(-4, 5) if k and 0.0 <= best[1] + 0.01 * k <= 1.0]
    best = max([best] + [hp(m) for m in fine], key=lambda r: r[0])
    return best[2], best[0]


def _trims_with_mixture(session: JSBSimSession, mixture: float, altitude_ft: float,
                        airspeed_kts: float, gamma_deg: float) -> bool:
    fdm = session.fdm
    cmd = session.profile.mixture.command if session.profile.mixture is not None else _MIXTURE_CMD
    fdm[jp.IC_H_SL_FT] = altitude_ft
    fdm[jp.IC_VC_KTS] = airspeed_kts
    fdm[jp.IC_GAMMA_DEG] = gamma_deg
    fdm[jp.IC_PHI_DEG] = 0.0
    fdm[jp.IC_BETA_DEG] = 0.0
    fdm.run_ic()
    fdm[jp.PROPULSION_SET_RUNNING] = -1
    fdm[cmd] = mixture
    try:
        with native_stdout_to_log():
            fdm.do_trim(1)
    except jsbsim.TrimFailureError:
        return False
    return fdm[cmd] == mixture


def _which_side(session: JSBSimSession, said: list[str], altitude_ft: float,
                airspeed_kts: float, gamma_deg: float, da_ft: float,
                on_ground_agl_ft: float | None = None) -> str:
    """Name the cause of a failed trim: lift, power or the mixture, or the ground (one line).

    JSBSim names the axis it could not trim ("udot doesn't appear to be trimmable"). wdot or
    qdot mean lift or pitch cannot be balanced: the wing or the elevator runs out, too slow.
    udot means thrust cannot balance drag plus the climb's weight component; then the engine
    is asked what it makes at full throttle there with the mixture the trim used, and what the
    best-power mixture would make. If the best-power mixture makes clearly more and trims the
    point, the cause is the mixture; otherwise it is power, whatever makes the demand: speed,
    altitude, a steep climb or a heavy aircraft. A point whose gear is on the ground (0 ft over
    JSBSim's sea-level terrain) cannot be trimmed in the air at all. Leaves the session untrimmed (the caller
    raises).
    """
    if on_ground_agl_ft is not None:
        p = session.profile
        return (f"ground: the gear touches the ground at {on_ground_agl_ft:g} ft above it (JSBSim trims "
                f"only in the air; the harness flies from h_min_agl_ft = {p.h_min_agl_ft:g} ft up)")
    axes = [m.group(1) for line in said if (m := re.search(r"(\w+) doesn't appear to be trimmable", line))]
    if axes and axes[0] != "udot":
        return (f"lift: too slow ({axes[0]} cannot be trimmed: the wing or the elevator runs out "
                f"before the stall)")
    fdm = session.fdm
    p = session.profile
    scheduled = p.mixture.at(da_ft) if p.mixture is not None else None
    hp = full_throttle_power_hp(session, altitude_ft=altitude_ft, airspeed_kts=airspeed_kts,
                                mixture=scheduled)
    used = fdm[_MIXTURE_POS]
    m_best, hp_best = best_power_mixture(session, altitude_ft=altitude_ft, airspeed_kts=airspeed_kts)
    what = (f"full throttle makes {hp:.0f} hp at mixture {used:.2f} (density altitude {da_ft:,.0f} ft)")
    if (hp_best > 1.05 * hp + 5.0 and abs(m_best - used) > 0.005
            and _trims_with_mixture(session, m_best, altitude_ft, airspeed_kts, gamma_deg)):
        return (f"mixture: {what}; the best-power mixture {m_best:.2f} makes {hp_best:.0f} hp and trims "
                f"here (lean the engine: [mixture] in {p.path.name})")
    weight_lbs = fdm[jp.INERTIA_WEIGHT_LBS]
    best = (f"; even the best-power mixture {m_best:.2f} makes only {hp_best:.0f} hp"
            if hp_best > 1.05 * hp + 5.0 else "")
    steep = ""
    if gamma_deg > 0.5 and _trims_with_mixture(session, used, altitude_ft, airspeed_kts, 0.0):
        # The climb, not the altitude or the speed: it holds level flight there (issue 15).
        steep = f" (too steep: it holds level flight there, but not a {gamma_deg:g} deg climb)"
    return (f"power: {what}{best}, too little to balance the drag at {airspeed_kts:g} KCAS, "
            f"gamma {gamma_deg:g} deg, {weight_lbs:,.0f} lb{steep}")
