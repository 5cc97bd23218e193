"""The MCAP run log writer: every frame of a closed-loop run as CDR messages, crash-safe."""

from __future__ import annotations

import _signal
import array
import enum
import functools
import errno
import fcntl
import json
import os
import re
import signal
import stat
import struct
import sys
import zlib
from collections.abc import Mapping, Sequence
from importlib import metadata as _dist
from pathlib import Path
from types import MappingProxyType
from typing import Any, NamedTuple

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    AttachmentIndex,
    Channel,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.well_known import MessageEncoding, SchemaEncoding

from autopilot import __version__
from autopilot.errors import STOP_SIGNALS, LogError
from autopilot.log.pack import (CHUNK_HEAD, INDEX_HEAD, L_HI, L_LO, W_COPIED, W_DONE, W_ERR,
                                W_FD, W_FRAME_BYTES, W_LOGGED, W_ON, W_PER_CHUNK, W_SLOTS,
                                chunk_bytes, native_io, pack_topic, times_in_order,
                                write_chunk)

__all__ = [
    "LOG_FORMAT_VERSION",
    "METADATA_NAME",
    "EVENTS_TOPIC",
    "SCHEMA_PACKAGE",
    "RESERVED_METADATA_KEYS",
    "DEFAULT_CHUNK_SIZE_BYTES",
    "METADATA_CRC_KEY",
    "metadata_crc32",
    "MAGIC",
    "Compression",
    "RunLogWriter",
    "ros2msg_schema",
    "schema_name",
]

LOG_FORMAT_VERSION = "1"
"""Version of the layout below (topics, schemas, metadata keys); the reader checks it."""

METADATA_NAME = "autopilot"
"""Name of the one MCAP Metadata record that marks a file as our run log."""

EVENTS_TOPIC = "/events"
"""Rare, JSON-encoded messages: termination reason, saturation start and end, steps."""

SCHEMA_PACKAGE = "autopilot_msgs"
"""ROS 2 package name in the ros2msg schema names (``autopilot_msgs/msg/Frame``)."""

RESERVED_METADATA_KEYS = (
    "log_format_version",
    "autopilot_version",
    "jsbsim_version",
    "mcap_version",
    "frame_topic",
    "metadata_crc32",
)
"""Keys the writer fills in itself; a caller's metadata may not use them."""

METADATA_CRC_KEY = "metadata_crc32"
"""The metadata key holding `metadata_crc32` of the other keys (MCAP gives Metadata no CRC)."""

DEFAULT_CHUNK_SIZE_BYTES = 16 * 1024
"""A chunk closes at the first frame that starts past this size.

A message of n doubles takes 35 + 8 n bytes. With the closed loop's 32-double /frame alone
(291 bytes a frame) a chunk is 57 frames, 0.475 s at 120 Hz; with the estimator's 4-double
/measurement and 12-double /estimate as well (489 bytes) it is 34 frames, 0.28 s. A SIGKILL
loses at most the chunk in progress, that is at most ceil(chunk_size_bytes / frame bytes)
frames. 16 KiB costs about 0.2 us a frame more than 32 KiB (tools/bench_log.py).
"""

MAGIC = b"\x89MCAP0\r\n"
"""The 8 bytes an MCAP file starts and ends with."""

# CDR encapsulation header: representation id CDR_LE (0x0001, big-endian on the wire),
# then two option bytes. Float64 alignment counts from the byte after this header, so a
# message of float64 fields only has no padding at all.
_CDR_LE = b"\x00\x01\x00\x00"
_MESSAGE_FIXED = 2 + 4 + 8 + 8  # channel_id, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<BQQQQII")  # opcode, length, start, end, size, crc, len(c)
_U64 = struct.Struct("<Q")
_INDEX_HEAD = struct.Struct("<BQHI")     # opcode, length, channel id, byte length of the pairs
_EVENT_HEAD = struct.Struct("<BQHIQQ")

_TOPIC_RE = re.compile(r"^/[a-z][a-z0-9_]*(/[a-z][a-z0-9_]*)*$")
# ROS 2 field names: lower case, start with a letter, single underscores between words.
_FIELD_RE = re.compile(r"^[a-z][a-z0-9]*(_[a-z0-9]+)*$")

_EVENT_SCHEMA = json.dumps(
    {
        "title": "autopilot event",
        "type": "object",
        "properties": {
            "t_s": {"type": "number", "description": "simulated time, s"},
            "kind": {"type": "string"},
            "detail": {"type": "string"},
        },
        "required": ["t_s", "kind", "detail"],
    },
    separators=(",", ":"),
).encode()

_MEDIA_TYPES = {
    ".json": "application/json",
    ".toml": "application/toml",
    ".txt": "text/plain",
    ".msg": "text/plain",
    ".csv": "text/csv",
}



class Compression(enum.Enum):
    """Chunk compression; the value is the MCAP compression string.

    Float64 state data barely compresses. Measured with `autopilot.bench.measure_frame_cost`
    (47 doubles a frame, 32 KiB chunks): LZ4 saves ~14 % of the bytes for ~+0.45 us a frame, ZSTD
    (level 1) ~20 % for ~+1 us, against ~2.3 us a frame uncompressed. NONE is the
    default; ZSTD is the choice where disk matters more than time.
    """

    NONE = ""
    LZ4 = "lz4"
    ZSTD = "zstd"


def schema_name(topic: str) -> str:
    """ros2msg schema name of a topic: ``/frame`` -> ``autopilot_msgs/msg/Frame``."""
    words = re.split(r"[/_]", topic.strip("/"))
    return f"{SCHEMA_PACKAGE}/msg/" + "".join(w.capitalize() for w in words if w)


def ros2msg_schema(fields: Sequence[str]) -> str:
    """ros2msg text of a message made of float64 fields, one per line, in order."""
    return "".join(f"float64 {f}\n" for f in fields)


@functools.lru_cache(maxsize=None)
def _dist_version(name: str) -> str:
    """An installed distribution's version (once a process: importlib.metadata reads the
    installed files, 0.5 ms a call)."""
    try:
        return _dist.version(name)
    except _dist.PackageNotFoundError:
        return "unknown"


