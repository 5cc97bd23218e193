"""One campaign run on a worker: fly it from its TOML, write its MCAP, return its results row.

``fly`` is what the executor runs, in a local worker process or on a Dask worker anywhere:
it takes a ``RunTask`` (the run's TOML text and where its files go) and returns a
``RunOutcome``, a few hundred bytes, never the frames. A run that raises (an untrimmable
point, a bad profile) or terminates (ground, stall, non-finite state) comes back as a failed
outcome with its reason: only the death of the worker itself reaches the campaign as an
exception.

``dask_setup`` is the local pool's worker preload: the workers of the pool share the
terminal's process group, so a Ctrl-C meant for the campaign would reach them too and kill
them mid-run (the nanny then hangs restarting them); they ignore SIGINT and the campaign
process stops them itself. Their stdout goes to stderr, so that nothing a worker prints
reaches the campaign's stdout; their temporary folders are made in the pool's scratch folder,
which goes with the pool. It also imports the loop, so that workers start warm.
"""

from __future__ import annotations

import os
import socket
import sys
import time
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from autopilot.interfaces import RunStatus
from autopilot.metrics import SIGNAL_METRIC_KEYS, EffortMetrics, FlownEnvelope, HandlingMetrics

__all__ = ["RunTask", "RunOutcome", "fly", "dask_setup", "METRIC_COLUMNS", "SIGNALS", "COMMANDS"]

#: Tracked signals and commands of the loop (autopilot.loop: run_metrics' defaults).
SIGNALS: tuple[str, ...] = ("h_ft", "vt_fps")
COMMANDS: tuple[str, ...] = ("elevator", "throttle", "aileron", "rudder")

#: Every metric column of results.csv: ``<signal>.stepped``, ``<signal>.<metric>``,
#: ``<command>.<effort metric>``, ``handling.<figure>``, ``envelope.<extreme>`` (as flown)
#: and ``warnings`` (how many the run logged).
METRIC_COLUMNS: tuple[str, ...] = tuple(
    [f"{s}.stepped" for s in SIGNALS]
    + [f"{s}.{k}" for s in SIGNALS for k in SIGNAL_METRIC_KEYS]
    + [f"{c}.{f.name}" for c in COMMANDS for f in fields(EffortMetrics)]
    + [f"handling.{f.name}" for f in fields(HandlingMetrics)]
    + [f"envelope.{f.name}" for f in fields(FlownEnvelope)]
    + ["warnings"]
)


@dataclass(frozen=True)
class RunTask:
    """What a worker needs to fly one run.

    Attributes
    ----------
    run_id : str
        The run's id (campaign.run_id).
    scenario_path : str
        Absolute path of ``runs/<run_id>.toml``: the source the log names.
    scenario_text : str
        That file's text; the worker flies this text, so the run is exactly what
        ``autopilot run <scenario_path>`` flies.
    log_path : str or None
        Absolute path of the run's MCAP, or None for no log.
    cache : bool
        Use the trim and linearisation cache (autopilot.plant.cache); False recomputes.
    cache_dir : str or None
        The cache's folder on disk (the campaign's ``DIR/cache``), or None: memory only.
    """

    run_id: str
    scenario_path: str
    scenario_text: str
    log_path: str | None = None
    cache: bool = True
    cache_dir: str | None = None


@dataclass(frozen=True)
class RunOutcome:
    """One run's result as the campaign records it.

    Attributes
    ----------
    status : RunStatus
        ``RunStatus.OK`` (flew its whole duration) or ``RunStatus.FAILED`` (terminated or
        raised); written to results.csv as ``"ok"`` or ``"failed"``.
    terminated : str
        The termination reason (``autopilot.interfaces.Termination``), "" if none.
    error : str
        ``"<ExceptionType>: <message>"`` of a run that raised, "" if none.
    metrics : dict
        ``METRIC_COLUMNS`` -> float, bool or None (not reached / not measured).
    linearised : int
        Operating points the run trimmed and linearised itself (its cache misses, or every
        one with the cache off; `autopilot.plant.cache.computed`); not a results.csv column.
    """

    run_id: str
    status: str
    terminated: str = ""
    error: str = ""
    frames: int = 0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    worker: str = ""
    metrics: dict = field(default_factory=dict)
    linearised: int = 0


