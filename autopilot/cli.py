"""The `autopilot` command: trim | design | run | replay | campaign | tune | paper | bench."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import signal
import sys

import numpy as np

from pathlib import Path

from autopilot.campaign.spec import load_campaign
from autopilot.config import native_loop_enabled
from autopilot.errors import AutopilotError, ConfigError, interruption, signals_interrupt
from autopilot.outputs import OutputFile, check_folder, json_text, one_line

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:   # one line, exit 2, like every other input error
        self.exit(2, f"autopilot: error: {message}\n")


def _finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number")
    return v


def _bench_seconds(text: str) -> float:
    v = _finite_float(text)
    if not 0.1 <= v <= 3600.0:   # the longest flight a scenario may ask for (duration_s)
        raise argparse.ArgumentTypeError(f"{text!r}: expected 0.1 to 3600 simulated seconds")
    return v


def _positive_float(text: str) -> float:
    v = _finite_float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number > 0")
    return v


def _at_least(lo: int, what: str):
    """An argparse type: an integer of at least ``lo``, refused as "expected <what>"."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"{text!r}: expected {what}")
        return v
    return parse


_at_least_one = _at_least(1, "at least 1")
_positive_int = _at_least(1, "at least 1 worker")
_seed = _at_least(0, "a seed >= 0")


def _cmd_trim(a) -> int:
    from autopilot.plant.linearise import linearise
    from autopilot.plant.session import JSBSimSession
    from autopilot.plant.trim import trim
    from autopilot.profile import load_profile

    profile = load_profile(a.aircraft)
    with JSBSimSession(profile) as s:
        t = trim(s, altitude_ft=a.altitude_ft, airspeed_kts=a.airspeed_kts, gamma_deg=a.gamma_deg)
        m = linearise(s, t)
    ev = m.eigenvalues
    modes = m.modes()
    if a.json:
        out = {"aircraft": profile.name,
               "operating_point": {"altitude_ft": a.altitude_ft, "airspeed_kts": a.airspeed_kts,
                                   "airspeed_unit": "KCAS", "gamma_deg": a.gamma_deg},
               "trim": {"throttle": t.throttle, "elevator": t.elevator, "theta_rad": t.theta_rad,
                        "alpha_rad": t.alpha_rad, "u_fps": t.u_fps, "w_fps": t.w_fps, "h_ft": t.h_ft,
                        "vt_fps": t.vt_fps},
               "states": list(m.states), "state_units": list(m.state_units),
               "inputs": list(m.inputs), "M": m.M.tolist(), "A": m.A.tolist(), "B": m.B.tolist(),
               "C": m.C.tolist(), "outputs": list(m.outputs),
               "eigenvalues": [[float(e.real), float(e.imag)] for e in ev],
               "modes": {k: {"wn_rad_s": v.wn_rad_s, "zeta": v.zeta, "period_s": v.period_s}
                         for k, v in modes.items()},
               "controllability_rank": m.controllability_rank,
               "observability_rank": m.observability_rank}
        print(json_text(out))
        return 0
    np.set_printoptions(precision=5, suppress=False, linewidth=120)
    print(f"{profile.name} trimmed at {a.altitude_ft:g} ft, {a.airspeed_kts:g} KCAS "
          f"({t.vt_fps:.1f} ft/s TAS), gamma {a.gamma_deg:g} deg")
    print(f"  throttle {t.throttle:.4f}   elevator (pitch trim) {t.elevator:+.4f}   "
          f"theta {math.degrees(t.theta_rad):+.3f} deg   alpha {math.degrees(t.alpha_rad):+.3f} deg")
    print(f"  u {t.u_fps:.3f} ft/s   w {t.w_fps:.3f} ft/s   h {t.h_ft:.1f} ft")
    print("\nM x' = A x + B u,  x = [u w q theta] + [h] (ft/s, ft/s, rad/s, rad, ft), u = [elevator throttle]")
    for name, mat in (("M", m.M), ("A", m.A), ("B", m.B)):
        print(f"{name} =\n{mat}")
    print("\neigenvalues of M^-1 A:")
    for e in sorted(ev, key=lambda z: -abs(z)):
        print(f"  {e.real:+.5f} {e.imag:+.5f}j")
    for k, v in modes.items():
        print(f"  {k:13s} wn {v.wn_rad_s:.4f} rad/s  zeta {v.zeta:.4f}  period {v.period_s:.2f} s")
    print(f"\ncontrollability rank {m.controllability_rank} of 5; observability rank "
          f"{m.observability_rank} of 5 (C measures {', '.join(m.outputs)})")
    return 0


