"""A cache of trims and linearisations, keyed by everything that determines them (issue 14).

A campaign flies thousands of runs at a handful of operating points; each run's trim and
linearisation of both axes cost about 85 ms, most of a 60 s run's fixed cost. The
linearisation is a pure function of

- the aircraft profile's text and JSBSim's version (the model); for a profile with a gains
  overlay (``autopilot tune``'s candidates, ``--gains``), whose text is the merged document,
  the merged document without the controller tables (`PLANT_BLIND_TABLES`): trim and
  linearisation never read a gain, so every candidate of a tune shares the shipped gains'
  trims and models (checked bit for bit in tests/test_cache.py); either way with the
  contents of a ``fuzzy.rules`` file the profile names (conservative: the plant never reads
  it, but the key covers what the profile says outside its gains),
- the harness's version and the source of its plant modules (the method),
- the operating point (altitude, calibrated airspeed, flight-path angle), the frame rate and
  the scenario's ``[mass]`` (point mass weight and position: mass and CG),

and not of the scenario's seed (JSBSim's random streams only feed turbulence, which is
switched on after the design; checked on the c172p and the c172x, bit for bit). The key is
the SHA-256 of those, each float written as its exact hex form.

Where the flying session comes from (the subtlety of a cache). The linearisation's probes run
the engine for 150 simulated seconds and leave the session in a history-dependent state: a
re-trim afterwards does *not* give the bits of a plain trim (266 of 678 properties differ, u
by 8e-5 ft/s). So the flown session is never the linearised one: every run trims a fresh
session once and flies it, and a miss linearises in a second fresh session, configured and
trimmed the same way, that is then thrown away. Hit or miss, cache on or off, the flight
starts from the same bits. A hit is also checked: the fresh trim must equal the cached
TrimPoint bit for bit, or the entry is stale and is recomputed.

Two layers: a per-process memory layer (a small LRU) and, optionally, a folder on disk
(a campaign's ``DIR/cache/<key>.npz``), float64 arrays in NumPy's binary format, so a
round trip is bit-exact. A file that cannot be read (truncated, corrupt, another format)
is ignored with a `CacheWarning` and overwritten with the recomputed entry; writes go
through a temporary file and an atomic rename, so two workers writing the same key are safe.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import threading
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import jsbsim
import numpy as np

import autopilot
from autopilot.files import CacheWarning, write_npz
from autopilot.plant.lateral import LateralModel, linearise_lateral
from autopilot.plant.linearise import LongitudinalModel, linearise
from autopilot.plant.session import JSBSimSession
from autopilot.plant.trim import TrimPoint, trim
from autopilot.profile import PLANT_BLIND_TABLES, AircraftProfile

__all__ = ["Linearisation", "LinearisationCache", "CacheWarning", "cache_key", "linearised",
           "settings", "current_settings", "CACHE_FORMAT", "trim_and_linearise",
           "PLANT_BLIND_TABLES", "computed"]

#: Bumped when the file layout changes; part of the key, so old files are never read.
CACHE_FORMAT = 1
_PLANT_SOURCES = ("trim.py", "linearise.py", "lateral.py", "session.py")
_TRIM_FLOATS = tuple(f.name for f in dataclasses.fields(TrimPoint) if f.name != "aircraft")


@dataclass(frozen=True)
class Linearisation:
    """The trim and both axes' models at one operating point."""

    trim: TrimPoint
    longitudinal: LongitudinalModel
    lateral: LateralModel


def _harness_digest() -> str:
    """The package version and the source of the modules that trim and linearise."""
    h = hashlib.sha256(autopilot.__version__.encode())
    here = Path(__file__).resolve().parent
    for name in _PLANT_SOURCES:
        h.update(name.encode())
        h.update((here / name).read_bytes())
    return h.hexdigest()


_HARNESS: str | None = None


def _profile_identity(profile: AircraftProfile) -> dict[str, Any]:
    """What of the profile goes into the key: its text, or for a profile with a gains
    overlay, its merged document without the `PLANT_BLIND_TABLES` (JSON with sorted keys;
    floats as their repr, which round-trips exactly)."""
    ident = profile.identity()     # the text, and a fuzzy.rules file's contents if it names one
    if not profile.gains:
        return ident
    seen = {k: v for k, v in profile.doc.items() if k not in PLANT_BLIND_TABLES}
    out = {"profile_doc_seen_by_plant": json.dumps(seen, sort_keys=True)}
    if "fuzzy_rules" in ident:
        out["fuzzy_rules"] = ident["fuzzy_rules"]
    return out


