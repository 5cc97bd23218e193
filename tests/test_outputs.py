"""Output paths checked before any flight (issue 15, B and C): never onto an input, a link, a
FIFO, a device or nowhere; one line and exit 2; a log another run is writing is refused."""

from __future__ import annotations

import os
import shutil

import pytest

from autopilot.cli import main
from autopilot.errors import ConfigError, LogError
from autopilot.log import RunLogWriter
from autopilot.outputs import check_output, check_outputs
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
    from autopilot.logread import read_run_log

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