def _fmt_margin(v: float, unit: str, digits: int, w_rad_s: float) -> str:
    if math.isinf(v):
        return "inf (no crossing)"
    at = f" at {w_rad_s:.3g} rad/s" if math.isfinite(w_rad_s) else ""
    return f"{v:.{digits}f} {unit}{at}"


def _cmd_design(a) -> int:
    from autopilot.design import check_linearisable, design_report
    from autopilot.plant.linearise import linearise
    from autopilot.plant.session import JSBSimSession
    from autopilot.plant.trim import trim
    from autopilot.profile import load_profile

    check_linearisable(a.controller)
    if a.gains is not None:
        from autopilot.config import check_input_file
        check_input_file("--gains", a.gains)
    profile = load_profile(a.aircraft, gains=a.gains)
    altitude_ft = profile.design_altitude_ft if a.altitude_ft is None else a.altitude_ft
    airspeed_kts = profile.design_airspeed_kts if a.airspeed_kts is None else a.airspeed_kts
    with JSBSimSession(profile) as s:
        t = trim(s, altitude_ft=altitude_ft, airspeed_kts=airspeed_kts,
                 gamma_deg=profile.design_gamma_deg)
        m = linearise(s, t)
        dt = s.dt_s
    r = design_report(profile, m, a.controller, dt=dt, elevator_lag_rad_s=a.elevator_lag_rad_s)
    if a.json:
        print(json_text(r.as_dict()))
        return 0
    law = r.law
    lag = ("" if r.elevator_lag_rad_s is None
           else f", elevator actuator {r.elevator_lag_rad_s:g} rad/s added")
    print(f"{r.controller} on {profile.name} trimmed at {altitude_ft:g} ft, {airspeed_kts:g} KCAS "
          f"({t.vt_fps:.1f} ft/s TAS), linearised about zero error{lag}")
    if law.K is not None:
        print("\ninner-loop LQR gain K (rows elevator, throttle; columns u w q theta):")
        for row in law.K:
            print("  " + "  ".join(f"{v:+.5e}" for v in row))
        print("feedforward N (rows w theta elevator throttle; columns du_ref d_gamma):")
        for row in law.N:
            print("  " + "  ".join(f"{v:+.5e}" for v in row))
    else:
        print("\nno LQR: altitude PID -> elevator (nose-up, negated), airspeed PID -> throttle")
    for name, g in (("altitude", law.altitude), ("airspeed", law.airspeed)):
        print(f"{name:8s} loop at zero error: kp {g.kp:.6g}  ki {g.ki:.6g}  kd {g.kd:.6g}")
    print(f"\nclosed-loop eigenvalues (states {' '.join(r.states)}):")
    for e in r.closed_loop_eigenvalues:
        print(f"  {e.real:+.5f} {e.imag:+.5f}j")
    print("closed-loop modes (short period: the fastest pair dominated by w and q):")
    for name, md in r.modes.items():
        print(f"  {name:22s} wn {md.wn_rad_s:8.4f} rad/s  zeta {md.zeta:+.4f}  (most: {md.dominant})")
    print("\nloop-at-a-time margins (broken at the actuator, the other loop closed; "
          "L = -T, 1 + L = 0):")
    for act, mg in r.margins.items():
        gm = _fmt_margin(mg.gain_margin_db, "dB", 2, mg.phase_crossover_rad_s)
        pm = _fmt_margin(mg.phase_margin_deg, "deg", 1, mg.gain_crossover_rad_s)
        dm = _fmt_margin(mg.delay_margin_s, "s", 3, math.nan)
        print(f"  {act:9s} GM {gm:24s} PM {pm:24s} DM {dm}")
    return 0


