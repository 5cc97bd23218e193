"""Replaying a run log: metrics, plots and CSV from its frames, and a bit-for-bit re-simulation.

`autopilot replay` reads only the MCAP file: the frames give the same metrics as the run
printed (same time base, same metric code, command limits from the logged profile and trim
through the one `autopilot.run_metrics.command_limits` that the closed loop also calls), `--csv` exports a table,
`--compare` sets two runs side by side (the paper's Fig. 13-15), and `--resim` flies the
logged scenario again and compares every message bit for bit.

A log cut short (the writer was killed) is read up to its last complete chunk. The writer
closes a chunk once it holds `autopilot.log.writer.DEFAULT_CHUNK_SIZE_BYTES` (16 KiB), and a SIGKILL
loses at most the chunk in progress: with the 32-double ``/frame`` of `autopilot.loop` alone
that is 57 frames (0.475 s at 120 Hz); with the estimator's ``/measurement`` (4 doubles) and
``/estimate`` (12) as well, 34 frames (0.28 s). A message of n doubles takes 35 + 8 n bytes.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import struct
import sys
import tempfile
import time
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import metadata as _dist
from pathlib import Path
from typing import Any

import numpy as np

from autopilot import __version__
from autopilot.errors import ConfigError, LogError
from autopilot.log.writer import EVENTS_TOPIC, METADATA_CRC_KEY
from autopilot.log.reader import RunLog, read_run_log
from autopilot.metrics import (FlightWarning, FlownEnvelope, RunMetrics, format_flight_lines,
                               format_metrics_table)
from autopilot.outputs import OutputFile, json_text, one_line, text_writer
from autopilot.run_metrics import command_limits, frame_envelope, frame_metrics, frame_warnings

__all__ = [
    "FRAME_TOPIC",
    "ReplayResult",
    "FrameDifference",
    "ResimResult",
    "command_limits",
    "log_termination",
    "interrupted_frame",
    "frame_metrics",
    "logged_command_limits",
    "frame_columns",
    "csv_names",
    "write_csv",
    "replay_log",
    "compare_logs",
    "resimulate",
    "cmd_replay",
]

FRAME_TOPIC = "/frame"
"""The topic `autopilot.loop` opens every frame with (its FRAME_TOPIC; not imported from
there because the loop pulls in scipy and JSBSim, a second of start-up that a replay of the
log alone does not need; a test pins the two equal)."""


# --------------------------------------------------------------------------- shared with run
# command_limits, frame_metrics, frame_envelope, frame_warnings: autopilot.run_metrics.


def logged_command_limits(log: RunLog) -> dict[str, tuple[float, float]]:
    """`command_limits` from a log's ``profile.toml`` and ``trim.json`` attachments.

    The aileron and rudder are included when the log's frames have them (logs of format 2).

    Raises
    ------
    LogError
        If an attachment or one of its keys is missing.
    """
    profile = log.attachments.get("profile.toml")
    trim = log.attachments.get("trim.json")
    if not isinstance(profile, str) or not isinstance(trim, Mapping):
        raise LogError(
            f"run log '{log.path}' needs a TOML profile.toml and a JSON trim.json attachment "
            f"for the effort metrics; it has {sorted(log.attachments)}"
        )
    try:
        c = tomllib.loads(profile)["commands"]
        limits = {k: float(c[k]) for k in ("elevator_min", "elevator_max",
                                           "throttle_min", "throttle_max")}
        lateral = {k: float(c.get(k, -1.0 if k.endswith("min") else 1.0))
                   for k in ("aileron_min", "aileron_max", "rudder_min", "rudder_max")}
        trim_elevator = float(trim["elevator"])
        trim_aileron = float(trim.get("aileron", 0.0))
        trim_rudder = float(trim.get("rudder", 0.0))
    except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError, AttributeError) as err:
        raise LogError(
            f"run log '{log.path}': profile.toml [commands] elevator_min/max, throttle_min/max "
            f"and trim.json 'elevator' are needed for the effort metrics ({type(err).__name__}: "
            f"{err})"
        ) from None
    has_lateral = FRAME_TOPIC in log.topics and "aileron" in log[FRAME_TOPIC].fields
    return command_limits((limits["elevator_min"], limits["elevator_max"]),
                          (limits["throttle_min"], limits["throttle_max"]), trim_elevator,
                          aileron_limits=((lateral["aileron_min"], lateral["aileron_max"])
                                          if has_lateral else None),
                          rudder_limits=((lateral["rudder_min"], lateral["rudder_max"])
                                         if has_lateral else None),
                          trim_aileron=trim_aileron, trim_rudder=trim_rudder)


def logged_saturation_warn_s(log: RunLog) -> float:
    """The profile's ``envelope.saturation_warn_s`` from the log's ``profile.toml`` (3 s if absent)."""
    try:
        v = float(tomllib.loads(log.attachments.get("profile.toml", ""))
                  .get("envelope", {}).get("saturation_warn_s", 3.0))
    except (tomllib.TOMLDecodeError, TypeError, ValueError, AttributeError):
        v = 3.0
    return v if math.isfinite(v) and v > 0 else 3.0


# --------------------------------------------------------------------------- frames


def log_termination(log: RunLog) -> str | None:
    """How the logged run ended early: a ``terminated`` event's reason, or
    ``"interrupted (SIGINT)"`` for a run stopped by a signal; None when it ran to the end."""
    for e in log.events:
        if e.kind == "terminated":
            return e.detail
        if e.kind == "interrupted":
            return f"interrupted ({e.detail})"
    return None


def interrupted_frame(log: RunLog) -> int | None:
    """Frame index at which the run was interrupted (its ``interrupted`` event), or None."""
    for e in log.events:
        if e.kind == "interrupted":
            return int(round(e.t_s / _frame_dt(log)))
    return None


def _meta(log: RunLog, key: str) -> str:
    try:
        return log.metadata[key]
    except KeyError:
        raise LogError(
            f"run log '{log.path}' has no {key!r} in its metadata; expected the keys "
            "autopilot.loop writes (scenario_name, seed, controller, rate_hz, ...)"
        ) from None


def _frame_dt(log: RunLog) -> float:
    text = log.metadata.get("rate_hz") if log.damaged else _meta(log, "rate_hz")
    # The reader's time base: the metadata rate checked against the frames' own log times
    # (autopilot.log.reader.time_base); a disagreement is in log.damaged, said by the caller.
    rate_hz = log.rate_hz
    if rate_hz is None or not (math.isfinite(rate_hz) and rate_hz > 0):
        if log.damaged and log.frames < 2:
            return math.nan   # no frames to take a rate from, and no metadata to read it in
        raise LogError(f"run log '{log.path}': rate_hz = {text!r}; expected a positive rate in Hz")
    # The same expression as JSBSimSession.dt_s, so that t_s is the run's to the bit.
    return 1.0 / rate_hz


def _known(log: RunLog, key: str, kind: type) -> Any:
    """A metadata value as `kind`; None where the metadata of a damaged log lost it."""
    if log.damaged and key not in log.metadata:
        return None
    try:
        return kind(_meta(log, key))
    except ValueError as err:
        if log.damaged:
            return None
        raise LogError(f"run log '{log.path}': {key} is not a number ({err})") from None


def _limits(log: RunLog) -> tuple[dict | None, str | None]:
    """(the logged command limits, or None with the reason where a damaged log lost them)."""
    try:
        return logged_command_limits(log), None
    except LogError as err:
        if not (log.damaged or log.truncated):
            raise
        return None, str(err)


def _frame_rows(log: RunLog) -> int:
    """Number of frames; checks the frame topic's sequence numbers are 1, 2, ..., n."""
    seq = log[FRAME_TOPIC].sequence
    n = len(seq)
    if n and not np.array_equal(seq, np.arange(1, n + 1, dtype=seq.dtype)):
        k = int(np.flatnonzero(seq != np.arange(1, n + 1, dtype=seq.dtype))[0])
        raise LogError(
            f"run log '{log.path}': message {k} of {FRAME_TOPIC!r} has sequence {int(seq[k])}; "
            f"expected frame numbers 1, 2, ... (expected {k + 1})"
        )
    return n


