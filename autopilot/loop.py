"""The closed loop: one frame = read, (sense, estimate), control, actuate, step, log."""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from autopilot import frame
from autopilot.controllers.autopilots import GAIN_FIELDS, JSBSimAltitudeHold, build_autopilot
from autopilot.controllers.lateral import LateralHold
from autopilot.controllers.engage import engage
from autopilot.controllers.shaping import Mode, Shaper
from autopilot.design import LINEARISABLE, design_report
from autopilot.errors import ConfigError, EstimatorError, interruption
from autopilot.interfaces import Termination
from autopilot.log.writer import RunLogWriter
from autopilot.metrics import FlightWarning, FlownEnvelope, RunMetrics
from autopilot.plant.lateral import LateralModel, linearise_lateral
from autopilot.plant.linearise import LongitudinalModel, linearise
from autopilot.plant.session import JSBSimSession
from autopilot.plant.trim import TrimPoint, set_state, trim
from autopilot.profile import AircraftProfile, load_profile
from autopilot.run_metrics import command_limits, frame_envelope, frame_metrics, frame_warnings
from autopilot.scenario import Scenario, check_references_in_envelope, default_log_path
from autopilot.plant import native
from autopilot.plant import properties as jp

__all__ = ["RunResult", "run_scenario", "FRAME_FIELDS", "FRAME_TOPIC", "reference_schedule",
           "Termination", "prepare", "MEASUREMENT_TOPIC", "ESTIMATE_TOPIC", "MEASUREMENT_FIELDS",
           "ESTIMATE_FIELDS", "build_estimation"]

FRAME_TOPIC = "/frame"
TRUTH_FIELDS = ("u_fps", "w_fps", "q_rad_s", "theta_rad", "h_ft", "vt_fps", "alpha_rad")
# The whole aircraft (issue 9): the lateral-directional state, the normal load factor
# (accelerations/Nz, 1.0 in level flight), the vertical speed (up positive), the lateral
# hold's commands about their trim and its bank demand, and the calibrated airspeed.
LATERAL_FIELDS = ("phi_rad", "psi_rad", "beta_rad", "p_rad_s", "r_rad_s", "nz_g", "hdot_fps",
                  "aileron", "rudder", "phi_ref_rad", "vc_kts")
# Command shaping (issue 10): h_ref_ft and vt_ref_fps stay the targets the scenario sets (the
# metrics measure against them); the controller flies the shaped references, in `mode`
# (autopilot.controllers.shaping.Mode; NONE when shaping is off and they equal the targets).
SHAPING_FIELDS = ("h_shaped_ft", "hdot_ref_fps", "vt_shaped_fps", "mode")
FRAME_FIELDS = (TRUTH_FIELDS + ("elevator", "throttle", "h_ref_ft", "vt_ref_fps") + GAIN_FIELDS
                + LATERAL_FIELDS + SHAPING_FIELDS)
if FRAME_FIELDS != frame.COLUMNS:   # the compiled frame writes its rows in this order
    raise ImportError("autopilot.loop.FRAME_FIELDS and autopilot.frame.COLUMNS disagree")
MEASUREMENT_TOPIC = "/measurement"
ESTIMATE_TOPIC = "/estimate"
MEASUREMENT_FIELDS = ("q_rad_s", "theta_rad", "vt_fps", "h_ft")
ESTIMATE_FIELDS = ("u_fps", "w_fps", "q_rad_s", "theta_rad", "h_ft", "vt_fps", "adaptive_factor",
                   "fading_factor", "innovation_q_rad_s", "innovation_theta_rad",
                   "innovation_vt_fps", "innovation_h_ft")
# Process noise per frame (variances, states u w q theta h) and the floor of each sensor's
# standard deviation in the filter's R, used when the scenario gives none: a filter needs a
# positive-definite R even for a noise-free sensor.
DEFAULT_PROCESS_NOISE = (0.05 ** 2, 0.05 ** 2, 0.002 ** 2, 1e-4 ** 2, 0.02 ** 2)
SIGMA_FLOOR = {"q_rad_s": 1e-3, "theta_rad": 1e-3, "vt_fps": 0.1, "h_ft": 0.5}
_TERMINATION = {frame.Code.NAN: Termination.NAN, frame.Code.GROUND: Termination.GROUND,
                frame.Code.STALL: Termination.STALL, frame.Code.OVERSPEED: Termination.OVERSPEED,
                frame.Code.BANK: Termination.BANK, frame.Code.LOAD: Termination.LOAD,
                frame.Code.NAN_COMMAND: Termination.NAN_COMMAND}
