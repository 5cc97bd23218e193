"""Tests of autopilot.log.writer: the files are valid MCAP by the mcap library's own readers."""

import io
import json
import re
import struct
import zlib

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import (Attachment, Chunk, Message, MessageIndex, Metadata,
                          SummaryOffset)
from mcap.stream_reader import StreamReader, breakup_chunk, get_chunk_data_stream

from autopilot.bench import measure_frame_cost
from autopilot.errors import LogError
from autopilot.log.writer import (
    DEFAULT_CHUNK_SIZE_BYTES,
    EVENTS_TOPIC,
    LOG_FORMAT_VERSION,
    METADATA_NAME,
    Compression,
    RunLogWriter,
    ros2msg_schema,
    schema_name,
)

TOPICS = {
    "/frame": ("u_fps", "w_fps", "q_rad_s", "theta_rad", "h_ft", "vt_fps", "elevator",
               "throttle", "h_ref_ft", "alt_kp", "alt_ki", "alt_kd"),
    "/measurement": ("u_fps", "q_rad_s", "h_ft"),
    "/estimate": ("u_fps", "w_fps", "q_rad_s", "theta_rad", "h_ft", "adaptive_factor"),
}
FRAME_NS = 1_000_000_000 // 120


def frame_values(n_frames, seed=0):
    """(n_frames,) list of per-topic value tuples from a seeded generator."""
    rng = np.random.default_rng(seed)
    per_topic = [rng.normal(0.0, 1000.0, (n_frames, len(f))).tolist() for f in TOPICS.values()]
    return [tuple(tuple(p[k]) for p in per_topic) for k in range(n_frames)]


def write_log(path, n_frames=500, *, seed=0, compression=Compression.LZ4,
              chunk_size_bytes=2048, events=True):
    rows = frame_values(n_frames, seed)
    with RunLogWriter(
        path,
        topics=TOPICS,
        metadata={"seed": str(seed), "scenario": "[reference]\nh_step_ft = 100.0\n"},
        attachments={
            "scenario.toml": "[reference]\nh_step_ft = 100.0\n",
            "lqr_gain.json": np.arange(10.0).reshape(2, 5),
            "trim.json": {"elevator": -0.05, "throttle": 0.61},
        },
        chunk_size_bytes=chunk_size_bytes,
        compression=compression,
    ) as log:
        for k, values in enumerate(rows):
            for topic_id, v in enumerate(values, start=1):
                log.write(topic_id, k * FRAME_NS, v)
            if events and k == n_frames // 2:
                log.event(k * FRAME_NS, "step", "h_ref +100 ft")
    return rows


@pytest.fixture
def log_path(tmp_path):
    path = tmp_path / "run.mcap"
    rows = write_log(path)
    return path, rows


def test_summary_read_by_mcap_library(log_path):
    path, rows = log_path
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    by_topic = {c.topic: c for c in summary.channels.values()}
    assert list(by_topic) == [*TOPICS, EVENTS_TOPIC]
    for topic, fields in TOPICS.items():
        channel = by_topic[topic]
        schema = summary.schemas[channel.schema_id]
        assert channel.message_encoding == "cdr"
        assert schema.encoding == "ros2msg"
        assert schema.name == schema_name(topic)
        assert schema.data.decode() == ros2msg_schema(fields)
    events = by_topic[EVENTS_TOPIC]
    assert events.message_encoding == "json"
    assert summary.schemas[events.schema_id].encoding == "jsonschema"
    stats = summary.statistics
    n = len(rows)
    assert stats.channel_message_counts == {1: n, 2: n, 3: n, 4: 1}
    assert stats.message_count == 3 * n + 1
    assert stats.chunk_count == len(summary.chunk_indexes) > 1
    assert stats.message_start_time == 0
    assert stats.message_end_time == (n - 1) * FRAME_NS
    assert stats.attachment_count == 3 and stats.metadata_count == 1
    assert schema_name("/frame") == "autopilot_msgs/msg/Frame"


