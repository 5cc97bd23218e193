"""Tests of autopilot.controllers.schedule: fpid-lqr's inner loop scheduled in airspeed and
altitude (issue 10)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.controllers import fast
from autopilot.controllers.autopilots import DualLQRFuzzyPID
from autopilot.controllers.schedule import ALTITUDE_GRID_FT, KCAS_GRID, build_schedule
from autopilot.errors import ConfigError
from autopilot.loop import _configure, prepare, run_scenario
from autopilot.scenario import scenario_from_dict
from tests.conftest import run_cli

DT = 1 / 120


def _doc(kcas: float, *, schedule: str, slow_down_fps: float | None = None,
         duration_s: float = 200.0, step_t_s: float = 120.0, controller: str = "fpid-lqr") -> dict:
    refs = []
    if slow_down_fps is not None:
        refs.append({"signal": "vt_fps", "kind": "step", "t_s": 5.0, "change": slow_down_fps})
    refs.append({"signal": "h_ft", "kind": "step", "t_s": step_t_s, "change": 100.0})
    return {"scenario": {"name": "schedule", "controller": controller, "duration_s": duration_s,
                         "seed": 1, "shaping": "none", "schedule": schedule},
            "trim": {"altitude_ft": 5000.0, "airspeed_kts": kcas}, "reference": refs}


@pytest.fixture(scope="module")
def disk(tmp_path_factory):
    """The disk cache folder the module's schedule was built into (a miss: built, stored)."""
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def design(disk):
    """The 5000 ft / 100 KCAS design: its scenario, profile, model, and the c172p's schedule,
    built afresh into the `disk` folder (nothing in memory or on disk before)."""
    from autopilot.controllers import schedule
    from autopilot.plant.cache import settings

    s = scenario_from_dict(_doc(100.0, schedule="scheduled"), source="<t>")
    profile, t0, model, _, session = prepare(s)
    session.close()
    schedule._schedules.clear()
    before = dict(schedule.cache_stats)
    with settings(folder=disk):
        sched = build_schedule(profile, rate_hz=s.rate_hz, mass=s.mass,
                               configure=lambda probe: _configure(probe, s))
    assert schedule.cache_stats["misses"] == before["misses"] + 1
    return s, profile, t0, model, sched


def test_grid_covers_the_declared_envelope_only(design):
    _, profile, _, _, sched = design
    assert sched.kcas == KCAS_GRID and sched.altitude_ft == ALTITUDE_GRID_FT
    assert sched.table.shape == (len(ALTITUDE_GRID_FT) * len(KCAS_GRID), fast.SCHED_COLS)
    for i, h in enumerate(ALTITUDE_GRID_FT):
        lo, hi = profile.airspeed_by_altitude.at(h)
        for j, v in enumerate(KCAS_GRID):
            assert sched.trimmed[i, j] == (lo <= v <= hi), (h, v)
    assert not sched.trimmed[-1, -1]   # 120 KCAS at 11,000 ft: above the envelope (110)
    # The node outside takes its row's nearest trimmed node.
    np.testing.assert_array_equal(sched.table[-1], sched.table[-2])


def test_kernel_matches_python_bit_for_bit_and_hits_the_nodes(design):
    s, profile, t0, model, sched = design
    ap = DualLQRFuzzyPID(profile, model, dt=DT)
    fixed = ap._pa.copy()
    ap.use_schedule(sched)
    ref = DualLQRFuzzyPID(profile, model, dt=DT)
    ref.use_schedule(sched)
    # At the design node the scheduled slots are the fixed design's, bit for bit.
    ap.schedule(100.0, 5000.0)
    grid = slice(fast.D_S_V0, fast.D_S_NH + 1)
    assert np.array_equal(np.delete(ap._pa, np.r_[grid]), np.delete(fixed, np.r_[grid]))
    rng = np.random.default_rng(10)
    points = [(80.0, 5000.0), (60.0, 0.0), (130.0, 14000.0), (85.3, 4321.0), (119.9, 10999.0)]
    points += [tuple(p) for p in rng.uniform((60.0, 0.0), (130.0, 13000.0), (200, 2))]
    for vc, h in points:
        ap.schedule(vc, h)
        ref.schedule_reference(vc, h)
        assert np.array_equal(ap._pa.view(np.uint64), ref._pa.view(np.uint64)), (vc, h)
    # A node: K, N, the trim references and the elevator about the design trim's pitch trim.
    ap.schedule(80.0, 7000.0)
    row = sched.table[3 * len(KCAS_GRID) + 1]
    np.testing.assert_array_equal(ap._pa[fast.D_K:fast.D_THR0 + 1], row[:-1])
    assert ap._pa[fast.D_EL0] == row[-1] - t0.elevator
    # A non-finite flight condition leaves the slots as they were.
    before = ap._pa.copy()
    ap.schedule(math.nan, 5000.0)
    ap.schedule(90.0, math.inf)
    assert np.array_equal(ap._pa, before)


