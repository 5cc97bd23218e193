"""`autopilot bench`: raw JSBSim stepping against the closed loop, in one process, as ratios.

The machine is shared and noisy, so raw and closed-loop measurements alternate, each ratio
is the median of its interleaved pairs, and the figure that matters is the ratio closed/raw
measured in the same run. Also: a run's fixed cost with and without the linearisation cache,
and the peak memory of a 30-minute flight with logging (in a fresh child process).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import copy
import struct
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
from mcap.well_known import MessageEncoding, SchemaEncoding

from autopilot.log.writer import (_CDR_LE, DEFAULT_CHUNK_SIZE_BYTES, Compression, RunLogWriter,
                                  _check_topics, ros2msg_schema, schema_name)
from autopilot import frame
from autopilot.estimation import kernels
from autopilot.kernel_cache import cache_on_sources, kernel
from autopilot.plant import native
from autopilot.plant.linearise import linearise
from autopilot.plant.session import JSBSimSession
from autopilot.plant.trim import trim
from autopilot.profile import load_profile

__all__ = ["run_bench", "raw_steps_per_s", "trim_linearise_s", "closed_loop_steps_per_s",
           "prepare_s", "fixed_cost_s", "flight_peak_rss_mb", "RSS_FLIGHT_S", "design_point",
           "frame_profile_us", "BENCH_TOPICS", "LogCost", "measure_frame_cost",
           "benchmark_frame_us"]


def design_point(aircraft: str = "c172p") -> tuple[float, float]:
    """The operating point every figure here is measured at: the profile's [design_point]
    (altitude ft, KCAS)."""
    p = load_profile(aircraft)
    return p.design_altitude_ft, p.design_airspeed_kts


def raw_steps_per_s(seconds: float, *, aircraft: str = "c172p") -> float:
    h, v = design_point(aircraft)
    with JSBSimSession(load_profile(aircraft)) as s:
        trim(s, altitude_ft=h, airspeed_kts=v)
        run = s.fdm.run
        n = int(seconds * s.rate_hz)
        t0 = time.perf_counter()
        for _ in range(n):
            run()
        return n / (time.perf_counter() - t0)


def trim_linearise_s(*, aircraft: str = "c172p") -> float:
    h, v = design_point(aircraft)
    t0 = time.perf_counter()
    with JSBSimSession(load_profile(aircraft)) as s:
        t = trim(s, altitude_ft=h, airspeed_kts=v)
        linearise(s, t)
    return time.perf_counter() - t0


def closed_loop_steps_per_s(seconds: float, *, controller: str = "fpid-lqr", estimator: str = "none",
                            log: bool = True, frames_only: bool = False,
                            sensors: bool | None = None) -> float:
    """Steps per second of a flight of `_bench_scenario` (trim and linearisation excluded;
    the log's header and attachments and the run's metrics included), or with
    ``frames_only`` of its frames alone (the frame loop and the log's chunks: the steady cost
    a longer flight tends to). RuntimeError for a flight that ended early."""
    import tempfile
    from pathlib import Path

    from autopilot import loop

    s = _bench_scenario(seconds, controller=controller, estimator=estimator, sensors=sensors)
    profile, t0, model, lateral, session = loop.prepare(s)
    with tempfile.TemporaryDirectory() as d:
        try:
            start = time.perf_counter()
            r = loop._fly(s, profile, t0, model, session, log_path=Path(d) / "bench.mcap", log=log, wall0=start,
                          lateral=lateral)
            elapsed = time.perf_counter() - start
        finally:
            session.close()
    if r.terminated is not None:        # a figure of a flight that did not fly is no figure
        raise RuntimeError(f"the bench's flight ({controller}, estimator {estimator}) ended "
                           f"early: {r.terminated}")
    return r.frames / (r.frame_loop_s if frames_only else elapsed)


def frame_profile_us(frames: int = 20000, repeats: int = 5) -> dict[str, dict[str, float]]:
    """Where a frame's microseconds go (fpid-lqr on the true state, a trimmed c172p): each part
    of the loop timed alone, best of ``repeats`` means over ``frames`` calls, both ways the
    loop can call JSBSim: ``"compiled"`` (`autopilot.frame.fly_truth`: JSBSim's C++ entry
    points from numba, what a run flies where `autopilot.plant.native.bind` finds them) and
    ``"python"`` (JSBSim's Python API, one numba call a frame)."""
    from autopilot import loop
    from autopilot.controllers.autopilots import build_autopilot

    s = _bench_scenario(frames / 120.0)
    profile, t0, model, lateral, session = loop.prepare(s)
    try:
        nodes = [session.node(p) for p in loop._READ]
        gets = [nd.get_double_value for nd in nodes]
        g = tuple(gets)
        wnodes = [session.node(p) for p in (profile.elevator_cmd, profile.throttle_cmd,
                                            profile.aileron_cmd, profile.rudder_cmd)]
        sets = [nd.set_double_value for nd in wnodes]
        ap = build_autopilot("fpid-lqr", profile, model, dt=session.dt_s)
        h_ref, v_ref = loop.reference_schedule(s, t0, frames, session.dt_s)
        plan = frame.FramePlan(s, profile, t0, t0, session.dt_s, frames, ap=ap, hold=None,
                               shaper=None, vs_sel=None, h_ref=h_ref, v_ref=v_ref, sched=None,
                               el_hold=None, thr_hold=None, el_pulse=None)
        st, pa, tab, aux, stab, table = plan.args
        x = [f() for f in gets]
        kern = frame.frame_truth
        run = session.fdm.run
        nat = native.bind(session.fdm, nodes, wnodes)

        def reads():
            for _ in range(frames):
                for f in g:
                    f()

        def call():
            for k in range(frames):
                kern(st, pa, tab, aux, stab, table, k, *x)

        def writes():
            v = x[0] * 0.0
            for _ in range(frames):
                for f in sets:
                    f(v)

        def step():
            for _ in range(frames):
                run()

        parts = {"python": (("17 property reads", reads), ("the compiled frame call", call),
                            ("4 command writes", writes), (RUN, step))}
        if nat is not None:
            jsb = nat.jsb
            # The same trimmed commands written back: the flight is not disturbed.
            cmd = np.array([nd.get_double_value() for nd in wnodes])
            parts["compiled"] = (
                ("17 property reads", lambda: _native_reads(jsb, frames)),
                ("the frame (no dispatch)", lambda: _native_frames(st, pa, tab, aux, stab, table,
                                                                   frames, np.array(x))),
                ("4 command writes", lambda: _native_writes(jsb, cmd, frames)),
                (RUN, lambda: _native_runs(jsb, frames)))
        out = {}
        for way, fns in parts.items():
            out[way] = {}
            for name, fn in fns:
                fn()        # compiled helpers: loaded before they are timed
                best = math.inf
                for _ in range(repeats):
                    t = time.perf_counter()
                    fn()
                    best = min(best, (time.perf_counter() - t) / frames)
                out[way][name] = best * 1e6
        return out
    finally:
        session.close()


# The compiled loop's parts, each alone (frame_profile_us): probes of the bench, not laws.
# Keyed on the sources they reach (autopilot.kernel_cache), as the frame kernels are.

@cache_on_sources
@kernel
def _native_reads(jsb, n):
    acc = 0.0
    for _ in range(n):
        acc += frame._state(jsb)[0]
    return acc


@cache_on_sources
@kernel
def _native_writes(jsb, cmd, n):
    for _ in range(n):
        for i in range(4):
            native.set_double(jsb[native.SET], jsb[native.WRITES + i], cmd[i])


@cache_on_sources
@kernel
def _native_runs(jsb, n):
    for _ in range(n):
        native.run(jsb[native.RUN], jsb[native.FDM])


@cache_on_sources
@kernel
def _native_frames(st, pa, tab, aux, stab, cols, n, x):
    for k in range(n):
        frame.frame_truth(st, pa, tab, aux, stab, cols, k, x[0], x[1], x[2], x[3], x[4], x[5],
                          x[6], x[7], x[8], x[9], x[10], x[11], x[12], x[13], x[14], x[15], x[16])


def _paper_noise() -> dict:
    """The sensors and AUKF tuning of the paper's noise experiment (scenarios/paper/noise_aukf.toml)."""
    from autopilot.scenario import load_scenario

    s = load_scenario(Path(__file__).resolve().parent.parent / "scenarios" / "paper" / "noise_aukf.toml")
    return {"sensors": {"noise_std": dict(s.noise_std)}, "estimator": dict(s.estimator_options)}


def _bench_scenario(seconds: float, *, controller: str = "fpid-lqr", estimator: str = "none",
                    sensors: bool | None = None):
    """The bench's flight: a +100 ft step at 1 s (or half-way) from the design point. With
    ``sensors`` (default: with an estimator) the paper's noisy sensors, and an estimator
    the paper's tuning of it; without one the controller flies the raw measurements."""
    from autopilot.scenario import scenario_from_dict

    doc = {"scenario": {"name": "bench", "controller": controller, "estimator": estimator,
                        "duration_s": seconds, "seed": 1},
           "trim": dict(zip(("altitude_ft", "airspeed_kts"), design_point())),
           "reference": [{"signal": "h_ft", "kind": "step", "t_s": min(1.0, seconds / 2),
                          "change": 100.0}]}
    if estimator != "none" if sensors is None else sensors:
        noise = _paper_noise()
        doc["sensors"] = noise["sensors"]
        if estimator != "none":
            doc["estimator"] = noise["estimator"]
    return scenario_from_dict(doc, source="<bench>")


def prepare_s(*, cache) -> tuple[float, float]:
    """Wall and CPU seconds of `loop.prepare` (profile, session, trim, both linearisations
    or a hit). The CPU time of this process is what a shared machine's load disturbs least."""
    from autopilot import loop

    s = _bench_scenario(10.0)
    t0, c0 = time.perf_counter(), time.process_time()
    session = loop.prepare(s, cache=cache)[-1]
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    session.close()
    return elapsed, cpu


def fixed_cost_s(repeats: int, *, folder: str | Path) -> dict[str, tuple[float, float]]:
    """A run's fixed cost (wall, CPU seconds) without the cache, on a memory hit and on a
    disk hit (a fresh worker), the best of ``repeats`` each, interleaved."""
    from autopilot.plant.cache import LinearisationCache

    memory = LinearisationCache()
    prepare_s(cache=memory)                      # fill it
    LinearisationCache(folder).put(*_only(memory))
    best = {k: (math.inf, math.inf) for k in ("no cache", "memory hit", "disk hit")}

    def keep(k, v):
        best[k] = (min(best[k][0], v[0]), min(best[k][1], v[1]))

    for _ in range(repeats):
        keep("no cache", prepare_s(cache=False))
        keep("memory hit", prepare_s(cache=memory))
        keep("disk hit", prepare_s(cache=LinearisationCache(folder)))
    return best


def _only(cache):
    (key, lin), = cache._memory.items()
    return key, lin


#: The part of `frame_profile_us` that is JSBSim's own step.
RUN = "JSBSim's run()"

#: The long flight of the memory figure: 30 simulated minutes, logging on.
RSS_FLIGHT_S = 1800.0


def flight_peak_rss_mb(duration_s: float = RSS_FLIGHT_S, *, log: bool = True) -> dict[str, float]:
    """Peak resident memory (MB) of a fresh process that flies one fpid-lqr flight of
    ``duration_s`` with MCAP logging, and of one that flies 1 s (the fixed footprint:
    Python, JSBSim, numba, the libraries), and the long flight's ``frames``; with ``log``,
    also of a fresh process that reads the long flight's log back (`read_run_log`:
    ``read``, ``read_s``, ``log_mb``)."""
    import json
    import subprocess
    import sys
    import tempfile

    out = {}

    def child(code: str) -> dict:
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        return json.loads(p.stdout.strip().splitlines()[-1])

    def fly(seconds: float, path: str) -> dict:
        return child("from autopilot.bench import _rss_child; "
                     f"_rss_child({seconds!r}, log={log!r}, path={path!r})")

    with tempfile.TemporaryDirectory() as d:
        long_log = str(Path(d) / "flight.mcap")
        out["baseline_1s"] = fly(1.0, str(Path(d) / "baseline_1s.mcap"))["vmhwm_mb"]
        flight = fly(duration_s, long_log)
        out["flight"], out["frames"] = flight["vmhwm_mb"], flight["frames"]
        if log:
            r = child(f"from autopilot.bench import _read_child; _read_child({long_log!r})")
            out.update(read=r["vmhwm_mb"], read_s=r["seconds"], log_mb=r["log_mb"])
    import resource

    # ru_maxrss of the children (kB on Linux): the largest of them, the long flight's.
    out["children_ru_maxrss_mb"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    out["duration_s"] = duration_s
    return out


def _vmhwm_mb() -> float:
    """This process's peak resident memory (the kernel's high-water mark), MB."""
    return next(int(line.split()[1]) for line in open("/proc/self/status")
                if line.startswith("VmHWM")) / 1024


def _rss_child(duration_s: float, *, log: bool = True, path: str) -> None:
    """In a child process: fly once, the log at ``path``, and print {"vmhwm_mb": ...}."""
    import json

    from autopilot.loop import run_scenario

    s = _bench_scenario(duration_s)
    r = run_scenario(s, log_path=Path(path), log=log)
    if r.terminated is not None:        # a figure of a flight that did not fly is no figure
        raise RuntimeError(f"the bench's flight ended early: {r.terminated}")
    print(json.dumps({"vmhwm_mb": _vmhwm_mb(), "frames": r.frames}))


def _read_child(path: str) -> None:
    """In a child process: read a run log back whole and print its peak memory and seconds."""
    import json

    from autopilot.log.reader import read_run_log

    t0 = time.perf_counter()
    log = read_run_log(path)
    seconds = time.perf_counter() - t0
    if log.damaged is not None or log.truncated:
        raise RuntimeError(f"{path}: the bench's log does not read whole: {log.damaged}")
    print(json.dumps({"vmhwm_mb": _vmhwm_mb(), "seconds": seconds,
                      "log_mb": Path(path).stat().st_size / 2**20}))


def run_bench(*, seconds: float = 30.0, repeats: int = 3, rss: bool = True) -> int:
    """Print the figures. Raw and closed-loop measurements alternate (raw, closed, raw,
    closed, ...), so a load that drifts during the bench biases neither side of a ratio; each
    ratio is the median of its pairs, with the best of each side beside it."""
    import statistics
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        fixed = fixed_cost_s(repeats, folder=Path(d) / "cache")
    h, v = design_point()
    print(f"run fixed cost (loop.prepare: session, trim, both linearisations), c172p {h:g} ft {v:g} KCAS, "
          f"best of {repeats}:")
    for label, (w, c) in fixed.items():
        print(f"  {label:10s} {w * 1e3:7.1f} ms wall, {c * 1e3:7.1f} ms CPU")
    (w0, c0), (w1, c1) = fixed["no cache"], fixed["memory hit"]
    print(f"  the cache saves {(w0 - w1) * 1e3:.1f} ms wall a run ({w0 / w1:.1f}x), "
          f"{(c0 - c1) * 1e3:.1f} ms CPU ({c0 / c1:.1f}x)")

    truth, sensed, ukf, aukf = FRAME_STEPS
    configs = (("closed loop fpid-lqr, no logging", dict(log=False)),
               ("closed loop fpid-lqr, MCAP logging on", dict(log=True)),
               ("closed loop fpid-lqr + sensors + AUKF, logging on", dict(estimator="aukf", log=True)),
               (truth, dict(log=True, frames_only=True)),
               (sensed, dict(sensors=True, log=True, frames_only=True)),
               (ukf, dict(estimator="ukf", log=True, frames_only=True)),
               (aukf, dict(estimator="aukf", log=True, frames_only=True)))
    for _, kw in configs:          # warm: the compiled kernels load on a process's first frame
        closed_loop_steps_per_s(2.0, **kw)
    raws: list[float] = []
    closed: dict[str, list[float]] = {c: [] for c, _ in configs}
    ratios: dict[str, list[float]] = {c: [] for c, _ in configs}
    for _ in range(repeats):
        for label, kw in configs:
            raw = raw_steps_per_s(seconds)
            c = closed_loop_steps_per_s(seconds, **kw)
            raws.append(raw)
            closed[label].append(c)
            ratios[label].append(c / raw)
    raw = max(raws)
    print(f"raw JSBSim c172p at 120 Hz: {raw:10.0f} steps/s best ({1e6 / raw:.2f} us/step), "
          f"{len(raws)} measurements interleaved with the closed loop")
    med = {}
    for label, _ in configs:
        med[label] = statistics.median(ratios[label])
        print(f"{label + ':':52s} {max(closed[label]):10.0f} steps/s best, ratio {med[label]:.3f} "
              f"(median of {repeats} interleaved pairs; "
              f"{' '.join(f'{r:.3f}' for r in ratios[label])})")
    nolog, withlog = (max(closed[c]) for c, _ in configs[:2])
    print(f"logging cost per frame:                  {1e6 / withlog - 1e6 / nolog:10.2f} us")
    _print_aukf_frame(raw, [1e6 / max(closed[label]) for label in FRAME_STEPS])
    if rss:
        m = flight_peak_rss_mb()
        print(f"peak RSS of one {m['duration_s']:g} s flight with logging (a fresh process, VmHWM): "
              f"{m['flight']:.0f} MB; a 1 s flight {m['baseline_1s']:.0f} MB; so "
              f"{(m['flight'] - m['baseline_1s']) / (m['duration_s'] / 60):.1f} MB per simulated minute "
              f"(children's ru_maxrss {m['children_ru_maxrss_mb']:.0f} MB)")
        raw_s = m["frames"] / raw          # raw JSBSim's time to fly the flight's frames
        print(f"reading its {m['log_mb']:.0f} MB log back (read_run_log, a fresh process): "
              f"{m['read_s']:.2f} s, {m['read_s'] / raw_s:.2f} x raw JSBSim's time to fly it; "
              f"peak RSS {m['read']:.0f} MB")
    _print_frame_profile()
    print(f"closed/raw ratio (fpid-lqr, logging on): {med[configs[1][0]]:.3f}")
    return 0


#: `run_bench`'s frames-alone flights (logging on) from the true state to the AUKF, a step each.
FRAME_STEPS = ("fpid-lqr, logging on, its frames alone", "  + sensors, no estimator: frames alone",
               "  + sensors + UKF: frames alone", "  + sensors + AUKF: frames alone")


def _print_aukf_frame(raw: float, frame_us: Sequence[float]) -> None:
    """`run_bench`'s lines on an AUKF frame: its kernels hot in a compiled loop, and the
    best microseconds a frame of the `FRAME_STEPS` flights (``frame_us``, in their order)."""
    est = _bench_aukf()
    parts = aukf_frame_parts_us(est)
    print(f"one AUKF frame in a compiled loop, as a run's frame calls it, hot in the cache: "
          f"{parts['frame']:.2f} us ({parts['frame'] * raw / 1e6:.2f} raw steps): predict and set-up "
          f"{parts['predict']:.2f}, update {parts['update']:.2f}, adaptation {parts['adaptation']:.2f} us; "
          f"called from Python (step): {aukf_frame_us(est):.2f} us")
    truth, sensors, ukf, aukf = frame_us
    print(f"  in the runs above (logging on, frames alone, best): a frame on the true state "
          f"{truth:.2f} us; the sensors and their topic add {sensors - truth:.2f}, the UKF and the "
          f"estimate's topic {ukf - sensors:.2f}, the adaptation {aukf - ukf:.2f}: the AUKF run's "
          f"{aukf:.2f} us")


def _print_frame_profile() -> None:
    """`run_bench`'s lines on one fpid-lqr frame, part by part, both ways the loop can call JSBSim."""
    profiles = frame_profile_us()
    print("one frame, part by part (fpid-lqr on the true state, each part timed alone):")
    for way, title in (("compiled", "the compiled loop, JSBSim's C++ entry points (what runs fly)"),
                       ("python", "through JSBSim's Python API, one numba call a frame")):
        prof = profiles.get(way)
        if prof is None:
            print(f"  {title}: not available here (autopilot.plant.native.bind)")
            continue
        print(f"  {title}:")
        for name, us in prof.items():
            print(f"    {name + ':':28s} {us:6.2f} us")
        over = sum(prof.values()) - prof[RUN]
        print(f"    on top of JSBSim's step:     {over:6.2f} us, a ceiling of "
              f"{prof[RUN] / sum(prof.values()):.3f} for the ratio before the log")


def _bench_aukf():
    """The filter of `_bench_scenario`'s AUKF flight, as its run builds it (`loop.prepare`,
    `loop.build_estimation`)."""
    from autopilot import loop

    s = _bench_scenario(1.0, estimator="aukf")
    _, _, model, _, session = loop.prepare(s)
    session.close()
    return loop.build_estimation(s, model, 1.0 / s.rate_hz)[1]


def aukf_frame_us(estimator=None) -> float:
    """Microseconds of one AUKF frame (``estimator``, default the bench's), called from
    Python (`benchmark_frame_us`: ``step``, a Python method and a numba dispatch a frame)."""
    return benchmark_frame_us(_bench_aukf() if estimator is None else estimator)


def aukf_frame_parts_us(estimator=None, *, frames: int = 10000, repeats: int = 5,
                        seed: int = 0) -> dict[str, float]:
    """Where one AUKF frame's microseconds go when it is called as a run's frame calls it,
    from compiled code (`_filter_frames`, no dispatch a frame), each the best of
    ``repeats`` over ``frames`` frames of a copy of ``estimator`` (default: the bench's
    AUKF), fed `benchmark_frame_us`'s measurements, the three timings interleaved:

    ``frame`` the AUKF frame (`kernels.aukf_frame`); ``predict`` Table 1's predict and the
    frame's set-up (the UKF frame given a measurement that is not finite, which stops at
    the update's first check); ``update`` the UKF frame less that; ``adaptation`` the AUKF
    frame less the UKF frame (Table 2: the whitened window, its statistics, the fuzzy rules).
    Hot in the cache, as a run's frame never is: JSBSim's step between two frames evicts
    the filter's buffers, so a run pays more (`run_bench` prints both)."""
    f = _bench_aukf() if estimator is None else estimator
    zs, u = _frame_inputs(f, frames, seed)
    cases = {"predict": (np.full_like(zs, np.nan), 0, frames), "ukf": (zs, 0, 0), "aukf": (zs, 1, 0)}
    best = dict.fromkeys(cases, math.inf)
    for i in range(repeats + 1):                  # the first loads the compiled probe
        for name, (z, adaptive, failing) in cases.items():
            g = copy.deepcopy(f)
            x, x_new = g._x.copy(), np.empty_like(g._x)
            t0 = time.perf_counter()
            bad = _filter_frames(z, u, x, x_new, g._state, g._model, g._ints, adaptive)
            elapsed = time.perf_counter() - t0
            if bad != failing:
                raise RuntimeError(f"the bench's filter: {bad} of {frames} frames failed, "
                                   f"expected {failing}")
            if i:
                best[name] = min(best[name], elapsed / frames * 1e6)
    return {"frame": best["aukf"], "predict": best["predict"],
            "update": best["ukf"] - best["predict"], "adaptation": best["aukf"] - best["ukf"]}


@cache_on_sources
@kernel
def _filter_frames(zs, u, x, x_new, state, model, ints, adaptive):
    """A probe of the bench: the UKF (``adaptive`` 0) or AUKF (1) frame kernel on each row
    of zs with the input u, a frame's estimate the next one's x; returns the number of
    frames that did not return OK (their estimate is not taken)."""
    bad = 0
    for k in range(zs.shape[0]):
        if adaptive:
            status = kernels.aukf_frame(zs[k], u, x, x_new, state, model, ints)
        else:
            status = kernels.ukf_frame(zs[k], u, x, x_new, state, model, ints)
        if status != 0:
            bad += 1
            continue
        for i in range(x.shape[0]):
            x[i] = x_new[i]
    return bad


# -- the measurement helpers of the log writer and the filters (tools/bench_log.py,
# tools/bench_estimation.py, tests/test_log.py, tests/test_ukf.py) ---------------------------

BENCH_TOPICS: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {
        "/frame": (
            "u_fps", "w_fps", "q_rad_s", "theta_rad", "h_ft", "vt_fps", "alpha_rad",
            "gamma_rad", "elevator", "throttle", "elevator_cmd", "throttle_cmd",
            "h_ref_ft", "vt_ref_fps", "h_err_ft", "vt_err_fps", "h_err_rate_fps",
            "vt_err_rate_fps2", "alt_kp", "alt_ki", "alt_kd", "spd_kp", "spd_ki",
            "spd_kd", "saturated",
        ),
        "/measurement": ("u_fps", "w_fps", "q_rad_s", "theta_rad", "h_ft", "vt_fps"),
        "/estimate": (
            "u_fps", "w_fps", "q_rad_s", "theta_rad", "h_ft",
            "p_u", "p_w", "p_q", "p_theta", "p_h",
            "adaptive_factor", "nu_u", "nu_w", "nu_q", "nu_theta", "nu_h",
        ),
    }
)
"""A representative field set (25 + 6 + 16 doubles) for measuring the per-frame cost."""


@dataclass(frozen=True)
class LogCost:
    """Measured per-frame cost of logging one frame (one message on every topic)."""

    us_per_frame: float
    """This writer: write() on every topic, chunk closes and finish, per frame.

    The minimum over the repeats, net of the benchmark loop's own iteration.
    """
    mcap_writer_us_per_frame: float
    """The same messages through `mcap.writer.Writer.add_message`, CDR packed by struct."""
    bytes_per_frame: float
    """File size over frames (compressed)."""
    frames_per_chunk: float
    """Frames in one chunk: what a SIGKILL can lose at most."""
    frames: int
    compression: Compression
    chunk_size_bytes: int


def _bench_frames(checked: list[tuple[str, tuple[str, ...]]], frames: int, seed: int
                  ) -> tuple[list[int], list[tuple[tuple[float, ...], ...]]]:
    """(log times in ns at 120 Hz, each frame's row of every topic): smooth signals plus
    noise from ``numpy.random.default_rng(seed)``."""
    rng = np.random.default_rng(seed)
    t_s = np.arange(frames) / 120.0
    t_ns = [int(k * 1_000_000_000 // 120) for k in range(frames)]
    columns = []
    for _, fields in checked:
        n = len(fields)
        phase = rng.uniform(0, 2 * np.pi, n)
        scale = rng.uniform(0.1, 1000.0, n)
        signal = scale * np.sin(0.05 * t_s[:, None] * (1 + np.arange(n)) + phase)
        noisy = signal + rng.normal(0.0, 1e-3, signal.shape)
        columns.append([tuple(row) for row in noisy.tolist()])
    return t_ns, [tuple(col[k] for col in columns) for k in range(frames)]


def _mcap_writer_us(path: Path, checked: list[tuple[str, tuple[str, ...]]], t_ns: list[int],
                    per_frame: list, *, compression: Compression, chunk_size_bytes: int) -> float:
    """Microseconds a frame of the mcap library's writer doing `measure_frame_cost`'s work."""
    from mcap.writer import CompressionType, Writer

    kind = {Compression.NONE: CompressionType.NONE, Compression.LZ4: CompressionType.LZ4,
            Compression.ZSTD: CompressionType.ZSTD}[compression]
    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=chunk_size_bytes, compression=kind)
        writer.start()
        encoders = []
        for topic, fields in checked:
            sid = writer.register_schema(schema_name(topic), SchemaEncoding.ROS2,
                                         ros2msg_schema(fields).encode())
            cid = writer.register_channel(topic, MessageEncoding.CDR, sid)
            encoders.append((cid, struct.Struct(f"<4s{len(fields)}d").pack))
        begin = time.perf_counter_ns()
        for t, rows in zip(t_ns, per_frame):
            for (cid, pack), row in zip(encoders, rows):
                writer.add_message(cid, t, pack(_CDR_LE, *row), t)
        writer.finish()
        return (time.perf_counter_ns() - begin) / 1e3 / len(t_ns)


def measure_frame_cost(
    *,
    topics: Mapping[str, Sequence[str]] = BENCH_TOPICS,
    frames: int = 6000,
    repeats: int = 5,
    compression: Compression = Compression.NONE,
    chunk_size_bytes: int = DEFAULT_CHUNK_SIZE_BYTES,
    compare_mcap_writer: bool = True,
    seed: int = 0,
) -> LogCost:
    """Time the logging of `frames` frames of `topics` at 120 Hz into a temporary file.

    Values are smooth signals plus noise from ``numpy.random.default_rng(seed)``, so the
    compression ratio is near that of a real run. Each figure is the minimum over
    `repeats` runs (the machine is shared; the minimum is the least disturbed).

    Returns
    -------
    LogCost
        Microseconds per frame for this writer and, when `compare_mcap_writer`, for the
        mcap library's writer doing the same work.
    """
    checked = _check_topics(topics)
    t_ns, per_frame = _bench_frames(checked, frames, seed)
    ids = list(range(1, len(checked) + 1))

    def run_loop() -> float:
        # The benchmark's own iteration, without any call: subtracted from both figures.
        begin = time.perf_counter_ns()
        for t, rows in zip(t_ns, per_frame):
            for cid, row in zip(ids, rows):
                pass
        return (time.perf_counter_ns() - begin) / 1e3 / frames

    def run_ours(path: Path) -> float:
        with RunLogWriter(path, topics=topics, compression=compression,
                          chunk_size_bytes=chunk_size_bytes) as log:
            write = log.write
            begin = time.perf_counter_ns()
            for t, rows in zip(t_ns, per_frame):
                for cid, row in zip(ids, rows):
                    write(cid, t, row)
            log.finish()
            return (time.perf_counter_ns() - begin) / 1e3 / frames

    with tempfile.TemporaryDirectory(prefix="autopilot-bench-log-") as folder:
        ours_path = Path(folder) / "ours.mcap"
        loop = min(run_loop() for _ in range(repeats))
        ours = min(run_ours(ours_path) for _ in range(repeats)) - loop
        size = ours_path.stat().st_size
        from mcap.reader import make_reader

        with open(ours_path, "rb") as stream:
            summary = make_reader(stream).get_summary()
        chunks = summary.statistics.chunk_count if summary and summary.statistics else 0
        theirs = (
            min(_mcap_writer_us(Path(folder) / "mcap.mcap", checked, t_ns, per_frame,
                                compression=compression, chunk_size_bytes=chunk_size_bytes)
                for _ in range(repeats)) - loop
            if compare_mcap_writer
            else float("nan")
        )
    return LogCost(
        us_per_frame=ours,
        mcap_writer_us_per_frame=theirs,
        bytes_per_frame=size / frames,
        frames_per_chunk=frames / chunks if chunks else float("nan"),
        frames=frames,
        compression=compression,
        chunk_size_bytes=chunk_size_bytes,
    )


def benchmark_frame_us(estimator, *, frames: int = 2000,
                       repeats: int = 5, seed: int = 0) -> float:
    """Microseconds of one ``step`` (predict + update [+ adaptation]) of a copy of a filter.

    The copy is fed the trim measurement plus small seeded noise at the trim input, so the
    estimator passed in is left untouched. Returns the minimum over ``repeats`` of the mean
    cost per frame, the figure least disturbed by other processes.

    Parameters
    ----------
    estimator : UnscentedKalmanFilter
        A configured filter (its subclass AdaptiveUnscentedKalmanFilter included).
    frames : int
        Frames per repeat.
    repeats : int
        Number of timed repeats.
    seed : int
        Seed of the measurement noise.

    Returns
    -------
    float
        Microseconds per frame.
    """
    f = copy.deepcopy(estimator)
    zs, u = _frame_inputs(f, frames, seed)
    f.step(zs[0], u)  # compile or load the kernel outside the timing
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for k in range(frames):
            f.step(zs[k], u)
        best = min(best, (time.perf_counter() - t0) / frames)
    return best * 1e6


def _frame_inputs(f, frames: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A filter's bench measurements (the trim's, plus a tenth of R's sigma of seeded noise:
    (frames, m)) and input (the trim's)."""
    from autopilot.estimation.sensors import ideal_measurement

    rng = np.random.default_rng(seed)
    z0 = ideal_measurement(f.x_trim, f.channels)
    scale = np.sqrt(np.diag(f.R))
    return z0 + 0.1 * scale * rng.standard_normal((frames, z0.shape[0])), f.u_trim.copy()