def _check_topics(topics: Mapping[str, Sequence[str]]) -> list[tuple[str, tuple[str, ...]]]:
    if not isinstance(topics, Mapping) or not topics:
        raise LogError(
            f"topics must be a non-empty mapping of topic name to field names; got {topics!r}"
        )
    checked = []
    for topic, fields in topics.items():
        if not isinstance(topic, str) or not _TOPIC_RE.match(topic):
            raise LogError(
                f"topic {topic!r} is not a valid name; expected '/' then lower-case words, "
                "e.g. '/frame'"
            )
        if topic == EVENTS_TOPIC:
            raise LogError(f"topic {EVENTS_TOPIC!r} is reserved for events; use event()")
        if isinstance(fields, str) or not isinstance(fields, Sequence) or not fields:
            raise LogError(
                f"fields of topic {topic!r} must be a non-empty sequence of names; "
                f"got {fields!r}"
            )
        fields = tuple(fields)
        for field in fields:
            if not isinstance(field, str) or not _FIELD_RE.match(field) or field == "t_s":
                raise LogError(
                    f"field {field!r} of topic {topic!r} is not a valid ROS 2 field name; "
                    "expected lower-case snake_case such as 'h_ft' (and not 't_s')"
                )
        if len(set(fields)) != len(fields):
            twice = sorted({f for f in fields if fields.count(f) > 1})
            raise LogError(f"topic {topic!r} names field(s) {twice} more than once")
        checked.append((topic, fields))
    return checked


def _check_metadata(metadata: Mapping[str, str] | None) -> dict[str, str]:
    if metadata is None:
        return {}
    if not isinstance(metadata, Mapping):
        raise LogError(f"metadata must be a mapping of str to str; got {type(metadata).__name__}")
    for key, value in metadata.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise LogError(
                f"metadata {key!r} = {value!r} must map a str to a str "
                f"(found {type(key).__name__} -> {type(value).__name__}); convert with str()"
            )
        if key in RESERVED_METADATA_KEYS:
            raise LogError(
                f"metadata key {key!r} is written by the log writer itself; "
                f"reserved keys are {list(RESERVED_METADATA_KEYS)}"
            )
    return dict(metadata)


