"""Command shaping (issue 10): the reference profile, the speed protection and the command
rate limits, kernel against its Python source, then real JSBSim flights against the goals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.controllers.shaping import (ACCEL, CAPTURE_FRACTION, G_FPS2, HOLD_FT, Mode,
                                           Shaper, limit_step, shape_step)
from autopilot.errors import ConfigError
from autopilot.loop import run_scenario
from autopilot.profile import load_profile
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


def test_kernels_equal_their_python_source_bit_for_bit():
    rng = np.random.default_rng(11)
    a, b = _shaper(), _shaper()
    for k in range(20000):
        target = 5000.0 + 500.0 * math.floor(k / 3000) * (-1) ** (k // 6000)
        vc = 60.0 + 70.0 * rng.random()
        h = 5000.0 + 300.0 * rng.standard_normal()
        if k % 4000 == 0:
            a.state[5] = b.state[5] = PROFILE.throttle_limits[k // 4000 % 2]
        got = shape_step(a.state, a.params, target, 8.0, 170.0 + k % 50, vc, h)
        ref = shape_step.py_func(b.state, b.params, target, 8.0, 170.0 + k % 50, vc, h)
        assert got == ref, k
        el, thr = rng.normal(0, 0.3), rng.random()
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


def test_unknown_shaping_is_one_line(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[scenario]\nname = 'x'\nduration_s = 20.0\nshaping = 'smooth'\n[trim]\n"
                 "altitude_ft = 5000.0\nairspeed_kts = 100.0\n")
    p = run_cli("run", str(f))
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    assert "scenario.shaping = 'smooth': expected one of 'autopilot', 'none'" in p.stderr


# -- flights: issue 10's goals, c172p at 5000 ft / 100 KCAS unless named ----------------------

KT = 1.6878098571011957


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


def _preselect(r, change):
    """What issue 10 measures of a 1000 ft preselect: (vertical speeds in the steady part,
    fpm; the capture overshoot, ft; the largest error from 20 s after the capture began, ft;
    the largest airspeed error, kt)."""
    d = r.data
    steady = (d["mode"] == Mode.CLIMB) | (d["mode"] == Mode.DESCENT)
    steady &= np.isclose(np.abs(d["hdot_ref_fps"]), 500 / 60, rtol=1e-9)
    vs = np.abs(d["hdot_fps"][steady][15 * 120:]) * 60    # the steady part: 15 s after the entry
    target = d["h_ref_ft"][-1]
    sign = math.copysign(1.0, change)
    k20 = np.flatnonzero(d["mode"] == Mode.CAPTURE)[0] + 20 * 120
    return (vs, float(np.max(sign * (d["h_ft"] - target))),
            float(np.max(np.abs(d["h_ft"][k20:] - target))),
            float(np.max(np.abs(d["vt_fps"] - d["vt_ref_fps"]))) / KT)


@pytest.mark.parametrize("controller", ["fpid-lqr", "tecs", "cascade-pid"])
@pytest.mark.parametrize("change", [1000.0, -1000.0])
def test_1000_ft_steps_are_flown_as_an_altitude_preselect(controller, change):
    """+/-1000 ft: vertical speed within 10 % of 500 fpm in the steady part, capture overshoot
    at most 20 ft and within 5 ft of the target 20 s after the capture began, airspeed within
    5 kt, |nz - 1| <= 0.1 g (measured: 485-521 fpm, at most 6.0 ft, 2.3 ft, 1.5 kt, 0.078 g)."""
    r = _fly(_doc(change, controller=controller, duration_s=200.0))
    assert r.terminated is None
    vs, overshoot_ft, late_ft, dv_kt = _preselect(r, change)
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
    s = scenario_from_dict(doc, source="<engage>")
    profile, t0, model, lateral, session = loop.prepare(s)
    te = session.engage_trim
    try:
        r = loop._fly(s, profile, t0, model, session, log_path=None, log=False, wall0=0.0,
                      lateral=lateral)
    finally:
        session.close()
    assert r.terminated is None
    d = r.data
    assert te.h_ft == pytest.approx(altitude_ft) and te.throttle > t0.throttle
    # The first frame commands what the aircraft is flying with.
    assert abs(d["elevator"][0] - (te.elevator - t0.elevator)) <= 0.01
    assert abs(d["throttle"][0] - te.throttle) <= 0.01
    return r, t0, te


@pytest.mark.parametrize("controller", ["fpid-lqr", "pid-lqr", "pid", "cascade-pid"])
def test_engagement_in_a_climb_is_bumpless(controller):
    """Engaged in a steady 500 fpm climb at 110 KCAS and 4,700 ft, designed at 5,000 ft /
    100 KCAS: the first frame's commands are the engage trim's within 0.01, |nz - 1| <= 0.1 g,
    5,000 ft captured with at most 30 ft of overshoot, and 100 KCAS reached (measured: 0.086,
    0.083, 0.081, 0.059 g; at most 5.8 ft)."""
    r, _, _ = _engaged(controller)
    d = r.data
    assert r.metrics.handling.dnz_max_g <= 0.1
    assert np.max(d["h_ft"] - 5000.0) <= 30.0 and abs(d["h_ft"][-1] - 5000.0) < 2.0
    assert abs(d["vc_kts"][-1] - 100.0) < 1.0


def test_tecs_engages_without_a_bump():
    """tecs engaged away from its design trim: its first frame commands the engage trim
    (the pitch demand starts at its integrator's, not at the pitch attitude), and the height
    reference starts with the lag it has behind a climbing reference, so an engaged climb at
    the design speed stays within 0.1 g (measured 0.047 g; 0.119 g before, when the height
    demand cut its climb rate to 130 fpm to build that lag and the first elevator was 0.035
    off the engage trim's). The goal's engagement, which also slows from 110 to 100 KCAS,
    does not meet 0.1 g: measured 0.118 g (0.139 g before); the slow-down alone, engaged
    level at 5,000 ft, pulls 0.102 g, and flown from a trim at 110 KCAS without any
    engagement 0.093 g: tecs's speed change, not its engagement (README, issue 10)."""
    from autopilot.controllers import tecs
    from autopilot.controllers.engage import engage

    r, _, _ = _engaged("tecs", airspeed_kts=100.0)
    d = r.data
    assert r.metrics.handling.dnz_max_g <= 0.1
    assert np.max(d["h_ft"] - 5000.0) <= 30.0 and abs(d["h_ft"][-1] - 5000.0) < 2.0
    full, t0, te = _engaged("tecs")
    assert abs(full.data["vc_kts"][-1] - 100.0) < 1.0
    assert 0.1 < full.metrics.handling.dnz_max_g <= 0.12
    # The engage step lands on the engage trim's commands (before, the pitch demand's rate
    # limit left it 0.035 of elevator short of the 110 KCAS trim's).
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


# -- the c172x: the same goals (issue 10), where its elevator hysteresis lets them be met -------
#
# The c172x's elevator actuator has 0.05 rad of hysteresis (play): an integrator that must find
# the trim elevator through it keeps crossing it, and every controller here settles into a
# limit cycle round its target, +/-2.2 to 3.2 ft and 70 to 180 fpm of vertical speed (periods
# 5-15 s). The goals inside that amplitude (2 % settling of a 100 ft step, a 2 ft band; the
# climb's vertical speed within 50 fpm) are not reached by any controller: the tests measure
# the limit cycle and pin the figures the README states. They are unreachable with these laws,
# not proven unreachable for every law (a backlash inverse, not built, might shrink the cycle).
# The goals outside it are asserted, and where one controller misses a reachable goal (fpid-lqr's
# load factor) the test pins its figure beside the controllers that meet it.

LIMIT_CYCLE_FT = (2.0, 3.5)       # README: +/-2.2-3.2 ft about the target, every controller


@pytest.mark.parametrize("controller", ["fpid-lqr", "tecs", "cascade-pid"])
def test_c172x_100_ft_step(controller):
    """+100 ft on the c172x, 5000 ft / 100 KCAS (measured, fpid-lqr / tecs / cascade-pid):
    overshoot 3.0 / 2.1 / 3.2 %, elevator rate 0.15 / 0.17 / 0.14 /s, throttle rate at most
    0.05 /s, |nz - 1| 0.151 / 0.086 / 0.071 g (fpid-lqr misses 0.1 g); settling (2 %) never
    within 20 s: from 40 s the altitude keeps leaving the 2 ft band, by 2.9 / 2.2 / 3.2 ft."""
    r = _fly(_doc(100.0, controller=controller, aircraft="c172x", duration_s=120.0))
    m, h = r.metrics.signals["h_ft"], r.metrics.handling
    assert r.terminated is None
    assert m.overshoot_pct <= 5.0
    assert h.elevator_rate_max_per_s <= 0.5 + 1e-9 and h.throttle_rate_max_per_s <= 1.0
    if controller == "fpid-lqr":
        assert 0.1 < h.dnz_max_g <= 0.16
    else:
        assert h.dnz_max_g <= 0.1
    d = r.data
    late = np.abs(d["h_ft"] - d["h_ref_ft"])[d["t_s"] >= 40.0]
    assert LIMIT_CYCLE_FT[0] < late.max() <= LIMIT_CYCLE_FT[1]
    assert not m.settling_time_s <= 20.0          # NaN (never) or late


@pytest.mark.parametrize("controller", ["fpid-lqr", "tecs", "cascade-pid"])
@pytest.mark.parametrize("change", [1000.0, -1000.0])
def test_c172x_1000_ft_steps(controller, change):
    """+/-1000 ft on the c172x (measured, fpid-lqr / tecs / cascade-pid): capture overshoot
    at most 3.4 / 2.1 / 4.0 ft, within 3.2 / 4.0 / 3.2 ft of the target 20 s after the
    capture began, airspeed within 0.5 / 0.5 / 2.1 kt, |nz - 1| 0.142 / 0.094 / 0.080 g
    (fpid-lqr misses 0.1 g). The steady climb averages 499-501 fpm, but the limit cycle
    swings it over 320-679 / 361-638 / 430-577 fpm: never within 10 % of 500 throughout."""
    r = _fly(_doc(change, controller=controller, aircraft="c172x", duration_s=200.0))
    assert r.terminated is None
    vs, overshoot_ft, late_ft, dv_kt = _preselect(r, change)
    assert overshoot_ft <= 20.0 and late_ft <= 5.0 and dv_kt <= 5.0
    if controller == "fpid-lqr":
        assert 0.1 < r.metrics.handling.dnz_max_g <= 0.15
    else:
        assert r.metrics.handling.dnz_max_g <= 0.1
    assert vs.size > 60 * 120 and abs(vs.mean() - 500.0) <= 5.0
    assert 50.0 < np.max(np.abs(vs - 500.0)) <= 200.0


def test_c172x_power_limited_climb_gives_way_in_vertical_speed():
    """+2000 ft at 1000 fpm from 12,000 ft / 85 KCAS on the c172x (it leans itself): the
    vertical speed gives way (SPEED mode, a power warning), the airspeed stays above the floor
    (measured at least 80.4 KCAS), nothing terminates, and the target is held within the
    limit cycle at 600 s (within 5 ft from 282 s)."""
    doc = _doc(2000.0, aircraft="c172x", altitude_ft=12000.0, airspeed_kts=85.0,
               duration_s=600.0, vs_fpm=1000.0)
    r = _fly(doc)
    d = r.data
    assert r.terminated is None
    assert d["vc_kts"].min() >= load_profile("c172x").shaping.vc_min_kts
    assert np.any(d["mode"] == Mode.SPEED)
    assert any(w.kind == "power" for w in r.warnings)
    assert abs(d["h_ft"][-1] - d["h_ref_ft"][-1]) <= LIMIT_CYCLE_FT[1]
    assert np.degrees(np.max(np.abs(d["phi_rad"]))) < 2.0


def test_c172x_cannot_fly_the_goals_engage_point():
    """The goal's engagement (a steady 500 fpm climb at 110 KCAS and 4,700 ft) is beyond the
    c172x's power (197 hp at full throttle; its fastest 500 fpm climb there is 100 KCAS, and
    at 110 KCAS it climbs 300 fpm but not 400): a physical limit, not the hysteresis."""
    with pytest.raises(ConfigError, match=r"engage\.altitude_ft = 4700\.0.*power: full throttle"):
        _engaged(aircraft="c172x")


@pytest.mark.parametrize("controller", ["fpid-lqr", "tecs", "cascade-pid"])
def test_c172x_engagement_in_its_fastest_climb(controller):
    """Engaged on the c172x in a steady 300 fpm climb at 110 KCAS and 4,700 ft, designed at
    5,000 ft / 100 KCAS (measured, fpid-lqr / tecs / cascade-pid): first frame within 0.002 of
    the engage trim's commands, 5,000 ft captured with 2.6 / 2.1 / 3.1 ft of overshoot, 100
    KCAS reached; |nz - 1| 0.187 / 0.142 / 0.063 g. fpid-lqr and tecs miss 0.1 g in the
    slow-down to 100 KCAS (the same slow-down flown from a c172x trim at 110 KCAS, no
    engagement: fpid-lqr 0.127 g)."""
    r, _, _ = _engaged(controller, aircraft="c172x", climb_fpm=300.0)
    d = r.data
    assert np.max(d["h_ft"] - 5000.0) <= 30.0
    assert abs(d["h_ft"][-1] - 5000.0) <= LIMIT_CYCLE_FT[1]
    assert abs(d["vc_kts"][-1] - 100.0) < 1.0
    bound = {"fpid-lqr": 0.2, "tecs": 0.15, "cascade-pid": 0.1}[controller]
    assert r.metrics.handling.dnz_max_g <= bound
    if controller != "cascade-pid":
        assert r.metrics.handling.dnz_max_g > 0.1