def frame_columns(log: RunLog) -> dict[str, np.ndarray]:
    """Every logged field as one column a frame, like `RunResult.data` of the run.

    Parameters
    ----------
    log : RunLog
        With a ``/frame`` topic whose sequence numbers are the frame numbers 1..n.

    Returns
    -------
    dict of (n,) ndarray of float64
        ``"t_s"`` (the frame clock ``k / rate_hz``, as the run computed it, not the log
        time rounded to the nanosecond), then the ``/frame`` fields under their names, then
        every field of every other data topic as ``"/topic/field"`` (e.g.
        ``"/estimate/theta_rad"``, as `autopilot.plot` looks estimates up). A message
        belongs to the frame of its sequence number; a frame without a message on a topic
        has NaN there; of several messages in one frame the last is kept.
    """
    n = _frame_rows(log)
    dt = _frame_dt(log)
    frame = log[FRAME_TOPIC]
    data: dict[str, np.ndarray] = {"t_s": np.arange(n) * dt}
    for i, name in enumerate(frame.fields):
        data[name] = np.array(frame.values[:, i])
    for topic, td in log.topics.items():
        if topic == FRAME_TOPIC:
            continue
        rows = td.sequence.astype(np.int64) - 1
        keep = (rows >= 0) & (rows < n)
        block = np.full((n, len(td.fields)), np.nan)
        block[rows[keep]] = td.values[keep]   # fancy assignment: the last duplicate wins
        for i, name in enumerate(td.fields):
            data[f"{topic}/{name}"] = block[:, i]
    return data


