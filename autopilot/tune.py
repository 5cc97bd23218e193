"""Tuning a controller's gains on a training campaign: `autopilot tune` (issue 11).

**What is tuned.** The profile's ``[tune.<controller>]`` table lists dotted profile keys with
``[low, high]`` bounds (``"fpid_lqr.altitude.kp" = [0.0005, 0.008]``); without one, every
nonzero number of the controller's own table is tuned within [0.5, 2] times its shipped value.
The result is a gains overlay, ``DIR/tuned-<controller>.toml``: TOML tables mirroring the
profile holding only the tuned keys, which ``run``, ``campaign`` and ``design`` take with
``--gains`` and a scenario with ``scenario.gains`` (``autopilot.profile.load_profile(name,
gains=...)``).

**The cost** (the same for every controller), per training run, then the mean over the runs:

    J = ITAE_h / (D_h T^2 / 2) + ITAE_v / (D_v T^2 / 2)
        + 0.01 (TV_elevator + TV_throttle)
        + max(0, dnz_max - 0.1 g) / g
        + 10 if the run terminated or failed (and then nothing else)

- ITAE_h, ITAE_v: results.csv's ``h_ft.itae``, ``vt_fps.itae`` (ft s^2, ft/s s^2), from the
  run's first reference change to the end (the stepped signal's tracking error, the other
  signal's deviation from its held reference).
- T: that window, ``scenario.duration_s`` minus the first reference time (s).
- D: the step size ``|change|`` of the stepped signal; for the held signal a nominal scale,
  100 ft of altitude, 10 ft/s of airspeed. ``D T^2 / 2`` is the ITAE of a response that never
  leaves its starting value: a normalised ITAE of 1 means no response at all, 0 perfect
  tracking; a first-order response of time constant tau scores about 2 (tau / T)^2.
- TV: total variation of the elevator and throttle commands (normalised, ``*.total_variation``):
  a weight 0.01 makes a full-travel swing of either cost as much as a 10 % normalised ITAE.
- dnz_max: ``handling.dnz_max_g``, the largest |nz - 1|: 0.1 g of load change is free, each
  g beyond it costs 1 (a 0.4 g pull-up costs 0.3, about the ITAE of a sluggish step; the
  shipped fpid-lqr pulls 0.38-0.59 g in the training set's altitude steps).
- A run that terminates (ground, stall, load limit ...) or fails costs 10, far above any
  run flown to the end (the shipped gains score 0.01-0.3 a run).

**The optimiser**: ``scipy.optimize.differential_evolution`` (best1bin, dithered mutation
0.5-1, recombination 0.7), seeded, ``updating="deferred"`` with ``workers`` a map that flies
the whole population as one campaign batch on the campaign's executor (a local pool or a
Dask cluster), ``polish=False`` and ``tol = atol = 0`` so that it never stops early. DE
rather than dual_annealing: a generation's members are independent, so a batch has
population x runs flights that a cluster can fly at once (annealing is one candidate after
another); it needs no gradient on a cost with saturations, limits and a failure penalty; and
with an explicit initial population it spends exactly its budget. **Budget**: the
population S is the divisor of the budget in 5..20 closest to 2 x the number of parameters
(else that target, and S x floor(budget / S) evaluations are spent), and
``maxiter = budget / S - 1`` generations follow the initial population, a seeded Latin
hypercube whose first member is the shipped gains (so the tuned cost is never above the
shipped one). The shipped profile without an overlay is flown once more beside the first
batch, as the "before" figure. A budget below 5 evaluates the initial population only.
"""

from __future__ import annotations

import copy
import json
import math
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from autopilot.campaign.spec import Campaign, CampaignRun, load_campaign, run_id, scenario_toml
from autopilot.config import check_input_file, fail
from autopilot.errors import AutopilotError, ConfigError, signals_interrupt
from autopilot.outputs import check_folder, claim_outputs, folder_lock, json_text, write_output
from autopilot.profile import AircraftProfile, flatten_keys, load_profile
from autopilot.scenario import CONTROLLERS, apply_overrides, scenario_from_dict

