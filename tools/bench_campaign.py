"""Benchmarks of `autopilot campaign` (issue 6 goals; figures, not tests).

1. Speed-up of 2 local workers over 1 on the same campaign (fly time, pool start-up left
   out; the best of --repeats).
2. A long campaign (--runs runs of --seconds simulated seconds each, MCAP logging on): its
   wall time, the closed loop's speed against raw JSBSim stepping, and the resident memory of
   every worker process sampled twice a second: the peak, and how it moves from the first
   tenth of the campaign to the last (flat means no growth per run).

    /work/venv/bin/python tools/bench_campaign.py                  # 1000 runs x 60 s
    /work/venv/bin/python tools/bench_campaign.py --runs 300 --json

The machine is shared: the speed-up is a ratio of best-of-N fly times, and the raw JSBSim
figure is measured in this process just before.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from autopilot.campaign.spec import load_campaign  # noqa: E402
from autopilot.campaign.executor import read_results, run_campaign  # noqa: E402

CAMPAIGN = """
[campaign]
name = "bench"
base = "{base}"
seed = 6

[override.scenario]
duration_s = {seconds}

[[axis]]
key = "scenario.controller"
values = ["fpid-lqr", "fpid", "pid", "pid-lqr"]

[monte_carlo]
count = {draws}

[[monte_carlo.vary]]
key = "mass.pointmass_lbs"
uniform = [120.0, 400.0]

