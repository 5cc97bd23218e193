"""Flying a campaign: a local pool or a Dask cluster behind one executor, rows written as runs finish.

Both pools are Dask: the local one is a ``LocalCluster`` of N single-threaded worker
processes, the remote one the workers of the scheduler given; either way the runs go through
``client.get_executor()``, a ``concurrent.futures.Executor``, and the code below knows only
that. (``ProcessPoolExecutor`` was not used: one dead worker breaks every pending future.)

- A run is submitted with the worker function ``autopilot.campaign.worker.fly``; a bounded
  window of runs is in flight (two per worker thread), so a Ctrl-C has little to cancel and a
  cluster that grows is used as it grows.
- A run that raises or terminates comes back as a failed row from the worker; an exception
  from the executor itself means the worker died (``KilledWorker``) or the cluster lost the
  task: the run is submitted once more and, if that fails too, recorded as failed with the
  reason. The local pool's scheduler reports a death at once (``allowed-failures = 0``) so
  that this one retry is the only one; a remote scheduler applies its own setting first.
- Each finished run is one line appended to DIR/results.csv and flushed, so a crash of the
  campaign loses no finished run; ``--resume`` skips the ids already there.
- Ctrl-C (or SIGTERM through the CLI) cancels what is in flight, stops the pool and returns
  an interrupted report: DIR holds only complete rows and complete MCAPs, ready to resume.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import csv
import logging
import math
import os
import sys
import tempfile
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping, TextIO

from autopilot.campaign.spec import OUTCOME_COLUMNS, RUN_COLUMNS, Campaign, CampaignRun
from autopilot.campaign.worker import METRIC_COLUMNS, RunOutcome, RunTask, fly
from autopilot.errors import CampaignError
from autopilot.files import read_file
from autopilot.interfaces import RunStatus
from autopilot.outputs import claim_outputs, folder_lock, write_output

__all__ = ["CampaignReport", "Pool", "open_pool", "ResultsFile", "Progress", "run_campaign",
           "results_columns", "read_results", "RESULTS_FILE", "fly_runs", "probe_scheduler"]

RESULTS_FILE = "results.csv"
_NO_WORKERS_S = 120.0       # a cluster without any worker for this long stops the campaign


@dataclass(frozen=True)
class CampaignReport:
    """What a call of ``run_campaign`` did.

    Attributes
    ----------
    total : int
        Runs in the campaign.
    done : int
        Runs with a row in results.csv now (this call's and earlier ones').
    flown : int
        Runs flown (rows written) by this call.
    skipped : int
        Runs already in results.csv when this call started (``--resume``).
    ok, failed : int
        Of the ``done`` runs, by their last row.
    retried : int
        Runs of this call submitted a second time after their worker died.
    interrupted : bool
        True if Ctrl-C (or SIGTERM) stopped the call; DIR can be resumed.
    wall_time_s, fly_time_s : float
        The whole call, and the part from the first run submitted to the last row written
        (no pool start-up, no summary).
    summary : dict or None
        The summary (also in DIR/summary.json); None when interrupted.
    linearised : int
        Operating points this call's runs trimmed and linearised (`RunOutcome.linearised`;
        a run lost with its worker is not counted): with the cache on, one per operating
        point the campaign flies, when no worker died.
    """

    out: Path
    total: int
    done: int
    flown: int
    skipped: int
    ok: int
    failed: int
    retried: int
    interrupted: bool
    wall_time_s: float
    fly_time_s: float
    pool: str
    summary: dict | None
    linearised: int = 0


# ------------------------------------------------------------------------------ pools

class Pool:
    """An executor and how many runs it can fly at once (its workers' threads)."""

    def __init__(self, executor: cf.Executor, client: Any, description: str) -> None:
        self.executor = executor
        self.client = client
        self.description = description
        self._capacity = 0
        self._checked = -math.inf
        #: The plant groups (`plant_group`) whose first run this pool has flown: their
        #: operating points are in the cache, so later batches (a tune's) need not wait.
        self.opened: set[tuple] = set()

    def capacity(self) -> int:
        """Worker threads now (asked of the scheduler at most every 2 s)."""
        now = time.monotonic()
        if now - self._checked > 2.0:
            try:
                self._capacity = sum(self.client.nthreads().values())
            except Exception:   # noqa: BLE001 - a scheduler hiccup: keep the last count
                pass
            self._checked = now
        return self._capacity

    def submit(self, fn, *args) -> cf.Future:
        return self.executor.submit(fn, *args)


def _versions() -> dict[str, str]:
    import jsbsim
    import numpy

    import autopilot

    return {"autopilot": autopilot.__version__, "jsbsim": jsbsim.__version__,
            "numpy": numpy.__version__}


def _check_workers(client: Any, where: str) -> None:
    """Workers must fly exactly what the local pool would: one thread, same versions."""
    for addr, n in client.nthreads().items():
        if n != 1:
            raise CampaignError(f"{where}: worker {addr} runs {n} threads: JSBSim runs need one "
                                f"thread per worker process (start workers with --nthreads 1)")
    ours = _versions()
    for addr, theirs in client.run(_versions).items():
        if theirs != ours:
            diff = ", ".join(f"{k} {theirs.get(k)} (here {v})" for k, v in ours.items()
                             if theirs.get(k) != v)
            raise CampaignError(f"{where}: worker {addr} has {diff}: every worker must have the "
                                f"same versions to fly the same runs")


@contextlib.contextmanager
def _quiet_distributed() -> Iterator[None]:
    """Dask logs worker deaths and reconnections as warnings; they would break the progress bar."""
    lg = logging.getLogger("distributed")
    old = lg.level
    lg.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        lg.setLevel(old)


_PROBE_S = 10.0


def probe_scheduler(address: str, timeout_s: float = _PROBE_S) -> None:
    """Refuse, within `timeout_s`, an address that listens but is not a Dask scheduler.

    A Dask server writes its handshake as soon as a connection is accepted; an HTTP server,
    say, waits for a request, and the Dask client then waits on its handshake for as long as
    the client's own timeouts allow (600 s were seen). Only plain ``tcp://`` is probed.
    """
    import socket
    from urllib.parse import urlsplit

    text = address if "://" in address else f"tcp://{address}"
    parts = urlsplit(text)
    if parts.scheme != "tcp":
        # tls:// needs certificates the command line has no flags for; inproc:// and the
        # others are not a scheduler another process can reach.
        raise CampaignError(f"--scheduler = {address!r}: expected tcp://HOST:PORT (a plain-TCP "
                            "`dask scheduler`; other Dask protocols are not supported)")
    try:
        host, port = parts.hostname, parts.port
    except ValueError:
        host, port = None, None
    if not host or port is None:
        raise CampaignError(f"--scheduler = {address!r}: expected tcp://HOST:PORT")
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as sock:
            sock.settimeout(timeout_s)
            first = sock.recv(16)
    except socket.timeout:
        raise CampaignError(f"--scheduler = {address!r}: something listens there but sent no "
                            f"Dask handshake within {timeout_s:g} s: expected a Dask scheduler "
                            "(`dask scheduler`)") from None
    except OSError as exc:
        raise CampaignError(f"cannot reach the Dask scheduler at {address!r}: "
                            f"{exc.strerror or exc}") from None
    if not first or first.startswith((b"HTTP", b"SSH-", b"<", b"220 ")):
        raise CampaignError(f"--scheduler = {address!r}: the server there is not a Dask "
                            f"scheduler (it answered {first[:16]!r}); expected `dask scheduler`'s "
                            "address")


@contextlib.contextmanager
def open_pool(*, workers: int | None = None, scheduler: str | None = None) -> Iterator[Pool]:
    """A local pool of ``workers`` processes (default: the usable cores) or a Dask cluster.

    Raises
    ------
    CampaignError
        The scheduler cannot be reached, has no worker within 60 s, or its workers differ
        (threads, versions).
    """
    import dask
    from distributed import Client, LocalCluster

    with _quiet_distributed(), contextlib.ExitStack() as stack:
        if scheduler is None:
            n = workers or len(os.sched_getaffinity(0))
            scratch = stack.enter_context(tempfile.TemporaryDirectory(prefix="autopilot-dask-"))
            try:
                # The worker's statistical profiler samples the flying thread every 10 ms:
                # 4 % of a run here, for a profile nobody reads.
                # Dask's own scratch (its lock files in "dask-scratch-space") in the pool's
                # scratch folder too, not left in the machine's temporary folder.
                with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                                      "distributed.worker.profile.enabled": False,
                                      "temporary-directory": scratch}):
                    # Dask serves HTTP whatever the dashboard setting (on 8787 by default):
                    # any free port, so that campaigns side by side do not collide.
                    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                           dashboard_address="127.0.0.1:0",
                                           scheduler_kwargs={"dashboard": False},
                                           silence_logs=logging.CRITICAL,
                                           local_directory=scratch,
                                           preload=["autopilot.campaign.worker"])
            except (RuntimeError, OSError, TimeoutError) as exc:
                cause = exc.__cause__ or exc
                raise CampaignError(f"cannot start a local pool of {n} worker processes: "
                                    f"{' '.join(str(cause).split())}") from None
            stack.callback(cluster.close)
            client = Client(cluster)
            stack.callback(client.close)
            desc = f"local pool of {n} worker process{'es' if n > 1 else ''}"
        else:
            probe_scheduler(scheduler)
            try:
                client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError, ValueError) as exc:
                raise CampaignError(f"cannot reach the Dask scheduler at {scheduler!r}: "
                                    f"{' '.join(str(exc).split())}") from None
            stack.callback(client.close)
            try:
                client.wait_for_workers(1, timeout=60)
            except (TimeoutError, OSError):
                raise CampaignError(f"the Dask scheduler at {scheduler} has had no worker for "
                                    f"60 s: start some with `dask worker {scheduler} --nthreads 1`") from None
            _check_workers(client, f"Dask scheduler {scheduler}")
            n = len(client.nthreads())
            desc = f"Dask cluster at {scheduler} ({n} worker{'s' if n > 1 else ''} now)"
        # pure=False: a run submitted again after its worker died is a new task, not the
        # failed one looked up by key.
        executor = client.get_executor(pure=False)
        yield Pool(executor, client, desc)


