"""The longitudinal control laws, once each: numba kernels over named float64 slots.

Every law here exists once, as a compiled function; the classes in pid.py, fuzzy.py,
fuzzy_pid.py and autopilots.py validate their inputs, own the state and parameter arrays and
read them back (so ``pid.integrator`` or ``autopilot.gains()`` is never stale), and call these.
The plain-Python reference is the same source: `reference` gives a kernel's ``py_func`` with
every kernel it calls replaced by its own ``py_func`` (``NUMBA_DISABLE_JIT=1`` does the same
for the whole process); tests/test_fast.py compares the two bit for bit.

All compiled functions that call one another live in this module: numba's disk cache does not
notice a change in another file, so a chain split over modules could run a stale callee.

Layouts (float64 arrays, slots named below):

- a loop's parameters, `LOOP_PARAMS` slots from ``p``: KP0 .. GRID_INV_H;
- a loop's state, `LOOP_STATE` slots from ``o``: INTEG .. U;
- a fuzzy surface table ``tab``: ``(rows, 3)``, a node's three gains side by side, one or more
  surfaces stacked (a loop's TAB_ROW says where its surface starts).
- an autopilot: the altitude loop at ALT, the airspeed loop at SPD, then its own slots.
"""

from __future__ import annotations

import math

import numpy as np

from autopilot.kernel_cache import kernel
from autopilot.kernel_reference import reference_of

__all__ = ["LOOP_PARAMS", "LOOP_STATE", "surface_lookup", "pid_step", "dual_step",
           "direct_step", "throttle_pi_step", "schedule_step", "reference", "NO_SURFACE"]

# A loop's parameter slots: K0, the fuzzy spans s, the input scalings, the frame, the rate
# filter's coefficient, the output limits, whether the gains are scheduled, and its surface.
(KP0, KI0, KD0, SKP, SKI, SKD, INV_E_SCALE, INV_DE_SCALE, DT, INV_DT, ALPHA, U_MIN, U_MAX,
 FUZZY, TAB_ROW, GRID_N, GRID_INV_H) = range(17)
LOOP_PARAMS = 17
# A loop's state slots: the integral term, the error rate used, the last error and whether
# there is one, the gains of the last step, the saturation sign and the last output.
(INTEG, DE, E_PREV, HAS_PREV, KP, KI, KD, SAT, U) = range(9)
LOOP_STATE = 9

# Where the two loops of an autopilot sit in its arrays.
ALT_P, SPD_P = 0, LOOP_PARAMS
ALT_S, SPD_S = 0, LOOP_STATE
_P = 2 * LOOP_PARAMS
_S = 2 * LOOP_STATE

# fpid-lqr / pid-lqr parameters: the LQR gain K (2 x 4, rows elevator, throttle, columns
# u w q theta), the feedforward N (4 x 2, rows dw dtheta d_elevator d_throttle, columns
# du_ref d_gamma), the trim, the command limits, the anti-windup signs, the demand step, and
# the trimmed elevator about the design trim's pitch trim (0 unless the gains are scheduled).
D_K = _P
D_N = D_K + 8
(D_U0, D_W0, D_TH0, D_THR0, D_EL_MIN, D_EL_MAX, D_THR_MIN, D_THR_MAX, D_ALT_SIGN, D_SPD_SIGN,
 D_DEM_STEP, D_EL0) = range(D_N + 8, D_N + 20)
# The gain schedule's grid (issue 10, `schedule_step`): first airspeed (KCAS) and nodes per
# KCAS, the airspeed node count, first altitude (ft) and nodes per ft, the altitude node count.
(D_S_V0, D_S_INV_DV, D_S_NV, D_S_H0, D_S_INV_DH, D_S_NH) = range(D_N + 20, D_N + 26)
DUAL_PARAMS = D_N + 26
# A gain schedule's row: K, N, u0 w0 theta0 throttle0 (the contiguous slots D_K to D_THR0),
# then the elevator offset D_EL0.
SCHED_COLS = D_THR0 - D_K + 2
# fpid-lqr state: the rate-limited airspeed demand, the elevator and throttle saturation.
(D_VT_DEM, D_EL_SAT, D_THR_SAT) = range(_S, _S + 3)
DUAL_STATE = _S + 3

# fpid / pid parameters: the trim throttle and the command limits (no own state).
(F_THR0, F_EL_MIN, F_EL_MAX, F_THR_MIN, F_THR_MAX) = range(_P, _P + 5)
DIRECT_PARAMS = _P + 5
DIRECT_STATE = _S

