"""Campaigns on real processes: a local pool against a real Dask cluster, a killed worker, a
failing run, Ctrl-C and --resume, seeds from one SeedSequence, and bad campaign files."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from autopilot.campaign.spec import load_campaign, run_id
from autopilot.campaign.executor import read_results, results_columns, run_campaign
from autopilot.campaign.worker import METRIC_COLUMNS, SIGNALS
from autopilot.errors import CampaignError, ConfigError
from tests.conftest import REPO, run_cli

DASK = Path(sys.executable).with_name("dask")
# Columns that say where and how fast a run flew, not what it did.
_WHERE = ("wall_time_s", "worker")

BASE = """
[scenario]
name = "campaign-test"
duration_s = {duration_s}
seed = 1

[trim]
altitude_ft = 5000.0
airspeed_kts = 100.0

[[reference]]
signal = "h_ft"
kind = "step"
t_s = 1.0
change = 50.0
"""


def _campaign(folder: Path, body: str, *, duration_s: float = 10.0, name: str = "c.toml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "base.toml").write_text(BASE.format(duration_s=duration_s))
    path = folder / name
    path.write_text(body)
    return path


# 4 runs: c172p at two altitudes x two airspeeds, in a 2 deg climb; 8000 ft / 115 KCAS cannot
# be trimmed by JSBSim there (full throttle is not enough; the declared envelope is level
# flight's) though it is inside the profile's envelope, so it passes validation and raises a
# TrimError on its worker. (Level, it trims since the c172p is leaned above 6,000 ft.) Sensor
# noise makes every result depend on the run's seed.
GRID = """
[campaign]
name = "grid"
base = "base.toml"
seed = 11

[override.sensors.noise_std]
h_ft = 2.0
theta_rad = 0.01

[override.trim]
gamma_deg = 2.0

[[axis]]
key = "trim.altitude_ft"
values = [5000.0, 8000.0]

