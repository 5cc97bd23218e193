"""autopilot tune (issue 11): the cost, the budget, gains overlays, determinism, a Dask cluster."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from autopilot.campaign.spec import load_campaign
from autopilot.campaign.executor import read_results
from autopilot.errors import ConfigError
from autopilot.profile import load_profile
from autopilot.scenario import load_scenario
from autopilot.tune import (FAIL_COST, budget_plan, campaign_cost, run_cost, tune,
                            tune_parameters)
from tests.conftest import REPO, run_cli

BASE = """
[scenario]
name = "tune-test"
duration_s = 10.0
seed = 1
{aircraft}
[trim]
altitude_ft = 5000.0
airspeed_kts = 100.0

[[reference]]
signal = "h_ft"
kind = "step"
t_s = 1.0
change = 50.0
"""

# Two runs of 10 s: an altitude and an airspeed step, flown by `controller`.
CAMPAIGN = """
[campaign]
name = "tiny"
base = "base.toml"
seed = 3

[override.scenario]
controller = "{controller}"

[[axis]]
name = "step"
keys = ["reference.0.signal", "reference.0.change"]
values = [["h_ft", 50.0], ["vt_fps", 5.0]]
labels = ["h", "v"]
"""


def _campaign(folder: Path, *, controller: str = "tecs", aircraft: str = "",
              name: str = "tiny.toml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "base.toml").write_text(BASE.format(aircraft=aircraft))
    path = folder / name
    path.write_text(CAMPAIGN.format(controller=controller))
    return path


# ------------------------------------------------------------------------------ pure parts

def test_the_cost_is_normalised_itae_effort_load_and_a_failure_penalty():
    s = load_scenario(REPO / "scenarios" / "campaigns" / "tune_base.toml")   # +100 ft at 5 s, 45 s
    T = 40.0
    row = {"status": "ok", "h_ft.itae": str(100.0 * T * T / 2), "vt_fps.itae": str(10.0 * T * T / 4),
           "elevator.total_variation": "0.5", "throttle.total_variation": "1.5",
           "handling.dnz_max_g": "0.3"}
    c = run_cost(row, s)
    # No response at all scores 1 on the stepped signal; half the held scale's worth 0.5.
    np.testing.assert_allclose([c.itae_h, c.itae_vt, c.effort, c.load], [1.0, 0.5, 0.02, 0.2],
                               rtol=1e-12)
    np.testing.assert_allclose(c.total, 1.72, rtol=1e-12)
    assert run_cost({"status": "failed"}, s).total == FAIL_COST
    assert run_cost({**row, "h_ft.itae": ""}, s).total == FAIL_COST   # unreadable: failed


@pytest.mark.parametrize("budget, n", [(200, 7), (200, 5), (200, 2), (8, 6), (30, 4), (12, 3)])
def test_the_budget_is_spent_exactly_when_a_population_divides_it(budget, n):
    S, gens = budget_plan(budget, n)
    assert 5 <= S <= 20 and S * (gens + 1) == budget


def test_a_budget_below_five_is_the_initial_population_and_a_prime_one_is_spent_below():
    assert budget_plan(3, 6) == (3, 0)
    S, gens = budget_plan(23, 6)
    assert S * (gens + 1) <= 23 and S >= 5


def test_every_controller_has_declared_bounds_that_hold_the_shipped_value():
    for aircraft in ("c172p", "c172x"):
        p = load_profile(aircraft)
        for ctrl in ("fpid-lqr", "pid-lqr", "fpid", "pid", "tecs", "cascade-pid", "jsbsim-ap"):
            ps = tune_parameters(p, ctrl)
            assert ps and set(p.tune[ctrl]) == {x.key for x in ps}
            assert all(x.low <= x.shipped <= x.high for x in ps), (aircraft, ctrl)


def _bad_profile(tmp_path: Path, old: str, new: str) -> Path:
    text = (REPO / "aircraft" / "c172p.toml").read_text()
    assert old in text
    path = tmp_path / "bad172.toml"
    path.write_text(text.replace(old, new))
    return path


@pytest.mark.parametrize("old, new, message", [
    ('"tecs.alt_tc_s" = [2.0, 10.0]', '"tecs.alt_tc_s" = [10.0, 2.0]',
     r"tune\.tecs\.tecs\.alt_tc_s = \[10\.0, 2\.0\]: expected \[low, high\] with low <= high"),
    ('"tecs.alt_tc_s" = [2.0, 10.0]', '"tecs.alt_tc" = [2.0, 10.0]',
     r"tune\.tecs\.tecs\.alt_tc = \[2\.0, 10\.0\]: expected bounds of a number the profile has"),
])
def test_bad_bounds_name_the_profile_the_key_and_the_value(tmp_path, old, new, message):
    path = _bad_profile(tmp_path, old, new)
    with pytest.raises(ConfigError, match=str(path).replace(".", r"\.") + ": " + message):
        tune_parameters(load_profile(path), "tecs")


# ------------------------------------------------------------------------------ overlays

def test_a_gains_overlay_replaces_only_its_keys_and_refuses_unknown_ones(tmp_path):
    g = tmp_path / "g.toml"
    g.write_text("[tecs]\nalt_tc_s = 3.5\n[fpid_lqr.altitude]\nkp = 0.003\n")
    shipped, p = load_profile("c172p"), load_profile("c172p", gains=g)
    assert p.baselines["tecs"]["alt_tc_s"] == 3.5 and p.loops["fpid_lqr"]["altitude"].kp == 0.003
    assert p.baselines["tecs"]["tas_tc_s"] == shipped.baselines["tecs"]["tas_tc_s"]
    assert "alt_tc_s = 3.5" in p.text and load_profile(p.path).text == shipped.text
    g.write_text("[tecs]\nalt_tc = 3.5\n")
    with pytest.raises(ConfigError, match=rf"{g}: unknown key tecs\.alt_tc = 3\.5: expected a key "
                                          rf"of the profile"):
        load_profile("c172p", gains=g)


def test_run_with_gains_logs_the_merged_profile_and_resim_reproduces_it(tmp_path):
    _campaign(tmp_path)
    g = tmp_path / "g.toml"
    g.write_text("[tecs]\nalt_tc_s = 3.5\n")
    log = tmp_path / "r.mcap"
    done = run_cli("run", str(tmp_path / "base.toml"), "--controller", "tecs", "--gains", str(g),
                   "--out", str(log), "--json", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    from autopilot.log.reader import read_run_log

    r = read_run_log(log)
    assert "alt_tc_s = 3.5" in r.attachments["profile.toml"]
    assert json.loads(r.metadata["scenario_doc"])["gains"] == {"tecs": {"alt_tc_s": 3.5}}
    again = run_cli("replay", str(log), "--resim", cwd=tmp_path)
    assert again.returncode == 0 and "bit for bit" in again.stdout, again.stdout + again.stderr
    assert "differs" not in again.stderr
    # The same overlay named by the scenario, relative to it, flies the same frames.
    text = (tmp_path / "base.toml").read_text()
    (tmp_path / "named.toml").write_text(text.replace('seed = 1\n', 'seed = 1\ngains = "g.toml"\n'))
    assert load_scenario(tmp_path / "named.toml").gains == {"tecs": {"alt_tc_s": 3.5}}


def test_bad_gains_and_bad_budget_are_one_line_and_exit_2(tmp_path):
    path = _campaign(tmp_path)
    g = tmp_path / "g.toml"
    g.write_text("[tecs]\nalt_tc = 3.5\n")
    for args in (("run", str(tmp_path / "base.toml"), "--gains", str(g)),
                 ("campaign", str(path), "--gains", str(g), "--check"),
                 ("design", "--gains", str(g)),
                 ("tune", str(path), "--controller", "tecs", "--budget", "0"),
                 ("tune", str(path), "--controller", "tecs", "--budget", "-3")):
        done = run_cli(*args, cwd=tmp_path)
        assert done.returncode == 2 and done.stdout == "", (args, done.stdout, done.stderr)
        assert done.stderr.count("\n") == 1 and done.stderr.startswith("autopilot: error: ")
        assert ("alt_tc = 3.5" in done.stderr) or ("budget" in done.stderr), done.stderr


def test_a_bad_holdout_or_bad_bounds_stop_the_tune_before_anything_flies(tmp_path):
    path = _campaign(tmp_path)
    bad = tmp_path / "holdout.toml"
    bad.write_text(CAMPAIGN.format(controller="tecs").replace('values = [["h_ft", 50.0]',
                                                              'values = [["h_ft", 50000.0]'))
    done = run_cli("tune", str(path), "--controller", "tecs", "--holdout", str(bad),
                   "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert str(bad) in done.stderr and "50000" in done.stderr
    profile = _bad_profile(tmp_path, '"tecs.alt_tc_s" = [2.0, 10.0]', '"tecs.alt_tc_s" = [10.0, 2.0]')
    p2 = _campaign(tmp_path / "p", aircraft=f'aircraft = "{profile}"')
    done = run_cli("tune", str(p2), "--controller", "tecs", "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert f"{profile}: tune.tecs.tecs.alt_tc_s = [10.0, 2.0]" in done.stderr
    assert not (tmp_path / "out" / "tuned-tecs.toml").exists()


# ------------------------------------------------------------------------------ tuning

def _cost_reflown(camp_path: Path, overlay: Path, out: Path) -> float:
    done = run_cli("campaign", str(camp_path), "--gains", str(overlay), "--out", str(out),
                   "--no-log", "-q", "--workers", "2", "--json")
    assert done.returncode == 0, done.stderr
    camp = load_campaign(camp_path, gains=overlay)
    return campaign_cost(read_results(out / "results.csv")[1], camp.runs)["cost"]


def test_one_seed_gives_one_overlay_whose_reported_cost_is_reproduced_when_reflown(tmp_path):
    path = _campaign(tmp_path)
    a = tune(path, controller="tecs", budget=8, seed=5, out=tmp_path / "a", workers=2,
             holdout=path, progress=False)
    b = tune(path, controller="tecs", budget=8, seed=5, out=tmp_path / "b", workers=2,
             progress=False)
    assert a.overlay_path.read_text() == b.overlay_path.read_text()
    assert a.evaluations == 8 and not a.interrupted
    assert a.cost_after <= a.cost_before
    # Only the tuned keys, in tables mirroring the profile.
    import tomllib

    doc = tomllib.loads(a.overlay_path.read_text())
    assert set(doc) == {"tecs"}
    assert {f"tecs.{k}" for k in doc["tecs"]} == set(load_profile("c172p").tune["tecs"])
    rep = json.loads(a.json_path.read_text())
    assert len(rep["history"]) == 8 and rep["holdout_after"]["cost"] == pytest.approx(a.cost_after)
    assert Path(rep["convergence_plot"]).stat().st_size > 1000
    assert "| training, tuned |" in a.report_path.read_text()
    assert _cost_reflown(path, a.overlay_path, tmp_path / "re") == a.cost_after   # exactly
    # One trim point: one linearisation for the shipped profile and one that every candidate
    # (and the held-out overlay) shares, gains not being in the key (autopilot.plant.cache).
    assert len(list((tmp_path / "a" / "cache").glob("*.npz"))) == 2


def test_ctrl_c_keeps_the_best_point_so_far_and_exits_130(tmp_path):
    path = _campaign(tmp_path)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "autopilot", "tune", str(path), "--controller",
                             "tecs", "--budget", "200", "--out", str(out), "--workers", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    evals = out / "tune-tecs-evaluations"
    deadline = time.monotonic() + 240
    while len(list(evals.glob("*-population.csv"))) < 2:     # the first population is in
        assert time.monotonic() < deadline and proc.poll() is None, proc.communicate()
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "best point so far" in stderr
    rep = json.loads((out / "tune-tecs.json").read_text())
    assert rep["interrupted"] and 10 <= len(rep["history"]) < 200
    assert (out / "tuned-tecs.toml").read_text().count("interrupted") == 1
    assert rep["after"]["cost"] == min(rep["history"])


def test_a_tune_on_a_dask_cluster_gives_the_local_pools_overlay(tmp_path):
    from tests.test_campaign import _start_cluster, _stop

    path = _campaign(tmp_path)
    address, procs = _start_cluster(tmp_path / "cluster")
    try:
        done = run_cli("tune", str(path), "--controller", "cascade-pid", "--budget", "5",
                       "--seed", "2", "--scheduler", address, "--out", str(tmp_path / "dask"),
                       cwd=tmp_path)
    finally:
        _stop(procs)
    assert done.returncode == 0, done.stderr
    assert "Dask cluster at" in (tmp_path / "dask" / "tune-cascade-pid.md").read_text()
    local = tune(path, controller="cascade-pid", budget=5, seed=2, out=tmp_path / "local",
                 workers=2, progress=False)
    assert (tmp_path / "dask" / "tuned-cascade-pid.toml").read_text() == local.overlay_path.read_text()
    assert math.isfinite(local.cost_after)


def test_the_readme_tuned_table_is_read_back_from_a_tunes_outputs(tmp_path):
    # tools/tune_table.py (the README's shipped-and-tuned table) finds the shipped and the tuned
    # runs of both campaigns among the tune's results rows, and prints the report's costs.
    path = _campaign(tmp_path, controller="pid")
    a = tune(path, controller="pid", budget=5, seed=1, out=tmp_path / "t", workers=2,
             holdout=path, progress=False)
    done = subprocess.run([sys.executable, str(REPO / "tools" / "tune_table.py"),
                           str(tmp_path / "t"), "--json", str(tmp_path / "s.json")],
                          capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"| pid | 5 | {a.cost_before:.4f} -> {a.cost_after:.4f} |" in done.stdout
    s = json.loads((tmp_path / "s.json").read_text())[0]
    assert s["controller"] == "pid"
    assert all(s[c][w]["runs"] == 2 for c in ("train", "hold") for w in ("shipped", "tuned"))


@pytest.mark.parametrize("path", sorted((REPO / "scenarios" / "tuned").glob("tuned-*.toml")),
                         ids=lambda p: p.stem)
def test_the_committed_tuned_overlays_load_on_both_c172s_and_hold_only_tuned_keys(path):
    # The README's shipped-and-tuned table names these overlays (scenarios/tuned/).
    import tomllib

    from autopilot.profile import flatten_keys

    controller = path.stem.removeprefix("tuned-")
    keys = set(flatten_keys(tomllib.loads(path.read_text())))
    for aircraft in ("c172p", "c172x"):
        prof = load_profile(aircraft, gains=path)
        assert keys == set(prof.tune[controller])
        have = flatten_keys(prof.doc)
        lo_hi = prof.tune[controller]
        assert all(lo_hi[k][0] <= have[k] <= lo_hi[k][1] for k in keys)
