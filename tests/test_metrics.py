"""Tests of autopilot.metrics against python-control's step_info and hand-checked signals."""

import json
import re
import math

import control as ct
import numpy as np
import pytest

from autopilot.errors import ConfigError, LogError
from autopilot.metrics import (
    SIGNAL_METRIC_KEYS,
    SATURATION_TOL,
    EffortMetrics,
    FlightWarning,
    RunMetrics,
    SignalMetrics,
    envelope_flown,
    flight_warnings,
    handling_metrics,
    StepBasis,
    effort_metrics,
    format_metrics_table,
    hold_metrics,
    max_abs_deviation,
    rms_deviation,
    run_metrics,
    step_metrics,
    time_in_saturation,
    total_variation,
)

DT = 0.01  # s; the tolerance on interpolated crossing times is one sample period


def _second_order(zeta: float, *, wn: float = 1.0, t_end: float = 40.0):
    t = np.arange(int(round(t_end / DT)) + 1) * DT
    _, y = ct.step_response(ct.tf([wn**2], [1.0, 2.0 * zeta * wn, wn**2]), T=t)
    return t, y


def _embed(t_resp, y_resp, *, y0: float, dy: float, t_step: float):
    """A record that holds y0, then at t_step follows y0 + dy * response(t - t_step)."""
    k0 = int(round(t_step / DT))
    t = np.arange(k0 + t_resp.size) * DT
    y = np.full(t.size, y0)
    y[k0:] = y0 + dy * y_resp
    return t, y, k0


