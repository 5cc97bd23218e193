"""Regenerate the README's controller comparison (paper section 5.3) as Markdown tables.

    python tools/compare_controllers.py            # c172p (and jsbsim-ap on c172x)
"""

from __future__ import annotations

from pathlib import Path

from autopilot.loop import run_scenario
from autopilot.scenario import load_scenario

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper"
ROWS = [("c172p", "fpid-lqr"), ("c172p", "pid-lqr"), ("c172p", "fpid"), ("c172p", "pid"),
        ("c172x", "fpid-lqr"), ("c172x", "jsbsim-ap")]


def _f(v, fmt="{:.1f}"):
    return "not reached" if v is None else fmt.format(v)


def main() -> None:
    for scen, sig, held, unit, hunit in (("altitude_step.toml", "h_ft", "vt_fps", "ft", "ft/s"),
                                         ("airspeed_step.toml", "vt_fps", "h_ft", "ft/s", "ft")):
        s0 = load_scenario(PAPER / scen)
        print(f"\n{s0.description}\n")
        print(f"| aircraft | controller | rise [s] | peak [s] | settling 2 % [s] | overshoot [%] "
              f"| steady-state error [{unit}] | held signal max dev [{hunit}] |")
        print("|---|---|---|---|---|---|---|---|")
        for aircraft, ctrl in ROWS:
            s = s0.with_options(**{"scenario.aircraft": aircraft})
            r = run_scenario(s, controller=ctrl, log=False)
            m = r.metrics.to_dict()
            a, b = m[sig], m[held]
            print(f"| {aircraft} | {ctrl} | {_f(a['rise_time_s'])} | {_f(a['peak_time_s'])} | "
                  f"{_f(a['settling_time_s'])} | {_f(a['overshoot_pct'])} | "
                  f"{_f(a['steady_state_error'], '{:.2f}')} | {_f(b['max_abs_deviation'])} |"
                  + (f" terminated: {r.terminated}" if r.terminated else ""))


if __name__ == "__main__":
    main()
