"""The compiled autopilot kernels against the Python reference they implement, frame by frame."""

from __future__ import annotations

import numpy as np
import pytest

from autopilot.controllers.autopilots import build_autopilot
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
    fast = build_autopilot(controller, profile, model, dt=1 / 120)
    ref = build_autopilot(controller, profile, model, dt=1 / 120)
    X = _inputs(np.random.default_rng(3), t, 6000)
    a = np.array([fast.step(*map(float, x)) for x in X])
    b = np.array([ref.step_reference(*map(float, x)) for x in X])
    # Both saturate somewhere in the sequence, and the gains move: the test covers them.
    assert np.ptp(b[:, 2]) > 0 or controller in ("pid-lqr", "pid")
    assert np.any(b[:, 1] == profile.throttle_limits[1]) or np.any(b[:, 1] == profile.throttle_limits[0])
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    # The kernel's state holds what the Python loops hold.
    np.testing.assert_allclose(fast._st[0], ref.alt.integrator, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(fast._st[8], ref.spd.integrator, rtol=1e-12, atol=1e-15)


def test_kernel_non_finite_input_gives_non_finite_command():
    t, model = trimmed_model("c172p", 5000.0, 100.0)
    ap = build_autopilot("fpid-lqr", load_profile("c172p"), model, dt=1 / 120)
    out = ap.step(t.u_fps, t.w_fps, 0.0, t.theta_rad, float("nan"), t.vt_fps, t.h_ft, t.vt_fps)
    assert out[0] != out[0]   # the loop ends such a run as "non-finite command"