@pytest.mark.parametrize("controller, aircraft", [("fpid", "c172p"), ("pid", "c172p"),
                                                  ("tecs", "c172p"), ("cascade-pid", "c172p"),
                                                  ("jsbsim-ap", "c172x")])
def test_scheduled_is_refused_without_a_model_based_inner_loop(controller, aircraft):
    doc = _doc(100.0, schedule="scheduled", controller=controller)
    doc["scenario"]["aircraft"] = aircraft
    with pytest.raises(ConfigError, match=(
            rf"^<s>: scenario\.schedule = 'scheduled': gain scheduling applies only to the "
            rf"controllers with an LQR inner loop \(fpid-lqr, pid-lqr\), not to '{controller}'$")):
        scenario_from_dict(doc, source="<s>")
    doc["scenario"]["schedule"] = "fixed"
    assert scenario_from_dict(doc, source="<s>").schedule == "fixed"


def _step_at_120(r):
    (seg,) = [g for g in r.metrics.segments if g.signal == "h_ft" and g.t_s == 120.0]
    return seg.metrics


def test_step_after_a_slow_down_settles_like_the_trimmed_reference(design):
    """+100 ft at 120 s after a slow-down from 100 to 80 KCAS (at the trim's TAS per KCAS) at
    5 s, raw step (shaping none): the scheduled gains settle within 15 % of the same step flown
    from a trim at 80 KCAS. Measured (JSBSim 1.3.3, c172p): reference 17.1 s, 2.7 % overshoot;
    scheduled 17.9 s, 2.8 %; fixed 18.8 s, 0 %."""
    _, _, t0, _, _ = design
    slow = (80.0 - 100.0) * t0.vt_fps / t0.airspeed_kts
    runs = {name: run_scenario(scenario_from_dict(doc, source=f"<{name}>"), log=False)
            for name, doc in (("reference", _doc(80.0, schedule="fixed")),
                              ("scheduled", _doc(100.0, schedule="scheduled", slow_down_fps=slow)),
                              ("fixed", _doc(100.0, schedule="fixed", slow_down_fps=slow)))}
    m = {name: _step_at_120(r) for name, r in runs.items()}
    for name, r in runs.items():
        assert r.terminated is None, name
        k = int(119.0 / DT)
        assert abs(r.data["vc_kts"][k] - 80.0) < 0.1, name   # slowed down before the step
        print(f"{name}: settling {m[name].settling_time_s:.2f} s, "
              f"overshoot {m[name].overshoot_pct:.2f} %")
    ts_ref = m["reference"].settling_time_s
    assert m["scheduled"].settling_time_s <= 1.15 * ts_ref
    assert m["scheduled"].settling_time_s >= 0.85 * ts_ref
    assert m["fixed"].settling_time_s is not None   # reported beside it, whatever it shows
    # The schedule moved the inner loop: the flights differ after the slow-down.
    assert not np.array_equal(runs["scheduled"].data["elevator"], runs["fixed"].data["elevator"])


def test_schedule_is_logged_and_resimulated(design, tmp_path):
    from autopilot.log.reader import read_run_log

    _, _, t0, _, sched = design
    doc = _doc(100.0, schedule="scheduled", slow_down_fps=-10.0, duration_s=8.0, step_t_s=6.0)
    r = run_scenario(scenario_from_dict(doc, source="<log>"), log_path=tmp_path / "s.mcap")
    log = read_run_log(r.log)
    att = log.attachments["schedule.json"]
    assert att["kcas"] == list(KCAS_GRID) and att["altitude_ft"] == list(ALTITUDE_GRID_FT)
    np.testing.assert_array_equal(np.array(att["table"]), sched.table)
    assert '"schedule": "scheduled"' in log.metadata["scenario_doc"]
    p = run_cli("replay", str(r.log), "--resim")
    assert p.returncode == 0, p.stdout + p.stderr
    assert p.stdout.startswith("identical: 960 frames of /frame")


# -- the schedule's disk cache ------------------------------------------------------------------

