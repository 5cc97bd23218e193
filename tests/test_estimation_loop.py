"""The estimator in the closed loop (paper section 5.5, Fig. 17-18), on real JSBSim."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from autopilot.loop import ESTIMATE_FIELDS, MEASUREMENT_FIELDS, run_scenario
from autopilot.log.reader import read_run_log
from autopilot.scenario import load_scenario
from tests.conftest import REPO

NOISE = REPO / "scenarios" / "paper" / "noise_aukf.toml"


@functools.lru_cache(maxsize=None)
def _fly(estimator: str, doubled: bool = False):
    s = load_scenario(NOISE)
    if doubled:
        s = s.with_options(**{"sensors.noise_scale_after_s": 30.0, "sensors.noise_scale": 2.0})
    return run_scenario(s, estimator=estimator, log=False)


def _pitch_error(r, estimator):
    used = r.data["/measurement/theta_rad" if estimator == "none" else "/estimate/theta_rad"]
    return used - r.data["theta_rad"]


def test_aukf_halves_the_pitch_error_of_raw_measurements():
    """Fig. 18: the pitch the autopilot flies on, against the truth, seeds fixed.

    Measured: RMS 0.0027 rad with the AUKF against 0.0133 rad raw; peak 0.009 against 0.055."""
    raw, aukf = _fly("none"), _fly("aukf")
    assert raw.terminated is None and aukf.terminated is None
    e_raw, e_aukf = _pitch_error(raw, "none"), _pitch_error(aukf, "aukf")
    assert np.sqrt(np.mean(e_aukf ** 2)) <= 0.5 * np.sqrt(np.mean(e_raw ** 2))
    assert np.max(np.abs(e_aukf)) <= 0.5 * np.max(np.abs(e_raw))
    # The raw error is the attitude sensor's own noise: the test measures that.
    np.testing.assert_allclose(np.std(e_raw), load_scenario(NOISE).noise_std["theta_rad"], rtol=0.05)


def test_aukf_beats_ukf_when_the_noise_doubles_mid_run():
    ukf, aukf = _fly("ukf", True), _fly("aukf", True)
    after = ukf.data["t_s"] > 30.0
    rms = lambda e: float(np.sqrt(np.mean(e[after] ** 2)))
    for field in ("theta_rad", "q_rad_s", "h_ft"):
        e_ukf = ukf.data[f"/estimate/{field}"] - ukf.data[field]
        e_aukf = aukf.data[f"/estimate/{field}"] - aukf.data[field]
        if field == "theta_rad":
            assert rms(e_aukf) < 0.85 * rms(e_ukf)   # measured 0.72
        assert rms(e_aukf) < rms(e_ukf), field
    assert np.max(aukf.data["/estimate/adaptive_factor"][after]) > 1.5   # it adapted
    before = ~after
    assert np.max(aukf.data["/estimate/adaptive_factor"][before]) < \
        np.max(aukf.data["/estimate/adaptive_factor"][after])


@pytest.mark.parametrize("scenario,signal,held,settle_s,held_max", [
    ("altitude_step.toml", "h_ft", "vt_fps", 20.0, 3.0),
    ("airspeed_step.toml", "vt_fps", "h_ft", 30.0, 20.0),
])
def test_steps_meet_their_goals_with_the_aukf(scenario, signal, held, settle_s, held_max):
    s = load_scenario(REPO / "scenarios" / "paper" / scenario)
    noise = load_scenario(NOISE)
    s = s.with_options(**{"scenario.estimator": "aukf", "sensors": {"noise_std": dict(noise.noise_std)},
                          "estimator": dict(noise.estimator_options)})
    r = run_scenario(s, log=False)
    assert r.terminated is None
    m = r.metrics.to_dict()
    assert m[signal]["settling_time_s"] is not None and m[signal]["settling_time_s"] < settle_s
    assert m[signal]["overshoot_pct"] <= 5.0
    assert abs(m[signal]["steady_state_error"]) < (1.0 if signal == "h_ft" else 0.5)
    assert m[held]["max_abs_deviation"] < held_max


def test_log_has_measurement_and_estimate_topics(tmp_path):
    s = load_scenario(NOISE).with_options(**{"scenario.duration_s": 8.0})
    r = run_scenario(s, log_path=tmp_path / "n.mcap")
    log = read_run_log(r.log, required_topics=["/frame", "/measurement", "/estimate"])
    assert log.topics["/measurement"].fields == MEASUREMENT_FIELDS
    assert log.topics["/estimate"].fields == ESTIMATE_FIELDS
    for name in ESTIMATE_FIELDS:
        np.testing.assert_array_equal(log.topics["/estimate"][name], r.data[f"/estimate/{name}"])
    assert len(log.topics["/estimate"]["t_s"]) == r.frames


def test_same_seed_same_noise_other_seed_other_noise():
    s = load_scenario(NOISE).with_options(**{"scenario.duration_s": 8.0})
    a = run_scenario(s, log=False)
    b = run_scenario(s, log=False)
    c = run_scenario(s.with_options(**{"scenario.seed": 8}), log=False)
    np.testing.assert_array_equal(a.data["/measurement/theta_rad"], b.data["/measurement/theta_rad"])
    np.testing.assert_array_equal(a.data["theta_rad"], b.data["theta_rad"])
    assert not np.array_equal(a.data["/measurement/theta_rad"], c.data["/measurement/theta_rad"])


@pytest.mark.parametrize("table", [None, {}, {"process_noise": [1e-3] * 5}])
def test_filter_defaults_are_the_same_with_or_without_an_estimator_table(table):
    """Issue 13: alpha was 0.5 with an [estimator] table lacking it and 1.0 with none."""
    import copy

    from autopilot.loop import build_estimation
    from autopilot.scenario import (DEFAULT_ALPHA, DEFAULT_INITIAL_COVARIANCE,
                                    DEFAULT_PROCESS_NOISE, scenario_from_dict)
    from tests.conftest import trimmed_model

    base = load_scenario(NOISE)
    doc = copy.deepcopy(base.doc)
    doc.pop("estimator", None)
    if table is not None:
        doc["estimator"] = table
    s = scenario_from_dict(doc, source=base.source, text=base.text)
    _, est = build_estimation(s, trimmed_model("c172p", 5000.0, 100.0)[1], 1 / 120)
    assert est.alpha == DEFAULT_ALPHA == 1.0
    np.testing.assert_array_equal(np.diag(est.P), DEFAULT_INITIAL_COVARIANCE)
    q = (table or {}).get("process_noise", DEFAULT_PROCESS_NOISE)
    np.testing.assert_array_equal(np.diag(est.Q), q)
    assert s.estimator_options["initial_covariance"] is not DEFAULT_INITIAL_COVARIANCE