@pytest.mark.parametrize("compression", list(Compression))
def test_messages_read_by_mcap_library_with_crcs(tmp_path, compression):
    path = tmp_path / "run.mcap"
    rows = write_log(path, 300, compression=compression)
    with open(path, "rb") as f:
        messages = list(make_reader(f, validate_crcs=True).iter_messages(topics=["/frame"]))
    assert len(messages) == 300
    for k, (schema, channel, message) in enumerate(messages):
        assert message.log_time == message.publish_time == k * FRAME_NS
        assert message.sequence == k + 1
        got = struct.unpack(f"<4s{len(TOPICS['/frame'])}d", message.data)
        assert got[0] == b"\x00\x01\x00\x00"
        assert got[1:] == rows[k][0]
    # The non-seeking path checks every chunk CRC too.
    with open(path, "rb") as f:
        count = sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages())
    assert count == 3 * 300 + 1


def test_cdr_decoded_by_hand_from_schema_text(log_path):
    path, rows = log_path
    with open(path, "rb") as f:
        reader = make_reader(f)
        messages = list(reader.iter_messages(topics=["/estimate"]))
    schema_text = messages[0][0].data.decode()
    names = []
    for line in schema_text.splitlines():
        kind, name = line.split()
        assert kind == "float64"
        names.append(name)
    assert tuple(names) == TOPICS["/estimate"]
    for k, (_, _, message) in enumerate(messages):
        # 4-byte encapsulation (CDR_LE = 0x0001), then float64s aligned on 8 from byte 4.
        assert message.data[:4] == bytes([0, 1, 0, 0])
        assert len(message.data) == 4 + 8 * len(names)
        values = struct.unpack("<" + "d" * len(names), message.data[4:])
        assert values == rows[k][2]


def test_cdr_decoded_by_ros2_decoder(log_path):
    mcap_ros2 = pytest.importorskip("mcap_ros2.decoder")  # what Foxglove's ROS 2 path reads
    path, rows = log_path
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[mcap_ros2.DecoderFactory()])
        decoded = list(reader.iter_decoded_messages(topics=["/frame"]))
    assert len(decoded) == len(rows)
    for k, (_, _, _, msg) in enumerate(decoded):
        assert tuple(getattr(msg, f) for f in TOPICS["/frame"]) == rows[k][0]


def test_message_indexes_point_at_their_messages(log_path):
    path, _ = log_path
    blob = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    indexed = 0
    for chunk_index in summary.chunk_indexes:
        stream = StreamReader(io.BytesIO(blob[chunk_index.chunk_start_offset:]),
                              skip_magic=True, emit_chunks=True)
        chunk = next(stream.records)
        assert isinstance(chunk, Chunk)
        assert chunk.message_start_time == chunk_index.message_start_time
        assert chunk.message_end_time == chunk_index.message_end_time
        data_stream, size = get_chunk_data_stream(chunk, validate_crc=True)
        records = data_stream.read(size)
        assert size == chunk_index.uncompressed_size
        for channel_id, offset in chunk_index.message_index_offsets.items():
            index = next(StreamReader(io.BytesIO(blob[offset:]), skip_magic=True).records)
            assert isinstance(index, MessageIndex) and index.channel_id == channel_id
            for log_time, record_offset in index.records:
                opcode, length = struct.unpack_from("<BQ", records, record_offset)
                assert opcode == 0x05
                cid, _, t, _ = struct.unpack_from("<HIQQ", records, record_offset + 9)
                assert (cid, t) == (channel_id, log_time)
                indexed += 1
        assert len(chunk_index.message_index_offsets) > 0
        assert chunk_index.message_index_length > 0
    assert indexed == summary.statistics.message_count


