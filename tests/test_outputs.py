"""Output paths checked before any flight (issue 15, B and C): never onto an input, a link, a
FIFO, a device or nowhere; one line and exit 2; a log another run is writing is refused."""

from __future__ import annotations

import fnmatch
import os
import re
import shutil

import pytest

from autopilot.cli import main
from autopilot.errors import ConfigError, LogError
from autopilot.log.writer import RunLogWriter
from autopilot.outputs import (PART_SUFFIX, OutputFile, check_output, check_outputs, folder_lock,
                               write_output)
from tests.conftest import REPO, run_cli

SCENARIO = REPO / "scenarios" / "paper" / "altitude_step.toml"


@pytest.fixture
def scenario(tmp_path):
    p = tmp_path / "s.toml"
    shutil.copy(SCENARIO, p)
    return p


def _one_line(capsys, rc, match):
    import re

    err = capsys.readouterr().err
    assert rc == 2, err
    (line,) = err.splitlines()
    assert line.startswith("autopilot: error: ") and re.search(match, line), line
    return line


def test_run_out_onto_its_own_scenario_is_refused(scenario, capsys):
    before = scenario.read_bytes()
    rc = main(["run", str(scenario), "--out", str(scenario)])
    _one_line(capsys, rc, r"--out = .*s\.toml'.*is the input .*never overwritten")
    assert scenario.read_bytes() == before


def test_run_out_onto_what_the_run_reads_is_refused(scenario, tmp_path, capsys):
    """Not only the scenario: its gains overlay (--gains or scenario.gains), its profile and
    the profile's fuzzy rules file are inputs too."""
    gains = tmp_path / "g.toml"
    shutil.copy(REPO / "scenarios" / "tuned" / "tuned-fpid-lqr.toml", gains)
    before = gains.read_bytes()
    rc = main(["run", str(scenario), "--gains", str(gains), "--out", str(gains)])
    _one_line(capsys, rc, r"--out = .*g\.toml'.*is the input .*never overwritten")
    named = tmp_path / "named.toml"
    named.write_text(scenario.read_text().replace("seed = 1", 'seed = 1\ngains = "g.toml"'))
    rc = main(["run", str(named), "--out", str(gains)])
    _one_line(capsys, rc, r"--out = .*g\.toml'.*is the input")
    assert gains.read_bytes() == before
    rules = tmp_path / "rules.txt"
    shutil.copy(REPO / "autopilot" / "data" / "table3.txt", rules)
    prof = tmp_path / "p.toml"
    prof.write_text((REPO / "aircraft" / "c172p.toml").read_text() + '\n[fuzzy]\nrules = "rules.txt"\n')
    flown = tmp_path / "f.toml"
    flown.write_text(scenario.read_text().replace('aircraft = "c172p"', f'aircraft = "{prof}"'))
    rules_before = rules.read_bytes()
    rc = main(["run", str(flown), "--out", str(rules)])
    _one_line(capsys, rc, r"--out = .*rules\.txt'.*is the input")
    assert rules.read_bytes() == rules_before


def test_run_out_and_plot_on_one_file_is_refused(scenario, tmp_path, capsys):
    x = tmp_path / "x.png"
    rc = main(["run", str(scenario), "--out", str(x), "--plot", str(x)])
    _one_line(capsys, rc, r"--plot = .*x\.png'.*is also the --out file")
    assert not x.exists()


def test_bad_plot_is_found_before_the_flight(scenario, tmp_path, capsys):
    rc = main(["run", str(scenario), "--out", str(tmp_path / "r.mcap"), "--plot", str(tmp_path / "p.jpg")])
    _one_line(capsys, rc, r"--plot = .*p\.jpg'.*ending in \.png")
    # A folder that cannot be made (a file stands where it would be) is found before the
    # flight; a missing folder is made, as the README's first command needs (runs/).
    (tmp_path / "afile").write_text("x")
    rc = main(["run", str(scenario), "--out", str(tmp_path / "r.mcap"),
               "--plot", str(tmp_path / "afile" / "p.png")])
    _one_line(capsys, rc, r"--plot = .*afile.*is a file, expected a folder")
    assert not (tmp_path / "r.mcap").exists()
    rc = main(["run", str(scenario), "--out", str(tmp_path / "r.mcap"),
               "--plot", str(tmp_path / "new" / "p.png")])
    assert rc == 0 and (tmp_path / "new" / "p.png").read_bytes()[:4] == b"\x89PNG"