def cache_key(profile: AircraftProfile, *, altitude_ft: float, airspeed_kts: float,
              gamma_deg: float, rate_hz: float, mass: Mapping[str, float] | None = None,
              jsbsim_version: str | None = None, harness: str | None = None) -> str:
    """SHA-256 (hex) of everything that determines a trim and its linearisations.

    Controller gains do not: a profile with a gains overlay is keyed by what the plant sees of
    it (`PLANT_BLIND_TABLES` left out), so overlays that differ only in gains share a key.

    ``jsbsim_version`` and ``harness`` default to the running ones (they are parameters so
    that tests can show the key moves with them).
    """
    global _HARNESS
    if harness is None:
        if _HARNESS is None:
            _HARNESS = _harness_digest()
        harness = _HARNESS
    doc = {"format": CACHE_FORMAT, **_profile_identity(profile), "model": profile.model,
           "jsbsim": jsbsim.__version__ if jsbsim_version is None else jsbsim_version,
           "harness": harness,
           "altitude_ft": float(altitude_ft).hex(), "airspeed_kts": float(airspeed_kts).hex(),
           "gamma_deg": float(gamma_deg).hex(), "rate_hz": float(rate_hz).hex(),
           "mass": {k: float(v).hex() for k, v in sorted((mass or {}).items())}}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)   # a private copy: nothing outside can alias it
    a.setflags(write=False)
    return a


def _pack(lin: Linearisation) -> dict[str, np.ndarray]:
    t, m, lat = lin.trim, lin.longitudinal, lin.lateral
    return {"format": np.array([CACHE_FORMAT]), "aircraft": np.array(t.aircraft),
            "trim": np.array([getattr(t, f) for f in _TRIM_FLOATS], dtype=np.float64),
            "M": m.M, "A": m.A, "B": m.B, "C": m.C,
            "mass_iyy": np.array([m.mass_slug, m.iyy_slug_ft2], dtype=np.float64),
            "F_lat": lat.F, "G_lat": lat.G}


_SHAPES = {"trim": (len(_TRIM_FLOATS),), "M": (5, 5), "A": (5, 5), "B": (5, 2), "C": (4, 5),
           "mass_iyy": (2,), "F_lat": (5, 5), "G_lat": (5, 2)}


def _unpack(z: Mapping[str, np.ndarray]) -> Linearisation:
    if int(z["format"][0]) != CACHE_FORMAT:
        raise ValueError(f"format {int(z['format'][0])}, expected {CACHE_FORMAT}")
    for name, shape in _SHAPES.items():
        a = z[name]
        if a.dtype != np.float64 or a.shape != shape:
            raise ValueError(f"{name}: expected float64 {shape} but found {a.dtype} {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: not finite")
    t = TrimPoint(aircraft=str(z["aircraft"][()]),
                  **{f: float(v) for f, v in zip(_TRIM_FLOATS, z["trim"])})
    mass, iyy = (float(v) for v in z["mass_iyy"])
    model = LongitudinalModel(trim=t, M=_frozen(z["M"]), A=_frozen(z["A"]), B=_frozen(z["B"]),
                              C=_frozen(z["C"]), mass_slug=mass, iyy_slug_ft2=iyy)
    lat = LateralModel(trim=t, F=_frozen(z["F_lat"]), G=_frozen(z["G_lat"]))
    return Linearisation(trim=t, longitudinal=model, lateral=lat)


class LinearisationCache:
    """Memory (LRU, ``max_entries``) in front of an optional folder of ``<key>.npz`` files.

    ``hits``, ``misses`` and ``disk_hits`` count what `get` found.
    """

    def __init__(self, folder: str | os.PathLike | None = None, *, max_entries: int = 256) -> None:
        self.folder = Path(folder) if folder is not None else None
        self.max_entries = max_entries
        self._memory: OrderedDict[str, Linearisation] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = self.misses = self.disk_hits = 0

    def path(self, key: str) -> Path | None:
        return self.folder / f"{key}.npz" if self.folder is not None else None

    def get(self, key: str) -> Linearisation | None:
        with self._lock:
            lin = self._memory.get(key)
            if lin is not None:
                self._memory.move_to_end(key)
                self.hits += 1
                return lin
        lin = self._read(key)
        if lin is None:
            self.misses += 1
            return None
        self.disk_hits += 1
        self._remember(key, lin)
        return lin

    def put(self, key: str, lin: Linearisation) -> None:
        self._remember(key, lin)
        self._write(key, lin)

    def forget(self, key: str) -> None:
        with self._lock:
            self._memory.pop(key, None)

    def clear_memory(self) -> None:
        with self._lock:
            self._memory.clear()

    def _remember(self, key: str, lin: Linearisation) -> None:
        with self._lock:
            self._memory[key] = lin
            self._memory.move_to_end(key)
            while len(self._memory) > self.max_entries:
                self._memory.popitem(last=False)

    def _read(self, key: str) -> Linearisation | None:
        path = self.path(key)
        if path is None or not path.exists():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                return _unpack(z)
        except Exception as exc:   # noqa: BLE001 - any unreadable file is recomputed, never fatal
            warnings.warn(f"linearisation cache: ignoring unreadable {path} "
                          f"({type(exc).__name__}: {exc}); recomputing", CacheWarning, stacklevel=3)
            return None

    def _write(self, key: str, lin: Linearisation) -> None:
        path = self.path(key)
        if path is not None:
            write_npz(path, _pack(lin), what="linearisation cache")


