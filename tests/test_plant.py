"""The plant: trim, linearisation into the paper's eq. (1), against JSBSim's FGLinearization."""

from __future__ import annotations

import dataclasses
import math
import os

import jsbsim
import numpy as np
import pytest

from autopilot.errors import ConfigError, TrimError
from autopilot.plant.linearise import longitudinal_modes
from autopilot.plant.session import JSBSimSession
from autopilot.plant.trim import set_state, trim
from autopilot.profile import load_profile
from tests.conftest import trimmed_model

# Three operating points, two on c172p and one on c172x. At the c172x design point
# (5000 ft, 100 KCAS) FGLinearization's phugoid damping is 0.139 against our 0.118, and a fit
# to JSBSim's own free response gives 0.111 (test_phugoid_matches_nonlinear_free_response):
# its quasi-steady engine settles too coarsely there, so the oracle point is 110 KCAS.
POINTS = [("c172p", 5000.0, 100.0), ("c172p", 8000.0, 100.0), ("c172x", 5000.0, 110.0)]


def fglinearization_modes(aircraft, altitude_ft, airspeed_kts):
    with JSBSimSession(load_profile(aircraft)) as s:
        trim(s, altitude_ft=altitude_ft, airspeed_kts=airspeed_kts)
        lin = jsbsim.FGLinearization(s.fdm)
        A = np.array(lin.system_matrix)
        names = list(lin.x_names)
    # Its longitudinal states Vt, Alpha, Theta, Q, Alt: a change of variables from
    # u, w (u = Vt cos a, w = Vt sin a) leaves the eigenvalues as they are.
    idx = [names.index(k) for k in ("Vt", "Alpha", "Theta", "Q", "Alt")]
    return longitudinal_modes(np.linalg.eigvals(A[np.ix_(idx, idx)]))


@pytest.mark.parametrize("aircraft,altitude_ft,airspeed_kts", POINTS)
def test_modes_match_fglinearization(aircraft, altitude_ft, airspeed_kts):
    _, model = trimmed_model(aircraft, altitude_ft, airspeed_kts)
    ours = model.modes()
    theirs = fglinearization_modes(aircraft, altitude_ft, airspeed_kts)
    for mode in ("short_period", "phugoid"):
        np.testing.assert_allclose(ours[mode].wn_rad_s, theirs[mode].wn_rad_s, rtol=0.05, err_msg=mode)
        np.testing.assert_allclose(ours[mode].zeta, theirs[mode].zeta, rtol=0.05, err_msg=mode)


def test_phugoid_matches_nonlinear_free_response():
    """Where FGLinearization and we disagree (c172x, 100 KCAS), JSBSim's own motion decides."""
    from scipy.optimize import curve_fit

    t, model = trimmed_model("c172x", 5000.0, 100.0)
    with JSBSimSession(load_profile("c172x")) as s:
        trim(s, altitude_ft=5000.0, airspeed_kts=100.0)
        x = np.array(t.x)
        x[0] += 1.0
        set_state(s.fdm, x)
        s.fdm.run_ic()
        ts, us = [], []
        for i in range(150 * 120):
            s.fdm.run()
            if i % 12 == 0:
                ts.append(s.fdm["simulation/sim-time-sec"])
                us.append(s.fdm["velocities/u-fps"] - t.u_fps)
    ts, us = np.array(ts), np.array(us)
    keep = ts > 5.0   # after the short period has died

    def decay(tt, a, sigma, wd, phase, c, d):
        return a * np.exp(sigma * tt) * np.cos(wd * tt + phase) + c + d * tt

    (a, sigma, wd, *_), _ = curve_fit(decay, ts[keep], us[keep], p0=[1, -0.02, 0.2, 0, 0, 0])
    wn = math.hypot(sigma, wd)
    ph = model.modes()["phugoid"]
    np.testing.assert_allclose(ph.wn_rad_s, wn, rtol=0.02)
    np.testing.assert_allclose(ph.zeta, -sigma / wn, rtol=0.10)
    theirs = fglinearization_modes("c172x", 5000.0, 100.0)["phugoid"].zeta
    assert abs(ph.zeta - (-sigma / wn)) < abs(theirs - (-sigma / wn))


