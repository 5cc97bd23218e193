"""Command shaping in front of every controller: altitude preselect, capture, speed protection,
demand and command rate limits (issue 10; ``scenario.shaping = "autopilot"``).

A real autopilot does not hand a raw altitude step to its control laws. Certified GA
autopilots and ArduPilot/PX4 TECS fly a selected vertical speed, capture the target with a
limited normal acceleration, slew the throttle, and give way in vertical speed before they
give way in airspeed. This layer does that the same way for every controller, so the
comparison stays fair:

    altitude  h_s, hd_s: the shaped reference and its rate. hd_s moves toward
                  hd_des = sign(e) min(vs_limit, sqrt(2 a |e|)),  e = h_target - h_s,
              by at most a dt per frame, and h_s integrates it. That is the time-optimal
              profile with |h_s''| <= a: a climb (or descent) at the selected vertical speed,
              then a capture at constant vertical deceleration a, ending in an exponential
              approach hd = e / capture_tau_s (it starts vs x tau from the target: 25 ft at
              500 fpm with tau = 3 s, where GA autopilots start at about |VS|/5 = 100 ft; the
              tighter capture keeps a 100 ft step's settling under 20 s). In discrete time the
              braking rate solves |e| = v^2/2a + v dt/2. a = CAPTURE_FRACTION x nz_increment_max_g x g: the reference's own
              vertical acceleration leaves headroom below the normal-acceleration limit for
              the controller's tracking transient.
    speed     the airspeed demand moves toward its target at most at airspeed_accel_max_fps2,
              and its acceleration changes at most at the jerk j = CAPTURE_FRACTION x
              nz_increment_max_g x g^2 / V, V the faster of the demand and its target (the
              same time-optimal profile one derivative up, with the same discrete braking).
              A change da of the demanded along-track acceleration is flown, by a controller
              that trades speed on pitch, as a change da / g of flight path; at j that is a
              flight-path rate j / g, a normal-acceleration increment V j / g^2 of at most
              CAPTURE_FRACTION x nz_increment_max_g, the altitude reference's share. A demand
              that starts or stops accelerating at once asks for an impulse of pitch instead
              (PX4's TECS reference models are jerk-limited for the same reason).
    protection with the throttle at its upper limit in a climb, the vertical-speed limit
              shrinks linearly to zero as the calibrated airspeed falls through the band
              [vc_min, vc_min + band] (speed priority, as TECS's underspeed protection), or as
              the shaped reference runs ahead of the aircraft by lead_max_ft/2 to lead_max_ft
              (the power cannot give the selected climb: the reference waits, rather than
              leave the controller an ever-growing error); the same at idle in a descent
              against vc_max. The climb then proceeds at whatever rate the power gives.
    backlash  an elevator with play (the profile's commands.elevator_hysteresis_rad: the
              c172x's 0.05 rad, 0.11-0.12 of command) has most of it crossed by the layer, not
              by the control law: the controller's command is taken as the surface it wants
              (what a linkage without play would give), and when that is above (below) where
              the surface is, the servo is sent past it by backlash_compensation x half the
              play, so that it crosses that part of the play at the slew limit. Without it the
              surface stays put while the law's own command creeps across the play (2.5 s at
              a capture, measured on fpid-lqr on the c172x), the aircraft pitching meanwhile.
              The layer follows the actuator the profile declares (the surface map
              elevator_surface_rad, the first-order lag elevator_lag_per_s, then the play:
              JSBSim's actuator, to the bit) from the commands it sends, so it knows where the
              surface is. Crossing all of the play (1.0) makes every reversal 0.25 s of servo
              travel without surface motion, and the pitch loops hunt across the play at about
              1.5 Hz (cascade-pid and tecs the worst, at 0.3-0.6 g); the part left to the law
              (1 - compensation) is the dead band that keeps them off the slew limit (in a
              steady hold the servo still crosses the play a few times a minute; README).
    commands  the elevator and throttle commands of the controller are rate limited
              (elevator_rate_max_per_s, throttle_rate_max_per_s) before they reach JSBSim.

Modes, logged in ``/frame`` as ``mode`` and as ``/events`` on change: NONE (shaping off),
HOLD (on the target), CLIMB, DESCENT (at the vertical-speed limit or accelerating towards
it), CAPTURE (decelerating onto the target), SPEED (climbing or descending with the vertical
speed held back by the speed protection).

Both kernels are numba functions over named slots; their plain-Python reference is
``.py_func`` (tested bit for bit).
"""

from __future__ import annotations

import enum
import math