def test_footer_and_summary_offsets_follow_the_spec(log_path):
    path, _ = log_path
    blob = path.read_bytes()
    assert blob.endswith(b"\x89MCAP0\r\n")
    footer_at = len(blob) - 8 - (1 + 8 + 20)
    opcode, length, summary_start, offsets_start, crc = struct.unpack_from("<BQQQI", blob,
                                                                           footer_at)
    assert (opcode, length) == (0x02, 20)
    # CRC of the summary through the footer's summary_offset_start field.
    assert crc == zlib.crc32(blob[summary_start:len(blob) - 8 - 4])
    assert blob[summary_start - 13] == 0x0F  # Data End closes the data section
    offsets = [r for r in StreamReader(io.BytesIO(blob[offsets_start:]), skip_magic=True).records
               if isinstance(r, SummaryOffset)]
    assert {o.group_opcode for o in offsets} == {0x03, 0x04, 0x08, 0x0A, 0x0B, 0x0D}
    for o in offsets:
        group = blob[o.group_start:o.group_start + o.group_length]
        position = 0
        while position < len(group):
            kind, size = struct.unpack_from("<BQ", group, position)
            assert kind == o.group_opcode
            position += 9 + size
        assert position == len(group)


def test_chunks_hold_whole_frames_and_respect_the_size(tmp_path):
    path = tmp_path / "run.mcap"
    write_log(path, 400, chunk_size_bytes=2048)
    frame_bytes = sum(9 + 22 + 4 + 8 * len(f) for f in TOPICS.values())
    with open(path, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) > 5
    for chunk in chunks:
        messages = [r for r in breakup_chunk(chunk) if isinstance(r, Message)]
        assert messages[0].channel_id == 1  # a chunk opens with a frame-topic message
        assert chunk.uncompressed_size < 2048 + frame_bytes + 100


def test_metadata_and_attachments_precede_the_chunks(log_path):
    path, _ = log_path
    with open(path, "rb") as f:
        records = list(StreamReader(f, emit_chunks=True).records)
    kinds = [type(r).__name__ for r in records]
    first_chunk = kinds.index("Chunk")
    assert kinds.index("Metadata") < first_chunk
    assert max(i for i, k in enumerate(kinds) if k == "Attachment") < first_chunk
    meta = next(r for r in records if isinstance(r, Metadata))
    assert meta.name == METADATA_NAME
    assert meta.metadata["log_format_version"] == LOG_FORMAT_VERSION
    assert meta.metadata["frame_topic"] == "/frame"
    assert meta.metadata["jsbsim_version"] == "1.3.3"
    assert meta.metadata["seed"] == "0"
    attachments = {r.name: r for r in records if isinstance(r, Attachment)}
    assert attachments["scenario.toml"].media_type == "application/toml"
    assert attachments["lqr_gain.json"].media_type == "application/json"
    assert json.loads(attachments["lqr_gain.json"].data) == np.arange(10.0).reshape(2, 5).tolist()
    assert all(a.log_time == 0 and a.create_time == 0 for a in attachments.values())


def test_events_are_json_with_the_three_fields(log_path):
    path, rows = log_path
    with open(path, "rb") as f:
        ((schema, channel, message),) = list(make_reader(f).iter_messages(topics=[EVENTS_TOPIC]))
    k = len(rows) // 2
    assert json.loads(message.data) == {"t_s": k * FRAME_NS / 1e9, "kind": "step",
                                        "detail": "h_ref +100 ft"}
    assert set(json.loads(schema.data)["required"]) == {"t_s", "kind", "detail"}
    assert message.log_time == k * FRAME_NS


@pytest.mark.parametrize("compression", list(Compression))
def test_same_inputs_give_identical_bytes(tmp_path, compression):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_log(a, 300, compression=compression)
    write_log(b, 300, compression=compression)
    assert a.read_bytes() == b.read_bytes()
    write_log(b, 300, seed=1, compression=compression)
    assert a.read_bytes() != b.read_bytes()


def test_a_log_written_over_a_longer_file_is_only_itself(tmp_path):
    """An existing file is emptied before the new log goes in (a new file, empty already,
    is not truncated: ext4 would flush a truncated file when it is closed)."""
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_log(a, 1000, compression=Compression.NONE)
    write_log(a, 100, compression=Compression.NONE)
    write_log(b, 100, compression=Compression.NONE)
    assert a.read_bytes() == b.read_bytes()