__all__ = ["Parameter", "RunCost", "TuneResult", "run_cost", "campaign_cost", "tune_parameters",
           "budget_plan", "tune", "evaluate", "nest", "cmd_tune", "CONTROLLER_TABLES",
           "H_SCALE_FT", "VT_SCALE_FPS", "EFFORT_WEIGHT", "LOAD_FREE_G", "LOAD_WEIGHT_PER_G",
           "FAIL_COST"]

#: The profile table each controller reads its gains from.
CONTROLLER_TABLES: dict[str, str] = {
    "fpid-lqr": "fpid_lqr", "pid-lqr": "fpid_lqr", "fpid": "fpid", "pid": "fpid",
    "jsbsim-ap": "jsbsim_ap", "tecs": "tecs", "cascade-pid": "cascade_pid"}

H_SCALE_FT = 100.0          # D of a held altitude
VT_SCALE_FPS = 10.0         # D of a held airspeed
EFFORT_WEIGHT = 0.01        # per unit of total variation of a normalised command
LOAD_FREE_G = 0.1           # |nz - 1| allowed without cost
LOAD_WEIGHT_PER_G = 1.0
FAIL_COST = 10.0


# ------------------------------------------------------------------------------ cost

@dataclass(frozen=True)
class RunCost:
    """One run's cost and its parts (see the module docstring)."""

    total: float
    itae_h: float = 0.0
    itae_vt: float = 0.0
    effort: float = 0.0
    load: float = 0.0
    failed: bool = False


def _num(row: Mapping[str, Any], key: str) -> float:
    v = row.get(key)
    if v is None or v == "":
        return math.nan
    if isinstance(v, bool):
        return float(v)
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def run_cost(row: Mapping[str, Any], scenario) -> RunCost:
    """The cost of one results row (results.csv strings or numbers) of ``scenario``."""
    if row.get("status") != "ok":
        return RunCost(total=FAIL_COST, failed=True)
    refs = scenario.references
    t0 = min((r.t_s for r in refs), default=0.0)
    T = scenario.duration_s - t0
    parts = []
    for sig, scale in (("h_ft", H_SCALE_FT), ("vt_fps", VT_SCALE_FPS)):
        steps = [r for r in refs if r.signal == sig and r.change != 0.0]
        d = abs(steps[0].change) if steps else scale
        parts.append(_num(row, f"{sig}.itae") / (d * T * T / 2.0))
    effort = EFFORT_WEIGHT * (_num(row, "elevator.total_variation")
                              + _num(row, "throttle.total_variation"))
    dnz = _num(row, "handling.dnz_max_g")
    load = LOAD_WEIGHT_PER_G * max(0.0, dnz - LOAD_FREE_G) if math.isfinite(dnz) else 0.0
    total = parts[0] + parts[1] + effort + load
    if not math.isfinite(total):       # a metric could not be read: treat as a failure
        return RunCost(total=FAIL_COST, failed=True)
    return RunCost(total=total, itae_h=parts[0], itae_vt=parts[1], effort=effort, load=load)


def campaign_cost(rows: Sequence[Mapping[str, Any]], runs: Sequence[CampaignRun]) -> dict[str, float]:
    """Mean cost and mean parts over ``runs``, each matched to its row by run_id."""
    by_id = {r["run_id"]: r for r in rows}
    costs = [run_cost(by_id.get(run.run_id, {"status": "missing"}), run.scenario) for run in runs]
    n = len(costs)
    return {"cost": sum(c.total for c in costs) / n,
            "itae_h": sum(c.itae_h for c in costs) / n,
            "itae_vt": sum(c.itae_vt for c in costs) / n,
            "effort": sum(c.effort for c in costs) / n,
            "load": sum(c.load for c in costs) / n,
            "failed": sum(c.failed for c in costs)}


# ------------------------------------------------------------------------------ parameters

@dataclass(frozen=True)
class Parameter:
    """One tuned profile key: its bounds and its shipped value."""

    key: str
    low: float
    high: float
    shipped: float


def nest(flat: Mapping[str, Any]) -> dict[str, Any]:
    """{"tecs.alt_tc_s": 5.0} -> {"tecs": {"alt_tc_s": 5.0}} (an overlay's tables)."""
    out: dict[str, Any] = {}
    for key, v in flat.items():
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = v
    return out


