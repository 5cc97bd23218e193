"""Damaged run logs (issue 15, D and F): the file cut at every record boundary and inside every
record, one bit flipped in the opcode, the length and the body of every record, and bursts of
garbage, in a real log (magic, header, schemas, channels, metadata, attachments, chunks,
message indexes, data end, summary, footer).

What a user opening such a file a year later gets, asserted for each case:

- nothing but the package's one-line error, and that only when nothing of the run survives
  (the file is cut before its run metadata): every single flipped bit opens;
- what is returned is what was written, or the log says it is damaged or truncated: the
  frames bit for bit, the metadata, the attachments, the topics, the events and the time base;
- everything that can be recovered is: the metadata and attachments (written before the
  first chunk) also when the first chunk is lost, every frame when the damage is outside the
  chunks, and the frames of the chunks before a damaged one.

The oracle for the layout and for each chunk's frames is the mcap library, not our reader.
"""

from __future__ import annotations

import json
import random
import struct

import numpy as np
import pytest
from mcap.records import Chunk
from mcap.stream_reader import StreamReader, breakup_chunk

from autopilot.cli import main
from autopilot.errors import AutopilotError, LogError
from autopilot.log.reader import read_run_log
from autopilot.replay import replay_log
from tests.conftest import REPO, run_cli

RATE_HZ = 120.0
FRAME_CHANNEL = 1


@pytest.fixture(scope="module")
def real_log(tmp_path_factory):
    """A real 4 s run (several chunks): the paper's altitude scenario with the step at 2 s."""
    d = tmp_path_factory.mktemp("damaged")
    text = (REPO / "scenarios" / "paper" / "altitude_step.toml").read_text()
    assert "duration_s = 60.0" in text and "t_s = 5.0" in text
    scen = d / "short.toml"
    scen.write_text(text.replace("duration_s = 60.0", "duration_s = 4.0").replace("t_s = 5.0", "t_s = 2.0"))
    path = d / "run.mcap"
    p = run_cli("run", str(scen), "--out", str(path), cwd=d)
    assert p.returncode == 0, p.stderr
    return path


class Layout:
    """Every top-level record of a whole log: (start, end, kind), and each chunk's frames."""

    def __init__(self, path):
        self.blob = path.read_bytes()
        self.records = []
        pos = 8
        while pos < len(self.blob) - 8:
            opcode, length = struct.unpack_from("<BQ", self.blob, pos)
            self.records.append((pos, pos + 9 + length, opcode))
            pos += 9 + length
        assert pos == len(self.blob) - 8
        with open(path, "rb") as f:
            chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
        self.chunk_frames = [sum(1 for m in breakup_chunk(c) if getattr(m, "channel_id", 0) == FRAME_CHANNEL)
                             for c in chunks]
        self.chunks = [(s, e) for s, e, op in self.records if op == 0x06]
        assert len(self.chunks) == len(chunks) >= 3
        self.metadata_end = next(e for s, e, op in self.records if op == 0x0C)
        self.attachments = [(s, e) for s, e, op in self.records if op == 0x09]

    def frames_before(self, pos):
        """Frames of the chunks that end at or before `pos`."""
        return sum(n for (s, e), n in zip(self.chunks, self.chunk_frames) if e <= pos)

    def chunk_of(self, pos):
        """Index of the chunk record holding byte `pos`, or None."""
        return next((i for i, (s, e) in enumerate(self.chunks) if s <= pos < e), None)


@pytest.fixture(scope="module")
def layout(real_log):
    return Layout(real_log)


@pytest.fixture(scope="module")
def whole(real_log):
    log = read_run_log(real_log)
    assert log.damaged is None and not log.truncated and log.rate_hz == RATE_HZ
    return log


