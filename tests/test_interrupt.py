"""Runs stopped by a signal (issue 15, A): a Ctrl-C, SIGTERM or SIGHUP mid-flight leaves a complete
log that says how the run ended, no temporary JSBSim folder, and a `--resim` that compares
up to the interruption. Real processes, real signals."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from autopilot.log.reader import read_run_log
from tests.conftest import REPO, run_cli

SCENARIO = REPO / "scenarios" / "paper" / "altitude_step.toml"


def _fly_and_signal(tmp_path, sig):
    long = tmp_path / "long.toml"
    long.write_text(SCENARIO.read_text().replace("duration_s = 60.0", "duration_s = 600.0"))
    out = tmp_path / "run.mcap"
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {**os.environ, "TMPDIR": str(tmp)}
    proc = subprocess.Popen([sys.executable, "-m", "autopilot", "run", str(long), "--out", str(out)],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.monotonic() + 90.0
        while time.monotonic() < deadline and proc.poll() is None:
            if out.exists() and out.stat().st_size > 3 * 16384:   # some chunks are on disk
                break
            time.sleep(0.01)
        assert proc.poll() is None, proc.stderr.read()
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, stdout, stderr, out, tmp


# SIGHUP: the terminal or the ssh session the run was started from closed.
@pytest.mark.parametrize("sig,name", [(signal.SIGINT, "SIGINT"), (signal.SIGTERM, "SIGTERM"),
                                      (signal.SIGHUP, "SIGHUP")])
def test_a_signalled_run_logs_how_it_ended(tmp_path, sig, name):
    rc, stdout, stderr, out, tmp = _fly_and_signal(tmp_path, sig)
    assert rc == 128 + sig, stderr
    assert stderr.splitlines() == [f"autopilot: interrupted ({name})"]
    assert "Traceback" not in stderr
    log = read_run_log(out)
    assert not log.truncated   # the writer finished: footer and summary are there
    (event,) = [e for e in log.events if e.kind == "interrupted"]
    assert event.detail == name
    assert 0 < log.frames < 72000
    assert not list(tmp.glob("autopilot-jsbsim-*"))   # no temporary folder left behind

    p = run_cli("replay", str(out), "--json")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["terminated"] == f"interrupted ({name})" and r["truncated"] is False
    text = run_cli("replay", str(out))
    assert f"terminated: interrupted ({name})" in text.stdout and "ran to the end" not in text.stdout


def test_resim_of_an_interrupted_run_compares_up_to_the_interruption(tmp_path):
    rc, _, stderr, out, _ = _fly_and_signal(tmp_path, signal.SIGINT)
    assert rc == 130, stderr
    log = read_run_log(out)
    (event,) = [e for e in log.events if e.kind == "interrupted"]
    stop = round(event.t_s * 120.0)
    p = run_cli("replay", str(out), "--resim", "--json")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["identical"] is True and r["interrupted"] == "interrupted (SIGINT)"
    assert r["frames_compared"] == min(stop, log.frames) > 0
    assert "comparing the" in p.stderr and "before the interruption" in p.stderr