#: Frames a compiled call flies at most (a chunk's, when the log's chunks are packed in Python).
NATIVE_SPAN = 4096
_READ = (jp.VELOCITIES_U_FPS, jp.VELOCITIES_W_FPS, jp.VELOCITIES_Q_RAD_SEC, jp.ATTITUDE_THETA_RAD,
         jp.POSITION_H_SL_FT, jp.VELOCITIES_VT_FPS, jp.AERO_ALPHA_RAD, jp.POSITION_H_AGL_FT,
         jp.VELOCITIES_V_FPS, jp.VELOCITIES_P_RAD_SEC, jp.VELOCITIES_R_RAD_SEC, jp.ATTITUDE_PHI_RAD,
         jp.ATTITUDE_PSI_RAD, jp.AERO_BETA_RAD, jp.ACCELERATIONS_NZ, jp.VELOCITIES_H_DOT_FPS,
         jp.VELOCITIES_VC_KTS)


@dataclass(frozen=True)
class RunResult:
    """What one run did. `terminated` is None when the run reached its duration."""

    scenario: str
    controller: str
    estimator: str
    aircraft: str
    seed: int
    frames: int
    sim_time_s: float
    terminated: str | None
    log: str | None
    metrics: RunMetrics | None   # None under 3 frames (frame_metrics)
    trim: TrimPoint
    wall_time_s: float
    data: dict = field(repr=False, default_factory=dict)
    warnings: tuple[FlightWarning, ...] = ()
    envelope: FlownEnvelope | None = None
    lateral_mode: str = "hold"
    frame_loop_s: float = 0.0     # wall time of the frames alone (autopilot bench), not in as_dict
    engage_trim: TrimPoint | None = None   # the steady flight [engage] took over, not in as_dict

    def as_dict(self) -> dict[str, Any]:
        return {"scenario": self.scenario, "controller": self.controller,
                "estimator": self.estimator, "aircraft": self.aircraft, "seed": self.seed,
                "frames": self.frames, "sim_time_s": self.sim_time_s,
                "terminated": self.terminated, "log": self.log,
                "metrics": self.metrics.to_dict() if self.metrics is not None else None,
                "envelope": self.envelope.to_dict() if self.envelope is not None else None,
                "warnings": [w.to_dict() for w in self.warnings],
                "lateral": self.lateral_mode, "wall_time_s": self.wall_time_s}