def _check_run_outputs(a, s) -> str:
    """The log path, with it and --plot checked before the flight (never onto an input)."""
    from autopilot.outputs import check_outputs
    from autopilot.scenario import default_log_path, input_files

    out = a.out if a.out is not None else str(default_log_path(s, a.controller or s.controller))
    what = "--out" if a.out is not None else "--out (default)"
    # Never onto what the run reads: the scenario, its gains overlay, profile or rules file.
    check_outputs({what: out, "--plot": a.plot}, inputs=input_files(a.scenario, gains=a.gains))
    return out


def _cmd_run(a) -> int:
    from autopilot.scenario import check_scenario_envelope, load_scenario

    s = load_scenario(a.scenario, gains=a.gains)
    check_scenario_envelope(s)      # the aircraft and trim point, named by file and key
    if s.gains:
        from autopilot.profile import check_gains_reach, load_profile
        check_gains_reach(load_profile(s.aircraft), s.gains, a.controller or s.controller,
                          source=f"--gains {a.gains}" if a.gains else f"{a.scenario}: [gains]")
    out = _check_run_outputs(a, s)
    # The flight's libraries (numba, JSBSim, python-control: about 1 s to import) only now,
    # once the inputs are known good: a wrong input is answered before any of them loads.
    from autopilot.loop import run_scenario
    from autopilot.metrics import format_flight_lines, format_metrics_table

    with contextlib.ExitStack() as held:
        # The plot is reserved before the flight: a second run onto the same --plot is
        # refused now, not after both have flown (the log has its own lock, autopilot.log.writer).
        plot = held.enter_context(OutputFile("--plot", a.plot)) if a.plot else None
        r = run_scenario(s, controller=a.controller, estimator=a.estimator, log_path=out)
        if plot is not None:
            from autopilot.plot import plot_run
            plot_run(r.data, title=f"{r.scenario} ({r.controller}, {r.aircraft})", path=plot)
    if a.json:
        d = r.as_dict()
        d["plot"] = a.plot
        print(json_text(d))
        return 0
    print(f"{r.scenario}: {r.controller} on {r.aircraft}, estimator {r.estimator}, seed {r.seed}")
    print(f"  {r.frames} frames, {r.sim_time_s:.2f} s simulated in {r.wall_time_s:.2f} s; "
          f"{'terminated: ' + r.terminated if r.terminated else 'ran to the end'}")
    print(f"  log: {r.log}")
    for line in format_flight_lines(r.envelope, r.warnings, lateral_mode=r.lateral_mode):
        print(line)
    if r.metrics is not None:
        print(format_metrics_table(r.metrics))
    return 0


def _cmd_bench(a) -> int:
    from autopilot.bench import run_bench

    return run_bench(seconds=a.seconds, repeats=a.repeats, rss=not a.no_rss)


# -- autopilot campaign --------------------------------------------------------------------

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
    from autopilot.campaign.executor import probe_scheduler, run_campaign   # only when one flies
    from autopilot.campaign.summary import format_summary

    if a.scheduler is not None:
        probe_scheduler(a.scheduler)    # before DIR is made: an unreachable cluster leaves nothing

    given = a.out is not None   # an empty --out is a mistake, not the default
    out = check_folder("--out" if given else "--out (default)",
                       a.out if given else Path("runs") / Path(a.campaign).stem)

    report = run_campaign(camp, out=out, workers=a.workers, scheduler=a.scheduler,
                          resume=a.resume, retry_failed=a.retry_failed, log=not a.no_log,
                          progress=not a.quiet, cache=not a.no_cache)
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


def _lazy(module: str, name: str):
    """The command `module.name`, imported when it runs (the other commands start without it)."""
    def run(a) -> int:
        import importlib

        return getattr(importlib.import_module(module), name)(a)
    return run


