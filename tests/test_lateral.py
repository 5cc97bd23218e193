"""The whole aircraft (issue 9): the lateral linearisation against JSBSim's own nonlinear
response, the lateral hold's kernel, and the flights that spiralled before it existed."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.linalg import expm

from autopilot.controllers.lateral import LateralHold, design_lateral, lateral_step
from autopilot.errors import ConfigError
from autopilot.loop import run_scenario
from autopilot.plant.lateral import linearise_lateral
from autopilot.plant.session import JSBSimSession
from autopilot.plant.trim import set_state, trim
from autopilot.profile import load_profile
from autopilot.scenario import load_scenario, scenario_from_dict
from tests.conftest import REPO, run_cli

PAPER = REPO / "scenarios" / "paper"


def _lateral(aircraft: str, altitude_ft: float, airspeed_kts: float):
    prof = load_profile(aircraft)
    s = JSBSimSession(prof)
    t = trim(s, altitude_ft=altitude_ft, airspeed_kts=airspeed_kts)
    return prof, s, t, linearise_lateral(s, t)


@pytest.mark.parametrize("aircraft", ["c172p", "c172x"])
def test_lateral_model_predicts_jsbsims_nonlinear_response(aircraft):
    """4 s of free response to 3 ft/s of sideslip velocity, controls at trim: the linear
    model's prediction within 6 % of JSBSim's own flight on every lateral state (measured
    2.2-3.9 %), Dutch roll, roll subsidence and spiral included."""
    prof, s, t, lat = _lateral(aircraft, 5000.0, 100.0)
    try:
        f = s.fdm
        set_state(f, t.x, v_fps=3.0, psi_rad=t.psi_rad)
        f[prof.elevator_cmd] = 0.0
        f[prof.throttle_cmd] = t.throttle
        f[prof.aileron_cmd] = t.aileron
        f[prof.rudder_cmd] = t.rudder
        f.run_ic()
        flown = []
        for _ in range(480):
            flown.append([f["velocities/v-fps"], f["velocities/p-rad_sec"],
                          f["velocities/r-rad_sec"], f["attitude/phi-rad"]])
            f.run()
    finally:
        s.close()
    flown = np.array(flown)
    ts = np.arange(480) / 120.0
    F = lat.F[:4, :4]
    lin = np.array([expm(F * tk) @ np.array([3.0, 0.0, 0.0, 0.0]) for tk in ts])
    for i, name in enumerate(("v", "p", "r", "phi")):
        rel = np.max(np.abs(flown[:, i] - lin[:, i])) / np.max(np.abs(lin[:, i]))
        assert rel < 0.06, (name, rel)
    modes = lat.modes()
    assert set(modes) == {"dutch_roll", "roll_subsidence", "spiral"}
    assert 1.5 < abs(modes["dutch_roll"]) < 3.5 and modes["dutch_roll"].real < 0
    assert modes["roll_subsidence"].real < -3.0


@pytest.mark.parametrize("aircraft,points", [
    ("c172p", [(5000.0, 100.0), (3000.0, 90.0), (8000.0, 95.0), (5000.0, 70.0)]),
    ("c172x", [(5000.0, 100.0), (3000.0, 90.0), (6000.0, 80.0)]),
])
def test_lateral_design_is_stable_and_its_feedforward_is_a_steady_turn(aircraft, points):
    for h, v in points:
        prof, s, t, lat = _lateral(aircraft, h, v)
        s.close()
        d = design_lateral(lat, prof.lateral.q, prof.lateral.r)
        assert np.all(d.closed_loop_eigenvalues.real < -0.05), (h, v, d.closed_loop_eigenvalues)
        # N: v = 0 and every derivative of [v p r phi] zero at phi = 1 rad.
        x = np.array([0.0, d.N[0], d.N[1], 1.0])
        np.testing.assert_allclose(lat.F[:4, :4] @ x + lat.G[:4] @ d.N[2:], 0.0, atol=1e-9)
        # A coordinated turn's yaw rate is about g tan(phi) / V: the small-angle slope g / V.
        assert d.N[1] == pytest.approx(32.17 / t.vt_fps, rel=0.05)


def test_lateral_kernel_equals_its_python_reference_bit_for_bit():
    prof, s, t, lat = _lateral("c172p", 5000.0, 100.0)
    s.close()
    a = LateralHold(prof, lat, dt=1 / 120, heading_rad=0.3)
    b = LateralHold(prof, lat, dt=1 / 120, heading_rad=0.3)
    rng = np.random.default_rng(7)
    for k in range(3000):
        x = rng.normal(size=5) * np.array([3.0, 0.1, 0.1, 0.2, 2.0])
        if k % 500 == 7:
            x[4] = 6.2 if k % 1000 == 7 else -3.1   # wrap-round of the heading error
        got = lateral_step(a.state, a.params, *x)
        ref = lateral_step.py_func(b.state, b.params, *x)
        assert np.array_equal(np.array(got), np.array(ref)), k
        assert np.array_equal(a.state, b.state)
    assert np.isnan(lateral_step(a.state, a.params, math.nan, 0.0, 0.0, 0.0, 0.0)[0])


def _scenario(aircraft, altitude_ft, airspeed_kts, refs, duration_s, **tables):
    doc = {"scenario": {"name": "whole-aircraft", "aircraft": aircraft, "duration_s": duration_s,
                        "seed": 1},
           "trim": {"altitude_ft": altitude_ft, "airspeed_kts": airspeed_kts},
           "reference": [{"signal": sig, "kind": "step", "t_s": t_s, "change": c}
                         for sig, t_s, c in refs]}
    doc.update(tables)
    return scenario_from_dict(doc, source="<test>")


def _heading_error_deg(d, heading_rad):
    return np.degrees(np.abs(np.remainder(d["psi_rad"] - heading_rad + math.pi, 2 * math.pi) - math.pi))


# The runs of the issue that spiralled and were recorded as "ran to the end".
SPIRALS = [
    ("c172p", 5000.0, 100.0, ("h_ft", 5.0, 1000.0)),
    ("c172x", 5000.0, 100.0, ("h_ft", 5.0, 1000.0)),
    ("c172p", 5000.0, 100.0, ("vt_fps", 5.0, -40.0)),
    ("c172x", 5000.0, 75.0, ("vt_fps", 5.0, -10.0)),
]


@pytest.mark.parametrize("aircraft,h,v,ref", SPIRALS)
def test_the_runs_that_spiralled_fly_with_the_lateral_hold(aircraft, h, v, ref):
    r = run_scenario(_scenario(aircraft, h, v, [ref], 200.0), log=False)
    d = r.data
    assert r.terminated is None
    assert np.max(np.abs(d["phi_rad"])) < np.radians(2.0)
    assert np.max(_heading_error_deg(d, r.trim.psi_rad)) < 3.0
    assert r.envelope.bank_max_deg == pytest.approx(np.degrees(np.max(np.abs(d["phi_rad"]))))
    if ref[0] == "vt_fps":
        assert np.max(np.abs(d["h_ft"] - d["h_ref_ft"])) < 40.0
    else:
        assert abs(d["h_ft"][-1] - d["h_ref_ft"][-1]) < 20.0


def test_free_lateral_axis_spirals_into_the_bank_limit():
    """Without the hold the +1000 ft c172p step spirals; it now ends as a bank limit."""
    r = run_scenario(_scenario("c172p", 5000.0, 100.0, [("h_ft", 5.0, 1000.0)], 200.0,
                               lateral={"mode": "free"}), log=False)
    assert r.terminated == "bank limit"
    assert r.sim_time_s < 200.0
    assert np.all(r.data["aileron"] == 0.0) and np.all(r.data["rudder"] == 0.0)
    assert r.lateral_mode == "free"
    assert any(w.kind == "bank" for w in r.warnings) is False   # no hold, no hold warning


def test_milspec_turbulence_severity_3_is_held():
    """300 s of Milspec severity 3 (25 ft/s at 20 ft): 20 deg of bank in 30 s with the
    controls fixed before the hold; now at most 15 deg and 5 deg RMS (measured 4.3 / 1.2)."""
    r = run_scenario(_scenario("c172p", 5000.0, 100.0, [], 300.0,
                               atmosphere={"turbulence_severity": 3, "windspeed_20ft_fps": 25.0}),
                     log=False)
    phi = np.degrees(r.data["phi_rad"])
    assert r.terminated is None
    assert np.max(np.abs(phi)) <= 15.0
    assert np.sqrt(np.mean(phi ** 2)) <= 5.0


def test_open_loop_overrides_keep_the_lateral_hold():
    s = load_scenario(PAPER / "throttle_step_elevator_fixed.toml").with_options(**{"scenario.duration_s": 120.0})
    r = run_scenario(s, log=False)
    assert r.lateral_mode == "hold" and r.terminated is None
    assert np.max(np.abs(r.data["phi_rad"])) < np.radians(2.0)
    free = run_scenario(s.with_options(**{"lateral.mode": "free"}), log=False)
    # The throttle step's torque rolls the free aircraft more than the held one.
    assert np.max(np.abs(free.data["phi_rad"])) > 2 * np.max(np.abs(r.data["phi_rad"]))


def test_heading_change_is_flown_at_a_limited_bank():
    r = run_scenario(_scenario("c172p", 5000.0, 100.0, [], 90.0, lateral={"heading_deg": 40.0}),
                     log=False)
    d = r.data
    assert r.terminated is None
    limit = load_profile("c172p").lateral.bank_demand_max_deg
    assert np.max(np.abs(np.degrees(d["phi_ref_rad"]))) <= limit + 1e-9
    assert np.max(np.abs(np.degrees(d["phi_rad"]))) < limit + 3.0
    assert _heading_error_deg(d, math.radians(40.0))[-1] < 1.0
    assert any(w.kind == "bank" for w in r.warnings)   # above 10 deg while the hold is on


@pytest.mark.parametrize("name", ["altitude_step", "airspeed_step", "controller_comparison",
                                  "pitch_disturbance", "noise_aukf",
                                  "throttle_step_elevator_fixed", "elevator_step_throttle_fixed"])
def test_paper_scenarios_stay_wings_level(name):
    """Calm air, every shipped paper scenario: |phi| at most 2 deg and the heading within
    3 deg of its hold value."""
    r = run_scenario(load_scenario(PAPER / f"{name}.toml"), log=False)
    assert r.terminated is None
    assert r.envelope.bank_max_deg <= 2.0
    assert np.max(_heading_error_deg(r.data, r.trim.psi_rad)) <= 3.0


def test_load_limit_terminates(tmp_path):
    """The +100 ft step pulls 1.38 g at once (issue 10): with a 1.2 g limit it is a load limit."""
    text = (REPO / "aircraft" / "c172p.toml").read_text()
    prof = tmp_path / "c172p-tight.toml"
    prof.write_text(text.replace("nz_max_g = 3.8", "nz_max_g = 1.2"))
    s = load_scenario(PAPER / "altitude_step.toml").with_options(**{"scenario.aircraft": str(prof)})
    r = run_scenario(s, log_path=tmp_path / "load.mcap")
    assert r.terminated == "load limit"
    assert 5.0 < r.sim_time_s < 6.0
    p = run_cli("replay", str(tmp_path / "load.mcap"), "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["terminated"] == "load limit"


def test_power_limited_climb_warns_of_a_saturated_throttle(tmp_path):
    # Full throttle held open loop from 2 s (the override adds 0.3 to the trim's 0.74: at the
    # limit for the rest of the minute) while the autopilot holds altitude on the elevator.
    r = run_scenario(_scenario("c172p", 5000.0, 100.0, [], 60.0,
                               override=[{"input": "throttle", "t_s": 2.0, "value": 0.3}]),
                     log_path=tmp_path / "climb.mcap")
    sat = [w for w in r.warnings if w.kind == "saturation"]
    assert sat and "throttle" in sat[0].detail
    # The run's JSON and the replay's give the same warnings and envelope.
    p = run_cli("replay", str(tmp_path / "climb.mcap"), "--json")
    assert p.returncode == 0, p.stderr
    replayed = json.loads(p.stdout)
    ran = json.loads(json.dumps(r.as_dict()))
    assert replayed["warnings"] == ran["warnings"]
    assert replayed["envelope"] == ran["envelope"]
    assert replayed["metrics"]["handling"] == ran["metrics"]["handling"]
    from autopilot.log.reader import read_run_log

    events = [e for e in read_run_log(tmp_path / "climb.mcap").events if e.kind == "warning"]
    assert len(events) == len(r.warnings)


def test_frame_topic_carries_the_whole_aircraft(tmp_path):
    from autopilot.log.reader import read_run_log

    r = run_scenario(load_scenario(PAPER / "altitude_step.toml"), log_path=tmp_path / "a.mcap")
    log = read_run_log(r.log)
    fields = log["/frame"].fields
    for name in ("phi_rad", "psi_rad", "beta_rad", "p_rad_s", "r_rad_s", "nz_g", "hdot_fps",
                 "aileron", "rudder"):
        assert name in fields
    # nz is 1 g in trimmed level flight; hdot is up positive and agrees with h's derivative.
    d = r.data
    assert d["nz_g"][0] == pytest.approx(1.0, abs=0.01)
    dh = np.gradient(d["h_ft"], d["t_s"])
    np.testing.assert_allclose(d["hdot_fps"][100:-100], dh[100:-100], atol=0.05)
    assert "lateral.json" in log.attachments and "lateral_model.json" in log.attachments
    h = r.metrics.handling
    assert h.nz_max_g == pytest.approx(np.max(d["nz_g"]))
    assert h.hdot_max_fpm == pytest.approx(60 * np.max(np.abs(d["hdot_fps"])))


LATERAL_BAD = [
    ('[lateral]\nmode = "loose"\n', r"lateral\.mode = 'loose': expected one of 'hold', 'free'"),
    ("[lateral]\nheading_deg = 360.0\n", r"lateral\.heading_deg = 360\.0: expected a heading in \[0, 360\)"),
    ("[lateral]\nheading_deg = -5.0\n", r"lateral\.heading_deg = -5\.0"),
]


@pytest.mark.parametrize("table,message", LATERAL_BAD)
def test_bad_lateral_table_is_one_line_and_exit_2(tmp_path, table, message):
    f = tmp_path / "bad.toml"
    f.write_text("[scenario]\nname = 'x'\nduration_s = 5.0\n[trim]\naltitude_ft = 5000.0\n"
                 "airspeed_kts = 100.0\n" + table)
    with pytest.raises(ConfigError, match=message):
        load_scenario(f)
    p = run_cli("run", str(f))
    assert p.returncode == 2
    assert len(p.stderr.strip().splitlines()) == 1 and str(f) in p.stderr


PROFILE_BAD = [
    ("bank_max_deg = 45.0", "bank_max_deg = 95.0", r"envelope\.bank_max_deg = 95\.0: expected a number <= 90"),
    ("bank_max_deg = 45.0", "bank_max_deg = 0.0", r"envelope\.bank_max_deg = 0\.0: expected a number greater than 0"),
    ("nz_max_g = 3.8", "nz_max_g = 0.9", r"nz_max_g = 0\.9: expected load limits that bracket 1 g"),
    ("nz_min_g = -1.52", "nz_min_g = 1.1", r"nz_min_g = 1\.1.*bracket 1 g"),
]


@pytest.mark.parametrize("old,new,message", PROFILE_BAD)
def test_bad_envelope_limits_are_one_line_and_exit_2(tmp_path, old, new, message):
    prof = tmp_path / "c172p-bad.toml"
    prof.write_text((REPO / "aircraft" / "c172p.toml").read_text().replace(old, new))
    with pytest.raises(ConfigError, match=message):
        load_profile(prof)
    p = run_cli("trim", "--aircraft", str(prof))
    assert p.returncode == 2
    assert len(p.stderr.strip().splitlines()) == 1 and str(prof) in p.stderr
