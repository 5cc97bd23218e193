"""The summary of a campaign: success rate, median and worst of every metric per group, and plots.

Groups are the controller, then the controller crossed with each key of ``summary.by``. Only
the runs that flew their whole duration (status ``ok``) enter the metric statistics, each
metric over the runs it applies to: step metrics (rise, settling, overshoot, peak time) over
the runs whose signal was stepped, ``max_abs_deviation`` over those where it was held, the
rest over all. "Worst" is the largest value, except for the steady-state error, where it is
the value of largest magnitude. A stepped run that never reached a step metric (never
settled) is counted in ``not_reached`` and left out of median and worst.

The plots are drawn on ``matplotlib.figure.Figure`` with the Agg canvas, as in
autopilot.plot: box plots of settling time and overshoot per controller, and, when the
campaign sweeps both trim altitude and airspeed, a map of one metric over them per controller.
"""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from autopilot.campaign.spec import Campaign
from autopilot.campaign.worker import METRIC_COLUMNS, SIGNALS
from autopilot.interfaces import RunStatus
from autopilot.outputs import json_text, write_output

__all__ = ["summarize", "group_stats", "format_summary", "SUMMARY_METRICS", "BOX_PLOT",
           "map_plot_name"]

_STEP_KEYS = ("rise_time_s", "settling_time_s", "overshoot_pct", "peak_time_s")
_HOLD_KEYS = ("max_abs_deviation",)
#: The metrics the summary reports (the trim values of the commands are not a performance).
SUMMARY_METRICS: tuple[str, ...] = tuple(m for m in METRIC_COLUMNS
                                         if not m.endswith(".stepped") and not m.endswith(".u_trim"))
BOX_PLOT = "box_settling_overshoot.png"
_CONTROLLER = "scenario.controller"


def map_plot_name(metric: str) -> str:
    return f"map_{metric.replace('.', '_')}.png"


def _float(text: str | None) -> float:
    if text is None or text == "":
        return math.nan
    return float(text)


def _population(rows: Sequence[Mapping[str, str]], metric: str) -> tuple[list[float], int]:
    """(finite values, not reached) of one metric over the ok rows it applies to."""
    signal, _, key = metric.partition(".")
    values: list[float] = []
    missing = 0
    for r in rows:
        if r["status"] != RunStatus.OK:
            continue
        if signal in SIGNALS:
            stepped = r.get(f"{signal}.stepped") == "true"
            if key in _STEP_KEYS and not stepped or key in _HOLD_KEYS and stepped:
                continue
        v = _float(r.get(metric))
        if math.isfinite(v):
            values.append(v)
        else:
            missing += 1
    return values, missing


def _stats(rows: Sequence[Mapping[str, str]], metric: str) -> dict[str, Any]:
    values, missing = _population(rows, metric)
    if not values:
        return {"n": 0, "median": None, "worst": None, "not_reached": missing}
    a = np.asarray(values)
    worst = a[np.argmax(np.abs(a))] if metric.endswith("steady_state_error") else a.max()
    return {"n": int(a.size), "median": float(np.median(a)), "worst": float(worst),
            "not_reached": missing}


def group_stats(rows: Sequence[Mapping[str, str]], *, metrics: Iterable[str] = SUMMARY_METRICS) -> dict[str, Any]:
    """Counts, success rate and per-metric ``{n, median, worst, not_reached}`` of some rows."""
    ok = sum(1 for r in rows if r["status"] == RunStatus.OK)
    terminated = Counter(r["terminated"] for r in rows if r.get("terminated"))
    errors = Counter(r["error"].split(":", 1)[0] for r in rows if r.get("error"))
    return {"runs": len(rows), "ok": ok, "failed": len(rows) - ok,
            "success_rate": ok / len(rows) if rows else None,
            "terminated": dict(terminated), "errors": dict(errors),
            "metrics": {m: _stats(rows, m) for m in metrics}}


def _groupings(campaign: Campaign) -> list[tuple[str, ...]]:
    out = [(_CONTROLLER,)]
    out += [(_CONTROLLER, b) for b in campaign.summary_by if b != _CONTROLLER]
    return out