def _add_replay_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("replay", help="metrics, plot and CSV of an MCAP run log; --resim checks it")
    p.add_argument("log", nargs="?", help="MCAP run log written by `autopilot run`")
    p.add_argument("--compare", nargs=2, metavar=("A.mcap", "B.mcap"),
                   help="two run logs side by side (metrics table, overlay plot)")
    p.add_argument("--plot", help="write a PNG (one run, or the overlay with --compare)")
    p.add_argument("--csv", help="write the frames as CSV: a row a frame, t_s first")
    p.add_argument("--resim", action="store_true",
                   help="fly the logged scenario and seed again; exit 1 at the first difference")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_lazy("autopilot.replay", "cmd_replay"))
    return p


def _add_tune_parser(sub) -> argparse.ArgumentParser:
    from autopilot.scenario import CONTROLLERS

    t = sub.add_parser("tune", help="tune a controller's gains on a training campaign",
                       description="Tune the [tune.<controller>] keys of the profile with a "
                                   "seeded differential evolution over a campaign's runs; write "
                                   "DIR/tuned-<controller>.toml (a --gains overlay) and "
                                   "DIR/tune-<controller>.md, .json and -convergence.png.")
    t.add_argument("campaign", help="training campaign TOML file (its runs are the training set)")
    t.add_argument("--controller", required=True, choices=CONTROLLERS)
    t.add_argument("--budget", type=_at_least(1, "a budget of at least 1 evaluation"), default=200,
                   help="evaluations (default 200)")
    t.add_argument("--workers", type=_positive_int, help="local worker processes")
    t.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="fly on this Dask scheduler")
    t.add_argument("--out", metavar="DIR", help="output folder (default runs/tune-<campaign stem>)")
    t.add_argument("--seed", type=_seed, default=0, help="optimiser seed (default 0)")
    t.add_argument("--holdout", metavar="FILE", help="held-out campaign flown before and after")
    t.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=_lazy("autopilot.tune", "cmd_tune"))
    return t


def _add_paper_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("paper", help="fly section 5 of the paper: figures, claims table, report")
    p.add_argument("--out", default="runs/paper", help="output folder (default runs/paper)")
    p.add_argument("--workers", type=_at_least(1, "at least 1"), default=None,
                   help="worker processes (default: the cores)")
    p.set_defaults(func=_lazy("autopilot.paper", "cmd_paper"))
    return p


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="autopilot", description="Dual LQR + fuzzy-PID longitudinal autopilot on JSBSim's C172.")
    p.add_argument("-v", "--verbose", action="store_true", help="show JSBSim's messages on stderr")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    t = sub.add_parser("trim", help="trim and linearise into M x' = A x + B u")
    t.add_argument("--aircraft", default="c172p", help="profile name in aircraft/ or a TOML path (default c172p)")
    t.add_argument("--altitude-ft", type=_finite_float, default=5000.0)
    t.add_argument("--airspeed-kts", type=_finite_float, default=100.0, help="calibrated airspeed, knots (JSBSim's ic/vc-kts)")
    t.add_argument("--gamma-deg", type=_finite_float, default=0.0, help="flight-path angle")
    t.add_argument("--json", action="store_true")
    t.set_defaults(func=_cmd_trim)

    d = sub.add_parser("design", help="closed-loop eigenvalues, modes and margins of a controller")
    d.add_argument("--aircraft", default="c172p", help="profile name in aircraft/ or a TOML path (default c172p)")
    d.add_argument("--altitude-ft", type=_finite_float, default=None,
                   help="trim altitude (default: the profile's design_point, 5000 ft)")
    d.add_argument("--airspeed-kts", type=_finite_float, default=None,
                   help="calibrated airspeed, knots (default: the profile's design_point, 100 KCAS)")
    d.add_argument("--controller", default="fpid-lqr",
                   choices=("fpid-lqr", "pid-lqr", "fpid", "pid", "jsbsim-ap"))
    d.add_argument("--elevator-lag-rad-s", type=_positive_float, default=None,
                   help="add a first-order elevator actuator a/(s+a) (the c172x's is 60 rad/s); default none")
    d.add_argument("--gains", metavar="FILE",
                   help="a gains overlay (autopilot tune's tuned-<controller>.toml) on the profile")
    d.add_argument("--json", action="store_true")
    d.set_defaults(func=_cmd_design)

    r = sub.add_parser("run", help="fly one scenario")
    r.add_argument("scenario", help="scenario TOML file")
    r.add_argument("--controller", choices=("fpid-lqr", "pid-lqr", "fpid", "pid", "jsbsim-ap", "tecs",
                                           "cascade-pid"))
    r.add_argument("--estimator", choices=("none", "ukf", "aukf"))
    r.add_argument("--out", help="MCAP log path (default runs/<scenario>-<controller>-seed<seed>.mcap)")
    r.add_argument("--plot", help="write a PNG of airspeed, altitude, pitch and commands")
    r.add_argument("--gains", metavar="FILE",
                   help="a gains overlay (autopilot tune's tuned-<controller>.toml) on the profile; "
                        "replaces the scenario's scenario.gains")
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=_cmd_run)

    _add_replay_parser(sub)
    add_campaign_parser(sub)
    _add_tune_parser(sub)
    _add_paper_parser(sub)

    b = sub.add_parser("bench", help="raw JSBSim stepping against the closed loop, as a ratio")
    b.add_argument("--seconds", type=_bench_seconds, default=30.0, help="simulated seconds per measurement")
    b.add_argument("--repeats", type=_at_least_one, default=3,
                   help="interleaved raw/closed-loop pairs per figure (default 3)")
    b.add_argument("--no-rss", action="store_true",
                   help="skip the peak memory of a 30-minute flight (a child process, ~5 s)")
    b.set_defaults(func=_cmd_bench)
    return p


