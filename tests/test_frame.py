"""The compiled frame (issue 14): one numba call a frame, rows into preallocated columns, the log
packed a chunk at a time, and a disk cache that a change to any callee invalidates."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from autopilot.errors import LogError
from autopilot.log.writer import Compression, RunLogWriter
from autopilot.kernel_cache import kernel_sources
from tests.conftest import REPO

TOPICS = {"/frame": ("a", "b", "c"), "/measurement": ("q", "h"), "/estimate": tuple("uvwxyz")}


def _rows(rng, m, topics):
    return [rng.standard_normal((m, len(f))) for f in topics.values()]


@pytest.mark.parametrize("packer", ["compiled", "numpy"])
@pytest.mark.parametrize("ntopics", [1, 2, 3])
@pytest.mark.parametrize("chunk", [1024, 1500, 16 * 1024])
@pytest.mark.parametrize("blocks", ["random", "chunks"])
def test_write_rows_gives_the_bytes_of_frame_by_frame_writes(tmp_path, ntopics, chunk, packer,
                                                             blocks, monkeypatch):
    """Blocks of any size, closed early or not, or whole chunks as the frame loop writes
    them (`RunLogWriter._write_chunk`, an event in the middle), with events after them: the
    same file as the `write` calls of every frame, packed by autopilot.log.pack's kernels or
    by numpy's structured fields (a big-endian machine's way)."""
    import autopilot.log.writer as writer

    monkeypatch.setattr(writer, "_LITTLE_ENDIAN", packer == "compiled")
    topics = dict(list(TOPICS.items())[:ntopics])
    rng = np.random.default_rng(ntopics * 7 + chunk)
    n = 700
    rows = _rows(rng, n, topics)
    t = np.rint(np.arange(n) * 1e9 / 120).astype(np.int64)
    with RunLogWriter(tmp_path / "block.mcap", topics=topics, chunk_size_bytes=chunk) as w:
        f = w.frames_per_chunk()
        if blocks == "random":
            cuts = np.unique(np.concatenate([[0, n], rng.integers(0, n, 12)]))
            middle = None
        else:
            cuts = np.unique(np.r_[np.arange(0, n, f), n])
            middle = int(cuts[len(cuts) // 2])  # an event in that chunk
        direct = 0
        for a, b in zip(cuts[:-1], cuts[1:]):
            if a == middle:     # a frame, an event, the rest: the general path
                w.write_rows(t[a:a + 1], [r[a:a + 1] for r in rows], more=True)
                w.event(int(t[a]), "mode", "capture")
                a += 1
            before = w._chunks
            w.write_rows(t[a:b], [r[a:b] for r in rows], more=bool(b < n))
            direct += b - a == f and w._chunks == before + 1
        w.event(int(t[3]), "mode", "climb")
        packed_direct = w._out is not None
    with RunLogWriter(tmp_path / "one.mcap", topics=topics, chunk_size_bytes=chunk) as w:
        for k in range(n):
            for cid, r in enumerate(rows, start=1):
                w.write(cid, int(t[k]), r[k].tolist())
            if k == middle:
                w.event(int(t[k]), "mode", "capture")
        w.event(int(t[3]), "mode", "climb")
    if blocks == "chunks":
        assert direct >= len(cuts) - 3     # all but the event's chunk and the last
        assert packed_direct == (packer == "compiled")
    assert (tmp_path / "one.mcap").read_bytes() == (tmp_path / "block.mcap").read_bytes()


SPANS = np.array([[0, 3], [3, 5], [5, 11]])     # TOPICS' values, side by side


def test_whole_chunks_are_written_by_the_compiled_kernel_here(tmp_path):
    """zlib's and libc's entry points are found on this platform, so an uncompressed log's
    full chunks go through `autopilot.log.pack.write_chunk` (the frame loop's way); a
    compressed one, or one with an event in progress, packs in Python."""
    from autopilot.log import pack

    io = pack.native_io()
    assert io is not None and np.all(io != 0)
    with RunLogWriter(tmp_path / "a.mcap", topics=TOPICS) as w:
        d = w.direct(np.arange(10), SPANS)
        assert d is not None and d.out.shape[0] >= pack.chunk_bytes(
            w.frames_per_chunk(), w._frame_bytes, len(TOPICS))
        w.event(0, "mode", "climb")
        assert w.direct(np.arange(10), SPANS) is None
    with RunLogWriter(tmp_path / "b.mcap", topics=TOPICS, compression=Compression.ZSTD) as w:
        assert w.direct(np.arange(10), SPANS) is None


def test_the_loop_closes_a_full_chunk_as_soon_as_the_next_frame_exists(tmp_path):
    """`frames_per_chunk` frames a chunk, and ``more`` closes a full one at once: a crash
    loses at most the chunk in progress."""
    with RunLogWriter(tmp_path / "x.mcap", topics=TOPICS) as w:
        f = w.frames_per_chunk()
        rows = _rows(np.random.default_rng(1), f, TOPICS)
        t = np.arange(f, dtype=np.int64)
        w.write_rows(t, rows, more=True)
        assert w._chunks == 1 and not w._buf
        w.write_rows(t[:1] + f, [r[:1] for r in rows])
        assert w._chunks == 1 and w._buf


@pytest.mark.parametrize("bad", ["shape", "topics", "order", "negative"])
def test_write_rows_refuses_what_is_not_whole_frames(tmp_path, bad):
    rng = np.random.default_rng(2)
    rows = _rows(rng, 4, TOPICS)
    t = np.arange(4, dtype=np.int64)
    if bad == "shape":
        rows[1] = rows[1][:, :1]
    elif bad == "topics":
        rows = rows[:2]
    elif bad == "order":
        t = t[::-1].copy()
    else:
        t = t - 2
    with RunLogWriter(tmp_path / "x.mcap", topics=TOPICS) as w:
        with pytest.raises(LogError, match="write_rows"):
            w.write_rows(t, rows)
        assert w.frames == 0


def test_sensor_noise_rows_are_what_measure_adds(tmp_path):
    from autopilot.estimation.sensors import NoiseStep, SensorModel, ideal_measurement

    def model():
        return SensorModel(sigma={"q_rad_s": 0.01, "theta_rad": 0.02, "vt_fps": 1.0, "h_ft": 3.0},
                           rng=np.random.default_rng(5), dt_s=1 / 120, bias={"h_ft": 2.0},
                           noise_steps=(NoiseStep(10.0, 2.0),), block_frames=100)

    x = np.array([168.0, 4.0, 0.01, 0.03, 5000.0])
    a = model()
    per_frame = np.array([a.measure(x) for _ in range(2500)]) - ideal_measurement(x)
    b = model()
    np.testing.assert_allclose(b.noise_rows(2500), per_frame, rtol=0, atol=1e-9)
    with pytest.raises(Exception, match="already measured"):
        a.noise_rows(3)


_FLY = """
import hashlib, sys
from pathlib import Path
from autopilot.loop import run_scenario
from autopilot.scenario import load_scenario
s = load_scenario(sys.argv[1]).with_options(**{"scenario.duration_s": 1.5})
for c, e in (("fpid-lqr", "aukf"), ("tecs", "none")):
    r = run_scenario(s, controller=c, estimator=e, log_path=Path(sys.argv[2]) / f"{c}-{e}.mcap")
    print(c, e, r.frames, hashlib.sha256(Path(r.log).read_bytes()).hexdigest())
"""


def test_the_frame_compiled_and_as_plain_python_write_the_same_log(tmp_path):
    """NUMBA_DISABLE_JIT=1 runs frame.py and every law it calls as the Python they are
    written in: the logs are the same bytes (the sensed frame with the AUKF, and the truth
    frame with shaping, both C172 controllers' kinds)."""
    scen = tmp_path / "s.toml"
    scen.write_text(textwrap.dedent("""
        [scenario]
        name = "frame-nojit"
        seed = 9
        duration_s = 2
        [trim]
        altitude_ft = 5000
        airspeed_kts = 100
        [sensors.noise_std]
        q_rad_s = 0.002
        theta_rad = 0.002
        vt_fps = 0.5
        h_ft = 2.0
        [[reference]]
        signal = "h_ft"
        kind = "step"
        t_s = 0.2
        change = 50
    """))
    out = {}
    for jit in ("0", "1"):
        d = tmp_path / f"jit{jit}"
        d.mkdir()
        env = dict(os.environ, PYTHONPATH=str(REPO))
        if jit == "1":
            env["NUMBA_DISABLE_JIT"] = "1"
        p = subprocess.run([sys.executable, "-c", _FLY, str(scen), str(d)], env=env, cwd=REPO,
                           capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stderr[-2000:]
        out[jit] = p.stdout.split("\n")
    assert out["0"] == out["1"]
    assert all(int(line.split()[2]) == 180 for line in out["0"] if line)


_CALLEE = """
from autopilot.kernel_cache import kernel
@kernel
def f(x):
    return x + {delta}
"""
_CALLER = """
from autopilot.kernel_cache import cache_on_sources, kernel
import {pkg}.callee as callee
@cache_on_sources
@kernel
def g(x):
    return callee.f(x) * 2.0
print(g(1.0), g.stats.cache_hits)
"""


def _probe(tmp_path, caller: str):
    """A probe package `autopilot.probe` (kernel_sources follows the modules of the package
    autopilot.kernel_cache belongs to: a copy of it under a path entry of its own) whose
    caller module is ``caller``; returns run(delta) -> (g(1.0), the rest of what it printed),
    with callee.f(x) = x + delta written first, each run in a fresh process."""
    root = tmp_path / "root" / "autopilot"
    root.mkdir(parents=True)
    for name in ("__init__.py", "kernel_cache.py"):
        (root / name).write_text((REPO / "autopilot" / name).read_text())
    probe = root / "probe"
    probe.mkdir()
    (probe / "__init__.py").write_text("")
    (probe / "caller.py").write_text(caller.format(pkg="autopilot.probe"))
    env = dict(os.environ, PYTHONPATH=str(tmp_path / "root"))
    env.pop("NUMBA_DISABLE_JIT", None)
    env.pop("NUMBA_CACHE_DIR", None)        # the caches are the probe's own __pycache__

    def run(delta, limit=None, notes=(), **more_env):
        (probe / "callee.py").write_text(_CALLEE.format(delta=delta))
        p = subprocess.run([sys.executable, "-c", "import autopilot.probe.caller"],
                           env={**env, **more_env}, cwd=tmp_path, capture_output=True,
                           text=True, timeout=300, preexec_fn=limit)
        assert p.returncode == 0, p.stderr[-2000:]
        assert [line[:len(n)] for line, n in zip(p.stderr.splitlines(), notes)] == list(notes)
        assert len(p.stderr.splitlines()) == len(notes), p.stderr[-2000:]
        value, hits = p.stdout.split(None, 1)
        return float(value), hits.strip()
    run.cache, run.env = probe / "__pycache__", env
    run.callee = probe / "callee.py"
    return run


def test_a_change_to_a_callee_in_another_file_recompiles_the_caller(tmp_path):
    """numba alone keys a cached kernel on its own file; `cache_on_sources` on every file of
    the package it reaches. The package here is a copy named like ours, so the walk sees it."""
    run = _probe(tmp_path, _CALLER)

    assert run(1.0)[0] == 4.0
    assert run(1.0) == (4.0, "Counter({(float64,): 1})")     # served from the disk cache
    assert run(2.0)[0] == 6.0                                # not the stale 4.0


def _no_file_bytes():
    import resource
    import signal

    resource.setrlimit(resource.RLIMIT_FSIZE, (0, 0))
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)


def test_a_kernel_cache_that_cannot_be_written_or_read_costs_a_compilation_not_the_run(
        tmp_path):
    """numba raises a cache file's OSError out of the call that compiled the kernel (found
    when CI's first run under RLIMIT_FSIZE ended in that traceback). `kernel`'s cache is best
    effort: the kernel runs, one note names the cache, and the cache works again after."""
    run = _probe(tmp_path, _CALLER)
    note = (f"autopilot: note: numba's kernel cache '{run.cache}' cannot be written (File too "
            f"large); kernels are compiled instead")

    assert run(1.0, limit=_no_file_bytes, notes=[note]) == (4.0, "Counter()")
    assert not list(run.cache.glob("*.nb*"))                 # nothing half-written left
    assert run(1.0) == (4.0, "Counter()")                    # compiled, and now saved
    assert run(1.0) == (4.0, "Counter({(float64,): 1})")     # served from the disk cache

    (index,) = run.cache.glob("caller.*.nbi")
    index.write_bytes(b"not a pickle")
    read = f"autopilot: note: numba's kernel cache '{index}' cannot be read (UnpicklingError)"
    assert run(1.0, notes=[read]) == (4.0, "Counter()")
    assert run(1.0) == (4.0, "Counter({(float64,): 1})")     # the index written anew

    # A stderr that cannot take the note either (on the same full disk): still not the run's.
    (run.cache.parent / "callee.py").write_text(_CALLEE.format(delta=3.0))   # recompiles g
    for damaged in (False, True):
        if damaged:
            index.write_bytes(b"not a pickle")
        with open("/dev/full", "w") as full:
            p = subprocess.run([sys.executable, "-c", "import autopilot.probe.caller"],
                               env=run.env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=full,
                               text=True, timeout=300, preexec_fn=_no_file_bytes)
        assert p.returncode == 0 and p.stdout.split()[0] == "8.0"


def test_a_kernel_with_no_folder_to_cache_in_is_compiled_not_an_import_error(tmp_path):
    """numba.njit(cache=True) raises at import where no folder for the file's cache can be
    written (its __pycache__ and the user's cache folder both unusable): `kernel` keeps the
    kernel uncached, with one note."""
    run = _probe(tmp_path, _CALLER)
    run.cache.mkdir(exist_ok=True)
    run.cache.rmdir()
    run.cache.write_text("a file where numba's folder would be")
    note = (f"autopilot: note: numba's kernel cache has no folder it can write for "
            f"'{run.callee}'; kernels are compiled instead")
    assert run(1.0, notes=[note], XDG_CACHE_HOME="/dev/null/cache") == (4.0, "Counter()")
    assert run(2.0, notes=[note], XDG_CACHE_HOME="/dev/null/cache") == (6.0, "Counter()")


_MIDDLE = """
from autopilot.kernel_cache import cache_on_sources, kernel
import {pkg}.callee as callee
@kernel
def h(x):
    return callee.f(x)
@cache_on_sources
@kernel
def g(x):
    return h(x) * 2.0
print(g(1.0), g.stats.cache_hits, h.stats.cache_hits)
"""


def test_a_change_two_calls_down_recompiles_the_kernel_between(tmp_path):
    """The frame's shape: frame_truth -> frame._control (same file, numba's own cache keyed on
    frame.py) -> tecs.tecs_step (another file). The kernel in the middle was served stale
    machine code after a change to tecs.py (found flying: a reverted tecs change still flew);
    `cache_on_sources` keys every kernel it reaches that reaches another file."""
    probe = _probe(tmp_path, _MIDDLE)

    def run(delta):
        return probe(delta)[0]

    assert run(1.0) == 4.0
    assert run(1.0) == 4.0
    assert run(2.0) == 6.0       # not the stale 4.0 through h's own cache
    assert run(1.0) == 4.0


def test_every_frame_kernel_that_reaches_another_file_is_keyed_on_its_sources():
    from numba.core.registry import CPUDispatcher

    from autopilot import frame

    own = {frame.__file__}
    for name, obj in vars(frame).items():
        if isinstance(obj, CPUDispatcher) and obj.py_func.__module__ == frame.__name__:
            reach = set(kernel_sources(obj))
            if reach - own:
                assert getattr(obj, "kernel_sources", None) == tuple(sorted(reach)), name