def test_a_file_written_by_another_writer_before_the_lock_is_emptied(tmp_path, monkeypatch):
    """The size that decides the truncation is read under the lock: another run that locks,
    writes and closes the file just before this writer's lock leaves nothing behind."""
    import fcntl

    path = tmp_path / "race.mcap"
    real = fcntl.flock

    def flock(fd, op):
        if op & fcntl.LOCK_EX and not getattr(flock, "done", False):
            flock.done = True
            with open(path, "r+b") as other:     # the other run, all of it, in between
                real(other.fileno(), fcntl.LOCK_EX)
                other.write(b"X" * 200_000)
        return real(fd, op)

    monkeypatch.setattr(fcntl, "flock", flock)
    write_log(path, 20, compression=Compression.NONE)
    monkeypatch.setattr(fcntl, "flock", real)
    write_log(tmp_path / "alone.mcap", 20, compression=Compression.NONE)
    assert path.read_bytes() == (tmp_path / "alone.mcap").read_bytes()


def _the_error_line(stderr: str) -> str:
    """The run's one error line. The limit refuses numba's cache files too, where a kernel is
    compiled for the first time in this checkout: that is one note before it, no more."""
    *notes, line = stderr.splitlines()
    assert len(notes) <= 1, stderr
    assert all(n.startswith("autopilot: note: numba's kernel cache '") and
               n.endswith("cannot be written (File too large); kernels are compiled instead")
               for n in notes), stderr
    return line


def test_a_disk_that_refuses_the_header_is_one_line(tmp_path):
    """A write refused while the header and attachments go in (here RLIMIT_FSIZE's EFBIG
    at 1000 bytes): one line and exit 2, not the traceback of closing the file after it."""
    import resource
    import signal as _signal
    import subprocess
    import sys

    from tests.conftest import REPO

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (1000, 1000))
        _signal.signal(_signal.SIGXFSZ, _signal.SIG_IGN)

    out = tmp_path / "full.mcap"
    p = subprocess.run([sys.executable, "-m", "autopilot", "run",
                        str(REPO / "scenarios" / "paper" / "altitude_step.toml"), "--out",
                        str(out)], capture_output=True, text=True, timeout=300, cwd=tmp_path,
                       preexec_fn=limit)
    assert p.returncode == 2, p.stderr
    line = _the_error_line(p.stderr)
    assert line.startswith(f"autopilot: error: run log '{out}': cannot be written (File too large)")


def test_context_manager_finishes_when_the_run_raises(tmp_path):
    path = tmp_path / "run.mcap"
    with pytest.raises(RuntimeError, match="NaN guard"):
        with RunLogWriter(path, topics={"/frame": ("h_ft",)}) as log:
            log.write(1, 0, (1.0,))
            log.write(1, FRAME_NS, (2.0,))
            raise RuntimeError("NaN guard")
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.channel_message_counts[1] == 2
    assert path.read_bytes().endswith(b"\x89MCAP0\r\n")


def test_empty_run_is_valid(tmp_path):
    path = tmp_path / "run.mcap"
    with RunLogWriter(path, topics={"/frame": ("h_ft",)}):
        pass
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == 0 and summary.statistics.chunk_count == 0


