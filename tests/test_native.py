"""The frame loop through JSBSim's C++ entry points (issue 14, autopilot/plant/native.py): it
is taken on this platform, and it writes the bytes the loop through JSBSim's Python API
writes, for every kind of run the frame can fly."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from autopilot import frame, loop
from autopilot.errors import ConfigError
from autopilot.plant import native
from autopilot.plant import properties as jp
from autopilot.plant.session import JSBSimSession
from autopilot.plant.trim import trim
from autopilot.profile import load_profile
from autopilot.scenario import load_scenario
from tests.conftest import REPO

_BASE = """
[scenario]
name = "native-{name}"
seed = 7
duration_s = {duration}
{scenario}
[trim]
altitude_ft = 5000
airspeed_kts = 100
[[reference]]
signal = "h_ft"
kind = "step"
t_s = 0.5
change = 100
[[reference]]
signal = "vt_fps"
kind = "step"
t_s = 2.0
change = -8
"""

_NOISE = """
[sensors.noise_std]
q_rad_s = 0.002
theta_rad = 0.002
vt_fps = 0.5
h_ft = 2.0
"""

# One case a kind of run: what the compiled loop does differently from frame to frame.
CASES = {
    "truth-shaped": ("", ""),
    "paper-raw-step": ('shaping = "none"', ""),
    "aukf": ('estimator = "aukf"', _NOISE),
    "ukf": ('estimator = "ukf"', _NOISE),
    "raw-sensors": ('estimator = "none"', _NOISE),
    "gust-pulse-holds": ("", """
[[disturbance]]
kind = "vertical_gust"
t_s = 1.0
duration_s = 1.5
amplitude = 5.0
[[disturbance]]
kind = "elevator_pulse"
t_s = 2.0
duration_s = 0.5
amplitude = 0.05
[[override]]
input = "throttle"
t_s = 3.0
end_s = 3.5
value = 0.1
"""),
    "jsbsim-ap-c172x": ('controller = "jsbsim-ap"\naircraft = "c172x"', ""),
    "tecs-free-lateral": ('controller = "tecs"', '[lateral]\nmode = "free"\n'),
    "cascade-pid": ('controller = "cascade-pid"', ""),
    "pid-lqr-scheduled": ('controller = "pid-lqr"\nschedule = "scheduled"', ""),
    "fpid-c172x": ('controller = "fpid"\naircraft = "c172x"', ""),
    "engaged-turbulence": ("", """
[engage]
altitude_ft = 4900
airspeed_kts = 97
climb_fpm = 0
[atmosphere]
turbulence_severity = 3
"""),
    # A run that ends early: a held full pull-up leaves the load-factor envelope.
    "terminated": ("", """