def csv_names(columns: Sequence[str]) -> dict[str, str]:
    """CSV header of each `frame_columns` key: a field's own name unless topics clash.

    ``/frame`` fields and fields only one topic has keep their names; a field of another
    topic whose name is taken gets the topic as a dotted prefix: ``/estimate/theta_rad``
    becomes ``estimate.theta_rad`` (``/a/b/x`` becomes ``a.b.x``).
    """
    bare: dict[str, int] = {}
    for key in columns:
        bare[key.rsplit("/", 1)[-1]] = bare.get(key.rsplit("/", 1)[-1], 0) + 1
    out = {}
    for key in columns:
        if not key.startswith("/"):
            out[key] = key
            continue
        topic, name = key.rsplit("/", 1)
        out[key] = name if bare[name] == 1 else topic.strip("/").replace("/", ".") + "." + name
    return out


def write_csv(path: str | os.PathLike | OutputFile, data: Mapping[str, np.ndarray]) -> Path:
    """Write frame columns as CSV, one row a frame, atomically (a temporary file, renamed).

    Floats are written with ``repr``, which reads back to the same double; an empty cell
    is a frame without a value on that topic.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.csv`` file; its folder must exist. Replaced whole or not at all.
    data : Mapping[str, (n,) ndarray]
        From `frame_columns` (``"t_s"`` first).

    Returns
    -------
    pathlib.Path
    """
    out = path if isinstance(path, OutputFile) else None
    p = out.path if out is not None else Path(path)
    if out is None and not p.parent.is_dir():
        raise ConfigError(f"csv path {str(p)!r}: folder {str(p.parent)!r} does not exist")
    if p.is_dir():
        if out is not None:
            out.discard()
        raise ConfigError(f"csv path {str(p)!r} is a folder; expected a file name")
    names = csv_names(list(data))
    cols = [np.asarray(a, dtype=float).tolist() for a in data.values()]

    def fill(f) -> None:
        f.write(",".join(names[k] for k in data) + "\n")
        f.writelines(",".join("" if v != v else repr(v) for v in row) + "\n" for row in zip(*cols))

    with (out or OutputFile("csv path", p)) as target:
        return target.commit(text_writer(fill))


# --------------------------------------------------------------------------- replay


