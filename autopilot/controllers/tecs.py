"""tecs: a total-energy control system (TECS) for the longitudinal axis, after ArduPilot's
AP_TECS and PX4's TECS, written here from their published structure (no code copied).

Everything is in feet and seconds; specific energies are normalised by g (as PX4 and
ArduPilot do with their "per g" rates), so an energy rate is in ft/s of climb:

    STE rate = hdot + V Vdot / g          (specific total energy rate / g)
    SEB rate = w_h hdot - w_v V Vdot / g  (specific energy balance rate / g)

with SPDWEIGHT = k in [0, 2] setting w_v = min(k, 1), w_h = min(2 - k, 1).

One frame:

1. **Demands.** The altitude reference goes through a second-order height reference
   (two poles at 1/hgt_dem_tc_s, its rate clipped to [-sink_max, climb_max] and its
   acceleration to the vertical-acceleration limit); the climb limit is wound down while
   the aircraft cannot follow (pitch or throttle saturated in the climbing direction) and
   back up otherwise, as AP_TECS's climb/sink scalers do. The airspeed demand is clipped
   to [TASmin, TASmax] (TASmin in underspeed) and, as in PX4, not rate-limited: AP_TECS
   also rate-limits it, and with both limits the speed recovery from 15 kt slow lagged the
   climb (flown: the climb began with the speed still 14 ft/s short).
2. **Rate set points** (PX4): hdot_sp = (h_dem - h) / alt_tc + ff hdot_dem, clipped to the
   climb and sink limits; Vdot_sp = (V_dem - V) / tas_tc, clipped to half the total energy
   rate limits (ste_rate_min_fps, ste_rate_max_fps) times g / V. PX4's form without
   AP_TECS's high-pass on Vdot (which removes an accelerometer bias we do not have).
3. **Throttle** from the STE rate: error = clip(STE_sp) - STE (the estimate low-passed with
   ste_rate_tc_s); throttle = trim feedforward (PX4's piecewise map: trim at zero, full at
   ste_rate_max_fps, idle at ste_rate_min_fps) + thr_damp * error / range + integrator
   (thr_integ_gain * error / range, frozen in the saturating direction and while
   underspeed). Underspeed (AP_TECS: TAS below 0.9 TASmin with the throttle demand at
   95 % of maximum; kept while below the demanded height; left above 1.15 TASmin after
   3 s): full throttle, SPDWEIGHT = 2 and the speed demand at TASmin.
4. **Pitch** from the SEB rate: pitch demand = trim pitch + (pitch_damp * error +
   seb_ff * SEB_sp) / V + integrator (pitch_integ_gain * error / V, frozen when the demand
   or the elevator is saturated in that direction), clipped to the pitch limits and
   rate-limited to dt * vert_acc / V (PX4 and AP_TECS divide by V g: here g is in the
   normalisation).
5. **Pitch attitude** (the attitude controller of PX4 and ArduPilot, written simply here):
   elevator = k_theta (theta - theta_dem) + k_q q about JSBSim's pitch trim (the
   feedforward). JSBSim's positive elevator command is trailing edge down, nose down,
   hence the signs. The pitch integrator's freeze on a saturated elevator (4.) is this
   loop's anti-windup.

**Bumpless engagement** (issue 10; `TECS.start_at`, then `autopilot.controllers.engage`
sets the pitch and throttle integrators by Newton on the first frame). PX4 and AP_TECS start
the pitch demand at the pitch attitude, because their attitude loops carry the trim
elevator in an integrator of their own; this attitude loop is proportional about the design
trim's elevator, so that start commanded the design trim's elevator whatever the aircraft was
flying with, and the pitch demand's rate limit kept the engage step from moving the first
frame's elevator at all (measured at 4,700 ft / 110 KCAS / 500 fpm on the c172p: 0.035 of
elevator off the engage trim, the pitch integrator left at 0, 1 deg of pitch demand to slew).
Engaged, the first frame's pitch demand is the unconstrained one, so the pitch integrator
alone sets the first elevator and the demand starts where it stays. The height reference
starts at the aircraft with its climb rate; behind a reference that climbs at hdot_ref its
steady state lags by 2 hdot_ref / omega (33 ft at 500 fpm), and starting without that lag it
built it by cutting its climb-rate demand to about a quarter (500 to 130 fpm in 3 s: the
aircraft levelled off, 0.12 g). Engaged, its input leads by that lag, washed out with the
height loop's time constant alt_tc_s, so the lag builds over it instead. A fresh start has
no lead and is bit for bit as before.

Vdot: the interface gives no accelerometer, so Vdot is the rate state of a second-order
filter on the true airspeed alone (AP_TECS's speed complementary filter with the
along-track acceleration input removed: poles at spd_omega_rad_s, damping 1/sqrt(2)), a
lag of about 0.7 s. hdot is the kinematic u sin(theta) - w cos(theta) (wings level).

The six logged gains: alt_kp = 1/alt_tc (hdot demand per ft of height error, 1/s),
alt_ki = pitch integrator gain, alt_kd = pitch damping; spd_kp = 1/tas_tc (Vdot demand per
ft/s of speed error, 1/s), spd_ki = throttle integrator gain, spd_kd = throttle damping.
"""