def summarize(campaign: Campaign, rows: Sequence[Mapping[str, str]], *, out: str | Path | None = None) -> dict[str, Any]:
    """The campaign summary from its results rows (one per run); written into ``out`` if given.

    Writes ``out/summary.json``, ``out/box_settling_overshoot.png`` and, when trim altitude and
    airspeed are both swept, ``out/map_<metric>.png``.
    """
    rows = sorted(rows, key=lambda r: int(r["index"]))
    total = group_stats(rows)
    groups = []
    for keys in _groupings(campaign):
        buckets: dict[tuple, list] = {}
        for r in rows:
            buckets.setdefault(tuple(r.get(k, "") for k in keys), []).append(r)
        groups.append({"by": list(keys), "rows": [
            {"key": dict(zip(keys, kv)), **group_stats(rs)} for kv, rs in buckets.items()]})
    summary: dict[str, Any] = {
        "campaign": campaign.name, "source": campaign.source, "description": campaign.description,
        "seed": campaign.seed, "total_runs": len(campaign.runs), "runs": total["runs"],
        "ok": total["ok"], "failed": total["failed"], "success_rate": total["success_rate"],
        "terminated": total["terminated"], "errors": total["errors"],
        "screen_metrics": list(campaign.summary_metrics), "map_metric": campaign.map_metric,
        "overall": total["metrics"], "groups": groups, "plots": []}
    if out is not None:
        out = Path(out)
        if _box_plot(rows, out / BOX_PLOT):
            summary["plots"].append(BOX_PLOT)
        name = map_plot_name(campaign.map_metric)
        if _map_plot(rows, campaign.map_metric, out / name):
            summary["plots"].append(name)
        write_output(None, out / "summary.json", json_text(summary, indent=1) + "\n")
    return summary


# ------------------------------------------------------------------------------ table

def _num(v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.0f}"


def _cell(st: Mapping[str, Any]) -> str:
    if st["n"] == 0 and not st["not_reached"]:
        return "-"
    text = f"{_num(st['median'])} / {_num(st['worst'])}"
    if st["not_reached"]:
        text += f" [{st['not_reached']} n.r.]"
    return text


def format_summary(summary: Mapping[str, Any]) -> str:
    """The summary as text tables: one per grouping, metric cells "median / worst"."""
    rate = summary["success_rate"]
    lines = [f"campaign {summary['campaign']}: {summary['runs']} of {summary['total_runs']} runs, "
             f"{summary['ok']} ok, {summary['failed']} failed"
             + (f" ({100 * rate:.1f} % success)" if rate is not None else "")]
    if summary["terminated"] or summary["errors"]:
        reasons = {**summary["terminated"], **summary["errors"]}
        lines.append("  failures: " + ", ".join(f"{k} {v}" for k, v in reasons.items()))
    metrics = summary["screen_metrics"]
    for g in summary["groups"]:
        head = [*g["by"], "runs", "ok %", *metrics]
        body = []
        for r in g["rows"]:
            rate = r["success_rate"]
            body.append([*(str(r["key"][k]) for k in g["by"]), str(r["runs"]),
                         "-" if rate is None else f"{100 * rate:.1f}",
                         *(_cell(r["metrics"][m]) for m in metrics)])
        widths = [max(len(head[i]), *(len(b[i]) for b in body)) for i in range(len(head))]
        lines.append("")
        lines.append("  ".join(h.ljust(w) for h, w in zip(head, widths)).rstrip())
        for b in body:
            lines.append("  ".join(c.ljust(w) if i < len(g["by"]) else c.rjust(w)
                                   for i, (c, w) in enumerate(zip(b, widths))).rstrip())
    lines.append("")
    lines.append("cells: median / worst over the runs that flew to the end; n.r. = stepped runs "
                 "that never reached it")
    if summary["plots"]:
        lines.append("plots: " + ", ".join(summary["plots"]))
    return "\n".join(lines)


# ------------------------------------------------------------------------------ plots

def _figure(size_in: tuple[float, float]):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size_in, dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _controllers(rows: Sequence[Mapping[str, str]]) -> list[str]:
    return list(dict.fromkeys(r[_CONTROLLER] for r in rows))