@dataclass(frozen=True)
class ReplayResult:
    """What a log says about its run; `as_dict` has the keys of `RunResult.as_dict`.

    `wall_time_s` is the time this replay took (a log holds no wall-clock time, so that
    one seed gives one file); `terminated` comes from the ``/events`` topic.
    """

    scenario: str | None
    controller: str | None
    estimator: str | None
    aircraft: str | None
    seed: int | None
    frames: int
    sim_time_s: float
    terminated: str | None
    log: str
    metrics: RunMetrics | None
    truncated: bool
    chunks: int
    last_t_s: float | None
    duration_s: float | None
    wall_time_s: float
    data: dict = field(repr=False, default_factory=dict)
    run_log: RunLog | None = field(repr=False, default=None)
    warnings: tuple[FlightWarning, ...] = ()
    envelope: FlownEnvelope | None = None
    lateral_mode: str = "hold"
    damaged: str | None = None
    frames_written: int | None = None
    """The frames the writer wrote (from the log's summary), None when it has none."""

    @property
    def ended(self) -> str:
        """How the logged run ended, as far as the log can say."""
        if self.damaged and self.run_log is not None and self.run_log.frames_lost:
            of = "" if self.frames_written is None else f" of {self.frames_written}"
            return f"damaged: {self.frames}{of} frames read, the rest lost"
        if self.truncated:
            return "truncated"
        return "terminated: " + self.terminated if self.terminated else "ran to the end"

    def as_dict(self) -> dict[str, Any]:
        return {"scenario": self.scenario, "controller": self.controller,
                "estimator": self.estimator, "aircraft": self.aircraft, "seed": self.seed,
                "frames": self.frames, "sim_time_s": self.sim_time_s,
                "terminated": self.terminated, "log": self.log,
                "metrics": self.metrics.to_dict() if self.metrics is not None else None,
                "envelope": self.envelope.to_dict() if self.envelope is not None else None,
                "warnings": [w.to_dict() for w in self.warnings],
                "lateral": self.lateral_mode,
                "wall_time_s": self.wall_time_s, "truncated": self.truncated,
                "chunks": self.chunks, "last_t_s": self.last_t_s, "damaged": self.damaged,
                "frames_written": self.frames_written}

    def damage_note(self) -> str:
        """One line on what is damaged in the log and what was read."""
        of = f" of {self.frames_written}" if self.frames_written is not None else ""
        return (f"run log '{self.log}' is damaged: {self.damaged}; read: {self.frames}{of} "
                f"frames in {self.chunks} chunk{'s' if self.chunks != 1 else ''}"
                + (f", up to t = {self.last_t_s:.3f} s" if self.last_t_s is not None else ""))

    def truncation_note(self) -> str:
        """One line on how far a truncated log reaches and what a crash can have lost."""
        per_chunk = self.frames // self.chunks if self.chunks else 0
        lost = (f"; each chunk holds {per_chunk} frames ({per_chunk * self.sim_time_s / self.frames:.2f} s),"
                " at most one chunk after that was lost") if per_chunk else ""
        head = (f"run log '{self.log}' is truncated (no MCAP footer: the writer stopped "
                f"mid-run): ")
        if self.last_t_s is None:
            return head + "no frame recovered, it stopped before its first chunk"
        return (head + f"{self.frames} frames in {self.chunks} complete "
                f"chunk{'s' if self.chunks != 1 else ''} recovered, up to "
                f"t = {self.last_t_s:.3f} s of {self.duration_s:g} s{lost}")


def replay_log(path: str | os.PathLike) -> ReplayResult:
    """Read a run log and compute its run's metrics from the logged frames (no simulation).

    Parameters
    ----------
    path : str or os.PathLike
        An MCAP file written by `autopilot run`; a truncated one is read up to its last
        complete chunk.

    Returns
    -------
    ReplayResult
        Metrics are None under 3 frames, and for a truncated log whose frames cannot be
        measured (a complete log that cannot be measured raises, as the run would have).

    Raises
    ------
    LogError
        One line: missing, empty, not MCAP, another tool's MCAP, no ``/frame`` topic, no
        run metadata.
    """
    wall0 = time.perf_counter()
    log = read_run_log(path, required_topics=(FRAME_TOPIC,))
    data = frame_columns(log)
    terminated = log_termination(log)
    limits, _ = _limits(log)
    metrics = None
    if limits is not None:
        try:
            metrics = frame_metrics(data, commands=limits)
        except (ConfigError, LogError):
            if not (log.truncated or log.damaged):
                raise
            # A record cut (or damaged) before it can be measured: say so, keep the rest.
    # The whole aircraft (issue 9), from logs that have it: recomputed from the frames with the
    # run's own function and limits, so that replay and run agree to the bit.
    lateral_hold = "lateral.json" in log.attachments
    has_lateral = "phi_rad" in data
    warnings: tuple[FlightWarning, ...] = ()
    envelope = None
    if has_lateral and limits is not None and len(data["t_s"]):
        warnings = frame_warnings(data, commands=limits,
                                  saturation_warn_s=logged_saturation_warn_s(log),
                                  lateral_hold=lateral_hold)
        envelope = frame_envelope(data)
    n = len(data["t_s"])
    dt = _frame_dt(log)
    return ReplayResult(
        scenario=_known(log, "scenario_name", str), controller=_known(log, "controller", str),
        estimator=_known(log, "estimator", str), aircraft=_known(log, "aircraft", str),
        seed=_known(log, "seed", int), frames=n, sim_time_s=n * dt if n else 0.0,
        terminated=terminated, log=str(path),
        metrics=metrics, truncated=log.truncated, chunks=log.chunks, last_t_s=log.last_t_s,
        duration_s=_known(log, "duration_s", float), wall_time_s=time.perf_counter() - wall0,
        data=data, run_log=log, warnings=warnings, envelope=envelope,
        lateral_mode="hold" if lateral_hold else "free",
        damaged=log.damaged, frames_written=log.frames_written,
    )


# --------------------------------------------------------------------------- re-simulation


