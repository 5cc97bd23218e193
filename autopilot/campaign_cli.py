"""`autopilot campaign`: the command line of campaigns (parser and command).

Kept out of `autopilot.campaign` (the campaign file and its runs), which `campaign_exec` and
`campaign_summary` import: the command needs both of them, and from here it imports all three
without a cycle (the import contract in pyproject.toml). They are imported when a campaign
flies, as before, so that the other commands start without them.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from autopilot.campaign import load_campaign
from autopilot.errors import ConfigError
from autopilot.outputs import check_folder, json_text

__all__ = ["add_campaign_parser"]


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected at least 1 worker")
    return v


def add_campaign_parser(sub) -> argparse.ArgumentParser:
    """Add `autopilot campaign` to the sub-parsers of the `autopilot` command."""
    c = sub.add_parser("campaign", help="fly a campaign of sweeps and Monte Carlo draws in parallel",
                       description="Fly every run of a campaign file on a local pool of worker "
                                   "processes (default) or a Dask cluster; write DIR/results.csv, "
                                   "DIR/runs/<id>.mcap and .toml, DIR/summary.json and plots.")
    c.add_argument("campaign", help="campaign TOML file (see scenarios/campaigns/)")
    c.add_argument("--workers", type=_positive_int,
                   help="local worker processes (default: the cores this process may use)")
    c.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run on this Dask scheduler's workers instead of a local pool")
    c.add_argument("--out", metavar="DIR", help="output folder (default runs/<campaign file stem>)")
    c.add_argument("--resume", action="store_true",
                   help="finish the campaign in DIR: fly only the runs not yet in results.csv")
    c.add_argument("--retry-failed", action="store_true",
                   help="with --resume, fly again the runs recorded as failed")
    c.add_argument("--no-log", action="store_true", help="no MCAP per run (metrics only)")
    c.add_argument("--no-cache", action="store_true",
                   help="recompute every run's trim and linearisation (no DIR/cache; same flights)")
    c.add_argument("--gains", metavar="FILE",
                   help="a gains overlay (autopilot tune's tuned-<controller>.toml) every run flies")
    c.add_argument("--check", action="store_true",
                   help="validate and expand the campaign, print what would fly, fly nothing")
    c.add_argument("--json", action="store_true", help="print the summary as JSON instead of a table")
    c.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=_cmd_campaign)
    return c


def _cmd_campaign(a) -> int:
    camp = load_campaign(a.campaign, gains=getattr(a, "gains", None))
    if a.check:
        info = {"campaign": camp.name, "source": camp.source, "runs": len(camp.runs),
                "grid_points": camp.grid_points, "draws": camp.count,
                "axes": {ax.name: len(ax.values) for ax in camp.axes},
                "vary": [v.key for v in camp.vary]}
        if a.json:
            print(json_text(info))
        else:
            axes = " x ".join(f"{ax.name} ({len(ax.values)})" for ax in camp.axes) or "no axes"
            print(f"{camp.source}: {len(camp.runs)} runs = {camp.grid_points} grid points "
                  f"[{axes}] x {camp.count} draws"
                  + (f" [{', '.join(info['vary'])}]" if camp.vary else ""))
        return 0
    if a.workers is not None and a.scheduler is not None:
        raise ConfigError("--workers sets the size of the local pool; with --scheduler the "
                          "cluster's workers fly the runs: give one of them")
    if a.retry_failed and not a.resume:
        raise ConfigError("--retry-failed goes with --resume")
    from autopilot.campaign_exec import run_campaign    # only when a campaign flies, as before
    from autopilot.campaign_summary import format_summary

    given = a.out is not None   # an empty --out is a mistake, not the default
    out = check_folder("--out" if given else "--out (default)",
                       a.out if given else Path("runs") / Path(a.campaign).stem)

    def _terminate(signum, frame):   # a batch system's SIGTERM stops like Ctrl-C
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, _terminate)
    try:
        report = run_campaign(camp, out=out, workers=a.workers, scheduler=a.scheduler,
                              resume=a.resume, retry_failed=a.retry_failed, log=not a.no_log,
                              progress=not a.quiet, cache=not a.no_cache)
    finally:
        signal.signal(signal.SIGTERM, old)
    if report.interrupted:
        print(f"autopilot: interrupted: {report.done} of {report.total} runs are in "
              f"{out / 'results.csv'}; finish with: autopilot campaign {a.campaign} --out {out} "
              f"--resume", file=sys.stderr)
        return 130
    if a.json:
        print(json_text(report.summary))
    else:
        print(format_summary(report.summary))
    return 0