def _assert_matches_step_info(m, t, y, k0, y0, change):
    """Our metrics on the raw record against step_info on the change from the step."""
    t_step = t[k0]
    si = ct.step_info(y[k0:] - y0, T=t[k0:] - t_step, yfinal=change)
    # Crossings are interpolated here and sampled there: within one sample period.
    np.testing.assert_allclose(m.rise_time_s, si["RiseTime"], atol=DT)
    np.testing.assert_allclose(m.settling_time_s, si["SettlingTime"], atol=DT)
    # Not settled in one is not settled in the other (assert_allclose equates NaNs).
    assert math.isnan(m.settling_time_s) or m.settling_time_s <= si["SettlingTime"] + 1e-12
    # Overshoot, undershoot and the peak are sample maxima in both: equal to rounding.
    np.testing.assert_allclose(m.overshoot_pct, si["Overshoot"], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(m.undershoot_pct, si["Undershoot"], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(m.peak_time_s, si["PeakTime"], atol=1e-12)
    np.testing.assert_allclose(abs(m.peak_change), si["Peak"], rtol=1e-12)


@pytest.mark.parametrize("zeta", [0.1, 0.3, 0.5, 0.7, 1.0, 2.0])
def test_unit_steps_agree_with_step_info(zeta):
    t, y = _second_order(zeta, t_end=80.0 if zeta < 0.2 else 40.0)
    m = step_metrics(t, y, t_step_s=0.0, y_target=1.0)
    _assert_matches_step_info(m, t, y, 0, 0.0, 1.0)
    assert np.isfinite(m.settling_time_s)


@pytest.mark.parametrize("zeta", [0.3, 0.6])
def test_underdamped_overshoot_and_peak_time_match_theory(zeta):
    t, y = _second_order(zeta)
    m = step_metrics(t, y, t_step_s=0.0, y_target=1.0)
    wd = math.sqrt(1.0 - zeta**2)
    # Mp = exp(-pi zeta / sqrt(1 - zeta^2)), tp = pi / wd; sampled peak: within one sample.
    np.testing.assert_allclose(m.overshoot_pct, 100 * math.exp(-math.pi * zeta / wd), rtol=1e-4)
    np.testing.assert_allclose(m.peak_time_s, math.pi / wd, atol=DT)


def test_negative_step_from_nonzero_value_at_t_gt_0_agrees_with_step_info():
    # A -100 ft altitude step from 5000 ft at t = 5 s, through an underdamped response.
    tr, yr = _second_order(0.4, wn=0.8)
    t, y, k0 = _embed(tr, yr, y0=5000.0, dy=-100.0, t_step=5.0)
    m = step_metrics(t, y, t_step_s=5.0, y_target=4900.0)
    _assert_matches_step_info(m, t, y, k0, 5000.0, -100.0)
    assert m.peak_change < -100.0
    assert m.overshoot_pct > 10.0
    assert m.y_before == 5000.0
    np.testing.assert_allclose(m.steady_state_error, 0.0, atol=1e-3)  # ft


def test_positive_step_from_nonzero_value_with_offset_final_value():
    # 180 -> 190 ft/s at t = 3 s, settling 0.5 ft/s short: FINAL basis is step_info on
    # the measured change, TARGET basis is step_info with yfinal = the commanded change.
    tr, yr = _second_order(0.5)
    t, y, k0 = _embed(tr, yr, y0=180.0, dy=9.5, t_step=3.0)
    fin = step_metrics(t, y, t_step_s=3.0, y_target=190.0, basis=StepBasis.FINAL)
    _assert_matches_step_info(fin, t, y, k0, 180.0, fin.y_final - 180.0)
    tgt = step_metrics(t, y, t_step_s=3.0, y_target=190.0)
    _assert_matches_step_info(tgt, t, y, k0, 180.0, 10.0)
    np.testing.assert_allclose(tgt.steady_state_error, 0.5, atol=1e-4)  # ft/s
    # 5 % short of the target: it never enters the 2 % band around it.
    assert math.isnan(tgt.settling_time_s)
    assert tgt.overshoot_pct < fin.overshoot_pct


def test_non_minimum_phase_undershoot_agrees_with_step_info():
    # (-s + 1) / (s^2 + s + 1), step_info's own docstring example.
    t = np.arange(2001) * DT
    _, y = ct.step_response(ct.tf([-1.0, 1.0], [1.0, 1.0, 1.0]), T=t)
    m = step_metrics(t, y, t_step_s=0.0, y_target=1.0)
    _assert_matches_step_info(m, t, y, 0, 0.0, 1.0)
    assert m.undershoot_pct > 20.0


def test_first_order_rise_and_settling_times_by_hand():
    tau = 2.0
    t = np.arange(4001) * DT
    y = 1.0 - np.exp(-t / tau)
    m = step_metrics(t, y, t_step_s=0.0, y_target=1.0)
    # Rise 10-90 %: tau ln 9; settling into 2 %: tau ln 50. Linear interpolation of the
    # exponential errs by O(dt^2 / tau) = 1e-5 s here.
    np.testing.assert_allclose(m.rise_time_s, tau * math.log(9.0), atol=1e-4)
    np.testing.assert_allclose(m.settling_time_s, tau * math.log(50.0), atol=1e-4)
    assert m.overshoot_pct == 0.0


def test_iae_itae_of_a_first_order_response_by_hand():
    tau, dy, t_end = 1.5, -100.0, 20.0
    t = np.arange(int(t_end / DT) + 1) * DT
    y = 5000.0 + dy * (1.0 - np.exp(-t / tau))
    m = step_metrics(t, y, t_step_s=0.0, y_target=5000.0 + dy, y_before=5000.0)
    a = math.exp(-t_end / tau)
    # |e| = |dy| exp(-t/tau): IAE = |dy| tau (1 - a); ITAE = |dy| tau^2 (1 - a (1 + T/tau)).
    # The trapezoid rule errs by O(dt^2 / tau^2) relative.
    np.testing.assert_allclose(m.iae, 100.0 * tau * (1 - a), rtol=1e-4)
    np.testing.assert_allclose(m.itae, 100.0 * tau**2 * (1 - a * (1 + t_end / tau)), rtol=1e-4)


def test_iae_itae_are_measured_from_the_step_time():
    # A signal that never moves: e = 10 from t_step = 2 s to 12 s. Linear integrands, so the
    # trapezoid rule is exact: IAE = 10 * 10, ITAE = 10 * 10^2 / 2.
    t = np.arange(1201) * DT
    y = np.full(t.size, 3.0)
    m = step_metrics(t, y, t_step_s=2.0, y_target=13.0)
    np.testing.assert_allclose(m.iae, 100.0, rtol=1e-12)
    np.testing.assert_allclose(m.itae, 500.0, rtol=1e-12)
    assert math.isnan(m.rise_time_s) and math.isnan(m.settling_time_s)
    np.testing.assert_allclose(m.steady_state_error, 10.0)


def test_unreached_values_are_nan_and_none_in_json():
    # Rises only to 50 % of the target: no 90 % crossing, never settles.
    t = np.arange(1001) * DT
    y = 0.5 * (1.0 - np.exp(-t))
    m = step_metrics(t, y, t_step_s=0.0, y_target=1.0)
    assert math.isnan(m.rise_time_s)
    assert math.isnan(m.settling_time_s)
    d = m.to_dict()
    assert d["rise_time_s"] is None and d["settling_time_s"] is None
    json.dumps(d, allow_nan=False)


def test_undamped_oscillation_never_settles():
    t, y = _second_order(0.0, t_end=30.0)
    m = step_metrics(t, y, t_step_s=0.0, y_target=1.0)
    assert np.isfinite(m.rise_time_s)
    assert math.isnan(m.settling_time_s)
    np.testing.assert_allclose(m.overshoot_pct, 100.0, rtol=1e-3)


def test_final_value_is_the_mean_over_the_last_window():
    t = np.arange(1001) * DT  # 0 .. 10 s
    y = np.where(t < 8.0, 0.0, 1.0)  # the last 2 s (201 samples) are 1, the rest 0
    m = step_metrics(t, y, t_step_s=0.0, y_target=1.0, final_window_s=2.0)
    np.testing.assert_allclose(m.y_final, 1.0)
    m = step_metrics(t, y, t_step_s=0.0, y_target=1.0, final_window_s=4.0)
    np.testing.assert_allclose(m.y_final, 201 / 401)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"t_step_s": 10.0, "y_target": 1.0}, r"t_step_s = 10.0 s is outside the record"),
        ({"t_step_s": 0.0, "y_target": 0.0}, r"the target change is 0.0 .* non-zero"),
        ({"t_step_s": 0.0, "y_target": 1.0, "settling_band": 0.0}, r"settling_band = 0.0"),
        ({"t_step_s": 0.0, "y_target": 1.0, "rise": (0.9, 0.1)}, r"rise = \(0.9, 0.1\)"),
        ({"t_step_s": 0.0, "y_target": 1.0, "final_window_s": -1.0}, r"final_window_s = -1.0"),
        ({"t_step_s": 0.0, "y_target": 1.0, "basis": "final"}, r"basis = 'final'"),
    ],
)
def test_bad_options_raise_config_error(kwargs, match):
    t = np.arange(1001) * DT
    with pytest.raises(ConfigError, match=match):
        step_metrics(t, np.zeros_like(t), **kwargs)


