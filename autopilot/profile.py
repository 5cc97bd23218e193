"""Aircraft profiles: one TOML file per stock JSBSim aircraft under aircraft/."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from autopilot.config import Field, Table, check_table, is_file, load_toml
from autopilot.errors import ConfigError

__all__ = ["AircraftProfile", "LoopGains", "load_profile", "profile_path", "AIRCRAFT_DIR",
           "available_profiles"]

AIRCRAFT_DIR = Path(__file__).resolve().parent.parent / "aircraft"

_GAINS = Table({
    "kp": Field(float, doc="proportional gain K0"),
    "ki": Field(float, doc="integral gain K0"),
    "kd": Field(float, doc="derivative gain K0"),
    "kp_span": Field(float, lo=0.0, doc="fuzzy span s of kp: K = K0 + s * dK, dK in [-1, 1]"),
    "ki_span": Field(float, lo=0.0),
    "kd_span": Field(float, lo=0.0),
    "e_scale": Field(float, positive=True, doc="error that maps to the edge of the fuzzy universe"),
    "de_scale": Field(float, positive=True, doc="error rate that maps to the edge of the universe"),
    "out_min": Field(float, doc="lower output limit"),
    "out_max": Field(float, doc="upper output limit"),
    "rate_limit": Field(float, required=False, default=math.inf, positive=True,
                        doc="largest rate of change of the loop's demand (reference), per second"),
})

_SCHEMA = Table({
    "aircraft": Table({
        "name": Field(str), "model": Field(str), "description": Field(str, required=False, default=""),
    }),
    "commands": Table({
        "elevator": Field(str), "throttle": Field(str), "pitch_trim": Field(str),
        "elevator_min": Field(float, lo=-1.0, hi=0.0), "elevator_max": Field(float, lo=0.0, hi=1.0),
        "throttle_min": Field(float, lo=0.0, hi=1.0), "throttle_max": Field(float, lo=0.0, hi=1.0),
    }),
    "design_point": Table({
        "altitude_ft": Field(float, lo=0.0), "airspeed_kts": Field(float, positive=True),
        "gamma_deg": Field(float, lo=-10.0, hi=10.0),
    }),
    "envelope": Table({
        "airspeed_min_kts": Field(float, positive=True), "airspeed_max_kts": Field(float, positive=True),
        "altitude_max_ft": Field(float, positive=True), "alpha_max_deg": Field(float, positive=True),
        "vt_max_fps": Field(float, positive=True), "h_min_agl_ft": Field(float, lo=0.0),
    }),
    "lqr": Table({
        "q": Field(list, item=float, length=4, lo=0.0, doc="diagonal state weights on [u w q theta]"),
        "r": Field(list, item=float, length=2, positive=True, doc="diagonal input weights on [elevator throttle]"),
    }),
    "fpid_lqr": Table({"altitude": _GAINS, "airspeed": _GAINS}),
    "fpid": Table({"altitude": _GAINS, "airspeed": _GAINS}),
    "jsbsim_ap": Table({"airspeed": _GAINS}, required=False),
})


@dataclass(frozen=True)
class LoopGains:
    """Gains of one PID loop: K0, the fuzzy spans s, the input scalings, the output limits."""

    kp: float
    ki: float
    kd: float
    kp_span: float
    ki_span: float
    kd_span: float
    e_scale: float
    de_scale: float
    out_min: float
    out_max: float
    rate_limit: float = math.inf


@dataclass(frozen=True)
class AircraftProfile:
    """A validated aircraft profile (see aircraft/c172p.toml for the meaning of each key)."""

    path: Path
    text: str
    name: str
    model: str
    description: str
    elevator_cmd: str
    throttle_cmd: str
    pitch_trim_cmd: str
    elevator_limits: tuple[float, float]
    throttle_limits: tuple[float, float]
    design_altitude_ft: float
    design_airspeed_kts: float
    design_gamma_deg: float
    airspeed_min_kts: float
    airspeed_max_kts: float
    altitude_max_ft: float
    alpha_max_deg: float
    vt_max_fps: float
    h_min_agl_ft: float
    lqr_q: tuple[float, ...]
    lqr_r: tuple[float, ...]
    loops: dict[str, dict[str, LoopGains]]


def profile_path(name_or_path: str | Path) -> Path:
    """Resolve an aircraft name (c172p) or a path to its TOML file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.parent != Path("."):
        return p
    return AIRCRAFT_DIR / f"{name_or_path}.toml"


def available_profiles() -> list[str]:
    return sorted(p.stem for p in AIRCRAFT_DIR.glob("*.toml"))


def load_profile(name_or_path: str | Path) -> AircraftProfile:
    """Load and validate an aircraft profile; ConfigError names the file and the key."""
    path = profile_path(name_or_path)
    if not is_file(path) and path.parent == AIRCRAFT_DIR:
        raise ConfigError(f"unknown aircraft {str(name_or_path)!r}: expected one of "
                          f"{', '.join(available_profiles())} (profiles in {AIRCRAFT_DIR})")
    doc, text = load_toml(path)
    d = check_table(str(path), doc, _SCHEMA)
    c, e = d["commands"], d["envelope"]
    for lo, hi in (("elevator_min", "elevator_max"), ("throttle_min", "throttle_max")):
        if c[lo] >= c[hi]:
            raise ConfigError(f"{path}: commands.{lo} = {c[lo]!r} must be below commands.{hi} = {c[hi]!r}")
    if e["airspeed_min_kts"] >= e["airspeed_max_kts"]:
        raise ConfigError(f"{path}: envelope.airspeed_min_kts = {e['airspeed_min_kts']!r} must be below "
                          f"envelope.airspeed_max_kts = {e['airspeed_max_kts']!r}")
    loops: dict[str, dict[str, LoopGains]] = {}
    for ctrl in ("fpid_lqr", "fpid", "jsbsim_ap"):
        if ctrl not in d:
            continue
        loops[ctrl] = {}
        for loop, g in d[ctrl].items():
            if g["out_min"] >= g["out_max"]:
                raise ConfigError(f"{path}: {ctrl}.{loop}.out_min = {g['out_min']!r} must be below "
                                  f"{ctrl}.{loop}.out_max = {g['out_max']!r}")
            loops[ctrl][loop] = LoopGains(**g)
    dp = d["design_point"]
    return AircraftProfile(
        path=path, text=text, name=d["aircraft"]["name"], model=d["aircraft"]["model"],
        description=d["aircraft"]["description"],
        elevator_cmd=c["elevator"], throttle_cmd=c["throttle"], pitch_trim_cmd=c["pitch_trim"],
        elevator_limits=(c["elevator_min"], c["elevator_max"]),
        throttle_limits=(c["throttle_min"], c["throttle_max"]),
        design_altitude_ft=dp["altitude_ft"], design_airspeed_kts=dp["airspeed_kts"],
        design_gamma_deg=dp["gamma_deg"],
        airspeed_min_kts=e["airspeed_min_kts"], airspeed_max_kts=e["airspeed_max_kts"],
        altitude_max_ft=e["altitude_max_ft"], alpha_max_deg=e["alpha_max_deg"],
        vt_max_fps=e["vt_max_fps"], h_min_agl_ft=e["h_min_agl_ft"],
        lqr_q=tuple(d["lqr"]["q"]), lqr_r=tuple(d["lqr"]["r"]), loops=loops,
    )


def profile_as_dict(p: AircraftProfile) -> dict[str, Any]:
    """The profile's identity, for logs and JSON output."""
    return {"name": p.name, "model": p.model, "path": str(p.path)}
