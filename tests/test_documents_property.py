"""Property test of the input promise (issue 15): every scenario, profile and campaign document
a user can write, valid or not, either validates (and flies) or gives exactly one line naming
the file, and exit 2 on the command line; never a traceback.

The documents are the shipped ones mutated by hypothesis: wrong types, out-of-range and
non-finite numbers, unknown keys, deleted keys, deep nesting and bad strings (NUL, control
characters, non-ASCII, very long, paths). Most examples go through the loaders in-process;
a few go through the `autopilot` command in a subprocess, where a document that validates
is also flown (shortened to 1 s) or trimmed.
"""

from __future__ import annotations

import copy
import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from autopilot.campaign.spec import load_campaign
from autopilot.errors import AutopilotError
from autopilot.profile import load_profile
from autopilot.scenario import load_scenario
from tests.conftest import REPO

SCENARIOS = sorted((REPO / "scenarios" / "paper").glob("*.toml"))
PROFILES = sorted((REPO / "aircraft").glob("*.toml"))
CAMPAIGNS = sorted((REPO / "scenarios" / "campaigns").glob("*.toml"))


def _doc(path: Path) -> dict:
    doc = tomllib.loads(path.read_text())
    if "campaign" in doc:   # the base, absolute: the mutated copy lives elsewhere
        doc["campaign"]["base"] = str((path.parent / doc["campaign"]["base"]).resolve())
    return doc


DOCS = {"scenario": [_doc(p) for p in SCENARIOS], "profile": [_doc(p) for p in PROFILES],
        "campaign": [_doc(p) for p in CAMPAIGNS]}
LOADERS = {"scenario": load_scenario, "profile": load_profile, "campaign": load_campaign}


# --------------------------------------------------------------------------- TOML out

def _key(k: str) -> str:
    return json.dumps(k)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)   # a JSON string is a TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, Deep):
        return v.toml()
    raise TypeError(type(v))


def to_toml(doc: dict) -> str:
    """Top-level tables as headers, everything under them inline: any document tomllib reads."""
    lines = []
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"[{_key(k)}]")
            lines.extend(f"{_key(kk)} = {_value(vv)}" for kk, vv in v.items())
        else:
            lines.insert(0, f"{_key(k)} = {_value(v)}")
    return "\n".join(lines) + "\n"


def test_the_writer_round_trips_the_shipped_documents():
    for docs in DOCS.values():
        for doc in docs:
            assert tomllib.loads(to_toml(doc)) == doc


# --------------------------------------------------------------------------- mutations

def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(node, dict):
        for k, v in node.items():
            out.extend(_paths(v, prefix + (k,)))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out.extend(_paths(v, prefix + (i,)))
    return out


BAD_STRINGS = st.sampled_from(["", " ", "\x00", "a\x00b", "\x1b[31m", "é" * 3, "💥", "x" * 5000,
                               "../../etc/passwd", "/dev/null", "c172p\n", "fcs", "fcs/",
                               "velocities/u-fps", "nan", "1e309", "c172x", "aircraft/c172x.toml"])
NUMBERS = st.one_of(st.integers(min_value=-2**63, max_value=2**63 - 1),
                    st.floats(allow_nan=True, allow_infinity=True),
                    st.sampled_from([0, -1, 0.0, -0.0, 1e-320, 1e308, 2**31, 2**31 - 1, 1e6, 1e7]))


class Deep:
    """A value nested `depth` levels deep, written straight as TOML text (not walked)."""

    def __init__(self, depth: int, kind: str) -> None:
        self.depth, self.kind = depth, kind

    def toml(self) -> str:
        if self.kind == "list":
            return "[" * self.depth + "1.0" + "]" * self.depth
        return "{a = " * self.depth + "1.0" + "}" * self.depth


def _deep(depth: int, kind: str) -> Any:
    return Deep(depth, kind)


SCALARS = st.one_of(NUMBERS, BAD_STRINGS, st.booleans(), st.text(max_size=20))
VALUES = st.one_of(
    SCALARS,
    st.lists(SCALARS, max_size=6),
    st.dictionaries(st.text(max_size=8), SCALARS, max_size=3),
    st.builds(_deep, st.sampled_from([40, 200, 500]), st.sampled_from(["list", "dict"])),
)