def test_bad_series_raise_log_error():
    t = np.arange(11) * 0.1
    with pytest.raises(LogError, match=r"same length; found 11 and 10"):
        step_metrics(t, np.zeros(10), t_step_s=0.0, y_target=1.0)
    y = np.zeros(11)
    y[4] = np.nan
    with pytest.raises(LogError, match=r"1 non-finite samples \(first at t = 0.4 s\)"):
        step_metrics(t, y, t_step_s=0.0, y_target=1.0)
    t2 = t.copy()
    t2[5] = t2[4]
    with pytest.raises(LogError, match=r"strictly increasing; t_s\[5\] = 0.4 s"):
        step_metrics(t2, np.zeros(11), t_step_s=0.0, y_target=1.0)
    with pytest.raises(LogError, match=r"1-D arrays"):
        step_metrics(t, np.zeros((11, 1)), t_step_s=0.0, y_target=1.0)


def test_hold_metrics_by_hand():
    t = np.arange(2001) * DT  # 0 .. 20 s
    # A bump of 30 ft from 5 s that decays: max deviation 30 ft at t = 5 s.
    y = 5000.0 + np.where(t >= 5.0, 30.0 * np.exp(-(t - 5.0)), 0.0)
    h = hold_metrics(t, y, reference=5000.0, t_from_s=5.0)
    np.testing.assert_allclose(h.max_abs_deviation, 30.0)
    np.testing.assert_allclose(h.iae, 30.0 * (1 - math.exp(-15.0)), rtol=1e-4)
    np.testing.assert_allclose(h.steady_state_error, 0.0, atol=1e-4)
    np.testing.assert_allclose(max_abs_deviation(t, y), 30.0)  # reference = y[0]
    np.testing.assert_allclose(max_abs_deviation(t, y, reference=5010.0), 20.0)