# jsbsim-ap parameters: the PI throttle's trim and limits (the elevator is JSBSim's).
(J_THR0, J_THR_MIN, J_THR_MAX) = range(_P, _P + 3)
JSBSIM_AP_PARAMS = _P + 3
JSBSIM_AP_STATE = _S

#: The table of a loop with fixed gains: never read (FUZZY is 0), but typed like a surface.
NO_SURFACE = np.zeros((4, 3))
NO_SURFACE.flags.writeable = False


@kernel
def surface_lookup(tab, row, n, inv_h, e, de):
    """(dKp, dKi, dKd) bilinearly at normalised (e, de), clipped onto [-1, 1].

    ``tab[row:row + n * n]`` is the surface, node (i, j) at ``row + i * n + j``; ``inv_h`` is
    ``(n - 1) / 2``. NaN in gives NaN out.
    """
    if e != e or de != de:
        return np.nan, np.nan, np.nan
    last = n - 1
    x = (e + 1.0) * inv_h
    if x <= 0.0:
        i = 0
        fx = 0.0
    elif x >= last:
        i = last - 1
        fx = 1.0
    else:
        i = int(x)
        fx = x - i
    y = (de + 1.0) * inv_h
    if y <= 0.0:
        j = 0
        fy = 0.0
    elif y >= last:
        j = last - 1
        fy = 1.0
    else:
        j = int(y)
        fy = y - j
    k00 = row + i * n + j
    k10 = k00 + n
    gx = 1.0 - fx
    gy = 1.0 - fy
    w00 = gx * gy
    w01 = gx * fy
    w10 = fx * gy
    w11 = fx * fy
    # The three gains of a node side by side: one lookup touches two pairs of neighbouring
    # rows (a few cache lines) rather than twelve scattered values; JSBSim's step evicts the
    # cache between frames, so this is what a lookup costs.
    a = tab[k00]
    b = tab[k00 + 1]
    c = tab[k10]
    d = tab[k10 + 1]
    dkp = w00 * a[0] + w01 * b[0] + w10 * c[0] + w11 * d[0]
    dki = w00 * a[1] + w01 * b[1] + w10 * c[1] + w11 * d[1]
    dkd = w00 * a[2] + w01 * b[2] + w10 * c[2] + w11 * d[2]
    return dkp, dki, dkd


@kernel
def _integrate(integrator, di, v, u_min, u_max, hold):
    """Conditional integration: the new integral term and where the output landed (+-1, 0).

    Integrate only up to the limit ahead, never past it, and never toward a limit the caller
    holds; "landed" settles the rounding of v + (u_max - v): the output is at the limit.
    """
    landed = 0
    if di > 0.0:
        if hold <= 0:
            room = u_max - v - integrator
            if room > 0.0:
                if di < room:
                    integrator += di
                else:
                    integrator += room
                    landed = 1
    elif di < 0.0:
        if hold >= 0:
            room = u_min - v - integrator
            if room < 0.0:
                if di > room:
                    integrator += di
                else:
                    integrator += room
                    landed = -1
    if integrator > u_max:
        integrator = u_max
        landed = 0
    elif integrator < u_min:
        integrator = u_min
        landed = 0
    return integrator, landed


@kernel
def pid_step(st, o, pa, p, tab, e, de, has_de, hold):
    """One frame of the (fuzzy-)PID law of pid.py on the state at st[o:], parameters at pa[p:].

    ``has_de``: use ``de`` as the error rate, else the filtered difference of the errors.
    ``hold``: > 0 do not integrate upward, < 0 not downward. Returns the output, or NaN for
    a non-finite e or de (then the state is untouched).
    """
    # x - x is 0 for every finite float, NaN for NaN and inf: one cheap check for both.
    if e - e != 0.0:
        return np.nan
    if has_de:
        if de - de != 0.0:
            return np.nan
        st[o + DE] = de
    elif st[o + HAS_PREV] != 0.0:
        st[o + DE] += pa[p + ALPHA] * ((e - st[o + E_PREV]) * pa[p + INV_DT] - st[o + DE])
    st[o + E_PREV] = e
    st[o + HAS_PREV] = 1.0
    rate = st[o + DE]
    if pa[p + FUZZY] != 0.0:
        # Fig. 3: the gain corrections from (e, de) by the fuzzy surface of Table 3.
        dkp, dki, dkd = surface_lookup(tab, int(pa[p + TAB_ROW]), int(pa[p + GRID_N]),
                                       pa[p + GRID_INV_H], e * pa[p + INV_E_SCALE],
                                       rate * pa[p + INV_DE_SCALE])
        kp = pa[p + KP0] + pa[p + SKP] * dkp
        ki = pa[p + KI0] + pa[p + SKI] * dki
        kd = pa[p + KD0] + pa[p + SKD] * dkd
    else:
        kp = pa[p + KP0]
        ki = pa[p + KI0]
        kd = pa[p + KD0]
    st[o + KP] = kp
    st[o + KI] = ki
    st[o + KD] = kd
    v = kp * e + kd * rate
    u_min = pa[p + U_MIN]
    u_max = pa[p + U_MAX]
    integrator, landed = _integrate(st[o + INTEG], ki * e * pa[p + DT], v, u_min, u_max, hold)
    st[o + INTEG] = integrator
    u = v + integrator
    if landed > 0 or u >= u_max:
        u = u_max
        st[o + SAT] = 1.0
    elif landed < 0 or u <= u_min:
        u = u_min
        st[o + SAT] = -1.0
    else:
        st[o + SAT] = 0.0
    st[o + U] = u
    return u


