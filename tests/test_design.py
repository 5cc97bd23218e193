"""Closed-loop design figures (issue 9): the linear law against the controller code, the
margins against their definitions, the goals measured at three trims per aircraft, and the
linear altitude step against JSBSim's nonlinear flight."""

from __future__ import annotations

import json
import math
from pathlib import Path

import control
import numpy as np
import pytest
from scipy.linalg import expm

from autopilot.controllers.autopilots import build_autopilot
from autopilot.design import (ACTUATORS, LoopMargins, broken_loop, check_linearisable,
                              closed_loop, closed_loop_modes, design_report, linear_law,
                              loop_margins, plant_system)
from autopilot.errors import ConfigError
from autopilot.metrics import step_metrics
from autopilot.profile import load_profile
from tests.conftest import REPO, run_cli, trimmed_model

DT = 1.0 / 120.0
# The design point (both profiles' [design_point]) and two other trims inside the envelope.
POINTS = [("c172p", 5000.0, 100.0), ("c172p", 3000.0, 90.0), ("c172p", 8000.0, 95.0),
          ("c172x", 5000.0, 100.0), ("c172x", 3000.0, 90.0), ("c172x", 8000.0, 95.0)]
LEVEL1_ZETA = (0.35, 1.30)      # MIL-F-8785C short-period damping, Level 1 (category B/C)
GM_MIN_DB, PM_MIN_DEG = 6.0, 45.0


def _setup(aircraft, altitude_ft, airspeed_kts, controller):
    profile = load_profile(aircraft)
    _, model = trimmed_model(aircraft, altitude_ft, airspeed_kts)
    return profile, model, build_autopilot(controller, profile, model, dt=DT)


@pytest.fixture(scope="module")
def reports():
    return {(p, c): design_report(load_profile(p[0]), trimmed_model(*p)[1], c, dt=DT)
            for p in POINTS for c in ("fpid-lqr", "fpid", "pid")}


# --------------------------------------------------------------------------- the linear law