[[override]]
input = "elevator"
t_s = 0.5
value = -1.0
"""),
}


def _scenario(tmp_path, name):
    head, tail = CASES[name]
    path = tmp_path / f"{name}.toml"
    path.write_text(_BASE.format(name=name, duration=4.0, scenario=head) + textwrap.dedent(tail))
    return load_scenario(path)


@pytest.mark.parametrize("name", sorted(CASES))
def test_the_compiled_loop_writes_the_bytes_of_the_python_loop(tmp_path, name):
    s = _scenario(tmp_path, name)
    runs = {nat: loop.run_scenario(s, log_path=tmp_path / f"{nat}.mcap", native_loop=nat)
            for nat in (True, False)}
    a, b = runs[True], runs[False]
    assert (a.frames, a.terminated) == (b.frames, b.terminated)
    assert (tmp_path / "True.mcap").read_bytes() == (tmp_path / "False.mcap").read_bytes()
    if name == "terminated":
        assert a.terminated is not None and 0 < a.frames < s.frames
    else:
        assert a.terminated is None and a.frames == s.frames


def test_the_compiled_loop_is_taken_on_this_platform():
    """bind finds the entry points and checks them out here (Linux x86-64, jsbsim 1.3.3): the
    comparisons above compare two loops, not one loop with itself."""
    p = load_profile("c172p")
    with JSBSimSession(p) as s:
        trim(s, altitude_ft=5000, airspeed_kts=100)
        reads = [s.node(q) for q in loop._READ]
        writes = [s.node(q) for q in (p.elevator_cmd, p.throttle_cmd, p.aileron_cmd, p.rudder_cmd)]
        nat = native.bind(s.fdm, reads, writes)
        assert nat is not None
        jsb = nat.jsb
        assert jsb[native.FDM] != 0 and np.all(jsb[native.READS:native.WIND] != 0)
        assert np.all(jsb[native.WIND:] == 0)       # no gust, no jsbsim-ap
        # One frame's values through the pointers are those of the Python API.
        vals = frame._state(jsb)
        assert [np.float64(v).tobytes() for v in vals] == \
               [np.float64(nd.get_double_value()).tobytes() for nd in reads]


def test_bind_declines_rather_than_guesses(monkeypatch):
    """Turned off, or handed what its layout checks cannot vouch for, bind gives None and
    the loop flies through the Python API."""
    p = load_profile("c172p")
    with JSBSimSession(p) as s:
        trim(s, altitude_ft=5000, airspeed_kts=100)
        reads = [s.node(q) for q in loop._READ]
        writes = [s.node(q) for q in (p.elevator_cmd, p.throttle_cmd, p.aileron_cmd, p.rudder_cmd)]
        assert native.bind(s.fdm, reads[:-1], writes) is None           # not the loop's reads
        assert native.bind(s.fdm, reads, writes[:1] * 4) is None        # a node twice
        assert native.bind(object(), reads, writes) is None             # not an FGFDMExec
        assert native.bind(s.fdm, reads[:-1] + [s.fdm], writes) is None  # not a node
        monkeypatch.setenv("AUTOPILOT_NATIVE", "0")
        assert native.bind(s.fdm, reads, writes) is None
        monkeypatch.setenv("AUTOPILOT_NATIVE", "no")
        with pytest.raises(ConfigError, match=r"AUTOPILOT_NATIVE = 'no': expected 1 .* or 0"):
            native.bind(s.fdm, reads, writes)
        monkeypatch.delenv("AUTOPILOT_NATIVE")
        monkeypatch.setattr(native, "_FUNCTIONS", False)
        import jsbsim
        monkeypatch.setattr(jsbsim, "__version__", "9.9.9")
        assert native.bind(s.fdm, reads, writes) is None                # an unchecked wheel
        assert s.fdm[jp.POSITION_H_SL_FT] == pytest.approx(5000.0, abs=1.0)


@pytest.mark.parametrize("aircraft", ["c172p", "c172x"])
def test_the_engine_settles_in_one_compiled_call_to_the_bits_of_the_python_loop(monkeypatch,
                                                                                 aircraft):
    """The linearisation's engine settling (200 steps, each the initial conditions, the two
    commands, RunIC and Run) is one compiled call where `native.bind_held` binds: it leaves
    every property of the session in the bits the Python API's loop leaves, and the
    linearisations are the same bits."""
    from autopilot.plant.cache import trim_and_linearise
    from autopilot.plant.linearise import _Probe
    from tests.test_cache import _assert_lin_equal, _same_bits, _snapshot

    p = load_profile(aircraft)
    states, lins, held = [], [], []
    for switch in ("1", "0"):
        monkeypatch.setenv("AUTOPILOT_NATIVE", switch)
        with JSBSimSession(p) as s:
            t = trim(s, altitude_ft=5000, airspeed_kts=100)
            probe = _Probe(s, t)
            probe.settle_engine(np.array(t.x) + [0.5, -0.5, 0.005, 0.002, 20.0],
                                np.array([0.01, t.throttle - 0.01]))
            held.append(bool(probe._held))
            states.append(_snapshot(s.fdm))
        with JSBSimSession(p) as s:
            lins.append(trim_and_linearise(s, altitude_ft=5000, airspeed_kts=100, gamma_deg=0.0))
    assert held == [True, False]            # two paths compared, not one with itself
    assert len(states[0]) > 500 and _same_bits(states[0], states[1]) == []
    _assert_lin_equal(lins[0], lins[1])


def test_a_wrong_native_switch_is_one_line_before_anything_flies(tmp_path):
    out = tmp_path / "x.mcap"
    env = dict(os.environ, AUTOPILOT_NATIVE="yes")
    scen = REPO / "scenarios" / "paper" / "altitude_step.toml"
    p = subprocess.run([sys.executable, "-m", "autopilot", "run", str(scen), "--out", str(out)],
                       capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)
    assert p.returncode == 2, p.stderr
    assert p.stderr.splitlines() == ["autopilot: error: environment AUTOPILOT_NATIVE = 'yes': "
                                     "expected 1 (the compiled frame loop, the default) or 0 "
                                     "(JSBSim's Python API)"]
    assert not out.exists()


@pytest.mark.parametrize("native_loop", [True, False])
def test_an_interrupted_run_is_stamped_at_its_last_frame_in_either_loop(tmp_path, monkeypatch,
                                                                        native_loop):
    """A Ctrl-C is taken between two calls, and can land after a call has flown its frames but
    before its result is assigned (CPython checks for signals as the call returns). Every frame
    flown is logged and the interruption is stamped at the last of them, in either loop
    (replay --resim compares up to there). The interruption is injected just there: the
    call's work done, its result never seen."""
    from autopilot.log.reader import read_run_log
    from autopilot.replay import interrupted_frame

    path = tmp_path / "s.toml"
    # Longer than a compiled call's NATIVE_SPAN frames: two calls, each writing its chunks.
    path.write_text(_BASE.format(name="interrupted", duration=60.0, scenario=""))
    s = load_scenario(path)
    name = "fly_truth" if native_loop else "frame_truth"
    real, calls = getattr(frame, name), []

    def interrupted_on_return(*args):
        out = real(*args)
        calls.append(1)
        if len(calls) == (1 if native_loop else 1500):
            raise KeyboardInterrupt
        return out

    monkeypatch.setattr(frame, name, interrupted_on_return)
    with pytest.raises(KeyboardInterrupt):
        loop.run_scenario(s, log_path=tmp_path / "x.mcap", native_loop=native_loop)
    log = read_run_log(tmp_path / "x.mcap")
    assert 1000 < log.frames < s.frames and not log.truncated
    if native_loop:     # the chunks the call wrote, and the frames after them
        assert log.frames == loop.NATIVE_SPAN
    assert log.frames - 1 <= interrupted_frame(log) <= log.frames