def tune_parameters(profile: AircraftProfile, controller: str) -> tuple[Parameter, ...]:
    """The parameters ``[tune.<controller>]`` declares, or the controller's whole table.

    Raises
    ------
    ConfigError
        A bound that is not [low, high] with low <= high, or a key the profile lacks; the
        message names the profile file, the key and the value.
    """
    have = flatten_keys(profile.doc)
    table = CONTROLLER_TABLES[controller]
    declared = profile.tune.get(controller)
    src = str(profile.path)
    if declared is None:
        out = []
        for key, v in have.items():
            if key.startswith(table + ".") and isinstance(v, float) and v != 0.0 \
                    and math.isfinite(v) and not key.endswith(("out_min", "out_max")):
                lo, hi = sorted((0.5 * v, 2.0 * v))
                out.append(Parameter(key, lo, hi, v))
        if not out:
            raise ConfigError(f"{src}: controller {controller!r} has no [{table}] numbers to tune "
                              f"and no [tune.{controller}] table")
        return tuple(out)
    out = []
    for key, b in declared.items():
        where = f"tune.{controller}.{key}"
        if key not in have or isinstance(have[key], (list, str, bool)):
            raise fail(src, where, b, f"bounds of a number the profile has (unknown key {key})")
        if (not isinstance(b, list) or len(b) != 2
                or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)
                       for x in b)):
            raise fail(src, where, b, "[low, high], two finite numbers")
        if b[0] > b[1]:
            raise fail(src, where, b, "[low, high] with low <= high")
        out.append(Parameter(key, float(b[0]), float(b[1]), float(have[key])))
    if not out:
        raise ConfigError(f"{src}: [tune.{controller}] lists no key")
    return tuple(out)


def budget_plan(budget: int, n_params: int) -> tuple[int, int]:
    """(population S, generations after the first) for a budget of evaluations."""
    target = min(20, max(5, 2 * n_params))
    if budget < 5:
        return budget, 0
    divisors = [s for s in range(5, 21) if budget % s == 0 and s <= budget]
    s = min(divisors, key=lambda d: (abs(d - target), -d)) if divisors else min(target, budget)
    return s, budget // s - 1


# ------------------------------------------------------------------------------ flying

class _Interrupted(Exception):
    """Ctrl-C inside a batch: the optimiser stops, the best point so far is kept."""


def _progress_class():
    from autopilot.campaign.executor import Progress, _hms

    class TuneProgress(Progress):
        """Progress in evaluations (a run is 1 / runs-per-evaluation of one), best cost."""

        def __init__(self, evaluations: int, runs_per_eval: int, **kw) -> None:
            super().__init__(evaluations * runs_per_eval, **kw)
            self.per = runs_per_eval
            self.evaluations = evaluations
            self.best = math.inf
            self.shipped = math.nan

        def line(self) -> str:
            elapsed = time.monotonic() - self.t0
            left = (self.total - self.done) * elapsed / self.done if self.done else math.inf
            width = 24
            filled = int(width * self.done / self.total) if self.total else width
            best = f"{self.best:.5g}" if math.isfinite(self.best) else "-"
            shipped = f"{self.shipped:.5g}" if math.isfinite(self.shipped) else "-"
            return (f"tune [{'#' * filled}{'.' * (width - filled)}] "
                    f"{self.done // self.per}/{self.evaluations} evaluations, best cost "
                    f"{best} (shipped {shipped}), {_hms(left)} left")

    return TuneProgress