[[axis]]
key = "trim.airspeed_kts"
values = [100.0, 115.0]
"""


def _rows(out: Path) -> list[dict[str, str]]:
    return read_results(out / "results.csv")[1]


def _what(row: dict[str, str]) -> dict[str, str]:
    return {k: v for k, v in row.items() if k not in _WHERE}


# ------------------------------------------------------------------------------ cluster

def _start_cluster(folder: Path, *, workers: int = 2, nanny: bool = True):
    """A real `dask scheduler` and `dask worker`s on 127.0.0.1, as subprocesses."""
    folder.mkdir(parents=True, exist_ok=True)
    sched_file = folder / "scheduler.json"
    # Dask's scratch (its dask-scratch-space) under the test's folder too, as a local pool's.
    (folder / "tmp").mkdir(exist_ok=True)
    env = {**os.environ, "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "0",
           "TMPDIR": str(folder / "tmp")}
    procs = [subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--scheduler-file", str(sched_file), "--no-dashboard",
                               "--dashboard-address", "127.0.0.1:0"],
                              cwd=folder, env=env, stdout=subprocess.DEVNULL,
                              stderr=open(folder / "scheduler.log", "w"), start_new_session=True)]
    deadline = time.monotonic() + 30
    while not sched_file.exists() or not sched_file.read_text().strip():
        assert time.monotonic() < deadline, "the dask scheduler did not start"
        time.sleep(0.05)
    address = json.loads(sched_file.read_text())["address"]
    # A worker's temporary JSBSim folders under the test's own folder: one SIGKILLed mid-run
    # (nothing can run on SIGKILL) leaves its empty folder there, not in the machine's /tmp.
    worker_env = {**os.environ, "TMPDIR": str(folder / "tmp")}
    for i in range(workers):
        args = [str(DASK), "worker", address, "--nthreads", "1", "--no-dashboard",
                "--local-directory", str(folder / f"w{i}")]
        if not nanny:
            args.append("--no-nanny")
        procs.append(subprocess.Popen(args, cwd=folder, env=worker_env, stdout=subprocess.DEVNULL,
                                      stderr=open(folder / f"worker{i}.log", "w"),
                                      start_new_session=True))
    from distributed import Client

    with Client(address, timeout="10s") as client:
        client.wait_for_workers(workers, timeout=60)
    return address, procs


def _stop(procs) -> None:
    for p in reversed(procs):
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    address, procs = _start_cluster(tmp_path_factory.mktemp("cluster"))
    yield address
    _stop(procs)


# ------------------------------------------------------------------------------ tests

def _check_reflown(out: Path, row: dict[str, str], tmp_path: Path) -> None:
    """`autopilot run DIR/runs/<id>.toml` flies the row again, to the last bit."""
    toml = out / row["scenario_file"]
    assert run_id(tomllib.loads(toml.read_text())) == row["run_id"]
    done = run_cli("run", str(toml), "--json", "--out", str(tmp_path / "again.mcap"), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    again = json.loads(done.stdout)
    assert again["seed"] == int(row["seed"])
    flat = {f"{sig}.{k}": v for sig, m in again["metrics"].items() if sig in SIGNALS for k, v in m.items()}
    flat.update({f"{c}.{k}": v for c, m in again["metrics"]["effort"].items() for k, v in m.items()})
    flat.update({f"handling.{k}": v for k, v in again["metrics"]["handling"].items()})
    flat.update({f"envelope.{k}": v for k, v in again["envelope"].items()})
    flat["warnings"] = len(again["warnings"])
    for col in METRIC_COLUMNS:
        if not col.endswith(".stepped"):
            assert row[col] == ("" if flat[col] is None else repr(flat[col])), col


def test_cluster_rows_equal_local_pool_rows_a_failing_run_is_recorded_any_row_reflies(tmp_path, cluster):
    path = _campaign(tmp_path, GRID)
    camp = load_campaign(path)
    local = run_campaign(camp, out=tmp_path / "local", workers=2, progress=False)
    remote = run_campaign(camp, out=tmp_path / "remote", scheduler=cluster, progress=False)
    assert "local pool of 2" in local.pool and "Dask cluster" in remote.pool
    rows_l, rows_r = _rows(tmp_path / "local"), _rows(tmp_path / "remote")
    assert len(rows_l) == len(rows_r) == 4
    # Same runs, same seeds, same metrics to the last bit (floats are written with repr).
    key = lambda r: r["run_id"]
    assert [_what(r) for r in sorted(rows_l, key=key)] == [_what(r) for r in sorted(rows_r, key=key)]
    assert {r["worker"] for r in rows_l}.isdisjoint({r["worker"] for r in rows_r})

    by_point = {(float(r["trim.altitude_ft"]), float(r["trim.airspeed_kts"])): r for r in rows_l}
    bad = by_point[(8000.0, 115.0)]
    assert bad["status"] == "failed" and bad["log"] == "" and bad["h_ft.iae"] == ""
    assert bad["error"].startswith("TrimError: JSBSim cannot trim the c172p at 8000 ft, 115 KCAS")
    for point, r in by_point.items():
        if point != (8000.0, 115.0):
            assert r["status"] == "ok" and r["error"] == "" and r["terminated"] == ""
            assert float(r["h_ft.iae"]) > 0 and float(r["frames"]) == 1200
            assert (tmp_path / "local" / r["log"]).stat().st_size > 10_000
    # The noise follows the seed: the three good runs differ.
    assert len({r["h_ft.iae"] for r in rows_l if r["status"] == "ok"}) == 3

    s = json.loads((tmp_path / "local" / "summary.json").read_text())
    assert s["runs"] == 4 and s["ok"] == 3 and s["errors"] == {"TrimError": 1}
    np.testing.assert_allclose(s["success_rate"], 0.75, rtol=0, atol=0)
    assert set(s["plots"]) == {"box_settling_overshoot.png", "map_h_ft_settling_time_s.png"}
    for p in s["plots"]:
        assert (tmp_path / "local" / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (g,) = s["groups"]
    assert g["by"] == ["scenario.controller"] and g["rows"][0]["key"] == {"scenario.controller": "fpid-lqr"}
    iae = sorted(float(r["h_ft.iae"]) for r in rows_l if r["status"] == "ok")
    np.testing.assert_allclose(g["rows"][0]["metrics"]["h_ft.iae"]["median"], iae[1], rtol=1e-12)
    np.testing.assert_allclose(g["rows"][0]["metrics"]["h_ft.iae"]["worst"], iae[2], rtol=1e-12)
    _check_reflown(tmp_path / "remote", by_point[(8000.0, 100.0)], tmp_path)


def test_a_killed_worker_has_its_run_retried_and_every_run_is_recorded(tmp_path):
    # Runs of 300 s (about 0.5 s of wall each) so that the kill lands mid-run.
    body = GRID.replace("values = [100.0, 115.0]", "values = [90.0, 100.0]") + \
        '\n[monte_carlo]\ncount = 3\n'
    path = _campaign(tmp_path, body, duration_s=300.0)
    camp = load_campaign(path)
    address, procs = _start_cluster(tmp_path / "cluster", workers=2, nanny=False)
    try:
        out = tmp_path / "out"
        report = {}
        t = threading.Thread(target=lambda: report.update(
            r=run_campaign(camp, out=out, scheduler=address, progress=False, log=False)))
        t.start()
        deadline = time.monotonic() + 60
        while len(_rows(out)) < 1:
            assert time.monotonic() < deadline, "no run finished"
            time.sleep(0.02)
        victim = procs[1]
        os.kill(victim.pid, signal.SIGKILL)
        t.join(timeout=120)
        assert not t.is_alive()
    finally:
        _stop(procs)
    rows = _rows(out)
    assert sorted(r["run_id"] for r in rows) == sorted(r.run_id for r in camp.runs)
    assert all(r["status"] == "ok" for r in rows), [r["error"] for r in rows]
    retried = [r for r in rows if r["attempts"] == "2"]
    assert retried and report["r"].retried == len(retried)
    assert all(not r["worker"].endswith(f":{victim.pid}") for r in retried)
    assert report["r"].done == report["r"].total == 12


def test_ctrl_c_leaves_a_folder_that_resume_finishes_with_only_the_missing_runs(tmp_path):
    body = GRID.replace("values = [100.0, 115.0]", "values = [90.0, 100.0]") + \
        '\n[monte_carlo]\ncount = 3\n'
    path = _campaign(tmp_path, body, duration_s=240.0)
    out = tmp_path / "out"
    # Its own session, and SIGINT to the whole group: what a terminal's Ctrl-C does, workers
    # of the local pool included. Its own temporary folder, which must end empty: the runs
    # the closing pool kills mid-flight leave no JSBSim folder behind.
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "autopilot", "campaign", str(path), "--out",
                             str(out), "--workers", "2"], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env={**os.environ, "TMPDIR": str(tmp)})
    deadline = time.monotonic() + 180     # a bound on the wait on a loaded machine, not a figure
    while len(_rows(out)) < 2:
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert stdout == ""
    assert "interrupted" in stderr and "--resume" in stderr and "Traceback" not in stderr
    assert "runs, 0 failed" in stderr                       # the progress bar
    before = (out / "results.csv").read_text().splitlines()
    k = len(before) - 1
    assert 2 <= k < 12
    assert not (out / "summary.json").exists() and not list((out / "runs").glob("*.part"))
    assert list(tmp.iterdir()) == []
    for r in _rows(out):
        assert (out / r["log"]).exists()

    done = run_cli("campaign", str(path), "--out", str(out), "--resume", "--json", "-q", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)                       # stdout holds the summary alone
    assert summary["runs"] == summary["total_runs"] == 12 and summary["ok"] == 12
    after = (out / "results.csv").read_text().splitlines()
    assert after[: len(before)] == before                   # nothing flown twice ...
    ids = [r["run_id"] for r in _rows(out)]
    assert len(ids) == len(set(ids)) == 12                  # ... and nothing missing

    again = run_cli("campaign", str(path), "--out", str(out), cwd=tmp_path)
    assert again.returncode == 2 and "already holds 12 runs: pass --resume" in again.stderr


def test_a_local_pools_temporary_folders_go_with_the_pool(tmp_path, monkeypatch):
    """A run the closing pool kills mid-flight cannot remove its JSBSim folder: the local
    pool's workers make their temporary folders in its scratch folder, which goes with it,
    and Dask's own scratch is there too."""
    import tempfile

    from autopilot.campaign.executor import open_pool

    monkeypatch.setenv("TMPDIR", str(tmp_path))        # the workers' machine temporary folder
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))     # and this process's
    with open_pool(workers=1) as pool:
        (workdir,) = pool.client.run(tempfile.gettempdir).values()
        (left,) = pool.client.run(tempfile.mkdtemp, prefix="autopilot-jsbsim-").values()
        assert Path(left).is_dir() and Path(workdir) != tmp_path
        assert Path(workdir).is_relative_to(tmp_path)
    assert not Path(left).exists()          # what a killed run would have left
    assert list(tmp_path.iterdir()) == []   # no dask-scratch-space either