def test_effort_by_hand():
    t = np.arange(1001) * DT  # 0 .. 10 s, 5 periods of 2 s
    A = 0.2
    u = 0.5 + A * np.sin(np.pi * t)
    # Total variation of A sin over a period is 4 A; RMS about trim A / sqrt(2).
    np.testing.assert_allclose(total_variation(u), 5 * 4 * A, rtol=1e-4)
    np.testing.assert_allclose(rms_deviation(t, u, u_trim=0.5), A / math.sqrt(2), rtol=1e-4)
    # Clipped to 0.6: saturated while sin(pi t) >= 0.5, a third of each period;
    # zero-order hold counts whole samples, so within one sample per period.
    uc = np.clip(u, 0.0, 0.6)
    np.testing.assert_allclose(
        time_in_saturation(t, uc, u_min=0.0, u_max=0.6), 5 * 2.0 / 3.0, atol=5 * DT
    )
    e = effort_metrics(t, uc, u_min=0.0, u_max=0.6, u_trim=0.5)
    assert e.saturation_time_s == time_in_saturation(t, uc, u_min=0.0, u_max=0.6)
    with pytest.raises(ConfigError, match=r"command limits \(1.0, 0.0\)"):
        time_in_saturation(t, u, u_min=1.0, u_max=0.0)


def test_saturation_time_is_exact_on_a_ramp():
    t = np.arange(101) * 0.1  # 0 .. 10 s
    u = np.clip(t / 7.0, -1.0, 1.0)  # reaches the upper limit 1.0 at t = 7 s
    np.testing.assert_allclose(time_in_saturation(t, u, u_min=-1.0, u_max=1.0), 3.0, atol=1e-12)


def _frames(*, h_step: float = 100.0, t_end: float = 40.0):
    t = np.arange(int(t_end / DT) + 1) * DT
    tr, yr = _second_order(0.6, wn=0.5, t_end=t_end - 5.0)
    _, h, k0 = _embed(tr, yr, y0=5000.0, dy=h_step, t_step=5.0)
    h_ref = np.where(t >= 5.0, 5000.0 + h_step, 5000.0)
    vt = 180.0 - 3.0 * np.exp(-((t - 10.0) ** 2))
    return {
        "t_s": t,
        "h_ft": h,
        "h_ref_ft": h_ref,
        "vt_fps": vt,
        "vt_ref_fps": np.full(t.size, 180.0),
        "elevator": np.clip(0.5 * np.gradient(h, t) / 100.0, -0.02, 0.02),
        "throttle": np.full(t.size, 0.6),
    }


def test_run_metrics_steps_one_signal_and_holds_the_other():
    f = _frames()
    rm = run_metrics(f, commands={"elevator": (-0.02, 0.02), "throttle": (0.0, 1.0)})
    h = rm.signals["h_ft"]
    direct = step_metrics(f["t_s"], f["h_ft"], t_step_s=5.0, y_target=5100.0)
    assert h.stepped and h.t_step_s == 5.0
    for k in ("rise_time_s", "settling_time_s", "overshoot_pct", "peak_time_s", "iae", "itae"):
        np.testing.assert_allclose(getattr(h, k), getattr(direct, k), rtol=1e-12)
    assert math.isnan(h.max_abs_deviation)
    v = rm.signals["vt_fps"]
    assert not v.stepped and v.t_step_s == 5.0  # held signals are measured from the step
    np.testing.assert_allclose(v.max_abs_deviation, 3.0, rtol=1e-9)
    assert math.isnan(v.rise_time_s)
    assert rm.effort["throttle"].total_variation == 0.0
    assert rm.effort["elevator"].saturation_time_s > 0.0

    d = rm.to_dict()
    assert set(d) == {"h_ft", "vt_fps", "effort", "segments"}
    # One segment, the altitude step, and its figures are the whole-run ones.
    assert [(g["signal"], g["t_s"], g["change"]) for g in d["segments"]] == [("h_ft", 5.0, 100.0)]
    assert d["segments"][0]["metrics"] == d["h_ft"]
    assert tuple(d["h_ft"]) == SIGNAL_METRIC_KEYS
    assert d["h_ft"]["max_abs_deviation"] is None
    assert d["vt_fps"]["rise_time_s"] is None
    assert json.loads(json.dumps(d, allow_nan=False)) == d


