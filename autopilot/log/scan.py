"""Recovering the records of a run log file, whole, cut short or damaged.

The run log is read record by record with strict framing: each record must parse into
exactly the bytes its length gives, a chunk must decompress to its CRC, an attachment must
match its CRC and the run metadata its ``metadata_crc32`` (`autopilot.log.writer.metadata_crc32`).
A record that fails is *damage*: it is skipped, and reading resumes at the next record that
parses and checks, found by a scan of the bytes after it (MCAP has no sync marker; a chunk or
attachment found this way is trusted only through its own CRC). A file that ends inside a
record and has no footer is *truncated*: a killed writer, a full disk, a copy cut short.

What a user opening the file later gets (`autopilot.log.reader.read_run_log`):

- the run metadata and the attachments, which the writer puts before the first chunk, also
  when every chunk is lost;
- the frames of the chunks that read, up to the first frame that is missing: a damaged chunk
  ends the frames there (a run with a hole in it would give wrong step metrics, so the
  chunks after it are counted, not used);
- the schemas and channels from the summary when its CRC holds and the data section's copy
  differs from it;
- a one-line reason for every problem met, and the frame count the summary gives, so that
  "480 frames written, 96 read" can be said.

A chunk's messages are kept as a `MessageBlock`: the chunk's bytes and, a message each, its
channel, sequence, log time and where its payload lies, in arrays (`walk_chunk`; issue 14).
No Python object is made a message: a 30-minute flight's log holds 648,000 of them, which as
`mcap.records.Message` objects took 3.5 s to scan and several hundred MB to hold.
"""

from __future__ import annotations

import array
import io
import re
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from autopilot.log.writer import MAGIC, METADATA_CRC_KEY, METADATA_NAME, metadata_crc32

__all__ = ["Scanned", "Summary", "MessageBlock", "scan_log", "walk_chunk", "FOOTER_BYTES"]

FOOTER_BYTES = 1 + 8 + 8 + 8 + 4
"""Opcode, length, summary start, summary offset start, summary CRC."""

_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")   # opcode, length, channel, sequence, log, publish
_NAMES = {Opcode.HEADER: "the header", Opcode.SCHEMA: "a schema", Opcode.CHANNEL: "a channel",
          Opcode.METADATA: "the run metadata", Opcode.ATTACHMENT: "an attachment",
          Opcode.MESSAGE_INDEX: "a message index", Opcode.DATA_END: "the data end record",
          Opcode.FOOTER: "the footer", Opcode.MESSAGE: "a message"}
# Where reading resumes after damage: the records the writer puts in the data section that
# carry something (not the message indexes, which the reader does not need).
_RESYNC = re.compile(b"[\x01\x03\x04\x06\x09\x0c\x0f]")


class _Bad(Exception):
    """A record that does not parse or check; `framed` when its length held (skip it whole)."""

    def __init__(self, text: str, *, framed: bool = False) -> None:
        super().__init__(text)
        self.framed = framed


class _Body(ReadDataStream):
    """One record's bytes: a field that runs past them is damage, not a short read."""

    def __init__(self, body: bytes) -> None:
        super().__init__(io.BytesIO(body))
        self._size = len(body)

    def read(self, length: int) -> bytes:
        if length < 0 or length > self._size - self.count:
            raise _Bad(f"a field of {length} bytes runs past the end of the record")
        return super().read(length)