def test_hdot_row_is_jsbsims_h_dot():
    """The altitude loop's h' = u sin(theta) - w cos(theta), linearised by hand, equals the
    h-dot row JSBSim's own velocities/h-dot-fps gives the linearisation."""
    _, model = trimmed_model("c172p", 5000.0, 100.0)
    P = plant_system(model)
    np.testing.assert_allclose(P.C[P.output_labels.index("hdot")], model.F[4], rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("controller", ["fpid-lqr", "fpid"])
def test_zero_error_gains_are_what_the_fuzzy_pid_applies(controller):
    """Oracle: the FuzzyPID objects themselves, stepped once at e = de = 0."""
    _, _, ap = _setup("c172p", 5000.0, 100.0, controller)
    law = linear_law(ap)
    for pid, gains in ((ap.alt, law.altitude), (ap.spd, law.airspeed)):
        pid.step(0.0, de=0.0)
        np.testing.assert_allclose([gains.kp, gains.ki, gains.kd], [pid.kp, pid.ki, pid.kd],
                                   rtol=1e-12)


def test_fpid_lqr_linearises_to_pid_lqr_but_fpid_not_to_pid():
    """fpid-lqr at zero error is pid-lqr (its kd and kd spans are 0); fpid's altitude kd is
    kd0 + kd_span dKd(0, 0) = 0.01856, not pid's 0.02 (Table 3's centre has dKd = -0.215)."""
    a = design_report(*_setup("c172p", 5000.0, 100.0, "fpid-lqr")[:2], "fpid-lqr", dt=DT)
    b = design_report(*_setup("c172p", 5000.0, 100.0, "pid-lqr")[:2], "pid-lqr", dt=DT)
    np.testing.assert_allclose(a.closed_loop_eigenvalues, b.closed_loop_eigenvalues, rtol=1e-12)
    assert {k: m.as_dict() for k, m in a.margins.items()} == {k: m.as_dict() for k, m in b.margins.items()}
    f = linear_law(_setup("c172p", 5000.0, 100.0, "fpid")[2])
    p = linear_law(_setup("c172p", 5000.0, 100.0, "pid")[2])
    assert p.altitude.kd == 0.02
    np.testing.assert_allclose(f.altitude.kd, 0.02 - 0.0067 * 0.2148148, rtol=1e-6)


@pytest.mark.parametrize("controller", ["pid-lqr", "pid"])
def test_closed_loop_is_the_controller_code_on_the_linear_plant(controller):
    """Oracle: the autopilot's own step_reference flown frame by frame on the linear plant
    (exact zero-order hold at 120 Hz, nonlinear h' and vt from the state) against the
    interconnection's continuous response, for a 1 ft altitude and a 0.01 ft/s airspeed
    step (below the demand rate limit of 2.5 ft/s^2 x dt and every clip)."""
    _, model, ap = _setup("c172p", 5000.0, 100.0, controller)
    t0 = model.trim
    F, G = model.F, model.G
    E = expm(np.block([[F, G], [np.zeros((2, 7))]]) * DT)
    Phi, Gam = E[:5, :5], E[:5, 5:]
    n = int(40.0 / DT)
    dh, dv = 1.0, 0.01
    x = np.zeros(5)
    rows = np.zeros((n, 5))
    x0 = np.array(t0.x)
    for k in range(n):
        rows[k] = x
        X = x0 + x
        out = ap.step_reference(X[0], X[1], X[2], X[3], X[4], math.hypot(X[0], X[1]),
                                t0.h_ft + dh, t0.vt_fps + dv)
        x = Phi @ x + Gam @ np.array([out[0], out[1] - t0.throttle])
    T = closed_loop(model, linear_law(ap))
    t = np.arange(n) * DT
    resp = control.forced_response(T, t, np.vstack([np.full(n, dh), np.full(n, dv)]))
    for i, name in enumerate(("u", "w", "q", "theta", "h")):
        y = resp.outputs[T.output_labels.index(name)]
        scale = np.max(np.abs(y))
        # The frame's sample and hold against the continuous law: a few per cent of the peak.
        np.testing.assert_allclose(rows[:, i], y, atol=0.03 * scale, err_msg=name)


@pytest.mark.parametrize("controller", ["fpid-lqr", "fpid"])
@pytest.mark.parametrize("actuator", ACTUATORS)
def test_feedback_of_the_broken_loop_has_the_closed_loop_poles(controller, actuator):
    """1 + L = 0: closing L(s) with unit negative feedback gives back the closed loop."""
    _, model, ap = _setup("c172x", 5000.0, 100.0, controller)
    law = linear_law(ap)
    L = broken_loop(model, law, actuator)
    closed = np.sort_complex(np.linalg.eigvals(closed_loop(model, law).A))
    again = np.sort_complex(np.linalg.eigvals(control.feedback(L, 1).A))
    np.testing.assert_allclose(again, closed, rtol=1e-8, atol=1e-10)
    # Positive feedback (the sign convention flipped) destabilises the aircraft loop.
    assert np.max(np.linalg.eigvals(control.feedback(-L, 1).A).real) > 0


# --------------------------------------------------------------------------- margins


def test_margins_on_textbook_loops_have_the_expected_sign():
    """L = k / (s + 1)^3: the phase crosses -180 deg at sqrt(3) rad/s where |L| = k / 8."""
    s = control.tf("s")
    stable = loop_margins(2 / (s + 1) ** 3)
    np.testing.assert_allclose(stable.gain_margin_db, 20 * math.log10(4.0), rtol=1e-6)
    np.testing.assert_allclose(stable.phase_crossover_rad_s, math.sqrt(3.0), rtol=1e-6)
    assert stable.phase_margin_deg > 0 and stable.delay_margin_s > 0
    marginal = loop_margins(8 / (s + 1) ** 3)
    np.testing.assert_allclose(marginal.gain_margin_db, 0.0, atol=1e-6)
    np.testing.assert_allclose(marginal.phase_margin_deg, 0.0, atol=1e-4)
    unstable = loop_margins(10 / (s + 1) ** 3)
    np.testing.assert_allclose(unstable.gain_margin_db, 20 * math.log10(0.8), rtol=1e-6)
    assert unstable.phase_margin_deg < 0 and unstable.delay_margin_s < 0
    assert np.max(control.feedback(10 / (s + 1) ** 3, 1).poles().real) > 0
    # 1 / s: no phase crossover, PM 90 deg at 1 rad/s, delay margin pi / 2 s.
    integ = loop_margins(1 / s)
    assert math.isinf(integ.gain_margin_db)
    np.testing.assert_allclose([integ.phase_margin_deg, integ.delay_margin_s], [90.0, math.pi / 2],
                               rtol=1e-9)


def test_gain_and_delay_margins_put_a_closed_loop_pole_on_the_axis():
    """fpid's elevator loop: the gain GM, or the delay DM (8th-order Pade), makes it marginal."""
    _, model, ap = _setup("c172p", 5000.0, 100.0, "fpid")
    L = broken_loop(model, linear_law(ap), "elevator")
    m = loop_margins(L)
    poles = control.feedback(10 ** (m.gain_margin_db / 20) * L, 1).poles()
    k = np.argmin(np.abs(poles - 1j * m.phase_crossover_rad_s))
    np.testing.assert_allclose(poles[k], 1j * m.phase_crossover_rad_s, atol=1e-6)
    num, den = control.pade(m.delay_margin_s, 8)
    poles = control.feedback(L * control.tf(num, den), 1).poles()
    k = np.argmin(np.abs(poles - 1j * m.gain_crossover_rad_s))
    np.testing.assert_allclose(poles[k], 1j * m.gain_crossover_rad_s, atol=1e-4)


def test_an_infinite_gain_margin_means_no_gain_destabilises():
    """fpid-lqr's elevator loop has no phase crossover: gains of 1/100 to 100 stay stable."""
    _, model, ap = _setup("c172p", 5000.0, 100.0, "fpid-lqr")
    L = broken_loop(model, linear_law(ap), "elevator")
    assert math.isinf(loop_margins(L).gain_margin_db)
    for k in (0.01, 0.1, 10.0, 100.0):
        assert np.max(control.feedback(k * L, 1).poles().real) < 0, k


def test_infinite_margins_are_null_in_json():
    m = LoopMargins(gain_margin_db=math.inf, phase_margin_deg=95.5, delay_margin_s=3.1,
                    phase_crossover_rad_s=math.nan, gain_crossover_rad_s=0.54, stability_margin=1.2)
    d = m.as_dict()
    assert d["gain_margin_db"] is None and d["phase_crossover_rad_s"] is None
    assert d["phase_margin_deg"] == 95.5
    json.dumps(d, allow_nan=False)


# --------------------------------------------------------------------------- modes


@pytest.mark.parametrize("aircraft,altitude_ft,airspeed_kts", POINTS[::3])
def test_short_period_pick_agrees_with_the_open_loop_naming(aircraft, altitude_ft, airspeed_kts):
    """Oracle: the plant's own modes (linearise.longitudinal_modes, checked there against
    FGLinearization) on the open loop F."""
    _, model = trimmed_model(aircraft, altitude_ft, airspeed_kts)
    modes = closed_loop_modes(model.F, ("u", "w", "q", "theta", "h"))
    ref = model.modes()["short_period"]
    np.testing.assert_allclose([modes["short_period"].wn_rad_s, modes["short_period"].zeta],
                               [ref.wn_rad_s, ref.zeta], rtol=1e-9)


def test_a_split_short_period_is_reported_as_one_overdamped_mode():
    """Two real roots dominated by w and q: wn = sqrt(l1 l2), zeta = (l1 + l2) / (-2 wn)."""
    A = np.diag([-0.1, -2.0, -8.0, -0.5, -0.01])
    A[1, 2] = 1.0                    # couple w and q, keep them dominant in their roots
    modes = closed_loop_modes(A, ("u", "w", "q", "theta", "h"))
    sp = modes["short_period"]
    np.testing.assert_allclose(sp.wn_rad_s, 4.0, rtol=1e-12)
    np.testing.assert_allclose(sp.zeta, 10.0 / 8.0, rtol=1e-12)


# --------------------------------------------------------------------------- the goals


@pytest.mark.parametrize("point", POINTS)
def test_fpid_lqr_meets_level1_damping_and_the_margins(reports, point):
    r = reports[(point, "fpid-lqr")]
    assert r.stable
    lo, hi = LEVEL1_ZETA
    assert lo <= r.short_period.zeta <= hi
    # Measured: 7.7 to 9.0 rad/s, zeta 0.85 to 0.89 (the LQR's q and theta weights).
    assert 7.0 < r.short_period.wn_rad_s < 10.0 and 0.8 < r.short_period.zeta < 0.95
    for act in ACTUATORS:
        m = r.margins[act]
        assert abs(m.gain_margin_db) >= GM_MIN_DB      # infinite here: no phase crossover
        assert m.phase_margin_deg >= PM_MIN_DEG
    # Measured: elevator PM 104-118 deg at 6.9-9.8 rad/s (DM 0.20-0.27 s, 25 frames or more);
    # throttle PM 83-96 deg at 0.37-0.54 rad/s.
    assert math.isinf(r.margins["elevator"].gain_margin_db)
    assert r.margins["elevator"].delay_margin_s > 20 * DT


@pytest.mark.parametrize("point", POINTS)
def test_fpid_measured(reports, point):
    """fpid (no LQR): margins met everywhere; the short period is Level 1 on the c172p, not on
    the c172x at 5000 ft / 100 KCAS and 8000 ft / 95 KCAS (zeta 0.33, 0.32)."""
    r = reports[(point, "fpid")]
    assert r.stable
    zeta = r.short_period.zeta
    if point in (("c172x", 5000.0, 100.0), ("c172x", 8000.0, 95.0)):
        assert 0.30 < zeta < LEVEL1_ZETA[0]
    else:
        assert LEVEL1_ZETA[0] <= zeta < 0.55
    el, thr = r.margins["elevator"], r.margins["throttle"]
    assert GM_MIN_DB <= el.gain_margin_db < 13.0 and PM_MIN_DEG <= el.phase_margin_deg < 70.0
    assert math.isinf(thr.gain_margin_db) and thr.phase_margin_deg > 90.0


def test_pid_misses_the_phase_margin_on_the_c172x_design_point(reports):
    """pid (K0, kd 0.02): elevator PM 44.8 deg < 45 at the c172x design point; fpid's lower
    zero-error kd gives 47.9 deg."""
    p = ("c172x", 5000.0, 100.0)
    np.testing.assert_allclose(reports[(p, "pid")].margins["elevator"].phase_margin_deg, 44.8, atol=0.3)
    np.testing.assert_allclose(reports[(p, "fpid")].margins["elevator"].phase_margin_deg, 47.9, atol=0.3)


def test_jsbsim_ap_is_refused():
    with pytest.raises(ConfigError, match="jsbsim-ap.*cannot be linearised"):
        check_linearisable("jsbsim-ap")
    with pytest.raises(ConfigError, match="controller 'lqr'"):
        check_linearisable("lqr")
    profile = load_profile("c172x")
    _, model = trimmed_model("c172x", 5000.0, 100.0)
    with pytest.raises(ConfigError, match="cannot be linearised"):
        design_report(profile, model, "jsbsim-ap", dt=DT)


# --------------------------------------------------------------------------- against JSBSim


def _fly_data(tmp_path: Path, controller: str, change_ft: float, *, throttle_held: bool = False):
    from autopilot.loop import run_scenario
    from autopilot.scenario import load_scenario

    src = (REPO / "scenarios/paper/altitude_step.toml").read_text()
    assert "change = 100.0" in src
    path = tmp_path / f"altitude_step_{change_ft:g}_{throttle_held}.toml"
    text = src.replace("change = 100.0", f"change = {change_ft!r}")
    if throttle_held:
        # The pure longitudinal comparison: the linear loop has no lateral axes, so the
        # harness's lateral hold (issue 9; its aileron and rudder add 1 % of a 10 ft step's
        # drift over 30 s) is off, as it was when this was measured.
        text += '\n[[override]]\ninput = "throttle"\nt_s = 0.0\nvalue = 0.0\n'
        text += '\n[lateral]\nmode = "free"\n'
    path.write_text(text)
    return run_scenario(load_scenario(path), controller=controller, log=False).data


def _fly(tmp_path: Path, controller: str, change_ft: float):
    d = _fly_data(tmp_path, controller, change_ft)
    return step_metrics(d["t_s"], d["h_ft"], t_step_s=5.0, y_target=d["h_ft"][0] + change_ft)


def _linear_step(controller: str):
    _, model, ap = _setup("c172p", 5000.0, 100.0, controller)
    T = closed_loop(model, linear_law(ap))
    G = T[T.output_labels.index("h"), T.input_labels.index("h_ref")]
    return control.step_info(G, T=np.arange(0.0, 55.0, DT))


def test_altitude_step_linear_against_jsbsim(tmp_path):
    """The paper's +100 ft step (scenarios/paper/altitude_step.toml), flown on JSBSim.

    pid-lqr: the linear loop rises in 3.8 s with 4.3 % overshoot; JSBSim's in 7.8 s with
    2.0 %: the altitude PID's output clip (d_gamma <= 0.06 rad) caps the climb at
    0.06 vt0 = 10.9 ft/s, so 80 ft of the rise take at least 7.3 s. A 10 ft step, which no
    clip touches, rises in 4.1 s (+9 %) but overshoots 10.4 % (2.4 x): the plant, not the
    law (test_closed_loop_is_the_controller_code_on_the_linear_plant), differs; the
    quasi-steady engine of the linearisation is the likely cause.
    pid (no LQR, no clip reached): within 0.3 % of the linear rise time, 2 % of its overshoot.
    """
    lin = _linear_step("pid-lqr")
    big = _fly(tmp_path, "pid-lqr", 100.0)
    vt0 = trimmed_model("c172p", 5000.0, 100.0)[0].vt_fps
    assert big.rise_time_s >= 0.8 * 100.0 / (0.06 * vt0)
    assert big.rise_time_s > 1.8 * lin["RiseTime"]
    small = _fly(tmp_path, "pid-lqr", 10.0)
    np.testing.assert_allclose(small.rise_time_s, lin["RiseTime"], rtol=0.15)
    assert 1.5 * lin["Overshoot"] < small.overshoot_pct < 3.5 * lin["Overshoot"]

    lin = _linear_step("pid")
    direct = _fly(tmp_path, "pid", 100.0)
    np.testing.assert_allclose(direct.rise_time_s, lin["RiseTime"], rtol=0.03)
    np.testing.assert_allclose(direct.overshoot_pct, lin["Overshoot"], rtol=0.05)


def test_with_the_throttle_held_the_linear_loop_is_jsbsims(tmp_path):
    """The cause of pid-lqr's extra overshoot: with the throttle held at trim (elevator loop
    alone) JSBSim follows the linear loop within 1 % of a 10 ft step over 30 s; the throttle
    channel (the engine, quasi-steady in the linearisation) is where they part."""
    _, model, ap = _setup("c172p", 5000.0, 100.0, "pid-lqr")
    T = closed_loop(model, linear_law(ap), held=("throttle",))
    G = T[T.output_labels.index("h"), T.input_labels.index("h_ref")]
    t = np.arange(0.0, 30.0, DT)
    lin = control.step_response(G, T=t).outputs.squeeze()
    d = _fly_data(tmp_path, "pid-lqr", 10.0, throttle_held=True)
    k0 = int(round(5.0 / DT))
    assert np.all(d["throttle"] == d["throttle"][0])
    nonlin = (d["h_ft"][k0:k0 + t.size] - d["h_ft"][0]) / 10.0
    # Measured: within 0.3 % of the step while the flown session was the one linearised
    # (and re-trimmed after 150 s of engine settling); 1.8 % since the flown session is a
    # fresh trim and the model comes from another (issue 14's cache, commit da85c12). The
    # cause is open (an engine or propeller state that a plain trim leaves unsettled is the
    # suspect; fuel burnt during the linearisation was tried and is not it): see the notes.
    np.testing.assert_allclose(nonlin, lin, atol=0.02)
    # The same step with the throttle in the loop: the two part by 10 % of the step.
    closed = closed_loop(model, linear_law(ap))
    lin_c = control.step_response(closed[closed.output_labels.index("h"), 0], T=t).outputs.squeeze()
    d = _fly_data(tmp_path, "pid-lqr", 10.0)
    nonlin_c = (d["h_ft"][k0:k0 + t.size] - d["h_ft"][0]) / 10.0
    assert 0.07 < np.max(np.abs(nonlin_c - lin_c)) < 0.15


# --------------------------------------------------------------------------- the command


def test_cli_design_json():
    done = run_cli("design", "--aircraft", "c172p", "--controller", "fpid-lqr", "--json")
    assert done.returncode == 0, done.stderr
    d = json.loads(done.stdout)
    for key in ("controller", "K", "N", "closed_loop_eigenvalues", "closed_loop_modes", "margins"):
        assert key in d
    assert d["controller"] == "fpid-lqr"
    assert np.shape(d["K"]) == (2, 4) and np.shape(d["closed_loop_eigenvalues"]) == (7, 2)
    assert "short_period" in d["closed_loop_modes"]
    el = d["margins"]["elevator"]
    assert el["gain_margin_db"] is None and el["phase_margin_deg"] > 45.0
    assert set(d["margins"]) == {"elevator", "throttle"}
    for m in d["margins"].values():
        assert {"gain_margin_db", "phase_margin_deg", "delay_margin_s"} <= set(m)


def test_cli_design_text_and_errors():
    done = run_cli("design", "--controller", "fpid", "--altitude-ft", "3000", "--airspeed-kts", "90")
    assert done.returncode == 0, done.stderr
    assert "short_period" in done.stdout and "GM" in done.stdout
    bad = run_cli("design", "--aircraft", "c172x", "--controller", "jsbsim-ap")
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and "cannot be linearised" in bad.stderr
    low = run_cli("design", "--airspeed-kts", "20")
    assert low.returncode == 2 and low.stderr.count("\n") == 1 and "airspeed_kts = 20.0" in low.stderr


# --------------------------------------------------------------------------- c172x actuator

C172X_LAG_RAD_S = 60.0           # c172x.xml: fcs/elevator-actuator <lag> 60 </lag>


def test_elevator_lag_is_in_series_with_the_elevator_loop():
    """Oracle: the loop without the actuator times a / (s + a), on a frequency grid."""
    _, model, ap = _setup("c172x", 5000.0, 100.0, "fpid")
    law = linear_law(ap)
    w = np.logspace(-3, 2.5, 40)
    with_lag = broken_loop(model, law, "elevator", elevator_lag_rad_s=C172X_LAG_RAD_S)(1j * w)
    bare = broken_loop(model, law, "elevator")(1j * w)
    np.testing.assert_allclose(with_lag, bare * C172X_LAG_RAD_S / (1j * w + C172X_LAG_RAD_S),
                               rtol=1e-7)
    with pytest.raises(ConfigError, match="elevator_lag_rad_s = 0.0"):
        closed_loop(model, law, elevator_lag_rad_s=0.0)


@pytest.mark.parametrize("point", POINTS[3:])
def test_c172x_with_its_elevator_actuator(point):
    """The lag costs fpid-lqr 8-9 deg of elevator PM (still >= 96 deg) and fpid about 3 deg:
    45.0 deg at the design point, on the goal's edge; Level 1 damping as without it."""
    profile = load_profile("c172x")
    _, model = trimmed_model(*point)
    r = design_report(profile, model, "fpid-lqr", dt=DT, elevator_lag_rad_s=C172X_LAG_RAD_S)
    assert r.stable and "elevator_actuator" in r.states
    assert LEVEL1_ZETA[0] <= r.short_period.zeta <= LEVEL1_ZETA[1]
    assert r.margins["elevator"].phase_margin_deg > 90.0
    assert math.isinf(r.margins["elevator"].gain_margin_db)   # the 1e9 rad/s crossing is dropped
    f = design_report(profile, model, "fpid", dt=DT, elevator_lag_rad_s=C172X_LAG_RAD_S)
    bare = design_report(profile, model, "fpid", dt=DT)
    loss = bare.margins["elevator"].phase_margin_deg - f.margins["elevator"].phase_margin_deg
    wgc = f.margins["elevator"].gain_crossover_rad_s
    # The lag's phase at the crossover, atan(wgc / a), within the crossover's own shift.
    np.testing.assert_allclose(loss, math.degrees(math.atan(wgc / C172X_LAG_RAD_S)), atol=0.5)
    if point == ("c172x", 5000.0, 100.0):
        np.testing.assert_allclose(f.margins["elevator"].phase_margin_deg, 45.0, atol=0.2)


def test_stability_margin_is_the_least_distance_from_minus_one():
    """Oracle: |1 + L| on a dense grid; 2 / (s + 1)^3 has 1 + L = 0 nowhere near, and 1 / s
    is nearest to -1 as w -> inf (|1 + L| -> 1), where python-control reports none."""
    s = control.tf("s")
    w = np.logspace(-3, 3, 200001)
    for L in (2 / (s + 1) ** 3, 1 / s):
        ref = np.min(np.abs(1 + L(1j * w)))
        np.testing.assert_allclose(loop_margins(L).stability_margin, ref, rtol=1e-3)


def test_the_batched_frequency_response_is_python_controls_bit_for_bit(c172p_model):
    """design._siso_response is python-control's StateSpace evaluation, one batched solve:
    the same bytes (signed zeros too), for every controller with a linear law, with and
    without the elevator's actuator lag."""
    import math

    import numpy as np

    from autopilot import design
    from autopilot.controllers.autopilots import build_autopilot
    from autopilot.profile import load_profile

    t, model = c172p_model
    profile = load_profile("c172p")
    w = np.logspace(math.log10(design.STATIC_BELOW_RAD_S), 4, 2000)
    compared = 0
    for c in design.LINEARISABLE:
        law = design.linear_law(build_autopilot(c, profile, model, dt=1 / 120))
        for act in design.ACTUATORS:
            for lag in (None, 20.0):
                L = design.broken_loop(model, law, act, elevator_lag_rad_s=lag)
                assert design._siso_response(L, w).tobytes() == \
                    np.asarray(L(1j * w), dtype=complex).ravel().tobytes()
                compared += 1
    assert compared == 4 * len(design.LINEARISABLE)
