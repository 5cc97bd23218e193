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
    speed     the airspeed demand moves toward its target at airspeed_accel_max_fps2.
    protection with the throttle at its upper limit in a climb, the vertical-speed limit
              shrinks linearly to zero as the calibrated airspeed falls through the band
              [vc_min, vc_min + band] (speed priority, as TECS's underspeed protection), or as
              the shaped reference runs ahead of the aircraft by lead_max_ft/2 to lead_max_ft
              (the power cannot give the selected climb: the reference waits, rather than
              leave the controller an ever-growing error); the same at idle in a descent
              against vc_max. The climb then proceeds at whatever rate the power gives.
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
from numba import njit

__all__ = ["Mode", "Shaper", "shape_step", "limit_step", "CAPTURE_FRACTION", "G_FPS2", "HOLD_FT"]

G_FPS2 = 32.174
#: The shaped reference's vertical acceleration as a fraction of the profile's
#: normal-acceleration increment limit: the rest is the tracking transient's headroom.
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


# Parameter slots.
(ACCEL, CLIMB_MAX, SINK_MAX, V_STEP, DT, VC_MIN, VC_MAX, BAND, THR_MIN, THR_MAX,
 EL_STEP, THR_STEP, LEAD, TAU) = range(14)
P_SLOTS = 14
# State slots.
(H_S, HD_S, V_S, MODE, EL_PREV, THR_PREV, PROTECT) = range(7)
S_SLOTS = 7

_MODE_HOLD = 1.0
_MODE_CLIMB = 2.0
_MODE_DESCENT = 3.0
_MODE_CAPTURE = 4.0
_MODE_SPEED = 5.0


@njit(cache=True)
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
    hd = st[HD_S]
    dv = a * dt
    if want > hd + dv:
        hd += dv
    elif want < hd - dv:
        hd -= dv
    else:
        hd = want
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
    v = st[V_S]
    step = pa[V_STEP]
    if vt_target > v + step:
        v += step
    elif vt_target < v - step:
        v -= step
    else:
        v = vt_target
    st[V_S] = v
    return h, hd, v, mode


@njit(cache=True)
def limit_step(st, pa, el, thr):
    """Rate limit the controller's commands: returns (el, thr); a NaN passes through."""
    if el == el:
        lo = st[EL_PREV] - pa[EL_STEP]
        hi = st[EL_PREV] + pa[EL_STEP]
        el = min(max(el, lo), hi)
        st[EL_PREV] = el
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
    """

    def __init__(self, profile, *, dt: float, h_ft: float, hdot_fps: float, vt_fps: float,
                 elevator: float, throttle: float) -> None:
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
        st = np.zeros(S_SLOTS)
        st[H_S] = h_ft
        st[HD_S] = hdot_fps
        st[V_S] = vt_fps
        st[MODE] = _MODE_HOLD
        st[EL_PREV] = elevator
        st[THR_PREV] = throttle
        self.params = pa
        self.state = st

    @property
    def protecting(self) -> bool:
        """True while the speed protection holds the vertical speed back."""
        return bool(self.state[PROTECT] > 0.0)

    def shape(self, h_target: float, vs_fps: float, vt_target: float, vc_kts: float,
              h_ft: float):
        return shape_step(self.state, self.params, h_target, vs_fps, vt_target, vc_kts, h_ft)

    def limit(self, el: float, thr: float):
        return limit_step(self.state, self.params, el, thr)