def test_an_error_out_of_a_compiled_call_leaves_a_log_of_the_chunks_it_wrote(tmp_path,
                                                                           monkeypatch):
    """The compiled loop writes its chunks itself; an exception other than an interruption
    out of a call that wrote some (numba raises ZeroDivisionError out of compiled code, say)
    still ends in a valid log: `finish` takes in the chunks on disk before the summary, which
    indexes every one of them."""
    from mcap.reader import make_reader

    from autopilot.log.reader import read_run_log
    from autopilot.log.writer import RunLogWriter

    path = tmp_path / "s.toml"
    path.write_text(_BASE.format(name="raising", duration=60.0, scenario=""))
    s = load_scenario(path)
    real = frame.fly_truth

    def raising_on_return(*args):
        real(*args)
        raise ZeroDivisionError("division by zero")

    monkeypatch.setattr(frame, "fly_truth", raising_on_return)
    with pytest.raises(ZeroDivisionError):
        loop.run_scenario(s, log_path=tmp_path / "x.mcap", native_loop=True)
    with open(tmp_path / "x.mcap", "rb") as f:
        r = make_reader(f, validate_crcs=True)
        chunks = r.get_summary().chunk_indexes
        frames = sum(1 for _, c, _ in r.iter_messages(topics=["/frame"]))
    # The call flew NATIVE_SPAN frames; the chunks are the full ones the frames after them
    # opened (the last frame's chunk still in progress when the exception came).
    with RunLogWriter(tmp_path / "p.mcap", topics={loop.FRAME_TOPIC: loop.FRAME_FIELDS}) as w:
        per_chunk = w.frames_per_chunk()
    assert frames == (loop.NATIVE_SPAN - 1) // per_chunk * per_chunk == len(chunks) * per_chunk
    log = read_run_log(tmp_path / "x.mcap")
    assert log.frames == frames and not log.truncated
