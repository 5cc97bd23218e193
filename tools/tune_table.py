"""Regenerate the README's tuned-against-shipped table (issue 11) from `autopilot tune` outputs.

    python tools/tune_table.py /tmp/tune/pid-lqr /tmp/tune/fpid-lqr ...   # one DIR a controller

Each DIR is an `autopilot tune ... --holdout FILE --out DIR` output folder: the table's costs and
held-out step metrics are the report's (`tune-<controller>.json`), and the flights as flown
(bank, load factor, alpha, slowest airspeed, saturation, terminations) are read back from the
results rows the tune wrote (`tune-<controller>-evaluations/*.csv`): the shipped and the tuned
runs of the training campaign and of the held-out one, picked out by their run ids.
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import sys
from pathlib import Path

import numpy as np

from autopilot.campaign.spec import load_campaign, run_id
from autopilot.tune import _training_runs, nest


REPO = Path(__file__).resolve().parents[1]


def _campaign_file(name: str) -> Path:
    """A campaign path as the report names it: as given to `tune` (relative to where it ran),
    else relative to the repository."""
    p = Path(name)
    return p if p.is_absolute() or p.exists() else REPO / p


def _ids(campaign: str, controller: str, overlay: dict | None) -> list[str]:
    """The run ids `autopilot tune` gives the campaign's runs flown with ``overlay``."""
    out = []
    for run in _training_runs(load_campaign(_campaign_file(campaign)), controller):
        doc = copy.deepcopy(run.doc)
        if overlay:
            doc["gains"] = copy.deepcopy(overlay)
        else:
            doc.pop("gains", None)
        out.append(run_id(doc))
    return out


def _rows(folder: Path) -> dict[str, dict[str, str]]:
    rows: dict[str, dict[str, str]] = {}
    for path in sorted(folder.glob("*.csv")):
        with path.open(newline="", encoding="utf-8") as f:
            for r in csv.DictReader(f):
                rows.setdefault(r["run_id"], r)
    return rows


def _num(r: dict, key: str) -> float:
    try:
        return float(r[key])
    except (KeyError, TypeError, ValueError):
        return math.nan


def flown(rows: dict, ids: list[str]) -> dict:
    """The envelope as flown over a set of runs: worst bank, |nz - 1|, alpha, slowest
    airspeed, saturation seconds, terminations; settled / stepped counts."""
    rs = [rows[i] for i in ids if i in rows]
    if len(rs) != len(ids):
        raise SystemExit(f"tune_table: {len(ids) - len(rs)} of {len(ids)} runs not in the results")

    def worst(key, fn=max):
        v = [_num(r, key) for r in rs]
        v = [x for x in v if math.isfinite(x)]
        return fn(v) if v else math.nan

    def settled(sig):
        stepped = [r for r in rs if r.get(f"{sig}.stepped") == "true"]
        ok = [r for r in stepped if math.isfinite(_num(r, f"{sig}.settling_time_s"))]
        return len(ok), len(stepped)

    return {"runs": len(rs), "not_ok": sum(r["status"] != "ok" for r in rs),
            "terminated": sum(r.get("terminated") not in ("", "false", "False", None) for r in rs),
            "bank_deg": worst("envelope.bank_max_deg"), "dnz_g": worst("handling.dnz_max_g"),
            "nz_max_g": worst("envelope.nz_max_g"), "nz_min_g": worst("envelope.nz_min_g", min),
            "alpha_deg": worst("envelope.alpha_max_deg"), "vc_min_kts": worst("envelope.vc_min_kts", min),
            "elev_sat_s": worst("elevator.saturation_time_s"),
            "thr_sat_s": worst("throttle.saturation_time_s"),
            "hdot_fpm": worst("handling.hdot_max_fpm"),
            "warnings": sum(int(_num(r, "warnings")) for r in rs if math.isfinite(_num(r, "warnings"))),
            "h_settled": settled("h_ft"), "vt_settled": settled("vt_fps")}


def summarise(folder: Path) -> dict:
    js = next(folder.glob("tune-*.json"))
    rep = json.loads(js.read_text(encoding="utf-8"))
    c = rep["controller"]
    overlay = nest({p["key"]: p["tuned"] for p in rep["parameters"]})
    rows = _rows(folder / f"tune-{c}-evaluations")
    out = {"controller": c, "report": rep}
    for name, camp in (("train", rep["training_campaign"]), ("hold", rep["holdout_campaign"])):
        out[name] = {"shipped": flown(rows, _ids(camp, c, None)),
                     "tuned": flown(rows, _ids(camp, c, overlay))}
    return out


def _f(v, fmt="{:.3f}"):
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


def _at_bound(p: dict, frac: float = 0.05) -> bool:
    span = p["high"] - p["low"]
    return span > 0 and min(p["tuned"] - p["low"], p["high"] - p["tuned"]) <= frac * span