@dataclass
class _Evaluator:
    """Flies candidate overlays over the training runs as campaign batches on one pool."""

    train: Campaign
    runs: tuple[CampaignRun, ...]
    controller: str
    params: tuple[Parameter, ...]
    pool: Any
    folder: Path
    bar: Any
    history: list = field(default_factory=list)     # (x list, cost dict) per evaluation
    batches: int = 0
    runs_done: int = 0

    def overlay(self, x: Sequence[float]) -> dict[str, Any]:
        return nest({p.key: float(v) for p, v in zip(self.params, x)})

    def _docs(self, overlay: Mapping[str, Any] | None) -> list[CampaignRun]:
        out = []
        for run in self.runs:
            doc = copy.deepcopy(run.doc)
            if overlay:
                doc["gains"] = copy.deepcopy(dict(overlay))
            else:
                doc.pop("gains", None)
            rid = run_id(doc)
            out.append(replace(run, run_id=rid, toml=scenario_toml(doc),
                               scenario=scenario_from_dict(doc, source=run.scenario.source)))
        return out

    def fly(self, overlays: Sequence[Mapping[str, Any] | None], *, label: str,
            count: bool = True, metrics: bool = False) -> list[dict[str, Any]]:
        """Mean costs of each overlay (None: the shipped profile) over the training runs;
        with ``metrics``, each also has the median / worst step metrics under "metrics"."""
        from autopilot.campaign.executor import ResultsFile, fly_runs, results_columns

        sets = [self._docs(o) for o in overlays]
        unique: dict[str, CampaignRun] = {}
        for s in sets:
            for r in s:
                unique.setdefault(r.run_id, r)
        batch = list(unique.values())
        self.batches += 1
        path = self.folder / f"{self.batches:04d}-{label}.csv"
        results = ResultsFile(path, results_columns(replace(self.train, runs=tuple(batch))),
                              resume=False)
        try:
            flown, interrupted = fly_runs(self.pool, batch, results, self.bar,
                                          done_before=self.runs_done)
        finally:
            results.close()
        if interrupted:
            raise _Interrupted
        from autopilot.campaign.executor import read_results

        _, rows = read_results(path)
        costs = [campaign_cost(rows, s) for s in sets]
        if metrics:
            costs = [{**c, "metrics": _holdout_metrics(rows, s)} for c, s in zip(costs, sets)]
        if count:
            self.runs_done += len(self.runs) * len(overlays)
        return costs

    def batch(self, xs: Sequence[np.ndarray]) -> list[float]:
        xs = [np.asarray(x, dtype=float) for x in xs]
        costs = self.fly([self.overlay(x) for x in xs], label="population")
        for x, c in zip(xs, costs):
            self.history.append(([float(v) for v in x], c))
            self.bar.best = min(self.bar.best, c["cost"])
        self.bar.update(done=self.runs_done, failed=0, force=True)
        return [c["cost"] for c in costs]

    def best(self) -> tuple[list[float], dict[str, float]] | None:
        if not self.history:
            return None
        i = min(range(len(self.history)), key=lambda k: self.history[k][1]["cost"])
        return self.history[i]


# ------------------------------------------------------------------------------ tune

@dataclass(frozen=True)
class TuneResult:
    """What ``tune`` wrote and measured."""

    controller: str
    overlay_path: Path | None
    report_path: Path | None
    json_path: Path | None
    cost_before: float
    cost_after: float
    tuned: dict[str, float]
    evaluations: int
    interrupted: bool
    wall_time_s: float
    report: dict


def _training_runs(camp: Campaign, controller: str) -> tuple[CampaignRun, ...]:
    out: dict[str, CampaignRun] = {}
    for run in camp.runs:
        doc = copy.deepcopy(run.doc)
        apply_overrides(doc, {"scenario.controller": controller})
        where = f"{camp.source}: run {run.index}"
        s = scenario_from_dict(doc, source=where)
        rid = run_id(doc)
        out.setdefault(rid, replace(run, run_id=rid, toml=scenario_toml(doc), scenario=s))
    return tuple(out.values())


def _campaign_profile(runs: Sequence[CampaignRun]) -> AircraftProfile:
    s = runs[0].scenario
    return load_profile(s.aircraft, gains=s.gains or None)


def _holdout_metrics(rows: Sequence[Mapping[str, str]], runs: Sequence[CampaignRun]) -> dict:
    by_id = {r["run_id"]: r for r in rows}
    out: dict[str, Any] = {}
    for col in ("h_ft.settling_time_s", "h_ft.overshoot_pct", "vt_fps.settling_time_s",
                "vt_fps.overshoot_pct", "h_ft.max_abs_deviation", "handling.dnz_max_g"):
        vals = []
        for run in runs:
            row = by_id.get(run.run_id, {})
            stepped = col.split(".")[0]
            if col.endswith(("settling_time_s", "overshoot_pct")) and \
                    row.get(f"{stepped}.stepped") != "true":
                continue
            v = _num(row, col)
            if math.isfinite(v):
                vals.append(v)
        out[col] = {"median": float(np.median(vals)) if vals else None,
                    "worst": float(np.max(vals)) if vals else None, "n": len(vals)}
    return out