def test_seeds_come_from_one_seed_sequence_and_draws_are_shared_by_the_grid(tmp_path):
    body = GRID + """
[monte_carlo]
count = 3

[[monte_carlo.vary]]
key = "mass.pointmass_lbs"
uniform = [120.0, 400.0]
"""
    camp = load_campaign(_campaign(tmp_path, body))
    assert len(camp.runs) == 12 and camp.grid_points == 4
    children = np.random.SeedSequence(11).spawn(3)
    expected = [int(c.generate_state(1)[0]) & 0x7FFFFFFF for c in children]
    for r in camp.runs:
        assert r.seed == expected[r.draw] == r.doc["scenario"]["seed"]
        assert r.draw == r.index // 4                      # draw-major order
        assert tomllib.loads(r.toml) == r.doc               # runs/<id>.toml is the run
        assert run_id(r.doc) == r.run_id
    # Common random numbers: every grid point of a draw has its mass.
    masses = {(r.draw, r.params["mass.pointmass_lbs"]) for r in camp.runs}
    assert len(masses) == 3 and all(120.0 <= m < 400.0 for _, m in masses)
    assert [r.run_id for r in load_campaign(tmp_path / "c.toml").runs] == [r.run_id for r in camp.runs]
    # A second varied key has its own stream: the masses do not move.
    more = body + '\n[[monte_carlo.vary]]\nkey = "atmosphere.wind_down_fps"\nnormal = [0.0, 1.0]\n'
    camp2 = load_campaign(_campaign(tmp_path, more, name="c2.toml"))
    assert [r.params["mass.pointmass_lbs"] for r in camp2.runs] == \
        [r.params["mass.pointmass_lbs"] for r in camp.runs]
    assert results_columns(camp)[:8] == ["run_id", "index", "draw", "seed", "status",
                                         "terminated", "error", "attempts"]