@dataclass(frozen=True)
class FrameDifference:
    """The first place where two logs of one scenario differ.

    Attributes
    ----------
    frame : int
        Frame index, from 0 (the row of ``--csv``); the message sequence number is frame + 1.
    t_s : float
        Its time on the frame clock, s.
    topic : str
    field : str
        A schema field, or ``log_time``/``sequence`` (message header), ``(messages)``
        (one log has more messages on the topic), ``(topic)``/``(fields)`` (the topic or its
        schema differs), or ``kind``/``detail``/``t_s`` of an event.
    logged, resimulated : float, int or str
        The two values.
    """

    frame: int
    t_s: float
    topic: str
    field: str
    logged: Any
    resimulated: Any

    def describe(self) -> str:
        a, b = _show(self.logged), _show(self.resimulated)
        if a == b and isinstance(self.logged, float):   # NaN payloads, for instance
            a = f"{a} (0x{struct.unpack('<Q', struct.pack('<d', self.logged))[0]:016x})"
            b = f"{b} (0x{struct.unpack('<Q', struct.pack('<d', self.resimulated))[0]:016x})"
        return (f"differs at frame {self.frame} (t = {self.t_s:.6f} s), topic {self.topic}, "
                f"field {self.field}: logged {a}, re-simulated {b}")

    def as_dict(self) -> dict[str, Any]:
        def js(v: Any) -> Any:
            return repr(v) if isinstance(v, float) and not math.isfinite(v) else v
        return {"frame": self.frame, "t_s": self.t_s, "topic": self.topic, "field": self.field,
                "logged": js(self.logged), "resimulated": js(self.resimulated)}


def _show(v: Any) -> str:
    return repr(v) if isinstance(v, float) else str(v)


def _first_topic_difference(topic: str, a, b, dt: float, n_frames: int | None
                            ) -> FrameDifference | None:
    """First differing message of one topic (a logged, b re-simulated), bit for bit."""
    if a.fields != b.fields:
        return FrameDifference(0, 0.0, topic, "(fields)", ",".join(a.fields), ",".join(b.fields))
    if n_frames is not None:   # a truncated log: compare what it holds
        a_end = int(np.searchsorted(a.sequence, n_frames, side="right"))
        b_end = int(np.searchsorted(b.sequence, n_frames, side="right"))
    else:
        a_end, b_end = len(a), len(b)
    m = min(a_end, b_end)
    va = a.values[:m].view(np.uint64)
    vb = b.values[:m].view(np.uint64)
    cells = va != vb
    rows = cells.any(axis=1) | (a.t_ns[:m] != b.t_ns[:m]) | (a.sequence[:m] != b.sequence[:m])
    hit = np.flatnonzero(rows)
    if hit.size:
        i = int(hit[0])
        k = int(min(a.sequence[i], b.sequence[i])) - 1
        if cells[i].any():
            j = int(np.flatnonzero(cells[i])[0])
            return FrameDifference(k, k * dt, topic, a.fields[j],
                                   float(a.values[i, j]), float(b.values[i, j]))
        if a.sequence[i] != b.sequence[i]:
            return FrameDifference(k, k * dt, topic, "sequence",
                                   int(a.sequence[i]), int(b.sequence[i]))
        return FrameDifference(k, k * dt, topic, "log_time", int(a.t_ns[i]), int(b.t_ns[i]))
    if a_end != b_end:
        longer = a if a_end > b_end else b
        k = int(longer.sequence[m]) - 1
        return FrameDifference(k, k * dt, topic, "(messages)",
                               f"{a_end} messages", f"{b_end} messages")
    return None


def metadata_difference(logged: RunLog, resim: RunLog) -> FrameDifference | None:
    """The first run metadata key (rate, duration, seed, scenario) where a log and its
    re-simulation differ, versions aside: a damaged ``rate_hz`` would otherwise rescale every
    time metric of a log whose messages re-simulate identically."""
    # The metadata CRC covers the versions too, and logs from before it have none.
    skip = {"autopilot_version", "jsbsim_version", "mcap_version", METADATA_CRC_KEY}
    for key in sorted(set(logged.metadata) | set(resim.metadata)):
        if key not in skip and logged.metadata.get(key) != resim.metadata.get(key):
            return FrameDifference(0, 0.0, "metadata", key, logged.metadata.get(key, "(absent)"),
                                   resim.metadata.get(key, "(absent)"))
    return None


