"""The law tests with numba's JIT disabled (NUMBA_DISABLE_JIT=1): every kernel then runs as
the plain Python it is written in, so the laws and their Python API work without compilation
(and a coverage tool sees their lines). Issue 13."""

from __future__ import annotations

import os
import subprocess
import sys

from tests.conftest import REPO

#: The law tests, less the long closed-loop experiments (minutes of plain-Python filtering).
LAW_TESTS = ("tests/test_fast.py", "tests/test_fuzzy_pid.py", "tests/test_sensors.py",
             "tests/test_ukf.py", "tests/test_aukf.py")
QUICK = ("not beats and not consistent and not filterpy and not stays and not stay_within "
         "and not numpy_formulation and not reach and not observable")


def test_law_tests_pass_with_the_jit_disabled():
    env = dict(os.environ, NUMBA_DISABLE_JIT="1", PYTHONPATH=str(REPO))
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        "-n", "0", "-x", *LAW_TESTS, "-k", QUICK], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-2000:]
    summary = p.stdout.strip().splitlines()[-1]
    assert " passed" in summary and "failed" not in summary, summary
    assert int(summary.split(" passed")[0].split()[-1]) >= 100, summary
    # No wall-clock budget: the suite's speed is watched by its own run time, and a timed
    # assertion fails on a loaded machine (timeout=300 above is the guard against a hang).
