"""Tests of autopilot.log.reader: exact round trips, crashed writers, and bad logs."""

import io
import os
import signal
import struct
import zlib
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Chunk, Message, SummaryOffset
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from autopilot.errors import LogError
from autopilot.log.writer import Compression, RunLogWriter, ros2msg_schema
from autopilot.log.reader import parse_ros2msg_fields, read_run_log

TOPICS = {
    "/frame": ("u_fps", "w_fps", "q_rad_s", "theta_rad", "h_ft", "vt_fps", "elevator",
               "throttle", "h_ref_ft", "alt_kp"),
    "/measurement": ("u_fps", "h_ft"),
    "/estimate": ("u_fps", "h_ft", "adaptive_factor", "nu_h"),
}
FRAME_NS = 1_000_000_000 // 120
SPECIAL = [np.nan, np.inf, -np.inf, -0.0, 5e-324, 1.7976931348623157e308, -1e-300]


def make_rows(n_frames, seed=0):
    """Per-topic (n_frames, n_fields) float64 arrays, a few special values sprinkled in."""
    rng = np.random.default_rng(seed)
    rows = {}
    for topic, fields in TOPICS.items():
        a = rng.normal(0.0, 1e3, (n_frames, len(fields)))
        where = rng.integers(0, a.size, len(SPECIAL))
        a.flat[where] = SPECIAL
        rows[topic] = a
    return rows


def write(path, rows, *, compression=Compression.LZ4, chunk_size_bytes=2048):
    n = len(rows["/frame"])
    lists = {topic: a.tolist() for topic, a in rows.items()}
    with RunLogWriter(
        path,
        topics=TOPICS,
        metadata={"seed": "11", "scenario": "name = 'alt-step'\n"},
        attachments={"profile.toml": "[lqr]\nq_h = 1.0\n", "K.json": np.eye(2, 5),
                     "blob.bin": b"\x00\xff"},
        compression=compression,
        chunk_size_bytes=chunk_size_bytes,
    ) as log:
        for k in range(n):
            for topic_id, topic in enumerate(TOPICS, start=1):
                log.write(topic_id, k * FRAME_NS, lists[topic][k])
            if k == 10:
                log.event(k * FRAME_NS, "saturation_start", "elevator")
            if k == 20:
                log.event(k * FRAME_NS, "saturation_end", "elevator")
        log.event((n - 1) * FRAME_NS, "terminated", "time up")


@pytest.mark.parametrize("compression", list(Compression))
def test_round_trip_is_exact(tmp_path, compression):
    path = tmp_path / "run.mcap"
    rows = make_rows(700)
    write(path, rows, compression=compression)
    log = read_run_log(path, required_topics=TOPICS)
    assert not log.truncated
    assert log.frames == 700 and log.frame_topic == "/frame"
    assert log.format_version == "1"
    assert list(log.topics) == list(TOPICS)
    t_ns = np.arange(700, dtype=np.uint64) * FRAME_NS
    for topic, fields in TOPICS.items():
        data = log[topic]
        assert data.fields == fields
        assert data.values.shape == (700, len(fields))
        # Bit for bit: NaN, -0.0 and subnormals included.
        assert data.values.tobytes() == rows[topic].tobytes()
        np.testing.assert_array_equal(data.t_ns, t_ns)
        np.testing.assert_allclose(data.t_s, np.arange(700) * FRAME_NS / 1e9, rtol=1e-15, atol=0)
        np.testing.assert_array_equal(data.sequence, np.arange(1, 701))
        assert data[fields[1]].tobytes() == rows[topic][:, 1].tobytes()
    assert [(e.kind, e.detail) for e in log.events] == [
        ("saturation_start", "elevator"), ("saturation_end", "elevator"),
        ("terminated", "time up")]
    np.testing.assert_allclose([e.t_s for e in log.events],
                               [10 * FRAME_NS / 1e9, 20 * FRAME_NS / 1e9, 699 * FRAME_NS / 1e9],
                               rtol=0, atol=0)
    assert log.metadata["seed"] == "11"
    assert log.metadata["scenario"] == "name = 'alt-step'\n"
    assert log.attachments["K.json"] == np.eye(2, 5).tolist()
    assert log.attachments["profile.toml"] == "[lqr]\nq_h = 1.0\n"
    assert log.attachments["blob.bin"] == b"\x00\xff"
    assert log.last_t_s == pytest.approx(699 * FRAME_NS / 1e9, abs=1e-12)
    assert log.library.startswith("autopilot ")