@dataclass(frozen=True)
class _Plan:
    """What a tune flies: the training (and held-out) runs, the tuned parameters, and the
    optimiser's population and generations (`budget_plan`)."""

    train: Campaign
    runs: tuple[CampaignRun, ...]
    hold: Campaign | None
    hold_runs: tuple[CampaignRun, ...] | None
    params: tuple[Parameter, ...]
    population: int
    generations: int

    @property
    def evaluations(self) -> int:
        """Evaluations the optimiser spends (the shipped profile's "before" not counted)."""
        return self.population * (self.generations + 1)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high), one entry per parameter."""
        return (np.array([p.low for p in self.params]), np.array([p.high for p in self.params]))


def _plan(campaign_path: str | Path, *, controller: str, budget: int,
          holdout: str | Path | None) -> _Plan:
    """Check the request and load what it names; every ConfigError comes before any flight."""
    if controller not in CONTROLLERS:
        raise ConfigError(f"--controller {controller!r}: expected one of {', '.join(CONTROLLERS)}")
    if budget < 1:
        raise ConfigError(f"--budget {budget}: expected at least 1 evaluation")
    camp = load_campaign(campaign_path)
    runs = _training_runs(camp, controller)
    hold = hold_runs = None
    if holdout is not None:
        hold = load_campaign(holdout)
        hold_runs = _training_runs(hold, controller)
    params = tune_parameters(_campaign_profile(runs), controller)
    S, gens = budget_plan(budget, len(params))
    return _Plan(train=camp, runs=runs, hold=hold, hold_runs=hold_runs, params=params,
                 population=S, generations=gens)


def _initial_population(plan: _Plan, rng: np.random.Generator) -> np.ndarray:
    """(S, n) seeded Latin hypercube within the bounds, its first member the shipped gains
    (clipped into the bounds), a key with low == high pinned there."""
    from scipy.stats import qmc

    lo, hi = plan.bounds
    S = plan.population
    shipped = np.clip(np.array([p.shipped for p in plan.params]), lo, hi)
    init = qmc.scale(qmc.LatinHypercube(d=len(plan.params), rng=rng).random(S), lo, hi) \
        if np.all(hi > lo) else np.tile(lo, (S, 1))
    init = np.where(hi > lo, init, lo)
    init[0] = shipped
    return init


def _optimise(ev: "_Evaluator", plan: _Plan, init: np.ndarray, rng: np.random.Generator) -> None:
    """Spend the budget: differential evolution, each generation one batch (module docstring);
    a population below 5 is flown once."""
    from scipy.optimize import differential_evolution

    if plan.population < 5:
        ev.batch(list(init))
        return
    lo, hi = plan.bounds
    differential_evolution(
        lambda x: math.nan, list(zip(lo, hi)), strategy="best1bin", maxiter=plan.generations,
        popsize=1, init=init, tol=0.0, atol=0.0, mutation=(0.5, 1.0),
        recombination=0.7, rng=rng, polish=False, updating="deferred",
        workers=lambda func, xs: ev.batch(list(xs)))


@dataclass
class _Search:
    """What a tune has reached, kept as it goes so that an interruption keeps it."""

    ev: "_Evaluator | None" = None
    before: dict | None = None
    hold_before: dict | None = None
    hold_after: dict | None = None
    interrupted: bool = False


def _search(state: _Search, plan: _Plan, *, pool, folder: Path, bar, controller: str,
            init: np.ndarray, rng: np.random.Generator) -> None:
    """Fly the shipped profile, the optimisation and the held-out runs on one pool."""
    ev = state.ev = _Evaluator(train=plan.train, runs=plan.runs, controller=controller,
                               params=plan.params, pool=pool, folder=folder, bar=bar)
    bar.update(done=0, failed=0, force=True)
    # The shipped profile (no overlay), once, for the "before" figure.
    state.before = ev.fly([None], label="shipped")[0]
    bar.shipped = state.before["cost"]
    _optimise(ev, plan, init, rng)
    bar.close()
    best = ev.best()
    if plan.hold_runs is not None and best is not None:
        hev = _Evaluator(train=plan.hold, runs=plan.hold_runs, controller=controller,
                         params=plan.params, pool=pool, folder=folder,
                         bar=_progress_class()(2, len(plan.hold_runs), enabled=False))
        hev.batches = ev.batches
        state.hold_before, state.hold_after = hev.fly([None, ev.overlay(best[0])],
                                                      label="holdout", metrics=True)


def _clear_evaluations(folder: Path) -> None:
    """Empty DIR/tune-<controller>-evaluations of an earlier tune's batches."""
    for old in folder.glob("*.csv"):
        old.unlink()


