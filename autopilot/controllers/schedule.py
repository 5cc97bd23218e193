"""Gain scheduling of fpid-lqr's inner loop across airspeed and altitude (issue 10).

``scenario.schedule = "scheduled"``: the LQR gain K, the feedforward N and the trim references
(u0, w0, theta0, throttle0 and the trimmed elevator) are read each frame, bilinearly in
(calibrated airspeed, altitude), from a grid of trims and linearisations. Each grid node is
designed exactly as the fixed autopilot is at its own trim (`design_inner_loop` with the
profile's weights, then `_feedforward`), so at a node the scheduled autopilot is the fixed one
designed there. The elevator is scheduled as an offset about the design trim's pitch trim,
which the run keeps (the FCS still sums command and pitch trim; the command limits stay those
of the design trim).

The grid: KCAS 70 to 120 every 10, altitude 1000 to 11000 ft every 2000 (`KCAS_GRID`,
`ALTITUDE_GRID_FT`), only nodes inside the profile's declared envelope
(`profile.airspeed_by_altitude`). A node outside it, or one JSBSim does not trim, takes the
values of the nearest valid node of its altitude row (the edge holds, as it does outside the
grid). Every node's model comes from `autopilot.plant.cache.linearised`.

The built schedule is cached like a linearisation (issue 10: its 34 trims and linearisations
took about 14 s on the first use in every process), in memory and on disk, keyed by the
SHA-256 of everything it depends on (`schedule_key`): what the plant and the design read of
the profile (`autopilot.plant.cache`'s profile identity: its text, or an overlay's document
without the controller-gain tables), JSBSim's version, the harness's version and the source
of the plant modules, of this module and of the design (autopilots.py, lqr.py), the versions
of numpy, scipy and python-control (the Riccati solve), the rate, the mass and the grid. The
folder is the campaign's (``DIR/cache/schedules/``, the thread's `settings`) or else the
user's (`default_cache_dir`: ``$AUTOPILOT_CACHE_DIR``, else ``$XDG_CACHE_HOME/autopilot``,
else ``~/.cache/autopilot``; with no home to name it by, memory only), so a second process or a campaign worker reads the file (a few
ms) instead of building. A hit is the built table bit for bit (float64 in NumPy's format); a
file that cannot be read is ignored with a `CacheWarning` and rewritten; writes are atomic.
``--no-cache`` (the settings' ``enabled=False``) builds and stores nothing.

The per-frame update is one small compiled kernel, `fast.schedule_step`.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from autopilot.errors import ConfigError, TrimError
from autopilot.files import CacheWarning, default_cache_dir, write_npz

__all__ = ["KCAS_GRID", "ALTITUDE_GRID_FT", "GainSchedule", "build_schedule", "SCHEDULABLE",
           "check_schedulable", "attach_schedule", "schedule_key", "default_cache_dir",
           "SCHEDULE_FORMAT", "cache_stats"]

KCAS_GRID = (70.0, 80.0, 90.0, 100.0, 110.0, 120.0)
ALTITUDE_GRID_FT = (1000.0, 3000.0, 5000.0, 7000.0, 9000.0, 11000.0)
#: The controllers with a model-based inner loop, the only ones a schedule applies to.
from autopilot.interfaces import SCHEDULABLE  # noqa: E402 - one list, at the bottom layer
SCHEDULES = ("fixed", "scheduled")


def check_schedulable(source: str, controller: str, schedule: str) -> None:
    """Refuse ``scheduled`` for a controller without a model-based inner loop."""
    if schedule == "scheduled" and controller not in SCHEDULABLE:
        raise ConfigError(f"{source}: scenario.schedule = 'scheduled': gain scheduling applies "
                          f"only to the controllers with an LQR inner loop ({', '.join(SCHEDULABLE)}),"
                          f" not to {controller!r}")


@dataclass(frozen=True)
class GainSchedule:
    """The grid and its designs.

    kcas, altitude_ft : (nv,), (nh,) the grid's axes.
    table : (nh * nv, fast.SCHED_COLS) node (i, j) at row i * nv + j: K (2 x 4, row-major),
        N (4 x 2, row-major), u0 (ft/s), w0 (ft/s), theta0 (rad), throttle0, elevator trim
        (absolute: `DualLQRFuzzyPID.use_schedule` takes the design trim's off).
    trimmed : (nh, nv) bool, the nodes designed at their own trim (the others copied).
    """

    kcas: tuple[float, ...]
    altitude_ft: tuple[float, ...]
    table: np.ndarray
    trimmed: np.ndarray

    def as_dict(self) -> dict[str, Any]:
        return {"kind": "scheduled", "interpolation": "bilinear in (vc_kts, h_ft), edges held",
                "kcas": list(self.kcas), "altitude_ft": list(self.altitude_ft),
                "columns": ["K11", "K12", "K13", "K14", "K21", "K22", "K23", "K24",
                            "N11", "N12", "N21", "N22", "N31", "N32", "N41", "N42",
                            "u0_fps", "w0_fps", "theta0_rad", "throttle0", "elevator_trim"],
                "table": self.table.tolist(), "trimmed": self.trimmed.tolist()}


_schedules: dict[str, GainSchedule] = {}
_lock = threading.Lock()
#: What `build_schedule` found, this process: memory hits, disk hits, builds.
cache_stats = {"hits": 0, "disk_hits": 0, "misses": 0}
#: Bumped when the file layout changes; part of the key.
SCHEDULE_FORMAT = 1
_DESIGN_SOURCES = ("schedule.py", "autopilots.py", "lqr.py")
_SUBFOLDER = "schedules"


def _design_digest() -> str:
    """The harness and plant digest of the linearisation cache, with the design's sources and
    the versions of the libraries of the Riccati solve."""
    import control
    import scipy

    from autopilot.plant import cache

    h = hashlib.sha256(cache._harness_digest().encode())
    here = Path(__file__).resolve().parent
    for name in _DESIGN_SOURCES:
        h.update(name.encode() + b"\0")
        h.update((here / name).read_bytes())
    for lib in (np, scipy, control):
        h.update(f"{lib.__name__} {lib.__version__}".encode())
    return h.hexdigest()


_DESIGN: str | None = None


def schedule_key(profile, *, rate_hz: float, mass: Mapping[str, float] | None,
                 jsbsim_version: str | None = None, harness: str | None = None) -> str:
    """SHA-256 (hex) of everything the profile's gain schedule depends on (module docstring).

    ``jsbsim_version`` and ``harness`` default to the running ones (parameters so that tests
    can show the key moves with them).
    """
    import jsbsim

    from autopilot.controllers import fast
    from autopilot.plant.cache import _profile_identity

    global _DESIGN
    if harness is None:
        if _DESIGN is None:
            _DESIGN = _design_digest()
        harness = _DESIGN
    doc = {"format": SCHEDULE_FORMAT, "kind": "gain schedule", **_profile_identity(profile),
           "model": profile.model,
           "jsbsim": jsbsim.__version__ if jsbsim_version is None else jsbsim_version,
           "harness": harness, "rate_hz": float(rate_hz).hex(),
           "mass": {k: float(v).hex() for k, v in sorted((mass or {}).items())},
           "kcas": [float(v).hex() for v in KCAS_GRID],
           "altitude_ft": [float(v).hex() for v in ALTITUDE_GRID_FT], "columns": fast.SCHED_COLS}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _path(folder: str | os.PathLike, key: str) -> Path:
    return Path(folder) / _SUBFOLDER / f"{key}.npz"


def _read(path: Path) -> GainSchedule | None:
    """The schedule in ``path``; None (and a CacheWarning if it exists) when unreadable."""
    from autopilot.controllers import fast

    if not path.exists():
        return None
    nh, nv = len(ALTITUDE_GRID_FT), len(KCAS_GRID)
    try:
        with np.load(path, allow_pickle=False) as z:
            if int(z["format"][0]) != SCHEDULE_FORMAT:
                raise ValueError(f"format {int(z['format'][0])}, expected {SCHEDULE_FORMAT}")
            table, trimmed = z["table"], z["trimmed"]
            kcas, alt = z["kcas"], z["altitude_ft"]
        if table.dtype != np.float64 or table.shape != (nh * nv, fast.SCHED_COLS):
            raise ValueError(f"table: expected float64 {(nh * nv, fast.SCHED_COLS)} but found "
                             f"{table.dtype} {table.shape}")
        if trimmed.dtype != np.bool_ or trimmed.shape != (nh, nv):
            raise ValueError(f"trimmed: expected bool {(nh, nv)} but found {trimmed.dtype} {trimmed.shape}")
        if tuple(kcas.tolist()) != KCAS_GRID or tuple(alt.tolist()) != ALTITUDE_GRID_FT:
            raise ValueError("the grid's axes are not this module's")
        if not np.all(np.isfinite(table)):
            raise ValueError("table: not finite")
    except Exception as exc:   # noqa: BLE001 - any unreadable file is rebuilt, never fatal
        warnings.warn(f"gain schedule cache: ignoring unreadable {path} "
                      f"({type(exc).__name__}: {exc}); rebuilding", CacheWarning, stacklevel=3)
        return None
    return _frozen(table, trimmed)


def _write(path: Path, sched: GainSchedule) -> None:
    write_npz(path, {"format": np.array([SCHEDULE_FORMAT]), "table": sched.table,
                     "trimmed": sched.trimmed, "kcas": np.array(sched.kcas),
                     "altitude_ft": np.array(sched.altitude_ft)}, what="gain schedule cache")


def _frozen(table: np.ndarray, trimmed: np.ndarray) -> GainSchedule:
    table = np.ascontiguousarray(table, dtype=np.float64)
    table.setflags(write=False)
    trimmed = np.array(trimmed, dtype=bool)
    trimmed.setflags(write=False)
    return GainSchedule(kcas=KCAS_GRID, altitude_ft=ALTITUDE_GRID_FT, table=table, trimmed=trimmed)


def _node(profile, t, model) -> np.ndarray:
    from autopilot.controllers.autopilots import _design, _feedforward

    K = _design(profile, model).K
    N = _feedforward(model)
    return np.concatenate([K.ravel(), N.ravel(),
                           [t.u_fps, t.w_fps, t.theta_rad, t.throttle, t.elevator]])


def build_schedule(profile, *, rate_hz: float, mass: Mapping[str, float] | None,
                   configure: Callable[[Any], Any]) -> GainSchedule:
    """The profile's gain schedule: from memory, from the disk cache, or built (module doc).

    ``configure`` is applied to every fresh session before its trim, as to the flown one:
    it must be the scenario's ``[mass]`` as given to ``mass``, which keys the cache. Each
    node's models come through `linearised` under this thread's cache settings (a
    campaign's disk cache); with the cache off (``--no-cache``) the grid is rebuilt and
    neither read nor stored.
    """
    from autopilot.plant.cache import current_settings

    use_cache, folder = current_settings()
    if not use_cache:
        return _build(profile, rate_hz=rate_hz, mass=mass, configure=configure)
    key = schedule_key(profile, rate_hz=rate_hz, mass=mass)
    with _lock:
        hit = _schedules.get(key)
        if hit is not None:
            cache_stats["hits"] += 1
            return hit
    base = folder if folder is not None else default_cache_dir()
    path = _path(base, key) if base is not None else None     # None: no home, memory only
    sched = _read(path) if path is not None else None
    if sched is not None:
        cache_stats["disk_hits"] += 1
    else:
        cache_stats["misses"] += 1
        sched = _build(profile, rate_hz=rate_hz, mass=mass, configure=configure)
        if path is not None:
            _write(path, sched)
    with _lock:
        _schedules[key] = sched
    return sched


def _build(profile, *, rate_hz: float, mass: Mapping[str, float] | None,
           configure: Callable[[Any], Any]) -> GainSchedule:
    """Trim, linearise and design every node of the grid."""
    from autopilot.controllers import fast
    from autopilot.plant.cache import linearised
    from autopilot.plant.session import JSBSimSession
    from autopilot.plant.trim import trim

    nh, nv = len(ALTITUDE_GRID_FT), len(KCAS_GRID)
    rows = np.full((nh, nv, fast.SCHED_COLS), np.nan)
    ok = np.zeros((nh, nv), dtype=bool)
    env = profile.airspeed_by_altitude
    for i, h in enumerate(ALTITUDE_GRID_FT):
        lo, hi = env.at(h) if env is not None else (profile.airspeed_min_kts, profile.airspeed_max_kts)
        lo, hi = max(lo, profile.airspeed_min_kts), min(hi, profile.airspeed_max_kts)
        if h > profile.altitude_max_ft or h < profile.h_min_agl_ft:
            continue
        for j, v in enumerate(KCAS_GRID):
            if not lo <= v <= hi:
                continue
            # The node's trim in a fresh session (what `linearised` checks a hit against).
            try:
                with JSBSimSession(profile, rate_hz=rate_hz, seed=0) as sess:
                    configure(sess)
                    t = trim(sess, altitude_ft=h, airspeed_kts=v, gamma_deg=0.0)
            except TrimError:
                continue
            lin = linearised(profile, t, rate_hz=rate_hz, mass=mass, configure=configure)
            rows[i, j] = _node(profile, t, lin.longitudinal)
            ok[i, j] = True
    full = ok.any(axis=1)
    if not full.any():
        raise ConfigError(f"{profile.path}: scenario.schedule = 'scheduled': no node of the grid "
                          f"(KCAS {KCAS_GRID}, altitude {ALTITUDE_GRID_FT} ft) trims")
    for i in np.flatnonzero(full):
        valid = np.flatnonzero(ok[i])
        for j in range(nv):
            if not ok[i, j]:
                rows[i, j] = rows[i, valid[np.argmin(np.abs(valid - j))]]
    filled = np.flatnonzero(full)
    for i in range(nh):   # a row without a trimmed node: the nearest row's (the axes stay uniform)
        if not full[i]:
            rows[i] = rows[filled[np.argmin(np.abs(filled - i))]]
    return _frozen(rows.reshape(-1, fast.SCHED_COLS), ok)


def attach_schedule(ap, s, profile, *, configure: Callable[[Any], Any], vc_kts: float,
                    h_ft: float) -> Callable[[float, float], None]:
    """Give autopilot ``ap`` the profile's schedule for scenario ``s``, set at the starting
    flight condition (so a bumpless engagement sees it), and return its per-frame update."""
    check_schedulable(s.source, ap.name, s.schedule)
    ap.use_schedule(build_schedule(profile, rate_hz=s.rate_hz, mass=s.mass, configure=configure))
    ap.schedule(vc_kts, h_ft)
    return ap.schedule