def test_replay_csv_onto_the_log_is_refused(tmp_path, capsys):
    log = tmp_path / "l.mcap"
    with RunLogWriter(log, topics={"/frame": ("h_ft",)}):
        pass
    before = log.read_bytes()
    rc = main(["replay", str(log), "--csv", str(log)])
    _one_line(capsys, rc, r"--csv = .*l\.mcap'.*is the input")
    assert log.read_bytes() == before


@pytest.mark.parametrize("kind", ["symlink", "fifo", "device", "folder"])
def test_outputs_onto_non_files_are_refused(tmp_path, scenario, capsys, kind):
    target = tmp_path / "target.csv"
    target.write_text("keep me\n")
    p = tmp_path / "out.mcap"
    if kind == "symlink":
        p.symlink_to(target)
        match = "symbolic link"
    elif kind == "fifo":
        os.mkfifo(p)
        match = "not a regular file"
    elif kind == "folder":
        p.mkdir()
        match = "is a folder"
    else:
        p = "/dev/null"
        match = "not a regular file"
    rc = main(["run", str(scenario), "--out", str(p)])
    _one_line(capsys, rc, match)
    log = tmp_path / "l.mcap"
    log.write_bytes(b"")
    rc = main(["replay", str(log), "--csv", str(p)])
    _one_line(capsys, rc, match)
    assert target.read_text() == "keep me\n"
    if kind == "symlink":
        assert os.path.islink(p)


@pytest.mark.parametrize("kind", ["symlink", "fifo", "device"])
def test_the_log_writer_itself_never_writes_into_a_non_file(tmp_path, kind):
    target = tmp_path / "target"
    target.write_text("keep me\n")
    p = tmp_path / "out.mcap"
    if kind == "symlink":
        p.symlink_to(target)
    elif kind == "fifo":
        os.mkfifo(p)
    else:
        p = "/dev/null"
    with pytest.raises(LogError, match="cannot create run log .*(symbolic link|FIFO|not a regular)"):
        RunLogWriter(p, topics={"/frame": ("h_ft",)})
    assert target.read_text() == "keep me\n"


def test_unwritable_places_are_one_line(tmp_path, scenario, capsys):
    f = tmp_path / "afile"
    f.write_text("")
    rc = main(["run", str(scenario), "--out", str(f / "x.mcap")])
    _one_line(capsys, rc, r"afile' is a file, expected a folder")
    rc = main(["run", str(scenario), "--out", "/proc/x.mcap"])
    _one_line(capsys, rc, r"--out = '/proc/x.mcap': cannot write in folder '/proc'")
    rc = main(["run", str(scenario), "--out", "/proc/nope/x.mcap"])
    _one_line(capsys, rc, r"cannot create folder '/proc/nope'")
    with pytest.raises(ConfigError, match="NUL byte"):
        check_output("--out", "a\x00b.mcap")


def test_run_from_an_unwritable_folder_refuses_the_default_path_before_flying():
    # /proc is unwritable even for root: the default runs/ path cannot be created there.
    p = run_cli("run", str(SCENARIO), cwd="/proc", timeout=60)
    assert p.returncode == 2, p.stderr
    (line,) = p.stderr.splitlines()
    assert line.startswith("autopilot: error: --out (default) = 'runs/altitude_step-fpid-lqr-seed1.mcap'")
    assert "cannot create folder 'runs'" in line