def _box_plot(rows: Sequence[Mapping[str, str]], path: Path) -> bool:
    ctrls = _controllers(rows)
    panels = [(f"{s}.{k}", f"{s} {label}") for s in SIGNALS
              for k, label in (("settling_time_s", "settling time [s]"), ("overshoot_pct", "overshoot [%]"))]
    data = {m: [_population([r for r in rows if r[_CONTROLLER] == c], m) for c in ctrls]
            for m, _ in panels}
    if not any(vals for m in data for vals, _ in data[m]):
        return False
    fig = _figure((10.0, 7.0))
    axes = fig.subplots(2, 2)
    for ax, (m, label) in zip(axes.flat, panels):
        pops = data[m]
        if not any(vals for vals, _ in pops):
            never = sum(nr for _, nr in pops)
            text = (f"{label}: not reached by the {never} runs that stepped {m.split('.')[0]}"
                    if never else f"no run stepped {m.split('.')[0]}")
            ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes)
            ax.set_axis_off()
            continue
        ax.boxplot([vals if vals else [math.nan] for vals, _ in pops], showfliers=True)
        ax.set_xticks(range(1, len(ctrls) + 1),
                      [f"{c}\nn={len(v)}" + (f", {nr} n.r." if nr else "") for c, (v, nr) in zip(ctrls, pops)],
                      fontsize=8)
        ax.set_ylabel(label)
        ax.grid(True, axis="y", alpha=0.3)
    fig.suptitle("settling time (2 %) and overshoot per controller, runs that flew to the end")
    write_output(None, path, lambda f: fig.savefig(f, format="png"))
    return True


def _map_plot(rows: Sequence[Mapping[str, str]], metric: str, path: Path) -> bool:
    alts = sorted({_float(r["trim.altitude_ft"]) for r in rows})
    kts = sorted({_float(r["trim.airspeed_kts"]) for r in rows})
    if len(alts) < 2 or len(kts) < 2:
        return False
    # One panel per controller, and per aircraft too when several fly: envelopes differ.
    aircraft = list(dict.fromkeys(r["scenario.aircraft"] for r in rows))
    panels = list(dict.fromkeys((r[_CONTROLLER], r["scenario.aircraft"]) for r in rows))
    ncol = min(4, len(panels))
    nrow = math.ceil(len(panels) / ncol)
    fig = _figure((4.2 * ncol + 1.0, 3.4 * nrow + 0.4))
    axes = np.atleast_1d(fig.subplots(nrow, ncol, sharey=True, squeeze=False)).ravel()
    for ax in axes[len(panels):]:
        ax.set_axis_off()
    grids = []
    for c, ac in panels:
        z = np.full((len(alts), len(kts)), math.nan)
        failed = np.zeros_like(z, dtype=bool)
        never = np.zeros_like(z, dtype=bool)
        for i, h in enumerate(alts):
            for j, v in enumerate(kts):
                cell = [r for r in rows if r[_CONTROLLER] == c and r["scenario.aircraft"] == ac
                        and _float(r["trim.altitude_ft"]) == h and _float(r["trim.airspeed_kts"]) == v]
                vals, missing = _population(cell, metric)
                if vals:
                    z[i, j] = float(np.median(vals))
                never[i, j] = missing > 0 and not vals
                failed[i, j] = bool(cell) and all(r["status"] != RunStatus.OK for r in cell)
        grids.append((z, failed, never))
    finite = np.concatenate([z[np.isfinite(z)] for z, _, _ in grids]) if grids else np.array([])
    vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    mesh = None
    for k, (ax, (c, ac), (z, failed, never)) in enumerate(zip(axes, panels, grids)):
        mesh = ax.imshow(z, origin="lower", aspect="auto", cmap="viridis", vmin=vmin,
                         vmax=vmax if vmax > vmin else vmin + 1.0)
        for i in range(len(alts)):
            for j in range(len(kts)):
                if failed[i, j]:
                    txt, colour = "failed", "red"
                elif math.isfinite(z[i, j]):
                    txt, colour = f"{z[i, j]:.3g}", "white"
                else:
                    txt, colour = ("n.r." if never[i, j] else "-"), "black"
                ax.text(j, i, txt, ha="center", va="center", fontsize=7, color=colour)
        ax.set_xticks(range(len(kts)), [f"{v:g}" for v in kts])
        ax.set_yticks(range(len(alts)), [f"{h:g}" for h in alts])
        if k >= len(panels) - ncol:
            ax.set_xlabel("trim airspeed [KCAS]")
        if k % ncol == 0:
            ax.set_ylabel("trim altitude [ft]")
        ax.set_title(c if len(aircraft) == 1 else f"{c} on the {ac}")
    if mesh is not None:
        fig.colorbar(mesh, ax=list(axes[:len(panels)]), label=f"median {metric}")
    fig.suptitle(f"median {metric} over the trim points (runs that flew to the end)")
    write_output(None, path, lambda f: fig.savefig(f, format="png"))
    return True