def test_default_chunk_is_at_most_about_a_second_at_120_hz():
    frame_bytes = 9 + 22 + 4 + 8 * 25  # a /frame of 25 doubles alone: the sparsest log
    frames_per_chunk = -(-DEFAULT_CHUNK_SIZE_BYTES // frame_bytes)
    assert frames_per_chunk / 120.0 < 1.25


@pytest.mark.parametrize(
    ("topics", "match"),
    [
        ({}, "non-empty mapping"),
        ({"frame": ("h_ft",)}, "topic 'frame' is not a valid name"),
        ({"/Frame": ("h_ft",)}, "topic '/Frame' is not a valid name"),
        ({EVENTS_TOPIC: ("h_ft",)}, "reserved for events"),
        ({"/frame": "h_ft"}, "must be a non-empty sequence of names"),
        ({"/frame": ()}, "must be a non-empty sequence of names"),
        ({"/frame": ("hFt",)}, "field 'hFt' of topic '/frame' is not a valid ROS 2 field"),
        ({"/frame": ("h__ft",)}, "field 'h__ft'"),
        ({"/frame": ("t_s",)}, "field 't_s'"),
        ({"/frame": ("h_ft", "vt_fps", "h_ft")}, r"names field\(s\) \['h_ft'\] more than once"),
    ],
)
def test_bad_topics_are_refused(tmp_path, topics, match):
    with pytest.raises(LogError, match=match):
        RunLogWriter(tmp_path / "x.mcap", topics=topics)
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"metadata": {"seed": 3}}, r"metadata 'seed' = 3 must map a str to a str"),
        ({"metadata": {"frame_topic": "/x"}}, "written by the log writer itself"),
        ({"attachments": {"gain.json": object()}}, "attachment 'gain.json' is neither"),
        ({"attachments": {"trim.json": {"x": float("nan")}}}, "attachment 'trim.json'"),
        ({"attachments": [("a", b"")]}, "attachments must be a mapping"),
        ({"chunk_size_bytes": 10}, r"chunk_size_bytes = 10; expected an int in \[1024"),
        ({"compression": "zstd"}, "compression = 'zstd'; expected one of"),
    ],
)
def test_bad_options_are_refused(tmp_path, kwargs, match):
    with pytest.raises(LogError, match=match):
        RunLogWriter(tmp_path / "x.mcap", topics={"/frame": ("h_ft",)}, **kwargs)


def test_unwritable_path_is_one_line(tmp_path):
    with pytest.raises(LogError, match="cannot create run log .*No such file or directory"):
        RunLogWriter(tmp_path / "missing" / "x.mcap", topics={"/frame": ("h_ft",)})


def test_bad_writes_are_refused_and_the_log_stays_valid(tmp_path):
    path = tmp_path / "run.mcap"
    with RunLogWriter(path, topics={"/frame": ("h_ft", "vt_fps"), "/estimate": ("h_ft",)}
                      ) as log:
        assert log.topic_ids == {"/frame": 1, "/estimate": 2}
        assert log.topic_id("/estimate") == 2
        with pytest.raises(LogError, match=r"run log has no topic '/nope'"):
            log.topic_id("/nope")
        with pytest.raises(LogError, match=r"topic '/frame' takes 2 values .* got 3"):
            log.write(1, 0, (1.0, 2.0, 3.0))
        with pytest.raises(LogError, match=r"topic '/frame' takes 2 values .* got a float"):
            log.write(1, 0, 1.0)
        with pytest.raises(LogError, match="topic id 3 is not a data topic"):
            log.write(3, 0, (1.0,))
        with pytest.raises(LogError, match="topic id -1 is not a data topic"):
            log.write(-1, 0, (1.0,))
        with pytest.raises(LogError, match=r"t_ns = 0.5; expected simulated time"):
            log.write(2, 0.5, (1.0,))
        with pytest.raises(LogError, match=r"t_ns = -1; expected"):
            log.write(2, -1, (1.0,))
        with pytest.raises(LogError, match="values of topic '/estimate' must be floats"):
            log.write(2, 0, ("high",))
        with pytest.raises(LogError, match="event kind = ''; expected a non-empty str"):
            log.event(0, "")
        log.write(1, 0, (1.0, 2.0))
        log.write(2, 0, (3.0,))
    with pytest.raises(LogError, match="is finished; no more messages"):
        log.write(1, FRAME_NS, (1.0, 2.0))
    with pytest.raises(LogError, match="is finished; no more events"):
        log.event(FRAME_NS, "terminated", "time up")
    log.finish()  # a second finish does nothing
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        ((_, _, frame),) = list(reader.iter_messages(topics=["/frame"]))
    assert summary.statistics.channel_message_counts == {1: 1, 2: 1, 3: 0}
    assert frame.sequence == 1  # the refused frame-topic writes opened no frame