from __future__ import annotations

import math

import numpy as np

from autopilot.errors import ConfigError
from autopilot.kernel_cache import kernel

__all__ = ["TECS", "tecs_step", "N_PARAMS", "N_STATE"]

G_FPS2 = 32.174
KT_FPS = 1.6878098571011957   # one knot in ft/s

# Parameter slots.
(DT, THETA0, THR0, EL_MIN, EL_MAX, THR_MIN, THR_MAX, ALT_GAIN, TAS_GAIN, ALT_FF, CLIMB_MAX,
 SINK_MAX, STE_MAX, STE_MIN, STE_ALPHA, THR_DAMP, THR_KI, PITCH_DAMP, PITCH_KI, SEB_FF,
 SPD_WEIGHT, VERT_ACC, PITCH_MIN, PITCH_MAX, TAS_MIN, TAS_MAX, REF_WN, REF_ALPHA,
 SPD_OMEGA, K_THETA, K_Q, US_HOLD) = range(32)
N_PARAMS = 32

# State slots.
(INIT, VT_F, VDOT, STE_F, H_DEM, HDOT_DEM, VT_DEM, THR_I, PITCH_I, PITCH_DEM, PITCH_UNC,
 THR_CMD, THR_SAT, EL_SAT, UNDERSPEED, US_TIME, CLIMB_SCALE, SINK_SCALE, LEAD_W) = range(19)
N_STATE = 19
#: st[INIT] before the first frame of a bumpless engagement (`TECS.start_at`); 0.0 is a fresh
#: start, 1.0 running. LEAD_W: the weight of the engaged height reference's lead, 1 at
#: engagement, washed out at alt_gain (0 on a fresh start).
ENGAGING = 2.0


@kernel
def _clip(x, lo, hi):
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@kernel
def _init_state(st, pa, theta, h, vt, hdot):
    """The first frame: filters and demands start at the flown state, throttle at trim."""
    st[INIT] = 1.0
    st[VT_F] = vt
    st[VDOT] = 0.0
    st[STE_F] = hdot
    st[H_DEM] = h
    st[HDOT_DEM] = hdot
    st[VT_DEM] = vt
    st[PITCH_DEM] = theta
    st[PITCH_UNC] = theta
    st[THR_CMD] = pa[THR0]
    st[CLIMB_SCALE] = 1.0
    st[SINK_SCALE] = 1.0


@kernel
def _underspeed(st, pa, vt, h, tas_min, dt):
    """1.0 while underspeed (AP_TECS), else 0.0; kept in st[UNDERSPEED]."""
    us = st[UNDERSPEED]
    st[US_TIME] += dt
    if us != 0.0 and vt >= 1.15 * tas_min and st[US_TIME] > pa[US_HOLD]:
        us = 0.0
    if (vt < 0.9 * tas_min and st[THR_CMD] >= 0.95 * pa[THR_MAX]) or (h < st[H_DEM] and us != 0.0):
        us = 1.0
        if vt < 0.9 * tas_min:
            st[US_TIME] = 0.0
    else:
        us = 0.0
    st[UNDERSPEED] = us
    return us


