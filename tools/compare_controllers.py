"""Regenerate the README's controller comparison (paper section 5.3) as Markdown tables.

    python tools/compare_controllers.py                 # the paper's raw steps (shaping none)
    python tools/compare_controllers.py --shaping autopilot

Every controller flies the same scenario, seed, lateral hold and (with --shaping autopilot)
the same command shaping; the table carries the envelope as flown (bank, load factor) beside
the step figures, so a flight that left the envelope says so.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from autopilot.loop import run_scenario
from autopilot.scenario import load_scenario

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper"
ROWS = [("c172p", "fpid-lqr"), ("c172p", "pid-lqr"), ("c172p", "fpid"), ("c172p", "pid"),
        ("c172p", "tecs"), ("c172p", "cascade-pid"),
        ("c172x", "fpid-lqr"), ("c172x", "tecs"), ("c172x", "cascade-pid"), ("c172x", "jsbsim-ap")]


def _f(v, fmt="{:.1f}"):
    return "not reached" if v is None else fmt.format(v)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shaping", choices=("none", "autopilot"), default="none")
    ap.add_argument("--duration-s", type=float, default=None,
                    help="fly longer than the paper scenario (the shaped steps take longer)")
    a = ap.parse_args(argv)
    for scen, sig, held, unit, hunit in (("altitude_step.toml", "h_ft", "vt_fps", "ft", "ft/s"),
                                         ("airspeed_step.toml", "vt_fps", "h_ft", "ft/s", "ft")):
        s0 = load_scenario(PAPER / scen).with_options(**{"scenario.shaping": a.shaping})
        if a.duration_s:
            s0 = s0.with_options(**{"scenario.duration_s": a.duration_s})
        print(f"\n{s0.description} (shaping {a.shaping})\n")
        print(f"| aircraft | controller | rise [s] | peak [s] | settling 2 % [s] | overshoot [%] "
              f"| steady-state error [{unit}] | held signal max dev [{hunit}] | nz [g] | "
              f"max elevator rate [1/s] | max bank [deg] |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for aircraft, ctrl in ROWS:
            s = s0.with_options(**{"scenario.aircraft": aircraft})
            r = run_scenario(s, controller=ctrl, log=False)
            m = r.metrics.to_dict()
            a_, b = m[sig], m[held]
            h = m["handling"]
            print(f"| {aircraft} | {ctrl} | {_f(a_['rise_time_s'])} | {_f(a_['peak_time_s'])} | "
                  f"{_f(a_['settling_time_s'])} | {_f(a_['overshoot_pct'])} | "
                  f"{_f(a_['steady_state_error'], '{:.2f}')} | {_f(b['max_abs_deviation'])} | "
                  f"{h['nz_min_g']:.2f} to {h['nz_max_g']:.2f} | "
                  f"{_f(h['elevator_rate_max_per_s'], '{:.2f}')} | "
                  f"{r.envelope.bank_max_deg:.1f} |"
                  + (f" terminated: {r.terminated}" if r.terminated else ""))


if __name__ == "__main__":
    main()