def _flat_metrics(result) -> dict[str, Any]:
    out: dict[str, Any] = dict.fromkeys(METRIC_COLUMNS)
    m = result.metrics
    if m is None:
        return out
    for name, sig in m.signals.items():
        out[f"{name}.stepped"] = bool(sig.stepped)
    # Only the whole-run signal and effort figures are columns: to_dict() also has
    # "segments" (a list) and, with nz_g / hdot_fps logged, "handling".
    d = m.to_dict()
    for name in m.signals:
        for k, v in d[name].items():
            out[f"{name}.{k}"] = v
    for cmd, ev in d.get("effort", {}).items():
        for k, v in ev.items():
            out[f"{cmd}.{k}"] = v
    for k, v in (d.get("handling") or {}).items():
        out[f"handling.{k}"] = v
    if getattr(result, "envelope", None) is not None:
        for k, v in result.envelope.to_dict().items():
            out[f"envelope.{k}"] = v
    out["warnings"] = len(getattr(result, "warnings", ()))
    return out


def fly(task: RunTask) -> RunOutcome:
    """Fly one run; never raises for a problem of the run itself (it is in the outcome)."""
    from autopilot.loop import run_scenario
    from autopilot.plant.cache import computed, settings as cache_settings
    from autopilot.scenario import scenario_from_dict

    t0 = time.perf_counter()
    c0 = computed()
    worker = f"{socket.gethostname()}:{os.getpid()}"
    part = Path(task.log_path + ".part") if task.log_path else None
    try:
        doc = tomllib.loads(task.scenario_text)
        s = scenario_from_dict(doc, source=task.scenario_path, text=task.scenario_text)
        with cache_settings(enabled=task.cache, folder=task.cache_dir):
            r = run_scenario(s, log_path=part, log=part is not None)
        if part is not None:
            # The MCAP appears under its name only when complete: a run cut short (worker
            # killed, campaign interrupted) leaves a .part that --resume overwrites.
            os.replace(part, task.log_path)
    except Exception as exc:   # noqa: BLE001 - every failure of a run is recorded, not raised
        if part is not None:
            part.unlink(missing_ok=True)
        msg = " ".join(str(exc).split()) or repr(exc)
        return RunOutcome(run_id=task.run_id, status=RunStatus.FAILED,
                          error=f"{type(exc).__name__}: {msg}",
                          wall_time_s=time.perf_counter() - t0, worker=worker,
                          metrics=dict.fromkeys(METRIC_COLUMNS), linearised=computed() - c0)
    return RunOutcome(run_id=task.run_id,
                      status=RunStatus.FAILED if r.terminated else RunStatus.OK,
                      terminated=r.terminated or "", frames=r.frames, sim_time_s=r.sim_time_s,
                      wall_time_s=time.perf_counter() - t0, worker=worker, metrics=_flat_metrics(r),
                      linearised=computed() - c0)


def dask_setup(worker: Any = None) -> None:
    """Preload of the local pool's workers: ignore Ctrl-C, keep stdout clean (see module doc)."""
    import signal

    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:   # not the main thread: the preload ran elsewhere, nothing to shield
        pass
    local = getattr(worker, "local_directory", None)
    if local:
        # The runs' JSBSim folders (`JSBSimSession.workdir`) inside the pool's scratch folder,
        # which the campaign removes once the pool is closed: a run the closing pool cuts
        # short (a Ctrl-C) dies before its session can remove its own folder.
        import tempfile

        tempfile.tempdir = local
    sys.stdout.flush()
    os.dup2(2, 1)
    # The loop's imports (python-control, the compiled kernels) take a second or so: pay
    # them while the pool starts, not inside the first run of each worker.
    import autopilot.loop  # noqa: F401
