"""Reading a run log back into arrays, also from a writer that was killed mid-run or a
file that was damaged since (the recovery is `autopilot.log.scan`)."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from mcap.records import Attachment, Channel, Schema
from mcap.well_known import MessageEncoding, SchemaEncoding

from autopilot.errors import LogError
from autopilot.files import NotARegularFile, read_file
from autopilot.log.writer import EVENTS_TOPIC, LOG_FORMAT_VERSION, MAGIC, METADATA_NAME
from autopilot.log.scan import MessageBlock, Scanned, scan_log

__all__ = ["TopicData", "LogEvent", "RunLog", "read_run_log", "parse_ros2msg_fields", "time_base",
           "frame_clock_ns"]

_CDR_LE = np.array([0x00, 0x01, 0x00, 0x00], dtype=np.uint8)
_TEXT_TYPES = ("application/toml", "text/")


@dataclass(frozen=True)
class TopicData:
    """All messages of one topic, in log-time order; arrays are read-only.

    Attributes
    ----------
    topic : str
    fields : tuple of str
        Column names of `values`, in schema order.
    t_ns : (n,) ndarray of uint64
        Log time (simulated), nanoseconds, exact.
    t_s : (n,) ndarray of float64
        The same in seconds.
    sequence : (n,) ndarray of uint32
        Frame number the message belongs to (1 for the first frame).
    values : (n, len(fields)) ndarray of float64
    """

    topic: str
    fields: tuple[str, ...]
    t_ns: np.ndarray = field(repr=False)
    t_s: np.ndarray = field(repr=False)
    sequence: np.ndarray = field(repr=False)
    values: np.ndarray = field(repr=False)

    def __len__(self) -> int:
        return len(self.t_ns)

    def __getitem__(self, name: str) -> np.ndarray:
        """One column, ``(n,)``: a field name, or ``"t_s"``."""
        if name == "t_s":
            return self.t_s
        try:
            return self.values[:, self.fields.index(name)]
        except ValueError:
            raise LogError(
                f"topic {self.topic!r} has no field {name!r}; its fields are {list(self.fields)}"
            ) from None


@dataclass(frozen=True)
class LogEvent:
    """One message of the events topic."""

    t_s: float
    kind: str
    detail: str


@dataclass(frozen=True)
class RunLog:
    """What a run log holds, and how far a truncated one reaches.

    Attributes
    ----------
    path : Path
    format_version : str
        Our log layout version (`autopilot.log.writer.LOG_FORMAT_VERSION` of the writer).
    library : str
        The MCAP header's library string.
    frame_topic : str
        The topic that opens each frame; `frames` counts its messages.
    topics : Mapping[str, TopicData]
        Every CDR topic, in channel order (empty topics included).
    metadata : Mapping[str, str]
        The run metadata record (scenario, seed, versions, ...).
    attachments : Mapping[str, Any]
        Name -> JSON-decoded value for JSON, str for text and TOML, bytes otherwise.
    events : tuple of LogEvent
        In log-time order.
    truncated : bool
        True when the file has no footer (writer killed, disk full, copy cut short):
        everything up to the last complete chunk is here.
    frames : int
        Frame-topic messages recovered.
    chunks : int
        Complete chunks read.
    last_t_s : float or None
        Latest log time of any message recovered, s; None when there is none.
    """

    path: Path
    format_version: str
    library: str
    frame_topic: str
    topics: Mapping[str, TopicData]
    metadata: Mapping[str, str]
    attachments: Mapping[str, Any]
    events: tuple[LogEvent, ...]
    truncated: bool
    frames: int
    chunks: int
    last_t_s: float | None
    rate_hz: float | None = None
    """The frame rate, Hz: the metadata's ``rate_hz`` checked against the frame topic's log
    times (integer ns in every message); from the times when the two disagree."""
    damaged: str | None = None
    """Why the log is damaged (a chunk or record that does not read, a time base that
    disagrees with the metadata), or None; what came before the damage is here."""
    frames_written: int | None = None
    """Frames the writer wrote, from the summary's statistics; None without a summary (a log
    cut short) or one that fails its CRC. Above `frames` when frames were lost."""
    frames_lost: bool = False
    """True when frames the writer wrote may be missing: the log is cut short, or a damaged
    chunk ended the frames early (compare `frames` with `frames_written`)."""

    def __getitem__(self, topic: str) -> TopicData:
        try:
            return self.topics[topic]
        except KeyError:
            raise LogError(
                f"run log '{self.path}' has no topic {topic!r}; it has {list(self.topics)}"
            ) from None


def parse_ros2msg_fields(text: str, *, topic: str = "?") -> tuple[str, ...]:
    """Field names of a ros2msg schema made of ``float64 name`` lines only.

    Comments (``#``) and blank lines are skipped; any other type raises `LogError`.
    """
    fields = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2 or parts[0] != "float64":
            raise LogError(
                f"schema of topic {topic!r} has the line {line!r}; "
                "expected only 'float64 <name>' fields"
            )
        fields.append(parts[1])
    return tuple(fields)


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _decode_attachment(attachment: Attachment) -> Any:
    media_type = attachment.media_type
    if media_type == "application/json":
        try:
            return json.loads(attachment.data)
        except ValueError:
            raise LogError(
                f"attachment {attachment.name!r} says application/json but is not JSON"
            ) from None
    if media_type.startswith(_TEXT_TYPES):
        return attachment.data.decode("utf-8")
    return bytes(attachment.data)


class _Collector:
    """Schemas, channels and per-channel messages, in file order: a channel's messages are
    its parts of the chunks' `MessageBlock`s (the block, and the rows that are its)."""

    def __init__(self) -> None:
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.parts: dict[int, list[tuple[MessageBlock, np.ndarray]]] = {}

    def add(self, record: Any) -> None:
        if isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            self.parts.setdefault(record.id, [])
            self.channels[record.id] = record

    def add_block(self, block: MessageBlock, orphans: dict[int, int]) -> None:
        """A chunk's messages, each to its channel; those of a channel never defined are
        counted in ``orphans`` (in the order they are met)."""
        ids, first = np.unique(block.channel, return_index=True)
        for cid in ids[np.argsort(first, kind="stable")].tolist():
            rows = np.flatnonzero(block.channel == cid)
            if cid in self.channels:
                self.parts[cid].append((block, rows))
            else:
                orphans[cid] = orphans.get(cid, 0) + len(rows)

    def count(self, cid: int) -> int:
        return sum(len(rows) for _, rows in self.parts.get(cid, ()))

    def last_time(self, cid: int) -> int | None:
        """The channel's latest log time (ns), None without messages."""
        return max((int(b.log_time[rows].max()) for b, rows in self.parts[cid] if len(rows)),
                   default=None)

    def column(self, cid: int, name: str, dtype) -> np.ndarray:
        """A per-message array of the channel's messages (a `MessageBlock` field), in file order."""
        return np.concatenate([getattr(b, name)[rows] for b, rows in self.parts[cid]]
                              or [np.zeros(0, dtype)]).astype(dtype, copy=False)

    def payloads(self, cid: int) -> list[bytes]:
        """The channel's message payloads, in file order (for the few JSON events)."""
        return [b.payload(i) for b, rows in self.parts[cid] for i in rows.tolist()]

    def values(self, cid: int, size: int) -> np.ndarray | None:
        """The channel's CDR payloads of ``size`` bytes each (the caller has checked) as an
        (n, (size - 4) / 8) float64 array, gathered a chunk at a time into one array; None
        when a payload's encapsulation header is not little-endian plain CDR."""
        n = self.count(cid)
        out = np.empty((n, size - 4), np.uint8)
        at = 0
        for b, rows in self.parts[cid]:
            raw = np.frombuffer(b.data, np.uint8)[b.start[rows][:, None] + np.arange(size)]
            if not (raw[:, :4] == _CDR_LE).all():
                return None
            out[at:at + len(rows)] = raw[:, 4:]
            at += len(rows)
        return out.view("<f8").astype(np.float64, copy=False)


def _topic_data(path: Path, channel: Channel, schema: Schema | None, parts: _Collector
                ) -> TopicData:
    topic = channel.topic
    if schema is None or schema.encoding != SchemaEncoding.ROS2:
        raise LogError(f"topic {topic!r} of '{path}' has no ros2msg schema")
    try:
        text = schema.data.decode("utf-8")
    except UnicodeDecodeError:
        raise LogError(f"run log '{path}' is damaged: the schema of topic {topic!r} is not "
                       "UTF-8 text") from None
    fields = parse_ros2msg_fields(text, topic=topic)
    size = 4 + 8 * len(fields)
    sizes = parts.column(channel.id, "size", np.int64)
    bad = np.flatnonzero(sizes != size)
    if len(bad):
        raise LogError(
            f"a message on {topic!r} of '{path}' has {int(sizes[bad[0]])} bytes; its schema of "
            f"{len(fields)} float64 needs {size}"
        )
    n = len(sizes)
    values = parts.values(channel.id, size)
    if values is None:
        raise LogError(
            f"messages on {topic!r} of '{path}' are not little-endian plain CDR "
            "(encapsulation header 00 01 00 00)"
        )
    t_ns = parts.column(channel.id, "log_time", np.uint64)
    sequence = parts.column(channel.id, "sequence", np.uint32)
    if n > 1 and (np.diff(t_ns.astype(np.int64)) < 0).any():
        order = np.argsort(t_ns, kind="stable")
        t_ns, sequence, values = t_ns[order], sequence[order], values[order]
    return TopicData(
        topic=topic,
        fields=fields,
        t_ns=_readonly(t_ns),
        t_s=_readonly(t_ns / 1e9),
        sequence=_readonly(sequence),
        values=_readonly(values.reshape(n, len(fields))),
    )


def _read_blob(path: Path) -> bytes:
    """The file's bytes, refused in one line unless it is an MCAP file (its magic, or a
    damaged magic before an autopilot header record)."""
    if "\x00" in str(path):
        raise LogError(f"run log {str(path)!r}: a path cannot hold a NUL byte")
    try:
        blob = read_file(path)
    except FileNotFoundError:
        raise LogError(f"run log '{path}' does not exist") from None
    except IsADirectoryError:
        raise LogError(f"run log '{path}' is a directory, not a file") from None
    except NotARegularFile as exc:
        raise LogError(f"run log '{path}' {exc.strerror}; expected an MCAP file") from None
    except OSError as err:
        raise LogError(f"cannot read run log '{path}': {err.strerror}") from None
    if not blob:
        raise LogError(f"run log '{path}' is empty (0 bytes): the writer never started")
    ours = blob[len(MAGIC):len(MAGIC) + 1] == b"\x01" and b"autopilot " in blob[8:80]
    if not blob.startswith(MAGIC[: len(blob)]) and not ours:
        raise LogError(f"'{path}' is not an MCAP file: it does not start with the MCAP magic")
    if len(blob) <= len(MAGIC):
        raise LogError(f"run log '{path}' ends inside its MCAP header ({len(blob)} bytes)")
    return blob


def _format_version(path: Path, blob: bytes, scanned: Scanned) -> str:
    """The log format version, once the file is known to be a run log; else one line.

    Without its run metadata a file is still a run log when its header says so
    (``autopilot <version> run log <format>``) and something was lost to damage; one cut
    before its metadata holds nothing of the run and is refused.
    """
    header, metadata = scanned.header, scanned.metadata
    if metadata is not None:
        version = metadata.get("log_format_version")
        if version is None:
            raise LogError(
                f"'{path}' is an MCAP file but not an autopilot run log: its "
                f"'{METADATA_NAME}' metadata has no log_format_version")
    else:
        words = header.library.split() if header is not None else []
        ours = words[:1] == ["autopilot"] and words[-3:-1] == ["run", "log"]
        damaged = bool(scanned.problems)
        if scanned.truncated and not damaged:
            where = "its MCAP header record" if header is None else "its run metadata"
            raise LogError(f"run log '{path}' is truncated after {len(blob)} bytes, before "
                           f"{where}: the writer stopped as it started")
        if header is not None and not ours:
            raise LogError(
                f"'{path}' is an MCAP file but not an autopilot run log: it has no "
                f"'{METADATA_NAME}' metadata record (written by {header.library!r})")
        if not ours:
            raise LogError(f"run log '{path}' is damaged before its run metadata: "
                           f"{scanned.problems[0] if damaged else 'no header record'}")
        version = words[-1]
    if version != LOG_FORMAT_VERSION and not scanned.metadata_damaged:
        raise LogError(
            f"run log '{path}' has log format version {version!r}; this reader reads "
            f"version {LOG_FORMAT_VERSION!r}"
        )
    return LOG_FORMAT_VERSION if scanned.metadata_damaged else version


def _collect(path: Path, scanned: Scanned) -> tuple[_Collector, dict[str, Any]]:
    """(the messages by channel, the attachments decoded); problems go to `scanned`."""
    parts = _Collector()
    for record in (*scanned.schemas.values(), *scanned.channels.values()):
        parts.add(record)
    orphans: dict[int, int] = {}
    for block in scanned.blocks:
        parts.add_block(block, orphans)
    for cid, n in orphans.items():
        scanned.problems.append(f"{n} messages on channel {cid}, whose channel record is lost, "
                                "are not read")
    attachments: dict[str, Any] = {}
    for a in scanned.attachments:
        try:
            attachments[a.name] = _decode_attachment(a)
        except UnicodeDecodeError:
            scanned.problems.append(f"attachment {a.name!r} is not UTF-8 text")
    return parts, attachments


def _topics_and_events(path: Path, parts: _Collector) -> tuple[dict[str, TopicData], list[LogEvent]]:
    """The CDR topics, decoded, and the JSON events in time order."""
    topics: dict[str, TopicData] = {}
    events: list[LogEvent] = []
    for cid, channel in parts.channels.items():
        if channel.topic == EVENTS_TOPIC and channel.message_encoding == MessageEncoding.JSON:
            for t_ns, data in sorted(zip(parts.column(cid, "log_time", np.uint64).tolist(),
                                         parts.payloads(cid)), key=lambda p: p[0]):
                try:
                    e = json.loads(data)
                    events.append(LogEvent(t_s=float(e["t_s"]), kind=str(e["kind"]),
                                           detail=str(e.get("detail", ""))))
                except (ValueError, KeyError, TypeError):
                    raise LogError(
                        f"an event at t = {t_ns / 1e9} s of '{path}' is not "
                        "JSON {t_s, kind, detail}"
                    ) from None
        elif channel.message_encoding == MessageEncoding.CDR:
            topics[channel.topic] = _topic_data(
                path, channel, parts.schemas.get(channel.schema_id), parts
            )
    return topics, events


def _check_statistics(parts: _Collector, scanned: Scanned) -> None:
    """A finished log's message counts agree with what its chunks hold; else a problem."""
    statistics = scanned.summary.statistics if scanned.summary is not None else None
    if statistics is None or scanned.problems or scanned.truncated:
        return
    for cid, count in statistics.channel_message_counts.items():
        found = parts.count(cid)
        if found != count:
            topic = parts.channels[cid].topic if cid in parts.channels else f"#{cid}"
            scanned.problems.append(f"its statistics count {count} messages on {topic!r} but "
                                    f"its chunks hold {found}")
            return


def _frames_written(scanned: Scanned, frame_topic: str) -> int | None:
    """The frame count the summary gives (what the writer wrote), or None without one."""
    summary = scanned.summary
    if summary is None or summary.statistics is None:
        return None
    cid = next((c.id for c in summary.channels.values() if c.topic == frame_topic), None)
    return summary.statistics.channel_message_counts.get(cid) if cid is not None else None


def _damage_text(problems: list[str]) -> str | None:
    """The problems on one line: the first two, and how many more."""
    if not problems:
        return None
    more = f"; and {len(problems) - 2} more" if len(problems) > 2 else ""
    return "; ".join(problems[:2]) + more


def read_run_log(path: str | Path, *, required_topics: Iterable[str] = ()) -> RunLog:
    """Read a run log written by `autopilot.log.writer.RunLogWriter`, whole, cut short or damaged.

    A file without its footer (the writer was killed) is read up to its last complete
    chunk and returned with ``truncated=True``; one killed before its first chunk gives
    ``frames == 0`` with its metadata and attachments. A damaged file (`autopilot.log.scan`)
    gives what can be recovered, with ``damaged`` saying what is wrong: the metadata and the
    attachments, which precede the chunks, and the frames up to the first one lost, also
    none. What is returned is what was written, or ``damaged`` says otherwise.

    Parameters
    ----------
    path : str or Path
    required_topics : iterable of str
        Topics the caller needs; a log without one of them raises `LogError`.

    Returns
    -------
    RunLog

    Raises
    ------
    LogError
        With one line: the file does not exist, is empty, is not MCAP, is an MCAP file from
        another tool, has another log format version, is cut or damaged before anything of
        the run (its run metadata), or lacks a required topic.
    """
    path = Path(path)
    if isinstance(required_topics, str):
        required_topics = [required_topics]
    blob = _read_blob(path)
    scanned = scan_log(blob)
    version = _format_version(path, blob, scanned)
    del blob    # what the frames need is in the scan's blocks: the file's bytes go at once
    metadata = scanned.metadata
    if metadata is None:
        metadata = {}
        scanned.problems.append("its run metadata is lost: scenario, seed and controller are "
                                "unknown (the scenario text may be in the scenario.toml "
                                "attachment)")
    parts, attachments = _collect(path, scanned)
    topics, events = _topics_and_events(path, parts)
    _check_statistics(parts, scanned)

    missing = [t for t in required_topics if t not in topics]
    if missing:
        raise LogError(
            f"run log '{path}' has no topic {missing[0]!r}; it has {list(topics)}"
            + (f" ({_damage_text(scanned.problems)})" if scanned.problems else "")
        )
    frame_topic = metadata.get("frame_topic", next(iter(topics), ""))
    if frame_topic not in topics and scanned.metadata_damaged and topics:
        frame_topic = next(iter(topics))   # the writer's first topic is the frame topic
    times = [t for t in map(parts.last_time, parts.parts) if t is not None]
    rate_hz, clock = time_base(metadata.get("rate_hz"), topics.get(frame_topic))
    if clock is not None and scanned.metadata is not None:   # lost metadata is said already
        scanned.problems.append(clock)
    frames = len(topics[frame_topic]) if frame_topic in topics else 0
    written = _frames_written(scanned, frame_topic)
    return RunLog(
        path=path,
        format_version=version,
        library=scanned.header.library if scanned.header is not None else "",
        frame_topic=frame_topic,
        topics=MappingProxyType(topics),
        metadata=MappingProxyType(metadata),
        attachments=MappingProxyType(attachments),
        events=tuple(events),
        truncated=scanned.truncated,
        frames=frames,
        chunks=scanned.chunks,
        last_t_s=max(times) / 1e9 if times else None,
        rate_hz=rate_hz,
        damaged=_damage_text(scanned.problems),
        frames_written=written,
        frames_lost=(scanned.truncated or scanned.chunks_lost > 0
                     or (written is not None and written != frames)),
    )


def frame_clock_ns(rate_hz: float, n: int) -> np.ndarray:
    """The log times the closed loop writes: ``int(round(k * 1e9 / rate_hz))``, k < n, as uint64.

    The same float operations as `autopilot.loop` (and round half to even), vectorised.
    """
    return np.round(np.arange(n, dtype=np.float64) * 1e9 / rate_hz).astype(np.uint64)


def time_base(rate_text: str | None, frame: TopicData | None) -> tuple[float | None, str | None]:
    """(rate_hz, problem) of a log: the metadata rate, checked against the frame times.

    Every frame message carries its own integer-ns log time, so one flipped bit in the
    metadata's ``rate_hz`` cannot rescale the run silently: when most frame times are off the
    metadata's clock, the rate is taken from the times and the problem is returned; when a
    few are off, the metadata rate is kept and the first odd message is the problem.
    """
    try:
        rate = float(rate_text) if rate_text is not None else math.nan
    except ValueError:
        rate = math.nan
    meta_ok = math.isfinite(rate) and rate > 0
    t = frame.t_ns if frame is not None else np.zeros(0, dtype=np.uint64)
    n = len(t)
    if n < 2:
        return (rate, None) if meta_ok else (
            None, f"metadata rate_hz = {rate_text!r} is not a positive rate in Hz")
    bad = None
    if meta_ok:
        bad = t != frame_clock_ns(rate, n)
        if not bad.any():
            return rate, None
        if bad.mean() < 0.5:
            i = int(np.flatnonzero(bad)[0])
            return rate, (f"message {i} of {frame.topic!r} has log time {int(t[i])} ns; the "
                          f"frame clock of rate_hz {rate_text} gives "
                          f"{int(frame_clock_ns(rate, i + 1)[i])} ns")
    span = int(t[-1]) - int(t[0])
    if span <= 0:
        return (rate if meta_ok else None), f"the {frame.topic!r} log times do not advance"
    measured = 1e9 * (n - 1) / span
    for digits in (6, 9, 12, 17):   # the rate the run was given, as written in a scenario
        candidate = float(f"{measured:.{digits}g}")
        if np.array_equal(t, frame_clock_ns(candidate, n)):
            measured = candidate
            break
    return measured, (f"metadata rate_hz = {rate_text!r} does not match the {frame.topic!r} log "
                      f"times, which give {measured:.9g} Hz: the time base is taken from the times")