def test_arrays_are_read_only_and_lookups_name_what_exists(tmp_path):
    path = tmp_path / "run.mcap"
    write(path, make_rows(30))
    log = read_run_log(path)
    with pytest.raises(ValueError, match="read-only"):
        log["/frame"].values[0, 0] = 1.0
    with pytest.raises(LogError, match=r"topic '/frame' has no field 'h'; its fields are"):
        log["/frame"]["h"]
    with pytest.raises(LogError, match=r"has no topic '/wind'; it has \['/frame'"):
        log["/wind"]
    np.testing.assert_array_equal(log["/frame"]["t_s"], log["/frame"].t_s)


def complete_chunk_frames(path):
    """Frame-topic messages in the chunks the mcap library can read whole."""
    frames, chunks = 0, 0
    with open(path, "rb") as f:
        records = StreamReader(f, emit_chunks=True).records
        try:
            for record in records:
                if isinstance(record, Chunk):
                    inner = breakup_chunk(record, validate_crc=True)
                    frames += sum(isinstance(r, Message) and r.channel_id == 1 for r in inner)
                    chunks += 1
        except (McapError, struct.error):
            pass
    return frames, chunks


CHILD = r"""
import sys, time
from autopilot.log.writer import RunLogWriter, Compression
topics = {topics!r}
with RunLogWriter(sys.argv[1], topics=topics, metadata={{"seed": "7"}},
                  attachments={{"trim.json": {{"elevator": -0.05}}}},
                  chunk_size_bytes=4096, compression=Compression.ZSTD) as log:
    sizes = [len(f) for f in topics.values()]
    k = 0
    while True:
        for topic_id, n in enumerate(sizes, start=1):
            log.write(topic_id, k * {frame_ns}, [k + j / 16 for j in range(n)])
        k += 1
        if k % 25 == 0:
            time.sleep(0.001)
"""


