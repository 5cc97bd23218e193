"""Tests of autopilot.replay: replayed metrics equal the run's, determinism, --resim, crash
recovery, bad logs, CSV and --compare (issue 5), on real JSBSim runs and real processes."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from autopilot.cli import main
from autopilot.log.writer import DEFAULT_CHUNK_SIZE_BYTES, RESERVED_METADATA_KEYS, RunLogWriter
from autopilot.log.reader import read_run_log
from autopilot.metrics import format_metrics_table
from autopilot.replay import (
    FRAME_TOPIC,
    compare_logs,
    csv_names,
    frame_columns,
    frame_metrics,
    logged_command_limits,
    replay_log,
)
from tests.conftest import REPO, run_cli

SCENARIO = REPO / "scenarios" / "paper" / "altitude_step.toml"
RATE_HZ = 120.0


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """One `autopilot run --json` of the paper's altitude step, as a user runs it."""
    d = tmp_path_factory.mktemp("flown")
    path = d / "alt.mcap"
    p = run_cli("run", str(SCENARIO), "--json", "--out", str(path), cwd=d)
    assert p.returncode == 0, p.stderr
    return path, json.loads(p.stdout)


def _payloads(path):
    """Every message of a file through the mcap library: (topic, sequence, times, bytes)."""
    with open(path, "rb") as f:
        return [(c.topic, m.sequence, m.log_time, m.publish_time, m.data)
                for _, c, m in make_reader(f).iter_messages(log_time_order=False)]


def _frames_per_chunk():
    """The writer closes a chunk at the first frame past its size: ceil(size / message)."""
    from autopilot.loop import FRAME_FIELDS

    message = 1 + 8 + 2 + 4 + 8 + 8 + 4 + 8 * len(FRAME_FIELDS)   # Message record, CDR body
    return math.ceil(DEFAULT_CHUNK_SIZE_BYTES / message)


def test_frame_topic_is_the_one_the_loop_writes():
    from autopilot.loop import FRAME_TOPIC as loop_topic

    assert FRAME_TOPIC == loop_topic


def test_replay_gives_the_metrics_run_printed(flown):
    path, ran = flown
    p = run_cli("replay", str(path), "--json")
    assert p.returncode == 0, p.stderr
    replayed = json.loads(p.stdout)
    assert set(ran) <= set(replayed)
    for key in ran:
        if key != "wall_time_s":   # a log holds no wall-clock time; this is the replay's
            assert replayed[key] == ran[key], key
    assert replayed["metrics"]["h_ft"]["settling_time_s"] is not None   # something measured
    assert replayed["truncated"] is False and replayed["frames"] == 7200
    assert replayed["last_t_s"] == pytest.approx(7199 / RATE_HZ, abs=1e-9)
    assert p.stderr == ""


def test_one_seed_gives_identical_payloads_in_one_process_and_across(flown, tmp_path):
    """Two in-process runs and the CLI's run in another process: the same bytes."""
    from autopilot.loop import run_scenario
    from autopilot.scenario import load_scenario

    path, _ = flown
    s = load_scenario(SCENARIO)
    r1 = run_scenario(s, log_path=tmp_path / "one.mcap")
    r2 = run_scenario(s, log_path=tmp_path / "two.mcap")
    cli = _payloads(path)
    assert len(cli) == 7200
    assert _payloads(tmp_path / "one.mcap") == cli
    assert _payloads(tmp_path / "two.mcap") == cli
    # Nothing else in the file varies either (no wall-clock time anywhere).
    assert (tmp_path / "one.mcap").read_bytes() == (tmp_path / "two.mcap").read_bytes()
    # The table `replay` prints is the one of this process's run of the same seed.
    p = run_cli("replay", str(path))
    assert p.returncode == 0, p.stderr
    assert format_metrics_table(r1.metrics) in p.stdout
    assert r1.metrics == r2.metrics


def test_resim_reports_identical(flown):
    path, _ = flown
    p = run_cli("replay", str(path), "--resim")
    assert p.returncode == 0, p.stdout + p.stderr
    assert p.stdout.startswith("identical: 7200 frames of /frame")
    assert "runs" not in os.listdir(path.parent)   # the re-simulation wrote elsewhere


