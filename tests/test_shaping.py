"""Command shaping (issue 10): the reference profile, the speed protection and the command
rate limits, kernel against its Python source, then real JSBSim flights against the goals."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from autopilot.controllers.shaping import (ACCEL, CAPTURE_FRACTION, G_FPS2, HOLD_FT, Mode,
                                           Shaper, limit_step, shape_step)
from autopilot.errors import ConfigError
from autopilot.loop import run_scenario
from autopilot.profile import load_profile
from autopilot.run_metrics import preselect_figures
from autopilot.scenario import load_scenario, scenario_from_dict
from tests.conftest import REPO, run_cli, trimmed_model

DT = 1 / 120
PROFILE = load_profile("c172p")


def _shaper(h=5000.0, hdot=0.0, vt=180.0, thr=0.7):
    return Shaper(PROFILE, dt=DT, h_ft=h, hdot_fps=hdot, vt_fps=vt, elevator=0.0, throttle=thr)


def _profile(target, seconds, *, vs=500 / 60, vc=100.0, h_of=None, sh=None):
    sh = sh or _shaper()
    out = []
    for k in range(int(seconds / DT)):
        h = sh.state[0] if h_of is None else h_of(k)
        out.append(sh.shape(target, vs, 180.0, vc, h))
    return sh, np.array(out)


@pytest.mark.parametrize("change", [100.0, 1000.0, -1000.0, 7.0])
def test_reference_climbs_at_the_selected_speed_and_captures_at_the_acceleration_limit(change):
    sh, x = _profile(5000.0 + change, 200.0)
    h, hd, _, mode = x.T
    a = CAPTURE_FRACTION * PROFILE.shaping.nz_increment_max_g * G_FPS2
    assert sh.params[ACCEL] == pytest.approx(a)
    assert h[-1] == 5000.0 + change and hd[-1] == 0.0 and mode[-1] == Mode.HOLD
    assert np.max(np.abs(hd)) <= 500 / 60 + 1e-12
    assert np.max(np.abs(np.diff(hd))) <= a * DT * (1 + 1e-9)
    # The reference never passes its target (but by the discretisation of a short step
    # whose rate is not on the grid of a dt: measured 8e-6 ft on the 7 ft step).
    assert np.max(np.sign(change) * (h - 5000.0 - change)) <= 1e-4
    seen = [Mode(int(m)) for m in mode[np.r_[True, np.diff(mode) != 0]]]
    if abs(change) >= 100:
        assert seen == [Mode.CLIMB if change > 0 else Mode.DESCENT, Mode.CAPTURE, Mode.HOLD]
        # Accelerate (vs / a, over vs^2 / 2a), cruise, then the exponential approach from
        # vs tau out to HOLD_FT: |change| / vs + vs / 2a - tau + tau ln(vs tau / HOLD_FT), give
        # or take the acceleration limit's rounding of the approach's start (< vs / 2a).
        vs, tau = 500 / 60, PROFILE.shaping.capture_tau_s
        t_on = np.flatnonzero(mode == Mode.HOLD)[0] * DT
        bound = abs(change) / vs + vs / (2 * a) - tau + tau * math.log(vs * tau / HOLD_FT)
        assert abs(t_on - bound) < vs / (2 * a)
        # The capture's last part is the exponential approach: each frame's rate is the
        # distance left at the frame before over tau.
        k = np.flatnonzero((mode[1:] == Mode.CAPTURE) & (np.abs(5000.0 + change - h[:-1]) < vs * tau / 2)) + 1
        assert k.size > 500
        np.testing.assert_allclose(hd[k], (5000.0 + change - h[k - 1]) / tau, rtol=1e-12, atol=1e-12)


def test_speed_protection_gives_way_in_vertical_speed():
    """Throttle at its limit in a climb: the climb rate shrinks to zero as the airspeed falls
    through [vc_min, vc_min + band]; nothing of it at idle in a climb or above the band."""
    g = PROFILE.shaping
    rates = []
    for vc in (g.vc_min_kts + 10, g.vc_min_kts + 2.5, g.vc_min_kts - 1):
        sh = _shaper(thr=PROFILE.throttle_limits[1])
        _, x = _profile(6000.0, 30.0, vc=vc, sh=sh)
        rates.append(x[-1, 1])
        assert (x[-1, 3] == Mode.SPEED) == (vc < g.vc_min_kts + g.protection_band_kts)
    assert rates[0] == pytest.approx(500 / 60)
    assert rates[1] == pytest.approx(0.5 * 500 / 60, rel=1e-6)
    assert rates[2] == 0.0
    # A reference that runs ahead of an aircraft that cannot climb waits for it.
    sh = _shaper(thr=PROFILE.throttle_limits[1])
    _, x = _profile(6000.0, 60.0, h_of=lambda k: 5000.0, sh=sh)
    assert x[-1, 0] - 5000.0 <= g.lead_max_ft + 1e-6


def test_command_rate_limits():
    sh = _shaper(thr=0.7)
    el = [sh.limit(-0.3, 1.0) for _ in range(240)]
    e, t = np.array(el).T
    g = PROFILE.shaping
    np.testing.assert_allclose(np.diff(np.r_[0.0, e])[:10], -g.elevator_rate_max_per_s * DT)
    np.testing.assert_allclose(np.diff(np.r_[0.7, t])[:10], g.throttle_rate_max_per_s * DT)
    assert e[-1] == -0.3 and t[-1] == 1.0
    assert math.isnan(sh.limit(math.nan, 0.5)[0])


@pytest.mark.parametrize("dv", [17.0, -17.0, 40.0, 0.4])
def test_airspeed_demand_is_acceleration_and_jerk_limited(dv):
    """The airspeed demand moves at most at airspeed_accel_max_fps2, its acceleration at most
    at the jerk CAPTURE_FRACTION x nz_increment_max_g x g^2 / V (V the faster of the demand and
    its target), and it lands on the target (passing it by under 1e-5 ft/s, the last braking
    step's remainder); a demand already on its target stays there (no jerk to spend)."""
    g = PROFILE.shaping
    sh = _shaper(vt=180.0)
    v = [180.0]
    for _ in range(int(60.0 / DT)):
        v.append(sh.shape(5000.0, 500 / 60, 180.0 + dv, 100.0, 5000.0)[2])
    v = np.array(v)
    acc = np.diff(v) / DT
    jerk = CAPTURE_FRACTION * g.nz_increment_max_g * G_FPS2 ** 2 / np.maximum(v[1:-1], 180.0 + dv)
    assert np.all(np.abs(acc) <= g.airspeed_accel_max_fps2 + 1e-9)
    assert np.all(np.abs(np.diff(acc)) <= jerk * DT + 1e-9)
    # past the target by at most the remainder of the discrete braking's last step
    assert np.all(math.copysign(1.0, dv) * (v - 180.0 - dv) <= 1e-5)
    assert v[-1] == 180.0 + dv and acc[-1] == 0.0
    if abs(dv) >= 40.0:
        assert np.max(np.abs(acc)) == pytest.approx(g.airspeed_accel_max_fps2)
    held = _shaper(vt=180.0)
    assert all(held.shape(5000.0, 500 / 60, 180.0, 100.0, 5000.0)[2] == 180.0 for _ in range(100))


PROFILE_X = load_profile("c172x")


def _shaper_x(trim=0.2):
    return Shaper(PROFILE_X, dt=DT, h_ft=5000.0, hdot_fps=0.0, vt_fps=180.0, elevator=0.0,
                  throttle=0.7, pitch_trim=trim)


def test_backlash_compensation_sends_the_servo_past_the_surface_it_wants():
    """c172x (0.05 rad of play): the servo is sent backlash_compensation x half the play past
    the surface the controller wants, on the side the surface moves to, and crosses the play
    at the slew limit on a reversal, the surface staying put meanwhile; the c172p (no play),
    and an elevator the layer does not drive (backlash=False), get the command as it is."""
    half = 0.5 * PROFILE_X.elevator_hysteresis_rad
    lead = PROFILE_X.shaping.backlash_compensation * half
    k_up = PROFILE_X.elevator_surface_rad[1]             # rad per unit, trailing edge down
    step = PROFILE_X.shaping.elevator_rate_max_per_s * DT
    sh = _shaper_x()
    cmd = np.r_[np.linspace(0.0, 0.05, 241), np.linspace(0.05, -0.05, 481)]   # 0.025 /s
    sent, surface = np.array([(sh.limit(c, 0.7)[0], sh.surface_rad) for c in cmd]).T
    want = (cmd + 0.2) * k_up
    servo = (sent + 0.2) * k_up
    assert np.all(np.abs(np.diff(sent)) <= step + 1e-12)
    rising = np.arange(60, 241)                  # the servo caught up (12 frames at the slew)
    np.testing.assert_allclose(servo[rising] - want[rising], lead, atol=1e-12)
    # the surface follows the want, half the play less the lead behind it (and the lag)
    np.testing.assert_allclose(want[rising] - surface[rising], half - lead, atol=2e-4)
    # reversed: once the want is below the surface (the rest of the play, uncompensated),
    # the servo crosses 2 x lead at the slew limit, the surface not moving meanwhile
    k0 = 241 + int(np.flatnonzero(want[241:] < surface[240:-1])[0])
    np.testing.assert_allclose(servo[241:k0] - want[241:k0], lead, atol=1e-12)
    crossing = np.arange(k0, k0 + int(2 * lead / (step * k_up)))
    np.testing.assert_allclose(np.diff(sent[k0 - 1:crossing[-1] + 1]), -step, rtol=1e-9)
    assert np.all(surface[crossing] == surface[k0 - 1])
    assert 0.3 < (k0 - 241) * DT < 0.7                  # (half - lead) at 0.025 /s of command
    falling = np.arange(crossing[-1] + 3, cmd.size)
    np.testing.assert_allclose(servo[falling] - want[falling], -lead, atol=1e-12)
    # then the law's own command crosses the rest (2 x (half - lead), 1 s at this rate), and
    # the surface follows it from above as it followed it from below
    following = np.arange(crossing[-1] + 150, cmd.size)
    np.testing.assert_allclose(surface[following] - want[following], half - lead, atol=2e-4)
    for plain in (_shaper(), Shaper(PROFILE_X, dt=DT, h_ft=5000.0, hdot_fps=0.0, vt_fps=180.0,
                                    elevator=0.0, throttle=0.7, pitch_trim=0.2, backlash=False)):
        out = np.array([plain.limit(c, 0.7)[0] for c in cmd])
        np.testing.assert_array_equal(out[1:], cmd[1:])      # within the slew limit
        assert math.isnan(plain.surface_rad)


def test_kernels_equal_their_python_source_bit_for_bit():
    rng = np.random.default_rng(11)
    for a, b in ((_shaper(), _shaper()), (_shaper_x(), _shaper_x())):
        _same_kernels(rng, a, b)


def _same_kernels(rng, a, b):
    for k in range(20000):
        target = 5000.0 + 500.0 * math.floor(k / 3000) * (-1) ** (k // 6000)
        vc = 60.0 + 70.0 * rng.random()
        h = 5000.0 + 300.0 * rng.standard_normal()
        if k % 4000 == 0:
            a.state[5] = b.state[5] = PROFILE.throttle_limits[k // 4000 % 2]
        speed = 170.0 + 10.0 * (k // 1500 % 3)
        got = shape_step(a.state, a.params, target, 8.0, speed, vc, h)
        ref = shape_step.py_func(b.state, b.params, target, 8.0, speed, vc, h)
        assert got == ref, k
        el, thr = rng.normal(0, 0.3) if k % 2 else 0.1 * math.sin(k / 300), rng.random()
        assert limit_step(a.state, a.params, el, thr) == limit_step.py_func(b.state, b.params, el, thr)
    assert np.array_equal(a.state, b.state)


def _doc(change, *, controller="fpid-lqr", duration_s=60.0, aircraft="c172p", altitude_ft=5000.0,
         airspeed_kts=100.0, **extra):
    doc = {"scenario": {"name": "shaped", "aircraft": aircraft, "controller": controller,
                        "duration_s": duration_s, "seed": 1},
           "trim": {"altitude_ft": altitude_ft, "airspeed_kts": airspeed_kts},
           "reference": [{"signal": "h_ft", "kind": "step", "t_s": 5.0, "change": change, **extra}]}
    return doc


def test_paper_scenarios_keep_the_raw_reference():
    for path in (REPO / "scenarios" / "paper").glob("*.toml"):
        assert load_scenario(path).shaping == "none", path.name
    s = scenario_from_dict(_doc(100.0), source="<new>")
    assert s.shaping == "autopilot"


def test_shaped_step_logs_its_modes(tmp_path):
    from autopilot.log.reader import read_run_log

    r = run_scenario(scenario_from_dict(_doc(300.0, duration_s=70.0), source="<t>"),
                     log_path=tmp_path / "s.mcap")
    d = r.data
    assert np.all(d["h_ref_ft"][d["t_s"] >= 5.0] == r.trim.h_ft + 300.0)   # the target
    assert np.max(np.abs(np.diff(d["h_shaped_ft"]))) <= 500 / 60 * DT + 1e-9
    modes = [e.detail for e in read_run_log(r.log).events if e.kind == "mode"]
    assert modes == ["hold", "climb", "capture", "hold"]


BAD = [
    ({"vs_fpm": 0.0}, r"reference\[0\]\.vs_fpm = 0\.0: expected a number greater than 0"),
    ({"vs_fpm": -300.0}, r"reference\[0\]\.vs_fpm = -300\.0: expected a number greater than 0"),
    ({"vs_fpm": 1500.0}, r"reference\[0\]\.vs_fpm = 1500\.0: expected at most the c172p profile's "
                         r"shaping\.climb_max_fpm = 1000"),
]


@pytest.mark.parametrize("extra,message", BAD)
def test_bad_vertical_speed_is_one_line_and_exit_2(tmp_path, extra, message):
    import tomllib  # noqa: F401 - the file is written by hand below

    f = tmp_path / "bad.toml"
    key, value = next(iter(extra.items()))
    f.write_text("[scenario]\nname = 'x'\nduration_s = 20.0\n[trim]\naltitude_ft = 5000.0\n"
                 "airspeed_kts = 100.0\n[[reference]]\nsignal = 'h_ft'\nkind = 'step'\n"
                 f"t_s = 5.0\nchange = 100.0\n{key} = {value!r}\n")
    p = run_cli("run", str(f), "--out", str(tmp_path / "x.mcap"))
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    import re

    assert re.search(message, p.stderr), p.stderr
    assert not (tmp_path / "x.mcap").exists()


PROFILE_BAD = [
    ("[shaping]\nnz_increment_max_g = 0.0\n", r"shaping\.nz_increment_max_g = 0\.0: expected a number greater than 0"),
    ("[shaping]\nnz_increment_max_g = 1.5\n", r"shaping\.nz_increment_max_g = 1\.5: expected a number <= 1"),
    ("[shaping]\nelevator_rate_max_per_s = 0.0\n", r"shaping\.elevator_rate_max_per_s = 0\.0"),
    ("[shaping]\nthrottle_rate_max_per_s = -1.0\n", r"shaping\.throttle_rate_max_per_s = -1\.0"),
]


@pytest.mark.parametrize("table,message", PROFILE_BAD)
def test_bad_shaping_limits_are_one_line(tmp_path, table, message):
    text = (REPO / "aircraft" / "c172p.toml").read_text()
    start = text.index("[shaping]")
    end = text.index("\n[", start + 1)
    prof = tmp_path / "c172p-bad.toml"
    prof.write_text(text[:start] + table + text[end:])
    with pytest.raises(ConfigError, match=message):
        load_profile(prof)


ACTUATOR_BAD = [
    ("elevator_hysteresis_rad = 0.05\n", r"commands\.elevator_hysteresis_rad = 0\.05: expected "
                                         r"commands\.elevator_surface_rad beside it"),
    ("elevator_hysteresis_rad = -0.01\n", r"commands\.elevator_hysteresis_rad = -0\.01"),
    ("elevator_hysteresis_rad = 0.05\nelevator_surface_rad = [0.4, 0.4]\n",
     r"commands\.elevator_surface_rad = \[0\.4, 0\.4\]: expected \[at command -1 \(< 0\)"),
    ("elevator_lag_per_s = -60.0\n", r"commands\.elevator_lag_per_s = -60\.0"),
]


@pytest.mark.parametrize("keys,message", ACTUATOR_BAD)
def test_bad_elevator_actuator_is_one_line(tmp_path, keys, message):
    text = (REPO / "aircraft" / "c172p.toml").read_text()
    at = text.index("elevator_min")
    prof = tmp_path / "c172p-bad.toml"
    prof.write_text(text[:at] + keys + text[at:])
    with pytest.raises(ConfigError, match=message) as e:
        load_profile(prof)
    assert len(str(e.value).splitlines()) == 1 and str(prof) in str(e.value)


@pytest.mark.parametrize("value", ["-0.1", "1.5"])
def test_bad_backlash_compensation_is_one_line(tmp_path, value):
    text = (REPO / "aircraft" / "c172x.toml").read_text()
    prof = tmp_path / "c172x-bad.toml"
    prof.write_text(text.replace("backlash_compensation = 0.8", f"backlash_compensation = {value}"))
    with pytest.raises(ConfigError, match=rf"shaping\.backlash_compensation = {re.escape(value)}"):
        load_profile(prof)


def test_unknown_shaping_is_one_line(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[scenario]\nname = 'x'\nduration_s = 20.0\nshaping = 'smooth'\n[trim]\n"
                 "altitude_ft = 5000.0\nairspeed_kts = 100.0\n")
    p = run_cli("run", str(f))
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    assert "scenario.shaping = 'smooth': expected one of 'autopilot', 'none'" in p.stderr


# -- flights: issue 10's goals, c172p at 5000 ft / 100 KCAS unless named ----------------------


def _fly(doc):
    return run_scenario(scenario_from_dict(doc, source="<shaped>"), log=False)


def test_100_ft_step_behind_the_shaping_layer():
    """+100 ft: settles within 20 s with at most 5 % overshoot, |nz - 1| <= 0.1 g throughout,
    elevator rate <= 0.5 /s, throttle rate <= 1 /s (measured: 14.8 s, 0.4 %, 0.078 g)."""
    r = _fly(_doc(100.0))
    m, h = r.metrics.signals["h_ft"], r.metrics.handling
    assert r.terminated is None
    assert m.settling_time_s <= 20.0 and m.overshoot_pct <= 5.0
    assert h.dnz_max_g <= 0.1
    assert h.elevator_rate_max_per_s <= 0.5 + 1e-9 and h.throttle_rate_max_per_s <= 1.0
    # The raw paper step, for contrast: 1.38 g and a 27 % elevator kick in one frame.
    raw = load_scenario(REPO / "scenarios" / "paper" / "altitude_step.toml")
    assert run_scenario(raw, log=False).metrics.handling.dnz_max_g > 0.3


@pytest.mark.parametrize("aircraft", ["c172p", "c172x"])
@pytest.mark.parametrize("controller", ["fpid-lqr", "tecs", "cascade-pid"])
@pytest.mark.parametrize("change", [1000.0, -1000.0])
def test_1000_ft_steps_are_flown_as_an_altitude_preselect(aircraft, controller, change):
    """+/-1000 ft: vertical speed within 10 % of 500 fpm in the steady part, capture overshoot
    at most 20 ft and within 5 ft of the target 20 s after the capture began, airspeed within
    5 kt, |nz - 1| <= 0.1 g. Measured (fpid-lqr, tecs, cascade-pid): c172p 485-521 fpm, at most
    6.0 ft, 2.3 ft, 1.5 kt, 0.078 g; c172x 464-536 fpm, at most 5.3 ft, 1.9 ft, 1.8 kt, 0.090 g
    (before the layer crossed its elevator's play: 320-679 fpm, and fpid-lqr 0.142 g)."""
    r = _fly(_doc(change, controller=controller, aircraft=aircraft, duration_s=200.0))
    assert r.terminated is None
    vs, overshoot_ft, late_ft, dv_kt = preselect_figures(r.data, change)
    assert vs.size > 60 * 120 and np.all(np.abs(vs - 500.0) <= 50.0)
    assert overshoot_ft <= 20.0 and late_ft <= 5.0 and dv_kt <= 5.0
    assert r.metrics.handling.dnz_max_g <= 0.1


def test_power_limited_climb_gives_way_in_vertical_speed():
    """+2000 ft at 1000 fpm from 12,000 ft / 85 KCAS: more than the engine gives. The
    vertical speed gives way (SPEED mode, a power warning), the airspeed stays above the
    protection floor, nothing terminates, and the target is reached inside 600 s."""
    doc = _doc(2000.0, altitude_ft=12000.0, airspeed_kts=85.0, duration_s=600.0, vs_fpm=1000.0)
    r = _fly(doc)
    d = r.data
    assert r.terminated is None
    assert d["vc_kts"].min() >= PROFILE.shaping.vc_min_kts
    assert np.any(d["mode"] == Mode.SPEED)
    assert any(w.kind == "power" for w in r.warnings)
    assert abs(d["h_ft"][-1] - d["h_ref_ft"][-1]) < 1.0
    assert np.degrees(np.max(np.abs(d["phi_rad"]))) < 2.0


def _engaged(controller="fpid-lqr", *, aircraft="c172p", altitude_ft=4700.0, airspeed_kts=110.0,
             climb_fpm=500.0, duration_s=150.0):
    """Fly an engagement in steady flight at [engage], the autopilot designed at 5,000 ft /
    100 KCAS: (RunResult, design trim, engage trim)."""
    from autopilot import loop

    doc = _doc(0.0, controller=controller, aircraft=aircraft, duration_s=duration_s)
    doc["reference"] = []
    doc["engage"] = {"altitude_ft": altitude_ft, "airspeed_kts": airspeed_kts, "climb_fpm": climb_fpm}
    r = loop.run_scenario(scenario_from_dict(doc, source="<engage>"), log=False)
    t0, te = r.trim, r.engage_trim
    assert r.terminated is None
    d = r.data
    assert te.h_ft == pytest.approx(altitude_ft) and te.throttle > t0.throttle
    # The first frame commands what the aircraft is flying with.
    assert abs(d["elevator"][0] - (te.elevator - t0.elevator)) <= 0.01
    assert abs(d["throttle"][0] - te.throttle) <= 0.01
    return r, t0, te


@pytest.mark.parametrize("controller", ["fpid-lqr", "pid-lqr", "pid", "cascade-pid", "tecs"])
def test_engagement_in_a_climb_is_bumpless(controller):
    """Engaged in a steady 500 fpm climb at 110 KCAS and 4,700 ft, designed at 5,000 ft /
    100 KCAS: the first frame's commands are the engage trim's within 0.01, |nz - 1| <= 0.1 g,
    5,000 ft captured with at most 30 ft of overshoot, and 100 KCAS reached (measured: 0.072,
    0.072, 0.081, 0.059, 0.048 g; at most 5.9 ft). tecs pulled 0.118 g while the airspeed
    demand started and stopped its 110 -> 100 KCAS slow-down at once (no jerk limit): an
    impulse of pitch to a controller that slows down on pitch (README, issue 10)."""
    r, _, _ = _engaged(controller)
    d = r.data
    assert r.metrics.handling.dnz_max_g <= 0.1
    assert np.max(d["h_ft"] - 5000.0) <= 30.0 and abs(d["h_ft"][-1] - 5000.0) < 2.0
    assert abs(d["vc_kts"][-1] - 100.0) < 1.0


def test_tecs_engages_without_a_bump():
    """tecs engaged away from its design trim: its first frame commands the engage trim
    (the pitch demand starts at its integrator's, not at the pitch attitude), and the height
    reference starts with the lag it has behind a climbing reference, so an engaged climb at
    the design speed stays within 0.1 g (measured 0.046 g; 0.119 g before, when the height
    demand cut its climb rate to 130 fpm to build that lag and the first elevator was 0.035
    off the engage trim's). The goal's engagement, which also slows from 110 to 100 KCAS, is
    test_engagement_in_a_climb_is_bumpless."""
    from autopilot.controllers import tecs
    from autopilot.controllers.engage import engage

    r, _, _ = _engaged("tecs", airspeed_kts=100.0)
    d = r.data
    assert r.metrics.handling.dnz_max_g <= 0.1
    assert np.max(d["h_ft"] - 5000.0) <= 30.0 and abs(d["h_ft"][-1] - 5000.0) < 2.0
    # The engage step lands on the engage trim's commands (before, the pitch demand's rate
    # limit left it 0.035 of elevator short of the 110 KCAS trim's).
    _, t0, te = _engaged("tecs", duration_s=1.0)        # the goal's engage trim, 110 KCAS
    _, model = trimmed_model("c172p", 5000.0, 100.0)
    ap = tecs.TECS(PROFILE, model, dt=DT)
    ap.start_at(te.vt_fps)
    hdot = te.u_fps * math.sin(te.theta_rad) - te.w_fps * math.cos(te.theta_rad)
    x = (te.u_fps, te.w_fps, 0.0, te.theta_rad, te.h_ft, te.vt_fps, te.h_ft, te.vt_fps, hdot)
    assert engage(ap, x, te.elevator - t0.elevator, te.throttle) < 1e-9
    el, thr = ap.step(*x)[:2]
    assert abs(el - (te.elevator - t0.elevator)) < 1e-9 and abs(thr - te.throttle) < 1e-9


def test_an_engage_point_that_does_not_trim_is_one_line(tmp_path):
    f = tmp_path / "engage.toml"
    f.write_text("[scenario]\nname = 'x'\nduration_s = 20.0\n[trim]\naltitude_ft = 5000.0\n"
                 "airspeed_kts = 100.0\n[engage]\naltitude_ft = 4700.0\nairspeed_kts = 115.0\n"
                 "climb_fpm = 1500.0\n")
    p = run_cli("run", str(f), "--out", str(tmp_path / "x.mcap"))
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    assert "engage.altitude_ft = 4700.0" in p.stderr and "power" in p.stderr


# -- the c172x: the same goals (issue 10), with its elevator's play crossed by the layer ----------
#
# The c172x's elevator actuator has 0.05 rad of hysteresis (play). Left to the control laws,
# the surface stays put while their command creeps across it (2.5 s at a capture): fpid-lqr
# and pid-lqr pulled 0.15 g, and every controller settled into a limit cycle of +/-2.2-3.2 ft
# and 320-679 fpm, outside the 2 % band and the 10 % vertical-speed band. The layer now crosses
# 0.8 of the play at the slew limit (shaping.backlash_compensation); the rest keeps the stiffest
# pitch loops from hunting across it. Every goal is asserted as on the c172p.


@pytest.mark.parametrize("controller", ["fpid-lqr", "tecs", "cascade-pid"])
def test_c172x_100_ft_step(controller):
    """+100 ft on the c172x, 5000 ft / 100 KCAS (measured, fpid-lqr / tecs / cascade-pid):
    overshoot 0.6 / 0.2 / 4.6 %, |nz - 1| 0.086 / 0.049 / 0.068 g, elevator rate at the 0.5 /s
    slew limit (the servo crossing the play), throttle at most 0.04 /s; from 40 s within 0.61 /
    0.23 / 0.70 ft of the target, inside the 2 % band (2 ft) that the play's limit cycle kept
    them out of. fpid-lqr settles (2 %) in 15.1 s; tecs and cascade-pid in 23.9 and 27.5 s,
    past the 20 s goal as on the c172p (26.0, 28.3 s): their laws, not the play."""
    r = _fly(_doc(100.0, controller=controller, aircraft="c172x", duration_s=120.0))
    m, h = r.metrics.signals["h_ft"], r.metrics.handling
    assert r.terminated is None
    assert m.overshoot_pct <= 5.0
    assert h.dnz_max_g <= 0.1
    assert h.elevator_rate_max_per_s <= 0.5 + 1e-9 and h.throttle_rate_max_per_s <= 1.0
    d = r.data
    assert np.abs(d["h_ft"] - d["h_ref_ft"])[d["t_s"] >= 40.0].max() <= 0.02 * 100.0
    if controller == "fpid-lqr":
        assert m.settling_time_s <= 20.0
    else:
        assert math.isfinite(m.settling_time_s)


def _servo_activity_per_s(r, last_s=40.0):
    """The mean |elevator command rate| over the run's last seconds, per s."""
    d = r.data
    tail = d["t_s"] >= d["t_s"][-1] - last_s
    return float(np.mean(np.abs(np.diff(d["elevator"][tail])))) / DT


@pytest.mark.parametrize("compensation,controller", [(0.0, "fpid-lqr"), (1.0, "cascade-pid")])
def test_c172x_backlash_compensation_is_the_fix_and_has_a_ceiling(compensation, controller):
    """The same +100 ft on the c172x with the play left to the control law (0.0: measured
    0.151 g and a +/-2.9 ft limit cycle for fpid-lqr, the figures before the layer crossed it)
    and with all of it crossed at the slew limit (1.0: every reversal is 0.25 s of servo travel
    without surface motion, and cascade-pid's pitch loop hunts across the play at about 1.5 Hz,
    the servo at the slew limit, 0.61 g). The shipped 0.8 does neither (test_c172x_100_ft_step)."""
    doc = _doc(100.0, controller=controller, aircraft="c172x", duration_s=120.0)
    doc["gains"] = {"shaping": {"backlash_compensation": compensation}}
    r = _fly(doc)
    d = r.data
    late = np.abs(d["h_ft"] - d["h_ref_ft"])[d["t_s"] >= 40.0].max()
    assert r.metrics.handling.dnz_max_g > 0.1
    if compensation == 0.0:
        assert late > 0.02 * 100.0 and _servo_activity_per_s(r) < 0.1
    else:
        assert _servo_activity_per_s(r) > 0.8 * PROFILE_X.shaping.elevator_rate_max_per_s


def test_c172x_layer_follows_the_elevator_as_jsbsim_moves_it(monkeypatch):
    """The surface the layer follows from the commands it sends (the profile's declared
    actuator: surface map, lag, play) is JSBSim's fcs/elevator-pos-rad less its 0.002 rad bias,
    at the end of a +100 ft flight in which the servo reversed dozens of times (measured 33)."""
    from autopilot import loop

    shapers = []

    class Recorded(Shaper):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            shapers.append(self)

    monkeypatch.setattr(loop, "Shaper", Recorded)
    s = scenario_from_dict(_doc(100.0, aircraft="c172x", duration_s=120.0), source="<x>")
    profile, t0, model, lateral, session = loop.prepare(s)
    try:
        r = loop._fly(s, profile, t0, model, session, log_path=None, log=False, wall0=0.0,
                      lateral=lateral)
        pos = session.fdm["fcs/elevator-pos-rad"]
    finally:
        session.close()
    moves = np.diff(r.data["elevator"])
    moves = moves[moves != 0.0]
    assert r.terminated is None and np.count_nonzero(np.diff(np.sign(moves))) > 20
    assert abs(shapers[-1].surface_rad + 0.002 - pos) < 1e-12


def test_c172x_power_limited_climb_gives_way_in_vertical_speed():
    """+2000 ft at 1000 fpm from 12,000 ft / 85 KCAS on the c172x (it leans itself): the
    vertical speed gives way (SPEED mode, a power warning), the airspeed stays above the floor
    (measured at least 81.0 KCAS), nothing terminates, and the target is reached inside 600 s
    (within 5 ft from 283 s)."""
    doc = _doc(2000.0, aircraft="c172x", altitude_ft=12000.0, airspeed_kts=85.0,
               duration_s=600.0, vs_fpm=1000.0)
    r = _fly(doc)
    d = r.data
    assert r.terminated is None
    assert d["vc_kts"].min() >= PROFILE_X.shaping.vc_min_kts
    assert np.any(d["mode"] == Mode.SPEED)
    assert any(w.kind == "power" for w in r.warnings)
    assert abs(d["h_ft"][-1] - d["h_ref_ft"][-1]) < 1.0
    assert np.degrees(np.max(np.abs(d["phi_rad"]))) < 2.0


def test_c172x_cannot_fly_the_goals_engage_point():
    """The goal's engagement (a steady 500 fpm climb at 110 KCAS and 4,700 ft) is beyond the
    c172x's power (197 hp at full throttle; its fastest 500 fpm climb there is 100 KCAS, and
    at 110 KCAS it climbs 300 fpm but not 400): a physical limit, not the hysteresis."""
    with pytest.raises(ConfigError, match=r"engage\.altitude_ft = 4700\.0.*power: full throttle"):
        _engaged(aircraft="c172x")


@pytest.mark.parametrize("controller", ["fpid-lqr", "pid-lqr", "tecs", "cascade-pid"])
def test_c172x_engagement_in_its_fastest_climb(controller):
    """Engaged on the c172x in a steady 300 fpm climb at 110 KCAS and 4,700 ft, designed at
    5,000 ft / 100 KCAS (measured, fpid-lqr / pid-lqr / tecs / cascade-pid): first frame
    within 0.0042 of the engage trim's elevator (one slew step of the servo into the play: the
    surface has not moved) and 0.0004 of its throttle, 5,000 ft captured with at most 4.9 ft
    of overshoot, 100 KCAS reached; |nz - 1| 0.096 / 0.097 / 0.044 / 0.063 g (0.187 / 0.142 g
    for fpid-lqr and tecs before: the slow-down's unlimited jerk and the play)."""
    r, _, _ = _engaged(controller, aircraft="c172x", climb_fpm=300.0)
    d = r.data
    assert np.max(d["h_ft"] - 5000.0) <= 30.0 and abs(d["h_ft"][-1] - 5000.0) < 2.0
    assert abs(d["vc_kts"][-1] - 100.0) < 1.0
    assert r.metrics.handling.dnz_max_g <= 0.1