def test_run_metrics_negative_step_and_missing_field():
    f = _frames(h_step=-100.0)
    rm = run_metrics(f)
    assert rm.signals["h_ft"].overshoot_pct > 0.0
    np.testing.assert_allclose(rm.signals["h_ft"].steady_state_error, 0.0, atol=0.05)
    del f["vt_ref_fps"]
    with pytest.raises(LogError, match=r"frames have no field 'vt_ref_fps'"):
        run_metrics(f)


def test_run_metrics_schedule_integrates_the_tracking_error():
    f = _frames()
    t = f["t_s"]
    # A ramp reference 5000 -> 5100 over 5-15 s and a response that lags it by 1 s.
    f["h_ref_ft"] = 5000.0 + 10.0 * np.clip(t - 5.0, 0.0, 10.0)
    f["h_ft"] = 5000.0 + 10.0 * np.clip(t - 6.0, 0.0, 10.0)
    rm = run_metrics(f)
    # |r - y| = 10 ft for 9 s, ramps in and out over 1 s each: 10 * 10 ft s.
    np.testing.assert_allclose(rm.signals["h_ft"].iae, 100.0, rtol=1e-3)


def test_run_metrics_doublet_measures_the_first_step_up_to_the_second():
    f = _frames()
    t = f["t_s"]
    # 5000 -> 5100 ft at 5 s, back to 5000 ft at 30 s.
    f["h_ref_ft"] = np.where((t >= 5.0) & (t < 30.0), 5100.0, 5000.0)
    k_end = int(np.searchsorted(t, 30.0))
    rm = run_metrics(f)
    direct = step_metrics(t[:k_end], f["h_ft"][:k_end], t_step_s=5.0, y_target=5100.0)
    for k in ("rise_time_s", "settling_time_s", "overshoot_pct", "steady_state_error", "iae"):
        np.testing.assert_allclose(getattr(rm.signals["h_ft"], k), getattr(direct, k), rtol=1e-12)
    assert np.isfinite(rm.signals["h_ft"].settling_time_s)


def test_table_single_and_side_by_side():
    a = run_metrics(_frames(), commands={"throttle": (0.0, 1.0)})
    b = run_metrics(_frames(h_step=50.0))
    one = format_metrics_table(a)
    lines = one.splitlines()
    assert len({len(s) for s in lines}) == 1  # fixed width
    assert "rise time [s]" in one and "steady-state error [ft]" in one
    assert "IAE [(ft/s)*s]" in one and "ITAE [ft*s^2]" in one and "overshoot [%]" in one
    assert "time saturated [s]" in one
    two = format_metrics_table({"LQR + fuzzy-PID": a, "fuzzy-PID": b})
    header = two.splitlines()[0]
    assert re.split(r"\s{2,}", header) == ["signal", "metric", "LQR + fuzzy-PID", "fuzzy-PID"]
    row = next(s for s in two.splitlines() if "rise time" in s and s.startswith("h_ft"))
    assert row.split()[-2] == f"{a.signals['h_ft'].rise_time_s:.4g}"
    assert row.split()[-1] == f"{b.signals['h_ft'].rise_time_s:.4g}"
    # b has no throttle effort: shown as "-".
    sat = next(s for s in two.splitlines() if "time saturated" in s)
    assert sat.split()[-1] == "-"
    with pytest.raises(ConfigError, match=r"at least one run"):
        format_metrics_table({})
    assert isinstance(a, RunMetrics)


def test_to_dict_maps_every_non_finite_float_to_none():
    # JSON has no NaN or infinity: +/-inf must become None as NaN does, so that
    # json.dumps(..., allow_nan=False) (strict JSON) never fails on a metric record.
    e = EffortMetrics(total_variation=math.inf, rms_deviation=-math.inf,
                      saturation_time_s=math.nan, u_trim=0.25)
    assert e.to_dict() == {"total_variation": None, "rms_deviation": None,
                           "saturation_time_s": None, "u_trim": 0.25}
    s = SignalMetrics(stepped=True, t_step_s=5.0, rise_time_s=math.inf, iae=-math.inf)
    d = s.to_dict()
    assert d["rise_time_s"] is None and d["iae"] is None
    json.dumps(RunMetrics(signals={"h_ft": s}, effort={"throttle": e}).to_dict(), allow_nan=False)