def test_a_log_another_run_is_writing_is_refused(tmp_path, scenario, capsys):
    p = tmp_path / "busy.mcap"
    with RunLogWriter(p, topics={"/frame": ("h_ft",)}) as first:
        first.write(1, 0, (1.0,))
        with pytest.raises(LogError, match="another run is writing it"):
            RunLogWriter(p, topics={"/frame": ("h_ft",)})
        rc = main(["run", str(scenario), "--out", str(p)])
        _one_line(capsys, rc, r"--out = .*busy\.mcap'.*another run is writing it")
        with pytest.raises(ConfigError, match="another run is writing it"):
            check_outputs({"--out": p})
    from autopilot.log.reader import read_run_log

    log = read_run_log(p)   # the first run's log is whole: no splice
    assert log.frames == 1 and not log.truncated


def test_campaign_out_that_cannot_be_a_folder_is_refused_before_anything(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("keep\n")
    camp = REPO / "scenarios" / "campaigns" / "paper_comparison.toml"
    rc = main(["campaign", str(camp), "--out", str(f), "-q"])
    _one_line(capsys, rc, r"--out = .*afile': is a file, expected a folder")
    rc = main(["campaign", str(camp), "--out", "/proc/nope", "-q"])
    _one_line(capsys, rc, r"--out = '/proc/nope': cannot create folder")
    assert f.read_text() == "keep\n"


# ------------------------------------------------------------------ every output file, locked
# Issue 15: the run log had an exclusive lock, the other outputs (plots, CSV, JSON, TOML,
# Markdown) had none, and some were written in place. Every one now goes through OutputFile.

def _lock_holder(path):
    """The pid holding a flock on `path` (from /proc/locks), or None."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    with open("/proc/locks") as f:
        for line in f:
            parts = line.split()
            if len(parts) > 5 and parts[1] == "FLOCK":
                maj, mnr, ino = parts[5].split(":")
                if int(ino) == st.st_ino and os.makedev(int(maj, 16), int(mnr, 16)) == st.st_dev:
                    return int(parts[4])
    return None


def _race(tmp_path, args_a, args_b, locked, timeout_s=120.0):
    """Start two `autopilot run` processes at once; stop the one that takes the lock on
    `locked` (SIGSTOP, so the race window stays open however fast the machine); the other
    must end. Returns (holder's args, holder's result, loser's result)."""
    import signal
    import subprocess
    import sys
    import time

    procs = [subprocess.Popen([sys.executable, "-m", "autopilot", "run", *a], cwd=tmp_path,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for a in (args_a, args_b)]
    try:
        deadline = time.monotonic() + timeout_s
        holder = None
        while holder is None and time.monotonic() < deadline:
            pid = _lock_holder(locked)
            holder = next((p for p in procs if p.pid == pid and p.poll() is None), None)
            if holder is None and all(p.poll() is not None for p in procs):
                break
            time.sleep(0.002)
        assert holder is not None, [p.communicate() for p in procs]
        os.kill(holder.pid, signal.SIGSTOP)
        loser = procs[1 - procs.index(holder)]
        out_l, err_l = loser.communicate(timeout=timeout_s)
        os.kill(holder.pid, signal.SIGCONT)
        out_h, err_h = holder.communicate(timeout=timeout_s)
        args_h = (args_a, args_b)[procs.index(holder)]
        return args_h, (holder.returncode, out_h, err_h), (loser.returncode, out_l, err_l)
    finally:
        for p in procs:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGCONT)
                p.kill()
                p.wait()


def _long_scenario(tmp_path, seed, duration_s=120.0):
    text = SCENARIO.read_text()
    assert "duration_s = 60.0" in text and "seed = 1" in text
    p = tmp_path / f"long{seed}.toml"
    p.write_text(text.replace("duration_s = 60.0", f"duration_s = {duration_s}")
                 .replace("seed = 1", f"seed = {seed}"))
    return p


def test_two_processes_racing_for_one_out_exactly_one_wins(tmp_path):
    from autopilot.log.reader import read_run_log

    out = tmp_path / "same.mcap"
    a = [str(_long_scenario(tmp_path, 1)), "--out", str(out)]
    b = [str(_long_scenario(tmp_path, 2)), "--out", str(out)]   # seeds tell the two apart
    args, (rc_h, _, err_h), (rc_l, out_l, err_l) = _race(tmp_path, a, b, out)
    assert rc_h == 0, err_h
    assert rc_l == 2 and out_l == "", err_l
    (line,) = err_l.splitlines()
    assert line.startswith(f"autopilot: error: --out = '{out}': another run is writing it") or \
        line.startswith(f"autopilot: error: cannot create run log '{out}': another run is writing it")
    log = read_run_log(out)   # the winner's log, whole: no splice of the two runs
    assert not log.truncated and log.damaged is None and log.frames == 120 * 120
    assert log.metadata["seed"] == ("1" if args is a else "2")
    assert sorted(x.name for x in tmp_path.iterdir()) == ["long1.toml", "long2.toml", "same.mcap"]


def test_two_processes_racing_for_one_plot_exactly_one_flies(tmp_path):
    plot = tmp_path / "p.png"
    part = tmp_path / f".p.png{PART_SUFFIX}"
    a = [str(_long_scenario(tmp_path, 1)), "--out", str(tmp_path / "a.mcap"), "--plot", str(plot)]
    b = [str(_long_scenario(tmp_path, 2)), "--out", str(tmp_path / "b.mcap"), "--plot", str(plot)]
    args, (rc_h, _, err_h), (rc_l, _, err_l) = _race(tmp_path, a, b, part)
    assert rc_h == 0, err_h
    assert rc_l == 2, err_l
    (line,) = err_l.splitlines()
    assert line == (f"autopilot: error: --plot = '{plot}': another autopilot process is writing "
                    "it; expected a file no other run is using")
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    loser_log = tmp_path / ("b.mcap" if args is a else "a.mcap")
    assert not loser_log.exists() and not part.exists()   # refused before it flew


def _hold(path, ready, go, payload):
    with OutputFile("--plot", path) as out:
        ready.set()
        go.wait(60)
        out.write(payload)


def _hold_until_killed(path, ready):
    import time

    with OutputFile(None, path) as out:
        out.commit(lambda f: (f.write(b"half"), f.flush(), ready.set(), time.sleep(600)))


def test_a_second_writer_of_one_file_is_refused_while_the_first_holds_it(tmp_path):
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    target = tmp_path / "p.png"
    target.write_bytes(b"old")
    ready, go = ctx.Event(), ctx.Event()
    p = ctx.Process(target=_hold, args=(target, ready, go, b"new, whole"))
    p.start()
    try:
        assert ready.wait(60)
        with pytest.raises(ConfigError, match=r"^--plot = '.*p\.png': another autopilot process "
                                              r"is writing it; expected a file no other run"):
            OutputFile("--plot", target)
        with pytest.raises(ConfigError, match=r"another autopilot process is writing it"):
            write_output(None, target, b"mine")
        assert target.read_bytes() == b"old"     # the holder has not committed yet
    finally:
        go.set()
        p.join(60)
    assert p.exitcode == 0
    assert target.read_bytes() == b"new, whole"
    assert [x.name for x in tmp_path.iterdir()] == ["p.png"]
    write_output("--plot", target, b"again")      # free once the holder is done
    assert target.read_bytes() == b"again"


def test_a_writer_killed_mid_write_leaves_the_old_file_and_a_part_the_next_takes_over(tmp_path):
    import multiprocessing
    import signal

    ctx = multiprocessing.get_context("fork")
    target = tmp_path / "summary.json"
    target.write_text("{}\n")
    ready = ctx.Event()
    p = ctx.Process(target=_hold_until_killed, args=(target, ready))
    p.start()
    assert ready.wait(60)
    os.kill(p.pid, signal.SIGKILL)
    p.join(60)
    part = tmp_path / f".summary.json{PART_SUFFIX}"
    assert part.read_bytes() == b"half" and target.read_text() == "{}\n"
    write_output(None, target, '{"runs": 1}\n')
    assert target.read_text() == '{"runs": 1}\n' and not part.exists()


def _rewrite(path, n, tag):
    import hashlib

    from autopilot.errors import ConfigError as Busy

    for i in range(n):
        body = bytes([(i + tag) % 256]) * (1 << 20)
        data = hashlib.sha256(body).hexdigest().encode() + b"\n" + body
        while True:
            try:
                write_output(None, path, data)
                break
            except Busy:
                pass


def test_a_reader_never_sees_half_a_file_while_two_processes_rewrite_it(tmp_path):
    import hashlib
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    target = tmp_path / "big.csv"
    write_output(None, target, b"0" * 64 + b"\n")
    writers = [ctx.Process(target=_rewrite, args=(target, 25, tag)) for tag in (0, 100)]
    for w in writers:
        w.start()
    reads = 0
    while any(w.is_alive() for w in writers) or reads < 10:
        head, _, body = target.read_bytes().partition(b"\n")
        assert head == b"0" * 64 or head == hashlib.sha256(body).hexdigest().encode(), reads
        reads += 1
    for w in writers:
        w.join(60)
        assert w.exitcode == 0
    assert reads > 10 and sorted(x.name for x in tmp_path.iterdir()) == ["big.csv"]


def _hold_folder(folder, ready, go):
    with folder_lock("--out", folder):
        ready.set()
        go.wait(120)


@pytest.mark.parametrize("command", ["campaign", "paper", "tune"])
def test_a_second_command_into_one_output_folder_is_refused(tmp_path, capsys, command):
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    out = tmp_path / "dir"
    camp = REPO / "scenarios" / "campaigns" / "tune_train.toml"
    held = out / "tune-fpid-lqr-evaluations" if command == "tune" else out
    held.mkdir(parents=True)
    argv = {"campaign": ["campaign", str(camp), "--out", str(out), "-q"],
            "paper": ["paper", "--out", str(out)],
            "tune": ["tune", str(camp), "--controller", "fpid-lqr", "--out", str(out), "-q"]}
    ready, go = ctx.Event(), ctx.Event()
    p = ctx.Process(target=_hold_folder, args=(held, ready, go))
    p.start()
    try:
        assert ready.wait(60)
        rc = main(argv[command])
        _one_line(capsys, rc, rf"--out = '{held}': another autopilot command is writing into "
                              "this folder")
    finally:
        go.set()
        p.join(60)
    assert sorted(x.name for x in out.iterdir()) == (["tune-fpid-lqr-evaluations"]
                                                     if command == "tune" else [])


def test_a_plot_commit_never_replaces_a_link_put_there_meanwhile(tmp_path):
    keep = tmp_path / "keep.txt"
    keep.write_text("keep me\n")
    target = tmp_path / "p.png"
    with OutputFile("--plot", target) as out:
        target.symlink_to(keep)          # after the check, before the write
        with pytest.raises(ConfigError, match=r"--plot = .*p\.png': is a symbolic link"):
            out.write(b"png")
    assert keep.read_text() == "keep me\n" and os.path.islink(target)
    assert not (tmp_path / f".p.png{PART_SUFFIX}").exists()


def test_a_reservation_for_nothing_leaves_no_folder(tmp_path):
    with OutputFile("--plot", tmp_path / "a" / "b" / "p.png"):
        assert (tmp_path / "a" / "b").is_dir()
    assert list(tmp_path.iterdir()) == []


# The writers of the command line: every call that writes a file, by module. A new writer
# must go through autopilot.outputs (or be added here with its reason).
_WRITES = re.compile(r"\.write_text\(|\.write_bytes\(|savefig\((?!f\b)|open\([^)]*[\"'][wax]b?\+?[\"']"
                     r"|os\.replace\(|mkstemp\(|os\.open\((?!os\.devnull)(?![^\n]*O_RDONLY)")
_ALLOWED = {
    "autopilot/outputs.py": "the one place output files are written (OutputFile, probes)",
    "autopilot/log/writer.py": "the run log: streamed in place under its own flock (a killed run "
                               "leaves a readable log)",
    "autopilot/bench.py": "the log benchmark's temporary files (mcap's own writer, compared)",
    "autopilot/campaign/executor.py": "results.csv: an append-only journal, under the campaign's "
                                  "folder_lock",
    "autopilot/campaign/worker.py": "a run log's .part renamed once whole (the writer locks it)",
    "autopilot/files.py": "the caches' entries (trims, gain schedules, fuzzy surfaces): private "
                          "temporary files renamed whole (write_npz)",
}


def test_every_file_the_command_line_writes_goes_through_outputs():
    found = {}
    for path in sorted((REPO / "autopilot").rglob("*.py")):
        rel = path.relative_to(REPO).as_posix()
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if _WRITES.search(line.split("#", 1)[0]):
                found.setdefault(rel, []).append(f"{n}: {line.strip()}")
    stray = {f: lines for f, lines in found.items() if f not in _ALLOWED}
    assert not stray, stray
    assert set(found) == set(_ALLOWED)   # and each allowed module still writes something


# ------------------------------------------------------------ folder outputs: never a user's file
def test_a_folder_command_never_replaces_a_file_it_did_not_write(tmp_path):
    """`autopilot paper --out docs` would replace the user's docs/REPORT.md, and a campaign
    into a folder of notes its summary.json: refused before anything is written (no ledger,
    no campaign.id left), one line naming the file. Files an autopilot command wrote there
    (listed in DIR/.autopilot-outputs) are replaced as before."""
    from autopilot.outputs import LEDGER_NAME, claim_outputs

    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "REPORT.md").write_text("my notes\n")
    p = run_cli("paper", "--out", str(docs))
    assert p.returncode == 2
    (line,) = p.stderr.splitlines()
    assert "holds REPORT.md, which no autopilot command wrote there" in line, line
    assert sorted(f.name for f in docs.iterdir()) == ["REPORT.md"]
    assert (docs / "REPORT.md").read_text() == "my notes\n"

    camp = tmp_path / "camp"
    camp.mkdir()
    (camp / "summary.json").write_text('{"mine": 1}\n')
    src = REPO / "scenarios" / "campaigns" / "tune_holdout.toml"
    p = run_cli("campaign", str(src), "--out", str(camp), "-q")
    assert p.returncode == 2 and "holds summary.json, which no autopilot" in p.stderr, p.stderr
    assert sorted(f.name for f in camp.iterdir()) == ["summary.json"]

    # The ledger: a pattern recorded once is the command's to replace next time.
    own = tmp_path / "own"
    own.mkdir()
    claim_outputs("--out", own, ("REPORT.md", "fig*.png"))
    (own / "REPORT.md").write_text("a report\n")
    (own / "fig01.png").write_bytes(b"png")
    claim_outputs("--out", own, ("REPORT.md", "fig*.png"))         # its own files: accepted
    assert (own / LEDGER_NAME).read_text() == "REPORT.md\nfig*.png\n"
    (own / "tuned-pid.toml").write_text("[pid]\n")
    with pytest.raises(ConfigError, match=r"holds tuned-pid\.toml, which no autopilot command"):
        claim_outputs("--out", own, ("tuned-pid.toml",))
    # The shipped report and overlays carry their ledgers: they are regenerated in place.
    for folder, names in (("scenarios/paper/report", ("REPORT.md", "claims.csv", "fig*.png")),
                          ("scenarios/tuned", ("tuned-tecs.toml",))):
        listed = (REPO / folder / LEDGER_NAME).read_text().splitlines()
        for name in names:
            for f in (REPO / folder).glob(name):
                assert any(fnmatch.fnmatchcase(f.name, pt) for pt in listed), f