@kernel
def _clip_flag(x, lo, hi):
    """x clipped onto [lo, hi] and the side it was clipped at (+1 hi, -1 lo, 0 inside)."""
    if x > hi:
        return hi, 1.0
    if x < lo:
        return lo, -1.0
    return x, 0.0


@kernel
def dual_step(st, pa, tab, u, w, q, theta, h, vt, h_ref, vt_ref, hdot_ref):
    """fpid-lqr / pid-lqr, one frame (autopilots.py's docstring): returns (elevator about
    trim, throttle, alt kp ki kd, spd kp ki kd). A non-finite input gives a NaN elevator.

    hdot_ref (ft/s) is the shaped reference's climb rate (0 for a raw reference): the error
    rate the altitude loop sees is hdot_ref - h', and the flight-path offset it asks of the
    LQR gains the feedforward hdot_ref / V at the trim's airspeed (issue 10)."""
    hdot = u * np.sin(theta) - w * np.cos(theta)
    dga = pid_step(st, ALT_S, pa, ALT_P, tab, h_ref - h, hdot_ref - hdot, True,
                   int(pa[D_ALT_SIGN]) * int(st[D_EL_SAT]))
    dga += hdot_ref / np.sqrt(pa[D_U0] * pa[D_U0] + pa[D_W0] * pa[D_W0])
    # The airspeed demand moves toward the reference at a limited rate (TECS limits its
    # demands the same way): a stepped demand would make the LQR dive for speed.
    vr = st[D_VT_DEM]
    step = pa[D_DEM_STEP]
    if vt_ref > vr + step:
        vr += step
    elif vt_ref < vr - step:
        vr -= step
    else:
        vr = vt_ref
    st[D_VT_DEM] = vr
    du = pid_step(st, SPD_S, pa, SPD_P, tab, vr - vt, 0.0, False,
                  int(pa[D_SPD_SIGN]) * int(st[D_THR_SAT]))
    k = D_K
    nn = D_N
    x0 = u - pa[D_U0] - du
    x1 = w - pa[D_W0] - (pa[nn] * du + pa[nn + 1] * dga)
    x3 = theta - pa[D_TH0] - (pa[nn + 2] * du + pa[nn + 3] * dga)
    el = pa[nn + 4] * du + pa[nn + 5] * dga - (pa[k] * x0 + pa[k + 1] * x1 + pa[k + 2] * q
                                               + pa[k + 3] * x3)
    thr = pa[D_THR0] + pa[nn + 6] * du + pa[nn + 7] * dga - (pa[k + 4] * x0 + pa[k + 5] * x1
                                                             + pa[k + 6] * q + pa[k + 7] * x3)
    el0 = pa[D_EL0]
    if el0 != 0.0:   # scheduled only: a fixed design's commands keep their bits (even -0.0)
        el += el0
    el, el_sat = _clip_flag(el, pa[D_EL_MIN], pa[D_EL_MAX])
    thr, thr_sat = _clip_flag(thr, pa[D_THR_MIN], pa[D_THR_MAX])
    st[D_EL_SAT] = el_sat
    st[D_THR_SAT] = thr_sat
    if dga != dga or du != du:
        el = np.nan
    return (el, thr, st[ALT_S + KP], st[ALT_S + KI], st[ALT_S + KD], st[SPD_S + KP],
            st[SPD_S + KI], st[SPD_S + KD])