def _rewrite(src, dst, *, frame, field, new_metadata):
    """Copy a run log with the mcap library's own writer, one /frame value changed.

    Returns the (old, new) value. The copy is a valid MCAP file in its own right (zstd
    chunks, CRCs): the mcap reader checks it below.
    """
    fields = read_run_log(src).topics[FRAME_TOPIC].fields
    offset = 4 + 8 * fields.index(field)
    changed = None
    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        reader = make_reader(f_in)
        w = Writer(f_out)
        w.start(profile="", library="test rewrite")
        schemas, channels = {}, {}
        for _, c, m in reader.iter_messages(log_time_order=False):
            if c.id not in channels:
                s = reader.get_summary().schemas[c.schema_id]
                schemas[c.id] = w.register_schema(s.name, s.encoding, s.data)
                channels[c.id] = w.register_channel(c.topic, c.message_encoding, schemas[c.id])
            data = m.data
            if c.topic == FRAME_TOPIC and m.sequence == frame + 1:
                old = struct.unpack_from("<d", data, offset)[0]
                bits = struct.unpack("<Q", struct.pack("<d", old))[0] ^ 1   # last mantissa bit
                new = struct.unpack("<d", struct.pack("<Q", bits))[0]
                data = data[:offset] + struct.pack("<d", new) + data[offset + 8:]
                changed = (old, new)
            w.add_message(channels[c.id], m.log_time, data, m.publish_time, m.sequence)
        for rec in reader.iter_metadata():
            w.add_metadata(rec.name, {**rec.metadata, **new_metadata})
        for a in reader.iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        w.finish()
    return changed


def test_resim_reports_the_first_altered_frame_and_another_version(flown, tmp_path):
    path, _ = flown
    altered = tmp_path / "altered.mcap"
    old, new = _rewrite(path, altered, frame=1000, field="theta_rad",
                        new_metadata={"autopilot_version": "0.0.0-test"})
    assert old != new and abs(new - old) < 1e-15
    # Still a valid MCAP file for the mcap library (CRCs checked), and for our reader.
    assert len(_payloads(altered)) == 7200
    log = read_run_log(altered)
    assert not log.truncated and log.frames == 7200
    p = run_cli("replay", str(altered), "--resim")
    assert p.returncode == 1, p.stdout + p.stderr
    assert p.stdout.strip() == (
        f"differs at frame 1000 (t = {1000 / RATE_HZ:.6f} s), topic /frame, field theta_rad: "
        f"logged {new!r}, re-simulated {old!r}")
    assert "written by autopilot 0.0.0-test with jsbsim" in p.stderr
    assert "Traceback" not in p.stderr


