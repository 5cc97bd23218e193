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
                                        (["--seconds", "0"], "--seconds: '0': expected at least 0.1")])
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


def test_lqr_weights_the_riccati_solve_refuses_name_the_profile():
    from autopilot.controllers.autopilots import build_autopilot
    from autopilot.profile import load_profile

    _, model = trimmed_model("c172p", 5000.0, 100.0)
    bad = dataclasses.replace(load_profile("c172p"), lqr_q=(1e308, 0.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match=r"c172p\.toml: lqr\.q = \[1e\+308, 0\.0, 0\.0, 0\.0\], "
                                          r"lqr\.r = \[.*\]: the LQR cannot be designed"):
        build_autopilot("fpid-lqr", bad, model, dt=1 / 120)
