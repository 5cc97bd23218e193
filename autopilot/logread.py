"""Reading a run log back into arrays, also from a writer that was killed mid-run."""

from __future__ import annotations

import io
import json
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from mcap.exceptions import McapError, RecordLengthLimitExceeded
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

__all__ = ["TopicData", "LogEvent", "RunLog", "read_run_log", "parse_ros2msg_fields"]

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
    fields = parse_ros2msg_fields(schema.data.decode("utf-8"), topic=topic)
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

    parts = _Collector()
    header: Header | None = None
    metadata: dict[str, str] | None = None
    attachments: dict[str, Any] = {}
    statistics: Statistics | None = None
    chunks = 0
    truncated = True
    records = StreamReader(io.BytesIO(blob), emit_chunks=True).records
    while True:
        # The torn end of a killed writer shows up as EndOfFile or a short struct read:
        # everything before it is whole (a chunk is yielded only once all its bytes are in).
        try:
            record = next(records)
        except StopIteration:
            break
        except RecordLengthLimitExceeded as err:
            raise LogError(f"'{path}' is not a valid MCAP file: {err}") from None
        except (McapError, struct.error):
            break
        if isinstance(record, Chunk):
            try:
                inner = breakup_chunk(record, validate_crc=True)
            except Exception as err:  # CRC, zstd or lz4: a whole chunk that is damaged
                raise LogError(
                    f"run log '{path}' is corrupt: chunk {chunks + 1} cannot be read ({err})"
                ) from None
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
            attachments[record.name] = _decode_attachment(record)
        elif isinstance(record, Statistics):
            statistics = record
        elif isinstance(record, Footer):
            truncated = False
    if header is None:
        raise LogError(f"run log '{path}' is truncated before its MCAP header record")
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

    if statistics is not None and not truncated:
        for cid, count in statistics.channel_message_counts.items():
            found = len(parts.data.get(cid, ()))
            if found != count:
                topic = parts.channels[cid].topic if cid in parts.channels else f"#{cid}"
                raise LogError(
                    f"run log '{path}' is corrupt: its statistics count {count} messages "
                    f"on {topic!r} but its chunks hold {found}"
                )

    missing = [t for t in required_topics if t not in topics]
    if missing:
        raise LogError(
            f"run log '{path}' has no topic {missing[0]!r}; it has {list(topics)}"
        )
    frame_topic = metadata.get("frame_topic", next(iter(topics), ""))
    times = [max(t) for t in parts.times.values() if t]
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
    )