def _report(state: _Search, plan: _Plan, tuned: Mapping[str, float], after: Mapping[str, Any],
            *, campaign_path, holdout, seed: int, budget: int, wall_time_s: float) -> dict:
    """The report tune-<controller>.json holds (before the output paths are added)."""
    ev = state.ev
    return {
        "controller": ev.controller, "training_campaign": str(campaign_path),
        "training_runs": len(plan.runs), "holdout_campaign": str(holdout) if holdout else None,
        "holdout_runs": len(plan.hold_runs) if plan.hold_runs else 0,
        "optimiser": {"method": "scipy.optimize.differential_evolution", "strategy": "best1bin",
                      "population": plan.population, "generations": plan.generations,
                      "seed": seed, "budget": budget, "evaluations_planned": plan.evaluations,
                      "evaluations": len(ev.history), "mutation": [0.5, 1.0],
                      "recombination": 0.7, "updating": "deferred", "polish": False},
        "cost_definition": {"h_scale_ft": H_SCALE_FT, "vt_scale_fps": VT_SCALE_FPS,
                            "effort_weight": EFFORT_WEIGHT, "load_free_g": LOAD_FREE_G,
                            "load_weight_per_g": LOAD_WEIGHT_PER_G, "fail_cost": FAIL_COST},
        "before": state.before, "after": after,
        "parameters": [{"key": p.key, "low": p.low, "high": p.high, "shipped": p.shipped,
                        "tuned": tuned[p.key]} for p in plan.params],
        "holdout_before": state.hold_before, "holdout_after": state.hold_after,
        "history": [c["cost"] for _, c in ev.history],
        "interrupted": state.interrupted, "wall_time_s": wall_time_s,
        "pool": ev.pool.description,
    }


def tune(campaign_path: str | Path, *, controller: str, budget: int = 200, seed: int = 0,
         out: str | Path = "runs/tune", workers: int | None = None, scheduler: str | None = None,
         holdout: str | Path | None = None, progress: bool = True,
         progress_stream=None) -> TuneResult:
    """Tune ``controller`` on the runs of a campaign file; write the overlay and the report.

    Raises
    ------
    ConfigError
        Bad budget, campaign, holdout campaign, tune bounds (before anything flies).
    """
    from autopilot.campaign.executor import open_pool

    wall0 = time.perf_counter()
    plan = _plan(campaign_path, controller=controller, budget=budget, holdout=holdout)
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    init = _initial_population(plan, rng)
    out = Path(out).resolve()
    folder = out / f"tune-{controller}-evaluations"
    folder.mkdir(parents=True, exist_ok=True)
    # One tune of a controller at a time in a folder: the second would delete and
    # interleave the first's evaluations and overwrite its overlay mid-write.
    with folder_lock("--out", folder):
        claim_outputs("--out", out, (f"tuned-{controller}.toml", f"tune-{controller}.json",
                                     f"tune-{controller}.md", f"tune-{controller}-convergence.png"))
        _clear_evaluations(folder)
        bar = _progress_class()(plan.evaluations + 1, len(plan.runs), enabled=progress,
                                stream=progress_stream)
        state = _Search()
        with signals_interrupt():     # SIGTERM and SIGHUP stop a tune as Ctrl-C does
            try:
                with open_pool(workers=workers, scheduler=scheduler) as pool:
                    _search(state, plan, pool=pool, folder=folder, bar=bar,
                            controller=controller, init=init, rng=rng)
            except (_Interrupted, KeyboardInterrupt):
                state.interrupted = True
            finally:
                bar.close()
        best = state.ev.best() if state.ev is not None else None
        wall = time.perf_counter() - wall0
        if best is None:
            return TuneResult(controller, None, None, None, math.nan, math.nan, {}, 0,
                              state.interrupted, wall, {})
        x_best, c_best = best
        tuned = {p.key: float(v) for p, v in zip(plan.params, x_best)}
        report = _report(state, plan, tuned, c_best, campaign_path=campaign_path,
                         holdout=holdout, seed=seed, budget=budget, wall_time_s=wall)
        paths = _write_outputs(out, controller, tuned, report)
        before = state.before["cost"] if state.before else math.nan
        return TuneResult(controller, paths[0], paths[1], paths[2], before, c_best["cost"],
                          tuned, len(state.ev.history), state.interrupted, wall, report)