def test_measure_frame_cost_reports_a_valid_log(tmp_path):
    cost = measure_frame_cost(frames=600, repeats=1)
    assert cost.us_per_frame > 0 and cost.mcap_writer_us_per_frame > 0
    assert cost.frames == 600
    assert 100 < cost.bytes_per_frame < 600  # 47 doubles a frame, lz4-compressed
    assert 30 < cost.frames_per_chunk < 120
    cost = measure_frame_cost(frames=120, repeats=1, compare_mcap_writer=False,
                              compression=Compression.NONE)
    assert np.isnan(cost.mcap_writer_us_per_frame)
    assert cost.bytes_per_frame > 47 * 8


@pytest.mark.parametrize("scenario", ["altitude_step.toml", "noise_aukf.toml"])
def test_a_disk_that_refuses_a_write_is_one_line_and_keeps_the_chunks_before_it(tmp_path, scenario):
    """Issue 15's full disk: a write the OS refuses (here RLIMIT_FSIZE's EFBIG, as ENOSPC would,
    without needing a small file system) ends the run in one line and exit 2, not a chained
    traceback, and the log keeps every chunk before the refused one."""
    import resource
    import signal as _signal
    import subprocess
    import sys

    from autopilot.log.reader import read_run_log
    from tests.conftest import REPO

    def limit():   # in the child: files stop at 1 MB, and the signal that would kill it is off
        resource.setrlimit(resource.RLIMIT_FSIZE, (1_000_000, 1_000_000))
        _signal.signal(_signal.SIGXFSZ, _signal.SIG_IGN)

    out = tmp_path / "full.mcap"
    p = subprocess.run([sys.executable, "-m", "autopilot", "run",
                        str(REPO / "scenarios" / "paper" / scenario), "--out", str(out)],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path, preexec_fn=limit)
    assert p.returncode == 2, p.stderr
    line = _the_error_line(p.stderr)
    assert line.startswith(f"autopilot: error: run log '{out}': cannot be written (File too large)")
    chunks, frames = (int(v) for v in re.search(r"the (\d+) chunks before it \((\d+) frames\)",
                                                 line).groups())
    log = read_run_log(out)
    assert log.truncated and log.frames == frames > 0 and chunks > 0
    assert out.stat().st_size <= 1_000_000


def test_the_struct_packed_records_are_the_mcap_librarys():
    """The writer packs its Chunk Index and Attachment records itself (a log has one a chunk
    and several of the other): the bytes of the mcap library's record classes."""
    from mcap.data_stream import RecordBuilder
    from mcap.records import ChunkIndex

    from autopilot.log import writer as w

    def mcap_bytes(record):
        b = RecordBuilder()
        record.write(b)
        return b.end()

    rng = np.random.default_rng(3)
    for k in range(50):
        big = int(rng.integers(0, 2**63))
        ci = ChunkIndex(message_start_time=big, message_end_time=big + k,
                        chunk_start_offset=int(rng.integers(0, 2**40)), chunk_length=k * 977,
                        message_index_offsets={int(c): int(rng.integers(0, 2**40))
                                               for c in rng.permutation(5)[:k % 4]},
                        message_index_length=k * 15, compression=["", "lz4", "zstd"][k % 3],
                        compressed_size=k * 7, uncompressed_size=k * 11)
        assert w._chunk_index_record(
            ci.message_start_time, ci.message_end_time, ci.chunk_start_offset, ci.chunk_length,
            ci.message_index_offsets, ci.message_index_length, ci.compression,
            ci.compressed_size, ci.uncompressed_size) == mcap_bytes(ci)
        content = rng.bytes(int(rng.integers(0, 3000)))
        name = ["trim.json", "a b.toml", "é.txt"][k % 3]
        assert w._attachment_record(name, "text/plain", content) == mcap_bytes(
            Attachment(log_time=0, create_time=0, name=name, media_type="text/plain",
                       data=content))
