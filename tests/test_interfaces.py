"""The contracts of autopilot.interfaces (issue 13): the shipped autopilots and estimators
satisfy their Protocols, and the Termination and RunStatus values are the logged strings."""

from __future__ import annotations

import inspect
import json
import math

import numpy as np
import pytest

from autopilot.controllers.autopilots import build_autopilot
from autopilot.estimation.aukf import AdaptiveUnscentedKalmanFilter
from autopilot.estimation.ukf import UnscentedKalmanFilter
from autopilot.interfaces import (AUTOPILOT_STEP_PARAMETERS, Autopilot, Estimator, RunStatus,
                                  Termination)
from autopilot.profile import load_profile
from tests.conftest import trimmed_model
from tests.plants import light_aircraft

CONTROLLERS = [("c172p", "fpid-lqr"), ("c172p", "pid-lqr"), ("c172p", "fpid"), ("c172p", "pid"),
               ("c172p", "tecs"), ("c172p", "cascade-pid"), ("c172x", "jsbsim-ap")]


def _step_signature_matches(step, names):
    """The bound `step` takes exactly `names`, positionally, the last one defaulting to 0.0."""
    params = list(inspect.signature(step).parameters.values())
    assert [p.name for p in params] == list(names)
    assert all(p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) for p in params)
    return params


@pytest.mark.parametrize("aircraft, controller", CONTROLLERS)
def test_shipped_autopilots_satisfy_the_protocol(aircraft, controller):
    t, model = trimmed_model(aircraft, 5000.0, 100.0)
    ap = build_autopilot(controller, load_profile(aircraft), model, dt=1 / 120)
    assert isinstance(ap, Autopilot)
    assert ap.name == controller
    params = _step_signature_matches(ap.step, AUTOPILOT_STEP_PARAMETERS)
    assert params[-1].default == 0.0
    assert all(p.default is inspect.Parameter.empty for p in params[:-1])
    if not hasattr(ap, "attach"):   # jsbsim-ap steps JSBSim's own autopilot: flown in test_loop
        out = ap.step(t.u_fps, t.w_fps, 0.0, t.theta_rad, t.h_ft, t.vt_fps, t.h_ft, t.vt_fps)
        assert len(out) == 8 and all(isinstance(v, float) and math.isfinite(v) for v in out)
    # Rule 6: the engagement slots, where declared, index the state array.
    slots = getattr(ap, "ENGAGE_SLOTS", ())
    assert len(slots) <= 2
    assert all(0 <= s < len(ap._st) for s in slots)


def _filters():
    F, G, x_trim, u_trim = light_aircraft()
    kw = dict(dt_s=1 / 120, x_trim=x_trim, u_trim=u_trim, P0=np.eye(5), Q=np.eye(5) * 1e-4,
              R=np.diag([1e-6, 1e-6, 0.01, 0.25]))
    return [UnscentedKalmanFilter(F, G, **kw), AdaptiveUnscentedKalmanFilter(F, G, **kw)], x_trim, u_trim


def test_shipped_estimators_satisfy_the_protocol():
    filters, x_trim, u_trim = _filters()
    for est in filters:
        assert isinstance(est, Estimator)
        _step_signature_matches(est.step, ("z", "u"))
        z = np.array([0.0, x_trim[3], math.hypot(x_trim[0], x_trim[1]), x_trim[4]])
        x = est.step(z, u_trim)
        assert x.shape == (5,) and np.all(np.isfinite(x))
        assert est.innovation.shape == (4,)
        assert isinstance(est.adaptive_factor, float) and isinstance(est.fading_factor, float)
    assert filters[0].adaptive_factor == 1.0 and filters[0].fading_factor == 1.0


def test_a_class_without_step_is_not_an_autopilot_or_estimator():
    class NoStep:
        name = "x"
        innovation = np.zeros(4)
        adaptive_factor = fading_factor = 1.0

    assert not isinstance(NoStep(), Autopilot)
    assert not isinstance(NoStep(), Estimator)


def test_termination_and_status_values_are_the_logged_strings():
    assert [m.value for m in Termination] == ["ground contact", "stall", "non-finite state",
                                              "non-finite command", "overspeed", "bank limit",
                                              "load limit"]
    assert Termination.GROUND == "ground contact"
    assert f"{Termination.STALL}" == str(Termination.STALL) == "stall"
    assert json.dumps({"terminated": Termination.NAN}) == '{"terminated": "non-finite state"}'
    assert [m.value for m in RunStatus] == ["ok", "failed"]
    assert f"{RunStatus.OK}" == "ok" and RunStatus.FAILED == "failed"


def test_loop_termination_is_the_interfaces_enum():
    from autopilot import loop

    assert loop.Termination is Termination