# The process's settings: a campaign worker sets them per task (autopilot.campaign.worker.fly).
_caches: dict[str | None, LinearisationCache] = {}
_state = threading.local()
# Trims and linearisations this process has computed in `linearised` (misses, and every call
# with the cache off): what a campaign counts of the work its cache did not save.
_computed = [0]


def computed() -> int:
    """How many operating points `linearised` has trimmed and linearised in this process."""
    return _computed[0]


def _cache_for(folder: str | os.PathLike | None) -> LinearisationCache:
    k = str(Path(folder).resolve()) if folder is not None else None
    c = _caches.get(k)
    if c is None:
        c = _caches[k] = LinearisationCache(k)
    return c


def current_settings() -> tuple[bool, str | None]:
    """(enabled, folder) in force for this thread: default (True, None), memory only."""
    return getattr(_state, "enabled", True), getattr(_state, "folder", None)


@contextlib.contextmanager
def settings(*, enabled: bool = True, folder: str | os.PathLike | None = None) -> Iterator[None]:
    """Use (or not) the cache, with ``folder`` on disk, inside the block."""
    old = current_settings()
    _state.enabled, _state.folder = enabled, (str(folder) if folder is not None else None)
    try:
        yield
    finally:
        _state.enabled, _state.folder = old


def trim_and_linearise(session: JSBSimSession, *, altitude_ft: float, airspeed_kts: float,
                       gamma_deg: float) -> Linearisation:
    """Trim ``session`` and linearise both axes there (the session is left perturbed)."""
    t = trim(session, altitude_ft=altitude_ft, airspeed_kts=airspeed_kts, gamma_deg=gamma_deg)
    lateral = linearise_lateral(session, t)
    model = linearise(session, t, retrim=False)
    return Linearisation(trim=t, longitudinal=model, lateral=lateral)


def linearised(profile: AircraftProfile, t0: TrimPoint, *, rate_hz: float,
               mass: Mapping[str, float] | None, configure: Callable[[JSBSimSession], Any],
               cache: LinearisationCache | bool | None = None) -> Linearisation:
    """Both axes' models about ``t0``, the trim of a fresh session just configured.

    Parameters
    ----------
    t0 : TrimPoint
        The flying session's own trim: a hit must equal it bit for bit.
    configure : callable
        Applied to a fresh session before its trim, as to the flying one (the mass).
    cache : LinearisationCache, bool or None
        None: this thread's `settings`; False: compute; True: the memory cache.

    On a miss the linearisation runs in a separate fresh session (see the module doc), so
    the caller's session is never touched.
    """
    if cache is None:
        enabled, folder = current_settings()
        cache = _cache_for(folder) if enabled else False
    elif cache is True:
        cache = _cache_for(None)
    key = None
    if cache is not False:
        key = cache_key(profile, altitude_ft=t0.altitude_ft, airspeed_kts=t0.airspeed_kts,
                        gamma_deg=t0.gamma_deg, rate_hz=rate_hz, mass=mass)
        lin = cache.get(key)
        if lin is not None:
            if lin.trim == t0:
                return lin
            warnings.warn(f"linearisation cache: entry {key[:12]} has a different trim than "
                          f"this session's; recomputing", CacheWarning, stacklevel=2)
            cache.forget(key)
    with JSBSimSession(profile, rate_hz=rate_hz, seed=0) as probe:
        configure(probe)
        lin = trim_and_linearise(probe, altitude_ft=t0.altitude_ft, airspeed_kts=t0.airspeed_kts,
                                 gamma_deg=t0.gamma_deg)
    _computed[0] += 1
    if lin.trim != t0:
        # Not expected (a fresh session trims deterministically): never cache such a pair,
        # and design on the models of the flying trim's point all the same.
        return lin
    lin = Linearisation(
        trim=t0,
        longitudinal=dataclasses.replace(lin.longitudinal, trim=t0, M=_frozen(lin.longitudinal.M),
                                         A=_frozen(lin.longitudinal.A), B=_frozen(lin.longitudinal.B),
                                         C=_frozen(lin.longitudinal.C), _cache={}),
        lateral=dataclasses.replace(lin.lateral, trim=t0, F=_frozen(lin.lateral.F),
                                    G=_frozen(lin.lateral.G)))
    if cache is not False:
        cache.put(key, lin)
    return lin