@kernel
def schedule_step(pa, table, vc, h):
    """Write the gain schedule's values at (vc KCAS, h ft) into fpid-lqr's slots, bilinearly.

    ``table`` is ``(nh * nv, SCHED_COLS)``, grid node (altitude i, airspeed j) at row
    ``i * nv + j``, airspeeds ``v0 + j / inv_dv``, altitudes ``h0 + i / inv_dh`` (the grid in
    slots D_S_V0 .. D_S_NH); outside the grid the edge holds. A non-finite vc or h leaves the
    slots as they are.
    """
    if vc - vc != 0.0 or h - h != 0.0:
        return
    v0 = pa[D_S_V0]
    inv_dv = pa[D_S_INV_DV]
    nv = int(pa[D_S_NV])
    h0 = pa[D_S_H0]
    inv_dh = pa[D_S_INV_DH]
    nh = int(pa[D_S_NH])
    x = (vc - v0) * inv_dv
    if x <= 0.0 or nv < 2:
        j = 0
        fx = 0.0
    elif x >= nv - 1:
        j = nv - 2
        fx = 1.0
    else:
        j = int(x)
        fx = x - j
    y = (h - h0) * inv_dh
    if y <= 0.0 or nh < 2:
        i = 0
        fy = 0.0
    elif y >= nh - 1:
        i = nh - 2
        fy = 1.0
    else:
        i = int(y)
        fy = y - i
    dj = 1 if nv > 1 else 0
    di = nv if nh > 1 else 0
    r00 = i * nv + j
    a = table[r00]
    b = table[r00 + dj]
    c = table[r00 + di]
    d = table[r00 + di + dj]
    gx = 1.0 - fx
    gy = 1.0 - fy
    w00 = gx * gy
    w01 = fx * gy
    w10 = gx * fy
    w11 = fx * fy
    last = a.shape[0] - 1
    for k in range(last):
        pa[D_K + k] = w00 * a[k] + w01 * b[k] + w10 * c[k] + w11 * d[k]
    pa[D_EL0] = w00 * a[last] + w01 * b[last] + w10 * c[last] + w11 * d[last]


@kernel
def direct_step(st, pa, tab, u, w, q, theta, h, vt, h_ref, vt_ref, hdot_ref):
    """fpid / pid, one frame: the loops straight to the actuators; returns as `dual_step`.
    The altitude error's rate is hdot_ref - h' (no feedforward: the paper's structure has
    no flight-path variable to give it to)."""
    hdot = u * np.sin(theta) - w * np.cos(theta)
    a = pid_step(st, ALT_S, pa, ALT_P, tab, h_ref - h, hdot_ref - hdot, True, 0)
    b = pid_step(st, SPD_S, pa, SPD_P, tab, vt_ref - vt, 0.0, False, 0)
    if a != a or b != b:
        return (np.nan, np.nan, st[ALT_S + KP], st[ALT_S + KI], st[ALT_S + KD],
                st[SPD_S + KP], st[SPD_S + KI], st[SPD_S + KD])
    # The altitude loop's output is nose-up elevator, the negative of JSBSim's command.
    el = min(max(-a, pa[F_EL_MIN]), pa[F_EL_MAX])
    thr = min(max(pa[F_THR0] + b, pa[F_THR_MIN]), pa[F_THR_MAX])
    return (el, thr, st[ALT_S + KP], st[ALT_S + KI], st[ALT_S + KD], st[SPD_S + KP],
            st[SPD_S + KI], st[SPD_S + KD])


@kernel
def throttle_pi_step(st, pa, tab, vt, vt_ref):
    """jsbsim-ap's throttle, one frame: returns (0 elevator, throttle, the six gains).

    The altitude loop (JSBSim's own) is not stepped here: its slots stay at zero gains.
    """
    b = pid_step(st, SPD_S, pa, SPD_P, tab, vt_ref - vt, 0.0, False, 0)
    if b != b:
        thr = np.nan
    else:
        thr = min(max(pa[J_THR0] + b, pa[J_THR_MIN]), pa[J_THR_MAX])
    return (0.0, thr, st[ALT_S + KP], st[ALT_S + KI], st[ALT_S + KD], st[SPD_S + KP],
            st[SPD_S + KI], st[SPD_S + KD])


#: The plain-Python version of one of this module's kernels, callees included: the same
#: source as the compiled kernel, what ``NUMBA_DISABLE_JIT=1`` would run.
reference = reference_of(globals())