def metadata_crc32(metadata: Mapping[str, str]) -> str:
    """CRC-32 of the run metadata, every key but `METADATA_CRC_KEY`, as 8 hex digits.

    An MCAP Metadata record carries no CRC (chunks and attachments do, the summary has one):
    without this, one flipped bit in the stored scenario text or seed reads back as a valid
    value. The keys are sorted, so the figure does not depend on the writer's key order.
    """
    items = sorted((k, v) for k, v in metadata.items() if k != METADATA_CRC_KEY)
    text = json.dumps(items, ensure_ascii=False, separators=(",", ":"))
    return f"{zlib.crc32(text.encode('utf-8', 'surrogatepass')):08x}"


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (tuple, set, frozenset)):
        return list(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _attachment_bytes(name: str, value: Any) -> tuple[str, bytes]:
    """Media type and bytes of an attachment: bytes as given, str as UTF-8, else JSON."""
    suffix = Path(name).suffix.lower()
    if isinstance(value, (bytes, bytearray, memoryview)):
        return _MEDIA_TYPES.get(suffix, "application/octet-stream"), bytes(value)
    if isinstance(value, str):
        return _MEDIA_TYPES.get(suffix, "text/plain"), value.encode("utf-8")
    try:
        text = json.dumps(value, default=_jsonable, allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError) as err:
        raise LogError(
            f"attachment {name!r} is neither bytes, str nor JSON-serialisable finite data: "
            f"{err}"
        ) from None
    return "application/json", text.encode("utf-8")


def _compressor(compression: Compression) -> Any:
    """The chunk compressor, or None; both are deterministic for a given library build."""
    if compression is Compression.LZ4:
        import lz4.frame

        return lz4.frame.compress
    if compression is Compression.ZSTD:
        import zstandard

        # Level 1: on float64 frames it keeps ~95 % of level 3's ratio at ~70 % the cost.
        return zstandard.ZstdCompressor(level=1).compress
    return None


def _check_time(t_ns: object) -> None:
    if isinstance(t_ns, bool) or not isinstance(t_ns, (int, np.integer)) or not (
        0 <= t_ns < 2**64
    ):
        raise LogError(
            f"t_ns = {t_ns!r}; expected simulated time as a non-negative int of nanoseconds"
        )


def _open_exclusive(path: Path) -> Any:
    """Open `path` for a new log, holding an exclusive lock on it until the file is closed.

    Never follows a symbolic link and never opens a FIFO or device for writing (it would
    block, or write into something that is not a file); a second writer of the same path
    is refused while the first holds the lock, so a log is never a splice of two runs. The
    file is emptied only once the lock is held.
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
    try:
        fd = os.open(path, flags, 0o666)
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise LogError(f"cannot create run log '{path}': it is a symbolic link; "
                           "expected a regular file or a new name") from None
        if err.errno == errno.ENXIO:
            raise LogError(f"cannot create run log '{path}': it is a FIFO; "
                           "expected a regular file or a new name") from None
        raise LogError(f"cannot create run log '{path}': {err.strerror}") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise LogError(f"cannot create run log '{path}': it is not a regular file "
                           "(a FIFO, socket or device); expected a regular file or a new name")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise LogError(f"cannot create run log '{path}': another run is writing it; "
                           "expected an --out no other run is using") from None
        if os.fstat(fd).st_size:
            # Only a file that has bytes (looked at under the lock: another writer may have
            # written it meanwhile): ext4 takes a truncation as a file being replaced,
            # and writes a truncated file's new blocks out when it is closed (auto_da_alloc),
            # about 1 ms of a run for a new log.
            os.ftruncate(fd, 0)
        fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) & ~os.O_NONBLOCK)
        return os.fdopen(fd, "wb")
    except BaseException:
        os.close(fd)
        raise


def _record(record: Any) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


def _records(records: Sequence[Any]) -> bytes:
    """The records' bytes, one after another."""
    return b"".join(_record(r) for r in records)


# The two records a log has many of, packed with struct: the bytes of `_record` (the mcap
# library's record classes, tests/test_log.py compares them), at a fifth of the cost.
_OP_LEN = struct.Struct("<BQ")
_U32 = struct.Struct("<I")
_CI_HEAD = struct.Struct("<QQQQI")      # start, end, chunk offset, chunk length, map bytes
_CI_OFFSET = struct.Struct("<HQ")       # channel id, message index offset
_Q_I = struct.Struct("<QI")             # message index length, compression name length
_Q_Q = struct.Struct("<QQ")


def _chunk_index_record(start: int, end: int, chunk_start: int, chunk_length: int,
                        offsets: Mapping[int, int], index_length: int, compression: str,
                        compressed: int, size: int) -> bytes:
    """The Chunk Index record (the summary holds one a chunk) of a chunk with these fields,
    in `ChunkIndex`'s order: the bytes of the mcap library's ``ChunkIndex(...)``."""
    packed = b"".join(_CI_OFFSET.pack(cid, off) for cid, off in offsets.items())
    name = compression.encode()
    body = b"".join((_CI_HEAD.pack(start, end, chunk_start, chunk_length, len(packed)),
                     packed, _Q_I.pack(index_length, len(name)), name,
                     _Q_Q.pack(compressed, size)))
    return _OP_LEN.pack(Opcode.CHUNK_INDEX, len(body)) + body


def _direct_index_dtype(channels: int) -> np.dtype:
    """`_chunk_index_record`'s bytes as a packed numpy record, for an uncompressed chunk with
    a message index for each of ``channels`` channels: so `RunLogWriter._direct_done`
    packs the Chunk Index records of a run of whole chunks at once."""
    fields = [("op", "u1"), ("length", "<u8"), ("start", "<u8"), ("end", "<u8"),
              ("chunk_start", "<u8"), ("chunk_length", "<u8"), ("offsets_bytes", "<u4")]
    for c in range(channels):
        fields += [(f"cid{c}", "<u2"), (f"offset{c}", "<u8")]
    fields += [("index_length", "<u8"), ("name_length", "<u4"), ("compressed", "<u8"),
               ("size", "<u8")]
    return np.dtype(fields)


def _attachment_record(name: str, media_type: str, content: bytes) -> bytes:
    """``_record(Attachment(log_time=0, create_time=0, ...))``, its CRC-32 over the fields."""
    n, m = name.encode(), media_type.encode()
    body = b"".join((_Q_Q.pack(0, 0), _U32.pack(len(n)), n, _U32.pack(len(m)), m,
                     _U64.pack(len(content)), content))
    return b"".join((_OP_LEN.pack(Opcode.ATTACHMENT, len(body) + 4), body,
                     _U32.pack(zlib.crc32(body))))


def _frame_layout(checked: list[tuple[str, tuple[str, ...]]], ids: Mapping[str, int]):
    """A whole frame of `RunLogWriter.write_rows` (one message of every data topic, in topic
    order) as one packed numpy record, the same bytes as the `write` calls of a frame:
    (message length by channel id, the record's dtype, ((channel id, offset), ...))."""
    lengths, layout, parts, off = {}, [], [], 0
    for topic, fields in checked:
        cid = ids[topic]
        lengths[cid] = _MESSAGE_FIXED + len(_CDR_LE) + 8 * len(fields)
        parts.append((f"m{cid}", np.dtype([
            ("op", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"),
            ("log_time", "<u8"), ("publish_time", "<u8"), ("cdr", "u1", (4,)),
            ("values", "<f8", (len(fields),))])))
        layout.append((cid, off))
        off += 9 + lengths[cid]        # opcode and record length, then the message
    dtype = np.dtype(parts)
    if dtype.itemsize != off:
        raise LogError(f"internal: a packed frame is {dtype.itemsize} bytes, expected {off}")
    return lengths, dtype, tuple(layout)


_HELD = {signal.SIGINT, *STOP_SIGNALS}   # the signals a chunk or the footer is written through
# The C function under signal.pthread_sigmask: the wrapper turns the old mask into a set of enum
# members, 1.8 us of the 2.6 a chunk pays for holding its signals.
_sigmask = _signal.pthread_sigmask
_LITTLE_ENDIAN = sys.byteorder == "little"   # pack_topic's stores are the machine's


class DirectChunks(NamedTuple):
    """`RunLogWriter.direct`: the arrays of `autopilot.log.pack.write_chunk` for a frame loop
    that writes the log's full chunks itself. ``wl``: the writer's state (the ``W_`` slots of
    `autopilot.log.pack`); ``out`` and ``template``: the chunk's buffer and its constant
    bytes; ``lay``: the layout (`autopilot.log.pack.L_OFFSET` ...), with the loop's value
    columns; ``io``: `autopilot.log.pack.native_io`."""

    wl: np.ndarray
    out: np.ndarray
    template: np.ndarray
    lay: np.ndarray
    io: np.ndarray


class RunLogWriter:
    """Writes one closed-loop run to an MCAP file, a chunk at a time.

    The first topic of `topics` is the frame topic: write it first in every frame. A full
    chunk is closed (written and flushed) only just before a frame-topic message, so every
    complete chunk holds whole frames and a SIGKILL loses at most the chunk in progress.
    Messages are CDR (little-endian) against a generated ros2msg schema of float64
    fields, which Foxglove decodes natively; events are JSON against a jsonschema.

    Message, Chunk and Message Index records are packed here: a whole uncompressed chunk by
    `autopilot.log.pack.write_chunk` (which the compiled frame loop also calls itself, see
    `direct`), anything else with one precompiled `struct.Struct` a topic; the
    header, schemas, channels, metadata, attachments, statistics, indexes and footer
    are serialised by the mcap library's record classes. No wall-clock time is written
    anywhere: the same inputs give the same bytes.

    Parameters
    ----------
    path : str or Path
        File to create (overwritten if it exists and no other writer holds it; a symbolic
        link, FIFO or device is refused).
    topics : Mapping[str, Sequence[str]]
        Topic name -> ordered float64 field names. Topic ids are 1, 2, ... in this order.
    metadata : Mapping[str, str], optional
        Run metadata (scenario text, seed, ...); stored with the writer's own keys
        (`RESERVED_METADATA_KEYS`) in one Metadata record named `METADATA_NAME`.
    attachments : Mapping[str, bytes | str | object], optional
        Name -> content. Bytes are stored as given, str as UTF-8, anything else as JSON
        (numpy arrays as nested lists). The media type follows the name's suffix.
    chunk_size_bytes : int
        Uncompressed size at which a chunk closes; bounds what a crash can lose.
    compression : Compression
        Chunk compression; NONE by default (see `Compression` for the measured trade).

    Examples
    --------
    >>> with RunLogWriter(path, topics={"/frame": ("h_ft", "vt_fps")}) as log:
    ...     frame = log.topic_id("/frame")
    ...     log.write(frame, 8_333_333, (5000.0, 180.0))
    """

    def __init__(
        self,
        path: str | Path,
        *,
        topics: Mapping[str, Sequence[str]],
        metadata: Mapping[str, str] | None = None,
        attachments: Mapping[str, Any] | None = None,
        chunk_size_bytes: int = DEFAULT_CHUNK_SIZE_BYTES,
        compression: Compression = Compression.NONE,
    ) -> None:
        checked = _check_topics(topics)
        run_metadata = _check_metadata(metadata)
        if attachments is not None and not isinstance(attachments, Mapping):
            raise LogError(
                f"attachments must be a mapping of name to content; "
                f"got {type(attachments).__name__}"
            )
        blobs = [
            (name, *_attachment_bytes(name, value))
            for name, value in (attachments or {}).items()
        ]
        if isinstance(chunk_size_bytes, bool) or not isinstance(chunk_size_bytes, int) or not (
            1024 <= chunk_size_bytes <= 64 * 2**20
        ):
            raise LogError(
                f"chunk_size_bytes = {chunk_size_bytes!r}; expected an int in [1024, 64 MiB]"
            )
        if not isinstance(compression, Compression):
            raise LogError(
                f"compression = {compression!r}; expected one of "
                f"{[c.name for c in Compression]} from autopilot.log.writer.Compression"
            )
        self._compress = _compressor(compression)
        self._compression = compression
        self._compression_name = compression.value     # (an enum's value is a property)
        self._chunk_size_bytes = chunk_size_bytes
        self._path = Path(path)

        self._topics = tuple(topic for topic, _ in checked)
        self._fields = MappingProxyType({topic: fields for topic, fields in checked})
        self._ids = MappingProxyType({topic: i + 1 for i, topic in enumerate(self._topics)})
        self._events_id = len(checked) + 1
        # Hot-path tables keyed by channel id (dicts: a negative id must not wrap round).
        self._pack: dict[int, Any] = {}
        self._prefix: dict[int, bytes] = {}
        for topic, fields in checked:
            cid = self._ids[topic]
            size = _MESSAGE_FIXED + len(_CDR_LE) + 8 * len(fields)
            self._pack[cid] = struct.Struct(f"<11sIQQ4s{len(fields)}d").pack
            self._prefix[cid] = struct.pack("<BQH", Opcode.MESSAGE, size, cid)
        self._msg_length, self._frame_dtype, self._frame_layout = _frame_layout(checked, self._ids)
        self._frame_bytes = self._frame_dtype.itemsize
        n_channels = self._events_id
        # The chunk in progress's message index, (log time, offset) pairs a channel, as
        # machine uint64 (MCAP's; `_pack_rows` appends int64 pairs, all >= 0: the same bytes).
        self._index: dict[int, array.array] = {cid: array.array("Q")
                                               for cid in range(1, n_channels + 1)}
        self._init_direct(compression)
        self._counts = {cid: 0 for cid in range(1, n_channels + 1)}
        self._buf = bytearray()
        self._frame = 0
        self._pos = 0
        self._start_ns = 0
        self._end_ns = 0
        # The summary's Chunk Index records, packed as each chunk lands (about 100 bytes a
        # chunk, not a record object of 550: a 30-minute flight has thousands of chunks).
        self._chunk_index_bytes = bytearray()
        self._chunks = 0
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._finished = False

        self._file = _open_exclusive(self._path)
        self._wl[W_FD] = self._file.fileno()
        self._failed = False      # a write failed (a full disk): nothing more is written
        self._frames_on_disk = 0  # the frames of the chunks flushed so far
        self._write_start(checked, run_metadata, blobs)

    def _init_direct(self, compression: Compression) -> None:
        """The frames' constant bytes, the frames a full chunk holds, and `_write_chunk`'s
        state: whole chunks packed and written by pack.write_chunk (uncompressed, on a
        little-endian machine, as its stores are the machine's)."""
        self._template: np.ndarray | None = None   # `_frame_template`
        self._per_chunk = self.frames_per_chunk()
        self._widths = [len(self._fields[topic]) for topic in self._topics]
        self._io = native_io() if compression is Compression.NONE and _LITTLE_ENDIAN else None
        self._direct = self._io is not None
        bounds = np.cumsum([0, *self._widths])
        self._lay = np.array([[off, cid, lo, hi] for (cid, off), lo, hi
                              in zip(self._frame_layout, bounds[:-1], bounds[1:])],
                             dtype=np.int64).reshape(-1, 4)
        self._wl = np.zeros(W_SLOTS, dtype=np.int64)
        self._wl[W_PER_CHUNK] = self._per_chunk
        self._wl[W_FRAME_BYTES] = self._frame_bytes
        self._out: np.ndarray | None = None
        self._direct_t: np.ndarray | None = None   # the frame times of `direct`'s loop
        self._index_record = self._direct_index_record()

    def _direct_index_record(self) -> np.ndarray:
        """The Chunk Index record of a whole chunk of `_direct_done`, about the chunk: every
        field a whole chunk fixes, its message index offsets from the chunk's start, its
        times and its own position left 0 (uncompressed: no compression name, size 0)."""
        m = self._per_chunk
        size = m * self._frame_bytes
        index_at = CHUNK_HEAD + size
        stride = INDEX_HEAD + 16 * m
        rec = np.zeros(1, dtype=_direct_index_dtype(len(self._frame_layout)))
        rec["op"] = Opcode.CHUNK_INDEX
        rec["length"] = rec.dtype.itemsize - 9
        rec["chunk_length"] = index_at
        rec["offsets_bytes"] = _CI_OFFSET.size * len(self._frame_layout)
        for c, (cid, _) in enumerate(self._frame_layout):
            rec[f"cid{c}"] = cid
            rec[f"offset{c}"] = index_at + c * stride
        rec["index_length"] = chunk_bytes(m, self._frame_bytes, len(self._frame_layout)) - index_at
        rec["size"] = size
        return rec

    # -- public ---------------------------------------------------------------------

    @property
    def path(self) -> Path:
        """The file being written."""
        return self._path

    @property
    def topic_ids(self) -> Mapping[str, int]:
        """Topic name -> id for `write`, in the order the topics were given."""
        return self._ids

    @property
    def fields(self) -> Mapping[str, tuple[str, ...]]:
        """Topic name -> its float64 field names."""
        return self._fields

    @property
    def frames(self) -> int:
        """Frame-topic messages written so far."""
        return self._frame

    def topic_id(self, topic: str) -> int:
        """Id of a data topic, for `write`."""
        try:
            return self._ids[topic]
        except KeyError:
            raise LogError(
                f"run log has no topic {topic!r}; its topics are {list(self._topics)}"
            ) from None

    def write(self, topic_id: int, t_ns: int, values: Sequence[float]) -> None:
        """Append one message: `values` in field order at simulated time `t_ns`.

        Parameters
        ----------
        topic_id : int
            From `topic_id` / `topic_ids`; id 1 (the frame topic) opens a new frame.
        t_ns : int
            Simulated time, integer nanoseconds; it is log_time and publish_time.
        values : (n_fields,) sequence of float
            The topic's fields in order.
        """
        if self._direct_t is not None:
            self._catch_up()
        buf = self._buf
        try:
            if topic_id == 1:
                if len(buf) >= self._chunk_size_bytes:
                    self._close_held()
                self._frame += 1
            record = self._pack[topic_id](
                self._prefix[topic_id], self._frame, t_ns, t_ns, _CDR_LE, *values
            )
        except (struct.error, KeyError, TypeError) as err:
            raise self._write_error(topic_id, t_ns, values, err) from None
        index = self._index[topic_id]
        index.append(t_ns)
        index.append(len(buf))
        buf += record

    def frames_per_chunk(self) -> int:
        """Frames in a full chunk when every frame writes each data topic once (and no event
        is written between): a chunk closes at the first frame past `chunk_size_bytes`."""
        return -(-self._chunk_size_bytes // self._frame_bytes)

    def write_rows(self, t_ns: np.ndarray, rows: Sequence[np.ndarray], *,
                   more: bool = False) -> None:
        """Append m whole frames at once, packed in one vectorised step a chunk.

        The same bytes as m frames of `write` calls, one message of every data topic a
        frame in topic order: ``t_ns`` (m,) int64 simulated times; ``rows`` one (m, n_fields)
        float64 array per data topic. ``more``: another frame follows, so a full chunk is
        closed now (where the next frame's `write` would close it) and a crash loses at most
        the chunk in progress.
        """
        if self._finished:
            raise LogError(f"run log '{self._path}' is finished; no more messages")
        self._catch_up()
        t_ns = np.asarray(t_ns, dtype=np.int64)
        m = t_ns.shape[0]
        shapes = [getattr(r, "shape", None) or np.shape(r) for r in rows]
        if shapes != [(m, w) for w in self._widths]:
            raise LogError(f"write_rows: expected one ({m}, n_fields) array per topic "
                           f"{dict(self._fields)}; got shapes {shapes}")
        if not times_in_order(t_ns):
            raise LogError("write_rows: t_ns must be non-negative integer nanoseconds, in order")
        # Held throughout: an interruption never leaves part of a block in the chunk.
        old = _sigmask(signal.SIG_BLOCK, _HELD)
        try:
            if more and m == self._per_chunk and not self._buf and self._direct:
                # Exactly one full chunk, nothing in progress: the loop's case, straight to disk.
                self._write_chunk(t_ns, rows)
                return
            i = 0
            while i < m:
                if len(self._buf) >= self._chunk_size_bytes:
                    self._close_chunk()
                room = self._chunk_size_bytes - len(self._buf)
                j = min(m, i + max(1, -(-room // self._frame_bytes)))
                self._pack_rows(t_ns[i:j], [r[i:j] for r in rows])
                i = j
            if more and len(self._buf) >= self._chunk_size_bytes:
                self._close_chunk()
        finally:
            _sigmask(signal.SIG_SETMASK, old)

    def _pack_rows(self, t_ns: np.ndarray, rows: Sequence[np.ndarray]) -> None:
        """Pack whole frames into the chunk in progress: a copy of the frames' constant bytes,
        then each topic's changing fields by `autopilot.log.pack.pack_topic` (numpy's
        structured fields on a big-endian machine)."""
        m = t_ns.shape[0]
        fb = self._frame_bytes
        raw = self._frame_template(m)[:m * fb].copy()
        base = len(self._buf)
        pairs = np.empty(16 * m, dtype=np.uint8)
        for (cid, off), r in zip(self._frame_layout, rows):
            if _LITTLE_ENDIAN:      # the compiled packer: the same bytes (tests/test_frame.py)
                pack_topic(raw, 0, fb, off, t_ns, self._frame + 1,
                           np.asarray(r, dtype=np.float64), pairs, 0, base)
            else:
                msg = raw.view(self._frame_dtype)[f"m{cid}"]
                msg["sequence"] = np.arange(self._frame + 1, self._frame + 1 + m, dtype=np.uint32)
                msg["log_time"] = t_ns
                msg["publish_time"] = t_ns
                msg["values"] = r
                p = pairs.view(np.int64).reshape(m, 2)
                p[:, 0] = t_ns
                p[:, 1] = base + off + fb * np.arange(m)
            self._index[cid].frombytes(pairs)
        self._buf += raw.data
        self._frame += m

    def _frame_template(self, m: int) -> np.ndarray:
        """At least m frames of the bytes every frame has the same (uint8), made once and
        copied a chunk (as bytes: a structured copy costs ten times a memcpy)."""
        if self._template is None or self._template.shape[0] < m * self._frame_bytes:
            template = np.zeros(max(m, self._per_chunk), dtype=self._frame_dtype)
            for cid, _ in self._frame_layout:
                msg = template[f"m{cid}"]
                msg["op"] = Opcode.MESSAGE
                msg["length"] = self._msg_length[cid]
                msg["channel"] = cid
                msg["cdr"] = np.frombuffer(_CDR_LE, dtype=np.uint8)
            self._template = template.view(np.uint8)
        return self._template

    def _write_chunk(self, t_ns: np.ndarray, rows: Sequence[np.ndarray]) -> None:
        """One full chunk of m frames as `_pack_rows` then `_close_chunk` would write it, with
        nothing in progress and no compression: packed and written by
        `autopilot.log.pack.write_chunk`, as the frame loop writes its chunks."""
        m = t_ns.shape[0]
        src = rows[0] if len(rows) == 1 else np.hstack(rows)
        out = self._chunk_buffer(m)
        wl = self._wl
        err, done = write_chunk(out, self._frame_template(m), wl[W_COPIED] != m,
                                self._frame_bytes, self._lay, t_ns, self._frame + 1,
                                np.asarray(src, dtype=np.float64), 0, wl[W_FD], self._io)
        wl[W_COPIED] = m
        if err:
            raise self._refused(err, done)
        self._direct_done(t_ns)

    def _chunk_buffer(self, m: int) -> np.ndarray:
        """The buffer `write_chunk` packs chunks of m frames in (kept from chunk to chunk,
        with the frames' constant bytes in it once ``W_COPIED`` says so)."""
        total = chunk_bytes(m, self._frame_bytes, len(self._frame_layout))
        if self._out is None or self._out.shape[0] < total:
            self._out = np.empty(total, dtype=np.uint8)
            self._wl[W_COPIED] = 0
        return self._out

    def direct(self, t_ns: np.ndarray, spans: np.ndarray) -> DirectChunks | None:
        """What the compiled frame loop needs to write this log's full chunks itself
        (`autopilot.log.pack.write_chunk`, ``autopilot.frame.fly_truth``), or None when this
        writer packs its chunks in Python (compression, a big-endian machine, no zlib or libc
        entry points). ``t_ns``: the run's frame times; ``spans``: (first, last + 1) column of
        each topic's values in the loop's table, in topic order. The loop calls `direct_sync`
        after each compiled call; whatever the writer writes next (and `finish`, also after
        an exception) takes in the loop's chunks first."""
        if not self._direct or self._finished or self._buf:
            return None
        self._wl[W_LOGGED] = self._frame
        self._wl[W_ON] = 1
        self._direct_t = np.asarray(t_ns, dtype=np.int64)
        lay = self._lay.copy()
        lay[:, L_LO:L_HI + 1] = spans
        return DirectChunks(self._wl, self._chunk_buffer(self._per_chunk),
                            self._frame_template(self._per_chunk), lay, self._io)

    def direct_sync(self) -> None:
        """Take in the chunks the frame loop wrote (``W_LOGGED``: the frames on disk), and
        raise the error of a write that failed there."""
        self._catch_up(raise_failure=True)

    def _catch_up(self, *, raise_failure: bool = True) -> None:
        """`direct_sync`; without ``raise_failure`` a failed write only marks the log
        failed (`finish`, which must not write after it)."""
        if self._direct_t is None:
            return
        logged = int(self._wl[W_LOGGED])
        if logged > self._frame:
            # Held: an interruption never leaves the summary's bookkeeping half done.
            old = _sigmask(signal.SIG_BLOCK, _HELD)
            try:
                self._direct_done(self._direct_t[self._frame:logged])
            finally:
                _sigmask(signal.SIG_SETMASK, old)
        err = int(self._wl[W_ERR])
        if err:
            self._wl[W_ERR] = 0
            failure = self._refused(err, int(self._wl[W_DONE]))
            if raise_failure:
                raise failure

    def _refused(self, err: int, done: int) -> LogError:
        """`_write_failed` of a chunk `write_chunk` could write only ``done`` bytes of."""
        self._pos += done
        return self._write_failed(OSError(err, os.strerror(err)))

    def _direct_done(self, t_ns: np.ndarray) -> None:
        """The bookkeeping of whole chunks `write_chunk` put on disk, `_per_chunk` frames each
        (``t_ns``: their frames' times): the positions, counts and chunk indexes
        `_close_chunk` keeps."""
        m = self._per_chunk
        k = t_ns.shape[0] // m
        if k == 0:
            return
        total = chunk_bytes(m, self._frame_bytes, len(self._frame_layout))
        # The k Chunk Index records at once, the bytes `_chunk_done` packs one by one: the
        # chunks lie back to back from the current position (compressed_size 0, as
        # `_close_chunk` records an uncompressed chunk, whose records are its data).
        starts = self._pos + total * np.arange(k, dtype=np.uint64)
        rec = np.repeat(self._index_record, k)
        rec["start"] = t_ns[0:k * m:m]
        rec["end"] = t_ns[m - 1:k * m:m]
        rec["chunk_start"] = starts
        for c, (cid, _) in enumerate(self._frame_layout):
            rec[f"offset{c}"] += starts
            self._counts[cid] += m * k
        self._times_seen(int(t_ns[0]), int(t_ns[k * m - 1]))
        self._chunk_index_bytes += rec.tobytes()
        self._chunks += k
        self._pos += total * k
        self._frame += m * k
        self._frames_on_disk = self._frame

    def _close_held(self) -> None:
        """Close the chunk in progress. A Ctrl-C or SIGTERM between the chunk on disk and its
        index and counts would leave a summary that disagrees with the chunks: they are held
        meanwhile (two system calls a chunk, every 0.5 s of flight)."""
        old = _sigmask(signal.SIG_BLOCK, _HELD)
        try:
            self._close_chunk()
        finally:
            _sigmask(signal.SIG_SETMASK, old)

    def event(self, t_ns: int, kind: str, detail: str = "") -> None:
        """Append one event on `EVENTS_TOPIC` (JSON ``{"t_s", "kind", "detail"}``).

        Parameters
        ----------
        t_ns : int
            Simulated time, integer nanoseconds.
        kind : str
            What happened, e.g. ``"terminated"``, ``"saturation_start"``, ``"step"``.
        detail : str
            Free text, e.g. the termination reason.
        """
        if self._finished:
            raise LogError(f"run log '{self._path}' is finished; no more events")
        self._catch_up()
        if not isinstance(kind, str) or not kind:
            raise LogError(f"event kind = {kind!r}; expected a non-empty str")
        if not isinstance(detail, str):
            raise LogError(f"event detail = {detail!r}; expected a str")
        _check_time(t_ns)
        data = json.dumps(
            {"t_s": t_ns / 1e9, "kind": kind, "detail": detail},
            separators=(",", ":"),
            ensure_ascii=False,
        ).encode("utf-8")
        head = _EVENT_HEAD.pack(
            Opcode.MESSAGE, _MESSAGE_FIXED + len(data), self._events_id, self._frame, t_ns, t_ns
        )
        index = self._index[self._events_id]
        index.append(t_ns)
        index.append(len(self._buf))
        self._buf += head + data

    def flush(self) -> None:
        """Close the chunk in progress and push it to the OS (after a rare, vital event)."""
        if not self._finished:
            self._catch_up()
            if self._buf:
                self._close_chunk()

    def finish(self) -> None:
        """Write the last chunk, the summary and the footer, and close the file.

        Calling it again does nothing; the context manager calls it on exit, also when
        the run raised, so that everything up to the error is a complete log.
        """
        if self._finished:
            return
        # A second Ctrl-C or a SIGTERM while the summary is written would tear the log that
        # the first one is finishing: the signals wait until the footer is on disk.
        old = _sigmask(signal.SIG_BLOCK, _HELD)
        try:
            # The frame loop's chunks on disk, whatever ended the run (an exception out of a
            # compiled call included): the summary must index them.
            self._catch_up(raise_failure=False)
            if self._failed:
                # The disk refused a write: the chunks before it are the log (replay recovers
                # them, marked truncated); writing more would only fail again.
                return
            if self._buf:
                self._close_chunk()
            # A data-section CRC would cost a second pass over every chunk (~8 us each);
            # each chunk carries its own CRC, which is what a torn file is checked by.
            self._emit(_record(DataEnd(data_section_crc=0)))
            self._write_summary()
        finally:
            self._finished = True
            self._pack = {}
            try:
                self._file.close()    # closes the file and its lock even when its flush fails
            except OSError as exc:
                if not self._failed:
                    raise self._write_failed(exc) from None
            finally:
                _sigmask(signal.SIG_SETMASK, old)

    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.finish()

    # -- internals --------------------------------------------------------------------

    def _emit(self, data: bytes | bytearray) -> None:
        try:
            self._file.write(data)
        except OSError as exc:
            raise self._write_failed(exc) from None
        self._pos += len(data)

    def _write_failed(self, exc: OSError) -> LogError:
        """A write the OS refused (a full disk, a quota, EIO): the writer stops writing, and
        the error says what the file still holds."""
        self._failed = True
        return LogError(f"run log '{self._path}': cannot be written ({exc.strerror or exc}); "
                        f"the {self._chunks} chunks before it ({self._frames_on_disk} "
                        "frames) are kept: autopilot replay recovers them, marked truncated")

    def _write_start(self, *head: Any) -> None:
        """`_write_head` (its arguments), the file closed if that fails."""
        try:
            self._write_head(*head)
        except BaseException:
            try:
                self._file.close()
            except OSError:
                pass    # the flush of what the disk refused fails again: the first error stands
            raise

    def _write_head(
        self,
        checked: list[tuple[str, tuple[str, ...]]],
        run_metadata: dict[str, str],
        blobs: list[tuple[str, str, bytes]],
    ) -> None:
        """Header, schemas, channels, metadata and attachments, flushed at once."""
        self._emit(MAGIC)
        library = f"autopilot {__version__} run log {LOG_FORMAT_VERSION}"
        self._emit(_record(Header(profile="", library=library)))
        self._register(checked)
        for record in (*self._schemas, *self._channels):
            self._emit(_record(record))

        own = {
            "log_format_version": LOG_FORMAT_VERSION,
            "autopilot_version": __version__,
            "jsbsim_version": _dist_version("jsbsim"),
            "mcap_version": _dist_version("mcap"),
            "frame_topic": self._topics[0],
        }
        items = {**own, **run_metadata}
        items[METADATA_CRC_KEY] = metadata_crc32(items)
        data = _record(Metadata(name=METADATA_NAME, metadata=items))
        self._metadata_indexes.append(
            MetadataIndex(offset=self._pos, length=len(data), name=METADATA_NAME)
        )
        self._emit(data)

        self._write_attachments(blobs)
        self._file.flush()

    def _register(self, checked: list[tuple[str, tuple[str, ...]]]) -> None:
        """The schema and channel of every topic and of the events, kept for the summary."""
        # Schemas and channels go outside the chunks so that a reader of a crashed file
        # meets them before any chunk; the summary repeats them.
        for topic, fields in checked:
            cid = self._ids[topic]
            self._schemas.append(
                Schema(
                    id=cid,
                    name=schema_name(topic),
                    encoding=SchemaEncoding.ROS2,
                    data=ros2msg_schema(fields).encode("utf-8"),
                )
            )
            self._channels.append(
                Channel(
                    id=cid,
                    topic=topic,
                    message_encoding=MessageEncoding.CDR,
                    metadata={},
                    schema_id=cid,
                )
            )
        self._schemas.append(
            Schema(
                id=self._events_id,
                name="autopilot.Event",
                encoding=SchemaEncoding.JSONSchema,
                data=_EVENT_SCHEMA,
            )
        )
        self._channels.append(
            Channel(
                id=self._events_id,
                topic=EVENTS_TOPIC,
                message_encoding=MessageEncoding.JSON,
                metadata={},
                schema_id=self._events_id,
            )
        )

    def _write_attachments(self, blobs: list[tuple[str, str, bytes]]) -> None:
        """Each attachment record, indexed for the summary."""
        for name, media_type, content in blobs:
            data = _attachment_record(name, media_type, content)
            self._attachment_indexes.append(
                AttachmentIndex(
                    offset=self._pos,
                    length=len(data),
                    log_time=0,
                    create_time=0,
                    data_size=len(content),
                    name=name,
                    media_type=media_type,
                )
            )
            self._emit(data)

    def _close_chunk(self) -> None:
        """Compress the buffered messages into one Chunk, index it and flush it."""
        records = self._buf
        used = [cid for cid, index in self._index.items() if index]
        times = [self._index[cid][0::2] for cid in used]
        start = min(min(t) for t in times)
        end = max(max(t) for t in times)
        size = len(records)
        crc = zlib.crc32(records)
        data = self._compress(records) if self._compress else records
        name = self._compression_name.encode()
        head = _CHUNK_HEAD.pack(
            Opcode.CHUNK,
            8 + 8 + 8 + 4 + 4 + len(name) + 8 + len(data),
            start,
            end,
            size,
            crc,
            len(name),
        ) + name + _U64.pack(len(data))
        chunk_start = self._pos
        chunk_length = len(head) + len(data)
        pieces = [head, data]
        offsets = {}
        position = chunk_start + chunk_length
        for cid in used:
            index = self._index[cid]
            n = len(index)
            if not _LITTLE_ENDIAN:
                index.byteswap()
            piece = _INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + 8 * n, cid, 8 * n) + index.tobytes()
            offsets[cid] = position
            position += len(piece)
            pieces.append(piece)
            self._counts[cid] += n // 2
            del index[:]
        self._emit(b"".join(pieces))
        try:
            self._file.flush()
        except OSError as exc:
            raise self._write_failed(exc) from None
        self._frames_on_disk = self._frame
        records.clear()
        self._chunk_done(start, end, chunk_start, chunk_length, offsets,
                         position - chunk_start - chunk_length, len(data), size)

    def _chunk_done(self, start: int, end: int, chunk_start: int, chunk_length: int,
                    offsets: dict[int, int], index_length: int, compressed: int,
                    size: int) -> None:
        """A chunk on disk: its times in the statistics, its index for the summary."""
        self._times_seen(start, end)
        self._chunk_index_bytes += _chunk_index_record(
            start, end, chunk_start, chunk_length, offsets, index_length,
            self._compression_name, compressed, size)
        self._chunks += 1

    def _times_seen(self, start: int, end: int) -> None:
        """The statistics' first and last message times, with a chunk's."""
        if not self._chunks:
            self._start_ns = start
        self._start_ns = min(self._start_ns, start)
        self._end_ns = max(self._end_ns, end)

    def _write_summary(self) -> None:
        """Summary groups (each with a Summary Offset), then the footer and the magic."""
        summary_start = self._pos
        statistics = Statistics(
            message_count=sum(self._counts.values()),
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=len(self._attachment_indexes),
            metadata_count=len(self._metadata_indexes),
            chunk_count=self._chunks,
            message_start_time=self._start_ns,
            message_end_time=self._end_ns,
            channel_message_counts=dict(self._counts),
        )
        groups = [
            (Opcode.SCHEMA, _records(self._schemas)),
            (Opcode.CHANNEL, _records(self._channels)),
            (Opcode.STATISTICS, _record(statistics)),
            (Opcode.CHUNK_INDEX, bytes(self._chunk_index_bytes)),   # packed as the chunks landed
            (Opcode.ATTACHMENT_INDEX, _records(self._attachment_indexes)),
            (Opcode.METADATA_INDEX, _records(self._metadata_indexes)),
        ]
        pieces = []
        offsets = []
        position = summary_start
        for opcode, data in groups:
            if not data:        # a group without records
                continue
            offsets.append(
                SummaryOffset(group_opcode=opcode, group_start=position, group_length=len(data))
            )
            pieces.append(data)
            position += len(data)
        summary_offset_start = position
        pieces.extend(_record(o) for o in offsets)
        summary = b"".join(pieces)
        footer_head = struct.pack(
            "<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start
        )
        summary_crc = zlib.crc32(footer_head, zlib.crc32(summary))
        footer = _record(
            Footer(
                summary_start=summary_start,
                summary_offset_start=summary_offset_start,
                summary_crc=summary_crc,
            )
        )
        self._file.write(summary + footer + MAGIC)
        self._file.flush()

    def _write_error(self, topic_id: object, t_ns: object, values: object, err: Exception
                     ) -> LogError:
        """One clear line for a failed `write` (the slow path only)."""
        if self._finished:
            return LogError(f"run log '{self._path}' is finished; no more messages")
        if topic_id == 1:
            self._frame -= 1  # the frame this message would have opened never was
        if topic_id not in self._pack:
            return LogError(
                f"topic id {topic_id!r} is not a data topic of this log; expected one of "
                f"{dict(self._ids)}"
            )
        topic = self._topics[topic_id - 1]
        n = len(self._fields[topic])
        try:
            count = len(values)  # type: ignore[arg-type]
        except TypeError:
            count = None
        if count != n:
            return LogError(
                f"topic {topic!r} takes {n} values {self._fields[topic]}; got "
                f"{'a ' + type(values).__name__ if count is None else count}"
            )
        try:
            _check_time(t_ns)
        except LogError as time_error:
            return time_error
        return LogError(f"values of topic {topic!r} must be floats; {err}")
