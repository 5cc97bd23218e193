"""Sweep altitude x airspeed, trim JSBSim at each point, and map what trims (and why not).

    python tools/envelope_sweep.py --out tools/out                 # both aircraft, CSV + PNG
    python tools/envelope_sweep.py --aircraft c172p --step-ft 2000
    python tools/envelope_sweep.py --identify                      # the [mixture] identification

Each point is trimmed with the profile's own trim() (its [mixture] schedule included), outside
the declared envelope too (the sweep checks the declaration, it does not obey it). A point that
trims records its throttle; one that does not records the cause trim() names: lift (too slow),
power (full throttle cannot balance the drag; the available hp is in the message) or the
mixture (the engine makes no power with the mixture it was given). Writes
<out>/envelope.csv, <out>/envelope.png and, per aircraft, the KCAS range that trims at each
altitude (<out>/envelope.md), the table the profiles' [envelope.by_altitude] is taken from.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import logging
import math
import re
import sys
from pathlib import Path

from autopilot.errors import ConfigError, TrimError
from autopilot.plant.session import JSBSimSession
from autopilot.plant.trim import best_power_mixture, full_throttle_power_hp, trim
from autopilot.profile import AircraftProfile, load_profile

CAUSES = ("trims", "lift", "power", "mixture", "ground", "other")
COLOURS = {"trims": "#2ca02c", "lift": "#1f77b4", "power": "#d62728", "mixture": "#ff7f0e",
           "ground": "#8c564b", "other": "#7f7f7f"}
FIELDS = ("aircraft", "altitude_ft", "airspeed_kts", "status", "throttle", "mixture",
          "density_altitude_ft", "alpha_deg", "elevator", "message")


def _open(profile: AircraftProfile, *, airspeed_min_kts: float, airspeed_max_kts: float,
          altitude_max_ft: float) -> AircraftProfile:
    """The profile with its declared envelope opened to the sweep's range (and no per-altitude table)."""
    return dataclasses.replace(profile, airspeed_min_kts=min(airspeed_min_kts, profile.airspeed_min_kts),
                               airspeed_max_kts=max(airspeed_max_kts, profile.airspeed_max_kts),
                               altitude_max_ft=max(altitude_max_ft, profile.altitude_max_ft),
                               airspeed_by_altitude=None)


def trim_point(profile: AircraftProfile, altitude_ft: float, airspeed_kts: float,
               gamma_deg: float = 0.0) -> dict:
    """Trim one point; a row for the CSV."""
    row = {"aircraft": profile.name, "altitude_ft": altitude_ft, "airspeed_kts": airspeed_kts,
           "throttle": "", "mixture": "", "density_altitude_ft": "", "alpha_deg": "",
           "elevator": "", "message": ""}
    with JSBSimSession(profile) as s:
        try:
            t = trim(s, altitude_ft=altitude_ft, airspeed_kts=airspeed_kts, gamma_deg=gamma_deg)
        except (TrimError, ConfigError) as exc:
            msg = str(exc)
            m = re.search(r": (lift|power|mixture|ground):", msg)
            row.update(status=m.group(1) if m else ("power" if "above throttle_max" in msg else "other"),
                       message=msg)
            return row
    row.update(status="trims", throttle=round(t.throttle, 4), mixture=round(t.mixture, 4),
               density_altitude_ft=round(t.density_altitude_ft, 1),
               alpha_deg=round(math.degrees(t.alpha_rad), 2), elevator=round(t.elevator, 4))
    return row