# ------------------------------------------------------------------------------ results.csv

def results_columns(campaign: Campaign) -> list[str]:
    """The header of results.csv for this campaign."""
    return list(dict.fromkeys((*RUN_COLUMNS, *campaign.param_columns, *OUTCOME_COLUMNS,
                               *METRIC_COLUMNS)))


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)     # round-trips exactly: local and cluster rows compare equal as text
    return str(v)


def read_results(path: str | Path) -> tuple[list[str], list[dict[str, str]]]:
    """(header, rows) of a results.csv; a last line cut short by a crash is left out."""
    p = Path(path)
    if not p.exists():
        return [], []
    try:
        data = read_file(p)
    except OSError as exc:   # a FIFO or device in the folder: never waited on, never appended to
        raise CampaignError(f"{p}: {exc.strerror}; expected the campaign's results file, or no "
                            "file: move it away, or choose another --out") from None
    if not data:
        return [], []
    if not data.endswith(b"\n"):
        data = data[: data.rfind(b"\n") + 1]
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data[: err.start].count(b"\n") + 1
        raise CampaignError(f"{p}: line {line} is not UTF-8 text (byte {err.start}): the file is "
                            "damaged; move it away to fly the campaign again, or choose "
                            "another --out") from None
    reader = csv.DictReader(text.splitlines())
    try:
        header = list(reader.fieldnames or [])
        # A row of another length (a damaged line) is not a finished run: flown again.
        rows = [row for row in reader
                if None not in row and all(v is not None for v in row.values())]
    except csv.Error as err:
        raise CampaignError(f"{p}: line {reader.line_num + 1} cannot be read as CSV ({err}): the "
                            "file is damaged; move it away to fly the campaign again, or "
                            "choose another --out") from None
    return header, rows


