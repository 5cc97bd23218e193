"""`autopilot paper`: fly every experiment of the paper's section 5 and write its figures and claims.

Every scenario of ``scenarios/paper/`` is flown (the comparisons with each controller the
harness has: fpid-lqr, pid-lqr, fpid, pid, tecs, cascade-pid on the c172p, jsbsim-ap on the
c172x), in a pool of worker processes, without MCAP logs. DIR gets:

- ``figNN_*.png``: Fig. 4, 5 (the code's own fuzzy partition) and 7-18, numbered as in the paper;
- ``claims.csv``: one row per statement of the abstract and sections 5.1-5.5, quoted, with our
  measured value, a verdict and the reason;
- ``REPORT.md``: the claims, every figure, the comparison tables, the reinterpretations, the
  versions and one line of timing (the only line that differs between two runs).

Every number is measured from the runs (``run_scenario``, the function ``autopilot run`` calls),
formatted from the same floats ``autopilot run --json`` prints.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import csv
import io
import math
import multiprocessing
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from autopilot.outputs import write_output

__all__ = ["Job", "jobs", "fly_job", "build_paper", "cmd_paper", "CONTROLLERS",
           "SCENARIO_DIR", "TIMING_PREFIX"]

ROOT = Path(__file__).resolve().parent.parent
SCENARIO_DIR = ROOT / "scenarios" / "paper"
#: The controllers of the comparisons on the c172p; jsbsim-ap flies the c172x (its stock AP).
CONTROLLERS = ("fpid-lqr", "pid-lqr", "fpid", "pid", "tecs", "cascade-pid")
STOCK = ("jsbsim-ap", "c172x")
COMPARED = ("airspeed_step", "altitude_step", "controller_comparison")
TIMING_PREFIX = "Timing:"
_KEEP = ("t_s", "vt_fps", "h_ft", "theta_rad", "elevator", "throttle", "h_ref_ft", "vt_ref_fps",
         "/estimate/theta_rad", "/measurement/theta_rad", "alt_kd", "spd_kd")
_DPI = 72


@dataclass(frozen=True)
class Job:
    """One flight: a scenario of scenarios/paper/ with its controller, aircraft and estimator."""

    scenario: str            # file stem in scenarios/paper/
    controller: str
    aircraft: str = "c172p"
    estimator: str | None = None   # None: the scenario's own
    case: str = ""                 # a robustness case: its name
    extra: tuple = ()              # and its dotted-key overrides, ((key, value), ...)

    @property
    def key(self) -> str:
        k = f"{self.scenario}/{self.controller}/{self.aircraft}/{self.estimator or '-'}"
        return k + (f"/{self.case}" if self.case else "")

    def overrides(self) -> dict[str, Any]:
        o: dict[str, Any] = {"scenario.controller": self.controller,
                             "scenario.aircraft": self.aircraft}
        if self.estimator is not None:
            o["scenario.estimator"] = self.estimator
        o.update(dict(self.extra))
        return o


#: The robustness cases (flown on controller_comparison): what changes from the paper's flight.
#: Point mass 0 is the pilot's seat (180 lbs at 36 in on the c172p): its weight is replaced
#: (0.01 lbs: the seat emptied, the lightest it allows) and its station moved along x.
#: Design point off: the scenario's [design] table (autopilot/loop.py): the LQR, feedforward
#: and trim references designed at another point, the aircraft trimmed and stepped at the
#: paper's 5000 ft / 100 KCAS, engaged bumplessly (autopilot/controllers/engage.py).
ROBUSTNESS = (
    ("nominal", "c172p", ()),
    ("mass +460 lbs (seat 640 lbs)", "c172p", (("mass.pointmass_lbs", 640.0),)),
    ("mass -180 lbs (seat empty)", "c172p", (("mass.pointmass_lbs", 0.01),)),
    ("CG forward (seat 400 lbs, 30 in forward)", "c172p", (("mass.pointmass_lbs", 400.0),
                                                           ("mass.pointmass_x_in", -30.0))),
    ("CG aft (seat 400 lbs, 30 in aft)", "c172p", (("mass.pointmass_lbs", 400.0),
                                                   ("mass.pointmass_x_in", 30.0))),
    ("designed at 110 KCAS (+10 KCAS)", "c172p", (("design.airspeed_kts", 110.0),)),
    ("designed at 90 KCAS (-10 KCAS)", "c172p", (("design.airspeed_kts", 90.0),)),
    ("designed at 7000 ft (+2000 ft)", "c172p", (("design.altitude_ft", 7000.0),)),
    ("designed at 3000 ft (-2000 ft)", "c172p", (("design.altitude_ft", 3000.0),)),
    ("actuator lag and hysteresis (c172x)", "c172x", ()),
)
ROBUST_CONTROLLERS = ("fpid-lqr", "fpid")

#: Table 3's Kd column (issue 12): fpid-lqr flies kd = 0 in both loops; these flights show what
#: kd > 0 (kd_span = kd / 3, the other spans' ratio, so that the column schedules it) does.
#: The paper's raw steps and the altitude step with the harness's command shaping.
_SHAPED = (("scenario.shaping", "autopilot"), ("scenario.duration_s", 90.0))


def _kd(loop: str, kd: float) -> tuple:
    return ((f"gains.fpid_lqr.{loop}.kd", kd), (f"gains.fpid_lqr.{loop}.kd_span", kd / 3.0))


KD_CASES = (
    ("altitude_step", "kd 0.0005", _kd("altitude", 0.0005)),
    ("altitude_step", "kd 0.001", _kd("altitude", 0.001)),
    ("altitude_step", "shaped", _SHAPED),
    ("altitude_step", "shaped, kd 0.001", _SHAPED + _kd("altitude", 0.001)),
    ("airspeed_step", "kd 0.5", _kd("airspeed", 0.5)),
)


#: The fuzzy tuning's worth across the envelope: fpid-lqr against pid-lqr (the same structure
#: with Table 3's surface off) on the paper's two steps at the points of paper_comparison.toml,
#: each designed at the point it flies.
ENVELOPE_POINTS = tuple((h, v) for h in (2000.0, 5000.0, 8000.0) for v in (75.0, 90.0, 105.0))
ENVELOPE_CONTROLLERS = ("fpid-lqr", "pid-lqr")


def _envelope_jobs() -> list[Job]:
    return [Job(sc, c, case=f"{h:g} ft / {v:g} KCAS",
                extra=(("trim.altitude_ft", h), ("trim.airspeed_kts", v)))
            for h, v in ENVELOPE_POINTS for sc in ("altitude_step", "airspeed_step")
            for c in ENVELOPE_CONTROLLERS]


def jobs(reduced: bool = False) -> list[Job]:
    """Every flight of section 5 in a fixed order (``reduced``: the determinism test's few)."""
    out = [Job("airspeed_step", "fpid-lqr"), Job("altitude_step", "fpid-lqr"),
           Job("throttle_step_elevator_fixed", "fpid-lqr"),
           Job("elevator_step_throttle_fixed", "fpid-lqr"),
           Job("pitch_disturbance", "fpid-lqr"),
           Job("noise_aukf", "fpid-lqr", estimator="aukf"),
           Job("noise_aukf", "fpid-lqr", estimator="none")]
    controllers = ("fpid-lqr", "fpid") if reduced else CONTROLLERS
    for sc in COMPARED:
        for c in controllers:
            if c != "fpid-lqr" or sc == "controller_comparison":
                out.append(Job(sc, c))
        if not reduced:
            out.append(Job(sc, *STOCK))
    if not reduced:
        for case, ac, extra in ROBUSTNESS[1:]:
            for c in ROBUST_CONTROLLERS:
                out.append(Job("controller_comparison", c, ac, case=case, extra=extra))
        for sc, case, extra in KD_CASES:
            out.append(Job(sc, "fpid-lqr", case=case, extra=extra))
        out += _envelope_jobs()
    return out


def robustness_rows(runs: Runs) -> list[list[str]]:
    rows = []
    for case, ac, extra in ROBUSTNESS:
        for c in ROBUST_CONTROLLERS:
            key = Job("controller_comparison", c, ac, case="" if case == "nominal" else case,
                      extra=() if case == "nominal" else extra).key
            if key not in runs.results:
                continue
            d = runs.results[key][0]
            seg = {g["signal"]: g for g in d["metrics"]["segments"]}
            nil = {"metrics": {}, "held_max_abs_deviation": {}}
            seg.setdefault("h_ft", nil)
            seg.setdefault("vt_fps", nil)
            h, v = seg["h_ft"]["metrics"], seg["vt_fps"]["metrics"]
            rows.append([case, ac, c, _f(h.get("settling_time_s")), _f(h.get("overshoot_pct")),
                         _f(h.get("steady_state_error"), 2), _f(v.get("settling_time_s")),
                         _f(v.get("overshoot_pct")), _f(v.get("steady_state_error"), 2),
                         _f(seg["vt_fps"]["held_max_abs_deviation"].get("h_ft"), 1),
                         *_flight(d)])
    return rows


def _flight(d: dict) -> list[str]:
    """The whole flight beside the step figures: load factor, alpha, bank, time at a command
    limit, the warnings and how it ended (a run that left the envelope says so)."""
    hnd = d["metrics"].get("handling") or {}
    env = d.get("envelope") or {}
    eff = d["metrics"].get("effort") or {}
    sat = sum((eff.get(a) or {}).get("saturation_time_s") or 0.0 for a in ("elevator", "throttle"))
    warn = "; ".join(sorted({w["kind"] for w in d.get("warnings", [])})) or "-"
    return [_f(hnd.get("dnz_max_g"), 3), _f(env.get("alpha_max_deg"), 1),
            _f(env.get("bank_max_deg"), 2), _f(sat, 1), warn, d["terminated"] or "-"]


_FLIGHT_HEAD = ["max abs(nz-1) [g]", "max alpha [deg]", "max bank [deg]",
                "at a command limit [s]", "warnings", "terminated"]
_ROBUST_HEAD = ["case", "aircraft", "controller", "+100 ft settling [s]", "overshoot [%]",
                "error [ft]", "+15 ft/s settling [s]", "overshoot [%]", "error [ft/s]",
                "altitude held [ft]", *_FLIGHT_HEAD]


def kd_rows(runs: Runs) -> list[list[str]]:
    """fpid-lqr with and without a derivative gain (KD_CASES), on the stepped signal."""
    rows = []
    cases = [("altitude_step", "", ()), *KD_CASES[:4], ("airspeed_step", "", ()), KD_CASES[4]]
    for sc, case, extra in cases:
        key = Job(sc, "fpid-lqr", case=case, extra=extra).key
        if key not in runs.results:
            continue
        d, cols = runs.results[key]
        sig, loop = ("h_ft", "alt_kd") if sc == "altitude_step" else ("vt_fps", "spd_kd")
        m = d["metrics"][sig]
        kd = cols[loop]
        rows.append([sc, case or "as shipped", f"{float(kd.min()):.3g} to {float(kd.max()):.3g}",
                     _f(m["rise_time_s"]), _f(m["settling_time_s"]), _f(m["overshoot_pct"]),
                     _f(m["steady_state_error"], 2), *_flight(d)])
    return rows


def envelope_rows(runs: Runs) -> tuple[list[list[str]], str]:
    """fpid-lqr against pid-lqr at every ENVELOPE_POINTS point, and a sentence of the totals."""
    rows = []
    diffs = {"h_ft": [], "vt_fps": []}
    for h, v in ENVELOPE_POINTS:
        for sc, sig in (("altitude_step", "h_ft"), ("airspeed_step", "vt_fps")):
            got = {}
            for c in ENVELOPE_CONTROLLERS:
                job = Job(sc, c, case=f"{h:g} ft / {v:g} KCAS",
                          extra=(("trim.altitude_ft", h), ("trim.airspeed_kts", v)))
                if job.key in runs.results:
                    got[c] = runs.results[job.key][0]
            if len(got) < 2:
                continue
            a, b = (got[c]["metrics"][sig] for c in ENVELOPE_CONTROLLERS)
            ta, tb = _num(a["settling_time_s"]), _num(b["settling_time_s"])
            if math.isfinite(ta) and math.isfinite(tb):
                diffs[sig].append(ta - tb)
            worst = max(got.values(), key=lambda d: (d["metrics"].get("handling") or {})
                        .get("dnz_max_g") or 0.0)
            rows.append([f"{h:g} ft / {v:g} KCAS", sc, _f(a["settling_time_s"]),
                         _f(b["settling_time_s"]), _f(a["overshoot_pct"]), _f(b["overshoot_pct"]),
                         *_flight(worst)])
    parts = []
    for sig, name in (("h_ft", "+100 ft"), ("vt_fps", "+15 ft/s")):
        d = np.array(diffs[sig])
        if d.size:
            parts.append(f"{name}: fpid-lqr settles sooner at {int(np.sum(d < 0))} of {d.size} "
                         f"points and later at {int(np.sum(d > 0))}; its settling minus "
                         f"pid-lqr's is {float(np.mean(d)):+.2f} s on average, "
                         f"{float(np.min(d)):+.2f} to {float(np.max(d)):+.2f} s")
    return rows, "; ".join(parts) + "." if parts else ""


_ENVELOPE_HEAD = ["point", "scenario", "settling fpid-lqr [s]", "settling pid-lqr [s]",
                  "overshoot fpid-lqr [%]", "overshoot pid-lqr [%]",
                  *(f"{h} (the worse)" for h in _FLIGHT_HEAD)]


_KD_HEAD = ["scenario", "fpid-lqr", "kd flown", "rise [s]", "settling 2 % [s]", "overshoot [%]",
            "steady-state error", *_FLIGHT_HEAD]


def _kd_text(runs: Runs) -> str:
    """What the Kd flights show, from their numbers."""
    def get(sc: str, case: str) -> dict | None:
        extra = next((e for s_, c, e in KD_CASES if (s_, c) == (sc, case)), ())
        r = runs.results.get(Job(sc, "fpid-lqr", case=case, extra=extra).key)
        return None if r is None else r[0]["metrics"]["h_ft" if sc == "altitude_step" else "vt_fps"]

    a0, a1 = get("altitude_step", ""), get("altitude_step", "kd 0.0005")
    s0, s1 = get("altitude_step", "shaped"), get("altitude_step", "shaped, kd 0.001")
    v0, v1 = get("airspeed_step", ""), get("airspeed_step", "kd 0.5")
    if None in (a0, a1, s0, s1, v0, v1):
        return ""
    d = lambda a, b, k: _num(b[k]) - _num(a[k])   # noqa: E731
    return (f"On the paper's raw altitude step, kd = 0.0005 changes the overshoot by "
            f"{_f(d(a0, a1, 'overshoot_pct'))} points and the settling by "
            f"{_f(d(a0, a1, 'settling_time_s'))} s; with the harness's command shaping, kd = 0.001 "
            f"changes the settling by {_f(d(s0, s1, 'settling_time_s'))} s; on the airspeed step, "
            f"kd = 0.5 changes the rise time by {_f(d(v0, v1, 'rise_time_s'))} s. The altitude "
            "loop's derivative is on the measured climb rate, and gamma is about h' / V: a flight "
            "path the LQR already tracks, so kd mostly softens the PI (a PI softened by "
            "1 / (1 + 2 kd V) flies about the same figures: README, `python tools/kd_sweep.py`). "
            "fpid-lqr ships with kd = 0; the Kd column schedules fpid's altitude loop, whose "
            "kd = 0.02 damps the pitch where there is no LQR.")


def scenario_path(name: str) -> Path:
    return SCENARIO_DIR / f"{name}.toml"


def fly_job(job: Job) -> tuple[dict, dict]:
    """Fly one job: ``(run_scenario(...).as_dict(), {column: array})``; a worker function."""
    from autopilot.loop import run_scenario
    from autopilot.scenario import load_scenario

    s = load_scenario(scenario_path(job.scenario)).with_options(**job.overrides())
    r = run_scenario(s, log=False)
    d = r.as_dict()
    cols = {k: np.asarray(r.data[k], dtype=float) for k in _KEEP if k in r.data}
    return d, cols


def _versions() -> dict[str, str]:
    import jsbsim

    import autopilot
    return {"jsbsim": jsbsim.__version__, "autopilot": autopilot.__version__,
            "numpy": np.__version__}


# --------------------------------------------------------------------------- numbers

def _f(v: float | None, digits: int = 1) -> str:
    """A measured number as the report writes it; None / NaN is 'not reached'."""
    if v is None or not math.isfinite(v):
        return "not reached"
    s = f"{v:.{digits}f}"
    return "0." + "0" * digits if s == "-0." + "0" * digits else s


def _num(v: float | None) -> float:
    return float("nan") if v is None else float(v)


@dataclass
class Runs:
    results: dict[str, tuple[dict, dict]] = field(default_factory=dict)

    def get(self, scenario: str, controller: str = "fpid-lqr", aircraft: str = "c172p",
            estimator: str | None = None) -> tuple[dict, dict]:
        return self.results[Job(scenario, controller, aircraft, estimator).key]


def _step(d: dict, signal: str) -> dict:
    return d["metrics"][signal]


def _segment(d: dict, k: int) -> dict:
    return d["metrics"]["segments"][k]


def _open_loop(cols: dict, t_s: float) -> dict[str, float]:
    """Airspeed and altitude change of an open-loop run from their value at t_s."""
    t = cols["t_s"]
    i0 = int(np.searchsorted(t, t_s - 1e-9))
    dv = cols["vt_fps"][i0:] - cols["vt_fps"][i0]
    dh = cols["h_ft"][i0:] - cols["h_ft"][i0]
    return {"v0": float(cols["vt_fps"][i0]), "dv_max": float(dv.max()), "dv_min": float(dv.min()),
            "dv_end": float(dv[-1]), "dh_end": float(dh[-1]), "dh_max": float(dh.max()),
            "t_end": float(t[-1]), "t_peak": float(t[i0 + int(np.argmax(dv))]),
            "dv_min_after": float(dv[int(np.argmax(dv)):].min())}


def _better(a: float | None, b: float | None) -> bool:
    """a is better than b (lower; 'not reached' is worst; a tie is not better)."""
    a, b = _num(a), _num(b)
    if math.isnan(a):
        return False
    return math.isnan(b) or a < b - 1e-9


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


# --------------------------------------------------------------------------- claims

@dataclass(frozen=True)
class Claim:
    id: str
    section: str
    figure: str
    paper: str
    measured: str
    verdict: str
    reason: str


def claims(runs: Runs) -> list[Claim]:
    out: list[Claim] = []
    add = lambda *a: out.append(Claim(*a))   # noqa: E731

    _claims_51(runs, add)
    _claims_52(runs, add)
    fh, fv, gh, gv = _claims_53(runs, add)
    _claims_54(runs, add)
    na, ra, rn = _claims_55(runs, add)
    _claims_abstract(runs, add, fh, fv, gh, na, ra, rn)
    order = {"abstract": 0, "5.1": 1, "5.2": 2, "5.3": 3, "5.4": 4, "5.5": 5}
    out.sort(key=lambda c: (order[c.section], c.id))
    return out


def _claims_51(runs: Runs, add) -> None:
    """Section 5.1 (Fig. 7-8): the closed-loop steps."""
    a, ac_ = runs.get("airspeed_step")
    a_v0 = float(ac_["vt_fps"][0])
    sa = _step(a, "vt_fps")
    ha = _step(a, "h_ft")
    ok = a["terminated"] is None and math.isfinite(_num(sa["settling_time_s"])) \
        and abs(_num(sa["steady_state_error"])) < 0.5
    add("5.1-a", "5.1", "Fig. 7",
        "the Fuzzy-PID controller was given a step of 200 ft/s as a reference for the airspeed "
        "input. The controller should be able to track that reference airspeed",
        f"+15 ft/s step (fpid-lqr): settling {_f(sa['settling_time_s'])} s, overshoot "
        f"{_f(sa['overshoot_pct'])} %, steady-state error {_f(sa['steady_state_error'], 2)} ft/s",
        "holds partly" if ok else "does not hold",
        "tracked to the reference, but a 200 ft/s step (to 300 ft/s) is beyond a stock C172 "
        f"(trim {_f(a_v0)} ft/s TAS at 5000 ft / 100 KCAS): flown as +15 ft/s")
    h, _ = runs.get("altitude_step")
    sh = _step(h, "h_ft")
    ok = h["terminated"] is None and abs(_num(sh["steady_state_error"])) < 1.0 \
        and _num(ha["max_abs_deviation"]) < 20.0
    add("5.1-b", "5.1", "Fig. 8",
        "while another Fuzzy- PID controller was regulating the attitude, as shown in Fig.8",
        f"altitude held within {_f(ha['max_abs_deviation'])} ft during the airspeed step; "
        f"+100 ft step: settling {_f(sh['settling_time_s'])} s, overshoot "
        f"{_f(sh['overshoot_pct'])} %, steady-state error {_f(sh['steady_state_error'], 2)} ft",
        "holds" if ok else "does not hold",
        "read as the altitude loop (Fig. 8 shows altitude); held within 20 ft and stepped with "
        "under 1 ft of error" if ok else "altitude not held within 20 ft or a standing error")


def _claims_52(runs: Runs, add) -> None:
    """Section 5.2 (Fig. 9-12): the open-loop tests."""
    th, thc = runs.get("throttle_step_elevator_fixed")
    o = _open_loop(thc, 6.0)
    add("5.2-a", "5.2", "Fig. 9",
        "Fig. 9 shown that the airspeed was increased from 200 ft/s to 300 ft/s at 6s",
        f"throttle +0.15 at 6 s from {_f(o['v0'])} ft/s: peak {_f(o['dv_max'], 1)} ft/s at "
        f"{_f(o['t_peak'], 1)} s, then down to {_f(o['dv_min_after'], 1)} ft/s, "
        f"{_f(o['dv_end'], 1)} ft/s at {_f(o['t_end'], 0)} s",
        "does not hold" if o["dv_max"] < 50.0 else "holds partly",
        "with the elevator fixed, more power excites the phugoid: airspeed rises briefly and "
        "swings back towards trim while the aircraft climbs (criterion: +50 ft/s or more); "
        "no C172 reaches 300 ft/s")
    add("5.2-b", "5.2", "Fig. 10",
        "while the altitude was increasing slowly to 360 ft as we expected as shown Fig.10",
        f"altitude {_f(o['dh_end'], 0)} ft above its value at 6 s after {_f(o['t_end'] - 6.0, 0)} s "
        f"(peak {_f(o['dh_max'], 0)} ft)",
        "holds partly" if o["dh_end"] > 0 else "does not hold",
        "the altitude increases (the extra power goes into a climb); the paper's 360 ft has no "
        "time base or start altitude to compare against")
    el, elc = runs.get("elevator_step_throttle_fixed")
    o = _open_loop(elc, 6.0)
    big = max(abs(o["dv_min"]), abs(o["dv_max"]))
    add("5.2-c", "5.2", "Fig. 11",
        "The throttle control is fixed while the elevator increased. Fig.11 show that the "
        "airspeed was not affected",
        f"elevator -0.02 (nose up) at 6 s: airspeed {_f(o['dv_min'], 1)} ft/s at its lowest, "
        f"{_f(o['dv_end'], 1)} ft/s at {_f(o['t_end'], 0)} s",
        "holds" if big < 2.0 else "does not hold",
        "nose-up elevator at fixed power trades airspeed for height: the airspeed is affected"
        if big >= 2.0 else "airspeed within 2 ft/s")
    add("5.2-d", "5.2", "Fig. 12",
        "while the altitude increased with elevation, as shown in Fig.12",
        f"altitude {_f(o['dh_end'], 0)} ft above its value at 6 s after {_f(o['t_end'] - 6.0, 0)} s",
        "holds" if o["dh_end"] > 0 else "does not hold",
        "nose up, the aircraft climbs" if o["dh_end"] > 0 else "the aircraft did not climb")


def _claims_53(runs: Runs, add) -> Any:
    """Section 5.3 (Fig. 13-15): the comparison; returns the fpid-lqr and fpid step metrics
    (altitude, airspeed) the abstract's claims read."""
    def get_c(sc: str, c: str) -> dict:
        return runs.get(sc, c, STOCK[1] if c == STOCK[0] else "c172p")[0]

    names = [c for c in list(CONTROLLERS) + [STOCK[0]]
             if Job("altitude_step", c, STOCK[1] if c == STOCK[0] else "c172p").key in runs.results]

    settle_h = {c: _num(_step(get_c("altitude_step", c), "h_ft")["settling_time_s"]) for c in names}
    settle_v = {c: _num(_step(get_c("airspeed_step", c), "vt_fps")["settling_time_s"]) for c in names}

    def best(d: dict) -> list[str]:
        fin = {c: v for c, v in d.items() if math.isfinite(v)}
        if not fin:
            return []
        m = min(fin.values())
        return [c for c, v in fin.items() if v == m]

    bh, bv = best(settle_h), best(settle_v)
    wins = ("fpid-lqr" in bh) + ("fpid-lqr" in bv)
    add("5.3-a", "5.3", "Fig. 13-15",
        "It noticed that the proposed Fuzzy-PID with the LQR controller has the best performance",
        f"shortest settling of the +100 ft step: {', '.join(bh) or 'none'} "
        f"({_f(settle_h[bh[0]] if bh else None)} s), fpid-lqr {_f(settle_h['fpid-lqr'])} s; "
        f"of the +15 ft/s step: {', '.join(bv) or 'none'} "
        f"({_f(settle_v[bv[0]] if bv else None)} s), fpid-lqr {_f(settle_v['fpid-lqr'])} s",
        ("holds", "holds partly", "holds")[wins] if wins else "does not hold",
        f"best settling time among the {len(names)} controllers in {wins} of the 2 steps "
        "(the paper compares two)")
    fh, fv = _step(get_c("altitude_step", "fpid-lqr"), "h_ft"), _step(get_c("airspeed_step", "fpid-lqr"), "vt_fps")
    gh, gv = _step(get_c("altitude_step", "fpid"), "h_ft"), _step(get_c("airspeed_step", "fpid"), "vt_fps")
    keys = (("settling_time_s", "settling"), ("peak_time_s", "peak time"),
            ("rise_time_s", "rise time"), ("overshoot_pct", "overshoot"))
    for cid, fig, sig, f_, g_, unit in (("5.3-c", "Fig. 14", "airspeed", fv, gv, "ft/s"),
                                        ("5.3-d", "Fig. 15", "altitude", fh, gh, "ft")):
        imp = [lab for k, lab in keys if _better(f_[k], g_[k])]
        meas = "; ".join(f"{lab} {_f(f_[k])} against {_f(g_[k])}" + (" %" if k == "overshoot_pct" else " s")
                         for k, lab in keys)
        add(cid, "5.3", fig,
            "Compared to the proposal controller with Fuzzy PID, the settling, peak time, rising "
            f"time, and overshoot have been improved, as shown in Figs. 14, 15 ({sig})",
            f"{sig} step, fpid-lqr against fpid: {meas}",
            "holds" if len(imp) == 4 else ("holds partly" if imp else "does not hold"),
            f"improved: {', '.join(imp) if imp else 'none'} ({len(imp)} of 4)")
    n_better = (int(_better(fh["settling_time_s"], gh["settling_time_s"]))
                + int(_better(fv["settling_time_s"], gv["settling_time_s"])))
    add("5.3-b", "5.3", "Fig. 13-15",
        "has achieved a better response than the Fuzzy PID controller",
        f"settling fpid-lqr / fpid: altitude {_f(fh['settling_time_s'])} / {_f(gh['settling_time_s'])} s, "
        f"airspeed {_f(fv['settling_time_s'])} / {_f(gv['settling_time_s'])} s; overshoot altitude "
        f"{_f(fh['overshoot_pct'])} / {_f(gh['overshoot_pct'])} %",
        ("does not hold", "holds partly", "holds")[n_better],
        f"fpid-lqr settles sooner in {n_better} of the 2 steps")
    return fh, fv, gh, gv


def _claims_54(runs: Runs, add) -> None:
    """Section 5.4 (Fig. 16): the disturbances."""
    p, pc = runs.get("pitch_disturbance")
    th0 = pc["theta_rad"][0]
    dth = float(np.max(np.abs(pc["theta_rad"] - th0)) * 180 / math.pi)
    hp = _step(p, "h_ft")
    ok = p["terminated"] is None and abs(_num(hp["steady_state_error"])) < 2.0
    add("5.4", "5.4", "Fig. 16",
        "It is seen that the controller's response is to work properly when we considered the "
        "disturbance effects",
        f"elevator pulse and 5 ft/s gust: pitch up to {_f(dth, 2)} deg from trim, altitude within "
        f"{_f(hp['max_abs_deviation'])} ft, final error {_f(hp['steady_state_error'], 2)} ft, "
        f"{'ran to the end' if p['terminated'] is None else 'terminated: ' + p['terminated']}",
        "holds" if ok else "does not hold",
        "the disturbances are rejected and the aircraft comes back to the held altitude"
        if ok else "not recovered")


def _claims_55(runs: Runs, add) -> Any:
    """Section 5.5 (Fig. 17-18): the AUKF; returns the AUKF run and the RMS pitch errors with
    and without it."""
    na, nac = runs.get("noise_aukf", estimator="aukf")
    nn, nnc = runs.get("noise_aukf", estimator="none")
    ea = nac["/estimate/theta_rad"] - nac["theta_rad"]
    en = nnc["/measurement/theta_rad"] - nnc["theta_rad"]
    ra, rn, pa, pn = _rms(ea), _rms(en), float(np.max(np.abs(ea))), float(np.max(np.abs(en)))
    from autopilot.scenario import load_scenario
    sn = load_scenario(scenario_path("noise_aukf"))
    deg = 180.0 / math.pi
    sig = float(sn.doc["sensors"]["noise_std"]["theta_rad"]) * deg
    qd = float(sn.doc["estimator"]["process_noise"][3]) * sn.rate_hz * deg ** 2
    add("5.5-a", "5.5", "Fig. 17",
        "the noises parameters are taken as Q_k=0.4, R_k =0.6",
        f"as flown: pitch sensor sigma {_f(sig, 3)} deg (R = {_f(sig ** 2, 2)} deg^2), filter "
        f"process noise on pitch {_f(qd, 2)} deg^2/s",
        "cannot be tested",
        "the paper gives no units; read as deg^2 on pitch (the paper's roll is read as pitch: "
        "only the longitudinal axis is controlled); a setting, not a result")
    add("5.5-b", "5.5", "Fig. 17",
        "It is noticed that the roll angle controller with AUKF Reduces the noise effects when "
        "compared to the controller without noise under the same conditions",
        f"pitch flown on, RMS error from the truth: {_f(ra, 4)} rad with the AUKF, {_f(rn, 4)} rad "
        "on raw measurements",
        "holds" if ra < rn else "does not hold",
        "pitch read for roll; the AUKF estimate is closer to the truth than the raw sensor"
        if ra < rn else "the AUKF does not reduce the error")
    ok_a, ok_n = pa <= 0.05, pn <= 0.1
    add("5.5-c", "5.5", "Fig. 18",
        "the error in the controller of the roll angle based on AUKF is between -0.05 to 0.05 "
        "while the error in the controller of the roll angle with noise is between -0.1 to 0.1",
        f"peak |pitch error| {_f(pa, 4)} rad with the AUKF, {_f(pn, 4)} rad without",
        "holds" if ok_a and ok_n and pa < pn else ("holds partly" if ok_a else "does not hold"),
        "read in rad on pitch; both within the paper's bands, the AUKF's the narrower"
        if ok_a and ok_n and pa < pn else "outside the paper's band")
    return na, ra, rn


def _claims_abstract(runs: Runs, add, fh, fv, gh, na, ra, rn) -> None:
    """The abstract's claims, from what sections 5.3 and 5.5 measured."""
    all_ok = all(d["terminated"] is None for d, _ in runs.results.values()
                 if d["controller"] == "fpid-lqr")
    rob = [runs.results[j.key][0] for j in (Job("controller_comparison", "fpid-lqr", ac, case=case,
                                                 extra=extra) for case, ac, extra in ROBUSTNESS[1:])
           if j.key in runs.results]
    settled = [d for d in rob if d["terminated"] is None and len(d["metrics"]["segments"]) == 2
               and all(math.isfinite(_num(g["metrics"]["settling_time_s"]))
                       for g in d["metrics"]["segments"])]
    robust = ("" if not rob else
              f"; robustness (mass, CG, design point, actuator lag): "
              f"{len(settled)} of {len(rob)} cases settle both steps in the run")
    verdict = ("does not hold" if not all_ok else
               "holds" if rob and len(settled) == len(rob) else "holds partly")
    add("A-1", "abstract", "-",
        "The inner feedback loop controller is a Linear Quadratic Regulator (LQR) to provide "
        "robust (adaptive) stability",
        f"fpid-lqr flew every scenario to the end: {'yes' if all_ok else 'no'}; +100 ft "
        f"overshoot {_f(fh['overshoot_pct'])} % against {_f(gh['overshoot_pct'])} % without the "
        f"LQR (fpid){robust}",
        verdict,
        ("stable and settled in every robustness case flown (mass, CG, the design point off by "
         "10 KCAS / 2000 ft, actuator lag)" if verdict == "holds" else
         "stable wherever flown, but not every robustness case settles both steps (see Robustness)"
         if rob and all_ok else "robustness not flown in this set" if all_ok else "a run ended early"))
    ok = abs(_num(fh["steady_state_error"])) < 1.0 and abs(_num(fv["steady_state_error"])) < 0.5
    add("A-2", "abstract", "-",
        "the outer loop controller is based on Fuzzy-PID (Proportional, Integral, and Derivative) "
        "algorithm to provide reference signal tracking. The proposed dual controller is to "
        "control the position (altitude) and velocity (airspeed) of an aircraft",
        f"steady-state error {_f(fh['steady_state_error'], 2)} ft (+100 ft), "
        f"{_f(fv['steady_state_error'], 2)} ft/s (+15 ft/s)",
        "holds" if ok else "does not hold",
        "both references tracked (under 1 ft, 0.5 ft/s)" if ok else "a standing error")
    add("A-3", "abstract", "-",
        "An adaptive Unscented Kalman Filter (AUKF) is employed to track the reference signal "
        "and is decreased the Gaussian noise",
        f"pitch error RMS {_f(ra, 4)} rad (AUKF) against {_f(rn, 4)} rad (raw); +100 ft on the "
        f"AUKF settles in {_f(_step(na, 'h_ft')['settling_time_s'])} s",
        "holds" if ra < rn else "does not hold",
        "the noise the autopilot sees is reduced" if ra < rn else "not reduced")
    n_end = sum(d["terminated"] is None for d, _ in runs.results.values())
    add("A-4", "abstract", "-",
        "The stability and robustness of the system have been verified in a simulation experiment",
        f"{n_end} of {len(runs.results)} runs flew to the end{robust}",
        verdict if n_end == len(runs.results) else "holds partly",
        "the paper's experiments and the robustness cases of this report" if rob else
        "the paper's experiments only (reduced set)")


# --------------------------------------------------------------------------- tables

def comparison_rows(runs: Runs) -> list[list[str]]:
    rows = []
    names = list(CONTROLLERS) + [STOCK[0]]
    for sc in COMPARED:
        for c in names:
            ac = STOCK[1] if c == STOCK[0] else "c172p"
            key = Job(sc, c, ac).key
            if key not in runs.results:
                continue
            d = runs.results[key][0]
            hnd = d["metrics"].get("handling") or {}
            env = d.get("envelope") or {}
            for g in d["metrics"]["segments"]:
                m = g["metrics"]
                unit = "ft" if g["signal"] == "h_ft" else "ft/s"
                held = "; ".join(f"{k} {_f(v, 1)}" for k, v in sorted(g["held_max_abs_deviation"].items()))
                rows.append([sc, ac, c, f"{g['signal']} {g['change']:+g} {unit} at {_f(g['t_s'], 1)} s",
                             _f(m["rise_time_s"]), _f(m["settling_time_s"]), _f(m["overshoot_pct"]),
                             _f(m["steady_state_error"], 2), held,
                             _f(hnd.get("dnz_max_g"), 3), _f(env.get("bank_max_deg"), 2),
                             d["terminated"] or "-"])
    return rows


_COMPARISON_HEAD = ["scenario", "aircraft", "controller", "segment", "rise [s]", "settling 2 % [s]",
                    "overshoot [%]", "steady-state error", "held max dev", "max abs(nz-1) [g]",
                    "max bank [deg]", "terminated"]


def _md_table(head: list[str], rows: list[list[str]]) -> str:
    esc = lambda s: str(s).replace("|", "\\|")   # noqa: E731
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(esc(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


# --------------------------------------------------------------------------- figures

def _figure(n: int, w: float = 6.4, h: float = 3.6):
    from matplotlib.figure import Figure
    fig = Figure(figsize=(w, h), dpi=_DPI)
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    return fig, list(axes)


def _save(fig, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    FigureCanvasAgg(fig)
    fig.tight_layout()
    write_output(None, path, lambda f: fig.savefig(f, format="png", dpi=_DPI,
                                                  metadata={"Software": None}))


_STYLE = {"fpid-lqr": ("C0", "-"), "pid-lqr": ("C1", "--"), "fpid": ("C3", "-"), "pid": ("C4", ":"),
          "tecs": ("C2", "-."), "cascade-pid": ("C5", "--"), "jsbsim-ap": ("C7", ":")}


def figures(runs: Runs, out: Path) -> list[tuple[str, str]]:
    """Write every figure; return ``[(file name, caption)]`` in the paper's order."""
    made: list[tuple[str, str]] = []

    def done(fig, name: str, caption: str) -> None:
        _save(fig, out / name)
        made.append((name, caption))

    _membership_figures(done)
    _flight_figures(runs, done)
    _aukf_figures(runs, done)
    return made


def _membership_figures(done) -> None:
    """Fig. 4-5: the membership functions the c172p flies (its [fuzzy] table, or the default)."""
    from autopilot.controllers.fuzzy import FuzzyConfig, config_engine
    from autopilot.profile import load_profile

    x = np.linspace(-1.0, 1.0, 801)
    eng = config_engine(load_profile("c172p").fuzzy or FuzzyConfig())
    for num, name, parts, vars_, cap in (
            (4, "fig04_input_membership.png", (eng.partition, eng.de_partition), ("e", "de"),
             "Fig. 4. The membership functions of the inputs e and de (normalised), from the code's partition"),
            (5, "fig05_output_membership.png", (eng.output_partition,) * 3, ("dKp", "dKi", "dKd"),
             "Fig. 5. The membership functions of the outputs dKp, dKi, dKd (normalised), from the code's partition")):
        fig, axes = _figure(len(vars_), 6.4, 1.9 * len(vars_))
        for ax, v, part in zip(axes, vars_, parts):
            mu = part.membership(x)
            for k, lab in enumerate(part.labels):
                ax.plot(x, mu[:, k], label=lab)
            ax.set_ylabel(f"mu({v})")
            ax.set_ylim(-0.05, 1.35)
        axes[0].legend(ncol=7, fontsize=7, loc="upper center", frameon=False)
        axes[-1].set_xlabel("normalised value")
        done(fig, name, cap)


def _axes_in_time(ax, ylabel: str) -> None:
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)


def _flight_figures(runs: Runs, done) -> None:
    """Fig. 7-16: the steps, the open-loop tests, the comparison and the disturbances."""
    def single(scn: str, col: str, ylabel: str, name: str, caption: str, ref: str | None = None,
               scale: float = 1.0) -> None:
        _, c = runs.get(scn)
        fig, (ax,) = _figure(1)
        ax.plot(c["t_s"], c[col] * scale, label="flown")
        if ref:
            ax.plot(c["t_s"], c[ref], "k--", lw=0.8, label="reference")
            ax.legend(fontsize=8)
        _axes_in_time(ax, ylabel)
        done(fig, name, caption)

    single("airspeed_step", "vt_fps", "airspeed [ft/s]", "fig07_airspeed_step.png",
           "Fig. 7. Airspeed, +15 ft/s step (fpid-lqr)", "vt_ref_fps")
    single("altitude_step", "h_ft", "altitude [ft]", "fig08_altitude_step.png",
           "Fig. 8. Altitude, +100 ft step (fpid-lqr)", "h_ref_ft")
    single("throttle_step_elevator_fixed", "vt_fps", "airspeed [ft/s]", "fig09_throttle_airspeed.png",
           "Fig. 9. Airspeed, throttle +0.15 at 6 s, elevator fixed")
    single("throttle_step_elevator_fixed", "h_ft", "altitude [ft]", "fig10_throttle_altitude.png",
           "Fig. 10. Altitude, throttle +0.15 at 6 s, elevator fixed")
    single("elevator_step_throttle_fixed", "vt_fps", "airspeed [ft/s]", "fig11_elevator_airspeed.png",
           "Fig. 11. Airspeed, elevator -0.02 (nose up) at 6 s, throttle fixed")
    single("elevator_step_throttle_fixed", "h_ft", "altitude [ft]", "fig12_elevator_altitude.png",
           "Fig. 12. Altitude, elevator -0.02 (nose up) at 6 s, throttle fixed")

    def overlay(scn: str, col: str, ylabel: str, name: str, caption: str, ref: str) -> None:
        fig, (ax,) = _figure(1, 6.4, 4.0)
        c = None
        for ctl in list(CONTROLLERS) + [STOCK[0]]:
            ac = STOCK[1] if ctl == STOCK[0] else "c172p"
            key = Job(scn, ctl, ac).key
            if key not in runs.results:
                continue
            c = runs.results[key][1]
            color, ls = _STYLE[ctl]
            ax.plot(c["t_s"], c[col], color=color, ls=ls, lw=1.1, label=f"{ctl} ({ac})")
        ax.plot(c["t_s"], c[ref], "k--", lw=0.7, label="reference")
        ax.legend(fontsize=7, ncol=2)
        _axes_in_time(ax, ylabel)
        done(fig, name, caption)

    overlay("controller_comparison", "vt_fps", "airspeed [ft/s]", "fig13_comparison_airspeed.png",
            "Fig. 13. Airspeed, +100 ft at 5 s and +15 ft/s at 40 s, every controller", "vt_ref_fps")
    overlay("airspeed_step", "vt_fps", "airspeed [ft/s]", "fig14_airspeed_controllers.png",
            "Fig. 14. Airspeed, +15 ft/s step, every controller", "vt_ref_fps")
    overlay("altitude_step", "h_ft", "altitude [ft]", "fig15_altitude_controllers.png",
            "Fig. 15. Altitude, +100 ft step, every controller", "h_ref_ft")
    single("pitch_disturbance", "theta_rad", "pitch [deg]", "fig16_pitch_disturbance.png",
           "Fig. 16. Pitch, elevator pulse at 10 s and 5 ft/s gust at 30 s (fpid-lqr)",
           scale=180 / math.pi)


def _aukf_figures(runs: Runs, done) -> None:
    """Fig. 17-18: pitch with the AUKF, and the error with and without it."""
    _, ca = runs.get("noise_aukf", estimator="aukf")
    _, cn = runs.get("noise_aukf", estimator="none")
    deg = 180 / math.pi
    fig, (ax,) = _figure(1)
    ax.plot(ca["t_s"], ca["/measurement/theta_rad"] * deg, color="0.7", lw=0.5, label="measured")
    ax.plot(ca["t_s"], ca["/estimate/theta_rad"] * deg, "C0", lw=1.0, label="AUKF estimate")
    ax.plot(ca["t_s"], ca["theta_rad"] * deg, "k--", lw=0.8, label="true")
    ax.legend(fontsize=8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("pitch [deg]")
    ax.grid(alpha=0.3)
    done(fig, "fig17_pitch_aukf.png", "Fig. 17. Pitch estimated by the AUKF (noise_aukf, +100 ft step)")
    fig, (ax,) = _figure(1)
    ax.plot(cn["t_s"], (cn["/measurement/theta_rad"] - cn["theta_rad"]) * deg, color="C3", lw=0.5,
            label="without AUKF (raw)")
    ax.plot(ca["t_s"], (ca["/estimate/theta_rad"] - ca["theta_rad"]) * deg, color="C0", lw=1.0,
            label="with AUKF")
    ax.legend(fontsize=8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("pitch error [deg]")
    ax.grid(alpha=0.3)
    done(fig, "fig18_pitch_error.png",
         "Fig. 18. Pitch error of what the autopilot flies on, with and without the AUKF")


# --------------------------------------------------------------------------- report

_READINGS = [
    ("Airspeed", "true airspeed in ft/s; the paper's 200 to 300 ft/s is beyond a stock C172 "
     "(its trim at 100 KCAS, 5000 ft is in claim 5.1-a): the steps are +15 ft/s."),
    ("Open-loop tests (5.2)", "'throttle increased while the elevator fixed' is throttle +0.15 at "
     "6 s with the elevator at trim; 'the elevator increased' is -0.02 (nose up) with the throttle "
     "at trim. The C172 answers with its phugoid, which the paper's figures do not show."),
    ("Plant", "the linear model (eq. 1) is JSBSim's own, linearised numerically at the trim; the "
     "engine is quasi-steady (the 5-state model has no rpm state)."),
    ("Dual loop (Fig. 6)", "the fuzzy-PIDs turn the altitude and airspeed errors into a "
     "flight-path and forward-speed reference that the LQR (on [u w q theta]) tracks, with a "
     "feedforward N; altitude is not in the LQR state."),
    ("Fuzzy-PID (Fig. 3-5, Table 3)", "seven trapezoids on [-1, 1], narrow near zero; Table 3's 49 "
     "rules, min/max Mamdani with centroid defuzzification; gains K = K0 + s dK."),
    ("Comparison (5.3)", "the paper's 'Fuzzy PID' is fpid (fuzzy-PIDs straight to elevator and "
     "throttle); pid-lqr, pid, tecs, cascade-pid and the c172x's stock autopilot are added."),
    ("Noise (5.5)", "the paper's roll angle is read as pitch (only the longitudinal axis is "
     "controlled); Q = 0.4, R = 0.6 have no units: read as deg^2 on pitch. Table 2's AUKF "
     "(alpha^-2(k+1) grows without bound) is read as a bounded fuzzy-adaptive R and fading factor."),
    ("Errors of Fig. 18", "the error is what the autopilot flies on minus the truth: the AUKF "
     "estimate, or the raw measurement without it; the paper's +/-0.05 and +/-0.1 read in rad."),
]


def claims_csv(cl: list[Claim]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["id", "section", "figure", "paper", "measured", "verdict", "reason"])
    for c in cl:
        w.writerow([c.id, c.section, c.figure, c.paper, c.measured, c.verdict, c.reason])
    return buf.getvalue()


def report_md(runs: Runs, cl: list[Claim], figs: list[tuple[str, str]], versions: dict,
              timing: str) -> str:
    counts: dict[str, int] = {}
    for c in cl:
        counts[c.verdict] = counts.get(c.verdict, 0) + 1
    lines = ["# The paper's section 5, flown on JSBSim",
             "",
             "Generated by `autopilot paper`: every experiment of section 5 of *UAV Control Based on "
             "Dual LQR and Fuzzy-PID Controller*, flown on JSBSim's Cessna 172 at 5000 ft / 100 KCAS "
             "(scenarios/paper/). Every number below is measured from these runs.",
             "",
             f"Versions: jsbsim {versions['jsbsim']}, autopilot {versions['autopilot']}, "
             f"numpy {versions['numpy']}.",
             "",
             timing,
             "",
             "## Claims",
             "",
             "Verdicts: " + ", ".join(f"{v} {counts[v]}" for v in
                                      ("holds", "holds partly", "does not hold", "cannot be tested")
                                      if v in counts) + ".",
             "",
             _md_table(["id", "figure", "the paper says", "measured", "verdict", "reason"],
                       [[c.id, c.figure, f"\"{c.paper}\"", c.measured, f"**{c.verdict}**", c.reason]
                        for c in cl]),
             "",
             "## How the paper is read",
             ""]
    lines += [f"- **{k}.** {v}" for k, v in _READINGS]
    lines += ["", "## Comparison of the controllers",
              "",
              "Per reference change (segment): step metrics of the stepped signal, the largest "
              "deviation of the held one (ft or ft/s), the largest |nz - 1| and bank of the run.",
              "",
              _md_table(_COMPARISON_HEAD, comparison_rows(runs)),
              ""]
    rob = robustness_rows(runs)
    if len(rob) > len(ROBUST_CONTROLLERS):
        lines += ["## Robustness", "",
                  "controller_comparison (+100 ft at 5 s, +15 ft/s at 40 s) flown off the paper's "
                  "point: mass and centre of gravity through JSBSim's point mass 0 (the pilot's "
                  "seat); the design point off by 10 KCAS and 2000 ft (the scenario's [design] "
                  "table: the LQR, its feedforward and trim references designed there, the "
                  "aircraft trimmed and stepped at 5000 ft / 100 KCAS, engaged without a bump); "
                  "and the c172x's elevator actuator lag and hysteresis. fpid has no model: its "
                  "integrators take up the trim it is engaged at, so the design point does not "
                  "move it. Beside the steps, the whole flight: the largest |nz - 1|, alpha and "
                  "bank, the time a command sat at its limit, the warnings and how it ended.", "",
                  _md_table(_ROBUST_HEAD, rob)]
    kd = kd_rows(runs)
    if len(kd) > 2:
        lines += ["", "## Table 3's Kd column", "",
                  "fpid-lqr flies kd = 0 in both loops, so Table 3's Kd column schedules nothing "
                  "there. Flown with kd > 0 (kd_span = kd / 3, the other spans' ratio, so the "
                  "column schedules it; the derivative on the measurement: the climb rate for "
                  "altitude, the filtered speed-error rate for airspeed):", "",
                  _md_table(_KD_HEAD, kd), "", _kd_text(runs)]
    env, env_text = envelope_rows(runs)
    if env:
        lines += ["", "## The fuzzy tuning across the envelope", "",
                  "fpid-lqr against pid-lqr (the same structure, Table 3's surface off: gains K0) "
                  "on the paper's +100 ft and +15 ft/s steps at the nine points of "
                  "paper_comparison.toml, each autopilot designed at the point it flies. "
                  + env_text, "", _md_table(_ENVELOPE_HEAD, env)]
    lines += [
              "", "## Figures", ""]
    for name, cap in figs:
        lines += [f"![{cap}]({name})", "", f"*{cap}*", ""]
    return "\n".join(lines).rstrip() + "\n"


def _write(path: Path, text: str) -> None:
    write_output(None, path, text)   # whole or not at all, one writer at a time


#: What `autopilot paper` writes in its DIR (autopilot.outputs.claim_outputs).
PAPER_OUTPUTS = ("REPORT.md", "claims.csv", "fig*.png")


def build_paper(out: str | os.PathLike = "runs/paper", *, workers: int | None = None,
                reduced: bool = False, progress=None) -> dict:
    """Fly section 5 and write DIR; return ``{"out", "runs", "wall_s", "claims"}``."""
    from autopilot.outputs import LEDGER_NAME, check_folder, claim_outputs, folder_lock

    out = check_folder("--out", out)
    made = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        with folder_lock("--out", out):   # one paper build at a time in a folder
            claim_outputs("--out", out, PAPER_OUTPUTS)   # never a file of the user's
            return _build_in(out, workers=workers, reduced=reduced, progress=progress)
    except BaseException:
        if made:                          # a build that wrote nothing leaves no folder
            with contextlib.suppress(OSError):
                if [f.name for f in out.iterdir()] == [LEDGER_NAME]:
                    (out / LEDGER_NAME).unlink()
                out.rmdir()
        raise


def _build_in(out: Path, *, workers: int | None, reduced: bool, progress) -> dict:
    todo = jobs(reduced)
    workers = workers or os.cpu_count() or 1
    t0 = time.perf_counter()
    runs = Runs()
    ctx = multiprocessing.get_context("fork")
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as ex:
        vfut = ex.submit(_versions)
        for job, res in zip(todo, ex.map(fly_job, todo)):
            runs.results[job.key] = res
            if progress:
                progress(job, res[0])
        versions = vfut.result()
    wall_fly = time.perf_counter() - t0
    cl = claims(runs)
    figs = figures(runs, out)
    wall = time.perf_counter() - t0
    load = os.getloadavg()[0]
    timing = (f"{TIMING_PREFIX} {len(todo)} runs flown in {wall_fly:.1f} s, report written in "
              f"{wall:.1f} s wall on {workers} workers (load average {load:.1f}).")
    _write(out / "claims.csv", claims_csv(cl))
    _write(out / "REPORT.md", report_md(runs, cl, figs, versions, timing))
    return {"out": str(out), "runs": len(todo), "wall_s": wall, "claims": cl, "timing": timing}


def cmd_paper(a) -> int:
    r = build_paper(a.out, workers=a.workers)
    counts: dict[str, int] = {}
    for c in r["claims"]:
        counts[c.verdict] = counts.get(c.verdict, 0) + 1
    print(f"{r['out']}: REPORT.md, claims.csv and the figures; "
          + ", ".join(f"{k} {v}" for k, v in counts.items()))
    print(r["timing"])
    return 0