_SECOND_PROCESS = """
import hashlib, sys, time
from autopilot.controllers import schedule
from autopilot.loop import _configure
from autopilot.plant.cache import settings
from autopilot.profile import load_profile
from autopilot.scenario import scenario_from_dict
s = scenario_from_dict({"scenario": {"name": "x", "duration_s": 1.0, "seed": 1,
                                     "schedule": "scheduled"},
                        "trim": {"altitude_ft": 5000.0, "airspeed_kts": 100.0}}, source="<x>")
profile = load_profile("c172p")
t = time.perf_counter()
with settings(folder=sys.argv[1]):
    sc = schedule.build_schedule(profile, rate_hz=s.rate_hz, mass=s.mass,
                                 configure=lambda probe: _configure(probe, s))
dt = time.perf_counter() - t
print(hashlib.sha256(sc.table.tobytes()).hexdigest(), hashlib.sha256(sc.trimmed.tobytes()).hexdigest(),
      schedule.cache_stats["disk_hits"], schedule.cache_stats["misses"], f"{dt:.4f}")
"""


def test_a_second_process_reads_the_schedule_from_disk_bit_for_bit(design, disk):
    """Issue 10: the grid cost about 14 s on its first use in every process. Built once into
    a folder (the fixture: a miss), a second process reads it (measured: 5 ms) and gets the
    same bits."""
    import hashlib
    import subprocess
    import sys

    from tests.conftest import REPO

    _, _, _, _, sched = design
    files = list((disk / "schedules").glob("*.npz"))
    assert len(files) == 1 and not list((disk / "schedules").glob(".*"))   # no temporary left
    p = subprocess.run([sys.executable, "-c", _SECOND_PROCESS, str(disk)], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    table_sha, trimmed_sha, disk_hits, misses, seconds = p.stdout.split()
    assert (int(disk_hits), int(misses)) == (1, 0)
    assert table_sha == hashlib.sha256(sched.table.tobytes()).hexdigest()
    assert trimmed_sha == hashlib.sha256(sched.trimmed.tobytes()).hexdigest()
    print(f"second process: the schedule read in {float(seconds) * 1e3:.1f} ms")


def test_schedule_keys_move_with_everything_the_schedule_depends_on(design, disk):
    """A changed input is a different key, and its file is not there: a miss."""
    import dataclasses

    from autopilot.controllers import schedule
    from autopilot.profile import load_profile

    s, profile, _, _, _ = design

    def key(p=profile, **kw):
        return schedule.schedule_key(p, rate_hz=kw.pop("rate_hz", s.rate_hz),
                                     mass=kw.pop("mass", s.mass), **kw)

    k = key()
    assert k == key() and schedule._path(disk, k).exists()
    others = {
        "profile text": key(dataclasses.replace(profile, text=profile.text + "\n# x\n")),
        "lqr weights": key(load_profile("c172p", gains={"lqr": {"r": [2.0, 2.0]}})),
        "envelope": key(load_profile("c172p", gains={"envelope": {"h_min_agl_ft": 450.0}})),
        "rate": key(rate_hz=100.0),
        "mass": key(mass={"pointmass_lbs": 181.0}),
        "cg": key(mass={"pointmass_lbs": 180.0, "pointmass_x_in": 2.0}),
        "jsbsim version": key(jsbsim_version="9.9.9"),
        "harness and design sources": key(harness="another"),
        "aircraft": key(load_profile("c172x")),
    }
    assert k not in others.values() and len(set(others.values())) == len(others)
    for name, other in others.items():
        assert not schedule._path(disk, other).exists(), name
    # A tune's candidates differ in controller gains only, which no node reads: one schedule.
    tuned = load_profile("c172p", gains={"fpid_lqr": {"altitude": {"kp": 0.003}}})
    assert key(tuned) == key(load_profile("c172p", gains={"fpid_lqr": {"altitude": {"kp": 0.001}}}))


@pytest.mark.parametrize("damage", ["garbage", "empty", "wrong shape", "other grid"])
def test_an_unreadable_schedule_file_is_ignored_with_a_warning(design, disk, tmp_path, damage):
    from autopilot.controllers import schedule
    from autopilot.plant.cache import CacheWarning

    s, profile, _, _, sched = design
    good = schedule._path(disk, schedule.schedule_key(profile, rate_hz=s.rate_hz, mass=s.mass))
    path = tmp_path / "schedules" / good.name
    path.parent.mkdir()
    if damage == "garbage":
        path.write_bytes(b"not a schedule" * 10)
    elif damage == "empty":
        path.write_bytes(b"")
    else:
        with np.load(good) as z:
            d = dict(z)
        if damage == "wrong shape":
            d["table"] = d["table"][:-1]
        else:
            d["kcas"] = d["kcas"] + 1.0
        with open(path, "wb") as f:
            np.savez(f, **d)
    with pytest.warns(CacheWarning, match=r"ignoring unreadable .*\.npz .*rebuilding"):
        assert schedule._read(path) is None
    hit = schedule._read(good)
    assert hit.table.tobytes() == sched.table.tobytes() and not hit.table.flags.writeable


def _c172x_slow_down_runs(*, shaping: str) -> dict:
    """The scheduled-gains comparison on the c172x: the reference trimmed at 80 KCAS, and the
    step after a slow-down from 100 KCAS with scheduled and with fixed gains."""
    def doc(kcas, **kw):
        d = _doc(kcas, **kw)
        d["scenario"].update(aircraft="c172x", shaping=shaping)
        return d

    s = scenario_from_dict(doc(100.0, schedule="fixed"), source="<t>")
    _, t0, _, _, session = prepare(s)
    session.close()
    slow = (80.0 - 100.0) * t0.vt_fps / t0.airspeed_kts
    return {name: run_scenario(scenario_from_dict(d, source=f"<{name}>"), log=False)
            for name, d in (("reference", doc(80.0, schedule="fixed")),
                            ("scheduled", doc(100.0, schedule="scheduled", slow_down_fps=slow)),
                            ("fixed", doc(100.0, schedule="fixed", slow_down_fps=slow)))}


def test_c172x_step_after_a_slow_down_cannot_be_timed_in_the_2_percent_band():
    """The scheduled-gains goal on the c172x (issue 10: "the same goals, except where its
    elevator hysteresis makes one unreachable"). Its hysteresis limit cycle (+/-2.3 to 3.8 ft
    round the target) outlasts the 2 ft band of the +100 ft step: the reference trimmed at 80
    KCAS and the scheduled run never settle, so the goal's comparison cannot be made. In a
    5 % band (5 ft) it can: reference 11.3 s, scheduled 14.1 s (+25 %, the goal is 15 %),
    fixed 15.4 s; the limit cycle is most of that band, so these times measure its phase as
    much as the gains."""
    from autopilot.metrics import step_metrics

    runs = _c172x_slow_down_runs(shaping="none")
    t5 = {}
    for name, r in runs.items():
        assert r.terminated is None, name
        d = r.data
        assert abs(d["vc_kts"][int(119.0 / DT)] - 80.0) < 0.5, name
        late = np.abs(d["h_ft"] - d["h_ref_ft"])[d["t_s"] >= 160.0]
        assert 2.0 < late.max() <= 4.0, name
        k = d["t_s"] >= 120.0
        t5[name] = step_metrics(d["t_s"][k], d["h_ft"][k], t_step_s=120.0,
                                y_target=d["h_ref_ft"][-1], settling_band=0.05).settling_time_s
    for name in ("reference", "scheduled"):
        assert math.isnan(_step_at_120(runs[name]).settling_time_s), name
    assert 1.15 < t5["scheduled"] / t5["reference"] <= 1.4
    assert t5["fixed"] > t5["reference"]
    assert not np.array_equal(runs["scheduled"].data["elevator"], runs["fixed"].data["elevator"])


def test_c172x_step_after_a_slow_down_with_the_shaping_layer_settles_like_the_reference():
    """The same goal on the c172x behind the command-shaping layer, which crosses the
    elevator's play (backlash compensation): the limit cycle is gone, the 2 % band can be
    timed, and the scheduled run settles within 15 % of the reference trimmed at 80 KCAS.
    Measured: reference 18.05 s, scheduled 19.11 s (+5.9 %), fixed 17.32 s; |nz - 1| at most
    0.096 g."""
    runs = _c172x_slow_down_runs(shaping="autopilot")
    ts = {}
    for name, r in runs.items():
        d = r.data
        assert r.terminated is None, name
        assert abs(d["vc_kts"][int(119.0 / DT)] - 80.0) < 0.5, name
        assert np.abs(d["nz_g"] - 1.0).max() <= 0.1, name
        ts[name] = _step_at_120(r).settling_time_s
        assert math.isfinite(ts[name]), name
    assert 0.85 * ts["reference"] <= ts["scheduled"] <= 1.15 * ts["reference"]
    assert not np.array_equal(runs["scheduled"].data["elevator"], runs["fixed"].data["elevator"])
