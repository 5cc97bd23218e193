"""Campaign files: a base scenario, sweep axes and Monte Carlo draws, expanded into validated runs.

A campaign (TOML, see scenarios/campaigns/) names a base scenario, dotted-key overrides of it,
sweep axes whose values are crossed into a grid, and Monte Carlo draws: ``count`` draws, each
with its own seed and its own values of the varied keys (mass, centre of gravity, wind,
turbulence, ...). Every grid point is flown with every draw, so two controllers see the same
seeds, masses and winds (common random numbers: their difference is not sampling noise).

Seeds come from the campaign seed alone: ``SeedSequence(campaign.seed).spawn(count)`` gives one
child per draw; the run's ``scenario.seed`` is the child's first 32-bit word masked to 31 bits
(JSBSim keeps 31), and the varied keys are drawn from generators on the child's own children,
one per varied key, so adding a key does not change the others' draws.

Everything is checked before anything flies: each axis value on the base scenario, then every
run's whole scenario document through ``scenario_from_dict``, and the trim point and altitude
references against the aircraft profile's envelope. The first problem raises one ConfigError
line that names the campaign file, where in it (``axis[1]``, ``run 17 (...)``), the key and the
value.

Each run has an id, a hash of its scenario document (name and description left out), so that
``autopilot campaign --resume`` recognises the runs already flown.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from autopilot.config import scenario_toml, Field, Table, check_table, fail, is_file, load_toml
from autopilot.errors import ConfigError
from autopilot.scenario import (Scenario, apply_overrides, check_scenario_envelope, load_scenario,
                                scenario_from_dict)

__all__ = ["Axis", "Vary", "CampaignRun", "Campaign", "load_campaign", "campaign_from_dict",
           "run_id", "draw_seeds", "scenario_toml", "STANDARD_COLUMNS", "RUN_COLUMNS",
           "OUTCOME_COLUMNS"]

#: Scenario keys every results row carries, swept or not (the summary groups by controller),
#: and the Scenario attributes they are read from.
_STANDARD = {"scenario.aircraft": "aircraft", "scenario.controller": "controller",
             "scenario.estimator": "estimator", "trim.altitude_ft": "altitude_ft",
             "trim.airspeed_kts": "airspeed_kts"}
STANDARD_COLUMNS: tuple[str, ...] = tuple(_STANDARD)
#: results.csv columns before the parameters, and between the parameters and the metrics.
RUN_COLUMNS: tuple[str, ...] = ("run_id", "index", "draw", "seed", "status", "terminated", "error",
                                "attempts")
OUTCOME_COLUMNS: tuple[str, ...] = ("frames", "sim_time_s", "wall_time_s", "worker", "log",
                                    "scenario_file")

_SEED_MASK = 0x7FFF_FFFF      # JSBSim's simulation/randomseed keeps 31 bits
_DISTRIBUTIONS = ("uniform", "normal", "integers", "choice")
_IDENTITY_FREE = ("name", "description")   # scenario keys that do not change the flight

_AXIS = Table({
    "key": Field(str, required=False, doc="one dotted scenario key"),
    "keys": Field(list, required=False, item=str, doc="dotted keys that move together"),
    # Values are scalars (or, with keys, lists of scalars); the scenario schema checks them.
    "values": Field(list, item=object),
    "name": Field(str, required=False, doc="column name of the axis (required with labels)"),
    "labels": Field(list, required=False, item=str, doc="one label per value"),
})
_VARY = Table({
    "key": Field(str),
    "uniform": Field(list, required=False, item=float, length=2, doc="[low, high)"),
    "normal": Field(list, required=False, item=float, length=2, doc="[mean, standard deviation]"),
    "integers": Field(list, required=False, item=int, length=2, doc="[low, high], both included"),
    "choice": Field(list, required=False, item=object, doc="values drawn with equal probability"),
    "clip": Field(list, required=False, item=float, length=2, doc="[low, high] applied after the draw"),
})
_SCHEMA = Table({
    "campaign": Table({
        "name": Field(str),
        "description": Field(str, required=False, default=""),
        "base": Field(str, doc="the base scenario file, relative to the campaign file"),
        "seed": Field(int, required=False, default=0, lo=0, hi=2**63 - 1),
    }),
    "override": Table({}, required=False, open=True),
    "axis": Field(list, required=False, default=[], item=dict),
    "monte_carlo": Table({
        "count": Field(int, lo=1, hi=1_000_000, doc="draws (seeds) per grid point"),
        "vary": Field(list, required=False, default=[], item=dict),
    }, required=False),
    "summary": Table({
        "by": Field(list, required=False, default=[], item=str),
        "metrics": Field(list, required=False, item=str),
        "map_metric": Field(str, required=False, default="h_ft.settling_time_s"),
    }, required=False),
})

_DEFAULT_SCREEN_METRICS = ("h_ft.settling_time_s", "h_ft.overshoot_pct", "vt_fps.settling_time_s",
                           "vt_fps.overshoot_pct", "h_ft.max_abs_deviation")


@dataclass(frozen=True)
class Axis:
    """One sweep axis: ``keys`` move together through ``values`` (one tuple per point)."""

    keys: tuple[str, ...]
    values: tuple[tuple[Any, ...], ...]
    name: str
    labels: tuple[str, ...] | None = None


@dataclass(frozen=True)
class Vary:
    """One Monte Carlo variable: ``key`` drawn from ``distribution(*args)``, then clipped."""

    key: str
    distribution: str
    args: tuple
    clip: tuple[float, float] | None = None

    def draw(self, rng: np.random.Generator) -> Any:
        """One value, as a plain Python scalar (it goes into TOML and JSON)."""
        if self.distribution == "uniform":
            v = float(rng.uniform(*self.args))
        elif self.distribution == "normal":
            v = float(rng.normal(*self.args))
        elif self.distribution == "integers":
            v = int(rng.integers(self.args[0], self.args[1], endpoint=True))
        else:
            v = self.args[int(rng.integers(len(self.args)))]
        if self.clip is not None:
            v = type(v)(min(max(v, self.clip[0]), self.clip[1]))
        return v


@dataclass(frozen=True)
class CampaignRun:
    """One run of a campaign: its identity, its parameters and its whole scenario.

    Attributes
    ----------
    index : int
        Position in the campaign (draw-major: every grid point of draw 0, then draw 1, ...).
    run_id : str
        16 hex digits of the SHA-256 of the scenario document (see ``run_id``).
    draw : int
        Monte Carlo draw, 0 .. count - 1.
    seed : int
        The run's ``scenario.seed``, from the draw's ``SeedSequence`` child.
    params : dict
        Column -> value of every swept and drawn key (and axis labels).
    toml : str
        The scenario document as TOML: what ``runs/<run_id>.toml`` holds.
    scenario : Scenario
        The validated scenario.
    """

    index: int
    run_id: str
    draw: int
    seed: int
    params: dict
    toml: str
    scenario: Scenario

    @property
    def doc(self) -> dict:
        return self.scenario.doc


@dataclass(frozen=True)
class Campaign:
    """A validated campaign with its runs expanded."""

    source: str
    text: str
    name: str
    description: str
    base: Path
    seed: int
    overrides: dict
    axes: tuple[Axis, ...]
    count: int
    vary: tuple[Vary, ...]
    summary_by: tuple[str, ...]
    summary_metrics: tuple[str, ...]
    map_metric: str
    runs: tuple[CampaignRun, ...]

    @property
    def param_columns(self) -> tuple[str, ...]:
        """Result columns of the swept and drawn keys, in file order, then the standard ones."""
        cols: list[str] = []
        for a in self.axes:
            cols.extend(a.keys)
            if a.labels is not None:
                cols.append(a.name)
        cols.extend(v.key for v in self.vary)
        cols.extend(c for c in STANDARD_COLUMNS if c not in cols)
        return tuple(dict.fromkeys(cols))

    @property
    def grid_points(self) -> int:
        return math.prod(len(a.values) for a in self.axes)

    @property
    def identity(self) -> str:
        """What the campaign flies: SHA-256 of its run ids in order (each the hash of a run's
        whole scenario document), so comments and summary settings do not change it, and
        another base, override, axis, seed or draw count does."""
        return hashlib.sha256("\n".join(r.run_id for r in self.runs).encode()).hexdigest()[:16]


# ------------------------------------------------------------------------------ identities

def run_id(doc: Mapping[str, Any]) -> str:
    """The run's identity: SHA-256 of its canonical JSON, scenario name and description left out.

    Two documents that fly the same way (same keys and values) share an id whatever their key
    order; renaming the base scenario does not make ``--resume`` fly everything again.
    """
    d = copy.deepcopy(dict(doc))
    sc = d.get("scenario")
    if isinstance(sc, dict):
        for k in _IDENTITY_FREE:
            sc.pop(k, None)
    text = json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def _distinct_seed(child: np.random.SeedSequence, taken: set[int]) -> int:
    """The child's first 31-bit word, or its next word that no earlier draw took.

    31-bit seeds of independent children collide by the birthday bound from about 50,000
    draws on; the first word is kept whenever it is free (so every campaign below that keeps
    its seeds), and a taken one is replaced deterministically from the same child's stream.
    """
    seed = int(child.generate_state(1)[0]) & _SEED_MASK
    n = 1
    while seed in taken:
        n *= 4
        words = [int(w) & _SEED_MASK for w in child.generate_state(n)]
        seed = next((w for w in words[1:] if w not in taken), seed)
    taken.add(seed)
    return seed


def draw_seeds(campaign_seed: int, count: int) -> list[int]:
    """The scenario seed of each draw: ``SeedSequence(seed).spawn(count)[i]``, first word, 31
    bits, distinct over the draws (`_distinct_seed`)."""
    taken: set[int] = set()
    return [_distinct_seed(c, taken) for c in np.random.SeedSequence(campaign_seed).spawn(count)]


def _draw_values(campaign_seed: int, count: int, vary: Sequence[Vary]) -> list[tuple[int, dict]]:
    out = []
    taken: set[int] = set()
    for child in np.random.SeedSequence(campaign_seed).spawn(count):
        seed = _distinct_seed(child, taken)
        # One generator per varied key, on its own grandchild: keys do not share a stream.
        rngs = [np.random.default_rng(g) for g in child.spawn(len(vary))]
        out.append((seed, {v.key: v.draw(r) for v, r in zip(vary, rngs)}))
    return out


# scenario_toml (TOML out) lives in autopilot.config, below the profile that uses it too.


# ------------------------------------------------------------------------------ loading

def load_campaign(path: str | Path, *, gains: str | Path | None = None) -> Campaign:
    """Read, validate and expand a campaign file; ConfigError names the file, key and value.

    ``gains`` (``--gains``): a gains overlay flown by every run, inlined into each run's
    scenario as ``[gains]`` (it replaces one the base scenario or an override names).
    """
    doc, text = load_toml(path)
    return campaign_from_dict(doc, source=str(path), text=text, root=Path(path).parent, gains=gains)


def _flatten(prefix: str, node: Mapping[str, Any]) -> dict[str, Any]:
    """{"trim": {"altitude_ft": 1}, "reference.0.change": 5} -> dotted keys."""
    out: dict[str, Any] = {}
    for k, v in node.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(key + ".", v))
        else:
            out[key] = v
    return out


def _apply(doc: dict, changes: Mapping[str, Any], where: str) -> dict:
    try:
        return apply_overrides(doc, changes)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _check_envelope(s: Scenario, where: str, profiles: dict) -> None:
    """The trim point and the altitude references against the profile, before any JSBSim.

    The airspeed references need the trim's TAS/CAS ratio: they are checked when the run
    trims (autopilot.scenario.check_references_in_envelope).
    """
    check_scenario_envelope(s, source=where, profiles=profiles)


def _scenario(doc: dict, where: str, profiles: dict) -> Scenario:
    s = scenario_from_dict(doc, source=where)
    _check_envelope(s, where, profiles)
    return s


def _fmt_params(params: Mapping[str, Any]) -> str:
    return ", ".join(f"{k}={v!r}" for k, v in params.items())


def _axes(source: str, entries: list) -> tuple[Axis, ...]:
    axes: list[Axis] = []
    seen: dict[str, int] = {}
    for i, raw in enumerate(entries):
        where = f"{source}: axis[{i}]"
        a = check_table(source, raw, _AXIS, f"axis[{i}].")
        if ("key" in a) == ("keys" in a):
            raise ConfigError(f"{where}: expected exactly one of key (one scenario key) or keys "
                              f"(keys that move together)")
        keys = (a["key"],) if "key" in a else tuple(a["keys"])
        if not keys:
            raise fail(source, f"axis[{i}].keys", [], "at least one dotted scenario key")
        values = a["values"]
        if not values:
            raise fail(source, f"axis[{i}].values", values, "at least one value")
        points: list[tuple] = []
        for j, v in enumerate(values):
            if "keys" in a:
                if not isinstance(v, list) or len(v) != len(keys):
                    raise fail(source, f"axis[{i}].values[{j}]", v,
                               f"a list of {len(keys)} values, one for each of {', '.join(keys)}")
                points.append(tuple(v))
            else:
                points.append((v,))
        for j, p in enumerate(points):
            if p in points[:j]:
                raise fail(source, f"axis[{i}].values[{j}]", p[0] if len(p) == 1 else list(p),
                           "values listed once each (this one is listed twice)")
        for k in keys:
            _check_free_key(source, f"axis[{i}]", k)
            if k in seen:
                raise ConfigError(f"{where}: key {k!r} is already swept by axis[{seen[k]}]")
            seen[k] = i
        labels = tuple(a["labels"]) if "labels" in a else None
        if labels is not None:
            if "name" not in a:
                raise ConfigError(f"{where}: labels need a name (the column the labels go into)")
            if len(labels) != len(points):
                raise fail(source, f"axis[{i}].labels", list(labels),
                           f"{len(points)} labels, one per value")
            for j, label in enumerate(labels):
                # A label is a group of the summary: two values under one label would be
                # summarised as one.
                if not label.strip() or label in labels[:j]:
                    raise fail(source, f"axis[{i}].labels[{j}]", label,
                               "a label of its own for each value (not empty, not repeated)")
        name = a.get("name", keys[0] if len(keys) == 1 else "+".join(keys))
        if labels is not None and (name in RUN_COLUMNS or name in OUTCOME_COLUMNS or "." in name):
            raise fail(source, f"axis[{i}].name", name, "a column name without dots that is not "
                       "one of results.csv's own (" + ", ".join(RUN_COLUMNS + OUTCOME_COLUMNS) + ")")
        axes.append(Axis(keys=keys, values=tuple(points), name=name, labels=labels))
    return tuple(axes)


def _blame_run0(source: str, base: dict, axes: Sequence[Axis], draw: tuple[int, dict],
                profiles: dict) -> None:
    """Raise the error of the first layer of run 0 that makes it invalid."""
    layers: list[tuple[str, dict]] = [("override", {}),
                                      ("monte_carlo draw 0", {"scenario.seed": draw[0], **draw[1]})]
    layers += [(f"axis[{i}]", dict(zip(a.keys, a.values[0]))) for i, a in enumerate(axes)]
    changes: dict[str, Any] = {}
    for label, ch in layers:
        changes.update(ch)
        doc = _apply(copy.deepcopy(base), changes, f"{source}: {label}")
        _scenario(doc, f"{source}: {label}", profiles)


def _check_axis_values(source: str, axes: Sequence[Axis], base: dict, first_draw: Mapping[str, Any],
                       profiles: dict) -> None:
    """Each value of each axis, the other axes at their first value, draw 0: all real runs,
    so an error found here is one the campaign would meet, and it is blamed on its axis."""
    first = {k: v for a in axes for k, v in zip(a.keys, a.values[0])}
    for i, a in enumerate(axes):
        for j, p in enumerate(a.values):
            changes = {**first, **first_draw, **dict(zip(a.keys, p))}
            doc = _apply(copy.deepcopy(base), changes, f"{source}: axis[{i}].values[{j}]")
            _scenario(doc, f"{source}: axis[{i}]", profiles)


def _check_free_key(source: str, where: str, key: str) -> None:
    if key == "scenario.seed":
        raise ConfigError(f"{source}: {where}: key 'scenario.seed' is drawn from campaign.seed "
                          f"(SeedSequence.spawn): set campaign.seed and monte_carlo.count instead")
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"{source}: {where}: key {key!r}: expected a dotted scenario key "
                          f"such as 'trim.altitude_ft'")


def _vary(source: str, entries: list, swept: set[str]) -> tuple[Vary, ...]:
    out: list[Vary] = []
    for j, raw in enumerate(entries):
        where = f"monte_carlo.vary[{j}]"
        v = check_table(source, raw, _VARY, where + ".")
        given = [d for d in _DISTRIBUTIONS if d in v]
        if len(given) != 1:
            raise ConfigError(f"{source}: {where}: expected exactly one distribution of "
                              f"{', '.join(_DISTRIBUTIONS)} (found {', '.join(given) or 'none'})")
        kind = given[0]
        args = tuple(v[kind])
        key = v["key"]
        _check_free_key(source, where, key)
        if key in swept:
            raise ConfigError(f"{source}: {where}: key {key!r} is also a sweep axis: "
                              f"a key is either swept or drawn")
        if key in (o.key for o in out):
            raise ConfigError(f"{source}: {where}: key {key!r} is drawn twice")
        if kind == "uniform" and not args[0] < args[1]:
            raise fail(source, f"{where}.uniform", list(args), "[low, high] with low < high")
        if kind == "normal" and not args[1] > 0:
            raise fail(source, f"{where}.normal", list(args), "[mean, standard deviation > 0]")
        if kind == "integers" and not args[0] <= args[1]:
            raise fail(source, f"{where}.integers", list(args), "[low, high] with low <= high")
        if kind == "choice" and not args:
            raise fail(source, f"{where}.choice", [], "at least one value")
        clip = tuple(v["clip"]) if "clip" in v else None
        if clip is not None and not clip[0] <= clip[1]:
            raise fail(source, f"{where}.clip", list(clip), "[low, high] with low <= high")
        out.append(Vary(key=key, distribution=kind, args=args, clip=clip))
    return tuple(out)


def campaign_from_dict(doc: Mapping[str, Any], *, source: str, text: str = "",
                       root: str | Path = ".", gains: str | Path | None = None) -> Campaign:
    """Validate a campaign document and expand it into runs (nothing flies).

    Parameters
    ----------
    doc : Mapping
        The parsed TOML.
    source : str
        Named in every error (the campaign file).
    root : path
        Folder the base scenario path is relative to (the campaign file's folder).
    """
    d = check_table(source, doc, _SCHEMA)
    c = d["campaign"]
    base_path = Path(root) / c["base"]
    if not is_file(base_path):
        why = "is not a file" if base_path.exists() else "does not exist"
        raise fail(source, "campaign.base", c["base"], f"a scenario file ({base_path} {why})")
    base_scenario = load_scenario(base_path)
    base = copy.deepcopy(base_scenario.doc)
    profiles: dict = {}
    overrides = _flatten("", d.get("override", {}))
    for k in overrides:
        _check_free_key(source, "override", k)
    _apply(base, overrides, f"{source}: override")
    # scenario.gains set by an override is relative to the campaign file; --gains replaces it.
    from autopilot.scenario import resolve_gains

    base = resolve_gains(base, root=Path(root), source=f"{source}: override", gains=gains)

    axes = _axes(source, d["axis"])
    swept = {k for a in axes for k in a.keys}
    mc = d.get("monte_carlo", {"count": 1, "vary": []})
    vary = _vary(source, mc["vary"], swept)
    count = mc["count"]
    draws = _draw_values(c["seed"], count, vary)
    grid = list(itertools.product(*(range(len(a.values)) for a in axes)))

    # Blame the first layer that breaks a real run: run 0 is built up layer by layer
    # (override, draw 0, then each axis at its first value), then every value of every axis
    # is tried with the others at their first value; the loop below checks every run.
    try:
        _, doc0 = _run_doc(base, axes, grid[0], draws[0], source, 0)
        _scenario(doc0, f"{source}: run 0", profiles)
    except ConfigError:
        _blame_run0(source, base, axes, draws[0], profiles)
        raise
    _check_axis_values(source, axes, base, {"scenario.seed": draws[0][0], **draws[0][1]}, profiles)

    columns_known = set(STANDARD_COLUMNS) | swept | {v.key for v in vary} | \
        {a.name for a in axes if a.labels is not None}
    by, metrics, map_metric = _summary_options(source, d.get("summary", {}), columns_known)
    runs = _expand_runs(source, c["name"], base, axes, grid, draws, profiles)
    return Campaign(source=source, text=text, name=c["name"], description=c["description"],
                    base=base_path, seed=c["seed"], overrides=overrides, axes=axes, count=count,
                    vary=vary, summary_by=by, summary_metrics=metrics, map_metric=map_metric,
                    runs=tuple(runs))


def _summary_options(source: str, sm: Mapping[str, Any], columns_known: set[str]
                     ) -> tuple[tuple[str, ...], tuple[str, ...], str]:
    """``[summary]``'s (by, metrics, map_metric), each checked against the known columns."""
    from autopilot.campaign.worker import METRIC_COLUMNS

    by = tuple(sm.get("by", []))
    for i, k in enumerate(by):
        if k not in columns_known:
            raise fail(source, f"summary.by[{i}]", k,
                       "a swept or drawn key, an axis name or one of " + ", ".join(STANDARD_COLUMNS))
    metrics = tuple(sm.get("metrics", _DEFAULT_SCREEN_METRICS))
    for i, m in enumerate(metrics):
        if m not in METRIC_COLUMNS:
            raise fail(source, f"summary.metrics[{i}]", m, "a metric column such as 'h_ft.settling_time_s'")
    map_metric = sm.get("map_metric", "h_ft.settling_time_s")
    if map_metric not in METRIC_COLUMNS:
        raise fail(source, "summary.map_metric", map_metric, "a metric column such as 'h_ft.settling_time_s'")
    return by, metrics, map_metric


def _expand_runs(source: str, name: str, base: dict, axes: Sequence[Axis],
                 grid: Sequence[Sequence[int]], draws: Sequence[tuple[int, dict]],
                 profiles: dict) -> list[CampaignRun]:
    """Every run, draw by draw and grid point by grid point, each scenario validated and no
    two the same."""
    runs: list[CampaignRun] = []
    ids: dict[str, int] = {}
    header = f"campaign {name!r} ({source}), run {{index}}, draw {{draw}}: re-fly with\n" \
             f"autopilot run <this file>"
    for draw, (seed, drawn) in enumerate(draws):
        for point in grid:
            index = len(runs)
            params, rdoc = _run_doc(base, axes, point, (seed, drawn), source, index)
            where = f"{source}: run {index} (draw {draw}, {_fmt_params(params)})"
            s = _scenario(rdoc, where, profiles)
            rid = run_id(rdoc)
            if rid in ids:
                raise ConfigError(f"{where}: flies exactly as run {ids[rid]}: "
                                  f"two axis values or draws give the same scenario")
            ids[rid] = index
            toml = scenario_toml(rdoc, header=header.format(index=index, draw=draw))
            runs.append(CampaignRun(index=index, run_id=rid, draw=draw, seed=seed,
                                    params={**params, **{k: getattr(s, a) for k, a in _STANDARD.items()
                                                         if k not in params}},
                                    toml=toml, scenario=s))
    return runs


def _run_doc(base: dict, axes: Sequence[Axis], point: Sequence[int], draw: tuple[int, dict],
             source: str, index: int) -> tuple[dict[str, Any], dict]:
    """(params, scenario document) of the run at grid ``point`` with ``draw`` = (seed, values)."""
    seed, drawn = draw
    params: dict[str, Any] = {}
    changes: dict[str, Any] = {}
    for a, j in zip(axes, point):
        params.update(zip(a.keys, a.values[j]))
        changes.update(zip(a.keys, a.values[j]))
        if a.labels is not None:
            params[a.name] = a.labels[j]
    params.update(drawn)
    changes.update(drawn)
    changes["scenario.seed"] = seed
    doc = _apply(copy.deepcopy(base), changes, f"{source}: run {index} ({_fmt_params(params)})")
    return params, doc