def test_an_used_folder_is_refused_without_resume(tmp_path):
    camp = load_campaign(_campaign(tmp_path, GRID))
    out = tmp_path / "out"
    out.mkdir()
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=results_columns(camp))
        w.writeheader()
    with pytest.raises(CampaignError, match=r"results\.csv already holds 0 runs: pass --resume"):
        run_campaign(camp, out=out, workers=1, progress=False)
    (out / "results.csv").write_text("run_id,other\n")
    with pytest.raises(CampaignError, match=r"written by a campaign with other columns"):
        run_campaign(camp, out=out, workers=1, resume=True, progress=False)


HEAD = '[campaign]\nname = "bad"\nbase = "base.toml"\n'


@pytest.mark.parametrize("body,message", [
    (HEAD + '[[axis]]\nkey = "trim.altitude"\nvalues = [3000.0]\n',
     r"c\.toml: axis\[0\]: unknown key trim\.altitude: expected one of airspeed_kts, altitude_ft, gamma_deg"),
    (HEAD + '[[axis]]\nkey = "trim.airspeed_kts"\nvalues = [100.0, 200.0]\n',
     r"c\.toml: axis\[0\]: trim\.airspeed_kts = 200\.0: too fast for the c172p envelope"),
    (HEAD + '[[axis]]\nkey = "trim.altitude_ft"\nvalues = ["high"]\n',
     r"c\.toml: axis\[0\]: trim\.altitude_ft = 'high': expected a number"),
    (HEAD + '[[axis]]\nkey = "reference.3.change"\nvalues = [10.0]\n',
     r"c\.toml: axis\[0\]: key 'reference\.3\.change': '3' is not an index of the list reference"),
    (HEAD + '[[axis]]\nkey = "reference.0.change"\nvalues = [9500.0]\n',
     r"c\.toml: axis\[0\]: reference\[0\]\.change = 9500\.0: the altitude reference 14500 ft leaves the c172p envelope"),
    (HEAD + '[[axis]]\nkey = "scenario.seed"\nvalues = [1, 2]\n',
     r"c\.toml: axis\[0\]: key 'scenario\.seed' is drawn from campaign\.seed"),
    (HEAD + '[[axis]]\nkey = "trim.altitude_ft"\nvalues = []\n',
     r"c\.toml: axis\[0\]\.values = \[\]: expected at least one value"),
    (HEAD + '[[axis]]\nkey = "trim.altitude_ft"\nvalues = [3000.0, 3000.0]\n',
     r"axis\[0\]\.values\[1\] = 3000\.0: expected values listed once each"),
    (HEAD + '[[axis]]\nkeys = ["scenario.aircraft", "scenario.controller"]\nvalues = [["c172x"]]\n',
     r"axis\[0\]\.values\[0\] = \['c172x'\]: expected a list of 2 values"),
    (HEAD + '[[axis]]\nkey = "scenario.controller"\nvalues = ["fpid-lqr", "jsbsim-ap"]\n',
     r"c\.toml: axis\[0\]: scenario\.controller = 'jsbsim-ap': JSBSim's stock altitude hold exists only on the c172x"),
    (HEAD + '[[axis]]\nkey = "scenario.controller"\nvalues = ["jsbsim-ap"]\n'
     '[[axis]]\nkey = "scenario.aircraft"\nvalues = ["c172x", "c172p"]\n',
     r"c\.toml: axis\[1\]: scenario\.controller = 'jsbsim-ap': .* not on 'c172p'"),
    (HEAD + '[[axis]]\nkey = "scenario.aircraft"\nvalues = ["c172x", "c172p"]\n'
     '[[axis]]\nkey = "scenario.controller"\nvalues = ["pid", "jsbsim-ap"]\n',
     r"c\.toml: run 3 \(draw 0, scenario\.aircraft='c172p', scenario\.controller='jsbsim-ap'\): "
     r"scenario\.controller = 'jsbsim-ap'"),
    (HEAD + '[[axis]]\nkey = "scenario.aircraft"\nvalues = ["c152"]\n',
     r"c\.toml: axis\[0\]: scenario\.aircraft = 'c152': unknown aircraft 'c152'"),
    (HEAD + '[[axis]]\nname = "seed"\nkey = "trim.altitude_ft"\nvalues = [3000.0]\nlabels = ["low"]\n',
     r"c\.toml: axis\[0\]\.name = 'seed': expected a column name without dots that is not one of"),
    # Two values under one label would be one group of the summary.
    (HEAD + '[[axis]]\nname = "alt"\nkey = "trim.altitude_ft"\nvalues = [3000.0, 4000.0]\n'
     'labels = ["low", "low"]\n',
     r"c\.toml: axis\[0\]\.labels\[1\] = 'low': expected a label of its own for each value"),
    (HEAD + '[[axis]]\nname = "alt"\nkey = "trim.altitude_ft"\nvalues = [3000.0]\nlabels = [""]\n',
     r"c\.toml: axis\[0\]\.labels\[0\] = '': expected a label of its own for each value"),
    ('[campaign]\nname = "bad"\nbase = "/dev/null"\n',
     r"c\.toml: campaign\.base = '/dev/null': expected a scenario file \(/dev/null is not a file\)"),
    (HEAD + '[monte_carlo]\ncount = 0\n', r"c\.toml: monte_carlo\.count = 0: expected a number >= 1"),
    (HEAD + '[monte_carlo]\ncount = 2\n[[monte_carlo.vary]]\nkey = "mass.pointmass_lbs"\nnormal = [0.0, 0.0]\n',
     r"monte_carlo\.vary\[0\]\.normal = \[0\.0, 0\.0\]: expected \[mean, standard deviation > 0\]"),
    (HEAD + '[monte_carlo]\ncount = 5\n[[monte_carlo.vary]]\nkey = "mass.pointmass_lbs"\nnormal = [0.0, 100.0]\n',
     r"c\.toml: (monte_carlo draw 0|run \d \(draw \d, mass\.pointmass_lbs=-[\d.]+\)): "
     r"mass\.pointmass_lbs = -[\d.]+: expected a number >= 0"),
    (HEAD + '[monte_carlo]\ncount = 2\n[[monte_carlo.vary]]\nkey = "mass.pointmass_lbs"\n'
     'uniform = [0.0, 100.0]\nchoice = [1.0]\n',
     r"monte_carlo\.vary\[0\]: expected exactly one distribution of uniform, normal, integers, choice \(found uniform, choice\)"),
    (HEAD + '[[axis]]\nkey = "mass.pointmass_lbs"\nvalues = [100.0]\n[monte_carlo]\ncount = 2\n'
     '[[monte_carlo.vary]]\nkey = "mass.pointmass_lbs"\nuniform = [0.0, 100.0]\n',
     r"monte_carlo\.vary\[0\]: key 'mass\.pointmass_lbs' is also a sweep axis"),
    (HEAD + '[monte_carlo]\ncount = 2\n[[monte_carlo.vary]]\nkey = "atmosphere.turbulence_severity"\n'
     'uniform = [0.0, 3.0]\n',
     r"atmosphere\.turbulence_severity = [\d.]+: expected an integer"),
    (HEAD + '[[axes]]\nkey = "trim.altitude_ft"\nvalues = [1.0]\n',
     r"c\.toml: unknown key axes: expected one of axis, campaign, monte_carlo, override, summary"),
    ('[campaign]\nname = "bad"\nbase = "nope.toml"\n',
     r"c\.toml: campaign\.base = 'nope\.toml': expected a scenario file"),
    (HEAD + '[override]\n"scenario.duration_s" = -1.0\n',
     r"c\.toml: override: scenario\.duration_s = -1\.0: expected a number greater than 0"),
    (HEAD + '[summary]\nby = ["trim.gamma_deg"]\n',
     r"c\.toml: summary\.by\[0\] = 'trim\.gamma_deg': expected a swept or drawn key"),
    (HEAD + '[summary]\nmap_metric = "h_ft.settle"\n',
     r"c\.toml: summary\.map_metric = 'h_ft\.settle': expected a metric column"),
])
def test_bad_campaign_files_are_refused_before_anything_flies(tmp_path, body, message):
    path = _campaign(tmp_path, body)
    with pytest.raises(ConfigError, match=message) as info:
        load_campaign(path)
    assert "\n" not in str(info.value)


