"""The trim and linearisation cache (issue 14): hits are bit for bit, keys move with their inputs."""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import numpy as np
import pytest

from autopilot import loop
from autopilot.errors import ConfigError
from autopilot.log.reader import read_run_log
from autopilot.plant import cache as pc
from autopilot.plant.cache import CacheWarning, LinearisationCache, cache_key
from autopilot.profile import load_profile
from autopilot.scenario import load_scenario
from tests.conftest import REPO, run_cli

SCENARIO = REPO / "scenarios" / "paper" / "altitude_step.toml"


def _scenario(duration_s: float = 6.0, **changes):
    return load_scenario(SCENARIO).with_options(**{"scenario.duration_s": duration_s, **changes})


def _snapshot(fdm) -> dict[str, float]:
    """Every readable property of the session: its whole visible state."""
    out = {}
    for line in fdm.query_property_catalog("").splitlines():
        name = line.split(" ")[0]
        if name:
            try:
                out[name] = fdm[name]
            except Exception:   # noqa: BLE001 - write-only or odd nodes
                pass
    return out


# JSBSim leaves the side friction of a wheel off the ground uninitialised: two fresh sessions
# trimmed alike already disagree there (3e+169 against 0.0), and nothing reads it in the air.
_UNINITIALISED = "side_friction_coeff"


def _same_bits(a: dict, b: dict) -> list[str]:
    return [k for k in a if not k.endswith(_UNINITIALISED)
            and np.float64(a[k]).tobytes() != np.float64(b.get(k, np.nan)).tobytes()]


def _assert_lin_equal(a: pc.Linearisation, b: pc.Linearisation) -> None:
    assert a.trim == b.trim
    for name in ("M", "A", "B", "C"):
        x, y = getattr(a.longitudinal, name), getattr(b.longitudinal, name)
        assert x.dtype == y.dtype == np.float64 and x.tobytes() == y.tobytes(), name
    assert a.longitudinal.mass_slug == b.longitudinal.mass_slug
    assert a.longitudinal.iyy_slug_ft2 == b.longitudinal.iyy_slug_ft2
    for name in ("F", "G"):
        assert getattr(a.lateral, name).tobytes() == getattr(b.lateral, name).tobytes(), name


def test_a_hit_leaves_the_session_in_the_bits_of_a_miss_and_of_no_cache():
    s = _scenario()
    cache = LinearisationCache()
    states, lins = [], []
    for mode in (False, cache, cache):       # uncached, miss, hit
        profile, t0, model, lateral, session = loop.prepare(s, cache=mode)
        try:
            states.append(_snapshot(session.fdm))
            lins.append((t0, model, lateral))
        finally:
            session.close()
    assert (cache.hits, cache.misses) == (1, 1)
    assert len(states[0]) > 500
    assert _same_bits(states[0], states[1]) == [] and _same_bits(states[1], states[2]) == []
    assert lins[1][1] is lins[2][1]          # the hit hands back the miss's own model
    _assert_lin_equal(pc.Linearisation(*lins[0]), pc.Linearisation(*lins[2]))


def test_a_run_flown_twice_miss_then_hit_writes_the_same_bytes_as_without_the_cache(tmp_path):
    s = _scenario(duration_s=6.0)
    results = {}
    with pc.settings(enabled=False):
        results["off"] = loop.run_scenario(s, log_path=tmp_path / "off.mcap")
    with pc.settings(enabled=True, folder=tmp_path / "cache"):
        c = pc._cache_for(tmp_path / "cache")
        results["miss"] = loop.run_scenario(s, log_path=tmp_path / "miss.mcap")
        results["hit"] = loop.run_scenario(s, log_path=tmp_path / "hit.mcap")
        assert (c.hits, c.misses) == (1, 1)
        c.clear_memory()
        results["disk"] = loop.run_scenario(s, log_path=tmp_path / "disk.mcap")
        assert c.disk_hits == 1
    ref = (tmp_path / "off.mcap").read_bytes()
    for name in ("miss", "hit", "disk"):
        assert (tmp_path / f"{name}.mcap").read_bytes() == ref, name
        d, d0 = results[name].data, results["off"].data
        assert d.keys() == d0.keys()
        for k in d0:
            assert d[k].tobytes() == d0[k].tobytes(), (name, k)


def test_replay_resim_of_a_cached_run_is_identical(tmp_path):
    from autopilot.replay import resimulate

    s = _scenario(duration_s=6.0)
    with pc.settings(enabled=True):
        loop.run_scenario(s, log_path=tmp_path / "a.mcap")    # a miss or a hit: either
        loop.run_scenario(s, log_path=tmp_path / "b.mcap")    # surely a hit
    res = resimulate(tmp_path / "b.mcap")
    assert res.identical, res