def _same_as_written(log, whole, what):
    """Whatever the damaged log returns is what was written, or it says it is damaged."""
    n = log.frames
    frame, full = log["/frame"], whole["/frame"]
    np.testing.assert_array_equal(frame.t_ns, full.t_ns[:n], err_msg=what)
    assert np.array_equal(frame.values.view(np.uint64), full.values[:n].view(np.uint64)), what
    if log.damaged or log.truncated:
        return
    assert n == whole.frames, what
    assert dict(log.metadata) == dict(whole.metadata), what
    assert dict(log.attachments) == dict(whole.attachments), what
    assert {t: d.fields for t, d in log.topics.items()} == {t: d.fields for t, d in whole.topics.items()}, what
    assert log.events == whole.events and log.rate_hz == RATE_HZ, what


def _read(tmp_path, data, what):
    path = tmp_path / "d.mcap"
    path.write_bytes(data)
    try:
        return read_run_log(path)
    except LogError as err:
        assert "\n" not in str(err), (what, str(err))
        raise


def _flips(layout):
    """(position, bit, part, what): the opcode, every length byte and three body bytes of
    every record, and the magic at both ends."""
    out = [(0, 0, "magic", "leading magic"), (7, 3, "magic", "leading magic"),
           (len(layout.blob) - 1, 1, "magic", "closing magic")]
    for i, (s, e, op) in enumerate(layout.records):
        rec = f"record {i} (0x{op:02x} at {s})"
        out.append((s, 2, "opcode", f"{rec} opcode"))
        out += [(s + 1 + k, (3 * k + i) % 8, "length", f"{rec} length byte {k}") for k in range(8)]
        out += [(p, (p + i) % 8, "body", f"{rec} body")
                for p in sorted({s + 9, (s + 9 + e) // 2, e - 1}) if s + 9 <= p < e]
    return out


def test_every_single_bit_flip_opens_and_keeps_what_it_can(real_log, layout, whole, tmp_path):
    flips = _flips(layout)
    assert len(flips) > 12 * len(layout.records)
    parts_damaged = set()
    for pos, bit, part, what in flips:
        bad = bytearray(layout.blob)
        bad[pos] ^= 1 << bit
        what = f"{what} @ {pos} bit {bit}"
        log = _read(tmp_path, bytes(bad), what)   # never refused
        _same_as_written(log, whole, what)
        k = layout.chunk_of(pos)
        if k is None:
            assert log.frames == whole.frames, (what, log.damaged)
        else:
            assert log.frames in (layout.frames_before(layout.chunks[k][0]), whole.frames), what
        if log.frames < whole.frames:
            assert log.damaged and log.frames_lost and log.frames_written == whole.frames, what
        if log.damaged:
            parts_damaged.add(part)
            assert "\n" not in log.damaged
        # The metadata and attachments come before the chunks: a chunk's damage never costs them.
        if k is not None:
            assert dict(log.metadata) == dict(whole.metadata), what
            assert dict(log.attachments) == dict(whole.attachments), what
    assert parts_damaged == {"magic", "opcode", "length", "body"}


def test_damage_in_the_first_chunk_keeps_the_metadata_attachments_and_says_so(
        real_log, layout, whole, tmp_path, capsys):
    s, e = layout.chunks[0]
    for pos in (s, s + 40, (s + e) // 2, e - 1):   # opcode, header fields, data, last data byte
        bad = bytearray(layout.blob)
        bad[pos] ^= 0x10
        path = tmp_path / f"first{pos}.mcap"
        path.write_bytes(bytes(bad))
        log = read_run_log(path)
        assert log.frames == 0 and log.frames_written == whole.frames and log.frames_lost
        assert log.damaged.startswith(f"chunk 1 at byte {s} does not read (")
        assert dict(log.metadata) == dict(whole.metadata)
        assert log.attachments["scenario.toml"] == whole.metadata["scenario_text"]
        assert main(["replay", str(path)]) == 0
        out, err = capsys.readouterr()
        (line,) = err.splitlines()
        assert line.startswith(f"autopilot: warning: run log '{path}' is damaged: chunk 1 at byte ")
        assert line.endswith(f"read: 0 of {whole.frames} frames in 0 chunks")
        assert f"0 frames, 0.00 s simulated" in out and f"damaged: 0 of {whole.frames} frames read" in out
    p = run_cli("replay", str(path), "--json")
    assert p.returncode == 0 and len(p.stderr.splitlines()) == 1, p.stderr
    d = json.loads(p.stdout)
    assert (d["frames"], d["frames_written"], d["scenario"], d["metrics"]) == (0, whole.frames, "altitude-step", None)
    assert d["damaged"].startswith("chunk 1 at byte")


def _cuts(layout):
    out = list(range(0, 10))
    for s, e, _ in layout.records:
        out += [s, s + 1, s + 9, (s + e) // 2, e - 1, e]
    return sorted({c for c in out if c <= len(layout.blob)} | {len(layout.blob) - 1, len(layout.blob)})


def test_a_cut_anywhere_keeps_every_whole_chunk_before_it(layout, whole, tmp_path):
    n_open = 0
    for cut in _cuts(layout):
        what = f"cut at {cut} of {len(layout.blob)}"
        if cut < layout.metadata_end:
            with pytest.raises(LogError) as e:
                _read(tmp_path, layout.blob[:cut], what)
            msg = str(e.value)
            assert ("empty" in msg or "ends inside its MCAP header" in msg
                    or f"is truncated after {cut} bytes, before its" in msg), (what, msg)
            continue
        log = _read(tmp_path, layout.blob[:cut], what)
        n_open += 1
        assert log.truncated == (cut < len(layout.blob)) and log.damaged is None, (what, log.damaged)
        assert log.frames == layout.frames_before(cut), what
        assert dict(log.metadata) == dict(whole.metadata), what
        assert set(log.attachments) == {n for n, (s, e) in zip(whole.attachments, layout.attachments)
                                        if e <= cut}, what
        _same_as_written(log, whole, what)
        r = replay_log(tmp_path / "d.mcap")
        assert r.frames == log.frames and (r.truncated or cut == len(layout.blob))
    assert n_open > 5 * len(layout.chunks)


def test_bursts_of_garbage_in_one_record_never_lose_more_than_that_record(layout, whole, tmp_path):
    rng = random.Random(15)
    for i, (s, e, op) in enumerate(layout.records):
        for _ in range(2):
            width = min(16, e - s)
            at = rng.randrange(s, e - width + 1)
            bad = bytearray(layout.blob)
            bad[at:at + width] = bytes(rng.randrange(256) for _ in range(width))
            what = f"burst of {width} at {at} in record {i} (0x{op:02x})"
            log = _read(tmp_path, bytes(bad), what)
            _same_as_written(log, whole, what)
            k = layout.chunk_of(at)
            floor = whole.frames if k is None else layout.frames_before(layout.chunks[k][0])
            assert log.frames >= floor, (what, log.damaged)
            r = replay_log(tmp_path / "d.mcap")
            assert r.frames == log.frames


def test_replay_never_tracebacks_and_says_damage_in_one_line(layout, whole, tmp_path, capsys):
    """A sample of the classes above through the command line: one warning line, exit 0."""
    s0, e0 = layout.chunks[0]
    meta = next(s for s, e, op in layout.records if op == 0x0C)
    cases = {"first chunk": (s0 + 100, 0), "last chunk": (layout.chunks[-1][0] + 200, None),
             "metadata length": (meta + 4, whole.frames), "header": (12, whole.frames),
             "summary": (layout.chunks[-1][1] + 2000, whole.frames),
             "footer": (len(layout.blob) - 20, whole.frames)}
    for name, (pos, frames) in cases.items():
        bad = bytearray(layout.blob)
        bad[pos] ^= 0x40
        path = tmp_path / f"{name.replace(' ', '_')}.mcap"
        path.write_bytes(bytes(bad))
        assert main(["replay", str(path), "--json"]) == 0, name
        out, err = capsys.readouterr()
        (line,) = err.splitlines()
        assert line.startswith(f"autopilot: warning: run log '{path}' is damaged: "), (name, line)
        d = json.loads(out)
        if frames is not None:
            assert d["frames"] == frames, name
        assert main(["replay", str(path), "--csv", str(tmp_path / "x.csv")]) == 0, name
        capsys.readouterr()
    p = run_cli("replay", str(tmp_path / "metadata_length.mcap"))
    assert p.returncode == 0 and "Traceback" not in p.stderr
    (line,) = p.stderr.splitlines()
    assert "its run metadata is lost: scenario, seed and controller are unknown" in line
    assert p.stdout.startswith("(scenario unknown): ? on ?, estimator ?, seed ?")
    p = run_cli("replay", str(tmp_path / "metadata_length.mcap"), "--resim")
    assert p.returncode == 2 and p.stderr.splitlines()[-1].startswith("autopilot: error: ")
    assert "its run metadata, which holds the scenario to fly again, is lost" in p.stderr


def test_a_flipped_bit_in_the_metadata_rate_is_damage_not_a_new_time_base(real_log, tmp_path):
    blob = real_log.read_bytes()
    key = b"rate_hz"
    i = blob.index(key)
    value = blob.index(b"120.0", i)
    assert value - i < 16
    bad = bytearray(blob)
    bad[value] ^= 0x02   # '1' -> '3': 320.0 Hz, one bit
    path = tmp_path / "rate.mcap"
    path.write_bytes(bytes(bad))
    log = read_run_log(path)
    assert log.metadata["rate_hz"] == "320.0"
    assert log.rate_hz == RATE_HZ   # the time base comes from the times
    assert "fails its metadata_crc32: a value in it may be wrong" in log.damaged
    assert "rate_hz = '320.0' does not match" in log.damaged
    truth = replay_log(real_log)
    r = replay_log(path)
    assert r.sim_time_s == truth.sim_time_s
    assert r.metrics.to_dict() == truth.metrics.to_dict()

    p = run_cli("replay", str(path), "--json")
    assert p.returncode == 0, p.stderr
    assert "metadata rate_hz = '320.0'" in json.loads(p.stdout)["damaged"]
    (line,) = p.stderr.splitlines()
    assert line.startswith(f"autopilot: warning: run log '{path}' is damaged: the run metadata")

    p = run_cli("replay", str(path), "--resim")
    assert p.returncode == 1, p.stderr
    assert "topic metadata, field rate_hz: logged 320.0, re-simulated 120.0" in p.stdout


def test_a_damaged_later_chunk_keeps_the_chunks_before_it(real_log, layout, tmp_path):
    s, e = layout.chunks[2]
    bad = bytearray(layout.blob)
    bad[e - 30] ^= 0x10
    path = tmp_path / "chunk.mcap"
    path.write_bytes(bytes(bad))
    r = replay_log(path)
    assert r.damaged.startswith(f"chunk 3 at byte {s} does not read (it fails its CRC)")
    assert r.chunks == 2 and r.frames == sum(layout.chunk_frames[:2])
    full = read_run_log(real_log)
    np.testing.assert_array_equal(r.run_log["/frame"].values, full["/frame"].values[: r.frames])
    p = run_cli("replay", str(path))
    assert p.returncode == 0 and "is damaged: chunk 3" in p.stderr and "Traceback" not in p.stderr


def test_text_that_is_not_utf8_is_one_line(real_log, tmp_path):
    blob = real_log.read_bytes()
    for needle in (b"autopilot", b"scenario_name", b"profile.toml"):
        bad = bytearray(blob)
        i = blob.index(needle, 8)
        bad[i] = 0xFF
        path = tmp_path / "utf8.mcap"
        path.write_bytes(bytes(bad))
        p = run_cli("replay", str(path), "--json")
        assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
        (line,) = p.stderr.splitlines()
        assert "is damaged: " in line and "does not read" in line