def _message_index(stream: ReadDataStream) -> MessageIndex:
    """`MessageIndex.read`'s record and failures, its (log time, offset) pairs unpacked in one
    call: the library reads them 8 bytes a call, 1.4 million calls in a 30-minute flight's log."""
    channel_id = stream.read2()
    length = stream.read4()
    pairs = -(-length // 16)        # the library reads whole pairs up to the length or past it
    if 16 * pairs > stream._size - stream.count:
        raise _Bad("a field of 8 bytes runs past the end of the record")
    return MessageIndex(channel_id, list(struct.iter_unpack("<QQ", stream.read(16 * pairs))))


_READERS: dict[int, Callable[[ReadDataStream, int], Any]] = {
    Opcode.HEADER: lambda s, n: Header.read(s),
    Opcode.SCHEMA: lambda s, n: Schema.read(s),
    Opcode.CHANNEL: lambda s, n: Channel.read(s),
    Opcode.MESSAGE: lambda s, n: Message.read(s, n),
    Opcode.CHUNK: lambda s, n: Chunk.read(s),
    Opcode.MESSAGE_INDEX: lambda s, n: _message_index(s),
    Opcode.CHUNK_INDEX: lambda s, n: ChunkIndex.read(s),
    Opcode.ATTACHMENT: lambda s, n: Attachment.read(s),
    Opcode.ATTACHMENT_INDEX: lambda s, n: AttachmentIndex.read(s),
    Opcode.STATISTICS: lambda s, n: Statistics.read(s),
    Opcode.METADATA: lambda s, n: Metadata.read(s),
    Opcode.METADATA_INDEX: lambda s, n: MetadataIndex.read(s),
    Opcode.SUMMARY_OFFSET: lambda s, n: SummaryOffset.read(s),
    Opcode.DATA_END: lambda s, n: DataEnd.read(s),
    Opcode.FOOTER: lambda s, n: Footer.read(s),
}


def _parse(opcode: int, body: bytes) -> Any:
    """The record of `opcode` in exactly `body`, or `_Bad`."""
    reader = _READERS.get(opcode)
    if reader is None:
        raise _Bad(f"opcode 0x{opcode:02x} is not an MCAP record")
    stream = _Body(body)
    try:
        record = reader(stream, len(body))
    except (EndOfFile, struct.error, UnicodeDecodeError, ValueError, OverflowError) as err:
        raise _Bad(" ".join(str(err).split()) or type(err).__name__) from None
    if stream.count != len(body):
        raise _Bad(f"{len(body) - stream.count} bytes left over after its fields")
    return record


#: `walk_chunk`'s status: the records frame the chunk's bytes exactly, or where they do not.
WALK_OK, WALK_CUT, WALK_PAST = 0, 1, 2

#: The bytes of a message record before its payload: opcode, length, channel, sequence,
#: log time, publish time.
MESSAGE_HEAD_BYTES = 1 + 8 + 2 + 4 + 8 + 8


def walk_chunk(data: bytes) -> tuple[tuple[array.array, ...], list[tuple[int, int, int]], int, int]:
    """The records of a chunk's decompressed bytes, in order.

    Returns (messages, others, status, at). ``messages``: for each message record (opcode
    0x05 with at least its fixed fields), in five arrays, its channel, sequence, log time and
    the start and size of its payload (``data[start:start + size]``). ``others``: every
    other record's (start, stop, opcode), a message too short for its fields included.
    ``status``: `WALK_OK`, or `WALK_CUT` (the record at ``at`` has no whole opcode and
    length) or `WALK_PAST` (the record at ``at`` runs past the end), with the records before
    it returned. Plain Python that makes no object a message, an array append a field: about
    2 us a message. (A numba kernel of it, tried, walked them in next to no time, but loading
    it made reading a 60 s log 0.34 s and 158 MB of RSS instead of 0.05 s and 108 MB.)
    """
    ch, seq, log_time, start, size = (array.array(t) for t in "HIQqq")
    others: list[tuple[int, int, int]] = []
    head, message = _RECORD_HEAD.unpack_from, _MESSAGE_HEAD.unpack_from
    add_ch, add_seq, add_t, add_start, add_size = (ch.append, seq.append, log_time.append,
                                                   start.append, size.append)
    fixed = MESSAGE_HEAD_BYTES - 9
    pos, end = 0, len(data)
    status = WALK_OK
    while pos < end:
        if pos + 9 > end:
            status = WALK_CUT
            break
        opcode, length = head(data, pos)
        stop = pos + 9 + length
        if stop > end:
            status = WALK_PAST
            break
        if opcode == Opcode.MESSAGE and length >= fixed:
            _, _, c, q, t, _ = message(data, pos)
            add_ch(c)
            add_seq(q)
            add_t(t)
            add_start(pos + MESSAGE_HEAD_BYTES)
            add_size(length - fixed)
        else:
            others.append((pos, stop, opcode))
        pos = stop
    return (ch, seq, log_time, start, size), others, status, pos


@dataclass(frozen=True)
class MessageBlock:
    """The messages of one chunk: its bytes, and a message each (in the chunk's order) its
    channel id, sequence, log time (uint64 ns) and payload ``data[start:start + size]``."""

    data: bytes
    channel: np.ndarray
    sequence: np.ndarray
    log_time: np.ndarray
    start: np.ndarray
    size: np.ndarray

    def __len__(self) -> int:
        return len(self.channel)

    def payload(self, i: int) -> bytes:
        """Message i's payload bytes."""
        a = int(self.start[i])
        return self.data[a:a + int(self.size[i])]


def _chunk_messages(chunk: Chunk) -> tuple[MessageBlock, list[Any]]:
    """The messages inside a chunk that decompresses to its CRC, and its other records, or
    `_Bad` (framed)."""
    try:
        if chunk.compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompress(chunk.data, chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(chunk.data)
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise _Bad(f"unknown compression {chunk.compression!r}", framed=True)
    except _Bad:
        raise
    except Exception as err:  # zstd and lz4 raise their own types
        raise _Bad(f"it does not decompress ({' '.join(str(err).split())})", framed=True) from None
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _Bad("it fails its CRC", framed=True)
    data = bytes(data)
    cols, spans, status, _ = walk_chunk(data)
    others = []
    for a, b, opcode in spans:         # in order: the first bad one is said
        try:
            others.append(_parse(opcode, data[a + 9:b]))
        except _Bad as err:
            raise _Bad(f"a record inside it does not parse ({err})", framed=True) from None
    if status == WALK_CUT:
        raise _Bad("its last record is cut", framed=True)
    if status == WALK_PAST:
        raise _Bad("a record inside it runs past its end", framed=True)
    ch, seq, t, st, sz = (np.frombuffer(c, dtype=np.dtype(c.typecode)) if len(c) else
                          np.zeros(0, np.dtype(c.typecode)) for c in cols)
    return MessageBlock(data, ch, seq, t, st, sz), others


def _check(record: Any, body: bytes) -> Any:
    """What a record carries once its own check holds: the chunk's (messages, other
    records), else the record."""
    if isinstance(record, Chunk):
        return _chunk_messages(record)
    if isinstance(record, Attachment):
        (crc,) = struct.unpack_from("<I", body, len(body) - 4)
        # The CRC covers the record's fields before it (the mcap library's writer, and ours).
        if crc and zlib.crc32(body[:-4]) != crc:
            raise _Bad("it fails its CRC", framed=True)
    return record


@dataclass
class Summary:
    """The summary section of a file whose footer and summary CRC hold."""

    start: int
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    statistics: Statistics | None = None
    chunk_indexes: list[ChunkIndex] = field(default_factory=list)


@dataclass
class Scanned:
    """Every record recovered from a run log file, and what was wrong with it.

    `blocks` holds the data section's messages in file order, a `MessageBlock` for each
    chunk kept; `problems` holds one phrase per problem met (empty for a whole file).
    """

    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, str] | None = None
    metadata_damaged: bool = False
    attachments: list[Attachment] = field(default_factory=list)
    blocks: list[MessageBlock] = field(default_factory=list)
    chunks: int = 0
    chunks_lost: int = 0
    truncated: bool = True
    summary: Summary | None = None
    problems: list[str] = field(default_factory=list)
    magic_damaged: bool = False


def _summary(blob: bytes) -> tuple[Summary | None, bool, str | None]:
    """(the summary, whether the file has its footer, the problem with them or None)."""
    at = len(blob) - len(MAGIC) - FOOTER_BYTES
    magic = blob.endswith(MAGIC)
    if at < len(MAGIC):
        return None, False, None
    opcode, length = _RECORD_HEAD.unpack_from(blob, at)
    footer = None
    if opcode == Opcode.FOOTER and length == FOOTER_BYTES - 9:
        try:
            footer = _parse(opcode, blob[at + 9:at + FOOTER_BYTES])
        except _Bad:
            footer = None
    if footer is None:
        # No footer where a finished file has it: cut short, unless its closing magic is
        # there, in which case the footer itself is damaged.
        return None, magic, "its footer does not parse" if magic else None
    ends = "" if magic else " (its closing magic is damaged)"
    s, o = footer.summary_start, footer.summary_offset_start
    if not (len(MAGIC) < s <= o <= at):
        return None, True, f"its footer points outside the file{ends}"
    crc = zlib.crc32(blob[s:at + FOOTER_BYTES - 4])
    if footer.summary_crc and crc != footer.summary_crc:
        return None, True, f"its summary fails its CRC (the summary is not used){ends}"
    summary = Summary(start=s)
    pos = s
    while pos < o:
        opcode, length = _RECORD_HEAD.unpack_from(blob, pos)
        try:
            record = _parse(opcode, blob[pos + 9:pos + 9 + length])
        except _Bad as err:
            return None, True, f"a summary record at byte {pos} does not parse ({err})"
        if isinstance(record, Schema):
            summary.schemas[record.id] = record
        elif isinstance(record, Channel):
            summary.channels[record.id] = record
        elif isinstance(record, Statistics):
            summary.statistics = record
        elif isinstance(record, ChunkIndex):
            summary.chunk_indexes.append(record)
        pos += 9 + length
    return summary, True, ("its closing magic is damaged" if not magic else None)


class _Scanner:
    """The data section, record by record, with resynchronisation after damage."""

    def __init__(self, blob: bytes, out: Scanned, *, end: int, footer: bool) -> None:
        self.blob, self.out, self.end = blob, out, end
        self.footer = footer          # the file has its footer: a record cut at the end is damage
        self.last_frame = 0           # the last frame sequence number kept

    def run(self) -> None:
        pos = len(MAGIC)
        while pos < self.end:
            head = self._head(pos)
            if head is None:
                return
            pos, opcode, nxt = head
            body = self.blob[pos + 9:nxt]
            try:
                record = _parse(opcode, body)
                content = _check(record, body)
            except _Bad as err:
                if self._problem(pos, opcode, str(err)):
                    return self._count_lost(nxt if err.framed else pos + 1)
                pos = nxt if err.framed else self._resync(pos + 1)
                continue
            if isinstance(record, (DataEnd, Footer)):
                return
            if isinstance(record, Message):
                # The writer puts every message in a chunk: one outside is a damaged record
                # (a message index whose opcode byte flipped reads as a message).
                self.out.problems.append(f"a message outside any chunk at byte {pos} is not "
                                         "read (a run log has none)")
                pos = self._resync(pos + 1)
                continue
            if not self._keep(pos, record, content):
                return self._count_lost(nxt)
            pos = nxt

    def _head(self, pos: int) -> tuple[int, int, int] | None:
        """(position, opcode, end) of the next record from `pos`, or None at the end (the
        torn end of a file cut short: everything before it is whole)."""
        blob = self.blob
        while pos < self.end:
            if pos + 9 > len(blob):
                if self.footer:
                    self.out.problems.append(f"the data section ends inside a record at "
                                             f"byte {pos}")
                return None
            opcode, length = _RECORD_HEAD.unpack_from(blob, pos)
            nxt = pos + 9 + length
            if nxt <= self.end:
                return pos, opcode, nxt
            if not self.footer and nxt > len(blob):
                return None
            if self._problem(pos, opcode, f"its length, {length} bytes, runs past the data "
                                          "section"):
                self._count_lost(pos + 1)
                return None
            pos = self._resync(pos + 1)
        return None

    def _frame_channel(self) -> int:
        """The frame topic's channel: the metadata's ``frame_topic``, else channel 1 (the
        writer registers the frame topic first)."""
        topic = (self.out.metadata or {}).get("frame_topic")
        return next((c.id for c in self.out.channels.values() if c.topic == topic), 1)

    def _keep(self, pos: int, record: Any, content: Any) -> bool:
        """Keep what a good record holds; False when a chunk follows missing frames."""
        out = self.out
        if isinstance(record, Chunk):
            block, others = content
            frames = block.sequence[block.channel == self._frame_channel()]
            first = int(frames.min()) if len(frames) else None
            if first is not None and first != self.last_frame + 1:
                out.problems.append(f"frames {self.last_frame + 1} to {first - 1} are "
                                    f"missing before the chunk at byte {pos}: the frames end "
                                    "there")
                out.chunks_lost += 1
                return False
            if first is not None:
                self.last_frame = int(frames.max())
            for r in others:
                self._keep(pos, r, r)
            if len(block):
                out.blocks.append(block)
            out.chunks += 1
        elif isinstance(record, Header):
            out.header = out.header or record
        elif isinstance(record, Schema):
            out.schemas.setdefault(record.id, record)
        elif isinstance(record, Channel):
            out.channels.setdefault(record.id, record)
        elif isinstance(record, Metadata):
            if record.name == METADATA_NAME and out.metadata is None:
                out.metadata = dict(record.metadata)
                stored = out.metadata.get(METADATA_CRC_KEY)
                if stored is not None and stored != metadata_crc32(out.metadata):
                    # Kept: one flipped bit leaves the rest right; said, never silent.
                    out.metadata_damaged = True
                    out.problems.append(f"the run metadata at byte {pos} fails its "
                                        f"{METADATA_CRC_KEY}: a value in it may be wrong")
        elif isinstance(record, Attachment):
            out.attachments.append(record)
        return True

    def _problem(self, pos: int, opcode: int | None, text: str) -> bool:
        """Record the damage at `pos`; True when it ends the frames (a chunk)."""
        out = self.out
        indexed = self._chunk_at(pos)
        if opcode == Opcode.CHUNK or indexed is not None:
            # A chunk whose opcode byte is hit is known as one by the summary's index.
            out.chunks_lost += 1
            out.problems.append(f"chunk {indexed or out.chunks + 1} at byte {pos} does not read "
                                f"({text}): the frames end there")
            return True
        if opcode == Opcode.METADATA:
            out.metadata_damaged = True
        out.problems.append(f"{_NAMES.get(opcode, 'a record')} at byte {pos} does not read "
                            f"({text})")
        return False

    def _chunk_at(self, pos: int) -> int | None:
        """The number (from 1) of the chunk the summary indexes at `pos`, or None."""
        summary = self.out.summary
        if summary is None:
            return None
        starts = sorted(c.chunk_start_offset for c in summary.chunk_indexes)
        return starts.index(pos) + 1 if pos in starts else None

    def _resync(self, pos: int) -> int:
        """The next position at which a record that the writer puts in the data section
        parses and checks; the end when there is none."""
        blob, end = self.blob, self.end
        while True:
            m = _RESYNC.search(blob, pos, end)
            if m is None:
                return end
            q = m.start()
            if q + 9 <= end:
                opcode, length = _RECORD_HEAD.unpack_from(blob, q)
                if q + 9 + length <= end:
                    try:
                        record = _parse(opcode, blob[q + 9:q + 9 + length])
                        _check(record, blob[q + 9:q + 9 + length])
                        if _plausible(record):
                            return q
                    except _Bad:
                        pass
            pos = q + 1

    def _count_lost(self, pos: int) -> None:
        """Add the chunks the summary indexes after `pos`: not kept, once frames are missing."""
        summary = self.out.summary
        if summary is not None:
            self.out.chunks_lost += sum(1 for c in summary.chunk_indexes
                                        if c.chunk_start_offset >= pos)


def _plausible(record: Any) -> bool:
    """A record found by the scan after damage that our writer could have written there."""
    if isinstance(record, (Chunk, Attachment, DataEnd)):
        return True   # chunks and attachments have passed their CRC
    if isinstance(record, Metadata):
        return record.name == METADATA_NAME
    if isinstance(record, Header):
        return record.library.startswith("autopilot ")
    if isinstance(record, Schema):
        return record.encoding in ("ros2msg", "jsonschema") and record.id > 0
    if isinstance(record, Channel):
        return record.message_encoding in ("cdr", "json") and record.topic.startswith("/")
    return False


def _use_summary(out: Scanned) -> None:
    """Schemas and channels from a summary whose CRC holds, where the data section's differ."""
    summary = out.summary
    if summary is None:
        return
    for name, mine, theirs in (("schemas", out.schemas, summary.schemas),
                               ("channels", out.channels, summary.channels)):
        if mine != theirs:
            if any(mine.get(k) != v for k, v in theirs.items() if k in mine) or \
                    set(mine) - set(theirs):
                out.problems.append(f"the {name} of the data section differ from their copies "
                                    "in the summary (the summary's are used)")
            mine.clear()
            mine.update(theirs)


def scan_log(blob: bytes) -> Scanned:
    """Every record that can be recovered from the bytes of a run log file.

    Parameters
    ----------
    blob : bytes
        The whole file; it starts with the MCAP magic, or with a damaged one followed by an
        autopilot header (checked by the caller).
    """
    out = Scanned(magic_damaged=not blob.startswith(MAGIC))
    if out.magic_damaged:
        out.problems.append("its MCAP magic (bytes 0 to 7) is damaged")
    summary, footer, problem = _summary(blob)
    out.summary = summary
    out.truncated = not footer
    if problem:
        out.problems.append(problem)
    end = summary.start if summary is not None else len(blob)
    _Scanner(blob, out, end=end, footer=footer).run()
    _use_summary(out)
    return out