def reference_schedule(s: Scenario, t0: TrimPoint, n: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame altitude and airspeed references (ft, ft/s TAS) from the scenario's steps and ramps."""
    t = np.arange(n) * dt
    h = np.full(n, t0.h_ft)
    v = np.full(n, t0.vt_fps)
    for r in s.references:
        target = h if r.signal == "h_ft" else v
        if r.kind == "step" or r.ramp_s <= 0:
            target += np.where(t >= r.t_s, r.change, 0.0)
        else:
            target += r.change * np.clip((t - r.t_s) / r.ramp_s, 0.0, 1.0)
    return h, v


def vs_schedule(s: Scenario, profile: AircraftProfile, n: int, dt: float) -> np.ndarray:
    """Per-frame selected vertical speed (ft/s) of the altitude change in progress: the
    reference's ``vs_fpm``, or the profile's ``shaping.vs_default_fpm``."""
    t = np.arange(n) * dt
    vs = np.full(n, profile.shaping.vs_default_fpm / 60.0)
    for r in s.references:
        if r.signal == "h_ft":
            vs[t >= r.t_s] = (r.vs_fpm or profile.shaping.vs_default_fpm) / 60.0
    return vs


def _input_schedule(s: Scenario, name: str, n: int, dt: float) -> np.ndarray | None:
    """Per-frame held value (change from trim) of an input, NaN where not overridden."""
    ovs = [o for o in s.overrides if o.input == name]
    if not ovs:
        return None
    t = np.arange(n) * dt
    out = np.full(n, np.nan)
    for o in ovs:
        out[(t >= o.t_s) & (t < o.end_s)] = o.value
    return out


def _disturbance_schedule(s: Scenario, kind: str, n: int, dt: float) -> np.ndarray | None:
    ds = [d for d in s.disturbances if d.kind == kind]
    if not ds:
        return None
    t = np.arange(n) * dt
    out = np.zeros(n)
    for d in ds:
        out[(t >= d.t_s) & (t < d.t_s + d.duration_s)] += d.amplitude
    return out


def _configure(session: JSBSimSession, s: Scenario) -> None:
    """Mass variations (campaign Monte Carlo), before the trim.

    ``mass.pointmass_lbs`` replaces the weight of the model's point mass 0 (the pilot's seat:
    180 lbs on the c172p, 190 on the c172x) and ``pointmass_x_in`` moves it along x from where
    the model puts it; 0 lbs leaves the model as it is.
    """
    fdm = session.fdm
    if s.mass.get("pointmass_lbs", 0.0) > 0.0:
        fdm[jp.INERTIA_POINTMASS_WEIGHT_LBS] = s.mass["pointmass_lbs"]
        fdm[jp.INERTIA_POINTMASS_LOCATION_X_INCHES] = s.mass.get("pointmass_x_in", 0.0) + \
            fdm[jp.INERTIA_POINTMASS_LOCATION_X_INCHES]


def _turbulence(session: JSBSimSession, s: Scenario) -> None:
    """Turbulence, switched on only once trimmed and linearised: a random atmosphere during
    the finite differences would make the derivatives, and the LQR designed on them, noise."""
    if s.atmosphere.get("turbulence_severity", 0):
        fdm = session.fdm
        fdm[jp.ATMOSPHERE_TURB_TYPE] = 3   # Milspec Tustin
        fdm[jp.ATMOSPHERE_TURBULENCE_MILSPEC_SEVERITY] = s.atmosphere["turbulence_severity"]
        fdm[jp.ATMOSPHERE_TURBULENCE_MILSPEC_WINDSPEED_AT_20FT_AGL_FPS] = \
            s.atmosphere.get("windspeed_20ft_fps", 15.0)
        fdm[jp.ATMOSPHERE_RANDOMSEED] = int(s.seed) & 0x7FFFFFFF


def build_estimation(s: Scenario, model: LongitudinalModel, dt: float):
    """(SensorModel or None, estimator or None) for the scenario.

    Sensors exist when the scenario has noise or an estimator; with estimator "none" and
    sensors the autopilot flies on the raw measurements. Randomness: one Generator from the
    scenario seed (SeedSequence), separate from JSBSim's own stream.
    """
    from autopilot.estimation.sensors import NoiseStep, SensorModel

    noisy = any(v > 0 for v in s.noise_std.values()) or any(s.bias.values())
    if not noisy and s.estimator == "none":
        return None, None
    sigma = {c: s.noise_std.get(c, 0.0) for c in MEASUREMENT_FIELDS}
    rng = np.random.default_rng(np.random.SeedSequence(s.seed))
    steps = (NoiseStep(s.noise_scale_after_s, s.noise_scale),) if math.isfinite(s.noise_scale_after_s) else ()
    sensors = SensorModel(sigma=sigma, rng=rng, dt_s=dt, bias=s.bias, noise_steps=steps)
    if s.estimator == "none":
        return sensors, None
    from autopilot.estimation.aukf import AdaptiveUnscentedKalmanFilter
    from autopilot.estimation.ukf import UnscentedKalmanFilter

    opts = s.estimator_options   # alpha, process_noise, initial_covariance: defaults in scenario.py
    r = opts.get("measurement_noise") or [max(sigma[c], SIGMA_FLOOR[c]) ** 2 for c in MEASUREMENT_FIELDS]
    t = model.trim
    cls = AdaptiveUnscentedKalmanFilter if s.estimator == "aukf" else UnscentedKalmanFilter
    est = cls(model.F, model.G, dt_s=dt, x_trim=np.array(t.x), u_trim=np.array([0.0, t.throttle]),
              P0=np.diag(opts["initial_covariance"]), Q=np.diag(opts["process_noise"]),
              R=np.diag(r), alpha=opts["alpha"])
    return sensors, est


def prepare(s: Scenario, *, cache=None,
            fuzzy_rules_text: str | None = None) -> tuple[AircraftProfile, TrimPoint,
                                                          LongitudinalModel, LateralModel,
                                                          JSBSimSession]:
    """Load the profile, trim and linearise both axes: the session is left trimmed, ready to fly.

    The session is trimmed once and never linearised: both axes' models come from
    `autopilot.plant.cache.linearised` (a hit, or a separate session on a miss), so hit,
    miss and ``cache=False`` fly from the same bits. ``cache``: None for the process's
    settings (`autopilot.plant.cache.settings`), False to compute, or a LinearisationCache.
    ``fuzzy_rules_text``: the profile's fuzzy.rules file's contents, instead of reading the
    file (`load_profile`; replay --resim passes the log's).
    """
    from autopilot.plant.cache import linearised

    profile = load_profile(s.aircraft, gains=s.gains or None, fuzzy_rules_text=fuzzy_rules_text)
    session = JSBSimSession(profile, rate_hz=s.rate_hz, seed=s.seed)
    try:
        _configure(session, s)
        t0 = trim(session, altitude_ft=s.altitude_ft, airspeed_kts=s.airspeed_kts, gamma_deg=s.gamma_deg)
        check_references_in_envelope(s, profile, t0)
        lin = linearised(profile, t0, rate_hz=s.rate_hz, mass=s.mass,
                         configure=lambda probe: _configure(probe, s), cache=cache)
        model, lateral = lin.longitudinal, lin.lateral
        session.engage_trim = _engage_trim(session, s, profile, t0) if s.engage else None
        if s.design_point is not None:
            # [design]: the autopilot's model (LQR, feedforward, trim references) from the
            # design point; the flown session stays trimmed at [trim] and becomes the steady
            # flight the autopilot takes over (the engage path of _fly, bumpless); the lateral
            # hold keeps the flown point's model.
            model = _design_model(s, profile, cache)
            session.engage_trim = _fly_off_design(session, profile, model.trim, t0)
            t0 = model.trim
        _turbulence(session, s)
    except BaseException:
        session.close()
        raise
    return profile, t0, model, lateral, session


def _design_model(s: Scenario, profile: AircraftProfile, cache) -> LongitudinalModel:
    """The longitudinal model at the scenario's [design] point: a fresh session, configured
    and trimmed there as the flown one is at [trim], linearised through the cache."""
    from autopilot.errors import TrimError
    from autopilot.plant.cache import linearised
    from autopilot.plant.trim import check_operating_point

    h, v, g = s.design_point
    check_operating_point(profile, altitude_ft=h, airspeed_kts=v, gamma_deg=g, source=s.source,
                          prefix="design.")
    with JSBSimSession(profile, rate_hz=s.rate_hz, seed=s.seed) as probe:
        _configure(probe, s)
        try:
            td = trim(probe, altitude_ft=h, airspeed_kts=v, gamma_deg=g)
        except TrimError as exc:
            raise ConfigError(f"{s.source}: design.altitude_ft = {h!r}, design.airspeed_kts = "
                              f"{v!r}, design.gamma_deg = {g!r}: the autopilot cannot be designed "
                              f"there, the aircraft does not trim ({exc})") from None
    return linearised(profile, td, rate_hz=s.rate_hz, mass=s.mass,
                      configure=lambda probe: _configure(probe, s), cache=cache).longitudinal


def _fly_off_design(session: JSBSimSession, profile: AircraftProfile, td: TrimPoint,
                    t0: TrimPoint) -> TrimPoint:
    """The flown session, trimmed at t0, flown by an autopilot designed at td: the pitch trim
    becomes td's (the autopilot's elevator is about it), the elevator command carries the
    difference, so the aircraft flies on exactly as trimmed (as `_engage_trim` does)."""
    fdm = session.fdm
    fdm[profile.pitch_trim_cmd] = td.elevator
    fdm[profile.elevator_cmd] = t0.elevator - td.elevator
    return t0


def _engage_trim(session: JSBSimSession, s: Scenario, profile: AircraftProfile,
                 t0: TrimPoint) -> TrimPoint:
    """Re-trim the flown session at the scenario's [engage] point (issue 10's bumpless
    engagement): the autopilot, designed at t0, takes over the aircraft in that steady flight.

    The pitch trim is put back to t0's, the elevator command carrying the difference, so the
    aircraft flies on as trimmed and the autopilot's elevator stays about its design trim.
    """
    from autopilot.errors import TrimError
    from autopilot.plant.trim import check_operating_point

    e = s.engage
    fdm = session.fdm
    fdm[jp.IC_H_SL_FT] = e["altitude_ft"]
    fdm[jp.IC_VC_KTS] = e["airspeed_kts"]
    vt = fdm[jp.IC_VT_FPS]
    gamma = math.degrees(math.asin(max(-1.0, min(1.0, e["climb_fpm"] / 60.0 / vt)))) if vt > 0 else 0.0
    check_operating_point(profile, altitude_ft=e["altitude_ft"], airspeed_kts=e["airspeed_kts"],
                          gamma_deg=gamma, source=s.source, prefix="engage.")
    try:
        te = trim(session, altitude_ft=e["altitude_ft"], airspeed_kts=e["airspeed_kts"], gamma_deg=gamma)
    except TrimError as exc:
        raise ConfigError(f"{s.source}: engage.altitude_ft = {e['altitude_ft']!r}, "
                          f"engage.airspeed_kts = {e['airspeed_kts']!r}, engage.climb_fpm = "
                          f"{e['climb_fpm']!r}: the aircraft cannot fly steadily there ({exc})") from None
    fdm[profile.pitch_trim_cmd] = t0.elevator
    fdm[profile.elevator_cmd] = te.elevator - t0.elevator
    return te


def run_scenario(s: Scenario, *, controller: str | None = None, estimator: str | None = None,
                 log_path: str | Path | None = None, log: bool = True,
                 fuzzy_rules_text: str | None = None, native_loop: bool = True) -> RunResult:
    """Fly scenario s on JSBSim and return what happened (metrics from the flown frames).

    Parameters
    ----------
    controller, estimator : str, optional
        Override the scenario's choice.
    log_path : path, optional
        Where the MCAP goes (default runs/<scenario>-<controller>-seed<seed>.mcap).
    log : bool
        False skips the MCAP (benchmarks of the loop without logging).
    fuzzy_rules_text : str, optional
        The profile's fuzzy.rules file's contents, instead of the file (`prepare`).
    native_loop : bool
        True (the default) flies the frames in compiled calls that call JSBSim's C++ entry
        points directly, where `autopilot.plant.native.bind` finds them; False, or where it
        does not, through JSBSim's Python API frame by frame (the same bits).
    """
    wall0 = time.perf_counter()
    if controller is not None or estimator is not None:
        changes = {}
        if controller is not None:
            changes["scenario.controller"] = controller
        if estimator is not None:
            changes["scenario.estimator"] = estimator
        s = s.with_options(**changes)
    profile, t0, model, lateral, session = prepare(s, fuzzy_rules_text=fuzzy_rules_text)
    try:
        return _fly(s, profile, t0, model, session, log_path=log_path, log=log, wall0=wall0,
                    lateral=lateral, native_loop=native_loop)
    finally:
        session.close()


def _fly(s, profile, t0, model, session, *, log_path, log, wall0, lateral=None,
         native_loop=True) -> RunResult:
    fdm = session.fdm
    dt = session.dt_s
    n = s.frames
    ap = build_autopilot(s.controller, profile, model, dt=dt)
    if isinstance(ap, JSBSimAltitudeHold):
        session.check_properties(ap.PROPERTIES, source=f"{profile.path}: jsbsim-ap")
        ap.attach(fdm)
    sched = None
    if s.schedule == "scheduled":   # issue 10: K, N and trim from the flight condition, each frame
        from autopilot.controllers.schedule import attach_schedule
        sched = attach_schedule(ap, s, profile, configure=lambda probe: _configure(probe, s),
                                vc_kts=fdm[jp.VELOCITIES_VC_KTS], h_ft=fdm[jp.POSITION_H_SL_FT])
    te = getattr(session, "engage_trim", None)
    start = te if te is not None else t0      # the steady flight the run starts in
    el0 = start.elevator - t0.elevator         # its elevator, about the design trim's
    hold = None
    if s.lateral_mode == "hold":
        if lateral is None:
            raise ValueError("_fly: the lateral hold needs the lateral model from prepare()")
        heading = start.psi_rad if s.heading_deg is None else math.radians(s.heading_deg)
        hold = LateralHold(profile, lateral, dt=dt, heading_rad=heading, trim=start)
    if s.initial:
        x = list(start.x)
        x[0] += s.initial.get("du_fps", 0.0)
        x[2] += s.initial.get("dq_rad_s", 0.0)
        x[3] += s.initial.get("dtheta_rad", 0.0)
        set_state(fdm, x, psi_rad=start.psi_rad)
        fdm.run_ic()
    # [design] (issue 12): the steps are about the flown trim, the autopilot is about t0.
    h_ref, v_ref = reference_schedule(s, start if s.design_point is not None else t0, n, dt)
    shaper = None
    if s.shaping == "autopilot":
        vs_sel = vs_schedule(s, profile, n, dt)
        shaper = Shaper(profile, dt=dt, h_ft=fdm[jp.POSITION_H_SL_FT],
                        hdot_fps=fdm[jp.VELOCITIES_H_DOT_FPS], vt_fps=fdm[jp.VELOCITIES_VT_FPS],
                        elevator=el0, throttle=start.throttle, pitch_trim=t0.elevator,
                        backlash=not isinstance(ap, JSBSimAltitudeHold))
    engage_miss = None
    if te is not None:
        # Bumpless: the integrators take the values that make the first frame command what
        # the aircraft is flying with (autopilot/controllers/engage.py).
        x0 = (fdm[jp.VELOCITIES_U_FPS], fdm[jp.VELOCITIES_W_FPS], fdm[jp.VELOCITIES_Q_RAD_SEC],
              fdm[jp.ATTITUDE_THETA_RAD], fdm[jp.POSITION_H_SL_FT], fdm[jp.VELOCITIES_VT_FPS])
        refs = ((x0[4], x0[5], fdm[jp.VELOCITIES_H_DOT_FPS]) if shaper is not None
                else (h_ref[0], v_ref[0], 0.0))
        if hasattr(ap, "start_at"):
            ap.start_at(x0[5])
        engage_miss = engage(ap, x0 + refs, el0, te.throttle)
    sensors, est = build_estimation(s, model, dt)
    plan = frame.FramePlan(s, profile, t0, start, dt, n, ap=ap, hold=hold, shaper=shaper,
                           vs_sel=vs_sel if shaper is not None else None, h_ref=h_ref,
                           v_ref=v_ref, sched=sched,
                           el_hold=_input_schedule(s, "elevator", n, dt),
                           thr_hold=_input_schedule(s, "throttle", n, dt),
                           el_pulse=_disturbance_schedule(s, "elevator_pulse", n, dt),
                           sensors=sensors, est=est)
    del h_ref, v_ref     # copied into the plan's schedule; 16 bytes a frame less at the peak
    base_wind = s.atmosphere.get("wind_down_fps", 0.0)
    if base_wind:
        fdm[jp.ATMOSPHERE_WIND_DOWN_FPS] = base_wind
    gust = _disturbance_schedule(s, "vertical_gust", n, dt)
    nodes = [session.node(p) for p in _READ]
    (g_u, g_w, g_q, g_th, g_h, g_vt, g_al, g_agl, g_v, g_p, g_r, g_phi, g_psi, g_beta, g_nz,
     g_hdot, g_vc) = [nd.get_double_value for nd in nodes]
    set_el = session.node(profile.elevator_cmd).set_double_value
    set_thr = session.node(profile.throttle_cmd).set_double_value
    set_ail = session.node(profile.aileron_cmd).set_double_value
    set_rud = session.node(profile.rudder_cmd).set_double_value
    jsbsim_ap = isinstance(ap, JSBSimAltitudeHold)
    ap_el = session.node(jp.AP_ELEVATOR_CMD).get_double_value if jsbsim_ap else None
    # The vertical wind each frame of a gust (the same sums either loop writes).
    wind = frame.NO_WIND if gust is None else base_wind + gust
    set_wind = (session.node(jp.ATMOSPHERE_WIND_DOWN_FPS).set_double_value if gust is not None
                else None)
    run = fdm.run
    nat = None if not native_loop else native.bind(
        fdm, nodes, [session.node(p) for p in (profile.elevator_cmd, profile.throttle_cmd,
                                               profile.aileron_cmd, profile.rudder_cmd)],
        wind=session.node(jp.ATMOSPHERE_WIND_DOWN_FPS) if gust is not None else None,
        ap_setpoint=session.node(jp.AP_ALTITUDE_SETPOINT) if jsbsim_ap else None,
        ap_elevator=session.node(jp.AP_ELEVATOR_CMD) if jsbsim_ap else None)
    t_ns = np.rint(np.arange(n) * 1e9 / s.rate_hz).astype(np.int64)   # as round(k * 1e9 / rate)
    cols = plan.cols
    st, pa, tab, aux, stab, table = plan.args
    if sensors is None:
        kernel = frame.frame_truth
        extra = ()
    else:
        kernel = frame.frame_sensed
        extra = plan.sensed()
    lat = hold is not None
    if s.initial:
        # A perturbation that puts the aircraft outside the envelope would end the run at
        # frame 0, with a log of nothing: refused here, before the log is opened.
        code = frame._envelope(aux, g_u(), g_w(), g_q(), g_th(), g_h(), g_vt(), g_al(), g_agl(),
                               g_phi(), g_nz())
        if code:
            given = ", ".join(f"{k} = {v!r}" for k, v in s.initial.items() if v) or "(none)"
            raise ConfigError(f"{s.source}: initial: {given}: the aircraft would start outside "
                              f"the {profile.name} envelope ({_TERMINATION[code].value}); "
                              "expected a perturbation it can fly from")

    writer = None
    path = None
    if log:
        path = Path(log_path) if log_path is not None else default_log_path(s, s.controller)
        path.parent.mkdir(parents=True, exist_ok=True)
        topics = {FRAME_TOPIC: FRAME_FIELDS}
        if sensors is not None:
            topics[MEASUREMENT_TOPIC] = MEASUREMENT_FIELDS
        if est is not None:
            topics[ESTIMATE_TOPIC] = ESTIMATE_FIELDS
        writer = RunLogWriter(path, topics=topics, metadata=_metadata(s),
                              attachments=_attachments(s, profile, t0, model, ap, hold, lateral, te))
    per_chunk = writer.frames_per_chunk() if writer is not None else n + 1
    logged = 0          # frames handed to the writer
    terminated = None
    frames = 0
    k = 0
    direct = None
    loop0 = time.perf_counter()
    try:
        if nat is not None:
            # The frames in compiled calls, JSBSim called directly (autopilot.plant.native),
            # at most NATIVE_SPAN frames a call, so a Ctrl-C is taken promptly. With a writer
            # that lets it (RunLogWriter.direct), a call writes the log's full chunks itself,
            # at the frames the Python loop writes them, and the writer takes them in after
            # each call; with another writer (compression, say), a call a chunk, packed in
            # Python. A call leaves its last frame's step to the next (frame.fly_truth).
            fly = frame.fly_truth if sensors is None else frame.fly_sensed
            terrain = ap.terrain_ft if jsbsim_ap else 0.0
            jsb = nat.jsb
            direct = writer.direct(t_ns, plan.spans()) if writer is not None else None
            logargs = (*(frame.NO_LOG if direct is None else direct), t_ns)
            chunked = writer is not None and direct is None   # a call a chunk, as before
            while k < n:
                b = min(n, logged + per_chunk + 1 if chunked else k + NATIVE_SPAN)
                k, code, value = fly(st, pa, tab, aux, stab, table, k, b, jsb, wind, terrain,
                                     *logargs, *extra)
                frames = k
                if direct is not None:
                    writer.direct_sync()
                    logged = writer.frames
                if code:
                    terminated = _termination(plan, code, value, k, est)
                    break
                if chunked and k - 1 - logged == per_chunk:
                    # Frame k - 1 opens the next chunk: the full one goes to disk now.
                    writer.write_rows(t_ns[logged:k - 1], plan.rows(logged, k - 1), more=True)
                    logged = k - 1
            else:
                if n:
                    run()       # the last frame's step, as the Python loop takes it
        else:
            for k in range(n):
                code, el, thr, ail, rud = kernel(
                    st, pa, tab, aux, stab, table, k, g_u(), g_w(), g_q(), g_th(), g_h(),
                    g_vt(), g_al(), g_agl(), g_v(), g_p(), g_r(), g_phi(), g_psi(), g_beta(),
                    g_nz(), g_hdot(), g_vc(), *extra)
                if code:
                    terminated = _termination(plan, code, el, k, est)
                    break
                frames = k + 1
                set_el(el)
                set_thr(thr)
                if lat:
                    set_ail(ail)
                    set_rud(rud)
                if set_wind is not None:
                    set_wind(wind[k])
                if jsbsim_ap:
                    ap.fdm[jp.AP_ALTITUDE_SETPOINT] = cols[k, frame.COL_H_SHAPED] - ap.terrain_ft
                    cols[k, frame.COL_ELEVATOR] = ap_el()
                if k - logged == per_chunk:
                    # Row k opens the next chunk: the full one goes to disk now, packed at once.
                    writer.write_rows(t_ns[logged:k], plan.rows(logged, k), more=True)
                    logged = k
                run()
            else:
                k = n
        if writer is not None and frames > logged:
            writer.write_rows(t_ns[logged:frames], plan.rows(logged, frames))
            logged = frames
        loop_s = time.perf_counter() - loop0
        if est is not None:
            est.frame = frames
        data = plan.columns(frames, dt)
        limits = _command_limits(profile, t0, True)
        warnings = frame_warnings(data, commands=limits, saturation_warn_s=profile.saturation_warn_s,
                                  lateral_hold=hold is not None)
        if writer is not None:
            if engage_miss is not None:
                # How exactly the first frame took over the engage trim's commands.
                writer.event(0, "engage", f"first-frame commands within {engage_miss:.3g} of the "
                                          f"engage trim's (elevator {el0:+.4f}, throttle "
                                          f"{start.throttle:.4f})")
            if shaper is not None:
                for kc, mc in _mode_changes(data["mode"]):
                    writer.event(int(t_ns[kc]), "mode", Mode(int(mc)).name.lower())
            for wng in warnings:
                writer.event(int(round(wng.t_s * 1e9)), "warning", f"{wng.kind}: {wng.detail}")
            if terminated is not None:
                writer.event(int(t_ns[min(k, n - 1)]), "terminated", terminated)
    except KeyboardInterrupt as exc:   # Ctrl-C, or SIGTERM through the CLI's handler
        if nat is not None:
            # As far as the last call flew: the interruption can land before its result is
            # assigned, and the event is stamped at the last frame flown, as the Python
            # loop stamps it (replay --resim compares up to there).
            frames = max(frames, int(aux[frame.FLOWN]))
            k = max(k, frames - 1)
        if writer is not None:
            if direct is not None:
                writer.direct_sync()      # the chunks the compiled loop wrote
            logged = writer.frames
            if frames > logged:   # every frame flown so far goes into the log
                writer.write_rows(t_ns[logged:frames], plan.rows(logged, frames))
            writer.event(int(t_ns[min(k, n - 1)]) if n else 0, "interrupted", interruption(exc))
        raise
    finally:
        if writer is not None:
            writer.finish()
    metrics = frame_metrics(data, commands=limits)
    return RunResult(scenario=s.name, controller=s.controller, estimator=s.estimator,
                     aircraft=s.aircraft, seed=s.seed, frames=frames, sim_time_s=frames * dt,
                     terminated=terminated, log=str(path) if path else None, metrics=metrics,
                     trim=t0, wall_time_s=time.perf_counter() - wall0, data=data,
                     warnings=tuple(warnings), envelope=frame_envelope(data),
                     lateral_mode="hold" if hold is not None else "free", frame_loop_s=loop_s,
                     engage_trim=te)


def _termination(plan: frame.FramePlan, code: int, value: float, k: int, est) -> str:
    """Why frame k ended the run: its code's Termination, or the filter's own message (the
    frame returns the filter's status as its elevator)."""
    if code == frame.Code.ESTIMATOR:
        return plan.estimator_failure(int(value), k, est)
    return _TERMINATION[code]


def _mode_changes(mode: np.ndarray) -> list[tuple[int, float]]:
    """(frame, mode) at every change of the shaping mode, the first frame's included."""
    prev = np.concatenate([[float(Mode.NONE)], mode[:-1]])
    return [(int(k), float(mode[k])) for k in np.flatnonzero(mode != prev)]


def _metadata(s: Scenario) -> dict[str, str]:
    return {"scenario_name": s.name, "scenario_source": s.source, "scenario_text": s.text,
            "seed": str(s.seed), "controller": s.controller, "estimator": s.estimator,
            "aircraft": s.aircraft, "rate_hz": repr(s.rate_hz), "duration_s": repr(s.duration_s),
            "scenario_doc": json.dumps(s.doc, sort_keys=True, default=str)}


def _attachments(s, profile, t0, model, ap, hold, lateral, te=None) -> dict[str, Any]:
    out = {"scenario.toml": s.text, "profile.toml": profile.text, "trim.json": t0.as_dict(),
           "model.json": model.as_dict()}
    if profile.fuzzy is not None and profile.fuzzy.rules_text is not None:
        # The profile's fuzzy.rules file as flown: replay --resim flies these rules again.
        out["fuzzy_rules.txt"] = profile.fuzzy.rules_text
    design = getattr(ap, "design", None)
    if design is not None:
        out["lqr.json"] = design.as_dict()
    if ap.name in LINEARISABLE:
        # The closed-loop design figures of `autopilot design` for this run's own trim.
        out["design.json"] = design_report(profile, model, ap, dt=1.0 / s.rate_hz).as_dict()
    if getattr(ap, "gain_schedule", None) is not None:
        out["schedule.json"] = ap.gain_schedule.as_dict()
    if lateral is not None:
        out["lateral_model.json"] = lateral.as_dict()
    if s.engage:
        out["engage.json"] = {"engage": dict(s.engage), "trim": te.as_dict() if te is not None else None}
    if s.design_point is not None:
        # trim.json is the design trim (the pitch trim the commands are about); this the flown one.
        out["design_point.json"] = {"design": dict(s.design), "flown_trim": te.as_dict()}
    if hold is not None:
        out["lateral.json"] = {**hold.design.as_dict(), "heading_rad": hold.heading_rad,
                               "heading_kp": profile.lateral.heading_kp,
                               "heading_ki": profile.lateral.heading_ki,
                               "bank_demand_max_deg": profile.lateral.bank_demand_max_deg}
    return out


def _command_limits(profile: AircraftProfile, t0: TrimPoint, lateral: bool) -> dict:
    return command_limits(profile.elevator_limits, profile.throttle_limits, t0.elevator,
                          aileron_limits=profile.aileron_limits if lateral else None,
                          rudder_limits=profile.rudder_limits if lateral else None,
                          trim_aileron=t0.aileron, trim_rudder=t0.rudder)