import numpy as np

from autopilot.kernel_cache import kernel

__all__ = ["Mode", "Shaper", "shape_step", "limit_step", "CAPTURE_FRACTION", "G_FPS2", "HOLD_FT"]

G_FPS2 = 32.174
#: The shaped reference's vertical acceleration, and the load factor the airspeed demand's
#: jerk stands for, as a fraction of the profile's normal-acceleration increment limit: the
#: rest is the tracking transient's headroom.
CAPTURE_FRACTION = 0.7
#: Within this distance (ft) of its target, at a rate below one frame's acceleration, the
#: shaped altitude is put on the target and the mode is HOLD.
HOLD_FT = 0.05


class Mode(enum.IntEnum):
    """The shaping layer's vertical mode (the ``mode`` field of ``/frame``)."""

    NONE = 0
    HOLD = 1
    CLIMB = 2
    DESCENT = 3
    CAPTURE = 4
    SPEED = 5       # climbing or descending with the vertical speed held back to protect airspeed


# Parameter slots. V_JERK: the airspeed demand's jerk times V (ft^2/s^4). BL_*: the backlash
# compensation (BL_HALF = 0: none): half the play (rad), the part of it the servo is sent
# beyond the wanted surface (rad), the pitch trim the elevator command is about, the surface
# map's rad per unit command below and above zero, the lag's two coefficients (BL_CA = 0: no
# lag).
(ACCEL, CLIMB_MAX, SINK_MAX, V_STEP, DT, VC_MIN, VC_MAX, BAND, THR_MIN, THR_MAX,
 EL_STEP, THR_STEP, LEAD, TAU, V_JERK, BL_HALF, BL_LEAD, BL_TRIM, BL_KDN, BL_KUP, BL_CA,
 BL_CB) = range(22)
P_SLOTS = 22
# State slots. VD_S: the airspeed demand's rate (ft/s^2). BL_IN, BL_LAG, BL_Y: the declared
# actuator's last input, lag output and surface (the play's output, before JSBSim's bias), rad.
(H_S, HD_S, V_S, MODE, EL_PREV, THR_PREV, PROTECT, VD_S, BL_IN, BL_LAG, BL_Y) = range(11)
S_SLOTS = 11
#: Within this many ft/s of its target, at a rate below one frame's jerk, the airspeed demand
#: is put on the target.
HOLD_FPS = 1e-3

_MODE_HOLD = 1.0
_MODE_CLIMB = 2.0
_MODE_DESCENT = 3.0
_MODE_CAPTURE = 4.0
_MODE_SPEED = 5.0


@kernel
def shape_step(st, pa, h_target, vs_fps, vt_target, vc_kts, h_ft):
    """One frame of the reference shaping: returns (h_s, hd_s, v_s, mode).

    vs_fps is the selected vertical speed (> 0, ft/s) of the current altitude change;
    vc_kts the calibrated airspeed and h_ft the altitude now. Uses the last limited throttle
    (state) for the speed protection.
    """
    a = pa[ACCEL]
    dt = pa[DT]
    e = h_target - st[H_S]
    up = min(vs_fps, pa[CLIMB_MAX])
    down = min(vs_fps, pa[SINK_MAX])
    # Speed protection: give way in vertical speed, not in airspeed.
    prot = 1.0
    thr = st[THR_PREV]
    lead = st[H_S] - h_ft
    if thr >= pa[THR_MAX] - 1e-6 and e > 0.0:
        # Power-limited: the airspeed nears its floor, or the aircraft cannot keep up.
        prot = min((vc_kts - pa[VC_MIN]) / pa[BAND], (2.0 * pa[LEAD] - lead) / pa[LEAD])
    elif thr <= pa[THR_MIN] + 1e-6 and e < 0.0:
        prot = min((pa[VC_MAX] - vc_kts) / pa[BAND], (2.0 * pa[LEAD] + lead) / pa[LEAD])
    if prot < 0.0:
        prot = 0.0
    elif prot > 1.0:
        prot = 1.0
    st[PROTECT] = 1.0 - prot
    up *= prot if e > 0.0 else 1.0
    down *= prot if e < 0.0 else 1.0
    # The fastest rate from which a deceleration of a per frame still stops on the target
    # (discrete time: |e| = v^2 / 2a + v dt / 2), and the final approach |e| / tau (an
    # exponential capture: a lagging aircraft's error decays with it instead of overshooting
    # the corner of a constant-deceleration stop).
    half = 0.5 * a * dt
    brake = math.sqrt(half * half + 2.0 * a * abs(e)) - half
    land = abs(e) / max(pa[TAU], dt)
    limit = up if e > 0.0 else down
    if e > 0.0:
        want = min(up, brake, land)
    elif e < 0.0:
        want = -min(down, brake, land)
    else:
        want = 0.0
    dv = a * dt
    hd = _toward(st[HD_S], want, dv)
    h = st[H_S] + hd * dt
    if abs(h_target - h) <= HOLD_FT and abs(hd) <= dv:
        # On the target: hold it (the last HOLD_FT of the exponential approach is a step of
        # the reference too small to fly; the rate's last step is at most dv).
        h = h_target
        hd = 0.0
        mode = _MODE_HOLD
    elif min(brake, land) < limit and hd * e > 0.0 and abs(hd) < abs(st[HD_S]):
        mode = _MODE_CAPTURE
    elif hd > 0.0:
        mode = _MODE_CLIMB
    elif hd < 0.0:
        mode = _MODE_DESCENT
    else:
        mode = _MODE_HOLD
    if st[PROTECT] > 0.0 and h_target != h:
        mode = _MODE_SPEED
    st[H_S] = h
    st[HD_S] = hd
    st[MODE] = mode
    v, vd = _speed(pa, vt_target, st[V_S], st[VD_S], dt)
    st[V_S] = v
    st[VD_S] = vd
    return h, hd, v, mode


