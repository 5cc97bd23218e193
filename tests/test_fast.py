"""The control laws of autopilot.controllers.fast: each compiled kernel against the same source
as plain Python (`fast.reference`), bit for bit, and the classes reading the one state store."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.controllers import fast
from autopilot.controllers.autopilots import DualLQRFuzzyPID, build_autopilot
from autopilot.controllers.fuzzy import FuzzyEngine, FuzzySurface, default_surface, load_rule_table
from autopilot.controllers.fuzzy_pid import FuzzyPID
from autopilot.controllers.pid import PID, PIDGains
from autopilot.profile import load_profile
from tests.conftest import trimmed_model


def _inputs(rng, t, n):
    """Frames that wander over the universe, past its edges and into saturation."""
    k = np.arange(n)
    u = t.u_fps + 15 * np.sin(k / 97) + rng.normal(0, 0.5, n)
    w = t.w_fps + 3 * np.sin(k / 31) + rng.normal(0, 0.2, n)
    q = 0.05 * np.sin(k / 13) + rng.normal(0, 0.01, n)
    th = t.theta_rad + 0.1 * np.sin(k / 53)
    h = t.h_ft + 150 * np.sin(k / 211)
    vt = np.hypot(u, w)
    h_ref = t.h_ft + np.where(k > n // 3, 100.0, 0.0) + np.where(k > 2 * n // 3, -400.0, 0.0)
    vt_ref = t.vt_fps + np.where(k > n // 2, 15.0, 0.0)
    return np.column_stack([u, w, q, th, h, vt, h_ref, vt_ref])


@pytest.mark.parametrize("controller", ["fpid-lqr", "pid-lqr", "fpid", "pid"])
@pytest.mark.parametrize("aircraft", ["c172p", "c172x"])
def test_kernel_equals_reference(controller, aircraft):
    t, model = trimmed_model(aircraft, 5000.0, 100.0)
    profile = load_profile(aircraft)
    fast_ap = build_autopilot(controller, profile, model, dt=1 / 120)
    ref = build_autopilot(controller, profile, model, dt=1 / 120)
    X = _inputs(np.random.default_rng(3), t, 6000)
    a = np.array([fast_ap.step(*map(float, x)) for x in X])
    b = np.array([ref.step_reference(*map(float, x)) for x in X])
    # Both saturate somewhere in the sequence, and the gains move: the test covers them.
    assert np.ptp(b[:, 2]) > 0 or controller in ("pid-lqr", "pid")
    assert np.any(b[:, 1] == profile.throttle_limits[1]) or np.any(b[:, 1] == profile.throttle_limits[0])
    assert np.array_equal(a, b)
    assert np.array_equal(fast_ap._st, ref._st)
    # The loops read the one state store: never stale after a compiled step.
    assert fast_ap.alt.integrator == fast_ap._st[fast.ALT_S + fast.INTEG] != 0.0
    assert fast_ap.spd.integrator == fast_ap._st[fast.SPD_S + fast.INTEG] != 0.0
    assert fast_ap.gains() == tuple(a[-1, 2:])
    assert (fast_ap.alt.u, fast_ap.spd.de) == (ref.alt.u, ref.spd.de)


@pytest.mark.skipif(not hasattr(fast.dual_step, "py_func"), reason="NUMBA_DISABLE_JIT=1")
def test_reference_is_plain_python_all_the_way_down():
    ref = fast.reference(fast.dual_step)
    assert not hasattr(ref, "py_func") and ref.__code__ is fast.dual_step.py_func.__code__
    assert not hasattr(ref.__globals__["pid_step"], "py_func")
    assert not hasattr(ref.__globals__["surface_lookup"], "py_func")


def _pid_inputs(rng, n):
    e = np.concatenate([rng.normal(0, 3, n // 2), 40 * np.sin(np.arange(n - n // 2) / 50)])
    return e, rng.normal(0, 2, n), rng.integers(-1, 2, n)


@pytest.mark.parametrize("fuzzy", [False, True])
@pytest.mark.parametrize("measured_rate", [False, True])
def test_pid_step_equals_reference(fuzzy, measured_rate):
    options = dict(dt=1 / 120, u_min=-1.0, u_max=1.0, tau_d=0.05)
    if fuzzy:
        a, b = (FuzzyPID(k0=PIDGains(0.2, 0.5, 0.05), s=PIDGains(0.1, 0.2, 0.02), e_scale=5.0,
                         de_scale=4.0, **options) for _ in range(2))
    else:
        a, b = (PID(gains=PIDGains(0.2, 0.5, 0.05), **options) for _ in range(2))
    pure = fast.reference(fast.pid_step)
    e, de, hold = _pid_inputs(np.random.default_rng(11), 4000)
    out_a, out_b = [], []
    for k in range(len(e)):
        rate = float(de[k]) if measured_rate else None
        out_a.append(a.step(float(e[k]), de=rate, hold=int(hold[k])))
        out_b.append(pure(b._st, 0, b._pa, 0, b._tab, float(e[k]), rate or 0.0,
                          measured_rate, int(hold[k])))
    assert np.array_equal(out_a, out_b) and np.array_equal(a._st, b._st)
    assert {1, -1} <= {int(np.sign(v)) for v in out_a if abs(v) == 1.0}
    assert a.integrator == a._st[fast.INTEG] and a.saturated == int(a._st[fast.SAT])


def test_surface_lookup_equals_reference():
    surface = default_surface()
    pure = fast.reference(fast.surface_lookup)
    x = np.random.default_rng(5).uniform(-1.3, 1.3, (3000, 2))
    a = np.array([surface.lookup(e, de) for e, de in x.tolist()])
    b = np.array([pure(surface.table, 0, surface.n, surface.inv_h, e, de) for e, de in x.tolist()])
    assert np.array_equal(a, b)
    np.testing.assert_allclose(a, surface.evaluate(x[:, 0], x[:, 1]), rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="FuzzySurface.lookup: e = nan"):
        surface.lookup(math.nan, 0.0)


def test_compile_packs_the_surface_the_loops_hold():
    t, model = trimmed_model("c172p", 5000.0, 100.0)
    profile = load_profile("c172p")
    coarse = FuzzySurface(FuzzyEngine(load_rule_table()), n=41)
    ap = DualLQRFuzzyPID(profile, model, dt=1 / 120, surface=coarse)
    assert ap.alt.surface is coarse and ap.spd.surface is coarse and ap._tab is coarse.table
    g = profile.loops["fpid_lqr"]["altitude"]
    fine, differs = default_surface(), 0
    for x in _inputs(np.random.default_rng(4), t, 1500):
        u, w, th, h, h_ref = (float(x[k]) for k in (0, 1, 3, 4, 6))
        ap.step(*map(float, x))
        e, de = (h_ref - h) / g.e_scale, -(u * math.sin(th) - w * math.cos(th)) / g.de_scale
        np.testing.assert_allclose(ap.alt.kp, g.kp + g.kp_span * coarse.lookup(e, de)[0],
                                   rtol=1e-12)
        differs += abs(coarse.lookup(e, de)[0] - fine.lookup(e, de)[0]) > 1e-3
    assert differs > 100


def test_two_surfaces_are_stacked():
    t, model = trimmed_model("c172p", 5000.0, 100.0)
    profile = load_profile("c172p")
    ap = build_autopilot("fpid", profile, model, dt=1 / 120)
    coarse = FuzzySurface(FuzzyEngine(load_rule_table()), n=41)
    g = profile.loops["fpid"]["airspeed"]
    ap.spd = FuzzyPID(k0=PIDGains(g.kp, g.ki, g.kd), s=PIDGains(g.kp_span, g.ki_span, g.kd_span),
                      e_scale=g.e_scale, de_scale=g.de_scale, dt=1 / 120, u_min=g.out_min,
                      u_max=g.out_max, tau_d=g.tau_d_s, surface=coarse)
    pa_extra = ap._pa[2 * fast.LOOP_PARAMS:].copy()
    ap._compile(fast.direct_step, fast.DIRECT_PARAMS, fast.DIRECT_STATE)
    ap._pa[2 * fast.LOOP_PARAMS:] = pa_extra
    assert ap._tab.shape == (401 * 401 + 41 * 41, 3)
    assert ap._pa[fast.SPD_P + fast.TAB_ROW] == 401 * 401
    ref = build_autopilot("fpid", profile, model, dt=1 / 120)
    ref.spd = FuzzyPID(k0=PIDGains(g.kp, g.ki, g.kd), s=PIDGains(g.kp_span, g.ki_span, g.kd_span),
                       e_scale=g.e_scale, de_scale=g.de_scale, dt=1 / 120, u_min=g.out_min,
                       u_max=g.out_max, tau_d=g.tau_d_s, surface=coarse)
    X = _inputs(np.random.default_rng(6), t, 500)
    for x in X:
        ap.step(*map(float, x))
        e = float(x[7] - x[5])
        ref.spd.step(e)
        assert ap.spd.kp == ref.spd.kp and ap.spd.integrator == ref.spd.integrator


def test_jsbsim_ap_throttle_equals_reference():
    t, model = trimmed_model("c172x", 5000.0, 100.0)
    profile = load_profile("c172x")
    a, b = (build_autopilot("jsbsim-ap", profile, model, dt=1 / 120) for _ in range(2))
    pure = fast.reference(fast.throttle_pi_step)
    X = _inputs(np.random.default_rng(8), t, 3000)
    out_a = np.array([fast.throttle_pi_step(a._st, a._pa, a._tab, x[5], x[7]) for x in X])
    out_b = np.array([pure(b._st, b._pa, b._tab, x[5], x[7]) for x in X])
    assert np.array_equal(out_a, out_b) and np.array_equal(a._st, b._st)
    assert a.spd.integrator != 0.0 and a.gains() == tuple(out_a[-1, 2:])
    assert a.spd.tau_d == profile.loops["jsbsim_ap"]["airspeed"].tau_d_s == 0.5


def test_kernel_non_finite_input_gives_non_finite_command():
    t, model = trimmed_model("c172p", 5000.0, 100.0)
    ap = build_autopilot("fpid-lqr", load_profile("c172p"), model, dt=1 / 120)
    out = ap.step(t.u_fps, t.w_fps, 0.0, t.theta_rad, float("nan"), t.vt_fps, t.h_ft, t.vt_fps)
    assert out[0] != out[0]   # the loop ends such a run as "non-finite command"
    ref = fast.reference(fast.dual_step)(ap._st.copy(), ap._pa, ap._tab, t.u_fps, t.w_fps, 0.0,
                                         t.theta_rad, float("nan"), t.vt_fps, t.h_ft, t.vt_fps, 0.0)
    assert ref[0] != ref[0]
    # A non-finite shaped climb rate too (issue 10's feedforward).
    out = ap.step(t.u_fps, t.w_fps, 0.0, t.theta_rad, t.h_ft, t.vt_fps, t.h_ft, t.vt_fps, float("nan"))
    assert out[0] != out[0]
