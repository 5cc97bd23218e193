"""Shared fixtures: trimmed and linearised JSBSim sessions (real JSBSim, cached per session)."""

from __future__ import annotations

import functools
import os
import signal
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# The Ctrl-C tests send SIGINT to the commands they start, as a terminal would. A suite started
# with SIGINT ignored (`pytest -q &` in a shell script, or `(pytest -q &)`: a shell without job
# control ignores it for a background job) passes that on to every child, and a Python child whose SIGINT is
# ignored at start-up never turns it into KeyboardInterrupt, as POSIX expects of a background
# job: those tests would fail for how the suite was started. A handled signal is reset to the
# default in an exec'd child, so handling it here gives the children a terminal's SIGINT (and
# the suite itself then takes a Ctrl-C, as one in the foreground does).
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@functools.lru_cache(maxsize=None)
def trimmed_model(aircraft: str, altitude_ft: float, airspeed_kts: float, gamma_deg: float = 0.0):
    """(TrimPoint, LongitudinalModel) at one operating point, computed once per test session."""
    from autopilot.plant.linearise import linearise
    from autopilot.plant.session import JSBSimSession
    from autopilot.plant.trim import trim
    from autopilot.profile import load_profile

    with JSBSimSession(load_profile(aircraft)) as s:
        t = trim(s, altitude_ft=altitude_ft, airspeed_kts=airspeed_kts, gamma_deg=gamma_deg)
        return t, linearise(s, t)


@pytest.fixture
def c172p_model():
    return trimmed_model("c172p", 5000.0, 100.0)


def run_cli(*args: str, cwd: str | os.PathLike | None = None, timeout: float = 300):
    """Run `python -m autopilot` as a user would; returns the CompletedProcess."""
    import subprocess

    return subprocess.run([sys.executable, "-m", "autopilot", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=timeout)