@kernel
def _toward(x, target, step):
    """``x`` moved toward ``target`` by at most ``step`` (the rate limit of both profiles)."""
    if target > x + step:
        return x + step
    if target < x - step:
        return x - step
    return target


@kernel
def _speed(pa, target, v, vd, dt):
    """The airspeed demand one frame on: (v, its rate), with |rate| <= the acceleration limit
    and the rate moving at most the jerk per s (the module docstring's speed profile)."""
    # At the faster of the demand and its target: a jerk that does not fall while the demand
    # speeds up, so the braking it plans for is there at the end (and the load factor it
    # stands for, V j / g^2, is at most its share).
    j = pa[V_JERK] / max(v, target, 1.0)
    dj = j * dt
    e = target - v
    if abs(e) <= HOLD_FPS and abs(vd) <= dj:
        return target, 0.0
    half = 0.5 * j * dt
    brake = math.sqrt(half * half + 2.0 * j * abs(e)) - half
    want = min(pa[V_STEP] / dt, brake)
    if e < 0.0:
        want = -want
    vd = _toward(vd, want, dj)
    return v + vd * dt, vd


@kernel
def _surface(pa, cmd):
    """The surface angle (rad, before the play) of an elevator command about the trim."""
    x = min(max(cmd + pa[BL_TRIM], -1.0), 1.0)      # JSBSim's pitch-trim-sum clip
    return x * (pa[BL_KUP] if x >= 0.0 else pa[BL_KDN])


@kernel
def _command(pa, rad):
    """The elevator command about the trim that the surface map takes to ``rad``."""
    return rad / (pa[BL_KUP] if rad >= 0.0 else pa[BL_KDN]) - pa[BL_TRIM]


@kernel
def _backlash(st, pa, el):
    """The servo command for the controller's ``el`` (the surface it wants): past that surface
    by BL_LEAD on the side the surface has to move to, where it was if it is there."""
    want = _surface(pa, el)
    if want > st[BL_Y]:
        return _command(pa, want + pa[BL_LEAD])
    if want < st[BL_Y]:
        return _command(pa, want - pa[BL_LEAD])
    return st[EL_PREV]


@kernel
def _follow_actuator(st, pa, el):
    """The declared actuator driven by the command sent: its lag (Tustin, as JSBSim's), then
    the play (the output moves only once the input is half the play beyond it)."""
    x = _surface(pa, el)
    lagged = x
    if pa[BL_CA] != 0.0:
        lagged = pa[BL_CA] * (x + st[BL_IN]) + pa[BL_CB] * st[BL_LAG]
    st[BL_IN] = x
    st[BL_LAG] = lagged
    y = st[BL_Y]
    if lagged > y:
        y = max(y, lagged - pa[BL_HALF])
    elif lagged < y:
        y = min(y, lagged + pa[BL_HALF])
    st[BL_Y] = y