# --------------------------------------------------------------------------- issue 9


def _handling_frames():
    t = np.arange(2001) * DT  # 0 .. 20 s
    de = np.clip(0.2 * (t - 5.0), 0.0, 0.2)  # 0.2 /s from 5 s to 6 s
    th = np.where(t >= 8.0, 0.7, 0.6)  # a 0.1 jump in one frame: 0.1 / DT = 10 /s
    return {
        "t_s": t,
        # Peaks on samples: 1.8 g at 3 s, 0.7 g at 12 s (the other bump's tail is e^-81).
        "nz_g": 1.0 + 0.8 * np.exp(-((t - 3.0) ** 2)) - 0.3 * np.exp(-((t - 12.0) ** 2)),
        "q_rad_s": -0.1 * np.exp(-((t - 5.0) ** 2)),
        "hdot_fps": -8.0 * np.exp(-((t - 4.0) ** 2)),
        "elevator": de,
        "throttle": th,
        "h_ft": np.full(t.size, 5000.0),
        "h_ref_ft": np.full(t.size, 5000.0),
        "vt_fps": np.full(t.size, 170.0),
        "vt_ref_fps": np.full(t.size, 170.0),
    }


def test_handling_metrics_by_hand():
    hm = handling_metrics(_handling_frames())
    np.testing.assert_allclose(hm.nz_max_g, 1.8, rtol=1e-12)
    np.testing.assert_allclose(hm.nz_min_g, 0.7, rtol=1e-12)
    np.testing.assert_allclose(hm.dnz_max_g, 0.8, rtol=1e-12)
    np.testing.assert_allclose(hm.q_max_deg_s, 0.1 * 180.0 / math.pi, rtol=1e-12)
    np.testing.assert_allclose(hm.hdot_max_fpm, 8.0 * 60.0, rtol=1e-12)
    # First differences of a linear ramp and of a one-frame jump: exact up to rounding.
    np.testing.assert_allclose(hm.elevator_rate_max_per_s, 0.2, rtol=1e-9)
    np.testing.assert_allclose(hm.throttle_rate_max_per_s, 0.1 / DT, rtol=1e-9)


def test_handling_needs_every_column_and_finite_values():
    f = _handling_frames()
    del f["q_rad_s"]
    with pytest.raises(LogError, match=r"frames have no field 'q_rad_s'"):
        handling_metrics(f)
    f = _handling_frames()
    f["nz_g"][7] = np.nan
    with pytest.raises(LogError, match=r"nz_g has 1 non-finite samples \(first at t = 0.07 s\)"):
        handling_metrics(f)


def test_run_metrics_handling_only_with_the_columns():
    f = _handling_frames()
    rm = run_metrics(f)
    assert rm.handling == handling_metrics(f)
    d = rm.to_dict()
    assert d["handling"] == rm.handling.to_dict()
    assert d["handling"]["nz_max_g"] == pytest.approx(1.8, rel=1e-12)
    json.dumps(d, allow_nan=False)
    # A log from before nz_g / hdot_fps were logged still gives its metrics.
    for old in ("nz_g", "hdot_fps"):
        g = _handling_frames()
        del g[old]
        rm = run_metrics(g)
        assert rm.handling is None and "handling" not in rm.to_dict()