def _key(**kw):
    profile = kw.pop("profile", None) or load_profile("c172p")
    base = dict(altitude_ft=5000.0, airspeed_kts=100.0, gamma_deg=0.0, rate_hz=120.0,
                mass={"pointmass_lbs": 180.0})
    return cache_key(profile, **{**base, **kw})


def test_keys_differ_with_everything_that_determines_the_linearisation():
    profile = load_profile("c172p")
    k = _key(profile=profile)
    assert k == _key(profile=profile)
    others = {
        "profile text": _key(profile=dataclasses.replace(profile, text=profile.text + "\n# x\n")),
        "altitude": _key(altitude_ft=5000.0 + 1e-9),
        "airspeed": _key(airspeed_kts=101.0),
        "gamma": _key(gamma_deg=1.0),
        "rate": _key(rate_hz=100.0),
        "mass": _key(mass={"pointmass_lbs": 181.0}),
        "cg": _key(mass={"pointmass_lbs": 180.0, "pointmass_x_in": 2.0}),
        "jsbsim version": _key(jsbsim_version="9.9.9"),
        "harness version": _key(harness="another"),
        "aircraft": _key(profile=load_profile("c172x")),
    }
    assert k not in others.values()
    assert len(set(others.values())) == len(others)


def test_the_seed_is_not_part_of_the_key_and_does_not_change_the_models():
    cache = LinearisationCache()
    a = loop.prepare(_scenario(**{"scenario.seed": 1}), cache=False)
    b = loop.prepare(_scenario(**{"scenario.seed": 987654}), cache=cache)
    for out in (a, b):
        out[-1].close()
    _assert_lin_equal(pc.Linearisation(a[1], a[2], a[3]), pc.Linearisation(b[1], b[2], b[3]))


