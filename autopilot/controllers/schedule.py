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
grid). Every node's model comes from `autopilot.plant.cache.linearised`, so a second run in
the process, and a campaign with its disk cache, hit the cache; the built schedule itself is
kept per process, keyed by the profile text, the rate and the mass.

The per-frame update is one small compiled kernel, `fast.schedule_step`.
"""

from __future__ import annotations

import hashlib
import json
import threading
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from autopilot.errors import ConfigError, TrimError

__all__ = ["KCAS_GRID", "ALTITUDE_GRID_FT", "GainSchedule", "build_schedule", "SCHEDULABLE",
           "check_schedulable", "attach_schedule"]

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


def _node(profile, t, model) -> np.ndarray:
    from autopilot.controllers.autopilots import _design, _feedforward

    K = _design(profile, model).K
    N = _feedforward(model)
    return np.concatenate([K.ravel(), N.ravel(),
                           [t.u_fps, t.w_fps, t.theta_rad, t.throttle, t.elevator]])


def build_schedule(profile, *, rate_hz: float, mass: Mapping[str, float] | None,
                   configure: Callable[[Any], Any]) -> GainSchedule:
    """The profile's gain schedule, built once per (profile, rate, mass) in the process.

    ``configure`` is applied to every fresh session before its trim, as to the flown one.
    Each node's models come through `linearised` under this thread's cache settings (a
    campaign's disk cache); with the cache off (``--no-cache``) the grid is rebuilt too.
    """
    from autopilot.controllers import fast
    from autopilot.plant.cache import linearised
    from autopilot.plant.session import JSBSimSession
    from autopilot.plant.trim import trim

    key = hashlib.sha256(json.dumps(
        {"profile": profile.text, **{k: v for k, v in profile.identity().items()
                                     if k != "profile_text"},
         "rate_hz": float(rate_hz).hex(),
         "mass": {k: float(v).hex() for k, v in sorted((mass or {}).items())}},
        sort_keys=True).encode()).hexdigest()
    from autopilot.plant.cache import current_settings

    use_cache = current_settings()[0]   # a campaign's --no-cache recomputes the grid too
    with _lock:
        hit = _schedules.get(key) if use_cache else None
    if hit is not None:
        return hit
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
    table = np.ascontiguousarray(rows.reshape(-1, fast.SCHED_COLS))
    table.setflags(write=False)
    trimmed = ok.copy()
    trimmed.setflags(write=False)
    sched = GainSchedule(kcas=KCAS_GRID, altitude_ft=ALTITUDE_GRID_FT, table=table, trimmed=trimmed)
    if use_cache:
        with _lock:
            _schedules[key] = sched
    return sched


def attach_schedule(ap, s, profile, *, configure: Callable[[Any], Any], vc_kts: float,
                    h_ft: float) -> Callable[[float, float], None]:
    """Give autopilot ``ap`` the profile's schedule for scenario ``s``, set at the starting
    flight condition (so a bumpless engagement sees it), and return its per-frame update."""
    check_schedulable(s.source, ap.name, s.schedule)
    ap.use_schedule(build_schedule(profile, rate_hz=s.rate_hz, mass=s.mass, configure=configure))
    ap.schedule(vc_kts, h_ft)
    return ap.schedule
