"""Measure fpid-lqr with a derivative gain: does Table 3's Kd column earn its place? (issue 12)

    python tools/kd_sweep.py [--workers 2]

The shipped fpid-lqr has kd = kd_span = 0 in both loops, so Table 3's Kd column does nothing.
This flies the paper's altitude_step.toml and airspeed_step.toml (scenarios/paper/) with
kd > 0 in the stepped loop and kd_span = kd / 3 (the ratio of the other spans, so that the Kd
column schedules it), and prints one Markdown row per flight: the step figures, the held
signal, the handling and the warnings. The altitude step is flown as the paper flies it (raw
step, c172p), with the harness's command shaping (90 s), and on the c172x (actuator lag and
hysteresis); beside the kd rows, rows with kd = 0 and the PI softened by 1 / (1 + kd V)
(V the trim's true airspeed): gamma is about h' / V, so a derivative on the measured climb
rate is mostly a flight-path feedback that scales the PI down.

The derivative is on the measurement: the altitude loop's rate is hdot_ref - h' (the measured
climb rate), the airspeed loop's the filtered difference (tau_d_s = 0.5 s) of the rate-limited
demand minus vt, which a step does not kick. Every run goes through `run_scenario` with the
values as a gains overlay: the same as `autopilot run SCENARIO --gains FILE --json` with e.g.
``[fpid_lqr.altitude] kd = 0.0005, kd_span = 0.000167`` in FILE.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing
from pathlib import Path

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper"
#: kd of the stepped loop: rad of flight-path reference per ft/s of climb-rate error
#: (altitude), ft/s of forward-speed reference per ft/s^2 of acceleration error (airspeed).
ALT_KD = (0.0, 0.00025, 0.0005, 0.001, 0.002)
SPD_KD = (0.0, 0.25, 0.5, 1.0, 2.0)
ALT_CASES = (("c172p, raw step", {}),
             ("c172p, shaped (90 s)", {"scenario.shaping": "autopilot", "scenario.duration_s": 90.0}),
             ("c172x, raw step", {"scenario.aircraft": "c172x"}))


def _profile_loop(loop: str) -> dict:
    from autopilot.profile import load_profile

    g = load_profile("c172p").loops["fpid_lqr"][loop]
    return {"kp": g.kp, "ki": g.ki, "kp_span": g.kp_span, "ki_span": g.ki_span}


def fly(scenario: str, options: dict, loop: str, gains: dict) -> dict:
    from autopilot.loop import run_scenario
    from autopilot.scenario import load_scenario

    s = load_scenario(PAPER / scenario).with_options(
        **options, **{f"gains.fpid_lqr.{loop}.{k}": v for k, v in gains.items()})
    r = run_scenario(s, log=False)
    d = r.as_dict()
    col = r.data["alt_kd" if loop == "altitude" else "spd_kd"]
    d["kd_logged"] = (float(col.min()), float(col.max()))
    d["vt0_fps"] = r.trim.vt_fps
    return d


def _f(v, digits=1):
    return "not reached" if v is None else f"{v:.{digits}f}"


def _row(label: str, d: dict, sig: str, held: str) -> str:
    m = d["metrics"]
    s, h, hd = m[sig], m[held], m["handling"]
    warn = "; ".join(w["kind"] for w in d["warnings"]) or "-"
    if d["terminated"]:
        warn += f"; terminated: {d['terminated']}"
    lo, hi = d["kd_logged"]
    return (f"| {label} | {lo:.3g} to {hi:.3g} | {_f(s['rise_time_s'])} | "
            f"{_f(s['settling_time_s'])} | {_f(s['overshoot_pct'])} | "
            f"{_f(s['steady_state_error'], 2)} | {_f(h['max_abs_deviation'])} | "
            f"{hd['nz_min_g']:.2f} to {hd['nz_max_g']:.2f} | {warn} |")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    base = _profile_loop("altitude")
    ctx = multiprocessing.get_context("fork")
    with cf.ProcessPoolExecutor(a.workers, mp_context=ctx) as ex:
        # The trim's true airspeed, for the softened PI (the same trim on both aircraft).
        v0 = ex.submit(fly, "altitude_step.toml", {"scenario.duration_s": 10.0}, "altitude",
                       {}).result()["vt0_fps"]
        todo = []
        for label, opts in ALT_CASES:
            for kd in ALT_KD:
                todo.append((label, f"kd {kd:g}", "altitude_step.toml", opts, "altitude",
                             {"kd": kd, "kd_span": kd / 3.0}))
                if kd > 0:
                    f = 1.0 + kd * v0
                    todo.append((label, f"kd 0, PI / {f:.3f}", "altitude_step.toml", opts,
                                 "altitude", {k: v / f for k, v in base.items()}))
        for kd in SPD_KD:
            todo.append(("c172p, raw step", f"kd {kd:g}", "airspeed_step.toml", {}, "airspeed",
                         {"kd": kd, "kd_span": kd / 3.0}))
        futures = [ex.submit(fly, *t[2:]) for t in todo]
        done = [f.result() for f in futures]
    head = ("| {} | kd flown | rise [s] | settling 2 % [s] | overshoot [%] | steady-state error "
            "[{}] | held max dev [{}] | nz [g] | warnings |\n|---|---|---|---|---|---|---|---|---|")
    print(f"\nfpid-lqr, altitude_step.toml, altitude loop (kd_span = kd / 3; V = {v0:.1f} ft/s)")
    for label, _ in ALT_CASES:
        print(f"\n{label}\n")
        print(head.format("altitude loop", "ft", "ft/s"))
        for t, d in zip(todo, done):
            if t[0] == label and t[4] == "altitude":
                print(_row(t[1], d, "h_ft", "vt_fps"))
    print("\nfpid-lqr, airspeed_step.toml, airspeed loop (kd_span = kd / 3), c172p, raw step\n")
    print(head.format("airspeed loop", "ft/s", "ft"))
    for t, d in zip(todo, done):
        if t[4] == "airspeed":
            print(_row(t[1], d, "vt_fps", "h_ft"))


if __name__ == "__main__":
    main()
