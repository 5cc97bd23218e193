"""Compiled frame kernels of the autopilots: the same laws as pid.py, fuzzy_pid.py and
autopilots.py, in one numba call a frame.

The Python classes are the reference (readable, tested against scikit-fuzzy and by hand);
these kernels do the same arithmetic in the same order and are tested against them frame by
frame (tests/test_fast.py). They exist because the frame loop runs 120 times a simulated
second for thousands of runs: the two fuzzy-PIDs and the LQR cost about 4.5 us a frame as
Python objects, 0.7 us as one compiled call.

Layouts (float64 arrays):

- a loop's parameters, 14 values at ``p``: kp0 ki0 kd0 skp ski skd inv_e_scale
  inv_de_scale dt inv_dt alpha u_min u_max fuzzy(0/1);
- a loop's state, 8 values at ``o``: integrator de e_prev has_prev kp ki kd saturated.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["LOOP_PARAMS", "LOOP_STATE", "loop_params", "pid_step", "dual_step", "direct_step"]

LOOP_PARAMS = 14
LOOP_STATE = 8


def loop_params(pid) -> list[float]:
    """The 14 parameters of a `PID` or `FuzzyPID`, in the kernel's layout."""
    fuzzy = hasattr(pid, "surface")
    s = pid.s if fuzzy else None
    return [pid.k0.kp, pid.k0.ki, pid.k0.kd,
            s.kp if fuzzy else 0.0, s.ki if fuzzy else 0.0, s.kd if fuzzy else 0.0,
            pid._inv_e_scale if fuzzy else 0.0, pid._inv_de_scale if fuzzy else 0.0,
            pid.dt, pid._inv_dt, pid._alpha, pid.u_min, pid.u_max, 1.0 if fuzzy else 0.0]


@njit(cache=True)
def _lookup(tab, n, inv_h, e, de):
    # FuzzySurface.lookup, the same operations in the same order.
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
    k00 = i * n + j
    k10 = k00 + n
    gx = 1.0 - fx
    gy = 1.0 - fy
    w00 = gx * gy
    w01 = gx * fy
    w10 = fx * gy
    w11 = fx * fy
    # tab is (n * n, 3): the three gains of a node side by side, so that one lookup touches
    # two pairs of neighbouring rows (a few cache lines) rather than twelve scattered values.
    a = tab[k00]
    b = tab[k00 + 1]
    c = tab[k10]
    d = tab[k10 + 1]
    dkp = w00 * a[0] + w01 * b[0] + w10 * c[0] + w11 * d[0]
    dki = w00 * a[1] + w01 * b[1] + w10 * c[1] + w11 * d[1]
    dkd = w00 * a[2] + w01 * b[2] + w10 * c[2] + w11 * d[2]
    return dkp, dki, dkd


@njit(cache=True)
def pid_step(st, o, pa, p, tab, n, inv_h, e, de, has_de, hold):
    """PID.step / FuzzyPID.step on the state at st[o:] with the parameters at pa[p:].

    Returns the output, or NaN for a non-finite e or de (the caller raises).
    """
    if e - e != 0.0:
        return np.nan
    if has_de:
        if de - de != 0.0:
            return np.nan
        st[o + 1] = de
    elif st[o + 3] != 0.0:
        st[o + 1] += pa[p + 10] * ((e - st[o + 2]) * pa[p + 9] - st[o + 1])
    st[o + 2] = e
    st[o + 3] = 1.0
    rate = st[o + 1]
    if pa[p + 13] != 0.0:
        dkp, dki, dkd = _lookup(tab, n, inv_h, e * pa[p + 6], rate * pa[p + 7])
        kp = pa[p] + pa[p + 3] * dkp
        ki = pa[p + 1] + pa[p + 4] * dki
        kd = pa[p + 2] + pa[p + 5] * dkd
    else:
        kp = pa[p]
        ki = pa[p + 1]
        kd = pa[p + 2]
    st[o + 4] = kp
    st[o + 5] = ki
    st[o + 6] = kd
    v = kp * e + kd * rate
    integrator = st[o]
    di = ki * e * pa[p + 8]
    u_min = pa[p + 11]
    u_max = pa[p + 12]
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
    st[o] = integrator
    u = v + integrator
    if landed > 0 or u >= u_max:
        u = u_max
        st[o + 7] = 1.0
    elif landed < 0 or u <= u_min:
        u = u_min
        st[o + 7] = -1.0
    else:
        st[o + 7] = 0.0
    return u