@st.composite
def mutated(draw, kind: str):
    doc = copy.deepcopy(draw(st.sampled_from(DOCS[kind])))  # Deep values are never walked
    for _ in range(draw(st.integers(min_value=0, max_value=3))):
        paths = _paths(doc)[1:]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = doc
        for p in path[:-1]:
            parent = parent[p]
        last = path[-1]
        how = draw(st.sampled_from(["set", "set", "set", "delete", "unknown", "nudge"]))
        if how == "delete":
            del parent[last]
        elif how == "unknown" and isinstance(parent, dict):
            parent[draw(st.sampled_from(["typo", "Altitude_ft", "duration", "x.y", "", "é"]))] = \
                draw(SCALARS)
        elif how == "nudge" and isinstance(parent[last], (int, float)) and \
                not isinstance(parent[last], bool):
            parent[last] = parent[last] * draw(st.sampled_from([-1, 0, 10, 1000, 1e300]))
        else:
            parent[last] = draw(VALUES)
    return doc


def _check_one_line(message: str, path: Path) -> None:
    assert "\n" not in message, message
    assert str(path) in message or path.name in message or message.startswith(("key ", "unknown aircraft")), message


def _load(kind: str, doc: dict, folder: Path) -> tuple[Path, Any]:
    path = folder / f"{kind}.toml"
    path.write_text(to_toml(doc), encoding="utf-8")
    return path, LOADERS[kind](path)


# DOC_EXAMPLES=5000 for a longer hunt (passes: 5000 a kind, about 3 minutes).
FAST = settings(max_examples=int(__import__("os").environ.get("DOC_EXAMPLES", "150")), deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.mark.parametrize("kind", ["scenario", "profile", "campaign"])
def test_documents_validate_or_give_one_line(kind, tmp_path):
    outcomes = {"valid": 0, "refused": 0}

    @FAST
    @given(doc=mutated(kind))
    def check(doc):
        try:
            path, _ = _load(kind, doc, tmp_path)
        except AutopilotError as err:
            _check_one_line(str(err), tmp_path / f"{kind}.toml")
            outcomes["refused"] += 1
        else:
            outcomes["valid"] += 1

    check()
    assert outcomes["refused"] > 0 and outcomes["valid"] > 0, outcomes


# --------------------------------------------------------------------------- the command

def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "autopilot", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=120)


def _assert_promise(p: subprocess.CompletedProcess) -> None:
    assert "Traceback" not in p.stderr, p.stderr
    if p.returncode == 0:
        json.loads(p.stdout)
    else:
        assert p.returncode == 2, (p.returncode, p.stderr)
        (line,) = p.stderr.splitlines()
        assert line.startswith("autopilot: error: "), line


@settings(max_examples=3, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(doc=mutated("scenario"))
def test_scenarios_through_the_command_fly_or_give_one_line(doc, tmp_path):
    sc = doc.get("scenario")
    if isinstance(sc, dict) and isinstance(sc.get("duration_s"), (int, float)):
        sc["duration_s"] = 1.0    # flown quickly when it validates
    path = tmp_path / "s.toml"
    path.write_text(to_toml(doc), encoding="utf-8")
    _assert_promise(_cli("run", str(path), "--json", "--out", str(tmp_path / "r.mcap"), cwd=tmp_path))


@settings(max_examples=1, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(doc=mutated("profile"))
def test_profiles_through_the_command_trim_or_give_one_line(doc, tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(to_toml(doc), encoding="utf-8")
    _assert_promise(_cli("trim", "--aircraft", str(path), "--json", cwd=tmp_path))


@settings(max_examples=2, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(doc=mutated("campaign"))
def test_campaigns_through_the_command_check_or_give_one_line(doc, tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(to_toml(doc), encoding="utf-8")
    _assert_promise(_cli("campaign", str(path), "--check", "--json", cwd=tmp_path))