class ResultsFile:
    """DIR/results.csv opened for appending one flushed row per finished run."""

    def __init__(self, path: Path, columns: list[str], *, resume: bool) -> None:
        self.path = path
        self.columns = columns
        header, self.rows = read_results(path)
        if header and not resume:
            raise CampaignError(f"{path} already holds {len(self.rows)} runs: pass --resume to "
                                f"finish that campaign, or choose another --out")
        if header and header != columns:
            raise CampaignError(f"{path} was written by a campaign with other columns "
                                f"({len(header)} against {len(columns)}: axes or draws changed): "
                                f"choose another --out")
        if header or (path.exists() and path.stat().st_size):
            # Drop a partial last line left by a crash before appending after it; a file cut
            # inside its header holds no row and is emptied, so the header is written whole.
            with open(path, "r+b") as f:
                data = f.read()
                if not data.endswith(b"\n"):
                    f.truncate(data.rfind(b"\n") + 1)
        self._f: TextIO = open(path, "a", encoding="utf-8", newline="")
        self._w = csv.DictWriter(self._f, fieldnames=columns, extrasaction="ignore",
                                 lineterminator="\n")
        if not header:
            self._w.writeheader()
            self._f.flush()

    def write(self, row: Mapping[str, Any]) -> None:
        self._w.writerow({k: _cell(v) for k, v in row.items()})
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def _row(run: CampaignRun, out: RunOutcome, attempts: int, *, log: bool) -> dict[str, Any]:
    has_log = log and out.frames > 0
    return {"run_id": run.run_id, "index": run.index, "draw": run.draw, "seed": run.seed,
            "status": out.status, "terminated": out.terminated, "error": out.error,
            "attempts": attempts, **run.params, "frames": out.frames,
            "sim_time_s": out.sim_time_s, "wall_time_s": out.wall_time_s, "worker": out.worker,
            "log": f"runs/{run.run_id}.mcap" if has_log else "",
            "scenario_file": f"runs/{run.run_id}.toml", **out.metrics}