def test_the_disk_cache_round_trips_float64_bit_for_bit(tmp_path):
    s = _scenario()
    disk = LinearisationCache(tmp_path)
    _, t0, model, lateral, session = loop.prepare(s, cache=disk)
    session.close()
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1 and not list(tmp_path.glob(".*"))     # no temporary left behind
    fresh = LinearisationCache(tmp_path)
    got = fresh.get(files[0].stem)
    assert fresh.disk_hits == 1 and got is not None
    _assert_lin_equal(got, pc.Linearisation(t0, model, lateral))
    assert not got.longitudinal.A.flags.writeable


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty", "wrong shape"])
def test_a_corrupt_cache_file_is_ignored_with_a_warning_and_recomputed(tmp_path, damage):
    s = _scenario()
    _, t0, model, lateral, session = loop.prepare(s, cache=LinearisationCache(tmp_path))
    session.close()
    (path,) = tmp_path.glob("*.npz")
    good = path.read_bytes()
    if damage == "garbage":
        path.write_bytes(b"not a cache file at all" * 10)
    elif damage == "truncated":
        path.write_bytes(good[: len(good) // 2])
    elif damage == "empty":
        path.write_bytes(b"")
    else:
        with np.load(path) as z:
            d = dict(z)
        d["A"] = d["A"][:4]
        with open(path, "wb") as f:
            np.savez(f, **d)
    cache = LinearisationCache(tmp_path)
    with pytest.warns(CacheWarning, match=r"ignoring unreadable .*\.npz .*recomputing"):
        _, t1, model1, lateral1, session = loop.prepare(s, cache=cache)
    session.close()
    assert (cache.misses, cache.disk_hits) == (1, 0)
    _assert_lin_equal(pc.Linearisation(t1, model1, lateral1), pc.Linearisation(t0, model, lateral))
    assert path.read_bytes() == good      # rewritten with the recomputed entry
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert LinearisationCache(tmp_path).get(path.stem) is not None


def test_campaign_no_cache_flies_the_same_rows_and_writes_no_cache(tmp_path):
    camp = tmp_path / "c.toml"
    camp.write_text(f'[campaign]\nname = "c"\nbase = "{SCENARIO}"\nseed = 3\n\n'
                    '[override.scenario]\nduration_s = 6.0\n\n'
                    '[[axis]]\nkey = "scenario.controller"\nvalues = ["fpid-lqr", "pid"]\n')
    rows = {}
    for flag in ("", "--no-cache"):
        out = tmp_path / (flag or "cached")
        p = run_cli("campaign", str(camp), "--out", str(out), "--workers", "1", "-q", "--json",
                    *([flag] if flag else []))
        assert p.returncode == 0, p.stderr
        assert (out / "cache").is_dir() == (flag == "")
        # The logs name their own folder (scenario_source): compare what was flown.
        rows[flag] = {f.name: read_run_log(f).topics["/frame"].values.tobytes()
                      for f in (out / "runs").glob("*.mcap")}
    assert len(list((tmp_path / "cached" / "cache").glob("*.npz"))) == 1   # two runs, one point
    assert rows[""] == rows["--no-cache"] and len(rows[""]) == 2


def test_a_miss_trims_its_probe_session_once_and_its_models_are_the_retrimmed_ones(monkeypatch):
    """A miss linearises in a session closed next: `linearise`'s closing re-trim (a trim's
    cost) is left out there, and the models are those of a linearisation that re-trims."""
    from autopilot.plant import linearise as lin_mod
    from autopilot.plant.lateral import linearise_lateral
    from autopilot.plant.session import JSBSimSession
    from autopilot.plant.trim import trim

    profile = load_profile("c172p")
    point = dict(altitude_ft=5000.0, airspeed_kts=100.0, gamma_deg=0.0)
    with JSBSimSession(profile) as s:
        t = trim(s, **point)
        old = pc.Linearisation(trim=t, lateral=linearise_lateral(s, t),
                               longitudinal=lin_mod.linearise(s, t))
    trims = []

    def counted(*a, **k):
        trims.append(1)
        return trim(*a, **k)

    monkeypatch.setattr(lin_mod, "trim_at", counted)
    monkeypatch.setattr(pc, "trim", counted)
    with JSBSimSession(profile) as s:
        new = pc.trim_and_linearise(s, **point)
    assert len(trims) == 1
    _assert_lin_equal(new, old)


def test_the_design_report_and_the_lqr_are_remembered_by_content(monkeypatch):
    """A report's analysis is remembered on the model by the law's numbers: fpid-lqr's law at
    zero error is pid-lqr's, so a campaign's four controllers at one point cost three, and
    the remembered figures are the ones computed afresh, bit for bit."""
    import dataclasses
    import json

    from autopilot import design
    from autopilot.controllers.autopilots import build_autopilot
    from autopilot.controllers.lqr import lqr_gain
    from autopilot.design import design_report

    analyses = []
    real = design._analyse
    monkeypatch.setattr(design, "_analyse", lambda *a, **k: analyses.append(1) or real(*a, **k))
    profile, t0, model, lateral, session = loop.prepare(_scenario(), cache=LinearisationCache())
    session.close()
    dt = 1 / 120
    a = design_report(profile, model, build_autopilot("fpid-lqr", profile, model, dt=dt), dt=dt)
    b = design_report(profile, model, build_autopilot("fpid-lqr", profile, model, dt=dt), dt=dt)
    assert len(analyses) == 1 and b.as_dict() == a.as_dict()
    c = design_report(profile, model, "pid-lqr", dt=dt)
    assert len(analyses) == 1 and c.controller == "pid-lqr" and c.law.controller == "pid-lqr"
    design_report(profile, model, "pid", dt=dt)
    d = design_report(profile, model, "fpid-lqr", dt=1 / 100)
    assert len(analyses) == 3 and d.as_dict() != a.as_dict()
    c.closed_loop_eigenvalues[:] = 0.0             # the caller's copy, not the memo's
    c.margins.clear()
    again = design_report(profile, model, "pid-lqr", dt=dt)
    fresh = design_report(profile, dataclasses.replace(model, _cache={}), "pid-lqr", dt=dt)
    assert len(analyses) == 4
    assert json.dumps(again.as_dict()) == json.dumps(fresh.as_dict())
    assert json.dumps(a.as_dict()) == json.dumps({**fresh.as_dict(), "controller": "fpid-lqr"})
    K1, P1, E1 = lqr_gain(model.F[:4, :4], model.G[:4], np.eye(4), np.eye(2))
    K1[:] = 0.0                                  # the caller's copy, not the memo's
    K2, _, _ = lqr_gain(model.F[:4, :4], model.G[:4], np.eye(4), np.eye(2))
    assert np.all(K2 != 0.0)


def test_a_profile_is_parsed_once_a_process_and_again_once_its_file_changes(tmp_path,
                                                                           monkeypatch):
    """A campaign worker loads the run's profile every run; the TOML parse (most of that
    cost) is remembered by the file's text, never by its name alone."""
    import tomllib

    from autopilot import config

    parses = []
    real = tomllib.loads
    monkeypatch.setattr(config.tomllib, "loads", lambda text: parses.append(1) or real(text))
    monkeypatch.setattr(config, "_PARSED", {})
    path = tmp_path / "mine.toml"
    text = (REPO / "aircraft" / "c172p.toml").read_text()
    path.write_text(text)
    a = load_profile(path)
    b = load_profile(path)
    shipped = load_profile(REPO / "aircraft" / "c172p.toml")    # the same text, another file
    assert len(parses) == 1 and a == b and a.doc == shipped.doc and shipped.path != a.path
    a.doc["lqr"]["q"][0] = -1.0                 # a caller's change stays the caller's
    assert load_profile(path).doc["lqr"]["q"][0] == b.doc["lqr"]["q"][0] != -1.0
    path.write_text(text.replace("[lqr]", "[lqr]\n# edited", 1))
    assert load_profile(path).text != a.text and len(parses) == 2
    path.write_text(text.replace("[lqr]", "[lqr", 1))           # broken: refused every time
    for _ in range(2):
        with pytest.raises(ConfigError, match="not valid TOML"):
            load_profile(path)


def test_an_entry_whose_trim_differs_from_the_sessions_is_stale_and_recomputed(tmp_path):
    s = _scenario()
    cache = LinearisationCache(tmp_path)
    _, t0, model, lateral, session = loop.prepare(s, cache=cache)
    session.close()
    (key,) = [p.stem for p in tmp_path.glob("*.npz")]
    bad_trim = dataclasses.replace(t0, throttle=np.nextafter(t0.throttle, 1.0))
    cache.put(key, pc.Linearisation(bad_trim, dataclasses.replace(model, trim=bad_trim),
                                    dataclasses.replace(lateral, trim=bad_trim)))
    with pytest.warns(CacheWarning, match="different trim"):
        _, t1, model1, lateral1, session = loop.prepare(s, cache=cache)
    session.close()
    assert t1 == t0 and model1.trim == t0
    _assert_lin_equal(pc.Linearisation(t1, model1, lateral1), pc.Linearisation(t0, model, lateral))
    assert LinearisationCache(tmp_path).get(key).trim == t0     # the file was put right too


def _scaled_gains(profile, factor: float) -> dict:
    """An overlay that moves every number of every controller table by ``factor``."""
    from autopilot.profile import flatten_keys

    flat = {k: v * factor for k, v in flatten_keys(profile.doc).items()
            if k.split(".")[0] in pc.PLANT_BLIND_TABLES and k.split(".")[0] != "tune"
            and isinstance(v, float) and np.isfinite(v) and v != 0.0
            and not k.endswith(("out_min", "out_max", "_min_kcas", "_max_kcas", "_deg",
                                "min_fps"))}
    out: dict = {}
    for key, v in flat.items():
        node = out
        *tables, leaf = key.split(".")
        for t in tables:
            node = node.setdefault(t, {})
        node[leaf] = v
    return out


def test_overlays_of_controller_gains_share_a_key_and_would_compute_the_same_models():
    # Issue 11: a tune's candidates differ only in gains; they must share trims and models
    # (else every candidate re-linearises), and sharing must never hand back another model.
    shipped = load_profile("c172p")
    a = load_profile("c172p", gains=_scaled_gains(shipped, 1.3))
    b = load_profile("c172p", gains=_scaled_gains(shipped, 0.7))
    for table in ("fpid_lqr", "fpid", "tecs", "cascade_pid"):
        assert a.doc[table] != b.doc[table] != shipped.doc[table], table
    assert _key(profile=a) == _key(profile=b)
    moved = {"envelope": {"h_min_agl_ft": 450.0}, "commands": {"elevator_max": 0.9},
             "lqr": {"r": [2.0, 2.0]}, "shaping": {"lead_max_ft": 90.0}}
    keys = {name: _key(profile=load_profile("c172p", gains={**_scaled_gains(shipped, 1.3),
                                                             name: table}))
            for name, table in moved.items()}
    assert _key(profile=a) not in keys.values() and len(set(keys.values())) == len(keys)
    # The models themselves, computed afresh (no cache) under each profile: the same bits.
    lins = []
    for gains in (None, a.gains, b.gains):
        s = _scenario(**({"gains": gains} if gains else {}))
        _, t0, model, lateral, session = loop.prepare(s, cache=False)
        session.close()
        lins.append(pc.Linearisation(t0, model, lateral))
    _assert_lin_equal(lins[0], lins[1])
    _assert_lin_equal(lins[0], lins[2])


def test_the_plant_reads_no_table_the_key_leaves_out():
    import ast

    from autopilot.tune import CONTROLLER_TABLES

    assert set(CONTROLLER_TABLES.values()) | {"tune"} == set(pc.PLANT_BLIND_TABLES)
    # AircraftProfile attributes built from those tables (or holding them whole).
    blind_attributes = {"loops", "baselines", "tune", "doc", "gains"}
    plant = Path(pc.__file__).parent
    for name in ("session.py", "trim.py", "linearise.py", "lateral.py"):
        tree = ast.parse((plant / name).read_text())
        read = {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
        assert not read & blind_attributes, (name, read & blind_attributes)
