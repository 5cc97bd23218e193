"""Tests of autopilot.controllers.fuzzy_pid and autopilot.controllers.pid: the law, the rate
filter, anti-windup, the gain schedule of Table 3 and closed loops on small plants."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from autopilot.controllers.fuzzy import (
    SURFACE_ERROR_BOUND,
    FuzzyEngine,
    default_surface,
    load_rule_table,
)
from autopilot.controllers.fuzzy_pid import FuzzyPID
from autopilot.controllers.pid import PID, PIDGains
from autopilot.errors import AutopilotError, ConfigError

DT = 1.0 / 120.0


def _fuzzy(**kw) -> FuzzyPID:
    options = dict(
        k0=PIDGains(1.0, 0.5, 0.2), s=PIDGains(0.5, 0.25, 0.1), e_scale=10.0, de_scale=5.0, dt=DT
    )
    options.update(kw)
    return FuzzyPID(**options)


@pytest.fixture(scope="module")
def engine() -> FuzzyEngine:
    return FuzzyEngine(load_rule_table())


# --- the law ---------------------------------------------------------------------------------


def test_pid_proportional_only():
    pid = PID(gains=PIDGains(2.5, 0.0, 0.0), dt=DT)
    for e in (1.0, -3.0, 0.25, 0.0):
        u = pid.step(e)
        assert type(u) is float
        assert u == pytest.approx(2.5 * e, rel=1e-15, abs=0.0)
    assert pid.integrator == 0.0


def test_fuzzy_pid_proportional_only_follows_the_engine(engine):
    pid = _fuzzy(k0=PIDGains(1.0, 0.0, 0.0), s=PIDGains(0.5, 0.0, 0.0))
    rng = np.random.default_rng(2)
    for e, de in rng.uniform(-15.0, 15.0, (200, 2)).tolist():
        u = pid.step(e, de=de)
        dkp = engine.evaluate(e / 10.0, de / 5.0)[0]
        np.testing.assert_allclose(u, pid.kp * e, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(pid.kp, 1.0 + 0.5 * dkp, atol=0.5 * SURFACE_ERROR_BOUND)
        assert (pid.ki, pid.kd, pid.integrator) == (0.0, 0.0, 0.0)


def test_integrator_integrates_ki_e_dt():
    pid = PID(gains=PIDGains(0.0, 0.5, 0.0), dt=0.01)
    for _ in range(100):
        u = pid.step(2.0)
    np.testing.assert_allclose(pid.integrator, 1.0, rtol=1e-12)
    assert u == pid.integrator


def test_fuzzy_integrator_is_the_sum_of_scheduled_ki_e_dt():
    pid = _fuzzy()
    rng = np.random.default_rng(4)
    total = 0.0
    kis = []
    for e in rng.uniform(-12.0, 12.0, 300).tolist():
        pid.step(e)
        total += pid.ki * e * DT
        kis.append(pid.ki)
    np.testing.assert_allclose(pid.integrator, total, rtol=1e-12, atol=1e-15)
    assert np.ptp(kis) > 0.1  # the schedule did move Ki


def test_rate_is_filtered_difference_without_first_frame_kick():
    # A ramp e = c t: the raw difference is c from the second frame; the backward-Euler
    # low-pass of time constant tau follows c (1 - (1 - alpha)**(k - 1)), alpha = dt / (tau + dt).
    c, tau = 3.0, 0.05
    alpha = DT / (tau + DT)
    raw = PID(gains=PIDGains(0.0, 0.0, 1.0), dt=DT)
    filtered = PID(gains=PIDGains(0.0, 0.0, 1.0), dt=DT, tau_d=tau)
    for k in range(1, 40):
        e = 5.0 + c * k * DT
        u_raw = raw.step(e)
        u_f = filtered.step(e)
        expected = 0.0 if k == 1 else c
        np.testing.assert_allclose(u_raw, expected, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(u_f, c * (1.0 - (1.0 - alpha) ** (k - 1)), rtol=1e-9, atol=1e-12)


def test_passed_rate_is_used_as_is():
    pid = PID(gains=PIDGains(1.0, 0.0, 2.0), dt=DT)
    pid.step(1.0)
    u = pid.step(4.0, de=-0.5)
    assert pid.de == -0.5
    assert u == pytest.approx(4.0 + 2.0 * -0.5, rel=1e-15)


# --- anti-windup ------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", ["pid", "fuzzy"])
def test_integrator_stops_at_saturation_and_unwinds_at_once(cls):
    if cls == "pid":
        ctl = PID(gains=PIDGains(0.1, 1.0, 0.0), dt=0.01, u_min=-1.0, u_max=1.0)
    else:
        ctl = _fuzzy(k0=PIDGains(0.1, 1.0, 0.0), s=PIDGains(0.05, 0.5, 0.0), dt=0.01,
                     u_min=-1.0, u_max=1.0)
    for _ in range(500):
        u = ctl.step(5.0, de=0.0)
    assert u == 1.0 and ctl.saturated == 1
    # The integrator stopped where the output met the limit, far below 5 s of integration.
    np.testing.assert_allclose(ctl.integrator, 1.0 - ctl.kp * 5.0, atol=1e-12)
    u = ctl.step(-0.5, de=0.0)
    assert u < 1.0 and ctl.saturated == 0
    for _ in range(500):
        u = ctl.step(-5.0, de=0.0)
    assert u == -1.0 and ctl.saturated == -1
    np.testing.assert_allclose(ctl.integrator, -1.0 + ctl.kp * 5.0, atol=1e-12)


def test_hold_flags_block_one_direction_only():
    pid = PID(gains=PIDGains(0.0, 1.0, 0.0), dt=0.1)
    for _ in range(10):
        pid.step(1.0, hold=1)
    assert pid.integrator == 0.0
    pid.step(-1.0, hold=1)
    np.testing.assert_allclose(pid.integrator, -0.1, rtol=1e-15)
    pid.step(-1.0, hold=-1)
    np.testing.assert_allclose(pid.integrator, -0.1, rtol=1e-15)
    pid.step(1.0, hold=-1)
    pid.step(1.0, hold=0)
    np.testing.assert_allclose(pid.integrator, 0.1, rtol=1e-12)


def test_integrator_stays_within_output_limits():
    # A large negative derivative term keeps the output low while e > 0: the integrator may
    # grow toward the limit but not past it.
    pid = PID(gains=PIDGains(0.0, 1.0, 1.0), dt=0.1, u_min=-1.0, u_max=1.0)
    for _ in range(100):
        pid.step(1.0, de=-100.0)
    assert pid.integrator == 1.0
    assert pid.u == -1.0 and pid.saturated == -1
    # With a smaller negative term the integrator lands the output inside the limits.
    u = pid.step(1.0, de=-0.5)
    assert pid.integrator == 1.0
    assert u == 0.5 and pid.saturated == 0


# --- the schedule -------------------------------------------------------------------------------


def test_gains_stay_within_the_output_universe_bounds():
    k0, s = PIDGains(1.0, 0.5, 0.2), PIDGains(0.5, 0.25, 0.1)
    pid = _fuzzy(k0=k0, s=s)
    lo, hi = default_surface().output_range
    rng = np.random.default_rng(9)
    for e, de in rng.uniform(-30.0, 30.0, (2000, 2)).tolist():
        pid.step(e, de=de)
        for g in ("kp", "ki", "kd"):
            dk = (getattr(pid, g) - getattr(k0, g)) / getattr(s, g)
            assert lo - 1e-12 <= dk <= hi + 1e-12
    # The corners reach the bounds: (NB, NB) concludes "PB,NB,NS", (PB, PB) "NB,PB,PB".
    pid.step(-100.0, de=-100.0)
    np.testing.assert_allclose([pid.kp, pid.ki], [1.0 + 0.5 * hi, 0.5 + 0.25 * lo], rtol=1e-12)
    pid.step(100.0, de=100.0)
    np.testing.assert_allclose(
        [pid.kp, pid.ki, pid.kd], [1.0 + 0.5 * lo, 0.5 + 0.25 * hi, 0.2 + 0.1 * hi], rtol=1e-12
    )


def test_reset_restores_k0_and_forgets():
    pid = _fuzzy(u_min=-2.0, u_max=2.0)
    for e in (0.3, 0.4, 0.8):
        pid.step(e)
    assert pid.integrator != 0.0 and pid.de != 0.0 and pid.kp != 1.0
    pid.reset()
    assert (pid.integrator, pid.de, pid.u, pid.saturated) == (0.0, 0.0, 0.0, 0)
    assert (pid.kp, pid.ki, pid.kd) == (1.0, 0.5, 0.2)
    pid.step(9.0)
    assert pid.de == 0.0  # no derivative kick after a reset
    pid.reset(integrator=0.3)
    assert pid.integrator == 0.3
    assert pid.gains == PIDGains(1.0, 0.5, 0.2)


# --- closed loops -------------------------------------------------------------------------------


@pytest.mark.parametrize("fuzzy", [True, False])
def test_first_order_plant_tracks_a_step_with_zero_error(fuzzy):
    # y' = (u - y) / T, T = 2 s; output limits active at the start of the step.
    k0, s = PIDGains(2.0, 1.0, 0.1), PIDGains(1.0, 0.5, 0.05)
    if fuzzy:
        ctl = FuzzyPID(k0=k0, s=s, e_scale=1.0, de_scale=2.0, dt=DT, u_min=-1.5, u_max=1.5,
                       tau_d=0.05)
    else:
        ctl = PID(gains=k0, dt=DT, u_min=-1.5, u_max=1.5, tau_d=0.05)
    y, r, T = 0.0, 1.0, 2.0
    saturated = 0
    for _ in range(int(30.0 / DT)):
        u = ctl.step(r - y)
        saturated += ctl.saturated != 0
        y += DT * (u - y) / T
    assert saturated > 0
    np.testing.assert_allclose(y, r, atol=1e-6)
    np.testing.assert_allclose(ctl.integrator, 1.0, atol=1e-5)  # u = y at rest, all from I


def test_double_integrator_with_disturbance_and_measured_rate():
    # y'' = u + d, d a constant 0.3: only the integrator can cancel it. The rate of the error
    # is passed in as the measured -y' (derivative on measurement).
    ctl = FuzzyPID(k0=PIDGains(1.0, 0.2, 1.5), s=PIDGains(0.5, 0.1, 0.5), e_scale=1.0,
                   de_scale=1.0, dt=DT, u_min=-2.0, u_max=2.0)
    y, v, r, d = 0.0, 0.0, 1.0, 0.3
    for _ in range(int(80.0 / DT)):
        u = ctl.step(r - y, de=-v)
        v += DT * (u + d)
        y += DT * v
    np.testing.assert_allclose(y, r, atol=1e-5)
    np.testing.assert_allclose(ctl.integrator, -d, atol=1e-5)


# --- bad inputs -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("e", "de", "message"),
    [
        (float("nan"), None, "FuzzyPID.step: e = nan; expected a finite number"),
        (float("inf"), None, "FuzzyPID.step: e = inf; expected a finite number"),
        (0.1, float("nan"), "FuzzyPID.step: de = nan; expected a finite number"),
    ],
)
def test_step_rejects_non_finite(e, de, message):
    pid = _fuzzy()
    with pytest.raises(ConfigError, match=re.escape(message)) as info:
        pid.step(e, de=de)
    assert isinstance(info.value, ValueError) and isinstance(info.value, AutopilotError)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (dict(e_scale=0.0), "FuzzyPID e_scale = 0.0; expected a number > 0"),
        (dict(e_scale=float("nan")), "FuzzyPID e_scale = nan; expected a finite number"),
        (dict(de_scale=-1.0), "FuzzyPID de_scale = -1.0; expected a number > 0"),
        (dict(dt=0.0), "FuzzyPID dt = 0.0; expected a number > 0"),
        (dict(tau_d=-0.1), "FuzzyPID tau_d = -0.1; expected a number >= 0 (s)"),
        (dict(u_min=1.0, u_max=1.0),
         "FuzzyPID limits u_min = 1.0, u_max = 1.0; expected u_min < u_max"),
        (dict(u_max=float("nan")), "FuzzyPID u_max = nan; expected a number (or +-inf)"),
        (dict(k0=(1.0, 0.5, 0.2)), "FuzzyPID k0 = (1.0, 0.5, 0.2); expected a PIDGains"),
        (dict(k0=PIDGains(-1.0, 0.5, 0.2)), "FuzzyPID kp: K0 = -1.0, s = 0.5; expected both >= 0"),
        (dict(s=PIDGains(0.5, 0.25, 1.0)),
         "FuzzyPID kd: K0 + s * dK reaches -0.620238 < 0 at dK = -0.820238"),
        (dict(surface="table3"), "FuzzyPID surface = 'table3'; expected a FuzzySurface"),
        (dict(name="alt", e_scale=0), "alt e_scale = 0; expected a number > 0"),
    ],
)
def test_constructor_rejects_bad_options(options, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        _fuzzy(**options)


def test_bad_gains_and_reset_values():
    with pytest.raises(ConfigError, match=re.escape("PIDGains ki = nan; expected a finite number")):
        PIDGains(1.0, float("nan"), 0.0)
    with pytest.raises(ConfigError, match=re.escape("PIDGains kd = '1'; expected a finite number")):
        PIDGains(1.0, 0.0, "1")
    pid = PID(gains=PIDGains(1.0, 0.0, 0.0), dt=DT, u_min=-1.0, u_max=1.0, name="spd")
    message = "spd integrator = 2.0; expected a value within [-1.0, 1.0]"
    with pytest.raises(ConfigError, match=re.escape(message)):
        pid.reset(integrator=2.0)
    with pytest.raises(ConfigError, match=re.escape("spd.step: e = nan; expected a finite number")):
        pid.step(math.nan)