def evaluate(campaign_path: str | Path, *, controller: str,
             overlays: Sequence[Mapping[str, Any] | str | Path | None], out: str | Path,
             workers: int | None = None, scheduler: str | None = None) -> list[dict[str, Any]]:
    """The cost (and parts, and step metrics) of each overlay (a table, an overlay file, or
    None for the shipped profile) over a campaign's runs flown by ``controller``."""
    from autopilot.campaign.executor import open_pool
    from autopilot.profile import load_gains

    camp = load_campaign(campaign_path)
    runs = _training_runs(camp, controller)
    tables = [o if o is None or isinstance(o, Mapping) else load_gains(o) for o in overlays]
    folder = Path(out).resolve()
    folder.mkdir(parents=True, exist_ok=True)
    with open_pool(workers=workers, scheduler=scheduler) as pool:
        ev = _Evaluator(train=camp, runs=runs, controller=controller, params=(), pool=pool,
                        folder=folder, bar=_progress_class()(len(tables), len(runs), enabled=False))
        return ev.fly(tables, label="evaluate", metrics=True)


# ------------------------------------------------------------------------------ outputs

def _replace_file(path: Path, text: str) -> None:
    write_output(None, path, text)   # whole or not at all, one writer at a time


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _write_outputs(out: Path, controller: str, tuned: Mapping[str, float],
                   report: Mapping[str, Any]) -> tuple[Path, Path, Path]:
    out.mkdir(parents=True, exist_ok=True)
    o = report["optimiser"]
    before = report["before"]["cost"] if report["before"] else math.nan
    header = (f"autopilot tune {report['training_campaign']} --controller {controller} "
              f"--budget {o['budget']} --seed {o['seed']}\n"
              f"training cost {before:.6g} (shipped) -> {report['after']['cost']:.6g} "
              f"(tuned), {o['evaluations']} evaluations"
              + (" (interrupted: the best so far)" if report["interrupted"] else "") +
              f"\nfly with: autopilot run SCENARIO --gains <this file>")
    overlay = out / f"tuned-{controller}.toml"
    _replace_file(overlay, scenario_toml(nest(tuned), header=header))

    png = out / f"tune-{controller}-convergence.png"
    _convergence_plot(report["history"], before, png, title=f"{controller}: best cost against evaluation")
    report = {**report, "overlay": str(overlay), "convergence_plot": str(png)}
    js = out / f"tune-{controller}.json"
    _replace_file(js, json_text(report, indent=1) + "\n")   # non-finite values as null

    lines = [f"# autopilot tune: {controller}", "",
             f"Training campaign `{report['training_campaign']}` ({report['training_runs']} runs); "
             f"{o['method']} ({o['strategy']}), population {o['population']}, "
             f"{o['generations']} generations, seed {o['seed']}: {o['evaluations']} of "
             f"{o['budget']} evaluations"
             + (" **(interrupted: the best point so far)**" if report["interrupted"] else "")
             + f"; {report['wall_time_s']:.0f} s wall on {report['pool']}.", "",
             "Cost (mean over the runs; module docstring of autopilot/tune.py): normalised ITAE "
             "of altitude and airspeed + 0.01 x total variation of elevator and throttle + "
             "max(0, dnz_max - 0.1 g) / g + 10 for a run that terminates or fails.", "",
             "| | cost | ITAE h | ITAE vt | effort | load | failed runs |", "|---|---|---|---|---|---|---|"]
    for name, c in (("training, shipped", report["before"]), ("training, tuned", report["after"]),
                    ("held-out, shipped", report["holdout_before"]),
                    ("held-out, tuned", report["holdout_after"])):
        if c:
            lines.append(f"| {name} | {_fmt(c['cost'])} | {_fmt(c['itae_h'])} | {_fmt(c['itae_vt'])} "
                         f"| {_fmt(c['effort'])} | {_fmt(c['load'])} | {c['failed']} |")
    lines += ["", "| key | bounds | shipped | tuned |", "|---|---|---|---|"]
    for p in report["parameters"]:
        lines.append(f"| `{p['key']}` | [{p['low']:g}, {p['high']:g}] | {p['shipped']:.6g} | "
                     f"{p['tuned']:.6g} |")
    if report["holdout_before"]:
        lines += ["", f"Held-out campaign `{report['holdout_campaign']}` ({report['holdout_runs']} "
                      "runs), median / worst:", "", "| metric | shipped | tuned |", "|---|---|---|"]
        for col in report["holdout_before"]["metrics"]:
            b, a = report["holdout_before"]["metrics"][col], report["holdout_after"]["metrics"][col]
            lines.append(f"| {col} | {_fmt(b['median'])} / {_fmt(b['worst'])} | "
                         f"{_fmt(a['median'])} / {_fmt(a['worst'])} |")
    elif report["holdout_campaign"]:
        lines += ["", "Held-out campaign not flown (interrupted)."]
    lines += ["", f"Overlay: `{overlay.name}`; convergence: ![convergence]({png.name})", ""]
    md = out / f"tune-{controller}.md"
    _replace_file(md, "\n".join(lines))
    return overlay, md, js