def test_model_is_in_the_papers_form(c172p_model):
    t, m = c172p_model
    assert m.M.shape == (5, 5) and m.A.shape == (5, 5) and m.B.shape == (5, 2)
    assert m.states == ("u", "w", "q", "theta", "h")
    assert m.inputs == ("elevator", "throttle")
    # M: m, Iyy on the diagonal, w-dot derivatives in column 2 only (eq. 1).
    mass = m.mass_slug
    assert m.M[0, 0] == mass and m.M[2, 2] == m.iyy_slug_ft2
    zero_pattern = np.ones((5, 5), bool)
    for i, j in [(0, 0), (0, 1), (1, 1), (2, 1), (2, 2), (3, 3), (4, 4)]:
        zero_pattern[i, j] = False
    assert np.all(m.M[zero_pattern] == 0)
    with JSBSimSession(load_profile("c172p")) as s:
        s.fdm.run_ic()
        # weight-lbs is mass times JSBSim's local gravity, not the standard 32.174 ft/s^2
        np.testing.assert_allclose(mass, s.fdm["inertia/weight-lbs"] / 32.174, rtol=3e-3)
    # Kinematics: theta' = q; h' = u sin(theta) - w cos(theta), d/dtheta = u cos + w sin.
    np.testing.assert_allclose(m.A[3], [0, 0, 1, 0, 0], atol=1e-6)
    th = t.theta_rad
    np.testing.assert_allclose(m.A[4, :4], [math.sin(th), -math.cos(th), 0,
                                            t.u_fps * math.cos(th) + t.w_fps * math.sin(th)], rtol=1e-3, atol=1e-4)
    # Textbook signs: drag grows with u (X_u < 0), lift with w (Z_w < 0), static stability M_w < 0,
    # pitch damping M_q < 0, elevator down pitches nose down (M_de < 0), throttle pushes (X_tau > 0).
    assert m.A[0, 0] < 0 and m.A[1, 1] < 0 and m.A[2, 1] < 0 and m.A[2, 2] < 0
    assert m.B[2, 0] < 0 and m.B[0, 1] > 0
    # (Z_q + m U_e) and -m g cos(theta) appear as the paper writes them.
    np.testing.assert_allclose(m.A[0, 3], -mass * 32.174 * math.cos(th), rtol=0.01)


def test_controllable_observable_and_well_conditioned(c172p_model):
    _, m = c172p_model
    assert m.controllability_rank == 5
    assert m.observability_rank == 5
    # M mixes slugs, slug ft^2 and pure numbers, so its raw condition number (~Iyy) says only
    # that the units differ; equilibrated by its diagonal it must be close to the identity.
    assert np.linalg.cond(m.M) < 1e4
    assert np.linalg.cond(np.diag(1 / np.diag(m.M)) @ m.M) < 1.1
    np.testing.assert_allclose(m.M @ m.F, m.A, rtol=1e-12, atol=1e-9)


def test_trim_values_and_residuals(c172p_model):
    t, _ = c172p_model
    assert 0.3 < t.throttle < 1.0
    assert t.elevator != 0.0   # the trimmed elevator is in the pitch trim
    np.testing.assert_allclose(math.hypot(t.u_fps, t.w_fps), t.vt_fps, rtol=1e-9)
    np.testing.assert_allclose(math.atan2(t.w_fps, t.u_fps), t.alpha_rad, atol=1e-6)
    assert abs(t.udot_ft_s2) < 0.05 and abs(t.wdot_ft_s2) < 0.05 and abs(t.qdot_rad_s2) < 0.005
    np.testing.assert_allclose(t.h_ft, 5000.0, atol=0.5)


