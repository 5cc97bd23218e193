"""Reading a run log back into arrays, also from a writer that was killed mid-run."""

from __future__ import annotations

import io
import json
import math
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from mcap.exceptions import EndOfFile, McapError, RecordLengthLimitExceeded
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
    Statistics,
)
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.well_known import MessageEncoding, SchemaEncoding

from autopilot.errors import LogError
from autopilot.log import EVENTS_TOPIC, LOG_FORMAT_VERSION, MAGIC, METADATA_NAME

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
        Our log layout version (`autopilot.log.LOG_FORMAT_VERSION` of the writer).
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
    """Schemas, channels and per-channel message parts, in file order."""

    def __init__(self) -> None:
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.data: dict[int, list[bytes]] = {}
        self.times: dict[int, list[int]] = {}
        self.sequences: dict[int, list[int]] = {}

    def add(self, record: Any) -> None:
        if isinstance(record, Message):
            cid = record.channel_id
            if cid not in self.channels:
                raise LogError(f"a message refers to channel {cid}, which is never defined")
            self.data[cid].append(record.data)
            self.times[cid].append(record.log_time)
            self.sequences[cid].append(record.sequence)
        elif isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            if record.id not in self.channels:
                self.data[record.id] = []
                self.times[record.id] = []
                self.sequences[record.id] = []
            self.channels[record.id] = record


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
    data = parts.data[channel.id]
    bad = next((d for d in data if len(d) != size), None)
    if bad is not None:
        raise LogError(
            f"a message on {topic!r} of '{path}' has {len(bad)} bytes; its schema of "
            f"{len(fields)} float64 needs {size}"
        )
    n = len(data)
    raw = np.frombuffer(b"".join(data), dtype=np.uint8).reshape(n, size)
    if n and not (raw[:, :4] == _CDR_LE).all():
        raise LogError(
            f"messages on {topic!r} of '{path}' are not little-endian plain CDR "
            "(encapsulation header 00 01 00 00)"
        )
    values = np.ascontiguousarray(raw[:, 4:]).view("<f8").astype(np.float64)
    t_ns = np.array(parts.times[channel.id], dtype=np.uint64)
    sequence = np.array(parts.sequences[channel.id], dtype=np.uint32)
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
    """The file's bytes, refused in one line unless it at least starts as an MCAP file."""
    if "\x00" in str(path):
        raise LogError(f"run log {str(path)!r}: a path cannot hold a NUL byte")
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        raise LogError(f"run log '{path}' does not exist") from None
    except IsADirectoryError:
        raise LogError(f"run log '{path}' is a directory, not a file") from None
    except OSError as err:
        raise LogError(f"cannot read run log '{path}': {err.strerror}") from None
    if not blob:
        raise LogError(f"run log '{path}' is empty (0 bytes): the writer never started")
    if not blob.startswith(MAGIC[: len(blob)]):
        raise LogError(f"'{path}' is not an MCAP file: it does not start with the MCAP magic")
    if len(blob) <= len(MAGIC):
        raise LogError(f"run log '{path}' ends inside its MCAP header ({len(blob)} bytes)")
    return blob


def _scan(path: Path, blob: bytes):
    """(parts, header, metadata, attachments, statistics, chunks, truncated, damaged): every
    record up to the footer, a torn end or the first damage."""
    parts = _Collector()
    header: Header | None = None
    metadata: dict[str, str] | None = None
    attachments: dict[str, Any] = {}
    statistics: Statistics | None = None
    chunks = 0
    truncated = True
    damaged: str | None = None
    stream = io.BytesIO(blob)
    records = StreamReader(stream, emit_chunks=True).records
    while True:
        # The torn end of a killed writer shows up as EndOfFile or a short struct read:
        # everything before it is whole (a chunk is yielded only once all its bytes are in).
        # Anything else (a record that does not parse, text that is not UTF-8, a length
        # that runs off the end of a file whose footer is intact) is damage: what came
        # before it is kept and the log is marked damaged.
        at = stream.tell()
        try:
            record = next(records)
        except StopIteration:
            break
        except RecordLengthLimitExceeded as err:
            if metadata is None:
                raise LogError(f"'{path}' is not a valid MCAP file: {err}") from None
            damaged = f"a record at byte {at} does not parse ({err})"
            break
        except (McapError, struct.error, UnicodeDecodeError, ValueError) as err:
            torn = isinstance(err, (EndOfFile, struct.error)) and not blob.endswith(MAGIC)
            if not torn:
                damaged = f"a record at byte {at} does not parse ({' '.join(str(err).split())})"
            break
        if isinstance(record, Chunk):
            try:
                inner = list(breakup_chunk(record, validate_crc=True))
            except Exception as err:  # CRC, zstd or lz4: a whole chunk that is damaged
                if chunks == 0:
                    raise LogError(
                        f"run log '{path}' is corrupt: chunk {chunks + 1} cannot be read ({err})"
                    ) from None
                damaged = f"chunk {chunks + 1} (at byte {at}) cannot be read ({err})"
                break
            for r in inner:
                parts.add(r)
            chunks += 1
        elif isinstance(record, (Message, Schema, Channel)):
            parts.add(record)
        elif isinstance(record, Header):
            header = record
        elif isinstance(record, Metadata):
            if record.name == METADATA_NAME and metadata is None:
                metadata = dict(record.metadata)
        elif isinstance(record, Attachment):
            try:
                attachments[record.name] = _decode_attachment(record)
            except UnicodeDecodeError:
                damaged = f"attachment {record.name!r} is not UTF-8 text"
        elif isinstance(record, Statistics):
            statistics = record
        elif isinstance(record, Footer):
            truncated = False
    return parts, header, metadata, attachments, statistics, chunks, truncated, damaged


