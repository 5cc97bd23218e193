"""Metrics per reference segment (issue 12): each change measured up to the next change of any."""

import json
import math

import control as ct
import numpy as np
import pytest

from autopilot.metrics import SegmentMetrics, run_metrics, step_metrics
from tests.test_metrics import DT, _second_order

TAU_H = 2.0  # s, altitude response time constant
TAU_V = 3.0  # s, airspeed response time constant


def _first_order(t, *, t_step, y0, dy, tau):
    """y0, then y0 + dy (1 - exp(-(t - t_step) / tau)) from t_step on."""
    x = np.clip(t - t_step, 0.0, None)
    return y0 + dy * np.where(t >= t_step, 1.0 - np.exp(-x / tau), 0.0)


def _two_steps(*, t_end=80.0, bump_ft=10.0):
    """+100 ft at 5 s, +15 ft/s at 40 s, as the paper's controller_comparison scenario.

    The airspeed step disturbs the altitude: a bump of bump_ft from 40 s that decays with
    a 2 s time constant, far outside the 2 ft band of the altitude step. The airspeed dips
    by 2 ft/s around 10 s while the altitude climbs.
    """
    t = np.arange(int(round(t_end / DT)) + 1) * DT
    h = _first_order(t, t_step=5.0, y0=5000.0, dy=100.0, tau=TAU_H)
    h = h + np.where(t >= 40.0, bump_ft * (t - 40.0) / 2.0 * np.exp(1.0 - (t - 40.0) / 2.0), 0.0)
    vt = _first_order(t, t_step=40.0, y0=170.0, dy=15.0, tau=TAU_V)
    vt = vt - 2.0 * np.exp(-((t - 10.0) ** 2))
    return {
        "t_s": t,
        "h_ft": h,
        "h_ref_ft": np.where(t >= 5.0, 5100.0, 5000.0),
        "vt_fps": vt,
        "vt_ref_fps": np.where(t >= 40.0, 185.0, 170.0),
    }


def test_first_segment_settles_as_the_same_step_alone():
    f = _two_steps()
    t = f["t_s"]
    rm = run_metrics(f)
    assert [(g.signal, g.t_s, g.change) for g in rm.segments] == [
        ("h_ft", 5.0, 100.0), ("vt_fps", 40.0, 15.0)]
    h_seg, v_seg = rm.segments
    np.testing.assert_allclose(h_seg.t_end_s, 40.0 - DT, atol=1e-12)
    np.testing.assert_allclose(v_seg.t_end_s, t[-1], atol=1e-12)
    # First order: settling into the 2 % band at tau ln 50, rise 10-90 % tau ln 9;
    # interpolating the exponential errs by O(dt^2 / tau).
    np.testing.assert_allclose(h_seg.metrics.settling_time_s, TAU_H * math.log(50.0), atol=1e-4)
    np.testing.assert_allclose(h_seg.metrics.rise_time_s, TAU_H * math.log(9.0), atol=1e-4)
    np.testing.assert_allclose(v_seg.metrics.settling_time_s, TAU_V * math.log(50.0), atol=1e-4)

    # The same altitude step alone (no airspeed step, no bump): the same settling, to the bit
    # of the same samples' arithmetic.
    alone = _two_steps(bump_ft=0.0)
    alone["vt_ref_fps"] = np.full(t.size, 170.0)
    alone["vt_fps"] = np.full(t.size, 170.0)
    single = run_metrics(alone)
    assert len(single.segments) == 1
    assert single.signals["h_ft"].settling_time_s == h_seg.metrics.settling_time_s
    # The whole-run altitude figures are the first segment's (the issue-12 fix) ...
    assert rm.signals["h_ft"] == h_seg.metrics
    assert rm.signals["vt_fps"] == v_seg.metrics
    # ... where measuring to the end of the record, as before, is polluted by the bump.
    polluted = step_metrics(t, f["h_ft"], t_step_s=5.0, y_target=5100.0)
    assert polluted.settling_time_s > 35.0


def test_held_signal_deviation_over_each_segment():
    f = _two_steps()
    h_seg, v_seg = run_metrics(f).segments
    # The airspeed dip of 2 ft/s at 10 s is inside the altitude segment; the altitude bump
    # peaks at bump_ft at 42 s (x e^(1 - x) is 1 at x = 1), inside the airspeed segment,
    # where the remaining altitude step error is 100 exp(-35 / 2) ft, 3e-6 ft.
    np.testing.assert_allclose(h_seg.held_max_abs_deviation["vt_fps"], 2.0, rtol=1e-9)
    np.testing.assert_allclose(v_seg.held_max_abs_deviation["h_ft"], 10.0, atol=1e-5)
    assert set(h_seg.held_max_abs_deviation) == {"vt_fps"}


