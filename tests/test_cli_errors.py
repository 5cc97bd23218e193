"""Inputs that used to end in a traceback (issue 15, D): one line and exit 2, or valid JSON."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import pytest

from autopilot.cli import main
from autopilot.errors import ConfigError
from autopilot.outputs import finite_json, json_text
from tests.conftest import REPO, run_cli, trimmed_model

SCENARIO = REPO / "scenarios" / "paper" / "altitude_step.toml"


def _no_step(tmp_path, duration_s):
    text = SCENARIO.read_text()
    block = '[[reference]]\nsignal = "h_ft"\nkind = "step"\nt_s = 5.0\nchange = 100.0\n'
    assert block in text
    p = tmp_path / "short.toml"
    p.write_text(text.replace(block, "").replace("duration_s = 60.0", f"duration_s = {duration_s}"))
    return p


def test_run_json_of_under_three_frames_has_null_metrics(tmp_path):
    p = run_cli("run", str(_no_step(tmp_path, 0.01)), "--json", "--out", str(tmp_path / "r.mcap"))
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["frames"] == 1 and r["metrics"] is None
    p = run_cli("replay", str(tmp_path / "r.mcap"), "--json")
    assert p.returncode == 0 and json.loads(p.stdout)["metrics"] is None


def test_non_finite_values_are_null_in_json():
    doc = {"a": math.inf, "b": [1.0, -math.inf, {"c": math.nan}], "d": (2, "x")}
    assert finite_json(doc) == {"a": None, "b": [1.0, None, {"c": None}], "d": [2, "x"]}
    assert json.loads(json_text(doc)) == finite_json(doc)


@pytest.mark.parametrize("text", ["x = " + "[" * 500 + "]" * 500,
                                  "[scenario]\nname = " + "{a = " * 300 + "1" + "}" * 300])
def test_deeply_nested_toml_is_one_line(tmp_path, capsys, text):
    p = tmp_path / "deep.toml"
    p.write_text(text)
    assert main(["run", str(p)]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"autopilot: error: {p}: ") and "nested" in line


def test_a_nul_byte_in_a_path_is_one_line(capsys):
    assert main(["run", "s\x00.toml"]) == 2
    assert main(["replay", "l\x00.mcap"]) == 2
    assert main(["campaign", "c\x00.toml"]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 3 and all("NUL byte" in ln for ln in lines)


@pytest.mark.parametrize("args,match", [(["--repeats", "0"], "--repeats: '0': expected at least 1"),
                                        (["--seconds", "0"], "--seconds: '0': expected 0.1 to 3600 simulated")])
def test_bench_refuses_nothing_to_measure(capsys, args, match):
    with pytest.raises(SystemExit) as e:
        main(["bench", *args])
    assert e.value.code == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert match in line


def test_a_closed_stdout_is_one_line():
    p = subprocess.run([sys.executable, "-m", "autopilot", "trim", "--json"], stdout=subprocess.DEVNULL,
                       stderr=subprocess.PIPE, text=True, timeout=60,
                       preexec_fn=lambda: __import__("os").close(1))
    assert p.returncode == 2
    (line,) = p.stderr.splitlines()
    assert line.startswith("autopilot: error: stdout is closed")


@pytest.mark.parametrize("args", [("trim",), ("trim", "--json"), ("run", "LOG"),
                                  ("replay", "LOG")])
def test_a_stdout_that_cannot_be_written_is_one_line_and_keeps_the_log(tmp_path, args):
    """stdout onto a full disk (/dev/full gives ENOSPC on every write): one line, exit 2, and
    a run's log is still there, whole."""
    log = tmp_path / "a.mcap"
    if "replay" in args:
        assert run_cli("run", str(SCENARIO), "--out", str(log)).returncode == 0
    argv = [str(SCENARIO) if a == "LOG" and args[0] == "run" else str(log) if a == "LOG" else a
            for a in args] + (["--out", str(log), "--json"] if args[0] == "run" else [])
    with open("/dev/full", "w") as full:
        p = subprocess.run([sys.executable, "-m", "autopilot", *argv], stdout=full,
                           stderr=subprocess.PIPE, text=True, timeout=120, cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    (line,) = p.stderr.splitlines()
    assert line.startswith("autopilot: error: stdout: No space left on device"), line
    if args[0] in ("run", "replay"):
        again = run_cli("replay", str(log), "--json")
        assert again.returncode == 0 and json.loads(again.stdout)["frames"] > 0, again.stderr


def test_lqr_weights_the_riccati_solve_refuses_name_the_profile():
    from autopilot.controllers.autopilots import build_autopilot
    from autopilot.profile import load_profile

    _, model = trimmed_model("c172p", 5000.0, 100.0)
    bad = dataclasses.replace(load_profile("c172p"), lqr_q=(1e308, 0.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match=r"c172p\.toml: lqr\.q = \[1e\+308, 0\.0, 0\.0, 0\.0\], "
                                          r"lqr\.r = \[.*\]: the LQR cannot be designed"):
        build_autopilot("fpid-lqr", bad, model, dt=1 / 120)


# ------------------------------------------------------------------ a new user's wrong inputs
# Issue 15: every input a user can get wrong, across the commands, is one line naming the
# file (or flag), the key, the value and what was expected, and exit 2, before anything flies.
# These are the ones that were a traceback or named no file or key when this was written.

CAMPAIGN = REPO / "scenarios" / "campaigns" / "tune_train.toml"


def _variant(tmp_path, old, new, name="x.toml"):
    text = SCENARIO.read_bytes()
    assert old.encode() in text, old
    p = tmp_path / name
    p.write_bytes(text.replace(old.encode(), new.encode("utf-8", "surrogateescape"), 1))
    return str(p)


WRONG_INPUTS = {
    "unknown aircraft": (
        lambda t: ["run", _variant(t, 'aircraft = "c172p"', 'aircraft = "c999"')],
        r"x\.toml: scenario\.aircraft = 'c999': unknown aircraft 'c999': expected one of "
        r"c172p, c172x"),
    "aircraft path that is no file": (
        lambda t: ["run", _variant(t, 'aircraft = "c172p"', 'aircraft = "nope/p.toml"')],
        r"x\.toml: scenario\.aircraft = 'nope/p\.toml': nope/p\.toml: no such file"),
    "trim altitude above the envelope": (
        lambda t: ["run", _variant(t, "altitude_ft = 5000.0", "altitude_ft = 1e9")],
        r"x\.toml: trim\.altitude_ft = 1000000000\.0: above the c172p envelope "
        r"\(altitude_max_ft = 14000\)"),
    "negative trim airspeed": (
        lambda t: ["run", _variant(t, "airspeed_kts = 100.0", "airspeed_kts = -10.0")],
        r"x\.toml: trim\.airspeed_kts = -10\.0: expected a finite airspeed > 0 KCAS"),
    "empty scenario name": (
        lambda t: ["run", _variant(t, 'name = "altitude-step"', 'name = "  "')],
        r"x\.toml: scenario\.name = '  ': expected a non-empty name"),
    "scenario that is not UTF-8": (
        lambda t: ["run", _variant(t, "# Paper", "# Pap\udcffer")],
        r"x\.toml: is not UTF-8 text \(byte 0xff at offset 5\); expected a TOML file"),
    "empty --plot": (lambda t: ["run", str(SCENARIO), "--plot", ""],
                     r"--plot = '': expected a file path"),
    "empty --out": (lambda t: ["run", str(SCENARIO), "--out", ""],
                    r"--out = '': expected a file path"),
    "bench --seconds 1e308": (lambda t: ["bench", "--seconds", "1e308"],
                              r"argument --seconds: '1e308': expected 0\.1 to 3600 simulated"),
    "negative elevator lag": (lambda t: ["design", "--elevator-lag-rad-s", "-1"],
                              r"argument --elevator-lag-rad-s: '-1': expected a number > 0"),
    "tune --seed x": (lambda t: ["tune", str(CAMPAIGN), "--controller", "pid", "--seed", "x"],
                      r"argument --seed: 'x' is not an integer"),
    "tune --seed -1": (lambda t: ["tune", str(CAMPAIGN), "--controller", "pid", "--seed", "-1"],
                       r"argument --seed: '-1': expected a seed >= 0"),
    "tune --holdout missing": (
        lambda t: ["tune", str(CAMPAIGN), "--controller", "pid", "--holdout", str(t / "h.toml")],
        r"--holdout .*h\.toml: no such file"),
    "tune --out onto a file": (
        lambda t: ["tune", str(CAMPAIGN), "--controller", "pid", "--out", str(SCENARIO)],
        r"--out = '.*altitude_step\.toml': is a file, expected a folder"),
    "tune --out empty": (lambda t: ["tune", str(CAMPAIGN), "--controller", "pid", "--out", ""],
                         r"--out = '': expected a folder path"),
    "campaign --out empty": (lambda t: ["campaign", str(CAMPAIGN), "--out", "", "-q"],
                             r"--out = '': expected a folder path"),
    "paper --out empty": (lambda t: ["paper", "--out", ""], r"--out = '': expected a folder path"),
    "replay --csv into a missing folder": (
        lambda t: ["replay", str(t / "l.mcap"), "--csv", str(t / "no" / "x.csv")],
        r"--csv = '.*no/x\.csv': folder '.*no' does not exist; expected an existing folder"),
    "replay --csv empty": (lambda t: ["replay", str(t / "l.mcap"), "--csv", ""],
                           r"--csv = '': expected a file path"),
}


@pytest.mark.parametrize("case", list(WRONG_INPUTS))
def test_a_wrong_input_is_one_line_naming_what_and_expected(tmp_path, capsys, case):
    import re

    make, pattern = WRONG_INPUTS[case]
    argv = make(tmp_path)
    try:
        rc = main(argv)
    except SystemExit as exc:   # argparse's own errors, through the same one-line parser
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2, err
    (line,) = err.splitlines()
    assert line.startswith("autopilot: error: ") and re.search(pattern, line), line
    assert not list(tmp_path.glob("*.mcap")) and not (tmp_path / "runs").exists()


@pytest.mark.parametrize("channel", ["q_rad_s", "theta_rad", "vt_fps", "h_ft"])
def test_sensor_noise_whose_variance_overflows_is_one_line(tmp_path, capsys, channel):
    """A noise of 1e300 with an estimator: its variance (the filter's R) is not a float."""
    import re

    text = (REPO / "scenarios" / "paper" / "noise_aukf.toml").read_text()
    text = re.sub(rf"(?m)^{channel} = .*$", f"{channel} = 1e300", text, count=1)
    p = tmp_path / "n.toml"
    p.write_text(text)
    rc = main(["run", str(p), "--out", str(tmp_path / "n.mcap")])
    (line,) = capsys.readouterr().err.splitlines()
    assert rc == 2
    assert re.search(rf"n\.toml: sensors\.noise_std\.{channel} = 1e\+300: expected a number "
                     r"<= 1e\+100", line), line
    assert not (tmp_path / "n.mcap").exists()


def test_a_negative_sensor_bias_flies_and_a_huge_one_is_one_line(tmp_path, capsys):
    """A bias has either sign (a baro reading 5 ft low); past 1e100 it is refused."""
    import re

    text = (REPO / "scenarios" / "paper" / "noise_aukf.toml").read_text()
    text += "\n[sensors.bias]\nh_ft = -5.0\n"
    p = tmp_path / "b.toml"
    p.write_text(text.replace("duration_s = 60.0", "duration_s = 6.0", 1))
    assert main(["run", str(p), "--out", str(tmp_path / "b.mcap")]) == 0
    capsys.readouterr()
    p.write_text(text.replace("h_ft = -5.0", "h_ft = -1e300"))
    assert main(["run", str(p), "--out", str(tmp_path / "c.mcap")]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert re.search(r"b\.toml: sensors\.bias\.h_ft = -1e\+300: expected a number >= -1e\+100",
                     line), line


def test_a_gains_overlay_the_flown_controller_does_not_read_is_refused(tmp_path):
    """tuned-fpid-lqr.toml flown with --controller tecs would fly tecs's shipped gains and look
    tuned: refused in one line before anything flies. pid-lqr reads fpid-lqr's tables (its K0),
    and an overlay with the flown controller's gains among others is flown."""
    tuned = REPO / "scenarios" / "tuned"
    log = tmp_path / "a.mcap"
    p = run_cli("run", str(SCENARIO), "--controller", "tecs", "--gains",
                str(tuned / "tuned-fpid-lqr.toml"), "--out", str(log))
    assert p.returncode == 2
    (line,) = p.stderr.splitlines()
    assert ("tuned-fpid-lqr.toml: fpid_lqr.altitude.kp = " in line and "sets gains of fpid-lqr, "
            "pid-lqr only, not of tecs" in line), line
    assert not log.exists()
    from autopilot.profile import check_gains_reach, load_gains, load_profile

    profile = load_profile("c172p")
    fl, te = load_gains(tuned / "tuned-fpid-lqr.toml"), load_gains(tuned / "tuned-tecs.toml")
    check_gains_reach(profile, fl, "pid-lqr", source="x")
    check_gains_reach(profile, {**fl, **te}, "tecs", source="x")
    check_gains_reach(profile, {"shaping": {"vs_default_fpm": 400.0}}, "tecs", source="x")
    with pytest.raises(ConfigError, match=r"x: tecs\.alt_tc_s = .*not of cascade-pid"):
        check_gains_reach(profile, te, "cascade-pid", source="x")


@pytest.mark.parametrize("args", [
    ("run", "FIFO"), ("run", "/dev/zero"), ("replay", "FIFO"), ("replay", "/dev/zero"),
    ("replay", "--compare", "FIFO", "SCENARIO"), ("campaign", "FIFO"), ("tune", "FIFO", "--controller", "pid"),
    ("run", "SCENARIO", "--gains", "FIFO"), ("design", "--gains", "/dev/zero"),
    ("run", "AIRCRAFT_FIFO"), ("trim", "--aircraft", "FIFO"),
])
def test_an_input_that_is_not_a_regular_file_is_one_line_and_never_waits(tmp_path, args):
    """A FIFO (no writer: opening it would wait forever) or /dev/zero (reading it never ends)
    given where a file is expected: one line, exit 2, at once."""
    import os

    fifo = tmp_path / "in.toml"
    os.mkfifo(fifo)
    aircraft = tmp_path / "aircraft.toml"
    aircraft.write_text(SCENARIO.read_text().replace('aircraft = "c172p"', f'aircraft = "{fifo}"'))
    names = {"FIFO": str(fifo), "SCENARIO": str(SCENARIO), "AIRCRAFT_FIFO": str(aircraft)}
    p = run_cli(*[names.get(a, a) for a in args], cwd=tmp_path, timeout=30)
    assert p.returncode == 2, p.stderr
    (line,) = p.stderr.splitlines()
    assert ("is a FIFO, not a regular file" in line or "is a device, not a regular file" in line
            or "is not a regular file (a FIFO, socket or device)" in line), line


def test_a_toml_input_of_gigabytes_is_refused_before_it_is_read(tmp_path):
    big = tmp_path / "big.toml"
    with open(big, "wb") as f:
        f.truncate(20 * 1024 * 1024)      # sparse: 20 MB that cost no disk
    p = run_cli("run", str(big), timeout=30)
    assert p.returncode == 2
    (line,) = p.stderr.splitlines()
    assert "big.toml: is 20,971,520 bytes (over 16,777,216); expected a TOML file" in line, line
