"""Regenerate the README's issue-10 figures behind the command-shaping layer: the goals table
(c172p beside c172x) and the bumpless-engagement figures.

    python tools/shaping_table.py            # both, about 1 minute on one core
    python tools/shaping_table.py --engage   # the engagement figures only
    python tools/shaping_table.py --backlash-sweep   # the c172x's backlash_compensation, 4 min

Every controller flies the same scenarios (5000 ft / 100 KCAS, seed 1, the lateral hold,
`shaping = "autopilot"`); the figures are measured as tests/test_shaping.py measures them.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from autopilot import loop
from autopilot.run_metrics import preselect_figures
from autopilot.scenario import scenario_from_dict

CONTROLLERS = ("fpid-lqr", "tecs", "cascade-pid")


def _doc(change, controller, aircraft, duration_s, altitude_ft=5000.0, airspeed_kts=100.0,
         **extra):
    return {"scenario": {"name": "shaped", "aircraft": aircraft, "controller": controller,
                         "duration_s": duration_s, "seed": 1},
            "trim": {"altitude_ft": altitude_ft, "airspeed_kts": airspeed_kts},
            "reference": [{"signal": "h_ft", "kind": "step", "t_s": 5.0, "change": change,
                           **extra}]}


def _fly(doc):
    return loop.run_scenario(scenario_from_dict(doc, source="<shaping_table>"), log=False)


def _within_from_s(r, band_ft):
    """The time from which the altitude stays within band_ft of its target (s), or NaN."""
    d = r.data
    out = np.abs(d["h_ft"] - d["h_ref_ft"]) > band_ft
    if out[-1]:
        return math.nan
    k = np.flatnonzero(out)
    return float(d["t_s"][k[-1] + 1]) if k.size else 0.0


def goals_table() -> None:
    rows: dict[str, dict[str, list[str]]] = {}
    for aircraft in ("c172p", "c172x"):
        for c in CONTROLLERS:
            cells = rows.setdefault(aircraft, {})
            r = _fly(_doc(100.0, c, aircraft, 60.0 if aircraft == "c172p" else 120.0))
            m, h = r.metrics.signals["h_ft"], r.metrics.handling
            late = np.abs(r.data["h_ft"] - r.data["h_ref_ft"])[r.data["t_s"] >= 40.0].max()
            ts = m.settling_time_s
            cells.setdefault("settle", []).append(
                f"{ts:.1f} s" if math.isfinite(ts) else "never")
            cells.setdefault("late", []).append(f"{late:.2f} ft")
            cells.setdefault("over", []).append(f"{m.overshoot_pct:.1f} %")
            cells.setdefault("nz100", []).append(f"{h.dnz_max_g:.3f} g")
            cells.setdefault("rates", []).append(
                f"{h.elevator_rate_max_per_s:.2f} / {h.throttle_rate_max_per_s:.2f}")
            vs_all, over, late20, dv, nz = [], [], [], [], []
            for change in (1000.0, -1000.0):
                r = _fly(_doc(change, c, aircraft, 200.0))
                vs, o, l20, v = preselect_figures(r.data, change)
                vs_all.append(vs)
                over.append(o)
                late20.append(l20)
                dv.append(v)
                nz.append(r.metrics.handling.dnz_max_g)
            vs = np.concatenate(vs_all)
            cells.setdefault("vs", []).append(f"{vs.min():.0f}-{vs.max():.0f} fpm")
            cells.setdefault("capture", []).append(f"{max(over):.1f} ft")
            cells.setdefault("late20", []).append(f"{max(late20):.1f} ft")
            cells.setdefault("dv", []).append(f"{max(dv):.1f} kt")
            cells.setdefault("nz1000", []).append(f"{max(nz):.3f} g")
            r = _fly(_doc(2000.0, c, aircraft, 600.0, altitude_ft=12000.0, airspeed_kts=85.0,
                          vs_fpm=1000.0))
            cells.setdefault("power", []).append(
                f"{_within_from_s(r, 5.0):.0f} s, {r.data['vc_kts'].min():.1f} KCAS"
                + ("" if r.terminated is None else f" ({r.terminated})"))
    labels = [("settle", "+100 ft: settling 2 % (20 s)"),
              ("late", "+100 ft: largest error from 40 s"),
              ("over", "+100 ft: overshoot (5 %)"),
              ("nz100", "+100 ft: max \\|nz-1\\| (0.1 g)"),
              ("rates", "+100 ft: elevator / throttle rate (0.5 / 1.0 per s)"),
              ("vs", "+/-1000 ft: steady VS (450-550 fpm)"),
              ("capture", "+/-1000 ft: capture overshoot (20 ft)"),
              ("late20", "+/-1000 ft: error 20 s after capture began (5 ft)"),
              ("dv", "+/-1000 ft: airspeed (5 kt)"),
              ("nz1000", "+/-1000 ft: max \\|nz-1\\| (0.1 g)"),
              ("power", "power-limited, +2000 ft at 1000 fpm from 12,000 ft / 85 KCAS: "
                        "within 5 ft of the target (600 s), lowest airspeed (70 KCAS)")]
    print("| goal | aircraft | " + " | ".join(CONTROLLERS) + " |")
    print("|---|---|" + "---|" * len(CONTROLLERS))
    for key, label in labels:
        for i, aircraft in enumerate(("c172p", "c172x")):
            print(f"| {label if i == 0 else ''} | {aircraft} | "
                  + " | ".join(rows[aircraft][key]) + " |")


def engaged(controller, aircraft="c172p", climb_fpm=500.0, airspeed_kts=110.0, gains=None):
    """Engaged in steady flight at 4,700 ft, designed at 5,000 ft / 100 KCAS: the RunResult
    and (first-frame elevator and throttle miss against the engage trim's)."""
    doc = _doc(0.0, controller, aircraft, 150.0)
    doc["reference"] = []
    if gains:
        doc["gains"] = gains
    doc["engage"] = {"altitude_ft": 4700.0, "airspeed_kts": airspeed_kts, "climb_fpm": climb_fpm}
    r = loop.run_scenario(scenario_from_dict(doc, source="<shaping_table>"), log=False)
    d, te = r.data, r.engage_trim
    return r, (abs(d["elevator"][0] - (te.elevator - r.trim.elevator)),
               abs(d["throttle"][0] - te.throttle))


def engage_figures() -> None:
    for aircraft, climb, ctrls in (("c172p", 500.0, ("fpid-lqr", "pid-lqr", "pid", "cascade-pid", "tecs")),
                                   ("c172x", 300.0, CONTROLLERS)):
        print(f"\n{aircraft}, engaged in a {climb:.0f} fpm climb at 110 KCAS and 4,700 ft:")
        for c in ctrls:
            r, (de, dt) = engaged(c, aircraft, climb)
            d = r.data
            print(f"  {c}: first frame elevator within {de:.4f}, throttle within {dt:.4f}; "
                  f"max |nz-1| {r.metrics.handling.dnz_max_g:.3f} g; capture overshoot "
                  f"{np.max(d['h_ft'] - 5000.0):.1f} ft; final {d['vc_kts'][-1]:.1f} KCAS"
                  + ("" if r.terminated is None else f"; terminated: {r.terminated}"))


def _servo_activity_per_s(r, last_s=40.0):
    """The mean |elevator command rate| over the run's last seconds, per s (a servo hunting
    across the play sits at the 0.5 /s slew limit)."""
    d = r.data
    tail = d["t_s"] >= d["t_s"][-1] - last_s
    return float(np.mean(np.abs(np.diff(d["elevator"][tail])))) * 120.0


def backlash_sweep(values=(0.0, 0.5, 0.7, 0.75, 0.8, 0.85, 0.9, 1.0)) -> None:
    """The c172x flown with each backlash_compensation: per controller, the largest |nz - 1|
    over the +100 ft step at 5000 ft / 100 KCAS, the same at 3000 ft / 115 KCAS and the
    engagement in a 300 fpm climb at 110 KCAS; the step's largest error from 40 s; and the
    servo's mean rate over its last 40 s (the larger of the two steps')."""
    ctrls = ("fpid-lqr", "pid-lqr", "tecs", "cascade-pid")
    print("| backlash_compensation | " + " | ".join(ctrls) + " |")
    print("|---|" + "---|" * len(ctrls))
    print("| (each: max \\|nz-1\\| g / error from 40 s ft / servo mean rate /s) |"
          + " |" * len(ctrls))
    for f in values:
        gains = {"shaping": {"backlash_compensation": f}}
        cells = []
        for c in ctrls:
            nz, act = [], []
            for doc in (_doc(100.0, c, "c172x", 120.0),
                        _doc(100.0, c, "c172x", 120.0, altitude_ft=3000.0, airspeed_kts=115.0)):
                doc["gains"] = gains
                r = _fly(doc)
                if len(nz) == 0:
                    d = r.data
                    late = np.abs(d["h_ft"] - d["h_ref_ft"])[d["t_s"] >= 40.0].max()
                nz.append(r.metrics.handling.dnz_max_g if r.terminated is None else math.inf)
                act.append(_servo_activity_per_s(r))
            r, _ = engaged(c, "c172x", 300.0, gains=gains)
            nz.append(r.metrics.handling.dnz_max_g if r.terminated is None else math.inf)
            worst = "terminated" if math.isinf(max(nz)) else f"{max(nz):.3f}"
            cells.append(f"{worst} / {late:.2f} / {max(act):.2f}")
        print(f"| {f} | " + " | ".join(cells) + " |")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--engage", action="store_true", help="the engagement figures only")
    ap.add_argument("--backlash-sweep", action="store_true",
                    help="the c172x flown with each shaping.backlash_compensation")
    a = ap.parse_args(argv)
    if a.backlash_sweep:
        backlash_sweep()
        return
    if not a.engage:
        goals_table()
    engage_figures()


if __name__ == "__main__":
    main()