def _fly(aircraft, t, elevator_fn, throttle_fn, seconds):
    p = load_profile(aircraft)
    with JSBSimSession(p) as s:
        trim(s, altitude_ft=t.altitude_ft, airspeed_kts=t.airspeed_kts)
        fdm = s.fdm
        out = []
        for k in range(int(seconds * 120)):
            tk = k / 120
            fdm[p.elevator_cmd] = elevator_fn(tk)
            fdm[p.throttle_cmd] = t.throttle + throttle_fn(tk)
            fdm.run()
            out.append([fdm["velocities/u-fps"], fdm["velocities/w-fps"], fdm["velocities/q-rad_sec"],
                        fdm["attitude/theta-rad"], fdm["position/h-sl-ft"]])
    return np.array(out) - np.array(t.x)


def _predict(m, elevator_fn, throttle_fn, seconds):
    from scipy.signal import cont2discrete

    Ad, Bd, *_ = cont2discrete((m.F, m.G, np.eye(5), np.zeros((5, 2))), 1 / 120, method="zoh")
    x = np.zeros(5)
    out = []
    for k in range(int(seconds * 120)):
        tk = k / 120
        x = Ad @ x + Bd @ np.array([elevator_fn(tk), throttle_fn(tk)])
        out.append(x.copy())
    return np.array(out)


def test_elevator_doublet_nonlinear_vs_linear(c172p_model):
    """A +/-0.02 elevator doublet (1 s each way): w, q, theta within 10 % of their peak over 4 s.

    JSBSim integrates at the start of a frame the accelerations of the frame before, so a
    command acts one frame later: the prediction is given the same one-frame delay.
    """
    t, m = c172p_model
    de = lambda tk: 0.02 if tk < 1 else (-0.02 if tk < 2 else 0.0)
    nl = _fly("c172p", t, de, lambda tk: 0.0, 4.0)
    li = _predict(m, lambda tk: de(tk - 1 / 120), lambda tk: 0.0, 4.0)
    for j, name in [(2, "q"), (3, "theta"), (1, "w")]:
        peak = np.max(np.abs(nl[:, j]))
        assert peak > 0
        np.testing.assert_allclose(li[:, j], nl[:, j], atol=0.10 * peak, err_msg=name)


def test_throttle_step_nonlinear_vs_linear(c172p_model):
    """A +0.05 throttle step over 10 s. The paper's 5-state model has no engine state, so its
    throttle acts quasi-steadily, while JSBSim's rpm and manifold lags take a second or two:
    the nonlinear airspeed follows the prediction delayed by that lag. Stated tolerance: with
    the best single delay (found, between 0.2 and 2.5 s), u within 10 % of its peak change."""
    t, m = c172p_model
    step = lambda tk: 0.05
    n = 10 * 120
    nl = _fly("c172p", t, lambda tk: 0.0, step, 10.0)
    li = _predict(m, lambda tk: 0.0, step, 10.0)
    peak = np.max(np.abs(nl[:, 0]))
    assert peak > 1.0
    errs = [np.max(np.abs(nl[d:, 0] - li[: n - d, 0])) for d in range(0, 3 * 120)]
    best = int(np.argmin(errs))
    assert 0.2 <= best / 120 <= 2.5
    assert errs[best] < 0.10 * peak
    assert errs[0] > errs[best]   # the lag is real: no delay fits worse


def test_unknown_aircraft_profile():
    with pytest.raises(ConfigError, match=r"unknown aircraft 'c999': expected one of c172p, c172x"):
        load_profile("c999")


@pytest.mark.parametrize("alt,kts,match", [
    (-10.0, 100.0, r"altitude_ft = -10.0: expected a finite altitude >= 0 ft"),
    (float("nan"), 100.0, r"altitude_ft = nan: expected a finite altitude"),
    (5000.0, 20.0, r"airspeed_kts = 20.0: too slow for the c172p envelope \(airspeed_min_kts = 50"),
    (5000.0, 300.0, r"airspeed_kts = 300.0: too fast for the c172p envelope"),
    (30000.0, 100.0, r"altitude_ft = 30000.0: above the c172p envelope"),
])
def test_bad_operating_point(alt, kts, match):
    with JSBSimSession(load_profile("c172p")) as s:
        with pytest.raises(ConfigError, match=match):
            trim(s, altitude_ft=alt, airspeed_kts=kts)