def compare_logs(logged: RunLog, resim: RunLog) -> FrameDifference | None:
    """The first frame, topic and field where two run logs differ, or None: bit for bit.

    Every data topic (values as their 64-bit patterns, so -0.0 differs from 0.0 and NaN
    payloads count; log time and sequence of each message) and the ``/events`` topic are
    compared. A truncated `logged` is compared over the frames it holds.

    Parameters
    ----------
    logged : RunLog
        The log being checked.
    resim : RunLog
        A log of the same scenario and seed flown again.

    Returns
    -------
    FrameDifference or None
        The earliest frame that differs; within a frame, topics in channel order.
    """
    dt = _frame_dt(logged)
    lost = logged.frames_lost    # cut short or damaged: compare the frames it holds
    n_frames = logged.frames if lost else None
    stop = interrupted_frame(logged)
    if stop is not None:
        # Frames before the one the signal landed in are whole; that one may be half logged,
        # and the re-simulation flies on past it: compare up to the interruption.
        n_frames = stop if n_frames is None else min(n_frames, stop)
    found: list[tuple[int, int, FrameDifference]] = []
    topics = list(logged.topics) + [t for t in resim.topics if t not in logged.topics]
    for order, topic in enumerate(topics):
        if topic not in logged.topics or topic not in resim.topics:
            a_has = f"{len(logged.topics[topic])} messages" if topic in logged.topics else "absent"
            b_has = f"{len(resim.topics[topic])} messages" if topic in resim.topics else "absent"
            found.append((0, order, FrameDifference(0, 0.0, topic, "(topic)", a_has, b_has)))
            continue
        d = _first_topic_difference(topic, logged.topics[topic], resim.topics[topic], dt, n_frames)
        if d is not None:
            found.append((d.frame, order, d))
    last = (logged.last_t_s if logged.last_t_s is not None else -1.0) if lost else None

    def kept(e) -> bool:
        return ((last is None or e.t_s <= last) and e.kind != "interrupted"
                and (stop is None or int(round(e.t_s / dt)) < n_frames))

    ea = [e for e in logged.events if kept(e)]
    eb = [e for e in resim.events if kept(e)]
    for i in range(max(len(ea), len(eb))):
        x = ea[i] if i < len(ea) else None
        y = eb[i] if i < len(eb) else None
        if x == y:
            continue
        t = (x or y).t_s
        k = int(round(t / dt))
        if x is None or y is None:
            d = FrameDifference(k, t, EVENTS_TOPIC, "(messages)", f"{len(ea)} events",
                                f"{len(eb)} events")
        else:
            name = next(n for n in ("t_s", "kind", "detail") if getattr(x, n) != getattr(y, n))
            d = FrameDifference(k, t, EVENTS_TOPIC, name, getattr(x, name), getattr(y, name))
        found.append((k, len(topics), d))
        break
    return min(found, key=lambda f: (f[0], f[1]))[2] if found else None


@dataclass(frozen=True)
class ResimResult:
    """The outcome of `resimulate`.

    Attributes
    ----------
    identical : bool
    difference : FrameDifference or None
        The first difference when not identical.
    frames_compared : int
        Frames of the log compared (all of a truncated log's).
    topics : tuple of str
        Data topics compared (``/events`` is compared too).
    warnings : tuple of str
        Versions or aircraft profile that differ from the ones the log was written with.
    """

    identical: bool
    difference: FrameDifference | None
    frames_compared: int
    topics: tuple[str, ...]
    warnings: tuple[str, ...] = ()
    interrupted: str | None = None
    """``"interrupted (SIGINT)"`` when the logged run was stopped by a signal: the frames
    before the interruption were compared, the rest was never logged."""

    def as_dict(self) -> dict[str, Any]:
        d = {"identical": self.identical,
             "difference": self.difference.as_dict() if self.difference else None,
             "frames_compared": self.frames_compared, "topics": list(self.topics),
             "warnings": list(self.warnings)}
        if self.interrupted is not None:
            d["interrupted"] = self.interrupted
        return d


def _version_warnings(log: RunLog) -> list[str]:
    try:
        jsbsim_now = _dist.version("jsbsim")
    except _dist.PackageNotFoundError:
        jsbsim_now = "unknown"
    then = (log.metadata.get("autopilot_version", "unknown"),
            log.metadata.get("jsbsim_version", "unknown"))
    out = []
    if then != (__version__, jsbsim_now):
        out.append(
            f"'{log.path}' was written by autopilot {then[0]} with jsbsim {then[1]}; "
            f"re-simulating with autopilot {__version__} with jsbsim {jsbsim_now}: a "
            "difference may come from the versions"
        )
    return out


