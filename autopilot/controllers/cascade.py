"""cascade-pid: the classic cascaded altitude hold and a PI airspeed-on-throttle loop.

Elevator channel, three loops nested:

    vs_dem    = clip(h_kp (h_ref - h), +/- vs_max)                      (ft/s)
    theta_dem = theta_trim + clip(vs_kp (vs_dem - hdot) + I_vs, pitch limits)
    elevator  = k_theta (theta - theta_dem) + k_q q                     (about the pitch trim)

Throttle channel: throttle = trim + spd_kp (vt_ref - vt) + I_v.

hdot = u sin(theta) - w cos(theta). JSBSim's positive elevator command is nose down, hence
the signs. Anti-windup: each integrator freezes in the direction that pushes its saturated
output further (I_vs when the pitch demand is at a limit or the elevator is saturated the
same way; I_v when the throttle is). A non-finite input gives NaN commands.

The six logged gains: alt_kp = h_kp, alt_ki = vs_ki, alt_kd = vs_kp (the vertical-speed
error h_kp e - hdot makes vs_kp the altitude loop's damping); spd_kp, spd_ki; spd_kd = 0.
"""

from __future__ import annotations

import math

import numpy as np

from autopilot.errors import ConfigError
from autopilot.kernel_cache import kernel

__all__ = ["CascadePID", "cascade_step", "N_PARAMS", "N_STATE"]

# Parameter slots.
(DT, THETA0, THR0, EL_MIN, EL_MAX, THR_MIN, THR_MAX, H_KP, VS_MAX, VS_KP, VS_KI, PITCH_MIN,
 PITCH_MAX, K_THETA, K_Q, SPD_KP, SPD_KI) = range(17)
N_PARAMS = 17

# State slots.
VS_I, SPD_I, PITCH_SAT, EL_SAT, THR_SAT = range(5)
N_STATE = 5


@kernel
def cascade_step(st, pa, u, w, q, theta, h, vt, h_ref, vt_ref, hdot_ref):
    """One frame of cascade-pid: returns (elevator, throttle, 6 gains).

    st : (N_STATE,) float64, updated in place; pa : (N_PARAMS,) float64. hdot_ref (ft/s),
    the shaped reference's climb rate (0 for a raw reference), is fed forward into the
    vertical-speed demand.
    """
    s = u + w + q + theta + h + vt + h_ref + vt_ref + hdot_ref
    if s - s != 0.0:
        return (np.nan, np.nan, pa[H_KP], pa[VS_KI], pa[VS_KP], pa[SPD_KP], pa[SPD_KI], 0.0)
    dt = pa[DT]
    hdot = u * math.sin(theta) - w * math.cos(theta)
    vs_dem = pa[H_KP] * (h_ref - h) + hdot_ref
    if vs_dem > pa[VS_MAX]:
        vs_dem = pa[VS_MAX]
    elif vs_dem < -pa[VS_MAX]:
        vs_dem = -pa[VS_MAX]
    e_vs = vs_dem - hdot
    di = pa[VS_KI] * e_vs * dt
    # More pitch demand means more nose-up elevator (a more negative command).
    if di > 0.0 and (st[PITCH_SAT] > 0.0 or st[EL_SAT] < 0.0):
        di = 0.0
    elif di < 0.0 and (st[PITCH_SAT] < 0.0 or st[EL_SAT] > 0.0):
        di = 0.0
    st[VS_I] += di
    dth = pa[VS_KP] * e_vs + st[VS_I]
    if dth >= pa[PITCH_MAX]:
        dth = pa[PITCH_MAX]
        st[PITCH_SAT] = 1.0
    elif dth <= pa[PITCH_MIN]:
        dth = pa[PITCH_MIN]
        st[PITCH_SAT] = -1.0
    else:
        st[PITCH_SAT] = 0.0
    el = pa[K_THETA] * (theta - (pa[THETA0] + dth)) + pa[K_Q] * q
    if el >= pa[EL_MAX]:
        el = pa[EL_MAX]
        st[EL_SAT] = 1.0
    elif el <= pa[EL_MIN]:
        el = pa[EL_MIN]
        st[EL_SAT] = -1.0
    else:
        st[EL_SAT] = 0.0

    e_v = vt_ref - vt
    dv = pa[SPD_KI] * e_v * dt
    if (dv > 0.0 and st[THR_SAT] > 0.0) or (dv < 0.0 and st[THR_SAT] < 0.0):
        dv = 0.0
    st[SPD_I] += dv
    thr = pa[THR0] + pa[SPD_KP] * e_v + st[SPD_I]
    if thr >= pa[THR_MAX]:
        thr = pa[THR_MAX]
        st[THR_SAT] = 1.0
    elif thr <= pa[THR_MIN]:
        thr = pa[THR_MIN]
        st[THR_SAT] = -1.0
    else:
        st[THR_SAT] = 0.0
    return (el, thr, pa[H_KP], pa[VS_KI], pa[VS_KP], pa[SPD_KP], pa[SPD_KI], 0.0)


class CascadePID:
    """The cascade-pid autopilot (see the module docstring); `step` is compiled,
    `step_reference` the same source as plain Python."""

    #: Bumpless engagement (controllers/engage.py): the integrators that carry the steady
    #: elevator and throttle.
    ENGAGE_SLOTS = (VS_I, SPD_I)

    name = "cascade-pid"

    def __init__(self, profile, model, *, dt: float) -> None:
        g = getattr(profile, "baselines", {}).get("cascade_pid")
        if g is None:
            raise ConfigError(f"{profile.path}: controller 'cascade-pid' needs a [cascade_pid] table")
        t = model.trim
        lo, hi = profile.elevator_limits
        pa = np.zeros(N_PARAMS)
        pa[DT] = dt
        pa[THETA0] = t.theta_rad
        pa[THR0] = t.throttle
        pa[EL_MIN], pa[EL_MAX] = lo - t.elevator, hi - t.elevator
        pa[THR_MIN], pa[THR_MAX] = profile.throttle_limits
        pa[H_KP] = g["h_kp_per_s"]
        pa[VS_MAX] = g["vs_max_fps"]
        pa[VS_KP] = g["vs_kp_rad_s_per_ft"]
        pa[VS_KI] = g["vs_ki_rad_per_ft"]
        pa[PITCH_MIN] = math.radians(g["pitch_min_deg"]) - t.theta_rad
        pa[PITCH_MAX] = math.radians(g["pitch_max_deg"]) - t.theta_rad
        pa[K_THETA] = g["k_theta_per_rad"]
        pa[K_Q] = g["k_q_s_per_rad"]
        pa[SPD_KP] = g["spd_kp_per_fps"]
        pa[SPD_KI] = g["spd_ki_per_ft"]
        self._pa = pa
        self._st = np.zeros(N_STATE)

    def step(self, u, w, q, theta, h, vt, h_ref, vt_ref, hdot_ref=0.0):
        return cascade_step(self._st, self._pa, u, w, q, theta, h, vt, h_ref, vt_ref, hdot_ref)

    def step_reference(self, u, w, q, theta, h, vt, h_ref, vt_ref, hdot_ref=0.0):
        return cascade_step.py_func(self._st, self._pa, u, w, q, theta, h, vt, h_ref, vt_ref,
                                    hdot_ref)