@kernel
def limit_step(st, pa, el, thr):
    """The controller's commands as sent: the elevator through the backlash compensation (a
    profile that declares play), then both rate limited. Returns (el, thr); a NaN passes
    through."""
    if el == el:
        if pa[BL_HALF] > 0.0:
            el = _backlash(st, pa, el)
        lo = st[EL_PREV] - pa[EL_STEP]
        hi = st[EL_PREV] + pa[EL_STEP]
        el = min(max(el, lo), hi)
        st[EL_PREV] = el
        if pa[BL_HALF] > 0.0:
            _follow_actuator(st, pa, el)
    if thr == thr:
        lo = st[THR_PREV] - pa[THR_STEP]
        hi = st[THR_PREV] + pa[THR_STEP]
        thr = min(max(thr, lo), hi)
        st[THR_PREV] = thr
    return el, thr


class Shaper:
    """The shaping layer of one run, initialised from the state the aircraft is in.

    Parameters
    ----------
    profile : AircraftProfile
        Its ``shaping`` limits.
    dt : float
        Frame period, s.
    h_ft, hdot_fps, vt_fps : float
        Where the aircraft is at engagement: the shaped references start there, so nothing
        jumps (bumpless).
    elevator, throttle : float
        The commands at engagement (elevator about the pitch trim).
    pitch_trim : float
        The pitch trim the elevator command is about (the design trim's): the backlash
        compensation maps the sum onto the surface.
    backlash : bool
        False: no backlash compensation whatever the profile declares (an elevator the
        harness does not command: jsbsim-ap's stock hold writes its own).
    """

    def __init__(self, profile, *, dt: float, h_ft: float, hdot_fps: float, vt_fps: float,
                 elevator: float, throttle: float, pitch_trim: float = 0.0,
                 backlash: bool = True) -> None:
        g = profile.shaping
        pa = np.zeros(P_SLOTS)
        pa[ACCEL] = CAPTURE_FRACTION * g.nz_increment_max_g * G_FPS2
        pa[CLIMB_MAX] = g.climb_max_fpm / 60.0
        pa[SINK_MAX] = g.sink_max_fpm / 60.0
        pa[V_STEP] = g.airspeed_accel_max_fps2 * dt
        pa[DT] = dt
        pa[VC_MIN] = g.vc_min_kts
        pa[VC_MAX] = g.vc_max_kts
        pa[BAND] = g.protection_band_kts
        pa[THR_MIN], pa[THR_MAX] = profile.throttle_limits
        pa[EL_STEP] = g.elevator_rate_max_per_s * dt
        pa[THR_STEP] = g.throttle_rate_max_per_s * dt
        pa[LEAD] = g.lead_max_ft / 2.0
        pa[TAU] = g.capture_tau_s
        pa[V_JERK] = CAPTURE_FRACTION * g.nz_increment_max_g * G_FPS2 * G_FPS2
        play = profile.elevator_hysteresis_rad if backlash else 0.0
        if play > 0.0 and g.backlash_compensation > 0.0:
            down, up = profile.elevator_surface_rad
            pa[BL_HALF] = 0.5 * play
            pa[BL_LEAD] = g.backlash_compensation * 0.5 * play
            pa[BL_TRIM] = pitch_trim
            pa[BL_KDN] = -down
            pa[BL_KUP] = up
            lag = profile.elevator_lag_per_s
            if lag > 0.0:
                pa[BL_CA] = dt * lag / (2.0 + dt * lag)
                pa[BL_CB] = (2.0 - dt * lag) / (2.0 + dt * lag)
        st = np.zeros(S_SLOTS)
        st[H_S] = h_ft
        st[HD_S] = hdot_fps
        st[V_S] = vt_fps
        st[MODE] = _MODE_HOLD
        st[EL_PREV] = elevator
        st[THR_PREV] = throttle
        if pa[BL_HALF] > 0.0:
            # JSBSim's trim leaves the actuator at rest on its input: the surface mid-play.
            st[BL_IN] = st[BL_LAG] = st[BL_Y] = _surface(pa, elevator)
        self.params = pa
        self.state = st

    @property
    def surface_rad(self) -> float:
        """The elevator surface (rad, before JSBSim's bias) as the layer follows it; NaN
        without a backlash compensation."""
        return float(self.state[BL_Y]) if self.params[BL_HALF] > 0.0 else math.nan

    @property
    def protecting(self) -> bool:
        """True while the speed protection holds the vertical speed back."""
        return bool(self.state[PROTECT] > 0.0)

    def shape(self, h_target: float, vs_fps: float, vt_target: float, vc_kts: float,
              h_ft: float):
        return shape_step(self.state, self.params, h_target, vs_fps, vt_target, vc_kts, h_ft)

    def limit(self, el: float, thr: float):
        return limit_step(self.state, self.params, el, thr)
