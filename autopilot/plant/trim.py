"""Steady wings-level trim of a JSBSim aircraft at an operating point."""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass

import jsbsim

from autopilot.errors import ConfigError, TrimError
from autopilot.plant.session import JSBSimSession, native_stdout_to_log
from autopilot.profile import AircraftProfile

__all__ = ["TrimPoint", "trim", "check_operating_point", "set_state"]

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
    if not math.isfinite(gamma_deg) or abs(gamma_deg) > 10:
        raise ConfigError(f"{source}: {prefix}gamma_deg = {gamma_deg!r}: expected a flight-path angle within +/-10 deg")


def set_state(fdm, x, *, phi_rad: float = 0.0, psi_rad: float = 0.0, v_fps: float = 0.0,
              p_rad_s: float = 0.0, r_rad_s: float = 0.0) -> None:
    """Write the initial conditions for state x = [u w q theta h] (wings level unless the
    lateral-directional state v, p, r, phi, psi is given)."""
    u, w, q, theta, h = x
    # Attitude first, then body velocities: the IC keeps body u, w when they come last.
    fdm["ic/phi-rad"] = phi_rad
    fdm["ic/theta-rad"] = theta
    fdm["ic/psi-true-rad"] = psi_rad
    fdm["ic/h-sl-ft"] = h
    fdm["ic/u-fps"] = u
    fdm["ic/v-fps"] = v_fps
    fdm["ic/w-fps"] = w
    fdm["ic/p-rad_sec"] = p_rad_s
    fdm["ic/q-rad_sec"] = q
    fdm["ic/r-rad_sec"] = r_rad_s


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

    Raises
    ------
    ConfigError
        The point lies outside the profile's declared envelope.
    TrimError
        JSBSim cannot trim there; the message says which side of the envelope it fell off.
    """
    check_operating_point(session.profile, altitude_ft=altitude_ft, airspeed_kts=airspeed_kts,
                          gamma_deg=gamma_deg)
    fdm = session.fdm
    p = session.profile
    fdm["ic/h-sl-ft"] = altitude_ft
    fdm["ic/vc-kts"] = airspeed_kts
    fdm["ic/gamma-deg"] = gamma_deg
    fdm["ic/phi-deg"] = 0.0
    fdm["ic/beta-deg"] = 0.0
    fdm.run_ic()
    fdm["propulsion/set-running"] = -1
    where = f"{p.name} at {altitude_ft:g} ft, {airspeed_kts:g} KCAS, gamma {gamma_deg:g} deg"
    agl = fdm["position/h-agl-ft"]
    if agl < p.h_min_agl_ft:
        raise ConfigError(f"operating point: altitude_ft = {altitude_ft!r}: {agl:g} ft above the "
                          f"ground there, below the {p.name} ground-contact floor "
                          f"(envelope.h_min_agl_ft = {p.h_min_agl_ft:g} ft)")
    try:
        with native_stdout_to_log() as said:
            fdm.do_trim(1)
    except jsbsim.TrimFailureError:
        raise TrimError(f"JSBSim cannot trim the {where}: "
                        f"{_which_side(session, said, altitude_ft, airspeed_kts, gamma_deg)}") from None
    t = TrimPoint(
        aircraft=p.name, altitude_ft=float(altitude_ft), airspeed_kts=float(airspeed_kts),
        gamma_deg=float(gamma_deg),
        throttle=fdm[p.throttle_cmd], elevator=fdm[p.pitch_trim_cmd],
        theta_rad=fdm["attitude/theta-rad"], alpha_rad=fdm["aero/alpha-rad"],
        u_fps=fdm["velocities/u-fps"], w_fps=fdm["velocities/w-fps"],
        q_rad_s=fdm["velocities/q-rad_sec"], h_ft=fdm["position/h-sl-ft"],
        vt_fps=fdm["velocities/vt-fps"], rpm=fdm["propulsion/engine/engine-rpm"],
        udot_ft_s2=fdm["accelerations/udot-ft_sec2"], wdot_ft_s2=fdm["accelerations/wdot-ft_sec2"],
        qdot_rad_s2=fdm["accelerations/qdot-rad_sec2"],
        aileron=fdm[p.aileron_cmd], rudder=fdm[p.rudder_cmd],
        psi_rad=math.remainder(fdm["attitude/psi-rad"], 2 * math.pi) % (2 * math.pi),
    )
    # A trim is only as good as its residuals: never hand on a silent bad trim.
    if (abs(t.udot_ft_s2) > _UDOT_TOL or abs(t.wdot_ft_s2) > _WDOT_TOL
            or abs(t.qdot_rad_s2) > _QDOT_TOL or not all(map(math.isfinite, t.x))):
        raise TrimError(f"JSBSim's trim of the {where} left residual accelerations "
                        f"udot {t.udot_ft_s2:.3g} ft/s^2, wdot {t.wdot_ft_s2:.3g} ft/s^2, "
                        f"qdot {t.qdot_rad_s2:.3g} rad/s^2: {_which_side(session, [], altitude_ft, airspeed_kts, gamma_deg)}")
    lo, hi = p.throttle_limits
    if not lo <= t.throttle <= hi:
        raise TrimError(f"the trim of the {where} needs throttle {t.throttle:.3f}, outside "
                        f"[{lo:g}, {hi:g}]")
    return t


_MASS = ("inertia/pointmass-weight-lbs", "inertia/pointmass-location-X-inches")
_PROBE_ALTITUDE_FT = 500.0


def _probe_trims(session: JSBSimSession, *, altitude_ft: float, airspeed_kts: float,
                 gamma_deg: float, same_mass: bool) -> tuple[bool, float]:
    """(does a fresh copy of the aircraft trim there, its default gross weight in lbs)."""
    probe = JSBSimSession(session.profile)
    weight = math.nan
    try:
        fdm = probe.fdm
        if same_mass:
            for prop in _MASS:
                fdm[prop] = session.fdm[prop]
        fdm["ic/h-sl-ft"] = altitude_ft
        fdm["ic/vc-kts"] = airspeed_kts
        fdm["ic/gamma-deg"] = gamma_deg
        fdm.run_ic()
        weight = fdm["inertia/weight-lbs"]
        fdm["propulsion/set-running"] = -1
        with native_stdout_to_log():
            fdm.do_trim(1)
        return True, weight
    except jsbsim.TrimFailureError:
        pass
    finally:
        probe.close()
    return False, weight


def _which_side(session: JSBSimSession, said: list[str], altitude_ft: float,
                airspeed_kts: float, gamma_deg: float = 0.0) -> str:
    """Say which edge of the envelope a failed trim ran into.

    JSBSim names the axis it could not trim ("udot doesn't appear to be trimmable"). Any axis
    but udot means lift or pitch cannot be balanced: too slow. udot means thrust cannot
    balance drag and weight, and probe trims tell the causes apart, each changing one thing:
    level flight (the climb angle), the model's own mass (a heavier point mass), then 500 ft
    (the altitude, only asked from above 500 ft); none trimming means too fast.
    """
    axes = [m.group(1) for line in said if (m := re.search(r"(\w+) doesn't appear to be trimmable", line))]
    if axes and axes[0] != "udot":
        return f"too slow ({axes[0]} cannot be trimmed: the wing or the elevator runs out before the stall)"
    if gamma_deg > 0:
        ok, _ = _probe_trims(session, altitude_ft=altitude_ft, airspeed_kts=airspeed_kts,
                             gamma_deg=0.0, same_mass=True)
        if ok:
            return (f"too steep (gamma {gamma_deg:g} deg): full throttle cannot climb at "
                    f"{airspeed_kts:g} KCAS there, though it holds level flight")
    weight = session.fdm["inertia/weight-lbs"]
    ok, default_weight = _probe_trims(session, altitude_ft=altitude_ft, airspeed_kts=airspeed_kts,
                                      gamma_deg=gamma_deg, same_mass=False)
    if ok and weight > default_weight + 1e-6:
        return (f"too heavy ({weight:.0f} lbs against the model's {default_weight:.0f} lbs): full "
                f"throttle cannot hold {airspeed_kts:g} KCAS there with the extra mass")
    if altitude_ft > _PROBE_ALTITUDE_FT:
        low_ok, _ = _probe_trims(session, altitude_ft=_PROBE_ALTITUDE_FT, airspeed_kts=airspeed_kts,
                                 gamma_deg=gamma_deg, same_mass=True)
        if low_ok:
            return (f"too high ({altitude_ft:g} ft): full throttle cannot hold {airspeed_kts:g} KCAS "
                    f"there, though it can at {_PROBE_ALTITUDE_FT:g} ft")
        return (f"too fast ({airspeed_kts:g} KCAS): full throttle cannot balance the drag even at "
                f"{_PROBE_ALTITUDE_FT:g} ft")
    return f"too fast ({airspeed_kts:g} KCAS): full throttle cannot balance the drag at {altitude_ft:g} ft"