def test_segment_step_metrics_agree_with_step_info():
    # Underdamped altitude step at 5 s, airspeed step at 40 s that disturbs nothing; then a
    # second altitude step back down at 60 s. step_info on each window is the oracle.
    t_end = 90.0
    t = np.arange(int(round(t_end / DT)) + 1) * DT
    tr, yr = _second_order(0.4, wn=0.6, t_end=t_end)
    up = np.where(t >= 5.0, np.interp(t - 5.0, tr, yr), 0.0)
    down = np.where(t >= 60.0, np.interp(t - 60.0, tr, yr), 0.0)
    h = 5000.0 + 100.0 * up - 100.0 * down
    f = {
        "t_s": t, "h_ft": h,
        "h_ref_ft": np.where((t >= 5.0) & (t < 60.0), 5100.0, 5000.0),
        "vt_fps": _first_order(t, t_step=40.0, y0=170.0, dy=15.0, tau=TAU_V),
        "vt_ref_fps": np.where(t >= 40.0, 185.0, 170.0),
    }
    rm = run_metrics(f)
    assert [(g.signal, g.t_s, g.change) for g in rm.segments] == [
        ("h_ft", 5.0, 100.0), ("vt_fps", 40.0, 15.0), ("h_ft", 60.0, -100.0)]
    for g, (k, k_end) in zip(rm.segments, [(500, 4000), (4000, 6000), (6000, t.size)]):
        y, r = f[g.signal], f[{"h_ft": "h_ref_ft", "vt_fps": "vt_ref_fps"}[g.signal]]
        # The change is read from y0 = y[k - 1], which the first step left 3.5e-6 ft off 5100 ft.
        si = ct.step_info(y[k:k_end] - y[k - 1], T=t[k:k_end] - t[k],
                          yfinal=r[k_end - 1] - y[k - 1])
        # As in test_metrics: crossings within one sample, sample maxima to rounding.
        np.testing.assert_allclose(g.metrics.rise_time_s, si["RiseTime"], atol=DT)
        np.testing.assert_allclose(g.metrics.settling_time_s, si["SettlingTime"], atol=DT)
        assert g.metrics.settling_time_s <= si["SettlingTime"] + 1e-12
        np.testing.assert_allclose(g.metrics.overshoot_pct, si["Overshoot"], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(g.metrics.peak_time_s, si["PeakTime"], atol=1e-12)
        assert np.isfinite(g.metrics.settling_time_s)
    assert rm.segments[0].metrics.overshoot_pct > 20.0
    np.testing.assert_allclose(rm.segments[2].metrics.overshoot_pct,
                               rm.segments[0].metrics.overshoot_pct, rtol=1e-6)


def test_a_ramp_is_one_segment_and_integrates_the_tracking_error():
    f = _two_steps()
    t = f["t_s"]
    # 5000 -> 5100 ft over 5-15 s, followed 1 s late by the altitude; airspeed step at 40 s.
    f["h_ref_ft"] = 5000.0 + 10.0 * np.clip(t - 5.0, 0.0, 10.0)
    f["h_ft"] = 5000.0 + 10.0 * np.clip(t - 6.0, 0.0, 10.0)
    rm = run_metrics(f)
    assert [g.signal for g in rm.segments] == ["h_ft", "vt_fps"]
    ramp = rm.segments[0]
    np.testing.assert_allclose(ramp.t_s, 5.0 + DT, atol=1e-12)  # first changed sample
    np.testing.assert_allclose(ramp.change, 100.0, rtol=1e-12)
    np.testing.assert_allclose(ramp.t_end_s, 40.0 - DT, atol=1e-12)
    # |r - y| = 10 ft for 9 s and ramps in and out over 1 s each: 10 * 10 ft s.
    np.testing.assert_allclose(ramp.metrics.iae, 100.0, rtol=1e-3)
    # The response reaches 5100 ft at 16 s, 11 s after the ramp's first sample at 5.01 s.
    np.testing.assert_allclose(ramp.metrics.settling_time_s, 16.0 - 0.02 * 100 / 10 - 5.01,
                               atol=1e-9)
    assert rm.signals["h_ft"] == ramp.metrics


def test_simultaneous_steps_each_run_to_the_end():
    f = _two_steps(bump_ft=0.0)
    t = f["t_s"]
    f["vt_ref_fps"] = np.where(t >= 5.0, 185.0, 170.0)
    f["vt_fps"] = _first_order(t, t_step=5.0, y0=170.0, dy=15.0, tau=TAU_V)
    rm = run_metrics(f)
    assert [(g.signal, g.t_s) for g in rm.segments] == [("h_ft", 5.0), ("vt_fps", 5.0)]
    for g, tau in zip(rm.segments, (TAU_H, TAU_V)):
        np.testing.assert_allclose(g.t_end_s, t[-1], atol=1e-12)
        np.testing.assert_allclose(g.metrics.settling_time_s, tau * math.log(50.0), atol=1e-4)


def test_a_window_too_short_to_read_keeps_the_old_whole_run_reading():
    # The airspeed steps 1 s after the altitude: the altitude segment (1 s) is measured as
    # it is, but the whole-run altitude figure cannot be read from 1 s and is, as before
    # issue 12, the step measured to the end of the record.
    f = _two_steps(bump_ft=0.0)
    t = f["t_s"]
    f["vt_ref_fps"] = np.where(t >= 6.0, 185.0, 170.0)
    rm = run_metrics(f)
    h_seg = rm.segments[0]
    np.testing.assert_allclose(h_seg.t_end_s, 6.0 - DT, atol=1e-12)
    assert math.isnan(h_seg.metrics.settling_time_s)  # 1 s of a tau = 2 s response
    whole = step_metrics(t, f["h_ft"], t_step_s=5.0, y_target=5100.0)
    np.testing.assert_allclose(rm.signals["h_ft"].settling_time_s, whole.settling_time_s,
                               rtol=1e-12)
    np.testing.assert_allclose(rm.signals["h_ft"].iae, whole.iae, rtol=1e-12)


def test_a_one_sample_window_is_not_measured():
    f = _two_steps(bump_ft=0.0)
    t = f["t_s"]
    f["vt_ref_fps"] = np.where(t >= 5.0 + DT / 2, 185.0, 170.0)  # the sample after the step
    h_seg = run_metrics(f).segments[0]
    assert h_seg.t_end_s == h_seg.t_s
    m = h_seg.to_dict()["metrics"]
    assert m["settling_time_s"] is None and m["rise_time_s"] is None
    assert m["iae"] == 0.0  # one sample: no interval to integrate over


def test_segments_to_dict_is_strict_json():
    rm = run_metrics(_two_steps())
    d = rm.to_dict()
    segs = d["segments"]
    assert [set(g) for g in segs] == [
        {"signal", "t_s", "t_end_s", "change", "metrics", "held_max_abs_deviation"}] * 2
    assert segs[0]["metrics"] == rm.segments[0].metrics.to_dict()
    assert segs[0]["metrics"]["max_abs_deviation"] is None  # a stepped signal's
    assert segs[1]["held_max_abs_deviation"]["h_ft"] == pytest.approx(10.0, abs=1e-5)
    assert json.loads(json.dumps(d, allow_nan=False)) == d
    assert all(isinstance(g, SegmentMetrics) for g in rm.segments)


def test_no_reference_change_no_segments():
    f = _two_steps(bump_ft=0.0)
    n = f["t_s"].size
    f["h_ref_ft"] = np.full(n, 5000.0)
    f["vt_ref_fps"] = np.full(n, 170.0)
    rm = run_metrics(f)
    assert rm.segments == ()
    assert rm.to_dict()["segments"] == []


def test_table_has_one_block_per_segment_and_the_handling_block():
    from autopilot.metrics import format_metrics_table
    from tests.test_metrics import _handling_frames

    a = run_metrics(_two_steps())
    b = run_metrics(_handling_frames())  # no reference change, handling columns
    one = format_metrics_table(a)
    lines = one.splitlines()
    assert len({len(s) for s in lines}) == 1  # fixed width
    assert "handling" not in one  # a has no nz_g
    starts = [s.split("  ")[0] for s in lines if s.startswith(("h_ft @", "vt_fps @"))]
    assert starts == ["h_ft @ 5 s", "vt_fps @ 40 s"]
    block = lines[lines.index(next(s for s in lines if s.startswith("h_ft @ 5 s"))):][:10]
    assert block[0].split()[-1] == "100" and "change [ft]" in block[0]
    settle = next(s for s in block if "settling time [s]" in s)
    assert settle.split()[-1] == f"{a.segments[0].metrics.settling_time_s:.4g}"
    held = next(s for s in block if "max |vt_fps - ref| [ft/s]" in s)
    assert held.split()[-1] == "2"

    two = format_metrics_table({"steps": a, "hold": b})
    assert len({len(s) for s in two.splitlines()}) == 1
    nz = next(s for s in two.splitlines() if s.startswith("handling"))
    assert "max nz [g]" in nz and nz.split()[-2:] == ["-", "1.8"]
    rates = [s for s in two.splitlines() if "/dt| [1/s]" in s]
    assert [r.split()[-1] for r in rates] == ["0.2", "10"]
    seg = next(s for s in two.splitlines() if "change [ft/s]" in s)
    assert seg.split()[-2:] == ["15", "-"]  # b has no segments
