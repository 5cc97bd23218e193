"""Damaged run logs (issue 15, D and F): bits flipped, bytes set and the file cut in every
region of a real log (header, schemas and channels, metadata, attachments, chunks, summary,
footer). Replay never raises anything but the package's one-line error, never reports a
wrong time base silently, and keeps the good chunks before a damaged one."""

from __future__ import annotations

import json
import random
import shutil

import numpy as np
import pytest
from mcap.reader import make_reader

from autopilot.errors import AutopilotError
from autopilot.logread import read_run_log
from autopilot.replay import replay_log
from tests.conftest import REPO, run_cli

RATE_HZ = 120.0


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


def _regions(path):
    """Byte ranges (start, end) of each region of the file, from its own summary."""
    blob = path.read_bytes()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        footer = reader.get_footer() if hasattr(reader, "get_footer") else None
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    meta = next(iter(summary.metadata_indexes))
    atts = sorted(summary.attachment_indexes, key=lambda a: a.offset)
    summary_start = footer.summary_start if footer is not None else chunks[-1].chunk_start_offset + chunks[-1].chunk_length
    regions = {
        "header": (0, 40),
        "schemas_channels": (40, meta.offset),
        "metadata": (meta.offset, meta.offset + meta.length),
        "attachments": (atts[0].offset, atts[-1].offset + atts[-1].length),
        "first_chunk": (chunks[0].chunk_start_offset, chunks[0].chunk_start_offset + chunks[0].chunk_length),
        "later_chunks": (chunks[1].chunk_start_offset, chunks[-1].chunk_start_offset + chunks[-1].chunk_length),
        "summary": (summary_start, len(blob) - 8 - 29),
        "footer": (len(blob) - 8 - 29, len(blob)),
    }
    return blob, regions, len(chunks)


def _damage(blob, rng, start, end):
    b = bytearray(blob)
    pos = rng.randrange(start, end)
    how = rng.choice(("flip", "ff", "cut"))
    if how == "flip":
        b[pos] ^= 1 << rng.randrange(8)
    elif how == "ff":
        b[pos] = 0xFF
    else:
        del b[pos:]
    return bytes(b), f"{how}@{pos}"


def test_damage_anywhere_gives_a_result_or_one_line_and_never_a_silent_time_base(real_log, tmp_path):
    blob, regions, n_chunks = _regions(real_log)
    assert n_chunks >= 3
    truth = replay_log(real_log)
    assert truth.damaged is None and truth.run_log.rate_hz == RATE_HZ
    rng = random.Random(15)
    out = tmp_path / "d.mcap"
    seen = {}
    for name, (start, end) in regions.items():
        assert end > start, name
        for _ in range(40):
            data, how = _damage(blob, rng, start, end)
            out.write_bytes(data)
            try:
                r = replay_log(out)
            except AutopilotError as err:
                assert "\n" not in str(err), (name, how, str(err))
                seen.setdefault(name, set()).add("refused")
                continue
            # Whatever is returned has a right time base or says it is damaged.
            frames = r.data["t_s"]
            ok_clock = r.run_log.rate_hz == RATE_HZ and np.array_equal(
                frames, np.arange(len(frames)) * (1.0 / RATE_HZ))
            assert ok_clock or r.damaged, (name, how)
            if r.frames < truth.frames:
                assert r.truncated or r.damaged, (name, how)
            seen.setdefault(name, set()).add("damaged" if r.damaged else "read")
    assert set(seen) == set(regions)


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
    assert "rate_hz = '320.0' does not match" in log.damaged
    truth = replay_log(real_log)
    r = replay_log(path)
    assert r.sim_time_s == truth.sim_time_s
    assert r.metrics.to_dict() == truth.metrics.to_dict()

    p = run_cli("replay", str(path), "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["damaged"].startswith("metadata rate_hz = '320.0'")
    (line,) = p.stderr.splitlines()
    assert line.startswith(f"autopilot: warning: run log '{path}' is damaged: metadata rate_hz")

    p = run_cli("replay", str(path), "--resim")
    assert p.returncode == 1, p.stderr
    assert "topic metadata, field rate_hz: logged 320.0, re-simulated 120.0" in p.stdout


def test_a_damaged_later_chunk_keeps_the_chunks_before_it(real_log, tmp_path):
    blob, regions, n_chunks = _regions(real_log)
    with open(real_log, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    c = chunks[2]
    bad = bytearray(blob)
    bad[c.chunk_start_offset + c.chunk_length - 30] ^= 0x10
    path = tmp_path / "chunk.mcap"
    path.write_bytes(bytes(bad))
    r = replay_log(path)
    assert r.damaged.startswith("chunk 3 (at byte")
    assert r.chunks == 2 and 0 < r.frames < replay_log(real_log).frames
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
        assert p.returncode in (0, 2) and "Traceback" not in p.stderr, p.stderr
        assert len(p.stderr.splitlines()) == 1, p.stderr
    shutil.rmtree(tmp_path, ignore_errors=True)