def tables(sums: list[dict]) -> str:
    L = ["| controller | params | training cost shipped -> tuned | held-out cost shipped -> tuned "
         "| held-out terminated, shipped / tuned | tune wall [s] |", "|---|---|---|---|---|---|"]
    for s in sums:
        r = s["report"]
        L.append(f"| {s['controller']} | {len(r['parameters'])} | {_f(r['before']['cost'], '{:.4f}')}"
                 f" -> {_f(r['after']['cost'], '{:.4f}')} | "
                 f"{_f(r['holdout_before']['cost'], '{:.4f}')} -> {_f(r['holdout_after']['cost'], '{:.4f}')}"
                 f" | {s['hold']['shipped']['terminated'] + s['hold']['shipped']['not_ok']} / "
                 f"{s['hold']['tuned']['terminated'] + s['hold']['tuned']['not_ok']} | "
                 f"{r['wall_time_s']:.0f} |")
    L += ["", "Held-out parts (shipped -> tuned):", "",
          "| controller | ITAE h | ITAE vt | effort | load |", "|---|---|---|---|---|"]
    for s in sums:
        b, a = s["report"]["holdout_before"], s["report"]["holdout_after"]
        L.append(f"| {s['controller']} | " + " | ".join(
            f"{_f(b[k], '{:.4f}')} -> {_f(a[k], '{:.4f}')}" for k in ("itae_h", "itae_vt", "effort", "load"))
            + " |")
    L += ["", "Held-out step metrics (median over the stepped runs that settled; settled / stepped "
          "runs in brackets), shipped -> tuned:", "",
          "| controller | h settling [s] | h overshoot [%] | vt settling [s] | vt overshoot [%] "
          "| max abs(nz - 1) [g], median / worst |", "|---|---|---|---|---|---|"]
    for s in sums:
        mb, ma = s["report"]["holdout_before"]["metrics"], s["report"]["holdout_after"]["metrics"]
        hb, ha = s["hold"]["shipped"], s["hold"]["tuned"]

        def m(col, fmt="{:.1f}"):
            return f"{_f(mb[col]['median'], fmt)} -> {_f(ma[col]['median'], fmt)}"
        L.append(f"| {s['controller']} | {m('h_ft.settling_time_s')} ({hb['h_settled'][0]}/"
                 f"{hb['h_settled'][1]} -> {ha['h_settled'][0]}/{ha['h_settled'][1]}) | "
                 f"{m('h_ft.overshoot_pct')} | {m('vt_fps.settling_time_s')} ({hb['vt_settled'][0]}/"
                 f"{hb['vt_settled'][1]} -> {ha['vt_settled'][0]}/{ha['vt_settled'][1]}) | "
                 f"{m('vt_fps.overshoot_pct')} | "
                 f"{_f(mb['handling.dnz_max_g']['median'])} / {_f(mb['handling.dnz_max_g']['worst'])}"
                 f" -> {_f(ma['handling.dnz_max_g']['median'])} / {_f(ma['handling.dnz_max_g']['worst'])} |")
    L += ["", "The flights as flown, worst over training and held-out runs together (36 runs), "
          "shipped -> tuned:", "",
          "| controller | bank [deg] | nz [g] | alpha [deg] | slowest [KCAS] | elevator / throttle "
          "saturated [s] | max climb [fpm] | warnings |", "|---|---|---|---|---|---|---|---|"]
    for s in sums:
        def both(k, fn=max):
            return (fn(s["train"]["shipped"][k], s["hold"]["shipped"][k]),
                    fn(s["train"]["tuned"][k], s["hold"]["tuned"][k]))

        def arrow(k, fmt="{:.1f}", fn=max):
            b, a = both(k, fn)
            return f"{_f(b, fmt)} -> {_f(a, fmt)}"
        nb = (min(s["train"]["shipped"]["nz_min_g"], s["hold"]["shipped"]["nz_min_g"]),
              max(s["train"]["shipped"]["nz_max_g"], s["hold"]["shipped"]["nz_max_g"]))
        na = (min(s["train"]["tuned"]["nz_min_g"], s["hold"]["tuned"]["nz_min_g"]),
              max(s["train"]["tuned"]["nz_max_g"], s["hold"]["tuned"]["nz_max_g"]))
        eb, ea = both("elev_sat_s")
        tb, ta = both("thr_sat_s")
        wb = s["train"]["shipped"]["warnings"] + s["hold"]["shipped"]["warnings"]
        wa = s["train"]["tuned"]["warnings"] + s["hold"]["tuned"]["warnings"]
        L.append(f"| {s['controller']} | {arrow('bank_deg')} | {nb[0]:.2f}..{nb[1]:.2f} -> "
                 f"{na[0]:.2f}..{na[1]:.2f} | {arrow('alpha_deg')} | {arrow('vc_min_kts', fn=min)} | "
                 f"{eb:.1f} / {tb:.1f} -> {ea:.1f} / {ta:.1f} | {arrow('hdot_fpm', '{:.0f}')} | "
                 f"{wb} -> {wa} |")
    L += ["", "Tuned values (shipped -> tuned [bounds]; **at a bound**: within 5 % of the range "
          "from one):", ""]
    for s in sums:
        ps = s["report"]["parameters"]
        L.append(f"- {s['controller']}: " + "; ".join(
            f"`{p['key'].split('.', 1)[1]}` {p['shipped']:.4g} -> {p['tuned']:.4g} "
            f"[{p['low']:g}, {p['high']:g}]" + (" **at a bound**" if _at_bound(p) else "")
            for p in ps))
    return "\n".join(L) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path, help="autopilot tune --out folders")
    ap.add_argument("--json", type=Path, help="also write the summaries here")
    a = ap.parse_args(argv)
    sums = [summarise(d) for d in a.dirs]
    sys.stdout.write(tables(sums))
    if a.json:
        a.json.write_text(json.dumps([{k: v for k, v in s.items() if k != "report"} for s in sums],
                                     indent=1, default=float) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
