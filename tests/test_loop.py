"""The closed loop on real JSBSim: the paper's scenarios, goals, termination, bad scenarios, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from autopilot.errors import ConfigError
from autopilot.loop import run_scenario
from autopilot.log.reader import read_run_log
from autopilot.scenario import load_scenario
from tests.conftest import REPO, run_cli

PAPER = REPO / "scenarios" / "paper"


def _run(name, tmp_path, **kw):
    return run_scenario(load_scenario(PAPER / name), log_path=tmp_path / f"{name}.mcap", **kw)


def test_altitude_step_goals(tmp_path):
    """Issue goal: +100 ft settles (2 %) within 20 s, <= 5 % overshoot, < 1 ft error."""
    r = _run("altitude_step.toml", tmp_path)
    assert r.terminated is None and r.frames == 7200
    h = r.metrics.to_dict()["h_ft"]
    assert h["settling_time_s"] is not None and h["settling_time_s"] < 20.0
    assert h["overshoot_pct"] <= 5.0
    assert abs(h["steady_state_error"]) < 1.0
    assert r.metrics.to_dict()["vt_fps"]["max_abs_deviation"] < 3.0


def test_airspeed_step_goals(tmp_path):
    r = _run("airspeed_step.toml", tmp_path)
    assert r.terminated is None
    v = r.metrics.to_dict()["vt_fps"]
    assert v["settling_time_s"] is not None and v["settling_time_s"] < 30.0
    assert v["overshoot_pct"] <= 5.0
    assert abs(v["steady_state_error"]) < 0.5
    assert r.metrics.to_dict()["h_ft"]["max_abs_deviation"] < 20.0


@pytest.mark.parametrize("aircraft,altitude_ft,airspeed_kts", [
    ("c172x", 5000.0, 100.0), ("c172p", 3000.0, 90.0), ("c172p", 8000.0, 95.0)])
def test_steps_fly_elsewhere_without_retuning(tmp_path, aircraft, altitude_ft, airspeed_kts):
    """Gains from the profile and the linearisation at each trim, nothing tuned per point.

    The bounds are the design point's goals, with two stated exceptions measured here: the
    c172x's elevator actuator has a 0.05 rad hysteresis, so the altitude hold settles into a
    limit cycle of about +/-3 ft and the 2 % band of a 100 ft step (2 ft) is never entered
    there (its mean error is asserted instead); and the altitude held during the airspeed
    step is bounded at 25 ft, not 20 (measured 23.0 ft on the c172x, 20.2 ft at 8000 ft)."""
    over = {"scenario.aircraft": aircraft, "trim.altitude_ft": altitude_ft, "trim.airspeed_kts": airspeed_kts}
    alt = run_scenario(load_scenario(PAPER / "altitude_step.toml").with_options(**over), log=False)
    spd = run_scenario(load_scenario(PAPER / "airspeed_step.toml").with_options(**over), log=False)
    assert alt.terminated is None and spd.terminated is None
    tail = alt.data["t_s"] > 40.0
    err = alt.data["h_ft"][tail] - alt.data["h_ref_ft"][tail]
    assert abs(err.mean()) < 1.0 and np.max(np.abs(err)) < 5.0
    h = alt.metrics.to_dict()["h_ft"]
    assert h["overshoot_pct"] <= 5.0
    assert alt.metrics.to_dict()["vt_fps"]["max_abs_deviation"] < 3.0
    v = spd.metrics.to_dict()["vt_fps"]
    assert v["overshoot_pct"] <= 5.0
    verr = spd.data["vt_fps"][tail] - spd.data["vt_ref_fps"][tail]
    assert abs(verr.mean()) < 0.5
    assert spd.metrics.to_dict()["h_ft"]["max_abs_deviation"] < 25.0
    if aircraft == "c172p":
        assert h["settling_time_s"] is not None and h["settling_time_s"] < 25.0
        assert v["settling_time_s"] is not None and v["settling_time_s"] < 30.0


def test_throttle_step_with_elevator_fixed(tmp_path):
    """Fig. 9-10: throttle up, airspeed rises, the aircraft climbs slowly."""
    r = _run("throttle_step_elevator_fixed.toml", tmp_path)
    assert r.terminated is None
    d = r.data
    k6 = int(6 * 120)
    np.testing.assert_allclose(d["elevator"], 0.0)
    assert np.all(d["throttle"][k6:] > d["throttle"][0] + 0.149)
    assert d["vt_fps"][k6 + 5 * 120] > d["vt_fps"][k6] + 2.0
    climb = d["h_ft"][-1] - d["h_ft"][k6]
    assert climb > 50.0
    assert d["h_ft"][k6 + 120] - d["h_ft"][k6] < 5.0   # slowly: under 5 ft in the first second


def test_elevator_step_with_throttle_fixed(tmp_path):
    """Fig. 11-12: nose-up elevator at fixed throttle, the aircraft pitches up and climbs."""
    r = _run("elevator_step_throttle_fixed.toml", tmp_path)
    assert r.terminated is None
    d = r.data
    np.testing.assert_allclose(d["throttle"], d["throttle"][0])
    k6 = int(6 * 120)
    assert d["theta_rad"][k6 + 240] > d["theta_rad"][k6] + 0.01
    assert d["h_ft"][-1] > d["h_ft"][k6] + 30.0


def test_pitch_disturbance_rejected(tmp_path):
    r = _run("pitch_disturbance.toml", tmp_path)
    assert r.terminated is None
    d = r.data
    k10 = 10 * 120
    assert np.max(np.abs(d["theta_rad"][k10:k10 + 240] - d["theta_rad"][k10 - 1])) > 0.01  # it was upset
    assert abs(d["h_ft"][-1] - d["h_ft"][0]) < 2.0    # and it came back
    assert np.max(np.abs(d["h_ft"] - d["h_ft"][0])) < 20.0


def test_controller_comparison_all_fly(tmp_path):
    s = load_scenario(PAPER / "controller_comparison.toml")
    for controller in ("fpid-lqr", "pid-lqr", "fpid", "pid"):
        r = run_scenario(s, controller=controller, log=False)
        assert r.terminated is None, controller
        assert abs(r.data["h_ft"][-1] - r.data["h_ref_ft"][-1]) < 30.0, controller


def test_same_seed_same_frames(tmp_path):
    a = _run("altitude_step.toml", tmp_path)
    b = run_scenario(load_scenario(PAPER / "altitude_step.toml"), log_path=tmp_path / "b.mcap")
    for k in a.data:
        np.testing.assert_array_equal(a.data[k], b.data[k])
    assert Path(a.log).read_bytes() == Path(b.log).read_bytes()


def test_log_holds_the_frames(tmp_path):
    r = _run("altitude_step.toml", tmp_path)
    log = read_run_log(r.log, required_topics=["/frame"])
    f = log.topics["/frame"]
    assert log.frames == r.frames and not log.truncated
    for name in ("u_fps", "w_fps", "q_rad_s", "theta_rad", "h_ft", "vt_fps", "alpha_rad", "elevator",
                 "throttle", "h_ref_ft", "vt_ref_fps", "alt_kp", "alt_ki", "alt_kd", "spd_kp"):
        np.testing.assert_array_equal(f[name], r.data[name])
    np.testing.assert_allclose(f["t_s"], r.data["t_s"], atol=1e-9)
    assert log.metadata["seed"] == "1"
    assert "scenario.toml" in log.attachments and "model.json" in log.attachments


def test_stall_terminates(tmp_path):
    # -0.3 of nose-up elevator held at 100 KCAS zooms the c172p to 53 deg of pitch and stalls
    # it, wings level (issue 9: before the lateral hold this test held -0.6, which pulls 3.3 g,
    # loops through the vertical and stalled on its back; see test_lateral.py for that run).
    s = load_scenario(PAPER / "elevator_step_throttle_fixed.toml").with_options(**{"override.2.value": -0.3})
    r = run_scenario(s, log_path=tmp_path / "stall.mcap")
    assert r.terminated == "stall"
    assert r.frames < s.frames
    assert np.max(np.abs(r.data["phi_rad"])) < np.radians(5.0)
    assert any(e.kind == "terminated" and e.detail == "stall" for e in read_run_log(r.log).events)


BAD = [
    ("[scenario]\nname='x'\nduration_s=10\nfoo=1\n[trim]\naltitude_ft=5000\nairspeed_kts=100\n",
     r"unknown key scenario.foo"),
    ("[scenario]\nname='x'\nduration_s='ten'\n[trim]\naltitude_ft=5000\nairspeed_kts=100\n",
     r"scenario.duration_s = 'ten': expected a number"),
    ("[scenario]\nname='x'\nduration_s=-1\n[trim]\naltitude_ft=5000\nairspeed_kts=100\n",
     r"scenario.duration_s = -1.0: expected a number greater than 0"),
    ("[scenario]\nname='x'\nduration_s=10\ncontroller='lqr'\n[trim]\naltitude_ft=5000\nairspeed_kts=100\n",
     r"scenario.controller = 'lqr': expected one of 'fpid-lqr'"),
    ("[scenario]\nname='x'\nduration_s=10\n", r"missing table \[trim\]"),
    ("[scenario]\nname='x'\nduration_s=10\n[trim]\naltitude_ft=5000\nairspeed_kts=100\n"
     "[[reference]]\nsignal='h_ft'\nkind='step'\nt_s=1\nchange=1e5\n",
     r"reference\[0\].change = 100000.0: the altitude reference 105000 ft leaves the c172p envelope"),
    ("[scenario]\nname='x'\nduration_s=10\n[trim]\naltitude_ft=5000\nairspeed_kts=100\n"
     "[[reference]]\nsignal='vt_fps'\nkind='step'\nt_s=1\nchange=150\n",
     r"reference\[0\].change = 150.0: the airspeed reference 331.7 ft/s TAS leaves the c172p envelope"),
    ("[scenario]\nname='x'\nduration_s=10\n[trim]\naltitude_ft=5000\nairspeed_kts=100\n"
     "[[reference]]\nsignal='pitch'\nkind='step'\nt_s=1\nchange=1\n",
     r"reference\[0\].signal = 'pitch': expected one of 'h_ft', 'vt_fps'"),
    ("[scenario]\nname='x'\nduration_s=10\ncontroller='jsbsim-ap'\n[trim]\naltitude_ft=5000\nairspeed_kts=100\n",
     r"jsbsim-ap.*only on the c172x"),
    ("[scenario]\nname='x'\nduration_s=10\n[trim]\naltitude_ft=5000\nairspeed_kts=10\n",
     r"airspeed_kts = 10.0: too slow for the c172p envelope"),
]


@pytest.mark.parametrize("text,match", BAD)
def test_bad_scenarios(tmp_path, text, match):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        run_scenario(load_scenario(p), log=False)


def test_cli_run_json_and_bad_input(tmp_path):
    out = tmp_path / "alt.mcap"
    png = tmp_path / "alt.png"
    r = run_cli("run", str(PAPER / "altitude_step.toml"), "--json", "--out", str(out), "--plot", str(png))
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    for key in ("scenario", "controller", "frames", "sim_time_s", "terminated", "log", "metrics"):
        assert key in d
    for sig in ("h_ft", "vt_fps"):
        for key in ("rise_time_s", "settling_time_s", "overshoot_pct", "peak_time_s", "steady_state_error",
                    "iae", "max_abs_deviation"):
            assert key in d["metrics"][sig]
    assert out.exists() and png.stat().st_size > 10_000
    bad = tmp_path / "bad.toml"
    bad.write_text(BAD[0][0])
    r = run_cli("run", str(bad))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and r.stderr.count("\n") == 1
    assert "unknown key scenario.foo" in r.stderr


def test_cli_trim_json():
    r = run_cli("trim", "--aircraft", "c172p", "--altitude-ft", "5000", "--airspeed-kts", "100", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["states"] == ["u", "w", "q", "theta", "h"] and d["inputs"] == ["elevator", "throttle"]
    assert set(d["trim"]) >= {"throttle", "elevator", "theta_rad", "alpha_rad", "u_fps", "w_fps", "h_ft"}
    assert np.array(d["M"]).shape == (5, 5) and np.array(d["B"]).shape == (5, 2)
    assert d["controllability_rank"] == 5 and d["observability_rank"] == 5
    assert len(d["eigenvalues"]) == 5


@pytest.mark.parametrize("args,match", [
    (["trim", "--aircraft", "c999"], "unknown aircraft 'c999'"),
    (["trim", "--altitude-ft", "-5"], "altitude_ft = -5.0: expected a finite altitude >= 0 ft"),
    (["trim", "--altitude-ft", "nan"], "argument --altitude-ft: 'nan': expected a finite number"),
    (["trim", "--airspeed-kts", "300"], "airspeed_kts = 300.0: too fast for the c172p envelope"),
    (["run", "/nonexistent.toml"], "/nonexistent.toml: no such file"),
])
def test_cli_bad_input(args, match):
    r = run_cli(*args)
    assert r.returncode == 2
    assert match in r.stderr and "Traceback" not in r.stderr
    assert r.stdout == ""


def test_jsbsim_ap_flies_the_c172x(tmp_path):
    """The stock ap/altitude_hold flies the elevator; the logged elevator is its command."""
    s = load_scenario(PAPER / "altitude_step.toml").with_options(**{"scenario.aircraft": "c172x"})
    r = run_scenario(s, controller="jsbsim-ap", log=False)
    assert r.terminated is None
    d = r.data
    assert np.ptp(d["elevator"]) > 0.05          # ap/elevator_cmd moved
    k25 = 25 * 120
    assert d["h_ft"][k25] - d["h_ft"][0] > 50.0  # it climbs toward the new setpoint
    assert np.max(np.abs(d["h_ft"] - d["h_ref_ft"])[k25:]) < 150.0


@pytest.mark.parametrize("changes,reason", [
    ({"override.2.value": 0.6, "scenario.duration_s": 60.0}, "overspeed"),
    ({"override.2.value": 0.3, "trim.altitude_ft": 400.0, "scenario.duration_s": 60.0}, "ground contact"),
])
def test_other_terminations(changes, reason):
    s = load_scenario(PAPER / "elevator_step_throttle_fixed.toml").with_options(**changes)
    r = run_scenario(s, log=False)
    assert r.terminated == reason
    assert r.frames < s.frames


@pytest.mark.parametrize("estimator", ["none", "aukf"])
def test_turbulence_does_not_corrupt_the_design(estimator):
    """Regression (found by the disturbance campaign): turbulence switched on before the
    linearisation made the finite differences noise, and the LQR on them dived the aircraft
    into an overspeed within 10 s. It is switched on once the design is done."""
    over = {"atmosphere.turbulence_severity": 2, "scenario.estimator": estimator}
    if estimator == "aukf":
        noise = load_scenario(PAPER / "noise_aukf.toml")
        over.update({"sensors": {"noise_std": dict(noise.noise_std)}, "estimator": dict(noise.estimator_options)})
    s = load_scenario(PAPER / "altitude_step.toml").with_options(**over)
    r = run_scenario(s, log=False)
    assert r.terminated is None
    assert abs(r.data["h_ft"][-1] - r.data["h_ref_ft"][-1]) < 20.0
    calm = run_scenario(load_scenario(PAPER / "altitude_step.toml"), log=False)
    assert not np.array_equal(r.data["q_rad_s"], calm.data["q_rad_s"])   # the air did move


# --- [design]: the autopilot designed at another point than the one flown (issue 12) ----------


def _short(**options):
    return load_scenario(PAPER / "altitude_step.toml").with_options(
        **{"scenario.duration_s": 20.0, **options})


@pytest.mark.parametrize("controller", ["fpid-lqr", "pid-lqr"])
def test_design_point_off_flies_the_flown_trim_without_a_bump(tmp_path, controller):
    """Designed at 110 KCAS, flown at 100: from zero integrators the first frame would ask for
    full throttle (the design trim's forward speed is 18 ft/s faster); engaged, it commands the
    flown trim's elevator and throttle, the aircraft stays in trim until the step at 5 s, and
    the +100 ft step is about the flown trim."""
    from autopilot.replay import resimulate

    nominal = run_scenario(_short(**{"scenario.controller": controller}),
                           log_path=tmp_path / "nominal.mcap")
    t_fly = nominal.trim
    r = run_scenario(_short(**{"scenario.controller": controller, "design.airspeed_kts": 110.0}),
                     log_path=tmp_path / "design.mcap")
    td, d = r.trim, r.data
    assert td.airspeed_kts == 110.0 and td.altitude_ft == t_fly.altitude_ft
    assert td.vt_fps - t_fly.vt_fps > 15.0
    # The autopilot's design is the 110 KCAS one; the references are about the flown trim.
    log = read_run_log(tmp_path / "design.mcap")
    assert log.attachments["trim.json"]["airspeed_kts"] == 110.0
    assert log.attachments["design_point.json"]["flown_trim"]["airspeed_kts"] == 100.0
    k_nominal = read_run_log(tmp_path / "nominal.mcap").attachments["lqr.json"]["K"]
    assert np.abs(np.subtract(log.attachments["lqr.json"]["K"], k_nominal)).max() > 1e-3
    assert d["h_ref_ft"][0] == t_fly.h_ft and d["vt_ref_fps"][0] == t_fly.vt_fps
    assert d["h_ref_ft"][-1] == t_fly.h_ft + 100.0 and d["vt_ref_fps"][-1] == t_fly.vt_fps
    # Bumpless: the first frame's commands are the flown trim's (about the design pitch trim).
    assert abs(d["elevator"][0] - (t_fly.elevator - td.elevator)) < 1e-9
    assert abs(d["throttle"][0] - t_fly.throttle) < 1e-9
    assert any(e.kind == "engage" for e in log.events)
    before = d["t_s"] < 5.0
    assert np.abs(d["q_rad_s"][before]).max() < 1e-3
    assert np.ptp(d["h_ft"][before]) < 0.05 and np.ptp(d["vt_fps"][before]) < 0.05
    h = r.metrics.to_dict()["h_ft"]
    assert r.terminated is None and abs(h["steady_state_error"]) < 2.0
    # replay --resim flies the [design] scenario again, bit for bit.
    assert resimulate(tmp_path / "design.mcap").identical


def test_a_design_point_equal_to_trim_is_the_nominal_flight_bit_for_bit():
    a = run_scenario(_short(), log=False).data
    b = run_scenario(_short(**{"design.airspeed_kts": 100.0, "design.altitude_ft": 5000.0}),
                     log=False).data
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.parametrize("extra,match", [
    ("[design]\nairspeed_kts = 200.0\n", "design.airspeed_kts = 200.0: too fast for the c172p"),
    ("[design]\naltitude_ft = 20000.0\n", "design.altitude_ft = 20000.0: above the c172p envelope"),
    ("[design]\nairspeed_kts = 110.0\n[engage]\naltitude_ft = 5000.0\nairspeed_kts = 110.0\n",
     "[design] and [engage] both given: expected one of them"),
    ("[design]\nairspeed_kts = 110.0\n[[override]]\ninput = 'throttle'\nt_s = 1.0\nvalue = 0.1\n",
     "[design] with override[0] (input 'throttle'): expected no [[override]]"),
    ("[design]\nairspeed = 110.0\n", "unknown key design.airspeed: expected one of airspeed_kts"),
])
def test_bad_design_tables_are_one_line(tmp_path, capsys, extra, match):
    from autopilot.cli import main

    f = tmp_path / "d.toml"
    f.write_text((PAPER / "altitude_step.toml").read_text() + "\n" + extra)
    assert main(["run", str(f), "--out", str(tmp_path / "d.mcap")]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"autopilot: error: {f}: ") and match in line, line
    assert not (tmp_path / "d.mcap").exists()
