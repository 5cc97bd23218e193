"""Messages that blamed the wrong thing or inputs that went nowhere (issue 15, G)."""

from __future__ import annotations

import dataclasses

import pytest

from autopilot.errors import ConfigError, TrimError
from autopilot.plant.session import JSBSimSession
from autopilot.plant.trim import trim
from autopilot.profile import load_profile
from autopilot.scenario import load_scenario
from tests.conftest import REPO

SCENARIO = REPO / "scenarios" / "paper" / "altitude_step.toml"


def test_a_trim_too_steep_is_blamed_on_the_climb_angle():
    with JSBSimSession(load_profile("c172p")) as s:
        # The cause named as tools/envelope_sweep.py classifies it (power), with the climb
        # named as what it cannot give (issue 15: not blamed on the altitude).
        with pytest.raises(TrimError, match=r"gamma 10 deg: power: full throttle makes \d+ hp .* "
                                            r"\(too steep: it holds level flight there, but not a 10 "
                                            r"deg climb\)"):
            trim(s, altitude_ft=5000.0, airspeed_kts=100.0, gamma_deg=10.0)


def test_a_trim_too_heavy_is_blamed_on_the_mass():
    with JSBSimSession(load_profile("c172p")) as s:
        s.fdm["inertia/pointmass-weight-lbs"] = 3000.0
        with pytest.raises(TrimError, match=r"power: full throttle makes \d+ hp .* gamma 0 deg, "
                                            r"4,699 lb$"):
            trim(s, altitude_ft=5000.0, airspeed_kts=100.0)


@pytest.mark.parametrize("alt", [0.0, 49.0])
def test_a_trim_below_the_ground_contact_floor_is_refused(alt, tmp_path):
    with JSBSimSession(load_profile("c172p")) as s:
        with pytest.raises(ConfigError, match=rf"altitude_ft = {alt}: below the c172p ground-contact "
                                              r"floor \(envelope.h_min_agl_ft = 50 ft"):
            trim(s, altitude_ft=alt, airspeed_kts=100.0)
    p = tmp_path / "low.toml"
    p.write_text(SCENARIO.read_text().replace("altitude_ft = 5000.0", f"altitude_ft = {alt}"))
    from autopilot.loop import run_scenario

    with pytest.raises(ConfigError, match=r"ground-contact floor"):
        run_scenario(load_scenario(p), log=False)


@pytest.mark.parametrize("initial,match", [
    ("du_fps = 1e6", r"initial: du_fps = 1000000\.0: the aircraft would start outside the c172p "
                     r"envelope \(overspeed\)"),
    ("du_fps = -1000.0", r"initial: du_fps = -1000\.0: .*envelope \(stall\)"),
    ("dq_rad_s = 100.0", r"initial: dq_rad_s = 100\.0: .*envelope \(load limit\)"),
])
def test_an_initial_perturbation_outside_the_envelope_is_refused_before_the_log(tmp_path, initial,
                                                                               match):
    """It would end the run at frame 0 with a log of nothing: refused, and no log written."""
    from autopilot.loop import run_scenario

    p = tmp_path / "kick.toml"
    p.write_text(SCENARIO.read_text() + f"\n[initial]\n{initial}\n")
    log = tmp_path / "kick.mcap"
    with pytest.raises(ConfigError, match=r"kick\.toml: " + match):
        run_scenario(load_scenario(p), log_path=log)
    assert not log.exists()
    p.write_text(SCENARIO.read_text() + "\n[initial]\ndu_fps = 10.0\n")   # a kick it flies from
    r = run_scenario(load_scenario(p), log=False)
    assert r.terminated is None and r.frames == 7200