@kernel
def _height_demand(st, pa, h_ref, hdot_ref, dt):
    """The height reference's rate this frame (step 1); st[H_DEM] moved on by it."""
    a = pa[REF_ALPHA]
    climb_sat = st[PITCH_UNC] > pa[PITCH_MAX] or st[THR_SAT] > 0.0
    sink_sat = st[PITCH_UNC] < pa[PITCH_MIN] or st[THR_SAT] < 0.0
    if climb_sat and st[HDOT_DEM] > 0.0:
        st[CLIMB_SCALE] *= 1.0 - a
    elif sink_sat and st[HDOT_DEM] < 0.0:
        st[SINK_SCALE] *= 1.0 - a
    else:
        st[CLIMB_SCALE] = st[CLIMB_SCALE] * (1.0 - a) + a
        st[SINK_SCALE] = st[SINK_SCALE] * (1.0 - a) + a
    climb_lim = pa[CLIMB_MAX] * st[CLIMB_SCALE]
    sink_lim = pa[SINK_MAX] * st[SINK_SCALE]
    wn = pa[REF_WN]
    # Engaged: lead by the ramp lag of this filter (2 hdot_ref / wn), washed out (docstring).
    lead = 2.0 * hdot_ref / wn * st[LEAD_W]
    st[LEAD_W] *= 1.0 - dt * pa[ALT_GAIN]
    acc = wn * wn * (h_ref + lead - st[H_DEM]) - 2.0 * wn * st[HDOT_DEM]
    acc = _clip(acc, -pa[VERT_ACC], pa[VERT_ACC])
    hd_dem = _clip(st[HDOT_DEM] + acc * dt, -sink_lim, climb_lim)
    st[HDOT_DEM] = hd_dem
    st[H_DEM] += hd_dem * dt
    return hd_dem


@kernel
def _throttle(st, pa, ste_sp_raw, ste, us, ste_min, ste_max, dt):
    """The throttle from the total energy rate (step 3)."""
    st[STE_F] += pa[STE_ALPHA] * (ste - st[STE_F])
    ste_sp = _clip(ste_sp_raw, ste_min, ste_max)
    ste_err = ste_sp - st[STE_F]
    to_thr = 1.0 / (ste_max - ste_min)
    thr0 = pa[THR0]
    if ste_sp >= 0.0:
        thr_ff = thr0 + ste_sp * (pa[THR_MAX] - thr0) / ste_max
    else:
        thr_ff = thr0 + ste_sp * (thr0 - pa[THR_MIN]) / -ste_min
    di = ste_err * pa[THR_KI] * dt * to_thr
    if us != 0.0:
        di = 0.0
    if st[THR_SAT] > 0.0 and di > 0.0:
        di = 0.0
    elif st[THR_SAT] < 0.0 and di < 0.0:
        di = 0.0
    st[THR_I] += di
    thr = thr_ff + ste_err * pa[THR_DAMP] * to_thr + st[THR_I]
    if us != 0.0:
        thr = pa[THR_MAX]
    if thr >= pa[THR_MAX]:
        thr = pa[THR_MAX]
        st[THR_SAT] = 1.0
    elif thr <= pa[THR_MIN]:
        thr = pa[THR_MIN]
        st[THR_SAT] = -1.0
    else:
        st[THR_SAT] = 0.0
    st[THR_CMD] = thr
    return thr


@kernel
def _pitch_and_elevator(st, pa, theta, q, spe_sp, ske_sp, spe, ske, v, us, dt, engaging):
    """The pitch demand from the energy balance rate (step 4) and its elevator (step 5)."""
    k = 2.0 if us != 0.0 else pa[SPD_WEIGHT]
    w_v = k if k < 1.0 else 1.0
    w_h = 2.0 - k if 2.0 - k < 1.0 else 1.0
    seb_sp = spe_sp * w_h - ske_sp * w_v
    seb_err = seb_sp - (spe * w_h - ske * w_v)
    dpi = seb_err * pa[PITCH_KI] / v * dt
    # Freeze where the pitch demand or the elevator is saturated (nose up: el at its min).
    if dpi > 0.0 and (st[PITCH_DEM] >= pa[PITCH_MAX] or st[EL_SAT] < 0.0):
        dpi = 0.0
    elif dpi < 0.0 and (st[PITCH_DEM] <= pa[PITCH_MIN] or st[EL_SAT] > 0.0):
        dpi = 0.0
    st[PITCH_I] += dpi
    unc = pa[THETA0] + (seb_err * pa[PITCH_DAMP] + pa[SEB_FF] * seb_sp) / v + st[PITCH_I]
    st[PITCH_UNC] = unc
    step = dt * pa[VERT_ACC] / v
    prev = unc if engaging else st[PITCH_DEM]
    pd = _clip(unc, prev - step, prev + step)
    pd = _clip(pd, pa[PITCH_MIN], pa[PITCH_MAX])
    st[PITCH_DEM] = pd

    # Pitch attitude: P on the pitch error, D on q, about the trim (nose down positive).
    el = pa[K_THETA] * (theta - pd) + pa[K_Q] * q
    if el >= pa[EL_MAX]:
        el = pa[EL_MAX]
        st[EL_SAT] = 1.0
    elif el <= pa[EL_MIN]:
        el = pa[EL_MIN]
        st[EL_SAT] = -1.0
    else:
        st[EL_SAT] = 0.0
    return el