def test_sigkilled_writer_leaves_every_complete_chunk(tmp_path):
    path = tmp_path / "killed.mcap"
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD.format(topics=TOPICS, frame_ns=FRAME_NS), str(path)],
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 30.0
        while not (path.exists() and path.stat().st_size > 6 * 4096):
            assert child.poll() is None, child.stderr.read().decode()
            assert time.monotonic() < deadline, "the writer never grew past six chunks"
            time.sleep(0.005)
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.wait(timeout=10)
    assert child.returncode == -signal.SIGKILL
    assert not path.read_bytes().endswith(b"\x89MCAP0\r\n")

    log = read_run_log(path, required_topics=["/frame", "/estimate"])
    assert log.truncated
    frames, chunks = complete_chunk_frames(path)
    assert log.frames == frames > 0
    assert log.chunks == chunks >= 5
    frame_bytes = sum(9 + 22 + 4 + 8 * len(f) for f in TOPICS.values())
    frames_per_chunk = -(-4096 // frame_bytes)  # a chunk closes at the first frame past 4 KiB
    assert log.frames == chunks * frames_per_chunk
    k = np.arange(log.frames)
    for topic, fields in TOPICS.items():
        data = log[topic]
        assert len(data) == log.frames  # whole frames: every topic has the same count
        np.testing.assert_array_equal(data.values, k[:, None] + np.arange(len(fields)) / 16)
        np.testing.assert_array_equal(data.t_ns, k * FRAME_NS)
    assert log.last_t_s == pytest.approx((log.frames - 1) * FRAME_NS / 1e9)
    assert log.metadata["seed"] == "7"
    assert log.attachments["trim.json"] == {"elevator": -0.05}


def test_cut_files_keep_the_chunks_before_the_cut(tmp_path):
    path = tmp_path / "run.mcap"
    write(path, make_rows(400), chunk_size_bytes=2048)
    blob = path.read_bytes()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        ends, counts = [], []
        for index in summary.chunk_indexes:
            f.seek(index.chunk_start_offset)
            chunk = next(StreamReader(f, skip_magic=True, emit_chunks=True).records)
            counts.append(sum(isinstance(r, Message) and r.channel_id == 1
                              for r in breakup_chunk(chunk)))
            ends.append(index.chunk_start_offset + index.chunk_length)
    assert sum(counts) == 400 and len(counts) > 5
    cut_path = tmp_path / "cut.mcap"
    for index, end in zip(summary.chunk_indexes, ends):
        start = index.chunk_start_offset
        for cut in (start + 5, start + index.chunk_length // 2, end - 1, end,
                    end + index.message_index_length // 2):
            cut_path.write_bytes(blob[:cut])
            log = read_run_log(cut_path)
            whole = [e <= cut for e in ends]
            assert log.truncated
            assert log.chunks == sum(whole)
            assert log.frames == sum(c for c, w in zip(counts, whole) if w)
            assert all(len(log[t]) == log.frames for t in TOPICS)
    cut_path.write_bytes(blob[:-30])  # inside the summary: every frame is there
    log = read_run_log(cut_path)
    assert log.truncated and log.frames == 400


def test_reads_the_same_layout_written_by_the_mcap_writer(tmp_path):
    """The reader does not lean on our writer: schemas inside chunks, its own indexes."""
    path = tmp_path / "lib.mcap"
    values = np.random.default_rng(5).normal(size=(50, 2))
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=512, compression=CompressionType.ZSTD)
        writer.start()
        sid = writer.register_schema("autopilot_msgs/msg/Frame", "ros2msg",
                                     ros2msg_schema(("h_ft", "vt_fps")).encode())
        cid = writer.register_channel("/frame", "cdr", sid)
        writer.add_metadata("autopilot", {"log_format_version": "1", "frame_topic": "/frame"})
        for k, v in enumerate(values):
            writer.add_message(cid, k * FRAME_NS, struct.pack("<4s2d", b"\0\1\0\0", *v),
                               k * FRAME_NS, sequence=k + 1)
        writer.finish()
    log = read_run_log(path, required_topics=["/frame"])
    assert not log.truncated and log.frames == 50
    assert log["/frame"].values.tobytes() == values.tobytes()


def test_parse_ros2msg_fields():
    assert parse_ros2msg_fields("# header\nfloat64 a\n\nfloat64 b  # metres\n") == ("a", "b")
    with pytest.raises(LogError, match=r"schema of topic '/x' has the line 'int32 n'"):
        parse_ros2msg_fields("float64 a\nint32 n\n", topic="/x")


def other_tool_log(path, metadata):
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(library="some-recorder/2.0")
        sid = writer.register_schema("x", "jsonschema", b"{}")
        cid = writer.register_channel("/imu", "json", sid)
        if metadata is not None:
            writer.add_metadata("autopilot", metadata)
        writer.add_message(cid, 0, b"{}", 0)
        writer.finish()


def test_bad_logs_raise_one_clear_line(tmp_path):
    with pytest.raises(LogError, match=r"run log '.*nope.mcap' does not exist"):
        read_run_log(tmp_path / "nope.mcap")
    with pytest.raises(LogError, match=r"is a directory"):
        read_run_log(tmp_path)
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(LogError, match=r"is empty \(0 bytes\)"):
        read_run_log(tmp_path / "empty.mcap")
    (tmp_path / "notes.mcap").write_text("t_s,h_ft\n0,5000\n")
    with pytest.raises(LogError, match=r"is not an MCAP file: it does not start with the MCAP"):
        read_run_log(tmp_path / "notes.mcap")
    (tmp_path / "magic.mcap").write_bytes(b"\x89MCA")
    with pytest.raises(LogError, match=r"ends inside its MCAP header \(4 bytes\)"):
        read_run_log(tmp_path / "magic.mcap")
    other_tool_log(tmp_path / "other.mcap", None)
    with pytest.raises(LogError, match=r"is an MCAP file but not an autopilot run log: it has "
                                       r"no 'autopilot' metadata record \(written by "
                                       r"'some-recorder/2.0'\)"):
        read_run_log(tmp_path / "other.mcap")
    other_tool_log(tmp_path / "future.mcap", {"log_format_version": "99"})
    with pytest.raises(LogError, match=r"has log format version '99'; this reader reads "
                                       r"version '1'"):
        read_run_log(tmp_path / "future.mcap")

    path = tmp_path / "run.mcap"
    write(path, make_rows(200), compression=Compression.NONE)
    with pytest.raises(LogError, match=r"has no topic '/wind'; it has \['/frame', "
                                       r"'/measurement', '/estimate'\]"):
        read_run_log(path, required_topics=["/frame", "/wind"])
    blob = path.read_bytes()
    (tmp_path / "head.mcap").write_bytes(blob[:60])
    with pytest.raises(LogError, match=r"truncated after 60 bytes, before its run metadata"):
        read_run_log(tmp_path / "head.mcap")
    with open(path, "rb") as f:
        first = make_reader(f).get_summary().chunk_indexes[0]
    damaged = bytearray(blob)
    damaged[first.chunk_start_offset + first.chunk_length - 20] ^= 0xFF
    (tmp_path / "damaged.mcap").write_bytes(bytes(damaged))
    # Issue 15: a damaged first chunk no longer refuses the log: the metadata and attachments
    # before it are read, no frame is, and the log says so.
    log = read_run_log(tmp_path / "damaged.mcap")
    assert log.damaged.startswith(f"chunk 1 at byte {first.chunk_start_offset} does not read "
                                  "(it fails its CRC): the frames end there")
    assert log.frames == 0 and log.frames_written == 200 and log.frames_lost
    whole = read_run_log(path)
    assert dict(log.metadata) == dict(whole.metadata)
    assert dict(log.attachments) == dict(whole.attachments)


def test_statistics_that_disagree_with_the_chunks_are_damage(tmp_path):
    path = tmp_path / "run.mcap"
    write(path, make_rows(50))
    blob = bytearray(path.read_bytes())
    footer_at = len(blob) - 8 - 29
    _, _, summary_start, offsets_start, _ = struct.unpack_from("<BQQQI", blob, footer_at)
    offsets = StreamReader(io.BytesIO(bytes(blob[offsets_start:])), skip_magic=True).records
    statistics_start = next(o.group_start for o in offsets
                            if isinstance(o, SummaryOffset) and o.group_opcode == 0x0B)
    # opcode, length, message_count, 4 counts of u16/u32, two times, map length:
    first_count = statistics_start + 1 + 8 + 8 + 2 + 4 * 4 + 8 + 8 + 4 + 2
    (count,) = struct.unpack_from("<Q", blob, first_count)
    assert count == 50
    struct.pack_into("<Q", blob, first_count, 51)
    path.write_bytes(bytes(blob))
    log = read_run_log(path)          # the summary's CRC no longer holds: it is not used
    assert log.frames == 50 and log.frames_written is None
    assert log.damaged.startswith("its summary fails its CRC (the summary is not used)")
    # With the CRC made to agree, the count itself is the damage (a writer bug, not bit rot).
    crc = zlib.crc32(bytes(blob[summary_start:footer_at + 1 + 8 + 8 + 8]))
    struct.pack_into("<I", blob, footer_at + 1 + 8 + 8 + 8, crc)
    path.write_bytes(bytes(blob))
    log = read_run_log(path)
    assert log.frames == 50
    assert log.damaged.startswith("its statistics count 51 messages on '/frame' but its chunks hold 50")


def test_the_chunk_walk_finds_what_the_mcap_library_finds(tmp_path):
    """Every chunk of a real log walked (`walk_chunk`), against the mcap library's own breakup
    of the chunk (the oracle); and the same bytes cut inside a record, and with a length
    that runs past the end."""
    from autopilot.log import scan

    path = tmp_path / "walk.mcap"
    write(path, make_rows(300, seed=4), compression=Compression.NONE, chunk_size_bytes=1024)
    with open(path, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) > 10
    seen = 0
    for chunk in chunks:
        data = bytes(chunk.data)
        (ch, seq, t, start, size), others, status, at = scan.walk_chunk(data)
        assert (status, at, others) == (scan.WALK_OK, len(data), [])
        lib = [m for m in breakup_chunk(chunk) if isinstance(m, Message)]
        assert [(m.channel_id, m.sequence, m.log_time, m.data) for m in lib] == [
            (c, q, tt, data[a:a + z]) for c, q, tt, a, z in zip(ch, seq, t, start, size)]
        seen += len(lib)
        last = start[-1] - scan.MESSAGE_HEAD_BYTES
        cols, others, status, at = scan.walk_chunk(data[:last + 5])
        assert (status, at, others, list(cols[0])) == (scan.WALK_CUT, last, [], list(ch[:-1]))
        past = bytearray(data)
        for length in (len(data), 2**64 - 1):      # runs past the end, and past any buffer
            past[last + 1:last + 9] = struct.pack("<Q", length)
            cols, others, status, at = scan.walk_chunk(bytes(past))
            assert (status, at, list(cols[1])) == (scan.WALK_PAST, last, list(seq[:-1]))
        short = bytearray(data)
        short[last + 1:last + 9] = struct.pack("<Q", scan.MESSAGE_HEAD_BYTES - 10)
        cols, others, status, _ = scan.walk_chunk(bytes(short[:last + scan.MESSAGE_HEAD_BYTES - 1]))
        assert (status, others) == (scan.WALK_OK, [(last, last + scan.MESSAGE_HEAD_BYTES - 1, 0x05)])
    assert seen == 300 * len(TOPICS) + 3     # every frame's messages and the three events