def test_sigkilled_run_is_replayed_up_to_its_last_chunk(flown, tmp_path):
    """A 1,800 s run killed once 6 chunks are on disk: every frame of the complete chunks.
    (1,800 s: the whole flight takes a few seconds now, and a kill that lands late must still
    land in it.)"""
    long = tmp_path / "long.toml"
    text = SCENARIO.read_text()
    assert "duration_s = 60.0" in text
    long.write_text(text.replace("duration_s = 60.0", "duration_s = 1800.0"))
    out = tmp_path / "killed.mcap"
    (tmp_path / "tmp").mkdir()      # its JSBSim folder, which a SIGKILL leaves, kept in here
    proc = subprocess.Popen([sys.executable, "-m", "autopilot", "run", str(long), "--out", str(out)],
                            cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "TMPDIR": str(tmp_path / "tmp")})
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and proc.poll() is None:
            if out.exists() and out.stat().st_size > 0:
                try:
                    if read_run_log(out).chunks >= 6:
                        break
                except Exception:   # noqa: BLE001 - the header may still be half written
                    pass
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL   # killed mid-run, not finished

    log = read_run_log(out)
    per_chunk = _frames_per_chunk()
    assert per_chunk == 57   # 16 KiB chunks of 291-byte frames (32 fields since issues 9-10: 0.48 s)
    assert log.truncated and log.chunks >= 6
    assert log.frames == log.chunks * per_chunk < 1800 * RATE_HZ

    p = run_cli("replay", str(out), "--json")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["truncated"] is True and r["frames"] == log.frames
    assert r["chunks"] == log.chunks
    assert r["last_t_s"] == pytest.approx((log.frames - 1) / RATE_HZ, abs=1e-9)
    assert r["sim_time_s"] == log.frames * (1.0 / RATE_HZ) and r["terminated"] is None
    (line,) = p.stderr.splitlines()
    assert line == (
        f"autopilot: warning: run log '{out}' is truncated (no MCAP footer: the writer stopped "
        f"mid-run): {log.frames} frames in {log.chunks} complete chunks recovered, up to "
        f"t = {(log.frames - 1) / RATE_HZ:.3f} s of 1800 s; each chunk holds {per_chunk} frames "
        f"({per_chunk * r['sim_time_s'] / r['frames']:.2f} s), at most one chunk after that was lost")
    # The frames recovered are the first frames of the same seed's complete run: the 60 s one,
    # or, when the kill landed past 60 s (a loaded machine: a compiled call flies 4,096 frames
    # between the poll's reads), a complete run long enough to hold them.
    full_path = flown[0]
    if log.frames > 60.0 * RATE_HZ:
        seconds = math.ceil(log.frames / RATE_HZ) + 1.0
        cover = tmp_path / "cover.toml"
        cover.write_text(text.replace("duration_s = 60.0", f"duration_s = {seconds}"))
        full_path = tmp_path / "cover.mcap"
        q = run_cli("run", str(cover), "--out", str(full_path), cwd=tmp_path)
        assert q.returncode == 0, q.stderr
    full = read_run_log(full_path)
    assert not full.truncated and full.frames >= log.frames
    assert compare_logs(log, full) is None
    np.testing.assert_array_equal(log[FRAME_TOPIC].values,
                                  full[FRAME_TOPIC].values[: log.frames])
    # What can be measured is measured: the metrics of those first frames of the full run.
    first = {k: v[: log.frames] for k, v in frame_columns(full).items()}
    expected = frame_metrics(first, commands=logged_command_limits(full)).to_dict()
    assert r["metrics"] == json.loads(json.dumps(expected))
    assert r["metrics"]["h_ft"]["iae"] > 0.0   # the 5 s step is in the record


def _other_tool_mcap(path):
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="someone else")
        sid = w.register_schema("pose", "jsonschema", b"{}")
        cid = w.register_channel("/pose", "json", sid)
        w.add_message(cid, 0, b"{}", 0)
        w.finish()


def _no_frame_topic(path):
    with RunLogWriter(path, topics={"/other": ("x_ft",)}, metadata={"seed": "1"}) as log:
        log.write(1, 0, (1.0,))


@pytest.mark.parametrize("make,message", [
    (lambda p: p.write_text("t_s,h_ft\n0,5000\n"), r"is not an MCAP file: it does not start"),
    (lambda p: p.write_bytes(b""), r"is empty \(0 bytes\)"),
    (_other_tool_mcap, r"is an MCAP file but not an autopilot run log: .*'someone else'"),
    (_no_frame_topic, r"has no topic '/frame'; it has \['/other'\]"),
    (None, r"does not exist"),
], ids=["not-mcap", "empty", "other-tool", "no-frame-topic", "missing"])
def test_bad_logs_exit_2_with_one_line(tmp_path, make, message):
    import re

    path = tmp_path / "bad.mcap"
    if make is not None:
        make(path)
    p = run_cli("replay", str(path), "--json")
    assert p.returncode == 2 and p.stdout == ""
    (line,) = p.stderr.splitlines()
    assert line.startswith("autopilot: error: ")
    assert re.search(message, line), line


def test_usage_errors_exit_2(capsys, flown):
    path = str(flown[0])
    assert main(["replay"]) == 2
    assert "expected a run log (RUN.mcap) or --compare" in capsys.readouterr().err
    assert main(["replay", "--compare", path, path, "--resim"]) == 2
    assert "--resim and --csv take one log" in capsys.readouterr().err
    assert main(["replay", path, "--csv", str(Path(path).parent / "no" / "x.csv")]) == 2
    err = capsys.readouterr().err
    assert "--csv = " in err and "/no' does not exist; expected an existing folder" in err


