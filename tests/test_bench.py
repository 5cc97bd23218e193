"""`autopilot bench`: bad input is one line and exit 2 (issue 14)."""

from __future__ import annotations

import pytest

from tests.conftest import run_cli


@pytest.mark.parametrize("args, message", [
    (("--repeats", "0"), r"argument --repeats: '0': expected at least 1"),
    (("--seconds", "0"), r"argument --seconds: '0': expected 0.1 to 3600 simulated seconds"),
    (("--seconds", "1e308"), r"argument --seconds: '1e308': expected 0.1 to 3600 simulated seconds"),
    (("--seconds", "nan"), r"argument --seconds: 'nan': expected a finite number"),
    (("--repeats", "two"), r"argument --repeats: 'two' is not an integer"),
])
def test_bad_bench_input_is_one_line_and_exit_2(args, message):
    import re

    p = run_cli("bench", *args, timeout=60)
    assert p.returncode == 2
    assert p.stdout == ""
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and re.search(message, lines[0]), p.stderr
