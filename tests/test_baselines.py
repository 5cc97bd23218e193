"""The tecs and cascade-pid baselines (issue 11): kernels against their own Python source,
the anti-windup and underspeed logic frame by frame, the profile tables, and real JSBSim
flights against the issue's goals.

Every flight has the harness's lateral hold (issue 9), so the full +/-1000 ft captures are
flown on both C172s; before it, the c172p's climb spiralled past 20 deg of bank 47 s into a
700 fpm climb and these tests had to stop there. The bank is logged and asserted physical.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import autopilot.loop as loop
from autopilot.controllers import cascade, tecs
from autopilot.controllers.autopilots import build_autopilot
from autopilot.errors import ConfigError
from autopilot.profile import load_profile
from autopilot.scenario import scenario_from_dict
from tests.conftest import REPO, trimmed_model
from tests.test_fast import _inputs

KT_FPS = 1.6878098571011957
CONTROLLERS = ("tecs", "cascade-pid")


def _doc(controller, *, change=0.0, duration_s=60.0, t_s=5.0, aircraft="c172p", altitude_ft=5000.0,
         airspeed_kts=100.0, initial=None):
    # The controllers' own laws on the raw reference (issue 11's goals); the same steps
    # behind the command-shaping layer are tested in test_shaping.py.
    doc = {"scenario": {"name": f"{controller}-step", "aircraft": aircraft, "controller": controller,
                        "duration_s": duration_s, "seed": 1, "shaping": "none"},
           "trim": {"altitude_ft": altitude_ft, "airspeed_kts": airspeed_kts},
           "reference": [{"signal": "h_ft", "kind": "step", "t_s": t_s, "change": change}] if change else []}
    if initial:
        doc["initial"] = initial
    return doc


def _fly(doc, monkeypatch=None):
    """Fly a scenario document; returns (RunResult, |bank| in deg per frame)."""
    r = loop.run_scenario(scenario_from_dict(doc, source="test_baselines"), log=False)
    return r, np.degrees(np.abs(r.data["phi_rad"]))


def _capture_overshoot_ft(r, t_s):
    d = r.data
    after = d["t_s"] >= t_s
    final = d["h_ref_ft"][-1]
    sign = math.copysign(1.0, final - d["h_ref_ft"][0])
    return float(np.max(sign * (d["h_ft"][after] - final)))


# -- kernels ------------------------------------------------------------------------------


def _recorded_inputs(controller, aircraft):
    """Frames recorded from a real flight (a +164 ft step), then the wandering sequence of
    test_fast, then the same far above its references: both throttle limits are reached."""
    s = scenario_from_dict(_doc(controller, change=164.0, duration_s=30.0, aircraft=aircraft), source="rec")
    r = loop.run_scenario(s, log=False)
    d = r.data
    rec = np.column_stack([d[k] for k in ("u_fps", "w_fps", "q_rad_s", "theta_rad", "h_ft", "vt_fps",
                                          "h_ref_ft", "vt_ref_fps")])
    t, _ = trimmed_model(aircraft, 5000.0, 100.0)
    wander = _inputs(np.random.default_rng(3), t, 6000)
    down = wander.copy()
    down[:, 6] -= 3000.0         # and far above the references: idle throttle, nose down
    down[:, 7] -= 60.0
    return np.vstack([rec, wander, down])


@pytest.mark.parametrize("controller", CONTROLLERS)
@pytest.mark.parametrize("aircraft", ["c172p", "c172x"])
def test_kernel_equals_its_python_source_bit_for_bit(controller, aircraft):
    _, model = trimmed_model(aircraft, 5000.0, 100.0)
    profile = load_profile(aircraft)
    fast = build_autopilot(controller, profile, model, dt=1 / 120)
    ref = build_autopilot(controller, profile, model, dt=1 / 120)
    X = _recorded_inputs(controller, aircraft)
    a = np.array([fast.step(*map(float, x)) for x in X])
    b = np.array([ref.step_reference(*map(float, x)) for x in X])
    lo, hi = profile.throttle_limits
    assert np.any(b[:, 1] == hi) and np.any(b[:, 1] == lo)      # the sequence saturates
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(fast._st, ref._st)


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_non_finite_input_gives_nan_commands(controller):
    t, model = trimmed_model("c172p", 5000.0, 100.0)
    ap = build_autopilot(controller, load_profile("c172p"), model, dt=1 / 120)
    x = [t.u_fps, t.w_fps, 0.0, t.theta_rad, t.h_ft, t.vt_fps, t.h_ft, t.vt_fps]
    for i in range(8):
        bad = list(x)
        bad[i] = math.nan if i % 2 else math.inf
        out = ap.step(*bad)
        assert out[0] != out[0] and out[1] != out[1], i
    assert all(v == v for v in ap.step(*x))


def test_tecs_throttle_integrator_freezes_while_saturated():
    """A 2000 ft climb demand at trim speed holds the throttle at its maximum: the throttle
    integrator never grows while the throttle is saturated high."""
    t, model = trimmed_model("c172p", 5000.0, 100.0)
    ap = build_autopilot("tecs", load_profile("c172p"), model, dt=1 / 120)
    grew_while_saturated = 0
    saturated = 0
    for _ in range(600):
        sat, integ = ap._st[tecs.THR_SAT], ap._st[tecs.THR_I]
        ap.step(t.u_fps, t.w_fps, 0.0, t.theta_rad, t.h_ft, t.vt_fps - 10.0, t.h_ft + 2000.0, t.vt_fps)
        if sat > 0:
            saturated += 1
            grew_while_saturated += ap._st[tecs.THR_I] > integ
    assert saturated > 100 and grew_while_saturated == 0


def test_cascade_integrators_freeze_while_saturated():
    t, model = trimmed_model("c172p", 5000.0, 100.0)
    ap = build_autopilot("cascade-pid", load_profile("c172p"), model, dt=1 / 120)
    n_sat = 0
    for _ in range(600):
        st = ap._st.copy()
        # Far below the reference, slow, sinking: the pitch demand and the throttle saturate high.
        el, thr, *_ = ap.step(t.u_fps - 40.0, t.w_fps + 20.0, 0.0, t.theta_rad - 0.2, t.h_ft, t.vt_fps - 40.0,
                              t.h_ft + 2000.0, t.vt_fps)
        if st[cascade.THR_SAT] > 0:
            n_sat += 1
            assert ap._st[cascade.SPD_I] <= st[cascade.SPD_I]
        if st[cascade.PITCH_SAT] > 0 or st[cascade.EL_SAT] < 0:
            assert ap._st[cascade.VS_I] <= st[cascade.VS_I]
    assert n_sat > 100 and thr == 1.0


def test_tecs_underspeed_protection():
    """AP_TECS's logic: below 0.9 TASmin at 95 % throttle -> full throttle and speed priority;
    kept while below the demanded height; left above 1.15 TASmin after the 3 s hold."""
    t, model = trimmed_model("c172p", 5000.0, 100.0)
    profile = load_profile("c172p")
    ap = build_autopilot("tecs", profile, model, dt=1 / 120)
    tas_min = ap._pa[tecs.TAS_MIN]
    np.testing.assert_allclose(tas_min, profile.baselines["tecs"]["airspeed_min_kcas"] * KT_FPS
                               * t.vt_fps / (t.airspeed_kts * KT_FPS))
    slow = 0.85 * tas_min
    u, w = slow * math.cos(t.alpha_rad), slow * math.sin(t.alpha_rad)
    normal = build_autopilot("tecs", profile, model, dt=1 / 120)
    for k in range(240):
        out = ap.step(u, w, 0.0, t.theta_rad, t.h_ft, slow, t.h_ft + 500.0, t.vt_fps)
        ref = normal.step(u * 1.5, w * 1.5, 0.0, t.theta_rad, t.h_ft, slow * 1.5, t.h_ft + 500.0, t.vt_fps)
    assert ap.underspeed and not normal.underspeed
    assert out[1] == profile.throttle_limits[1]
    # Speed priority: the pitch demand is below trim (nose down for speed) while climbing is asked.
    assert ap._st[tecs.PITCH_DEM] < t.theta_rad
    # Fast again but still below the demanded height: it stays underspeed until the hold
    # (3 s since TAS was last below 0.9 TASmin) has run, then leaves above 1.15 TASmin.
    fast = 1.2 * tas_min
    left = None
    for k in range(600):
        ap.step(fast * math.cos(t.alpha_rad), fast * math.sin(t.alpha_rad), 0.0, t.theta_rad,
                t.h_ft, fast, t.h_ft + 500.0, t.vt_fps)
        if not ap.underspeed:
            left = k
            break
    assert left is not None and abs(left - 3.0 * 120) <= 2


# -- profiles -----------------------------------------------------------------------------


@pytest.mark.parametrize("controller,table", [("tecs", "tecs"), ("cascade-pid", "cascade_pid")])
def test_profile_without_the_table_loads_and_the_controller_says_what_is_missing(tmp_path, controller, table):
    text = (REPO / "aircraft" / "c172p.toml").read_text()
    start = text.index(f"[{table}]")
    nxt = text.find("\n[", start + 1)
    stripped = text[:start] + (text[nxt + 1:] if nxt >= 0 else "")
    p = tmp_path / "old.toml"
    p.write_text(stripped)
    profile = load_profile(p)
    assert table not in profile.baselines
    _, model = trimmed_model("c172p", 5000.0, 100.0)
    build_autopilot("pid", profile, model, dt=1 / 120)               # other controllers still fly
    with pytest.raises(ConfigError, match=rf"old.toml: controller '{controller}' needs a \[{table}\] table"):
        build_autopilot(controller, profile, model, dt=1 / 120)


def test_shipped_profiles_have_both_tables_with_units(tmp_path):
    for name in ("c172p", "c172x"):
        p = load_profile(name)
        assert set(p.baselines) == {"tecs", "cascade_pid"}
        assert p.baselines["tecs"] == load_profile("c172p").baselines["tecs"]   # one tuning
    bad = tmp_path / "bad.toml"
    bad.write_text((REPO / "aircraft" / "c172p.toml").read_text().replace("spd_weight = 1.0", "spd_weight = 3.0"))
    with pytest.raises(ConfigError, match=r"tecs.spd_weight = 3.0: expected a number <= 2"):
        load_profile(bad)


# -- flights ------------------------------------------------------------------------------


def test_tecs_164_ft_step_goals(monkeypatch):
    """+164 ft (50 m): settles (2 %) within 25 s, <= 10 % overshoot, < 1.6 ft final error,
    airspeed within 3 ft/s of its reference throughout."""
    r, bank = _fly(_doc("tecs", change=164.0, duration_s=60.0), monkeypatch)
    assert r.terminated is None
    h = r.metrics.to_dict()["h_ft"]
    assert h["settling_time_s"] is not None and h["settling_time_s"] < 25.0
    assert h["overshoot_pct"] <= 10.0
    assert abs(r.data["h_ft"][-1] - r.data["h_ref_ft"][-1]) < 1.6
    assert r.metrics.to_dict()["vt_fps"]["max_abs_deviation"] < 3.0
    assert bank.max() < 10.0


def test_tecs_1000_ft_descent_c172p(monkeypatch):
    """-1000 ft at the sink limit and captured: airspeed within 5 kt, overshoot <= 30 ft (the
    descent's low power keeps the bank physical over the whole run)."""
    r, bank = _fly(_doc("tecs", change=-1000.0, duration_s=130.0), monkeypatch)
    assert r.terminated is None
    assert np.max(np.abs(r.data["vt_fps"] - r.data["vt_ref_fps"])) < 5.0 * KT_FPS
    assert _capture_overshoot_ft(r, 5.0) <= 30.0
    assert abs(r.data["h_ft"][-1] - r.data["h_ref_ft"][-1]) < 1.6
    assert bank.max() < 20.0


@pytest.mark.parametrize("aircraft", ["c172p", "c172x"])
@pytest.mark.parametrize("change", [1000.0, -1000.0])
def test_tecs_1000_ft_steps(aircraft, change):
    """+/-1000 ft: airspeed within 5 kt, capture overshoot <= 30 ft, climbing at the 700 fpm
    limit, wings level."""
    r, bank = _fly(_doc("tecs", change=change, duration_s=150.0, aircraft=aircraft))
    assert r.terminated is None and bank.max() < 2.0
    d = r.data
    assert np.max(np.abs(d["vt_fps"] - d["vt_ref_fps"])) < 5.0 * KT_FPS
    assert _capture_overshoot_ft(r, 5.0) <= 30.0
    assert abs(d["h_ft"][-1] - d["h_ref_ft"][-1]) < 5.0
    if change > 0:
        k20, k45 = 20 * 120, 45 * 120
        climb_fpm = (d["h_ft"][k45] - d["h_ft"][k20]) / (d["t_s"][k45] - d["t_s"][k20]) * 60.0
        assert 600.0 < climb_fpm <= 720.0


def _recovers_speed_first(r, change):
    d = r.data
    v0 = d["vt_fps"][0]
    back = np.flatnonzero(d["vt_fps"] >= d["vt_ref_fps"] - 5.0)
    assert back.size, "airspeed never recovered"
    k = back[0]
    assert d["h_ft"][k] - d["h_ft"][0] < 0.1 * change     # speed back before 10 % of the climb
    assert d["vt_fps"].min() >= v0 - 1.0
    return d["t_s"][k]


@pytest.mark.parametrize("aircraft", ["c172p", "c172x"])
def test_tecs_recovers_airspeed_before_climbing_then_captures(aircraft):
    """Started 25 ft/s (15 kt) below trim with +500 ft demanded at 0.5 s: airspeed comes back
    first, nothing stalls or terminates, and the climb is captured."""
    doc = _doc("tecs", change=500.0, duration_s=90.0, t_s=0.5, aircraft=aircraft,
               initial={"du_fps": -25.0})
    r, bank = _fly(doc)
    assert r.terminated is None and bank.max() < 5.0
    t_back = _recovers_speed_first(r, 500.0)
    if aircraft == "c172p":
        assert t_back < 8.0          # measured 5.1 s (12.1 s on the c172x, its lag and hysteresis)
    assert np.degrees(r.data["alpha_rad"].max()) < 5.0
    assert _capture_overshoot_ft(r, 0.5) <= 30.0
    assert abs(r.data["h_ft"][-1] - r.data["h_ref_ft"][-1]) < 5.0


def test_cascade_pid_100_ft_step_goals(monkeypatch):
    """+100 ft: settles (2 %) within 20 s, <= 5 % overshoot."""
    r, bank = _fly(_doc("cascade-pid", change=100.0, duration_s=60.0), monkeypatch)
    assert r.terminated is None
    h = r.metrics.to_dict()["h_ft"]
    assert h["settling_time_s"] is not None and h["settling_time_s"] < 20.0
    assert h["overshoot_pct"] <= 5.0
    assert bank.max() < 10.0


@pytest.mark.parametrize("controller,change", [("tecs", 164.0), ("cascade-pid", 100.0)])
@pytest.mark.parametrize("aircraft,altitude_ft,airspeed_kts", [
    ("c172p", 3000.0, 90.0), ("c172p", 8000.0, 95.0), ("c172x", 5000.0, 100.0)])
def test_unseen_trim_points_without_retuning(monkeypatch, controller, change, aircraft, altitude_ft,
                                             airspeed_kts):
    doc = _doc(controller, change=change, duration_s=45.0, aircraft=aircraft, altitude_ft=altitude_ft,
               airspeed_kts=airspeed_kts)
    r, _ = _fly(doc, monkeypatch)
    assert r.terminated is None
    assert r.metrics.to_dict()["h_ft"]["overshoot_pct"] <= 10.0


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_cli_runs_the_baselines(tmp_path, controller):
    import json

    from tests.conftest import run_cli

    out = tmp_path / "run.mcap"
    r = run_cli("run", str(REPO / "scenarios" / "paper" / "altitude_step.toml"), "--controller", controller,
                "--json", "--out", str(out))
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["controller"] == controller and d["terminated"] is None and out.exists()
    assert d["metrics"]["h_ft"]["overshoot_pct"] <= 5.0