def resimulate(path: str | os.PathLike, *, log: RunLog | None = None) -> ResimResult:
    """Fly the scenario and seed stored in a run log again and compare every message.

    The scenario is rebuilt from the ``scenario_doc`` metadata (controller and estimator
    overrides already applied); the new log goes to a temporary folder removed afterwards,
    never into ``runs/``. Versions and the aircraft profile of this installation are used:
    where they differ from the log's, the result carries a warning.

    Parameters
    ----------
    path : str or os.PathLike
        The run log.
    log : RunLog, optional
        The log already read from `path`.

    Returns
    -------
    ResimResult
    """
    from autopilot.loop import run_scenario
    from autopilot.profile import load_profile
    from autopilot.scenario import scenario_from_dict

    if log is None:
        log = read_run_log(path, required_topics=(FRAME_TOPIC,))
    if log.damaged and "scenario_doc" not in log.metadata:
        raise LogError(f"run log '{log.path}' is damaged: its run metadata, which holds the "
                       "scenario to fly again, is lost; expected a log with its metadata")
    text = _meta(log, "scenario_doc")
    try:
        doc = json.loads(text)
    except ValueError as err:
        raise LogError(f"run log '{log.path}': scenario_doc metadata is not JSON ({err})") from None
    s = scenario_from_dict(doc, source=log.metadata.get("scenario_source", str(path)),
                           text=log.metadata.get("scenario_text", ""))
    warnings = _version_warnings(log)
    logged_profile = log.attachments.get("profile.toml")
    # The profile's fuzzy.rules file is a separate file: the log keeps its contents, and
    # those rules fly again, whatever the file holds now (or if it is gone).
    logged_rules = log.attachments.get("fuzzy_rules.txt")
    if not isinstance(logged_rules, str):
        logged_rules = None
    current = load_profile(s.aircraft, gains=s.gains or None, fuzzy_rules_text=logged_rules)
    if isinstance(logged_profile, str) and logged_profile != current.text:
        warnings.append(
            f"the aircraft profile {s.aircraft!r} ({current.path}) differs from the "
            f"profile.toml stored in '{log.path}': a difference may come from it"
        )
    if logged_rules is not None and current.fuzzy is not None and current.fuzzy.rules_path:
        try:
            now = Path(current.fuzzy.rules_path).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError):
            now = None
        if now != logged_rules:
            warnings.append(
                f"the fuzzy rules file {current.fuzzy.rules_path} "
                f"{'is gone or unreadable' if now is None else 'differs from the one'} "
                f"stored in '{log.path}' (fuzzy_rules.txt): re-simulated with the stored rules"
            )
    with tempfile.TemporaryDirectory(prefix="autopilot-resim-") as tmp:
        run_scenario(s, log_path=Path(tmp) / "resim.mcap", fuzzy_rules_text=logged_rules)
        again = read_run_log(Path(tmp) / "resim.mcap", required_topics=(FRAME_TOPIC,))
    diff = metadata_difference(log, again) or compare_logs(log, again)
    stop = interrupted_frame(log)
    frames = log.frames if stop is None else min(log.frames, stop)
    return ResimResult(identical=diff is None, difference=diff, frames_compared=frames,
                       topics=tuple(log.topics), warnings=tuple(warnings),
                       interrupted=log_termination(log) if stop is not None else None)


# --------------------------------------------------------------------------- command line


def _warn(text: str) -> None:
    print(f"autopilot: warning: {one_line(text)}", file=sys.stderr)


def _or(value: Any, unknown: str = "?") -> str:
    """A metadata value as shown, or `unknown` where a damaged log lost it."""
    return unknown if value is None else str(value)


def _replay_one(a: argparse.Namespace, plot: OutputFile | None, csv: OutputFile | None) -> int:
    r = replay_log(a.log)
    unmeasured = r.metrics is None and r.frames > 2
    note = r.damage_note() if r.damaged else r.truncation_note() if r.truncated else None
    if note is not None:   # one line for the log, also when it cannot be measured
        _warn(note + ("; its frames cannot be measured (metrics null)" if unmeasured else ""))
    elif unmeasured:
        _warn(f"run log '{r.log}': its {r.frames} frames cannot be measured (metrics null)")
    title = f"{_or(r.scenario)} ({_or(r.controller)}, {_or(r.aircraft)})"
    if plot is not None:
        from autopilot.plot import plot_run
        plot_run(r.data, title=title, path=plot)
    if csv is not None:
        write_csv(csv, r.data)
    if a.json:
        d = r.as_dict()
        d["plot"] = a.plot
        d["csv"] = a.csv
        print(json_text(d))
        return 0
    print(f"{_or(r.scenario, '(scenario unknown)')}: {_or(r.controller)} on {_or(r.aircraft)}, "
          f"estimator {_or(r.estimator)}, seed {_or(r.seed)}")
    print(f"  {r.frames} frames, {r.sim_time_s:.2f} s simulated (replayed from the log in "
          f"{r.wall_time_s:.2f} s); {r.ended}")
    print(f"  log: {r.log}")
    if a.csv:
        print(f"  csv: {a.csv}")
    for line in format_flight_lines(r.envelope, r.warnings, lateral_mode=r.lateral_mode):
        print(line)
    if r.metrics is not None:
        print(format_metrics_table(r.metrics))
    return 0


