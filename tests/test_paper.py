"""`autopilot paper` (issue 12): deterministic report, numbers equal to `autopilot run --json`, bad --out."""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest

from autopilot.paper import TIMING_PREFIX, _f, build_paper, jobs
from tests.conftest import REPO, run_cli

PAPER = REPO / "scenarios" / "paper"


def _without_timing(text: str) -> str:
    lines = [ln for ln in text.splitlines() if not ln.startswith(TIMING_PREFIX)]
    assert len(lines) == len(text.splitlines()) - 1   # exactly one timing line
    return "\n".join(lines)


@pytest.fixture(scope="module")
def two_reports(tmp_path_factory):
    """The reduced set (every scenario, fpid-lqr and fpid) written twice."""
    a, b = tmp_path_factory.mktemp("paper_a"), tmp_path_factory.mktemp("paper_b")
    build_paper(a, workers=2, reduced=True)
    build_paper(b, workers=2, reduced=True)
    return a, b


def test_every_paper_scenario_is_flown():
    flown = {j.scenario for j in jobs()}
    assert flown == {p.stem for p in PAPER.glob("*.toml")}
    assert {j.controller for j in jobs()} >= {"fpid-lqr", "pid-lqr", "fpid", "pid", "tecs",
                                              "cascade-pid", "jsbsim-ap"}
    assert {j.case for j in jobs()} > {""}          # the robustness cases
    assert {j.case for j in jobs(reduced=True)} == {""}


def test_two_runs_write_the_same_report(two_reports):
    a, b = two_reports
    assert (a / "claims.csv").read_bytes() == (b / "claims.csv").read_bytes()
    assert _without_timing((a / "REPORT.md").read_text()) == _without_timing((b / "REPORT.md").read_text())
    for n in (4, 5, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18):
        assert len(list(a.glob(f"fig{n:02d}_*.png"))) == 1, n
    rows = list(csv.DictReader(io.StringIO((a / "claims.csv").read_text())))
    assert {r["verdict"] for r in rows} <= {"holds", "holds partly", "does not hold", "cannot be tested"}
    assert {r["section"] for r in rows} == {"abstract", "5.1", "5.2", "5.3", "5.4", "5.5"}


def _run_json(scenario: str, *args: str, tmp_path) -> dict:
    r = run_cli("run", str(PAPER / f"{scenario}.toml"), "--json", "--out",
                str(tmp_path / f"{scenario}.mcap"), *args)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_report_numbers_equal_run_json(two_reports, tmp_path):
    a, _ = two_reports
    report = (a / "REPORT.md").read_text()
    d = _run_json("altitude_step", tmp_path=tmp_path)
    m = d["metrics"]["h_ft"]
    row = next(ln for ln in report.splitlines()
               if ln.startswith("| altitude_step | c172p | fpid-lqr |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[4] == _f(m["rise_time_s"])
    assert cells[5] == _f(m["settling_time_s"])
    assert cells[6] == _f(m["overshoot_pct"])
    assert cells[7] == _f(m["steady_state_error"], 2)
    # Fig. 14's claim: fpid's rise time on the airspeed step, as `run --controller fpid` gives it.
    f = _run_json("airspeed_step", "--controller", "fpid", tmp_path=tmp_path)
    claim = next(r for r in csv.DictReader(io.StringIO((a / "claims.csv").read_text()))
                 if r["id"] == "5.3-c")
    assert f"against {_f(f['metrics']['vt_fps']['rise_time_s'])} s; overshoot" in claim["measured"]


def test_out_on_a_file_is_one_line_and_keeps_it(tmp_path):
    f = tmp_path / "keep.txt"
    f.write_text("precious")
    r = run_cli("paper", "--out", str(f))
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "is a file" in r.stderr
    assert f.read_text() == "precious"


def test_out_in_an_unwritable_place_is_one_line(tmp_path):
    r = run_cli("paper", "--out", "/proc/autopilot-paper")
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1


def test_the_design_point_cases_are_designed_off_and_flown_at_the_papers_point():
    """The robustness table's design point rows (issue 12): each [design] case is flown from the
    paper's trim (the same first frame as the nominal run), bumplessly, and flies otherwise."""
    from autopilot.paper import fly_job

    cases = [j for j in jobs() if j.case.startswith("designed at")]
    assert sorted(dict(j.extra).popitem() for j in cases if j.controller == "fpid-lqr") == [
        ("design.airspeed_kts", 90.0), ("design.airspeed_kts", 110.0),
        ("design.altitude_ft", 3000.0), ("design.altitude_ft", 7000.0)]
    assert {j.controller for j in cases} == {"fpid-lqr", "fpid"}
    job = next(j for j in cases if j.controller == "fpid-lqr" and "110 KCAS" in j.case)
    d, cols = fly_job(job)
    _, nominal = fly_job(next(j for j in jobs() if j.scenario == "controller_comparison"
                              and j.controller == "fpid-lqr" and not j.case))
    assert d["terminated"] is None
    assert cols["vt_fps"][0] == nominal["vt_fps"][0] and cols["h_ft"][0] == nominal["h_ft"][0]
    assert cols["throttle"][0] == pytest.approx(nominal["throttle"][0], abs=1e-9)
    assert np.abs(cols["h_ft"] - nominal["h_ft"]).max() > 0.1