def test_csv_has_a_row_a_frame_and_every_field(flown, tmp_path):
    from autopilot.loop import FRAME_FIELDS

    path, _ = flown
    out = tmp_path / "frames.csv"
    p = run_cli("replay", str(path), "--csv", str(out), "--plot", str(tmp_path / "run.png"))
    assert p.returncode == 0, p.stderr
    with open(out, newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["t_s", *FRAME_FIELDS]
    assert len(rows) == 1 + 7200
    data = frame_columns(read_run_log(path))
    got = np.array(rows[1:], dtype=float)
    np.testing.assert_array_equal(got[:, 0], np.arange(7200) * (1.0 / RATE_HZ))   # repr: exact
    np.testing.assert_array_equal(got[:, 1:], np.column_stack([data[f] for f in FRAME_FIELDS]))
    assert sorted(os.listdir(tmp_path)) == ["frames.csv", "run.png"]   # no temporary left
    assert (tmp_path / "run.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_extra_topics_are_exported_with_clashes_prefixed(flown, tmp_path):
    """The estimator's /measurement and /estimate topics, written through RunLogWriter."""
    path, ran = flown
    src = read_run_log(path)
    n = src.frames
    rng = np.random.default_rng(5)
    extra = {"/measurement": ("theta_rad", "h_ft"),
             "/estimate": ("theta_rad", "h_ft", "adaptive_factor")}
    values = {t: rng.normal(size=(n, len(f))) for t, f in extra.items()}
    values["/estimate"][::2] = np.nan   # frames on which the estimate topic carries NaN
    dst = tmp_path / "with_estimate.mcap"
    frame = src[FRAME_TOPIC]
    with RunLogWriter(dst, topics={FRAME_TOPIC: frame.fields, **extra},
                      metadata={k: v for k, v in src.metadata.items()
                                if k not in RESERVED_METADATA_KEYS},
                      attachments=dict(src.attachments)) as log:
        rows = frame.values.tolist()
        for k in range(n):
            t_ns = int(frame.t_ns[k])
            log.write(1, t_ns, rows[k])
            for i, topic in enumerate(extra, start=2):
                if topic == "/measurement" and k % 3 == 1:
                    continue   # a frame without a measurement: an empty cell
                log.write(i, t_ns, values[topic][k].tolist())

    r = replay_log(dst)
    assert r.metrics.to_dict() == ran["metrics"]   # extra topics change nothing measured
    out = tmp_path / "x.csv"
    assert main(["replay", str(dst), "--csv", str(out)]) == 0
    with open(out, newline="") as f:
        rows = list(csv.reader(f))
    header = rows[0]
    assert header[: 1 + len(frame.fields)] == ["t_s", *frame.fields]
    assert header[1 + len(frame.fields):] == [
        "measurement.theta_rad", "measurement.h_ft",
        "estimate.theta_rad", "estimate.h_ft", "adaptive_factor"]
    assert len(rows) == 1 + n
    col = header.index("measurement.h_ft")
    assert rows[2][col] == "" and rows[3][col] == repr(float(values["/measurement"][2, 1]))
    assert rows[2][header.index("adaptive_factor")] == repr(float(values["/estimate"][1, 2]))
    assert csv_names(["t_s", "h_ft", "/a/b/h_ft", "/c/x"]) == {
        "t_s": "t_s", "h_ft": "h_ft", "/a/b/h_ft": "a.b.h_ft", "/c/x": "x"}
    # A log that lacks a topic the other has is a difference at frame 0.
    d = compare_logs(src, read_run_log(dst))
    assert (d.frame, d.topic, d.field) == (0, "/measurement", "(topic)")
    assert (d.logged, d.resimulated) == ("absent", f"{n - n // 3} messages")


def test_compare_prints_both_runs_side_by_side(flown, tmp_path):
    from autopilot.loop import run_scenario
    from autopilot.scenario import load_scenario

    path, ran = flown
    other = tmp_path / "fpid.mcap"
    r = run_scenario(load_scenario(SCENARIO), controller="fpid", log_path=other)
    png = tmp_path / "cmp.png"
    p = run_cli("replay", "--compare", str(path), str(other), "--plot", str(png))
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    header = next(line for line in lines if line.startswith("signal"))
    assert header.split()[-2:] == ["fpid-lqr", "fpid"]
    assert format_metrics_table({"fpid-lqr": replay_log(path).metrics, "fpid": r.metrics}) in p.stdout
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    p = run_cli("replay", "--compare", str(path), str(other), "--json")
    out = json.loads(p.stdout)
    assert out["labels"] == ["fpid-lqr", "fpid"]
    assert out["runs"][0]["metrics"] == ran["metrics"]
    assert out["runs"][1]["metrics"] == json.loads(json.dumps(r.metrics.to_dict()))


def test_terminated_run_replays_its_reason_and_resimulates(tmp_path, capsys):
    """A stall ends the run early: the /events topic carries the reason, --resim checks it."""
    from autopilot.loop import run_scenario
    from autopilot.scenario import load_scenario

    s = load_scenario(REPO / "scenarios" / "paper" / "elevator_step_throttle_fixed.toml")
    # -0.3 nose-up stalls the c172p wings level (test_loop.test_stall_terminates).
    r = run_scenario(s.with_options(**{"override.2.value": -0.3}), log_path=tmp_path / "stall.mcap")
    assert r.terminated == "stall" and r.frames < s.frames
    x = replay_log(r.log)
    ran, replayed = r.as_dict(), x.as_dict()
    assert {k: replayed[k] for k in ran if k != "wall_time_s"} == {
        k: v for k, v in ran.items() if k != "wall_time_s"}
    assert replayed["terminated"] == "stall" and replayed["truncated"] is False
    assert main(["replay", r.log, "--resim", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out == {"identical": True, "difference": None, "frames_compared": r.frames,
                   "topics": ["/frame"], "warnings": []}


def test_resim_flies_the_fuzzy_rules_stored_in_the_log(tmp_path):
    """A profile's fuzzy.rules file is not in its text: the log keeps its contents, and
    --resim flies those rules again bit for bit, once the file has changed or gone (issue 12)."""
    from tests.test_fuzzy_profile import RULES, _fuzzy_toml, _profile

    prof = _profile(tmp_path, _fuzzy_toml())
    scenario = tmp_path / "s.toml"
    text = SCENARIO.read_text().replace('aircraft = "c172p"', f'aircraft = "{prof}"')
    scenario.write_text(text.replace("duration_s = 60.0", "duration_s = 20.0"))
    log = tmp_path / "custom.mcap"
    p = run_cli("run", str(scenario), "--out", str(log), cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert read_run_log(log).attachments["fuzzy_rules.txt"] == RULES
    p = run_cli("replay", str(log), "--resim", cwd=tmp_path)
    assert p.returncode == 0 and p.stdout.startswith("identical: 2400 frames"), p.stdout + p.stderr
    assert p.stderr == ""
    # Other rules fly otherwise ...
    (tmp_path / "rules.txt").write_text(RULES.replace("Z,Z,NB", "PB,Z,NB"))
    other = tmp_path / "other.mcap"
    assert run_cli("run", str(scenario), "--out", str(other), cwd=tmp_path).returncode == 0
    assert compare_logs(read_run_log(log), read_run_log(other)) is not None
    # ... but --resim flies the log's, and says the file differs.
    p = run_cli("replay", str(log), "--resim", cwd=tmp_path)
    assert p.returncode == 0 and p.stdout.startswith("identical: 2400 frames"), p.stdout + p.stderr
    (line,) = p.stderr.splitlines()
    assert "differs from the one stored" in line and "re-simulated with the stored rules" in line
    (tmp_path / "rules.txt").unlink()
    p = run_cli("replay", str(log), "--resim", cwd=tmp_path)
    assert p.returncode == 0 and p.stdout.startswith("identical: 2400 frames"), p.stdout + p.stderr
    assert "is gone or unreadable" in p.stderr