def _closed(fd: int) -> bool:
    try:
        os.fstat(fd)
    except OSError:
        return True
    return False


class _Stdout:
    """sys.stdout, whose write failures (a full disk, /dev/full, EIO) are one line and exit 2.

    A reader that left (EPIPE) stays a BrokenPipeError: that is not an error of the user's."""

    def __init__(self, raw):
        self._raw = raw

    def _failed(self, exc: OSError) -> ConfigError:
        return ConfigError(f"stdout: {exc.strerror or exc}; expected somewhere the results can be "
                           f"written (files written so far are kept)")

    def write(self, text: str) -> int:
        try:
            return self._raw.write(text)
        except BrokenPipeError:
            raise
        except OSError as exc:
            raise self._failed(exc) from None

    def flush(self) -> None:
        try:
            self._raw.flush()
        except BrokenPipeError:
            raise
        except OSError as exc:
            raise self._failed(exc) from None

    def __getattr__(self, name: str):
        return getattr(self._raw, name)


def main(argv: list[str] | None = None) -> int:
    out_closed, err_closed = _closed(1), _closed(2)
    if out_closed or err_closed:
        # `autopilot run S.toml >&-`: JSBSim's output capture duplicates fds 1 and 2, and the
        # results go to stdout. Say so on whichever is open, before anything is flown.
        if not err_closed:
            print("autopilot: error: stdout is closed; expected somewhere to write the "
                  "results (redirect it, e.g. >/dev/null)", file=sys.stderr)
        return 2
    args = build_parser().parse_args(argv)
    try:
        native_loop_enabled()
    except ConfigError as exc:
        print(f"autopilot: error: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO if args.verbose else logging.ERROR + 10,
                        format="%(name)s: %(message)s", stream=sys.stderr)
    raw_stdout, sys.stdout = sys.stdout, _Stdout(sys.stdout)
    try:
        # SIGTERM and SIGHUP unwind like a Ctrl-C: the run logs how it ended and its
        # temporary JSBSim folder goes (main() called in-process gets its handlers back).
        with signals_interrupt():
            rc = args.func(args)
            sys.stdout.flush()  # a stdout that cannot take the results fails here, not at exit
        return rc
    except AutopilotError as exc:
        print(f"autopilot: error: {one_line(str(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        name = interruption(exc)
        print(f"autopilot: interrupted ({name})", file=sys.stderr)
        return 128 + getattr(signal, name)
    except BrokenPipeError:
        # `autopilot trim | head`: the reader left; say nothing more, like any Unix tool.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    finally:
        sys.stdout = raw_stdout
