"""Campaign inputs that used to hang or end in a traceback (issue 15, D and E)."""

from __future__ import annotations

import http.server
import threading
import time

import pytest

from autopilot.campaign.executor import ResultsFile, probe_scheduler, read_results
from autopilot.errors import CampaignError

COLUMNS = ["run_id", "index", "status", "h_ft.iae"]


def test_a_results_file_cut_inside_its_header_is_resumable(tmp_path):
    p = tmp_path / "results.csv"
    p.write_text("run_id,ind")
    f = ResultsFile(p, COLUMNS, resume=True)
    f.write({"run_id": "a", "index": 0, "status": "ok", "h_ft.iae": 1.5})
    f.close()
    header, rows = read_results(p)
    assert header == COLUMNS and rows == [{"run_id": "a", "index": "0", "status": "ok", "h_ft.iae": "1.5"}]


def test_damaged_results_are_one_line_or_flown_again(tmp_path):
    p = tmp_path / "results.csv"
    p.write_bytes(b"run_id,index,status,h_ft.iae\na,0,ok,1.5\nb,1\nc,2,ok,2.5,extra\n")
    header, rows = read_results(p)
    assert [r["run_id"] for r in rows] == ["a"]   # rows of another length are not runs done
    p.write_bytes(b"run_id,index,status,h_ft.iae\na,0,ok,1.5\n\xff\xfe,1,ok,2\n")
    with pytest.raises(CampaignError, match=r"results.csv: line 3 is not UTF-8 text"):
        read_results(p)
    p.write_bytes(b"run_id,index,status,h_ft.iae\na,0,ok,1.5\n" + b"x" * 200_000 + b",1,ok,2\n")
    with pytest.raises(CampaignError, match=r"results.csv: line 3 cannot be read as CSV"):
        read_results(p)


class _Quiet(http.server.BaseHTTPRequestHandler):
    def log_message(self, *args):
        pass


def test_a_scheduler_address_that_is_not_dask_is_refused_quickly():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Quiet)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        t0 = time.monotonic()
        with pytest.raises(CampaignError, match=r"sent no Dask handshake within 1 s"):
            probe_scheduler(f"tcp://127.0.0.1:{server.server_address[1]}", timeout_s=1.0)
        assert time.monotonic() - t0 < 5
    finally:
        server.shutdown()
    with pytest.raises(CampaignError, match=r"expected tcp://HOST:PORT"):
        probe_scheduler("tcp://nohost")
    for other in ("tls://127.0.0.1:8786", "inproc://x", "ucx://127.0.0.1:1"):
        with pytest.raises(CampaignError, match=r"expected tcp://HOST:PORT \(a plain-TCP"):
            probe_scheduler(other)


@pytest.mark.parametrize("command", [("campaign",), ("tune", "--controller", "pid")])
def test_a_scheduler_that_cannot_be_reached_leaves_no_folder(tmp_path, command):
    """Probed before DIR is made: nothing to --resume, nothing left behind."""
    from tests.conftest import REPO, run_cli

    out = tmp_path / "out"
    p = run_cli(command[0], str(REPO / "scenarios" / "campaigns" / "tune_holdout.toml"),
                *command[1:], "--out", str(out), "--scheduler", "tcp://127.0.0.1:1", timeout=60)
    assert p.returncode == 2
    (line,) = p.stderr.splitlines()
    assert "cannot reach the Dask scheduler at 'tcp://127.0.0.1:1'" in line, line
    assert not out.exists()


def test_resume_on_another_campaigns_folder_is_refused_and_changes_nothing(tmp_path):
    from autopilot.campaign.spec import load_campaign
    from autopilot.campaign.executor import _check_identity, run_campaign
    from tests.test_campaign import GRID, _campaign

    a = load_campaign(_campaign(tmp_path, GRID))
    b = load_campaign(_campaign(tmp_path, GRID.replace("seed = 11", "seed = 12"), name="b.toml"))
    assert a.identity != b.identity
    out = tmp_path / "out"
    _check_identity(out, a)          # what a first `campaign a.toml --out out` leaves
    (out / "campaign.toml").write_text(a.text)
    (out / "results.csv").write_text("run_id\n")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(CampaignError, match=r"holds campaign 'grid' \(.*c\.toml\), not 'grid' "
                                            r"\(.*b\.toml\): its runs differ; choose another --out"):
        run_campaign(b, out=out, resume=True, progress=False)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    _check_identity(out, load_campaign(tmp_path / "c.toml"))   # the same campaign: accepted
    # A folder made before campaign.id: judged by its campaign.toml.
    (out / "campaign.id").unlink()
    with pytest.raises(CampaignError, match=r"its campaign.toml differs from .*b\.toml"):
        _check_identity(out, b)


def test_monte_carlo_seeds_stay_distinct_past_the_birthday_bound():
    import numpy as np

    from autopilot.campaign.spec import draw_seeds

    first = [int(c.generate_state(1)[0]) & 0x7FFFFFFF for c in np.random.SeedSequence(1).spawn(60_000)]
    assert len(set(first)) < 60_000            # the first words collide here ...
    seeds = draw_seeds(1, 60_000)
    assert len(set(seeds)) == 60_000            # ... the seeds do not
    changed = [i for i, (x, y) in enumerate(zip(first, seeds)) if x != y]
    assert len(changed) == 60_000 - len(set(first))   # only the colliding draws moved
    assert seeds == draw_seeds(1, 60_000)       # deterministically