# ------------------------------------------------------------------------------ progress

def _hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s"


class Progress:
    """A one-line progress bar on stderr: runs done, failed, rate and time left.

    On a terminal the line is redrawn in place (at most 5 times a second); elsewhere (a log
    file, a CI job) a line is printed at every tenth of the campaign.
    """

    def __init__(self, total: int, *, already: int = 0, failed: int = 0, enabled: bool = True,
                 stream: TextIO | None = None) -> None:
        self.total = total
        self.already = already
        self.done = already
        self.failed = failed
        self.enabled = enabled and total > 0
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.monotonic()
        self._drawn = -math.inf
        self._decile = -1

    def line(self) -> str:
        flown = self.done - self.already
        elapsed = time.monotonic() - self.t0
        left = (self.total - self.done) * elapsed / flown if flown else math.inf
        width = 24
        filled = int(width * self.done / self.total) if self.total else width
        rate = flown / elapsed if elapsed > 0 else 0.0
        return (f"[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} runs, "
                f"{self.failed} failed, {rate:.2f} runs/s, {_hms(left)} left")

    def update(self, *, done: int, failed: int, force: bool = False) -> None:
        self.done, self.failed = done, failed
        if not self.enabled:
            return
        now = time.monotonic()
        if self.tty:
            if force or now - self._drawn >= 0.2:
                self.stream.write("\r" + self.line() + "\x1b[K")
                self.stream.flush()
                self._drawn = now
        else:
            decile = int(10 * done / self.total)
            if decile > self._decile or force:
                self._decile = decile
                self.stream.write(self.line() + "\n")
                self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\r" + self.line() + "\x1b[K\n")
            self.stream.flush()


# ------------------------------------------------------------------------------ campaign

def _write_if_changed(path: Path, text: str) -> None:
    try:
        if path.read_text(encoding="utf-8") == text:
            return
    except OSError:
        pass
    write_output(None, path, text)   # whole or not at all, one writer at a time


IDENTITY_FILE = "campaign.id"


#: What a campaign replaces at the top of its DIR (autopilot.outputs.claim_outputs). Not
#: campaign.id and results.csv, which are never replaced (the identity is checked, the
#: results appended to after their header is); runs/ and cache/ hold files named by hash.
CAMPAIGN_OUTPUTS = ("campaign.toml", "summary.json", "map_*.png", "box_*.png")


def _check_identity(out: Path, campaign: Campaign) -> None:
    """Refuse a folder that holds another campaign, or a file of the user's the campaign
    would replace (`claim_outputs`); mark a new one with this campaign's identity.

    DIR/campaign.id holds `Campaign.identity`, the name and the source of the campaign that
    made the folder. A folder from before campaign.id existed is judged by its campaign.toml.
    """
    ident = out / IDENTITY_FILE
    mine = f"{campaign.identity} {campaign.name} {campaign.source}\n"
    try:
        stored = ident.read_text(encoding="utf-8")
    except FileNotFoundError:
        stored = None
    except (OSError, UnicodeDecodeError) as exc:
        raise CampaignError(f"--out {out}: {ident} cannot be read ({exc}): choose another --out") from None
    if stored is not None:
        theirs = stored.split(" ", 2)
        if theirs[0].strip() != campaign.identity:
            other = f"{theirs[1]!r} ({theirs[2].strip()})" if len(theirs) == 3 else "another one"
            raise CampaignError(f"--out {out}: holds campaign {other}, not {campaign.name!r} "
                                f"({campaign.source}): its runs differ; choose another --out")
        claim_outputs("--out", out, CAMPAIGN_OUTPUTS, owned=True)   # its own, ledger or not
        return
    old = out / "campaign.toml"
    if old.exists() and (out / RESULTS_FILE).exists() and \
            old.read_text(encoding="utf-8", errors="replace") != campaign.text:
        raise CampaignError(f"--out {out}: holds the results of another campaign file "
                            f"(its campaign.toml differs from {campaign.source}); choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    # A folder from before campaign.id is this campaign's if its campaign.toml is this text.
    legacy = old.is_file() and old.read_bytes() == campaign.text.encode()
    claim_outputs("--out", out, CAMPAIGN_OUTPUTS, owned=legacy)
    _write_if_changed(ident, mine)


def _prepare_dir(out: Path) -> Path:
    if out.exists() and not out.is_dir():
        raise CampaignError(f"--out {out}: is a file, expected a folder for the campaign")
    runs = out / "runs"
    try:
        runs.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CampaignError(f"--out {out}: cannot create the folder: {exc}") from None
    _remove_orphan_parts(runs)     # MCAPs of runs cut short: flown again
    return runs


def _remove_orphan_parts(runs: Path) -> None:
    """Delete the .part MCAPs no writer holds: a live writer keeps its file locked
    (`autopilot.log.writer`), so a run still being written by a worker that outlived the pool is
    left alone and only what dead workers left behind goes."""
    import fcntl

    for part in runs.glob("*.part"):
        try:
            fd = os.open(part, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            continue   # still being written
        else:
            part.unlink(missing_ok=True)
        finally:
            os.close(fd)


def _runs_to_fly(campaign: Campaign, results: ResultsFile, *, retry_failed: bool
                 ) -> tuple[list[CampaignRun], int]:
    """(the runs not yet in results.csv, or failed there with ``retry_failed``; the failed
    rows kept as they are, which the progress bar starts from)."""
    ids = {r.run_id for r in campaign.runs}
    last: dict[str, str] = {row["run_id"]: row["status"] for row in results.rows if row["run_id"] in ids}
    todo = [r for r in campaign.runs
            if r.run_id not in last or (retry_failed and last[r.run_id] == RunStatus.FAILED)]
    failed_before = 0 if retry_failed else sum(1 for st in last.values() if st == RunStatus.FAILED)
    return todo, failed_before


def _final_rows(campaign: Campaign, out: Path, ids: set[str], *, interrupted: bool
                ) -> tuple[dict[str, dict[str, str]], int, dict | None]:
    """(the campaign's last row of every run in results.csv, how many are ok, the summary,
    None when interrupted)."""
    from autopilot.campaign.summary import summarize

    _, rows = read_results(out / RESULTS_FILE)
    final = {row["run_id"]: row for row in rows if row["run_id"] in ids}
    ok = sum(1 for row in final.values() if row["status"] == RunStatus.OK)
    summary = None
    if not interrupted:
        summary = summarize(campaign, list(final.values()), out=out)
    return final, ok, summary


def run_campaign(campaign: Campaign, *, out: str | Path, workers: int | None = None,
                 scheduler: str | None = None, resume: bool = False, retry_failed: bool = False,
                 log: bool = True, progress: bool = True,
                 progress_stream: TextIO | None = None, cache: bool = True) -> CampaignReport:
    """Fly every run of ``campaign`` not yet in ``out``/results.csv, then summarise.

    Parameters
    ----------
    out : path
        The campaign folder: results.csv, runs/<id>.toml and .mcap, summary.json, plots.
    workers : int, optional
        Size of the local pool (default: the usable cores). Ignored with ``scheduler``.
    scheduler : str, optional
        Address of a Dask scheduler (``tcp://host:port``) whose workers fly the runs; they
        must see ``out`` at the same path (a shared or the same file system).
    resume : bool
        Continue a campaign in ``out``: runs already in results.csv are skipped. Without it
        an ``out`` that already has results is refused.
    retry_failed : bool
        With ``resume``, fly the failed runs again (their new row supersedes the old).
    log : bool
        Write each run's MCAP (default). False: metrics only.
    cache : bool
        Reuse trims and linearisations (in each worker's memory and in ``out``/cache);
        False recomputes them for every run (the flights are the same bits either way).

    Raises
    ------
    CampaignError
        ``out`` unusable or already used, the cluster unreachable or inconsistent.
    ConfigError
        Another campaign is writing into ``out`` (`autopilot.outputs.folder_lock`).
    """
    out = Path(out).resolve()
    if out.exists() and not out.is_dir():
        raise CampaignError(f"--out {out}: is a file, expected a folder for the campaign")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CampaignError(f"--out {out}: cannot create the folder: {exc}") from None
    # One campaign at a time in a folder: two would interleave their rows in results.csv.
    with folder_lock("--out", out):
        return _run_locked(campaign, out=out, workers=workers, scheduler=scheduler,
                           resume=resume, retry_failed=retry_failed, log=log,
                           progress=progress, progress_stream=progress_stream, cache=cache)


def _run_locked(campaign: Campaign, *, out: Path, workers: int | None, scheduler: str | None,
                resume: bool, retry_failed: bool, log: bool, progress: bool,
                progress_stream: TextIO | None, cache: bool) -> CampaignReport:
    """`run_campaign` in a folder it holds."""
    wall0 = time.perf_counter()
    _check_identity(out, campaign)
    runs_dir = _prepare_dir(out)
    columns = results_columns(campaign)
    results = ResultsFile(out / RESULTS_FILE, columns, resume=resume)
    ids = {r.run_id for r in campaign.runs}
    todo, failed_before = _runs_to_fly(campaign, results, retry_failed=retry_failed)
    skipped = len(campaign.runs) - len(todo)
    _write_if_changed(out / "campaign.toml", campaign.text)
    for r in todo:
        _write_if_changed(runs_dir / f"{r.run_id}.toml", r.toml)

    bar = Progress(len(campaign.runs), already=skipped, failed=failed_before, enabled=progress,
                   stream=progress_stream)
    flown = retried = linearised = 0
    fly_time_s = 0.0
    interrupted = False
    desc = "nothing to fly"
    try:
        if todo:
            with open_pool(workers=workers, scheduler=scheduler) as pool:
                desc = pool.description
                if log:
                    _check_visible(pool, runs_dir)
                bar.update(done=skipped, failed=failed_before, force=True)
                t_fly = time.perf_counter()
                flown, retried, _, interrupted, linearised = _fly_all(
                    pool, todo, runs_dir, results, bar, log=log, skipped=skipped,
                    failed_before=failed_before, cache=cache)
                fly_time_s = time.perf_counter() - t_fly
    except KeyboardInterrupt:       # while the pool was starting or stopping
        interrupted = True
    finally:
        results.close()
        bar.close()
        # Runs the closing pool cut short leave their .part; --resume flies them again.
        _remove_orphan_parts(runs_dir)

    final, ok, summary = _final_rows(campaign, out, ids, interrupted=interrupted)
    return CampaignReport(out=out, total=len(campaign.runs), done=len(final), flown=flown,
                          skipped=skipped, ok=ok, failed=len(final) - ok, retried=retried,
                          interrupted=interrupted, wall_time_s=time.perf_counter() - wall0,
                          fly_time_s=fly_time_s, pool=desc, summary=summary,
                          linearised=linearised)


def _check_visible(pool: Pool, runs_dir: Path) -> None:
    """Workers write the MCAPs into DIR themselves: each must see it at the same path."""
    blind = [addr for addr, seen in pool.client.run(os.path.isdir, str(runs_dir)).items() if not seen]
    if blind:
        raise CampaignError(f"{pool.description}: worker {blind[0]} cannot see {runs_dir}: give "
                            f"--out a folder every worker sees at the same path (a shared file "
                            f"system), or fly with --no-log")


def plant_group(run: CampaignRun) -> tuple:
    """What of a run decides its trim and linearisation (`autopilot.plant.cache.cache_key`),
    read from its scenario: runs of one group share a cache entry. The executor's guess, not
    the key itself (that needs the profile loaded and the trim flown): a wrong guess only
    costs speed, since the worker computes and checks the real key."""
    # From the profile, not the plant's cache: the campaign's own process imports no JSBSim.
    from autopilot.profile import PLANT_BLIND_TABLES

    s = run.scenario
    seen = {k: v for k, v in s.gains.items() if k not in PLANT_BLIND_TABLES}
    return (s.aircraft, repr(sorted(seen.items())), float(s.altitude_ft).hex(),
            float(s.airspeed_kts).hex(), float(s.gamma_deg).hex(), float(s.rate_hz).hex(),
            repr(sorted(s.mass.items())), repr(sorted(s.design.items())))


class _Queue:
    """The runs not yet submitted, in campaign order, each group's first run ahead of its others.

    A run whose group (`plant_group`) has its first run in flight waits for it: that first run
    trims and linearises the operating point and leaves it in the campaign's cache, so the
    others hit it, where started beside it they would each compute it again (the runs of a
    Monte Carlo draw share its mass, and two workers took two of them at once: 1.86
    linearisations a draw instead of 1). So each operating point is linearised once. The
    price: while fewer groups are open than there are workers, a worker can wait for a first
    run to come back (at most one run's time, once a group in the pool's life: ``opened`` is
    the pool's, so a tune's later batches do not wait). With one worker nothing waits and
    the runs go in campaign order.
    """

    def __init__(self, runs: list[CampaignRun], *, gate: bool, opened: set[tuple]) -> None:
        self._pending = deque(runs)
        self._gate = gate
        self._group = {id(r): plant_group(r) for r in runs} if gate else {}
        self._flying: set[tuple] = set()      # groups whose first run is in flight
        self._open = opened                   # groups whose first run has come back

    def __bool__(self) -> bool:
        return bool(self._pending)

    def take(self, *, wait: bool = True) -> tuple[CampaignRun, tuple | None] | None:
        """The next run to submit and its group if it is the group's first (else None), or
        None while every pending run waits for its group's first. ``wait=False`` (one
        worker): the next run in campaign order, whatever its group."""
        if not self._pending:
            return None
        if not self._gate:
            return self._pending.popleft(), None
        for i, run in enumerate(self._pending):
            g = self._group[id(run)]
            if g in self._open or (g in self._flying and not wait):
                del self._pending[i]
                return run, None
            if g not in self._flying:
                del self._pending[i]
                self._flying.add(g)
                return run, g
        return None

    def opened(self, group: tuple | None) -> None:
        """The first run of ``group`` is back (flown or failed): its others may go."""
        if group is not None:
            self._flying.discard(group)
            self._open.add(group)


def _fly_all(pool: Pool, todo: list[CampaignRun], runs_dir: Path, results: ResultsFile,
             bar: Progress, *, log: bool, skipped: int, failed_before: int,
             cache: bool = True) -> tuple[int, int, int, bool, int]:
    inflight: dict[cf.Future, tuple[CampaignRun, RunTask, int, tuple | None]] = {}
    flown = retried = failed = linearised = 0
    no_workers_since: float | None = None

    def task_of(run: CampaignRun) -> RunTask:
        return RunTask(run_id=run.run_id, scenario_path=str(runs_dir / f"{run.run_id}.toml"),
                       scenario_text=run.toml,
                       log_path=str(runs_dir / f"{run.run_id}.mcap") if log else None,
                       cache=cache, cache_dir=str(runs_dir.parent / "cache") if cache else None)

    try:
        pending = _Queue(todo, gate=cache, opened=pool.opened)
        while pending or inflight:
            cap = pool.capacity()
            if cap == 0:
                no_workers_since = no_workers_since or time.monotonic()
                if time.monotonic() - no_workers_since > _NO_WORKERS_S:
                    raise CampaignError(f"{pool.description}: no worker for {_NO_WORKERS_S:g} s; "
                                        f"{skipped + flown} runs are in {results.path}: "
                                        f"--resume when workers are back")
            else:
                no_workers_since = None
            while pending and len(inflight) < max(2, 2 * cap):
                nxt = pending.take(wait=cap > 1)
                if nxt is None:
                    break
                run, group = nxt
                t = task_of(run)
                inflight[pool.submit(fly, t)] = (run, t, 1, group)
            done, _ = cf.wait(list(inflight), timeout=0.25, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                run, t, attempt, group = inflight.pop(fut)
                try:
                    outcome = fut.result()
                except Exception as exc:   # noqa: BLE001 - the worker died or the task was lost
                    reason = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
                    if attempt == 1:
                        retried += 1
                        inflight[pool.submit(fly, t)] = (run, t, 2, group)
                        continue
                    outcome = RunOutcome(run_id=run.run_id, status=RunStatus.FAILED,
                                         error=f"worker lost twice: {reason}",
                                         metrics=dict.fromkeys(METRIC_COLUMNS))
                pending.opened(group)
                results.write(_row(run, outcome, attempt, log=log))
                flown += 1
                failed += outcome.status != RunStatus.OK
                linearised += outcome.linearised
            bar.update(done=skipped + flown, failed=failed_before + failed)
    except KeyboardInterrupt:
        for fut in inflight:
            fut.cancel()
        return flown, retried, failed, True, linearised
    return flown, retried, failed, False, linearised


def fly_runs(pool: Pool, runs: list[CampaignRun], results: ResultsFile, bar: Progress, *,
             done_before: int = 0) -> tuple[int, bool]:
    """Fly ``runs`` on an open pool without logs, one ``results`` row each (a batch of
    ``autopilot tune``: the campaign's own submit, retry and Ctrl-C path).

    Returns (runs flown, interrupted); ``bar`` is told ``done_before + flown``.
    """
    flown, _, _, interrupted, _ = _fly_all(pool, list(runs), results.path.parent, results, bar,
                                           log=False, skipped=done_before, failed_before=0)
    return flown, interrupted