def test_envelope_flown_by_hand():
    t = np.arange(2001) * DT
    f = {
        "t_s": t,
        "phi_rad": -math.radians(25.0) * np.exp(-((t - 8.0) ** 2)),
        "nz_g": 1.0 + 0.4 * np.exp(-((t - 3.0) ** 2)) - 0.2 * np.exp(-((t - 12.0) ** 2)),
        # +10 deg at 9 s and -11 deg at 15 s: the largest alpha is +10 deg, not |alpha|.
        "alpha_rad": np.radians(4.0 + 6.0 * np.exp(-((t - 9.0) ** 2))
                                - 15.0 * np.exp(-((t - 15.0) ** 2))),
        "vc_kts": 100.0 + 5.0 * np.sin(2.0 * np.pi * t / 8.0),  # 105 at 2 s, 95 at 6 s
    }
    e = envelope_flown(f)
    np.testing.assert_allclose(e.bank_max_deg, 25.0, rtol=1e-12)
    np.testing.assert_allclose(e.nz_max_g, 1.4, rtol=1e-12)
    np.testing.assert_allclose(e.nz_min_g, 0.8, rtol=1e-12)
    np.testing.assert_allclose(e.alpha_max_deg, 10.0, rtol=1e-6)  # exp(-36) of the other
    np.testing.assert_allclose(e.vc_min_kts, 95.0, rtol=1e-12)
    np.testing.assert_allclose(e.vc_max_kts, 105.0, rtol=1e-12)
    del f["vc_kts"]
    e = envelope_flown(f)
    assert math.isnan(e.vc_min_kts) and math.isnan(e.vc_max_kts)
    d = e.to_dict()
    assert d["vc_min_kts"] is None and d["vc_max_kts"] is None
    assert d["bank_max_deg"] == pytest.approx(25.0, rel=1e-12)
    json.dumps(d, allow_nan=False)
    del f["alpha_rad"]
    with pytest.raises(LogError, match=r"frames have no field 'alpha_rad'"):
        envelope_flown(f)


def _warning_frames():
    t = np.arange(6001) * DT  # 0 .. 60 s
    de = np.zeros(t.size)
    de[(t >= 10.0 - 1e-9) & (t < 14.5 - 1e-9)] = 0.3  # upper limit, 10 .. 14.5 s: 4.5 s
    de[(t >= 20.0 - 1e-9) & (t < 21.0 - 1e-9)] = -0.3  # lower limit for 1 s: no warning
    de[(t >= 25.0 - 1e-9) & (t < 29.0 - 1e-9)] = 0.3 - SATURATION_TOL / 10  # at it, within tol
    de[(t >= 35.0 - 1e-9) & (t < 45.0 - 1e-9)] = 0.3 - 1e-6  # just short of it: not at it
    th = np.full(t.size, 0.6)
    th[t >= 55.0 - 1e-9] = 1.0  # upper limit to the end of the record: 5 s
    phi_deg = 20.0 * np.exp(-((t - 20.0) ** 2) / 2.0) - 15.0 * np.exp(-((t - 40.0) ** 2) / 2.0)
    return {"t_s": t, "elevator": de, "throttle": th, "phi_rad": np.radians(phi_deg)}


LIMITS = {"elevator": (-0.3, 0.3), "throttle": (0.0, 1.0)}


def test_flight_warnings_saturation_and_bank():
    f = _warning_frames()
    w = flight_warnings(f, commands=LIMITS, saturation_warn_s=3.0)
    assert all(isinstance(x, FlightWarning) for x in w)
    assert [x.kind for x in w] == ["saturation", "bank", "saturation", "bank", "saturation"]
    sat = [x for x in w if x.kind == "saturation"]
    # Warned saturation_warn_s after each stretch began: 10 + 3, 25 + 3, 55 + 3 s.
    np.testing.assert_allclose([x.t_s for x in sat], [13.0, 28.0, 58.0], atol=1e-9)
    assert sat[0].detail.startswith("elevator at its upper limit 0.3 for 4.5 s from t = 10.000 s")
    assert sat[1].detail.startswith("elevator at its upper limit 0.3 for 4 s from t = 25.000 s")
    assert sat[2].detail.startswith("throttle at its upper limit 1 for 5 s from t = 55.000 s")
    # The same tolerance and hold as time_in_saturation, which counts the three elevator
    # stretches, warned or not: 4.5 s, the 1 s at the lower limit, 4 s within the tolerance.
    total = time_in_saturation(f["t_s"], f["elevator"], u_min=-0.3, u_max=0.3)
    np.testing.assert_allclose(total, 4.5 + 1.0 + 4.0, atol=1e-9)

    bank = [x for x in w if x.kind == "bank"]
    # |phi| > 10 deg where 20 exp(-x^2 / 2) > 10, |x| < sqrt(2 ln 2) = 1.1774 s: first
    # frame at 18.83 s; 15 exp(-x^2 / 2) > 10, |x| < sqrt(2 ln 1.5) = 0.9005 s: 39.10 s.
    np.testing.assert_allclose([x.t_s for x in bank], [18.83, 39.10], atol=1e-9)
    assert bank[0].detail == "bank up to 20 deg from t = 18.830 s to 21.170 s (warn above 10 deg)"
    assert bank[1].detail.startswith("bank up to 15 deg from t = 39.100 s to 40.900 s")

    # Deterministic, and no bank warnings when the wings were not held (no phi needed).
    assert flight_warnings(f, commands=LIMITS, saturation_warn_s=3.0) == w
    del f["phi_rad"]
    w2 = flight_warnings(f, commands=LIMITS, saturation_warn_s=3.0, lateral_hold=False)
    assert w2 == tuple(sat)
    # A longer allowance keeps only the 5 s throttle stretch; a wider bank limit, none.
    f = _warning_frames()
    w3 = flight_warnings(f, commands=LIMITS, saturation_warn_s=4.75, bank_warn_deg=25.0)
    assert [(x.kind, x.t_s) for x in w3] == [("saturation", pytest.approx(59.75))]