def _convergence_plot(history: Sequence[float], shipped: float, path: Path, *, title: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 3.6), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(111)
    h = np.asarray(history, dtype=float)
    n = np.arange(1, h.size + 1)
    ax.plot(n, h, ".", color="0.7", ms=3, label="evaluation")
    ax.plot(n, np.minimum.accumulate(h), "-", color="C0", label="best so far")
    if math.isfinite(shipped):
        ax.axhline(shipped, color="C3", ls="--", lw=1, label="shipped")
    ax.set_xlabel("evaluation")
    ax.set_ylabel("cost (mean over training runs)")
    if h.size and np.nanmax(h) > 20 * max(np.nanmin(h), 1e-9):
        ax.set_yscale("log")
    ax.set_title(title)
    ax.legend(loc="upper right")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    write_output(None, path, lambda f: fig.savefig(f, format="png"))


# ------------------------------------------------------------------------------ command line

def cmd_tune(a) -> int:
    """`autopilot tune` (its parser is in autopilot.cli)."""
    if a.workers is not None and a.scheduler is not None:
        raise ConfigError("--workers sets the size of the local pool; with --scheduler the "
                          "cluster's workers fly the runs: give one of them")
    if a.scheduler is not None:
        from autopilot.campaign.executor import probe_scheduler
        probe_scheduler(a.scheduler)    # before DIR is made: an unreachable cluster leaves nothing
    if a.holdout is not None:
        check_input_file("--holdout", a.holdout)
    given = a.out is not None   # an empty --out is a mistake, not the default
    out = check_folder("--out" if given else "--out (default)",
                       a.out if given else Path("runs") / f"tune-{Path(a.campaign).stem}")
    r = tune(a.campaign, controller=a.controller, budget=a.budget, seed=a.seed, out=out,
             workers=a.workers, scheduler=a.scheduler, holdout=a.holdout, progress=not a.quiet)
    if r.overlay_path is None:
        print("autopilot: interrupted before any evaluation finished: nothing written",
              file=sys.stderr)
        return 130
    print(f"{r.controller}: training cost {r.cost_before:.6g} (shipped) -> {r.cost_after:.6g} "
          f"(tuned) in {r.evaluations} evaluations, {r.wall_time_s:.0f} s")
    hb, ha = r.report.get("holdout_before"), r.report.get("holdout_after")
    if hb and ha:
        print(f"  held-out cost {hb['cost']:.6g} -> {ha['cost']:.6g}")
    print(f"  overlay: {r.overlay_path}\n  report: {r.report_path}")
    if r.interrupted:
        print("autopilot: interrupted: the overlay and report hold the best point so far",
              file=sys.stderr)
        return 130
    return 0