def sweep(profile: AircraftProfile, *, altitude_max_ft: float, step_ft: float,
          airspeed_min_kts: float, airspeed_max_kts: float, step_kts: float) -> list[dict]:
    wide = _open(profile, airspeed_min_kts=airspeed_min_kts, airspeed_max_kts=airspeed_max_kts,
                 altitude_max_ft=altitude_max_ft)
    rows = []
    # The lowest row is the lowest the harness flies (h_min_agl_ft over sea-level terrain):
    # at 0 ft the gear is on the ground and JSBSim does not trim in the air.
    alts = [max(i * step_ft, profile.h_min_agl_ft) for i in range(int(altitude_max_ft // step_ft) + 1)]
    kts = [airspeed_min_kts + i * step_kts
           for i in range(int(round((airspeed_max_kts - airspeed_min_kts) / step_kts)) + 1)]
    for h in alts:
        line = []
        for v in kts:
            r = trim_point(wide, h, v)
            rows.append(r)
            line.append(r["status"][0].upper() if r["status"] != "trims" else ".")
        print(f"{profile.name} {h:7.0f} ft  {''.join(line)}", file=sys.stderr, flush=True)
    return rows


def trim_ranges(rows: list[dict]) -> dict[tuple[str, float], tuple[float, float] | None]:
    """Per aircraft and altitude, the lowest and highest KCAS that trim (None if none)."""
    out: dict = {}
    for r in rows:
        key = (r["aircraft"], float(r["altitude_ft"]))
        out.setdefault(key, None)
        if r["status"] == "trims":
            v = float(r["airspeed_kts"])
            lo, hi = out[key] or (v, v)
            out[key] = (min(lo, v), max(hi, v))
    return out


def write_png(rows: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    names = sorted({r["aircraft"] for r in rows})
    fig, axes = plt.subplots(1, len(names), figsize=(5.2 * len(names), 4.6), sharey=True, squeeze=False)
    for ax, name in zip(axes[0], names):
        mine = [r for r in rows if r["aircraft"] == name]
        for cause in CAUSES:
            pts = [r for r in mine if r["status"] == cause]
            if pts:
                ax.scatter([float(r["airspeed_kts"]) for r in pts], [float(r["altitude_ft"]) for r in pts],
                           s=60, marker="s", c=COLOURS[cause], label=cause)
        for r in mine:
            if r["status"] == "trims":
                ax.annotate(f"{100 * float(r['throttle']):.0f}", (float(r["airspeed_kts"]), float(r["altitude_ft"])),
                            ha="center", va="center", fontsize=5, color="white")
        ax.set_title(f"{name}: trims at (throttle %) or why not")
        ax.set_xlabel("airspeed [KCAS]")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("altitude [ft]")
    handles = [Line2D([], [], marker="s", ls="", color=COLOURS[c], label=lbl) for c, lbl in (
        ("trims", "trims"), ("lift", "lift: too slow"), ("power", "power: full throttle short"),
        ("mixture", "mixture: no power at this mixture"), ("other", "other"))]
    fig.legend(handles=handles, loc="lower center", ncol=5, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_md(rows: list[dict], path: Path) -> str:
    ranges = trim_ranges(rows)
    names = sorted({a for a, _ in ranges})
    alts = sorted({h for _, h in ranges})
    lines = ["| altitude [ft] | " + " | ".join(f"{n} trims [KCAS] (throttle at the ends)" for n in names) + " |",
             "|---|" + "---|" * len(names)]
    by = {(r["aircraft"], float(r["altitude_ft"]), float(r["airspeed_kts"])): r for r in rows}
    for h in alts:
        cells = []
        for n in names:
            rg = ranges.get((n, h))
            if rg is None:
                cells.append("none")
            else:
                t0, t1 = (float(by[(n, h, v)]["throttle"]) for v in rg)
                cells.append(f"{rg[0]:g}-{rg[1]:g} ({t0:.2f}-{t1:.2f})")
        lines.append(f"| {h:,.0f} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    path.write_text(text)
    return text


def identify(names: list[str], *, airspeeds_kts=(85.0, 110.0), altitude_max_ft: float = 15000.0,
             step_ft: float = 1000.0) -> None:
    """Print the best-power mixture at full throttle per density altitude (the [mixture] source)."""
    print("aircraft,altitude_ft,airspeed_kts,best_mixture,best_hp,own_mixture_hp,full_rich_hp")
    for name in names:
        p = dataclasses.replace(load_profile(name), mixture=None)
        for v in airspeeds_kts:
            for i in range(int(altitude_max_ft // step_ft) + 1):
                h = i * step_ft
                with JSBSimSession(p) as s:
                    m, hp = best_power_mixture(s, altitude_ft=h, airspeed_kts=v)
                    own = full_throttle_power_hp(s, altitude_ft=h, airspeed_kts=v)
                    rich = full_throttle_power_hp(s, altitude_ft=h, airspeed_kts=v, mixture=1.0)
                print(f"{name},{h:g},{v:g},{m:.2f},{hp:.1f},{own:.1f},{rich:.1f}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--aircraft", action="append", help="profile name (default: every profile)")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "out")
    ap.add_argument("--step-ft", type=float, default=1000.0)
    ap.add_argument("--step-kts", type=float, default=5.0)
    ap.add_argument("--altitude-max-ft", type=float, help="default: the profile's altitude_max_ft")
    ap.add_argument("--airspeed-min-kts", type=float, help="default: the profile's airspeed_min_kts")
    ap.add_argument("--airspeed-max-kts", type=float, help="default: the profile's airspeed_max_kts")
    ap.add_argument("--identify", action="store_true", help="print the best-power mixture table instead")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    from autopilot.profile import available_profiles
    names = a.aircraft or available_profiles()
    if a.identify:
        identify(names)
        return 0
    rows: list[dict] = []
    for name in names:
        p = load_profile(name)
        rows += sweep(p, altitude_max_ft=a.altitude_max_ft or p.altitude_max_ft, step_ft=a.step_ft,
                      airspeed_min_kts=a.airspeed_min_kts or p.airspeed_min_kts,
                      airspeed_max_kts=a.airspeed_max_kts or p.airspeed_max_kts, step_kts=a.step_kts)
    a.out.mkdir(parents=True, exist_ok=True)
    with open(a.out / "envelope.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)
    write_png(rows, a.out / "envelope.png")
    print(write_md(rows, a.out / "envelope.md"))
    print(f"wrote {a.out / 'envelope.csv'}, {a.out / 'envelope.png'}, {a.out / 'envelope.md'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