def test_flight_warnings_on_a_long_record():
    # 250,000 frames (35 min at 120 Hz) of a command chattering on and off its upper
    # limit: 1,000 warned stretches of 0.5 s and 1,000 of 10 frames that are not warned.
    n = 250_000
    t = np.arange(n) / 120.0
    u = np.full(n, 0.5)
    period = n // 1000
    k = np.arange(n) % period
    u[k < 60] = 1.0  # 60 frames = 0.5 s at the limit
    u[(k >= 100) & (k < 110)] = 1.0  # 10 frames: not long enough
    w = flight_warnings({"t_s": t, "throttle": u}, commands={"throttle": (0.0, 1.0)},
                        saturation_warn_s=0.25, lateral_hold=False)
    assert len(w) == 1000
    np.testing.assert_allclose([x.t_s for x in w], t[::period] + 0.25, atol=1e-9)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"saturation_warn_s": 0.0}, r"saturation_warn_s = 0.0; expected a positive"),
        ({"saturation_warn_s": 1.0, "bank_warn_deg": -5.0}, r"bank_warn_deg = -5.0"),
        ({"saturation_warn_s": 1.0, "commands": {"throttle": (1.0, 0.0)}},
         r"command limits of 'throttle' \(1.0, 0.0\)"),
    ],
)
def test_flight_warnings_bad_options(kwargs, match):
    kwargs = {"commands": LIMITS, **kwargs}
    with pytest.raises(ConfigError, match=match):
        flight_warnings(_warning_frames(), **kwargs)


def test_the_one_pass_scans_find_what_numpy_finds():
    """`_runs` and `_above_steps` (compiled loops, issue 14) against the numpy expressions
    they replace, on random masks and references with their edge cases."""
    from autopilot import metrics as m

    rng = np.random.default_rng(5)
    masks = [np.zeros(0, bool), np.zeros(5, bool), np.ones(5, bool), np.array([True]),
             *(rng.random(n) < p for n in (2, 7, 300) for p in (0.1, 0.5, 0.9))]
    for mask in masks:
        d = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
        a, b = m._runs(mask)
        assert np.array_equal(a, np.flatnonzero(d == 1))
        assert np.array_equal(b, np.flatnonzero(d == -1) - 1)
    for r in [np.zeros(1), np.full(9, 3.0), np.repeat(rng.normal(0, 100, 12), 20),
              np.cumsum(rng.normal(0, 1e-8, 500)), rng.normal(0, 1, 50)]:
        tol = m._ref_tol(r)
        assert np.array_equal(m._change_indices(r), np.flatnonzero(np.abs(np.diff(r)) > tol) + 1)
    t = np.arange(6) * 0.1
    for bad in (np.array([0, 1, 2, np.nan, 4, 5.0]), np.array([0, 1, np.inf, 3, 4, 5.0])):
        assert not m._finite_increasing(t, bad) and not m._finite_increasing(bad * 0.1, t)
    assert m._finite_increasing(t, t) and not m._finite_increasing(t[::-1].copy(), t)