@pytest.mark.parametrize("kw,match", [
    ({"throttle_cmd": ""}, r"commands\.throttle = '': expected a JSBSim property"),
    ({"elevator_cmd": "fcs"}, r"commands\.elevator = 'fcs': is a folder of the property tree"),
    ({"elevator_cmd": "velocities/u-fps"}, r"commands\.elevator = 'velocities/u-fps': is read-only"),
    ({"elevator_cmd": "fcs/elevator-pos-norm"}, r"is not a flight-control command input"),
    # Two controls on one property: the later write would overwrite the other every frame.
    ({"aileron_cmd": "fcs/throttle-cmd-norm"},
     r"commands\.aileron = 'fcs/throttle-cmd-norm': is also commands\.throttle"),
    ({"pitch_trim_cmd": "fcs/elevator-cmd-norm"}, r"commands\.pitch_trim = .*is also commands\.elevator"),
    # Names JSBSim's property manager raises on rather than answers (a stray space, //).
    ({"elevator_cmd": "fcs/elevator-cmd-norm "}, r"'fcs/elevator-cmd-norm ' is not a property name"),
    ({"rudder_cmd": "fcs//rudder-cmd-norm"}, r"'fcs//rudder-cmd-norm' is not a property name"),
])
def test_command_properties_that_go_nowhere_are_refused(kw, match):
    bad = dataclasses.replace(load_profile("c172p"), **kw)
    with pytest.raises(ConfigError, match=r"c172p\.toml: .*" + match):
        JSBSimSession(bad)


def test_a_mixture_command_on_another_control_is_refused_and_index_0_is_the_property():
    profile = load_profile("c172p")
    bad = dataclasses.replace(profile, mixture=dataclasses.replace(
        profile.mixture, command="fcs/throttle-cmd-norm"))
    with pytest.raises(ConfigError, match=r"mixture\.command = 'fcs/throttle-cmd-norm': is also "
                                          r"commands\.throttle"):
        JSBSimSession(bad)
    # fcs/elevator-cmd-norm[0] is fcs/elevator-cmd-norm: accepted, and the same node.
    with JSBSimSession(dataclasses.replace(profile, elevator_cmd="fcs/elevator-cmd-norm[0]")) as s:
        s.node("fcs/elevator-cmd-norm[0]").set_double_value(0.25)
        assert s.fdm["fcs/elevator-cmd-norm"] == 0.25


def test_jsbsim_ap_is_accepted_for_the_c172x_given_by_path(tmp_path, monkeypatch):
    text = SCENARIO.read_text().replace('controller = "fpid-lqr"', 'controller = "jsbsim-ap"')
    monkeypatch.chdir(REPO)
    for aircraft in ("aircraft/c172x.toml", str(REPO / "aircraft" / "c172x.toml")):
        p = tmp_path / "ap.toml"
        p.write_text(text.replace('aircraft = "c172p"', f'aircraft = "{aircraft}"'))
        assert load_scenario(p).controller == "jsbsim-ap"
    p.write_text(text.replace('aircraft = "c172p"', 'aircraft = "aircraft/c172p.toml"'))
    with pytest.raises(ConfigError, match=r"exists only on the c172x, not on 'aircraft/c172p.toml'"):
        load_scenario(p)


@pytest.mark.parametrize("t_s,match", [
    ("0.0", r"reference\[0\]\.t_s = 0\.0: expected a time after the start \(t_s > 0\)"),
    ("59.995", r"reference\[0\]\.t_s = 59\.995: the change would start at frame 7200 of a 7200-frame run"),
    ("59.99", r"reference\[0\]\.t_s = 59\.99: the change would start at frame 7199 of a 7200-frame run; "
              r"expected a time at least two frames before the end \(t_s <= 59\.9833 s\)"),
])
def test_references_at_the_edges_are_refused(tmp_path, t_s, match):
    p = tmp_path / "edge.toml"
    p.write_text(SCENARIO.read_text().replace("t_s = 5.0", f"t_s = {t_s}"))
    with pytest.raises(ConfigError, match=match):
        load_scenario(p)
    p.write_text(SCENARIO.read_text().replace("t_s = 5.0", "t_s = 59.98"))
    assert load_scenario(p).references[0].t_s == 59.98   # two frames before the end: measurable


@pytest.mark.parametrize("key,value", [("measurement_noise", "[0.0, 1e-6, 0.01, 0.25]"),
                                       ("process_noise", "[0.0025, 0.0025, 0.0, 1e-8, 0.0004]")])
def test_estimator_noise_that_is_not_positive_definite_names_the_file_and_key(tmp_path, key, value):
    p = tmp_path / "noise.toml"
    p.write_text(SCENARIO.read_text() + f'\n[estimator]\n{key} = {value}\n')
    with pytest.raises(ConfigError, match=rf"noise\.toml: estimator\.{key}\[\d\] = 0\.0: expected a "
                                          r"number greater than 0"):
        load_scenario(p)