[[monte_carlo.vary]]
key = "atmosphere.wind_down_fps"
normal = [0.0, 1.0]
clip = [-3.0, 3.0]
"""


def _write_campaign(folder: Path, *, runs: int, seconds: float) -> Path:
    base = REPO / "scenarios" / "paper" / "altitude_step.toml"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"bench-{runs}.toml"
    path.write_text(CAMPAIGN.format(base=base, seconds=seconds, draws=max(1, math.ceil(runs / 4))))
    return path


def raw_jsbsim_s_per_sim_s(seconds: float = 60.0, repeats: int = 3) -> float:
    """Wall seconds per simulated second of bare FGFDMExec.run() on the trimmed c172p."""
    from autopilot.plant.session import JSBSimSession
    from autopilot.plant.trim import trim
    from autopilot.profile import load_profile

    best = math.inf
    for _ in range(repeats):
        with JSBSimSession(load_profile("c172p")) as s:
            trim(s, altitude_ft=5000.0, airspeed_kts=100.0, gamma_deg=0.0)
            run = s.fdm.run
            n = int(seconds * s.rate_hz)
            t0 = time.perf_counter()
            for _ in range(n):
                run()
            best = min(best, (time.perf_counter() - t0) / seconds)
    return best


def run_cost_split(folder: Path, repeats: int = 3) -> dict:
    """A run's fixed cost (profile, trim, linearise, log set-up) and its cost per simulated
    second, from the best of ``repeats`` runs of 10 s and 60 s in this process, logging on."""
    from autopilot.loop import run_scenario
    from autopilot.scenario import load_scenario

    s = load_scenario(REPO / "scenarios" / "paper" / "altitude_step.toml")
    best = {}
    for d in (10.0, 60.0):
        sd = s.with_options(**{"scenario.duration_s": d})
        times = []
        for _ in range(repeats + 1):       # the first one warms the compiled kernels
            t0 = time.perf_counter()
            run_scenario(sd, log_path=folder / "split.mcap")
            times.append(time.perf_counter() - t0)
        best[d] = min(times[1:])
    per_sim_s = (best[60.0] - best[10.0]) / 50.0
    return {"run_10s_s": best[10.0], "run_60s_s": best[60.0], "loop_wall_s_per_sim_s": per_sim_s,
            "fixed_s_per_run": best[10.0] - 10.0 * per_sim_s}


class _RssSampler(threading.Thread):
    """RSS of this process's worker children (Dask's spawned processes), every 0.5 s."""

    def __init__(self, results: Path) -> None:
        super().__init__(daemon=True)
        self.results = results
        self.samples: list[tuple[float, int, int, float]] = []   # t, pid, rows done, rss MB
        self.stop = threading.Event()
        self.me = psutil.Process()

    def run(self) -> None:
        while not self.stop.wait(0.5):
            try:
                done = max(0, sum(1 for _ in open(self.results)) - 1)
            except OSError:
                done = 0
            for p in self.me.children(recursive=True):
                try:
                    if "spawn_main" in " ".join(p.cmdline()):
                        self.samples.append((time.monotonic(), p.pid, done, p.memory_info().rss / 2**20))
                except psutil.Error:
                    pass


def _fly_serially(tasks: list) -> float:
    """Fly campaign tasks one after the other in this process, as a worker would, without Dask."""
    from autopilot.campaign.worker import fly

    fly(tasks[0])                          # warm: imports, compiled kernels
    t0 = time.perf_counter()
    for t in tasks:
        assert fly(t).status == "ok"
    return time.perf_counter() - t0


def serial_cache(folder: Path, *, runs: int, seconds: float) -> dict:
    """The campaign's runs flown one after the other in this process, each twice in a row,
    cache off then cache on (a fresh memory cache and a fresh DIR/cache: misses and hits as
    the campaign meets them), with the worker function itself. CPU seconds
    (time.process_time) as well as wall: on a machine shared with other jobs the CPU time of
    this one process is the figure the load disturbs least. The bare-loop reference is raw
    JSBSim stepping measured the same way, interleaved."""
    import dataclasses

    from autopilot.campaign.worker import RunTask, fly
    from autopilot.plant import cache as pc

    camp = load_campaign(_write_campaign(folder, runs=runs, seconds=seconds))
    tasks = [RunTask(run_id=r.run_id, scenario_path=str(folder / f"{r.run_id}.toml"),
                     scenario_text=r.toml, log_path=str(folder / f"{r.run_id}.mcap"))
             for r in camp.runs]
    pc._caches.clear()
    fly(dataclasses.replace(tasks[0], cache=False))        # warm
    tot = {"off_cpu_s": 0.0, "on_cpu_s": 0.0, "off_wall_s": 0.0, "on_wall_s": 0.0,
           "raw_cpu_s": 0.0}
    for i, t in enumerate(tasks):
        for on in (False, True):
            c0, w0 = time.process_time(), time.perf_counter()
            r = fly(dataclasses.replace(t, cache=on, cache_dir=str(folder / "cache") if on else None))
            assert r.status == "ok", r
            side = "on" if on else "off"
            tot[f"{side}_cpu_s"] += time.process_time() - c0
            tot[f"{side}_wall_s"] += time.perf_counter() - w0
        if i % 4 == 0:      # raw JSBSim, the same simulated time, every fourth run
            c0 = time.process_time()
            raw_jsbsim_s_per_sim_s(seconds, repeats=1)
            tot["raw_cpu_s"] += (time.process_time() - c0) * 4
    cache = pc._cache_for(folder / "cache")
    return {"runs": len(tasks), "sim_s_per_run": seconds, **tot,
            "cpu_speedup": tot["off_cpu_s"] / tot["on_cpu_s"],
            "wall_speedup": tot["off_wall_s"] / tot["on_wall_s"],
            "hits": cache.hits, "misses": cache.misses, "disk_hits": cache.disk_hits,
            "on_vs_raw_cpu": tot["raw_cpu_s"] / tot["on_cpu_s"],
            "off_vs_raw_cpu": tot["raw_cpu_s"] / tot["off_cpu_s"]}


def _ratio_stats(t1: list[float], t2: list[float]) -> dict:
    pairs = [a / b for a, b in zip(t1, t2)]
    return {"best_1": min(t1), "best_2": min(t2), "speedup_of_bests": min(t1) / min(t2),
            "median_pair_speedup": float(np.median(pairs)), "pair_speedups": pairs}


def machine_ceiling(folder: Path, *, runs: int, seconds: float, repeats: int) -> dict:
    """What the machine gives without any campaign machinery: the speed-up campaign's runs
    flown in a loop by 1 bare process, then by 2 side by side (half each), with the worker
    function itself; interleaved, ``repeats`` pairs."""
    import multiprocessing as mp

    from autopilot.campaign.worker import RunTask

    camp = load_campaign(_write_campaign(folder, runs=runs, seconds=seconds))
    tasks = [RunTask(run_id=r.run_id, scenario_path=str(folder / f"{r.run_id}.toml"),
                     scenario_text=r.toml, log_path=str(folder / f"{r.run_id}.mcap"))
             for r in camp.runs]
    # One BLAS thread per process, as Dask's nanny sets for its workers: OpenBLAS otherwise
    # spins a thread per core in the trim and the LQR design, and one "process" uses two cores.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    ctx = mp.get_context("spawn")
    t1: list[float] = []
    t2: list[float] = []
    for _ in range(repeats):
        with ctx.Pool(1) as pool:
            t1.append(pool.map(_fly_serially, [tasks])[0])
        with ctx.Pool(2) as pool:
            t2.append(max(pool.map(_fly_serially, [tasks[0::2], tasks[1::2]], chunksize=1)))
    return {"runs": len(tasks), **_ratio_stats(t1, t2)}


def speedup(folder: Path, *, runs: int, seconds: float, repeats: int) -> dict:
    """Fly time of the same campaign on 1 and on 2 local workers, interleaved, ``repeats`` pairs."""
    path = _write_campaign(folder, runs=runs, seconds=seconds)
    camp = load_campaign(path)
    times: dict[int, list[float]] = {1: [], 2: []}
    for k in range(repeats):
        for workers in (1, 2):
            r = run_campaign(camp, out=folder / f"speed-{workers}-{k}", workers=workers, progress=False)
            assert r.done == r.total
            times[workers].append(r.fly_time_s)
    return {"runs": len(camp.runs), "sim_s_per_run": seconds, **_ratio_stats(times[1], times[2])}


def long_campaign(folder: Path, *, runs: int, seconds: float, workers: int, cache: bool = True,
                  tag: str = "long") -> dict:
    path = _write_campaign(folder, runs=runs, seconds=seconds)
    camp = load_campaign(path)
    out = folder / tag
    sampler = _RssSampler(out / "results.csv")
    sampler.start()
    me = psutil.Process()
    try:
        r = run_campaign(camp, out=out, workers=workers, progress=True, cache=cache)
    finally:
        sampler.stop.set()
        sampler.join()
    _, rows = read_results(out / "results.csv")
    wall = np.array([float(x["wall_time_s"]) for x in rows])
    sim = np.array([float(x["sim_time_s"]) for x in rows])
    by_pid: dict[int, list[tuple[int, float]]] = {}
    for _, pid, done, mb in sampler.samples:
        by_pid.setdefault(pid, []).append((done, mb))
    mem = {}
    n = len(rows)
    for pid, series in by_pid.items():
        tenths = [[mb for d, mb in series if k * n / 10 <= d < (k + 1) * n / 10 or k == 9 and d >= n]
                  for k in range(10)]
        mem[pid] = {"peak_mb": max(mb for _, mb in series),
                    "max_mb_per_tenth": [max(t) if t else None for t in tenths],
                    "samples": len(series)}
    log_bytes = sum(f.stat().st_size for f in (out / "runs").glob("*.mcap"))
    cache_files = len(list((out / "cache").glob("*.npz"))) if (out / "cache").is_dir() else 0
    return {"runs": n, "sim_s_per_run": seconds, "workers": workers, "ok": r.ok, "failed": r.failed,
            "cache": cache, "cache_entries": cache_files, "linearised": r.linearised,
            "wall_s": r.wall_time_s, "fly_s": r.fly_time_s,
            "runs_per_s": n / r.fly_time_s, "median_run_wall_s": float(np.median(wall)),
            "sim_s_per_wall_s_per_worker": float(sim.sum() / wall.sum()),
            "mcap_mb": log_bytes / 2**20, "workers_memory": mem,
            "campaign_process_rss_mb": me.memory_info().rss / 2**20}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000, help="runs of the long campaign")
    ap.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per run")
    ap.add_argument("--speedup-runs", type=int, default=80)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)))
    ap.add_argument("--out", help="keep the campaign folders here (default: a temporary folder)")
    ap.add_argument("--skip-speedup", action="store_true")
    ap.add_argument("--no-cache", action="store_true",
                    help="fly the long campaign without the linearisation cache")
    ap.add_argument("--cache-pairs", type=int, default=0,
                    help="fly the long campaign 2N times, cache off and on alternately, instead "
                         "of once (the ratio of wall times, same machine load)")
    ap.add_argument("--serial-cache", type=int, default=0, metavar="N",
                    help="only fly N campaign runs serially in this process, cache off and on "
                         "in turn, and print CPU and wall seconds of each side")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.serial_cache:
        with tempfile.TemporaryDirectory(prefix="bench-cache-") as tmp:
            print(json.dumps(serial_cache(Path(tmp), runs=a.serial_cache, seconds=a.seconds), indent=1))
        return 0

    with tempfile.TemporaryDirectory(prefix="bench-campaign-") as tmp:
        folder = Path(a.out) if a.out else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        raw = raw_jsbsim_s_per_sim_s()
        res: dict = {"raw_jsbsim_wall_s_per_sim_s": raw, "cores": len(os.sched_getaffinity(0))}
        res["split"] = run_cost_split(folder)
        res["split"]["loop_vs_raw_jsbsim"] = raw / res["split"]["loop_wall_s_per_sim_s"]
        if not a.skip_speedup:
            res["ceiling"] = machine_ceiling(folder / "ceiling", runs=a.speedup_runs,
                                             seconds=a.seconds, repeats=a.repeats)
            res["speedup"] = speedup(folder / "speedup", runs=a.speedup_runs, seconds=a.seconds,
                                     repeats=a.repeats)
        if a.runs == 0:
            return _print(res, a)
        if a.cache_pairs > 0:
            pairs = []
            for k in range(a.cache_pairs):
                pair = {}
                for cache in (False, True):
                    pair[cache] = long_campaign(folder / "long", runs=a.runs, seconds=a.seconds,
                                                workers=a.workers, cache=cache,
                                                tag=f"long-{'on' if cache else 'off'}-{k}")
                pairs.append(pair)
            res["cache_pairs"] = [{"off_wall_s": p[False]["wall_s"], "on_wall_s": p[True]["wall_s"],
                                   "off_fly_s": p[False]["fly_s"], "on_fly_s": p[True]["fly_s"],
                                   "speedup": p[False]["fly_s"] / p[True]["fly_s"],
                                   "cache_entries": p[True]["cache_entries"]} for p in pairs]
            res["long"] = pairs[-1][True]
        else:
            res["long"] = long_campaign(folder / "long", runs=a.runs, seconds=a.seconds,
                                        workers=a.workers, cache=not a.no_cache)
        # (raw wall per simulated second) x (simulated seconds a worker flies per wall second)
        res["long"]["closed_loop_vs_raw_jsbsim"] = raw * res["long"]["sim_s_per_wall_s_per_worker"]
    return _print(res, a)


def _print(res: dict, a) -> int:
    raw = res["raw_jsbsim_wall_s_per_sim_s"]
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    print(f"raw JSBSim c172p: {raw * 1e3:.3f} ms wall per simulated second "
          f"({1 / raw:.0f}x real time)")
    P = res["split"]
    print(f"one run in this process, logging on: {P['fixed_s_per_run'] * 1e3:.0f} ms fixed (profile, "
          f"trim, linearise) + {P['loop_wall_s_per_sim_s'] * 1e3:.2f} ms per simulated second: the "
          f"frame loop runs at {P['loop_vs_raw_jsbsim']:.2f} of raw JSBSim speed")
    if "speedup" in res:
        C, S = res["ceiling"], res["speedup"]
        for label, X, one, two in (("machine ceiling (bare loop, no campaign)", C, "process", "processes"),
                                   ("campaign", S, "worker", "workers")):
            print(f"{label}, {X['runs']} runs x {a.seconds:g} s, {a.repeats} interleaved pairs: "
                  f"best 1 {one} {X['best_1']:.2f} s, best 2 {two} {X['best_2']:.2f} s -> "
                  f"{X['speedup_of_bests']:.2f}x (median of pairs {X['median_pair_speedup']:.2f}x; "
                  f"pairs {' '.join(f'{p:.2f}' for p in X['pair_speedups'])})")
    if "long" not in res:
        return 0
    for k, cp in enumerate(res.get("cache_pairs", ())):
        print(f"cache pair {k + 1}: {a.runs} runs x {a.seconds:g} s: cache off {cp['off_wall_s']:.1f} s "
              f"wall ({cp['off_fly_s']:.1f} s flying), on {cp['on_wall_s']:.1f} s wall "
              f"({cp['on_fly_s']:.1f} s flying; {cp['cache_entries']} operating points): "
              f"{cp['speedup']:.2f}x")
    L = res["long"]
    print(f"long campaign: {L['runs']} runs x {L['sim_s_per_run']:g} s on {L['workers']} workers, "
          f"cache {'on' if L['cache'] else 'off'}, logging on: {L['wall_s']:.1f} s wall ({L['fly_s']:.1f} s flying, "
          f"{L['runs_per_s']:.2f} runs/s), {L['ok']} ok, {L['failed']} failed, "
          f"MCAPs {L['mcap_mb']:.0f} MB; {L['linearised']} operating points trimmed and linearised "
          f"({L['cache_entries']} in the cache)")
    print(f"  a run: median {L['median_run_wall_s'] * 1e3:.0f} ms wall on its worker (trim, "
          f"linearise, fly, log); closed loop at {L['closed_loop_vs_raw_jsbsim']:.2f} of raw "
          f"JSBSim speed, counting everything a run does")
    for pid, m in L["workers_memory"].items():
        tenths = " ".join("-" if v is None else f"{v:.0f}" for v in m["max_mb_per_tenth"])
        print(f"  worker {pid}: peak RSS {m['peak_mb']:.0f} MB; max RSS per tenth of the campaign "
              f"[{tenths}] MB ({m['samples']} samples)")
    print(f"  campaign process RSS at the end {L['campaign_process_rss_mb']:.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
