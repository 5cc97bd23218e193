"""Benchmark the fuzzy-PID hot path: surface lookup, FuzzyPID.step, PID.step, engine, surface.

Usage: python tools/bench_fuzzy.py [--repeat N] [--json]

Each time is the minimum over repeats (the machine is shared: the minimum is the least noisy
estimate of the cost), per call, in microseconds; the surface error is measured against the
exact engine on seeded random inputs.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
import timeit

import numpy as np

from autopilot.controllers.fuzzy import (
    SURFACE_ERROR_BOUND,
    FuzzyEngine,
    FuzzySurface,
    load_rule_table,
)
from autopilot.controllers.fuzzy_pid import FuzzyPID
from autopilot.controllers.pid import PID, PIDGains

__all__ = ["main"]


def _per_call_us(fn, inputs: list, *, repeat: int, number: int = 20) -> float:
    """Minimum over repeats of the cost of fn(x) for x in inputs, less the loop's own cost."""

    def loop(f=fn, xs=inputs) -> None:
        for x in xs:
            f(x)

    def empty(xs=inputs) -> None:
        for x in xs:
            pass

    t = min(timeit.repeat(loop, number=number, repeat=repeat))
    t0 = min(timeit.repeat(empty, number=number, repeat=repeat))
    return (t - t0) / number / len(inputs) * 1e6


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=7, help="repeats (the minimum is kept)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)

    t = time.perf_counter()
    engine = FuzzyEngine(load_rule_table())
    surface = FuzzySurface(engine, cache_dir=None)        # computed, as with no disk cache
    build_s = time.perf_counter() - t
    with tempfile.TemporaryDirectory() as d:
        FuzzySurface(engine, cache_dir=d)                 # computed and stored
        t = time.perf_counter()
        read = FuzzySurface(engine, cache_dir=d)          # read back
        read_s = time.perf_counter() - t
    assert read.from_cache and read.values.tobytes() == surface.values.tobytes()

    rng = np.random.default_rng(0)
    pairs = [tuple(p) for p in rng.uniform(-1.2, 1.2, (1000, 2)).tolist()]
    errors = rng.uniform(-150.0, 150.0, 1000).tolist()
    k0, s = PIDGains(1.0, 0.5, 0.2), PIDGains(0.5, 0.25, 0.1)
    fpid = FuzzyPID(k0=k0, s=s, e_scale=100.0, de_scale=20.0, dt=1 / 120, u_min=-1.0,
                    u_max=1.0, tau_d=0.05)
    pid = PID(gains=k0, dt=1 / 120, u_min=-1.0, u_max=1.0, tau_d=0.05)
    lookup = surface.lookup

    x = rng.uniform(-1.0, 1.0, (20000, 2))
    t = time.perf_counter()
    exact = engine.evaluate(x[:, 0], x[:, 1])
    engine_us = (time.perf_counter() - t) / len(x) * 1e6
    err = np.abs(surface.evaluate(x[:, 0], x[:, 1]) - exact).max(axis=0)

    results = {
        "surface_lookup_us": _per_call_us(lambda p: lookup(p[0], p[1]), pairs, repeat=args.repeat),
        "fuzzy_pid_step_us": _per_call_us(fpid.step, errors, repeat=args.repeat),
        "fuzzy_pid_step_measured_rate_us": _per_call_us(
            lambda e: fpid.step(e, de=0.5), errors, repeat=args.repeat
        ),
        "pid_step_us": _per_call_us(pid.step, errors, repeat=args.repeat),
        "engine_evaluate_us_per_input": engine_us,
        "surface_build_s": build_s,
        "surface_cache_read_s": read_s,
        "surface_points": surface.n,
        "surface_max_error": dict(zip(("dKp", "dKi", "dKd"), err.tolist())),
        "surface_error_bound": SURFACE_ERROR_BOUND,
    }
    if args.json:
        print(json.dumps(results))
    else:
        for key, value in results.items():
            if isinstance(value, dict):
                value = ", ".join(f"{k} {v:.4f}" for k, v in value.items())
            elif isinstance(value, float) and not math.isnan(value):
                value = f"{value:.3f}"
            print(f"{key:34s} {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