def _check_run_metadata(path: Path, blob: bytes, header: Header | None,
                        metadata: dict[str, str] | None, *, truncated: bool,
                        damaged: str | None) -> str:
    """The log format version, once the header and the run metadata are known good."""
    if header is None or (metadata is None and damaged):
        raise LogError(f"run log '{path}' is damaged before its run metadata: {damaged}"
                       if damaged else
                       f"run log '{path}' is truncated before its MCAP header record")
    if metadata is None and truncated:
        raise LogError(
            f"run log '{path}' is truncated after {len(blob)} bytes, before its run "
            "metadata: the writer stopped as it started"
        )
    if metadata is None or "log_format_version" not in metadata:
        raise LogError(
            f"'{path}' is an MCAP file but not an autopilot run log: it has no "
            f"'{METADATA_NAME}' metadata record (written by {header.library!r})"
        )
    version = metadata["log_format_version"]
    if version != LOG_FORMAT_VERSION:
        raise LogError(
            f"run log '{path}' has log format version {version!r}; this reader reads "
            f"version {LOG_FORMAT_VERSION!r}"
        )
    return version


def _topics_and_events(path: Path, parts: _Collector) -> tuple[dict[str, TopicData], list[LogEvent]]:
    """The CDR topics, decoded, and the JSON events in time order."""
    topics: dict[str, TopicData] = {}
    events: list[LogEvent] = []
    for cid, channel in parts.channels.items():
        if channel.topic == EVENTS_TOPIC and channel.message_encoding == MessageEncoding.JSON:
            for t_ns, data in sorted(zip(parts.times[cid], parts.data[cid]),
                                     key=lambda p: p[0]):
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


def _check_statistics(path: Path, parts: _Collector, statistics: Statistics | None) -> None:
    """A finished log's message counts agree with what its chunks hold."""
    if statistics is not None:
        for cid, count in statistics.channel_message_counts.items():
            found = len(parts.data.get(cid, ()))
            if found != count:
                topic = parts.channels[cid].topic if cid in parts.channels else f"#{cid}"
                raise LogError(
                    f"run log '{path}' is corrupt: its statistics count {count} messages "
                    f"on {topic!r} but its chunks hold {found}"
                )


def read_run_log(path: str | Path, *, required_topics: Iterable[str] = ()) -> RunLog:
    """Read a run log written by `autopilot.log.RunLogWriter`.

    A file without its footer (the writer was killed) is read up to its last complete
    chunk and returned with ``truncated=True``; one killed before its first chunk gives
    ``frames == 0`` with its metadata and attachments.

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
        With one line: the file does not exist, is empty, is not MCAP, is corrupt, is an
        MCAP file from another tool, has another log format version, or lacks a required
        topic.
    """
    path = Path(path)
    if isinstance(required_topics, str):
        required_topics = [required_topics]
    blob = _read_blob(path)
    parts, header, metadata, attachments, statistics, chunks, truncated, damaged = \
        _scan(path, blob)
    version = _check_run_metadata(path, blob, header, metadata, truncated=truncated,
                                  damaged=damaged)
    topics, events = _topics_and_events(path, parts)
    if not truncated:
        _check_statistics(path, parts, statistics)

    missing = [t for t in required_topics if t not in topics]
    if missing:
        raise LogError(
            f"run log '{path}' has no topic {missing[0]!r}; it has {list(topics)}"
        )
    frame_topic = metadata.get("frame_topic", next(iter(topics), ""))
    times = [max(t) for t in parts.times.values() if t]
    rate_hz, clock = time_base(metadata.get("rate_hz"), topics.get(frame_topic))
    if clock is not None:
        damaged = clock if damaged is None else f"{damaged}; {clock}"
    return RunLog(
        path=path,
        format_version=version,
        library=header.library,
        frame_topic=frame_topic,
        topics=MappingProxyType(topics),
        metadata=MappingProxyType(metadata),
        attachments=MappingProxyType(attachments),
        events=tuple(events),
        truncated=truncated,
        frames=len(topics[frame_topic]) if frame_topic in topics else 0,
        chunks=chunks,
        last_t_s=max(times) / 1e9 if times else None,
        rate_hz=rate_hz,
        damaged=damaged,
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