@kernel
def tecs_step(st, pa, u, w, q, theta, h, vt, h_ref, vt_ref, hdot_ref):
    """One frame of the TECS law: returns (elevator, throttle, 6 gains).

    st : (N_STATE,) float64, updated in place; pa : (N_PARAMS,) float64.
    A non-finite input gives NaN commands and leaves the state as it was.
    """
    g6 = (pa[ALT_GAIN], pa[PITCH_KI], pa[PITCH_DAMP], pa[TAS_GAIN], pa[THR_KI], pa[THR_DAMP])
    s = u + w + q + theta + h + vt + h_ref + vt_ref + hdot_ref
    if s - s != 0.0:
        return (np.nan, np.nan, g6[0], g6[1], g6[2], g6[3], g6[4], g6[5])
    dt = pa[DT]
    hdot = u * math.sin(theta) - w * math.cos(theta)
    engaging = st[INIT] == ENGAGING
    if st[INIT] != 1.0:
        _init_state(st, pa, theta, h, vt, hdot)
        st[LEAD_W] = 1.0 if engaging else 0.0

    # Airspeed and its rate: second-order filter on vt (no accelerometer in the interface).
    om = pa[SPD_OMEGA]
    e_v = vt - st[VT_F]
    st[VDOT] += e_v * om * om * dt
    st[VT_F] += (st[VDOT] + e_v * om * 1.4142135623730951) * dt
    vdot = st[VDOT]
    v = vt if vt > 1.0 else 1.0

    # Energy rate limits (per g): the throttle range spans ste_min..ste_max.
    ste_max = pa[STE_MAX]
    ste_min = pa[STE_MIN]

    # Underspeed (AP_TECS): enter below 0.9 TASmin at 95 % throttle; stay while below the
    # demanded height; leave above 1.15 TASmin once 3 s have passed since last below 0.9.
    tas_min = pa[TAS_MIN]
    us = _underspeed(st, pa, vt, h, tas_min, dt)

    # Speed demand: clipped to [TASmin, TASmax], TASmin in underspeed. Not rate-limited: the
    # acceleration set point below is clipped instead (PX4); AP_TECS's extra rate limit on
    # the demand made the speed recovery lag the climb.
    vd = _clip(tas_min if us != 0.0 else vt_ref, tas_min, pa[TAS_MAX])
    st[VT_DEM] = vd
    # Acceleration limits: half the total energy rate available, over V (AP_TECS and PX4).
    up = 0.5 * ste_max * G_FPS2 / v
    dn = 0.5 * ste_min * G_FPS2 / v

    # Height reference: second order, rate and acceleration limited; the climb (sink) limit
    # winds down while the aircraft cannot follow (AP_TECS's climb and sink scalers).
    hd_dem = _height_demand(st, pa, h_ref, hdot_ref, dt)

    # Rate set points (PX4): height and speed errors through their time constants.
    hdot_sp = _clip((st[H_DEM] - h) * pa[ALT_GAIN] + pa[ALT_FF] * hd_dem, -pa[SINK_MAX], pa[CLIMB_MAX])
    vdot_sp = _clip((vd - vt) * pa[TAS_GAIN], dn, up)

    spe_sp = hdot_sp
    ske_sp = v * vdot_sp / G_FPS2
    spe = hdot
    ske = v * vdot / G_FPS2

    # Throttle: STE rate.
    thr = _throttle(st, pa, spe_sp + ske_sp, spe + ske, us, ste_min, ste_max, dt)
    # Pitch: SEB rate, with speed weighting (2 in underspeed).
    el = _pitch_and_elevator(st, pa, theta, q, spe_sp, ske_sp, spe, ske, v, us, dt, engaging)
    return (el, thr, g6[0], g6[1], g6[2], g6[3], g6[4], g6[5])