def _labels(runs: Sequence[ReplayResult]) -> list[str]:
    labels = [r.controller for r in runs]
    if len(set(labels)) < len(labels):
        labels = [Path(r.log).stem for r in runs]
    if len(set(labels)) < len(labels):
        labels = [f"{i + 1}:{lbl}" for i, lbl in enumerate(labels)]
    return labels


def _replay_compare(a: argparse.Namespace, plot: OutputFile | None) -> int:
    runs = [replay_log(p) for p in a.compare]
    for r in runs:
        if r.damaged:
            _warn(r.damage_note())
        elif r.truncated:
            _warn(r.truncation_note())
    labels = _labels(runs)
    if plot is not None:
        from autopilot.plot import plot_compare
        scen = " / ".join(dict.fromkeys(_or(r.scenario) for r in runs))
        plot_compare([r.data for r in runs], labels=labels, path=plot,
                     title=f"{scen}: {' vs '.join(labels)}")
    if a.json:
        out = {"labels": labels, "runs": [{"label": lbl, **r.as_dict()} for lbl, r in zip(labels, runs)],
               "plot": a.plot}
        print(json_text(out))
        return 0
    for lbl, r in zip(labels, runs):
        print(f"{lbl}: {_or(r.scenario)}, {_or(r.controller)} on {_or(r.aircraft)}, seed {_or(r.seed)}, "
              f"{r.frames} frames ({r.sim_time_s:.2f} s), {r.ended}; log {r.log}")
    measured = {lbl: r.metrics for lbl, r in zip(labels, runs) if r.metrics is not None}
    if measured:
        print(format_metrics_table(measured))
    return 0


def _replay_resim(a: argparse.Namespace) -> int:
    log = read_run_log(a.log, required_topics=(FRAME_TOPIC,))
    if log.damaged:
        _warn(f"run log '{a.log}' is damaged: {log.damaged}; comparing the {log.frames} "
              "frames it holds")
    elif log.truncated:
        _warn(f"run log '{a.log}' is truncated: comparing the {log.frames} frames it holds")
    stop = interrupted_frame(log)
    if stop is not None:
        _warn(f"run log '{a.log}' records a run {log_termination(log)} at frame {stop}: "
              f"comparing the {min(stop, log.frames)} frames before the interruption")
    res = resimulate(a.log, log=log)
    for w in res.warnings:
        _warn(w)
    if a.json:
        print(json_text(res.as_dict()))
    elif res.identical:
        upto = (f" (up to the interruption: the run was {res.interrupted})"
                if res.interrupted else "")
        print(f"identical: {res.frames_compared} frames of {', '.join(res.topics)} and "
              f"{EVENTS_TOPIC} re-simulated bit for bit{upto}")
    else:
        print(res.difference.describe())
    return 0 if res.identical else 1


def cmd_replay(a: argparse.Namespace) -> int:
    from autopilot.outputs import check_outputs

    check_outputs({"--plot": a.plot, "--csv": a.csv},
                  inputs=[a.log, *(a.compare or ())])
    if a.compare:
        if a.log is not None:
            raise ConfigError("replay: give one log, or two after --compare, not both")
        if a.resim or a.csv:
            raise ConfigError("replay --compare: --resim and --csv take one log, not two")
    elif a.log is None:
        raise ConfigError("replay: expected a run log (RUN.mcap) or --compare A.mcap B.mcap")
    elif a.resim:
        if a.plot or a.csv:
            raise ConfigError("replay --resim: checks the log only; run --plot/--csv without it")
        return _replay_resim(a)
    with contextlib.ExitStack() as held:   # reserved before the log is read (OutputFile)
        plot = held.enter_context(OutputFile("--plot", a.plot)) if a.plot else None
        csv = held.enter_context(OutputFile("--csv", a.csv)) if a.csv else None
        return _replay_compare(a, plot) if a.compare else _replay_one(a, plot, csv)