def test_untrimmable_sides():
    """Issue 10: a failed trim names its cause (lift, power, mixture); tests/test_envelope.py has more."""
    full_rich = dataclasses.replace(load_profile("c172p"), mixture=None)
    with JSBSimSession(full_rich) as s:
        with pytest.raises(TrimError, match=r"cannot trim the c172p at 13000 ft, 100 KCAS.*: mixture: "):
            trim(s, altitude_ft=13000.0, airspeed_kts=100.0)
    with JSBSimSession(load_profile("c172x")) as s:
        with pytest.raises(ConfigError, match=r"airspeed_kts = 120.0: too fast for the c172x envelope at 5000 ft"):
            trim(s, altitude_ft=5000.0, airspeed_kts=120.0)
    c172x = dataclasses.replace(load_profile("c172x"), airspeed_by_altitude=None)
    with JSBSimSession(c172x) as s:
        with pytest.raises(TrimError, match=r"cannot trim the c172x at 5000 ft, 125 KCAS.*: power: full "
                                            r"throttle makes \d+ hp"):
            trim(s, altitude_ft=5000.0, airspeed_kts=125.0)


def test_malformed_profiles(tmp_path):
    good = (load_profile("c172p").path).read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(good.replace('model = "c172p"', 'modle = "c172p"'))
    with pytest.raises(ConfigError, match=r"bad.toml: unknown key aircraft.modle"):
        load_profile(bad)
    bad.write_text(good.replace("alpha_max_deg = 18.0", ""))
    with pytest.raises(ConfigError, match=r"bad.toml: missing key envelope.alpha_max_deg"):
        load_profile(bad)
    bad.write_text(good.replace("q = [0.04, 0.01, 25.0, 400.0]", 'q = [1, 2]'))
    with pytest.raises(ConfigError, match=r"bad.toml: lqr.q = \[1, 2\]: expected a list of 4"):
        load_profile(bad)
    bad.write_text(good.replace('throttle = "fcs/throttle-cmd-norm"', 'throttle = "fcs/throttle-cmd-nrom"'))
    with pytest.raises(ConfigError, match=r"property 'fcs/throttle-cmd-nrom' does not exist in JSBSim model 'c172p'"):
        JSBSimSession(load_profile(bad))
    bad.write_text(good.replace('model = "c172p"', 'model = "c999"'))
    with pytest.raises(ConfigError, match=r"aircraft.model = 'c999': JSBSim has no such aircraft"):
        JSBSimSession(load_profile(bad))
    bad.write_text("[aircraft\nname=1")
    with pytest.raises(ConfigError, match=r"bad.toml: not valid TOML"):
        load_profile(bad)


def test_nothing_written_to_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with JSBSimSession(load_profile("c172x")) as s:
        trim(s, altitude_ft=5000.0, airspeed_kts=100.0)
        for _ in range(120):
            s.fdm.run()
    assert list(tmp_path.iterdir()) == []


def test_a_session_left_open_removes_its_folder_when_dropped_or_at_exit(tmp_path):
    """The session's JSBSim folder is the session's: one that is never closed (a script's
    `loop.prepare` without `session.close()`) removes it once it is garbage, or when the
    process exits, instead of leaving it in the machine's temporary folder; a forked child's
    copy of the session leaves its parent's folder alone."""
    import subprocess
    import sys

    code = ("import gc; from autopilot.plant.session import JSBSimSession; "
            "from autopilot.profile import load_profile; "
            "p = load_profile('c172p'); "
            "s = JSBSimSession(p); import os; assert os.path.isdir(s.workdir); "
            "del s; gc.collect(); import tempfile; print(len(os.listdir(tempfile.gettempdir()))); "
            "kept = JSBSimSession(p); pid = os.fork(); "
            # A forked child (the paper command's pool) drops its copy and exits: the folder
            # stays its parent's.
            "exec('del kept; gc.collect(); raise SystemExit(0)') if pid == 0 else None; "
            "os.waitpid(pid, 0); print(os.path.isdir(kept.workdir))")     # open at exit
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "TMPDIR": str(tmp)})
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["0", "True"]   # dropped: gone at once; a child's copy: kept
    assert list(tmp.iterdir()) == []         # left open: gone at exit