def test_the_command_says_one_line_and_exits_2_on_a_bad_file(tmp_path):
    path = _campaign(tmp_path, HEAD + '[[axis]]\nkey = "trim.altitude"\nvalues = [3000.0]\n')
    done = run_cli("campaign", str(path), "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.count("\n") == 1 and done.stderr.startswith("autopilot: error: ")
    assert "axis[0]: unknown key trim.altitude" in done.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("name", ["paper_comparison.toml", "disturbance_noise.toml"])
def test_shipped_campaigns_expand(name):
    camp = load_campaign(REPO / "scenarios" / "campaigns" / name)
    runs = camp.runs
    assert len({r.run_id for r in runs}) == len(runs) >= 250
    ctrls = {r.scenario.controller for r in runs}
    if name == "paper_comparison.toml":
        assert ctrls == {"fpid-lqr", "pid-lqr", "fpid", "pid", "tecs", "cascade-pid", "jsbsim-ap"}
        assert {r.scenario.aircraft for r in runs if r.scenario.controller == "jsbsim-ap"} == {"c172x"}
    else:
        assert {r.scenario.estimator for r in runs} == {"none", "aukf"} and camp.count == 10
        assert {d.kind for d in runs[0].scenario.disturbances} == {"elevator_pulse", "vertical_gust"}


def test_each_operating_point_is_linearised_once_on_two_workers(tmp_path):
    """A Monte Carlo draw's runs share its mass, so its trim and linearisation: the draw's
    first run goes first and the others wait for it and hit the cache (two workers used to
    take two runs of a draw at once and each compute it). With --no-cache every run computes
    its own; the rows are the same either way."""
    body = """
[campaign]
name = "draws"
base = "base.toml"
seed = 5

[[axis]]
key = "scenario.controller"
values = ["fpid-lqr", "pid-lqr", "fpid", "pid"]

[monte_carlo]
count = 3

[[monte_carlo.vary]]
key = "mass.pointmass_lbs"
uniform = [120.0, 400.0]
"""
    camp = load_campaign(_campaign(tmp_path, body, duration_s=2.0))
    assert len(camp.runs) == 12
    on = run_campaign(camp, out=tmp_path / "on", workers=2, progress=False, log=False)
    off = run_campaign(camp, out=tmp_path / "off", workers=2, progress=False, log=False,
                       cache=False)
    assert on.ok == off.ok == 12
    assert (on.linearised, off.linearised) == (3, 12)
    assert len(list((tmp_path / "on" / "cache").glob("*.npz"))) == 3
    by_id = {r["run_id"]: _what(r) for r in _rows(tmp_path / "off")}
    assert {r["run_id"]: _what(r) for r in _rows(tmp_path / "on")} == by_id


def test_the_queue_sends_each_groups_first_run_ahead_and_holds_the_others_until_it_is_back(
        tmp_path):
    """`_Queue`, the order runs are submitted in: a plant group's first run goes ahead, its
    others wait until it is back (`opened`), then go in campaign order; with one worker
    (``wait=False``) nothing waits; the opened groups are the pool's, so a later batch of the
    same pool (a tune's) does not wait; with the cache off it is the campaign's order."""
    from autopilot.campaign.executor import _Queue, plant_group

    body = """
[campaign]
name = "q"
base = "base.toml"
seed = 2

[[axis]]
key = "scenario.controller"
values = ["fpid-lqr", "pid"]

[monte_carlo]
count = 2

[[monte_carlo.vary]]
key = "mass.pointmass_lbs"
uniform = [120.0, 400.0]
"""
    runs = list(load_campaign(_campaign(tmp_path, body)).runs)
    groups = [plant_group(r) for r in runs]
    assert groups[0] == groups[1] != groups[2] == groups[3]     # one group a draw

    def index(taken):
        return None if taken is None else (taken[0].index, taken[1])

    opened: set = set()
    q = _Queue(runs, gate=True, opened=opened)
    assert index(q.take()) == (0, groups[0]) and index(q.take()) == (2, groups[2])
    assert q.take() is None                      # runs 1 and 3 wait for their group's first
    q.opened(groups[2])
    assert index(q.take()) == (3, None) and q.take() is None
    assert index(q.take(wait=False)) == (1, None) and not q and q.take() is None
    q.opened(groups[0])
    later = _Queue(runs, gate=True, opened=opened)     # the same pool's next batch
    assert [index(later.take()) for _ in runs] == [(i, None) for i in range(4)]
    alone = _Queue(runs, gate=True, opened=set())      # one worker: the campaign's order
    assert [index(alone.take(wait=False)) for _ in runs] == \
        [(0, groups[0]), (1, None), (2, groups[2]), (3, None)]
    off = _Queue(runs, gate=False, opened=set())       # --no-cache: nothing to wait for
    assert [index(off.take()) for _ in runs] == [(i, None) for i in range(4)]


def test_ordering_the_runs_loads_no_linearisation_in_the_campaigns_process(tmp_path):
    """The executor guesses a run's plant group from its scenario alone: the campaign's own
    process (which validates, submits and records) loads neither the linearisation cache nor
    python-control (with scipy.signal and matplotlib) for it, about 1.3 s and 80 MB that the
    workers need and it does not."""
    path = _campaign(tmp_path, GRID)
    heavy = ("control", "autopilot.plant.cache", "autopilot.plant.linearise")
    code = ("import sys; from autopilot.campaign.spec import load_campaign; "
            "from autopilot.campaign.executor import _Queue; "
            f"q = _Queue(list(load_campaign({str(path)!r}).runs), gate=True, opened=set()); "
            "assert q.take() is not None; "
            f"print(sorted(m for m in {heavy!r} if m in sys.modules))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["[]"]   # (JSBSim itself may be: the envelope checks read it)