# Dual-loop parameters after the two loops' 2 x 14: K (8), N (8), u0 w0 th0 thr0,
# el_min el_max thr_min thr_max, alt_sign spd_sign dem_step. State after the two loops' 2 x 8:
# vt_dem el_sat thr_sat.
_DP = 2 * LOOP_PARAMS
_DS = 2 * LOOP_STATE


@njit(cache=True)
def dual_step(st, pa, tab, n, inv_h, u, w, q, theta, h, vt, h_ref, vt_ref):
    """DualLQRFuzzyPID.step_reference as one call: returns (el, thr, 6 gains)."""
    hdot = u * np.sin(theta) - w * np.cos(theta)
    dga = pid_step(st, 0, pa, 0, tab, n, inv_h, h_ref - h, -hdot, True,
                   int(pa[_DP + 24]) * int(st[_DS + 1]))
    vr = st[_DS]
    step = pa[_DP + 26]
    if vt_ref > vr + step:
        vr += step
    elif vt_ref < vr - step:
        vr -= step
    else:
        vr = vt_ref
    st[_DS] = vr
    du = pid_step(st, LOOP_STATE, pa, LOOP_PARAMS, tab, n, inv_h, vr - vt, 0.0,
                  False, int(pa[_DP + 25]) * int(st[_DS + 2]))
    k = pa[_DP:_DP + 8]
    nn = pa[_DP + 8:_DP + 16]
    x0 = u - pa[_DP + 16] - du
    x1 = w - pa[_DP + 17] - (nn[0] * du + nn[1] * dga)
    x3 = theta - pa[_DP + 18] - (nn[2] * du + nn[3] * dga)
    el = nn[4] * du + nn[5] * dga - (k[0] * x0 + k[1] * x1 + k[2] * q + k[3] * x3)
    thr = pa[_DP + 19] + nn[6] * du + nn[7] * dga - (k[4] * x0 + k[5] * x1 + k[6] * q + k[7] * x3)
    if el > pa[_DP + 21]:
        el = pa[_DP + 21]
        st[_DS + 1] = 1.0
    elif el < pa[_DP + 20]:
        el = pa[_DP + 20]
        st[_DS + 1] = -1.0
    else:
        st[_DS + 1] = 0.0
    if thr > pa[_DP + 23]:
        thr = pa[_DP + 23]
        st[_DS + 2] = 1.0
    elif thr < pa[_DP + 22]:
        thr = pa[_DP + 22]
        st[_DS + 2] = -1.0
    else:
        st[_DS + 2] = 0.0
    if dga != dga or du != du:
        el = np.nan
    return (el, thr, st[4], st[5], st[6], st[LOOP_STATE + 4], st[LOOP_STATE + 5],
            st[LOOP_STATE + 6])


@njit(cache=True)
def direct_step(st, pa, tab, n, inv_h, u, w, q, theta, h, vt, h_ref, vt_ref):
    """DirectFuzzyPID.step_reference as one call: returns (el, thr, 6 gains).

    Parameters after the two loops: thr0 el_min el_max thr_min thr_max.
    """
    hdot = u * np.sin(theta) - w * np.cos(theta)
    a = pid_step(st, 0, pa, 0, tab, n, inv_h, h_ref - h, -hdot, True, 0)
    b = pid_step(st, LOOP_STATE, pa, LOOP_PARAMS, tab, n, inv_h,
                 vt_ref - vt, 0.0, False, 0)
    if a != a or b != b:
        return (np.nan, np.nan, st[4], st[5], st[6], st[LOOP_STATE + 4], st[LOOP_STATE + 5],
                st[LOOP_STATE + 6])
    el = min(max(-a, pa[_DP + 1]), pa[_DP + 2])
    thr = min(max(pa[_DP] + b, pa[_DP + 3]), pa[_DP + 4])
    return (el, thr, st[4], st[5], st[6], st[LOOP_STATE + 4], st[LOOP_STATE + 5],
            st[LOOP_STATE + 6])