class TECS:
    """The tecs autopilot: step(u, w, q, theta, h, vt, h_ref, vt_ref) -> (elevator,
    throttle, alt_kp, alt_ki, alt_kd, spd_kp, spd_ki, spd_kd); see the module docstring.

    `step` is the compiled kernel; `step_reference` the same source as plain Python.
    """

    #: Bumpless engagement (controllers/engage.py): the integrators that carry the steady
    #: elevator and throttle.
    ENGAGE_SLOTS = (PITCH_I, THR_I)

    name = "tecs"

    def __init__(self, profile, model, *, dt: float) -> None:
        g = profile.baselines.get("tecs") if hasattr(profile, "baselines") else None
        if g is None:
            raise ConfigError(f"{profile.path}: controller 'tecs' needs a [tecs] table")
        t = model.trim
        lo, hi = profile.elevator_limits
        # TAS/CAS at this trim converts the calibrated speed limits to true airspeed.
        tas_per_cas = t.vt_fps / (t.airspeed_kts * KT_FPS)
        pa = np.zeros(N_PARAMS)
        pa[DT] = dt
        pa[THETA0] = t.theta_rad
        pa[THR0] = t.throttle
        pa[EL_MIN], pa[EL_MAX] = lo - t.elevator, hi - t.elevator
        pa[THR_MIN], pa[THR_MAX] = profile.throttle_limits
        pa[ALT_GAIN] = 1.0 / g["alt_tc_s"]
        pa[TAS_GAIN] = 1.0 / g["tas_tc_s"]
        pa[ALT_FF] = g["hrate_ff"]
        pa[CLIMB_MAX] = g["climb_max_fpm"] / 60.0
        pa[SINK_MAX] = g["sink_max_fpm"] / 60.0
        pa[STE_MAX] = g["ste_rate_max_fps"]
        pa[STE_MIN] = g["ste_rate_min_fps"]
        pa[STE_ALPHA] = dt / (dt + g["ste_rate_tc_s"])
        pa[THR_DAMP] = g["thr_damp"]
        pa[THR_KI] = g["thr_integ_gain_per_s"]
        pa[PITCH_DAMP] = g["pitch_damp"]
        pa[PITCH_KI] = g["pitch_integ_gain_per_s"]
        pa[SEB_FF] = g["seb_rate_ff"]
        pa[SPD_WEIGHT] = g["spd_weight"]
        pa[VERT_ACC] = g["vert_acc_fps2"]
        pa[PITCH_MIN] = math.radians(g["pitch_min_deg"])
        pa[PITCH_MAX] = math.radians(g["pitch_max_deg"])
        pa[TAS_MIN] = g["airspeed_min_kcas"] * KT_FPS * tas_per_cas
        pa[TAS_MAX] = g["airspeed_max_kcas"] * KT_FPS * tas_per_cas
        pa[REF_WN] = 1.0 / g["hgt_dem_tc_s"]
        pa[REF_ALPHA] = dt / (dt + g["hgt_dem_tc_s"])
        pa[SPD_OMEGA] = g["spd_omega_rad_s"]
        pa[K_THETA] = g["k_theta_per_rad"]
        pa[K_Q] = g["k_q_s_per_rad"]
        pa[US_HOLD] = g["underspeed_hold_s"]
        self._pa = pa
        self._st = np.zeros(N_STATE)

    def start_at(self, vt_fps: float) -> None:
        """Engage in the flight the aircraft is in (the module docstring's bumpless
        engagement): the first frame's pitch demand is the unconstrained one and the height
        reference leads by its steady lag. The speed demand is not filtered: nothing of it
        to start (``vt_fps`` is the interface's)."""
        self._st[INIT] = ENGAGING

    @property
    def underspeed(self) -> bool:
        return bool(self._st[UNDERSPEED])

    def step(self, u, w, q, theta, h, vt, h_ref, vt_ref, hdot_ref=0.0):
        # TECS forms its own height-rate demand from the height demand (its second-order
        # demand filter), as ArduPilot and PX4 do; hdot_ref only sizes the engaged lead.
        return tecs_step(self._st, self._pa, u, w, q, theta, h, vt, h_ref, vt_ref, hdot_ref)

    def step_reference(self, u, w, q, theta, h, vt, h_ref, vt_ref, hdot_ref=0.0):
        return tecs_step.py_func(self._st, self._pa, u, w, q, theta, h, vt, h_ref, vt_ref, hdot_ref)
