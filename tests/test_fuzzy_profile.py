"""The profile's [fuzzy] table (issue 12): sets and a Table 3 rules file from the aircraft
profile, checked against scikit-fuzzy, flown by the controllers, in the caches' keys, and every
bad input one line and exit 2."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import skfuzzy as fuzz
from skfuzzy import control as ctrl

from autopilot.cli import main
from autopilot.controllers.autopilots import build_autopilot, profile_surface
from autopilot.controllers.fuzzy import (
    DEFAULT_PARTITION,
    GAINS,
    LABELS,
    config_engine,
    default_surface,
)
from autopilot.errors import ConfigError
from autopilot.plant.cache import cache_key
from autopilot.profile import load_profile
from tests.conftest import REPO, trimmed_model

C172P = REPO / "aircraft" / "c172p.toml"
TABLE3 = REPO / "autopilot" / "data" / "table3.txt"
SCENARIO = REPO / "scenarios" / "paper" / "altitude_step.toml"

# A partition unlike the default: five sets of e, three of de, seven output sets spaced evenly.
E_SETS = ["NB", "NS", "Z", "PS", "PB"]
E_CORNERS = [[-1, -1, -0.6, -0.3], [-0.6, -0.3, -0.2, -0.1], [-0.2, -0.1, 0.1, 0.2],
             [0.1, 0.2, 0.3, 0.6], [0.3, 0.6, 1, 1]]
DE_SETS = ["N", "Z", "P"]
DE_CORNERS = [[-1, -1, -0.5, -0.1], [-0.5, -0.1, 0.1, 0.5], [0.1, 0.5, 1, 1]]
OUT_CORNERS = [[-1, -1, -0.85, -0.65], [-0.85, -0.65, -0.55, -0.35], [-0.55, -0.35, -0.25, -0.05],
               [-0.25, -0.05, 0.05, 0.25], [0.05, 0.25, 0.35, 0.55], [0.35, 0.55, 0.65, 0.85],
               [0.65, 0.85, 1, 1]]
RULES = """# a 5 x 3 rule table in the sets above
e\\de  N         Z         P
NB     PB,NB,PS  PM,NM,Z   PS,NS,NS
NS     PM,NM,Z   PS,NS,NS  Z,Z,NM
Z      PS,Z,NS   Z,Z,NB    NS,Z,NS
PS     Z,Z,NM    NS,PS,NS  NM,PM,Z
PB     NS,PS,NS  NM,PM,Z   NB,PB,PS
"""


def _toml_list(v) -> str:
    return "[" + ", ".join(_toml_list(x) if isinstance(x, list) else repr(x) if isinstance(x, str)
                           else f"{x!r}" for x in v) + "]"


def _fuzzy_toml(*, rules: str | None = "rules.txt", e=(E_SETS, E_CORNERS),
                de=(DE_SETS, DE_CORNERS), output=(list(LABELS), OUT_CORNERS), extra: str = "") -> str:
    lines = ["", "[fuzzy]"]
    if rules is not None:
        lines.append(f'rules = "{rules}"')
    lines.append(extra)
    for name, var in (("e", e), ("de", de), ("output", output)):
        if var is None:
            continue
        sets, corners = var
        lines += [f"[fuzzy.{name}]", f"sets = {_toml_list(list(sets))}",
                  f"corners = {_toml_list(corners)}"]
    return "\n".join(lines) + "\n"


def _profile(tmp_path: Path, fuzzy: str, rules: str | None = RULES, name="custom.toml") -> Path:
    """c172p.toml with a [fuzzy] table appended, and its rules file beside it."""
    p = tmp_path / name
    p.write_text(C172P.read_text(encoding="utf-8") + fuzzy, encoding="utf-8")
    if rules is not None:
        (tmp_path / "rules.txt").write_text(rules, encoding="utf-8")
    return p


def _default_corners():
    return [list(DEFAULT_PARTITION.trapezoid(k)) for k in range(7)]


# --- the default stays the default ------------------------------------------------------------


def test_a_profile_without_fuzzy_flies_the_default_surface():
    p = load_profile("c172p")
    assert p.fuzzy is None and profile_surface(p) is None
    assert p.identity() == {"profile_text": p.text}   # the caches' keys are what they were
    _, model = trimmed_model("c172p", 5000.0, 100.0)
    for name in ("fpid-lqr", "fpid"):
        ap = build_autopilot(name, p, model, dt=1 / 120)
        assert ap.alt.surface is default_surface() and ap.spd.surface is default_surface()


def test_fuzzy_restating_the_defaults_gives_the_default_surface_bit_for_bit(tmp_path):
    d = (list(LABELS), _default_corners())
    prof = load_profile(_profile(tmp_path, _fuzzy_toml(e=d, de=d, output=d),
                                 rules=TABLE3.read_text(encoding="utf-8")))
    s = profile_surface(prof)
    assert s is not None and s is not default_surface()
    np.testing.assert_array_equal(s.values, default_surface().values)
    assert prof.fuzzy.rules_text == TABLE3.read_text(encoding="utf-8")


# --- a custom partition and rules: the surface as expected --------------------------------------


def _trapezoid_centroid(a, b, c, d):
    return ((d * d + c * d + c * c) - (a * a + a * b + b * b)) / (3.0 * (d + c - a - b))


@pytest.fixture(scope="module")
def custom(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("custom")
    return load_profile(_profile(tmp, _fuzzy_toml()))


def test_custom_sets_and_rules_are_read_as_written(custom):
    fz = custom.fuzzy
    assert fz.e.labels == tuple(E_SETS) and fz.de.labels == tuple(DE_SETS)
    assert [list(fz.e.trapezoid(k)) for k in range(5)] == E_CORNERS
    assert [list(fz.de.trapezoid(k)) for k in range(3)] == DE_CORNERS
    assert [list(fz.output.trapezoid(k)) for k in range(7)] == OUT_CORNERS
    assert fz.rules.cells[2][1] == ("Z", "Z", "NB") and fz.rules_text == RULES
    # At (0, 0) only the rule (Z, Z) -> (Z, Z, NB) fires, fully: the centroids of those sets.
    engine = config_engine(fz)
    np.testing.assert_allclose(engine.evaluate(0.0, 0.0),
                               [0.0, 0.0, _trapezoid_centroid(*OUT_CORNERS[0])], atol=1e-15)
    # The surface is not the default one.
    diff = np.abs(profile_surface(custom).values - default_surface().values).max()
    assert diff > 0.3


# skfuzzy 0.5 calls np.maximum with a positional out argument, deprecated in numpy 2.
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_custom_engine_and_surface_agree_with_skfuzzy(custom):
    """skfuzzy.control with the same trapmf sets and 15 rules, min AND, centroid.

    Universes: 0.01 steps for e and de (every corner a sample) and 0.001 for the outputs, as
    tests/test_fuzzy.py's oracle (its error argument holds: ramps here are 0.1 wide or more).
    """
    fz = custom.fuzzy
    engine = config_engine(fz)
    u_in = np.linspace(-1.0, 1.0, 201)
    u_out = np.linspace(-1.0, 1.0, 2001)
    e = ctrl.Antecedent(u_in, "e")
    de = ctrl.Antecedent(u_in, "de")
    outs = [ctrl.Consequent(u_out, g, defuzzify_method="centroid") for g in GAINS]
    used = [{cell[o] for row in fz.rules.cells for cell in row} for o in range(3)]
    for var, part, only in ((e, fz.e, None), (de, fz.de, None),
                            *((o, fz.output, used[n]) for n, o in enumerate(outs))):
        for k, label in enumerate(part.labels):
            # skfuzzy needs each consequent term in a rule (dKd never concludes PM or PB here):
            # a set no rule concludes has clip level 0, the same as absent.
            if only is None or label in only:
                var[label] = fuzz.trapmf(var.universe, part.trapezoid(k))
    rules = [ctrl.Rule(e[E_SETS[i]] & de[DE_SETS[j]],
                       [outs[o][fz.rules.cells[i][j][o]] for o in range(3)])
             for i in range(5) for j in range(3)]
    sim = ctrl.ControlSystemSimulation(ctrl.ControlSystem(rules), cache=False)
    rng = np.random.default_rng(20240612)
    x = np.vstack([rng.uniform(-1.0, 1.0, (600, 2)),
                   np.array(np.meshgrid(np.linspace(-1, 1, 21), np.linspace(-1, 1, 21))).reshape(2, -1).T])
    sim.input["e"] = x[:, 0]
    sim.input["de"] = x[:, 1]
    sim.compute()
    expected = np.stack([sim.output[g] for g in GAINS], axis=-1)
    np.testing.assert_allclose(engine.evaluate(x[:, 0], x[:, 1]), expected, rtol=0, atol=2e-5)
    # The precomputed surface the loops read is the engine at its nodes.
    s = profile_surface(custom)
    grid = np.linspace(-1.0, 1.0, s.n)
    i, j = rng.integers(0, s.n, (2, 400))
    np.testing.assert_allclose(s.values[i, j], engine.evaluate(grid[i], grid[j]), atol=1e-12)


# --- what the controllers fly ------------------------------------------------------------------


def test_the_controllers_fly_the_profiles_surface(custom, tmp_path):
    from autopilot.loop import run_scenario
    from autopilot.scenario import load_scenario

    _, model = trimmed_model("c172p", 5000.0, 100.0)
    s = profile_surface(custom)
    for name in ("fpid-lqr", "fpid"):
        ap = build_autopilot(name, custom, model, dt=1 / 120)
        assert ap.alt.surface is s and ap.spd.surface is s and ap._tab is s.table

    sc = load_scenario(SCENARIO).with_options(**{"scenario.aircraft": str(custom.path),
                                                  "scenario.duration_s": 20.0})
    flown = run_scenario(sc, log=False).data
    default = run_scenario(load_scenario(SCENARIO).with_options(**{"scenario.duration_s": 20.0}),
                           log=False).data
    # Every frame's altitude gains are K0 + s dK with dK looked up on the custom surface at
    # that frame's (e / e_scale, de / de_scale), de = -h' (the raw reference has no climb rate).
    g = custom.loops["fpid_lqr"]["altitude"]
    hdot = flown["u_fps"] * np.sin(flown["theta_rad"]) - flown["w_fps"] * np.cos(flown["theta_rad"])
    e = flown["h_ref_ft"] - flown["h_ft"]
    dk = np.array([s.lookup(a * (1.0 / g.e_scale), b * (1.0 / g.de_scale))
                   for a, b in zip(e.tolist(), (-hdot).tolist())])
    np.testing.assert_allclose(flown["alt_kp"], g.kp + g.kp_span * dk[:, 0], rtol=1e-12, atol=0)
    np.testing.assert_allclose(flown["alt_ki"], g.ki + g.ki_span * dk[:, 1], rtol=1e-12, atol=0)
    # ... and they are not the default surface's gains.
    assert np.abs(flown["alt_kp"] - default["alt_kp"]).max() > 1e-4


# --- the caches' keys ------------------------------------------------------------------------


def test_the_rules_file_is_part_of_the_linearisation_key(tmp_path):
    p = _profile(tmp_path, _fuzzy_toml())
    a = load_profile(p)
    (tmp_path / "rules.txt").write_text(RULES.replace("Z,Z,NB", "Z,Z,NM"), encoding="utf-8")
    b = load_profile(p)
    assert a.text == b.text and a.fuzzy != b.fuzzy    # the same profile text, other rules
    point = dict(altitude_ft=5000.0, airspeed_kts=100.0, gamma_deg=0.0, rate_hz=120.0)
    assert cache_key(a, **point) != cache_key(b, **point)
    assert cache_key(a, **point) == cache_key(load_profile(p, fuzzy_rules_text=RULES), **point)
    c172p = load_profile("c172p")
    assert cache_key(a, **point) != cache_key(c172p, **point)


# --- bad input: one line, exit 2 ---------------------------------------------------------------


def _replace(corners, k, value):
    out = [list(c) for c in corners]
    out[k] = value
    return out


BAD = [
    # (what, fuzzy table, rules file, key in the message, expected text)
    ("gap", _fuzzy_toml(e=(E_SETS, _replace(_replace(E_CORNERS, 1, [-0.6, -0.3, -0.25, -0.2]), 2,
                                               [-0.15, -0.1, 0.1, 0.2]))),
     RULES, "fuzzy.e.corners[2] = [-0.15, -0.1, 0.1, 0.2]", "a gap between NS and Z"),
    ("overlap out of order", _fuzzy_toml(de=(DE_SETS, [[-1, -1, -0.5, -0.1], [-0.9, -0.8, 0.1, 0.5],
                                                         [0.1, 0.5, 1, 1]])),
     RULES, "fuzzy.de.corners[1] = [-0.9, -0.8, 0.1, 0.5]", "overlap out of order"),
    ("partial overlap", _fuzzy_toml(de=(DE_SETS, [[-1, -1, -0.5, -0.1], [-0.6, -0.1, 0.1, 0.5],
                                                    [0.1, 0.5, 1, 1]])),
     RULES, "fuzzy.de.corners[1] = [-0.6, -0.1, 0.1, 0.5]", "overlap out of order between N and Z"),
    ("partial gap", _fuzzy_toml(de=(DE_SETS, [[-1, -1, -0.5, -0.1], [-0.4, -0.1, 0.1, 0.5],
                                                [0.1, 0.5, 1, 1]])),
     RULES, "fuzzy.de.corners[1] = [-0.4, -0.1, 0.1, 0.5]", "a gap between N and Z"),
    ("corners not ordered", _fuzzy_toml(e=(E_SETS, _replace(E_CORNERS, 2, [-0.2, 0.1, -0.1, 0.2]))),
     RULES, "fuzzy.e.corners[2] = [-0.2, 0.1, -0.1, 0.2]", "expected ordered corners a <= b <= c <= d"),
    ("universe not covered", _fuzzy_toml(e=(E_SETS, _replace(E_CORNERS, 0, [-0.9, -0.9, -0.6, -0.3]))),
     RULES, "fuzzy.e.corners[0] = [-0.9, -0.9, -0.6, -0.3]", "a = b = -1"),
    ("last set short", _fuzzy_toml(output=(list(LABELS), _replace(OUT_CORNERS, 6, [0.65, 0.85, 0.9, 1]))),
     RULES, "fuzzy.output.corners[6] = [0.65, 0.85, 0.9, 1]", "c = d = 1"),
    ("too few corners", _fuzzy_toml(e=(E_SETS, E_CORNERS[:4])),
     RULES, "fuzzy.e.corners = ", "expected 5 lists [a, b, c, d]"),
    ("three corners", _fuzzy_toml(e=(E_SETS, _replace(E_CORNERS, 3, [0.1, 0.2, 0.3]))),
     RULES, "fuzzy.e.corners[3] = [0.1, 0.2, 0.3]", "expected 4 finite numbers"),
    ("duplicate names", _fuzzy_toml(e=(["NB", "NS", "Z", "NS", "PB"], E_CORNERS)),
     RULES, "fuzzy.e.sets = ['NB', 'NS', 'Z', 'NS', 'PB']", "'NS' appears twice"),
    ("a name with a comma", _fuzzy_toml(de=(["N", "Z,0", "P"], DE_CORNERS)),
     RULES, "fuzzy.de.sets = ['N', 'Z,0', 'P']", "without spaces, commas"),
    ("rules: a row missing", _fuzzy_toml(), RULES.rsplit("\n", 2)[0] + "\n",
     "fuzzy.rules = 'rules.txt'", "expected 5 rows (e = NB NS Z PS PB); found 4"),
    ("rules: a column missing", _fuzzy_toml(), RULES.replace("NS,PS,NS  NM,PM,Z   NB,PB,PS",
                                                             "NS,PS,NS  NM,PM,Z"),
     "fuzzy.rules = 'rules.txt'", "row e=PB: expected 3 cells (de = N Z P); found 2"),
    ("rules: unknown set", _fuzzy_toml(), RULES.replace("Z,Z,NB", "Z,ZZ,NB"),
     "fuzzy.rules = 'rules.txt'", "row e=Z, column de=Z: cell 'Z,ZZ,NB' has unknown label 'ZZ'"),
    ("rules: the header's sets", _fuzzy_toml(), RULES.replace("e\\de  N ", "e\\de  NB "),
     "fuzzy.rules = 'rules.txt'", "header must be 'e\\de N Z P'"),
    ("rules file missing", _fuzzy_toml(rules="none.txt"), RULES,
     "fuzzy.rules = 'none.txt'", "does not exist"),
    ("custom sets with the package's Table 3", _fuzzy_toml(rules=None), None,
     "fuzzy.rules = (absent: the package's Table 3)", "header must be 'e\\de N Z P'"),
    ("an unknown key", _fuzzy_toml(extra="rule = 'x.txt'"), RULES,
     "unknown key fuzzy.rule", "expected one of de, e, grid_points, output, rules"),
]


@pytest.mark.parametrize("what,table,rules,key,expected", BAD, ids=[b[0] for b in BAD])
def test_bad_fuzzy_input_is_one_line_and_exit_2(tmp_path, capsys, what, table, rules, key, expected):
    prof = _profile(tmp_path, table, rules=rules)
    scenario = tmp_path / "s.toml"
    scenario.write_text(SCENARIO.read_text().replace('aircraft = "c172p"', f'aircraft = "{prof}"'))
    assert f'aircraft = "{prof}"' in scenario.read_text()
    assert main(["run", str(scenario), "--out", str(tmp_path / "r.mcap")]) == 2
    err = capsys.readouterr().err
    (line,) = err.splitlines()
    assert line.startswith(f"autopilot: error: {prof}: "), line
    assert key in line and expected in line, line
    assert not (tmp_path / "r.mcap").exists()


def test_the_spans_against_custom_output_sets_name_the_profile(tmp_path):
    """Output sets whose NB centroid is below -1/0.82 of K0/s would turn a gain negative."""
    wide = [[-1, -1, -0.98, -0.96]] + [list(c) for c in OUT_CORNERS[1:]]
    wide[1][0:2] = [-0.98, -0.96]
    fz = _fuzzy_toml(output=(list(LABELS), wide))
    text = C172P.read_text().replace("ki_span = 0.00004\n", "ki_span = 0.0000425\n", 1)
    assert text != C172P.read_text()
    p = tmp_path / "spans.toml"
    p.write_text(text + fz)
    (tmp_path / "rules.txt").write_text(RULES)
    prof = load_profile(p)
    assert config_engine(prof.fuzzy).output_range[0] < -0.95
    _, model = trimmed_model("c172p", 5000.0, 100.0)
    with pytest.raises(ConfigError, match=re.escape(f"{p}: the [fuzzy] output sets give dK in [")
                       + r".*fpid-lqr altitude ki: K0 \+ s \* dK reaches"):
        build_autopilot("fpid-lqr", prof, model, dt=1 / 120)
