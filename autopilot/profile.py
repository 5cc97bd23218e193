"""Aircraft profiles: one TOML file per stock JSBSim aircraft under aircraft/."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

from autopilot.config import scenario_toml, Field, Table, check_table, is_file, load_toml
from autopilot.errors import ConfigError
from autopilot.files import read_file

if TYPE_CHECKING:
    from autopilot.fuzzy_sets import FuzzyConfig

__all__ = ["AircraftProfile", "LoopGains", "LateralGains", "ShapingLimits", "MixtureSchedule",
           "AirspeedByAltitude", "load_profile", "profile_path", "AIRCRAFT_DIR", "available_profiles",
           "load_gains", "apply_gains", "flatten_keys", "PLANT_BLIND_TABLES"]

#: Profile tables that no plant module (session, trim, linearise, lateral) reads: the
#: controllers' gains and the tune bounds. The plant sees [aircraft], [commands], [envelope]
#: and [mixture]; every other table stays in the linearisation cache's key
#: (`autopilot.plant.cache`), needed or not, so that a table the plant comes to read can
#: never give a wrong hit.
PLANT_BLIND_TABLES = ("fpid_lqr", "fpid", "jsbsim_ap", "tecs", "cascade_pid", "tune")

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
    "tau_d_s": Field(float, required=False, default=0.5, lo=0.0,
                     doc="time constant of the low-pass on the differenced error, s (unused by "
                         "a loop given a measured rate: the altitude loops get -h')"),
})

def _numbers(*keys: str, **bounds: dict) -> Table:
    """An optional table of required numbers (the baselines' parameter tables)."""
    return Table({k: Field(float, **bounds.get(k, {})) for k in keys}, required=False)


# tecs (autopilot/controllers/tecs.py): units in the key names; origins in the profiles.
_TECS = _numbers(
    "alt_tc_s", "tas_tc_s", "hrate_ff", "climb_max_fpm", "sink_max_fpm", "ste_rate_max_fps",
    "ste_rate_min_fps", "ste_rate_tc_s", "thr_damp", "thr_integ_gain_per_s", "pitch_damp",
    "pitch_integ_gain_per_s", "seb_rate_ff", "spd_weight", "vert_acc_fps2", "pitch_min_deg",
    "pitch_max_deg", "airspeed_min_kcas", "airspeed_max_kcas", "hgt_dem_tc_s", "spd_omega_rad_s",
    "k_theta_per_rad", "k_q_s_per_rad", "underspeed_hold_s",
    **{k: {"positive": True} for k in ("alt_tc_s", "tas_tc_s", "climb_max_fpm", "sink_max_fpm",
                                         "ste_rate_max_fps", "ste_rate_tc_s", "vert_acc_fps2",
                                         "airspeed_min_kcas", "airspeed_max_kcas", "hgt_dem_tc_s",
                                         "spd_omega_rad_s")},
    **{k: {"lo": 0.0} for k in ("hrate_ff", "thr_damp", "thr_integ_gain_per_s", "pitch_damp",
                                  "pitch_integ_gain_per_s", "seb_rate_ff", "k_theta_per_rad",
                                  "k_q_s_per_rad", "underspeed_hold_s")},
    spd_weight={"lo": 0.0, "hi": 2.0}, ste_rate_min_fps={"hi": 0.0})
# cascade-pid (autopilot/controllers/cascade.py).
_CASCADE = _numbers(
    "h_kp_per_s", "vs_max_fps", "vs_kp_rad_s_per_ft", "vs_ki_rad_per_ft", "pitch_min_deg",
    "pitch_max_deg", "k_theta_per_rad", "k_q_s_per_rad", "spd_kp_per_fps", "spd_ki_per_ft",
    **{k: {"lo": 0.0} for k in ("h_kp_per_s", "vs_kp_rad_s_per_ft", "vs_ki_rad_per_ft",
                                  "k_theta_per_rad", "k_q_s_per_rad", "spd_kp_per_fps",
                                  "spd_ki_per_ft")},
    vs_max_fps={"positive": True})

# [fuzzy]: the fuzzy inference of every fuzzy-PID loop (autopilot/controllers/fuzzy.py);
# each variable's sets and corners are checked by fuzzy.partition_from_corners.
_FUZZY_SETS = Table({
    "sets": Field(list, item=str, doc="set names in universe order, as the rules file uses them"),
    "corners": Field(list, item=list, doc="[a, b, c, d] of each set's trapezoid"),
}, required=False)
_FUZZY = Table({
    "rules": Field(str, required=False,
                   doc="a rules file laid out like Table 3, relative to the profile "
                       "(default: the package's autopilot/data/table3.txt)"),
    "grid_points": Field(int, required=False, default=401, lo=11, hi=2001,
                         doc="points per axis of the precomputed surface"),
    "e": _FUZZY_SETS, "de": _FUZZY_SETS, "output": _FUZZY_SETS,
}, required=False)

_SCHEMA = Table({
    "aircraft": Table({
        "name": Field(str), "model": Field(str), "description": Field(str, required=False, default=""),
    }),
    "commands": Table({
        "elevator": Field(str), "throttle": Field(str), "pitch_trim": Field(str),
        "elevator_min": Field(float, lo=-1.0, hi=0.0), "elevator_max": Field(float, lo=0.0, hi=1.0),
        "throttle_min": Field(float, lo=0.0, hi=1.0), "throttle_max": Field(float, lo=0.0, hi=1.0),
        "aileron": Field(str, required=False, default="fcs/aileron-cmd-norm"),
        "rudder": Field(str, required=False, default="fcs/rudder-cmd-norm"),
        "aileron_min": Field(float, required=False, default=-1.0, lo=-1.0, hi=0.0),
        "aileron_max": Field(float, required=False, default=1.0, lo=0.0, hi=1.0),
        "rudder_min": Field(float, required=False, default=-1.0, lo=-1.0, hi=0.0),
        "rudder_max": Field(float, required=False, default=1.0, lo=0.0, hi=1.0),
        # The elevator actuator as JSBSim models it, for the shaping layer's backlash compensation.
        "elevator_hysteresis_rad": Field(float, required=False, default=0.0, lo=0.0, hi=0.5,
                                         doc="the elevator's play (JSBSim actuator "
                                             "hysteresis_width), rad; 0: none"),
        "elevator_lag_per_s": Field(float, required=False, default=0.0, lo=0.0, hi=1e4,
                                    doc="the elevator actuator's first-order lag, 1/s; 0: none"),
        "elevator_surface_rad": Field(list, item=float, length=2, required=False,
                                      doc="the surface angle at command -1 and +1 (rad, "
                                          "zero-centred); needed with a hysteresis"),
    }),
    "design_point": Table({
        "altitude_ft": Field(float, lo=0.0), "airspeed_kts": Field(float, positive=True),
        "gamma_deg": Field(float, lo=-10.0, hi=10.0),
    }),
    "envelope": Table({
        "airspeed_min_kts": Field(float, positive=True), "airspeed_max_kts": Field(float, positive=True),
        "altitude_max_ft": Field(float, positive=True), "alpha_max_deg": Field(float, positive=True),
        "vt_max_fps": Field(float, positive=True), "h_min_agl_ft": Field(float, lo=0.0),
        "bank_max_deg": Field(float, required=False, default=45.0, positive=True, hi=90.0,
                              doc="past this |bank| the run terminates as a bank limit"),
        "nz_max_g": Field(float, required=False, default=3.8,
                          doc="normal load factor above which the run terminates (load limit)"),
        "nz_min_g": Field(float, required=False, default=-1.52,
                          doc="normal load factor below which the run terminates (load limit)"),
        "saturation_warn_s": Field(float, required=False, default=3.0, positive=True,
                                   doc="an actuator at a limit this long in a row is a warning"),
        "by_altitude": Table({
            "altitude_ft": Field(list, item=float, lo=0.0, doc="rows, strictly increasing"),
            "airspeed_min_kts": Field(list, item=float, positive=True, doc="slowest KCAS that trims"),
            "airspeed_max_kts": Field(list, item=float, positive=True, doc="fastest KCAS that trims"),
        }, required=False),
    }),
    "lqr": Table({
        "q": Field(list, item=float, length=4, lo=0.0, doc="diagonal state weights on [u w q theta]"),
        "r": Field(list, item=float, length=2, positive=True, doc="diagonal input weights on [elevator throttle]"),
    }),
    "lateral": Table({
        "q": Field(list, item=float, length=4, lo=0.0, required=False,
                   default=[0.04, 25.0, 100.0, 400.0],
                   doc="LQR state weights on [v p r phi] (ft/s, rad/s, rad/s, rad)"),
        "r": Field(list, item=float, length=2, positive=True, required=False,
                   default=[25.0, 25.0], doc="LQR input weights on [aileron rudder] (norm)"),
        "heading_kp": Field(float, required=False, default=1.0, lo=0.0,
                            doc="bank demand per heading error, rad/rad"),
        "heading_ki": Field(float, required=False, default=0.02, lo=0.0,
                            doc="bank demand per integrated heading error, rad/(rad s)"),
        "bank_demand_max_deg": Field(float, required=False, default=20.0, positive=True, hi=60.0,
                                     doc="the heading hold's bank demand limit"),
    }, required=False),
    "shaping": Table({
        "vs_default_fpm": Field(float, required=False, default=500.0, positive=True,
                                doc="vertical speed of an altitude change without vs_fpm"),
        "climb_max_fpm": Field(float, required=False, default=1000.0, positive=True),
        "sink_max_fpm": Field(float, required=False, default=1000.0, positive=True),
        "nz_increment_max_g": Field(float, required=False, default=0.1, positive=True, hi=1.0,
                                    doc="largest |nz - 1| the shaped references ask for"),
        "airspeed_accel_max_fps2": Field(float, required=False, default=2.5, positive=True),
        "elevator_rate_max_per_s": Field(float, required=False, default=0.5, positive=True),
        "throttle_rate_max_per_s": Field(float, required=False, default=0.5, positive=True),
        "vc_min_kts": Field(float, required=False, default=70.0, positive=True,
                            doc="speed protection: climbs give way above this KCAS"),
        "vc_max_kts": Field(float, required=False, default=125.0, positive=True,
                            doc="speed protection: descents give way below this KCAS"),
        "protection_band_kts": Field(float, required=False, default=5.0, positive=True),
        "lead_max_ft": Field(float, required=False, default=100.0, positive=True,
                             doc="power-limited: the shaped altitude waits this far ahead"),
        "capture_tau_s": Field(float, required=False, default=3.0, positive=True, hi=60.0,
                               doc="the capture's final exponential approach, time constant"),
        "backlash_compensation": Field(float, required=False, default=0.8, lo=0.0, hi=1.0,
                                       doc="the part of the elevator's declared play "
                                           "(commands.elevator_hysteresis_rad) the layer "
                                           "crosses at the slew limit; 0: none"),
    }, required=False),
    "fpid_lqr": Table({"altitude": _GAINS, "airspeed": _GAINS}),
    "fpid": Table({"altitude": _GAINS, "airspeed": _GAINS}),
    "jsbsim_ap": Table({"airspeed": _GAINS}, required=False),
    "fuzzy": _FUZZY,
    "tecs": _TECS,
    "cascade_pid": _CASCADE,
    "mixture": Table({
        "command": Field(str, doc="the JSBSim mixture command property the schedule writes"),
        "density_altitude_ft": Field(list, item=float, doc="breakpoints, strictly increasing"),
        "mixture": Field(list, item=float, lo=0.0, hi=1.0,
                         doc="mixture command at each breakpoint, non-increasing with altitude"),
    }, required=False),
    # [tune.<controller>]: dotted profile keys -> [low, high], what `autopilot tune` may move
    # (checked by autopilot.tune, which knows the controllers).
    "tune": Table({}, required=False, open=True),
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
    tau_d_s: float = 0.5


@dataclass(frozen=True)
class LateralGains:
    """The lateral-directional hold: LQR weights on [v p r phi], [aileron rudder], and the
    heading loop that gives it a limited bank demand."""

    q: tuple[float, float, float, float]
    r: tuple[float, float]
    heading_kp: float
    heading_ki: float
    bank_demand_max_deg: float


@dataclass(frozen=True)
class ShapingLimits:
    """The command-shaping layer's limits (autopilot/controllers/shaping.py), units in names."""

    vs_default_fpm: float = 500.0
    climb_max_fpm: float = 1000.0
    sink_max_fpm: float = 1000.0
    nz_increment_max_g: float = 0.1
    airspeed_accel_max_fps2: float = 2.5
    elevator_rate_max_per_s: float = 0.5
    throttle_rate_max_per_s: float = 0.5
    vc_min_kts: float = 70.0
    vc_max_kts: float = 125.0
    protection_band_kts: float = 5.0
    lead_max_ft: float = 100.0
    capture_tau_s: float = 3.0
    backlash_compensation: float = 0.8


@dataclass(frozen=True)
class MixtureSchedule:
    """The engine's mixture command against density altitude (best-power leaning).

    Piecewise linear between the breakpoints, held at the end values outside them.
    """

    command: str
    density_altitude_ft: tuple[float, ...]
    mixture: tuple[float, ...]

    def at(self, density_altitude_ft: float) -> float:
        """The scheduled mixture command at a density altitude (ft).

        Read at the density altitude rounded to the foot: JSBSim gives 8000.000000000006 ft
        at 8,000 ft, which must not lean a full-rich breakpoint by 1e-15.
        """
        xs, ys = self.density_altitude_ft, self.mixture
        density_altitude_ft = float(round(density_altitude_ft))
        if density_altitude_ft <= xs[0]:
            return ys[0]
        for x0, x1, y0, y1 in zip(xs, xs[1:], ys, ys[1:]):
            if density_altitude_ft <= x1:
                # Equal ends return the end exactly (no rounding): full rich stays 1.0.
                return y0 if y0 == y1 else y0 + (density_altitude_ft - x0) / (x1 - x0) * (y1 - y0)
        return ys[-1]


@dataclass(frozen=True)
class AirspeedByAltitude:
    """The trimmable airspeed range at each altitude row (from tools/envelope_sweep.py).

    Between two rows the narrower of the two ranges holds (the higher minimum, the lower
    maximum): conservative, since only the rows were trimmed.
    """

    altitude_ft: tuple[float, ...]
    airspeed_min_kts: tuple[float, ...]
    airspeed_max_kts: tuple[float, ...]

    def at(self, altitude_ft: float) -> tuple[float, float]:
        """(min, max) KCAS that trims at altitude_ft; the end rows hold beyond the table."""
        hs = self.altitude_ft
        if altitude_ft <= hs[0]:
            return self.airspeed_min_kts[0], self.airspeed_max_kts[0]
        for i in range(1, len(hs)):
            if altitude_ft <= hs[i]:
                if altitude_ft == hs[i]:
                    return self.airspeed_min_kts[i], self.airspeed_max_kts[i]
                return (max(self.airspeed_min_kts[i - 1], self.airspeed_min_kts[i]),
                        min(self.airspeed_max_kts[i - 1], self.airspeed_max_kts[i]))
        return self.airspeed_min_kts[-1], self.airspeed_max_kts[-1]


def _airspeed_by_altitude(path: Path, t: dict[str, Any], e: dict[str, Any]) -> AirspeedByAltitude:
    """Check [envelope.by_altitude]: equal lengths, increasing rows, each range inside the rectangle."""
    hs, lo, hi = t["altitude_ft"], t["airspeed_min_kts"], t["airspeed_max_kts"]
    key = "envelope.by_altitude."
    for name, v in (("airspeed_min_kts", lo), ("airspeed_max_kts", hi)):
        if len(hs) < 1 or len(v) != len(hs):
            raise ConfigError(f"{path}: {key}{name} = {v!r}: expected as many values as "
                              f"{key}altitude_ft ({len(hs)}), at least 1")
    for i in range(len(hs)):
        if i and not hs[i] > hs[i - 1]:
            raise ConfigError(f"{path}: {key}altitude_ft[{i}] = {hs[i]!r}: expected strictly increasing "
                              f"rows (above {hs[i - 1]!r})")
        if not e["airspeed_min_kts"] <= lo[i] < hi[i] <= e["airspeed_max_kts"]:
            raise ConfigError(f"{path}: {key}airspeed_min_kts[{i}] = {lo[i]!r}, airspeed_max_kts[{i}] = "
                              f"{hi[i]!r}: expected envelope.airspeed_min_kts <= min < max <= "
                              f"envelope.airspeed_max_kts ({e['airspeed_min_kts']:g} to "
                              f"{e['airspeed_max_kts']:g} KCAS)")
    if hs[-1] > e["altitude_max_ft"]:
        raise ConfigError(f"{path}: {key}altitude_ft[{len(hs) - 1}] = {hs[-1]!r}: above "
                          f"envelope.altitude_max_ft = {e['altitude_max_ft']!r}")
    return AirspeedByAltitude(tuple(hs), tuple(lo), tuple(hi))


def _fuzzy_config(path: Path, source: str, f: dict[str, Any],
                  rules_text: str | None) -> "FuzzyConfig":
    """Build [fuzzy]: each variable's sets (the default ones where a table is absent) and the
    rules file, read relative to the profile, in those sets' names.

    ``rules_text`` replaces the file's contents (``replay --resim`` flies the rules stored in
    the log): the file need not exist then.
    """
    from autopilot.fuzzy_sets import (DEFAULT_PARTITION, FuzzyConfig, load_rule_table,
                                      parse_rule_table, partition_from_corners)

    parts = {}
    for var in ("e", "de", "output"):
        t = f.get(var)
        parts[var] = (DEFAULT_PARTITION if t is None else
                      partition_from_corners(t["sets"], t["corners"], where=f"{source}: fuzzy.{var}"))
    labels = {"e_labels": parts["e"].labels, "de_labels": parts["de"].labels,
              "out_labels": parts["output"].labels}
    named = f.get("rules")
    rules_path = None
    try:
        if named is None:
            rules = load_rule_table(**labels)
        else:
            rp = Path(named) if Path(named).is_absolute() else path.parent / named
            rules_path = str(rp)
            if rules_text is None:
                if not is_file(rp):
                    raise ConfigError(f"expected a rules file laid out like Table 3 ({rp} "
                                      "does not exist or is not a file)")
                try:
                    rules_text = read_file(rp).decode("utf-8")
                except (OSError, UnicodeDecodeError) as exc:
                    raise ConfigError(f"expected a readable rules file ({exc})") from None
            rules = parse_rule_table(rules_text, source=str(rp), **labels)
    except ConfigError as exc:
        shown = "(absent: the package's Table 3)" if named is None else repr(named)
        raise ConfigError(f"{source}: fuzzy.rules = {shown}: {exc}") from None
    return FuzzyConfig(e=parts["e"], de=parts["de"], output=parts["output"], rules=rules,
                       grid_points=f["grid_points"], rules_path=rules_path, rules_text=rules_text)


def _mixture_schedule(path: Path, m: dict[str, Any]) -> MixtureSchedule:
    """Check the [mixture] table's shape: same lengths, increasing altitudes, leaning with altitude."""
    xs, ys = m["density_altitude_ft"], m["mixture"]
    if len(xs) < 2 or len(xs) != len(ys):
        raise ConfigError(f"{path}: mixture.mixture = {ys!r}: expected as many values as "
                          f"mixture.density_altitude_ft ({len(xs)}), at least 2")
    for i in range(1, len(xs)):
        if not xs[i] > xs[i - 1]:
            raise ConfigError(f"{path}: mixture.density_altitude_ft[{i}] = {xs[i]!r}: expected strictly "
                              f"increasing breakpoints (above {xs[i - 1]!r})")
        if ys[i] > ys[i - 1]:
            raise ConfigError(f"{path}: mixture.mixture[{i}] = {ys[i]!r}: expected a schedule that never "
                              f"richens with altitude (<= mixture.mixture[{i - 1}] = {ys[i - 1]!r})")
    return MixtureSchedule(command=m["command"], density_altitude_ft=tuple(xs), mixture=tuple(ys))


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
    aileron_cmd: str = "fcs/aileron-cmd-norm"
    rudder_cmd: str = "fcs/rudder-cmd-norm"
    aileron_limits: tuple[float, float] = (-1.0, 1.0)
    rudder_limits: tuple[float, float] = (-1.0, 1.0)
    bank_max_deg: float = 45.0
    nz_limits_g: tuple[float, float] = (-1.52, 3.8)
    saturation_warn_s: float = 3.0
    # The elevator actuator (commands.elevator_*): play (rad), lag (1/s), surface map (rad at
    # command -1 and +1, None when the profile declares no play).
    elevator_hysteresis_rad: float = 0.0
    elevator_lag_per_s: float = 0.0
    elevator_surface_rad: tuple[float, float] | None = None
    lateral: LateralGains = LateralGains((0.04, 25.0, 100.0, 400.0), (25.0, 25.0), 1.0, 0.02, 20.0)
    shaping: ShapingLimits = ShapingLimits()
    # The baselines' parameter tables by name ("tecs", "cascade_pid"), as validated numbers.
    baselines: dict[str, dict[str, float]] = field(default_factory=dict)
    # The [mixture] schedule, or None: the engine keeps the mixture the model gives it.
    mixture: MixtureSchedule | None = None
    # [envelope.by_altitude], or None: the rectangle's airspeed range at every altitude.
    airspeed_by_altitude: AirspeedByAltitude | None = None
    # The [tune] table as written: controller -> {dotted key: [low, high]}.
    tune: dict[str, dict[str, Any]] = field(default_factory=dict)
    # The profile document as validated (defaults filled in, a gains overlay applied).
    doc: dict[str, Any] = field(default_factory=dict)
    # The gains overlay applied at load (a nested table mirroring the profile), {} if none.
    gains: dict[str, Any] = field(default_factory=dict)
    # The [fuzzy] table as built (sets, rules and the rules file's text), or None: the
    # package's default sets and Table 3 (`autopilot.controllers.fuzzy.default_surface`).
    fuzzy: "FuzzyConfig | None" = None

    def identity(self) -> dict[str, str]:
        """What the caches key on besides the operating point: the profile's text and, when
        ``fuzzy.rules`` names a file, that file's contents (a separate file the text does
        not hold). A profile without one keys on its text alone, as before."""
        out = {"profile_text": self.text}
        if self.fuzzy is not None and self.fuzzy.rules_text is not None:
            out["fuzzy_rules"] = self.fuzzy.rules_text
        return out


def profile_path(name_or_path: str | Path) -> Path:
    """Resolve an aircraft name (c172p) or a path to its TOML file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.parent != Path("."):
        return p
    return AIRCRAFT_DIR / f"{name_or_path}.toml"


def available_profiles() -> list[str]:
    return sorted(p.stem for p in AIRCRAFT_DIR.glob("*.toml"))


def flatten_keys(node: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"fpid_lqr": {"altitude": {"kp": 1.0}}} -> {"fpid_lqr.altitude.kp": 1.0}."""
    out: dict[str, Any] = {}
    for k, v in node.items():
        if isinstance(v, Mapping):
            out.update(flatten_keys(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def load_gains(path: str | Path) -> dict[str, Any]:
    """Read a gains overlay (TOML tables mirroring the profile, e.g. DIR/tuned-tecs.toml)."""
    doc, _ = load_toml(path)
    return doc


def apply_gains(doc: Mapping[str, Any], gains: Mapping[str, Any], *, source: str,
                profile: str) -> dict[str, Any]:
    """A copy of the profile document ``doc`` with the overlay's keys replaced.

    Every key of the overlay must be a key the profile has (or a schema default of a table
    it has): a misspelt gain is refused, never silently ignored. ``source`` (the overlay's
    file) and ``profile`` (the profile's) are named in the error.
    """
    have = flatten_keys(check_table(profile, doc, _SCHEMA))
    out = copy.deepcopy(dict(doc))
    for key, value in flatten_keys(gains).items():
        if key.startswith("tune.") or key.startswith("aircraft."):
            raise ConfigError(f"{source}: {key} = {value!r}: a gains overlay sets gains and "
                              f"limits, not [aircraft] or [tune]")
        if key not in have:
            raise ConfigError(f"{source}: unknown key {key} = {value!r}: expected a key of the "
                              f"profile {profile} (such as fpid_lqr.altitude.kp)")
        node = out
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return out


def check_gains_reach(profile: "AircraftProfile", gains: Mapping[str, Any], controller: str, *,
                      source: str) -> None:
    """Refuse a gains overlay none of whose keys the flown ``controller`` reads.

    A table belongs to the controllers whose ``[tune.<controller>]`` box moves a key of it
    (``fpid_lqr`` to fpid-lqr and pid-lqr, ``tecs`` to tecs, ...); tables no box names
    (limits, shaping, [lqr]) reach every controller. tuned-fpid-lqr.toml flown with
    --controller tecs would otherwise fly tecs's shipped gains and look tuned. An overlay
    that also holds the flown controller's gains (several tunes merged) is flown as it is.
    """
    keys = list(flatten_keys(gains))
    if not keys:
        return
    owners: dict[str, set[str]] = {}
    for ctrl, box in profile.tune.items():
        for key in box:
            owners.setdefault(key.split(".", 1)[0], set()).add(ctrl)
    for key in keys:
        table = key.split(".", 1)[0]
        if table not in owners or controller in owners[table]:
            return
    table = keys[0].split(".", 1)[0]
    raise ConfigError(f"{source}: {keys[0]} = {flatten_keys(gains)[keys[0]]!r}: the overlay sets "
                      f"gains of {', '.join(sorted(owners[table]))} only, not of {controller}, "
                      f"which would fly its shipped gains; expected an overlay for {controller} "
                      f"(tuned-{controller}.toml) or --controller {min(owners[table])}")


def load_profile(name_or_path: str | Path, *, gains: str | Path | Mapping[str, Any] | None = None,
                 fuzzy_rules_text: str | None = None) -> AircraftProfile:
    """Load and validate an aircraft profile; ConfigError names the file and the key.

    Parameters
    ----------
    gains : path or Mapping, optional
        A gains overlay (``autopilot tune``'s ``tuned-<controller>.toml``, ``--gains``,
        ``scenario.gains``): TOML tables mirroring the profile whose keys replace the
        profile's. The profile's ``text`` is then the merged document as TOML (what the log's
        profile.toml attachment holds), its ``gains`` the overlay.
    fuzzy_rules_text : str, optional
        The contents of the ``fuzzy.rules`` file, used instead of reading it (a log's
        ``fuzzy_rules.txt`` attachment, for ``replay --resim``).
    """
    path = profile_path(name_or_path)
    if not is_file(path) and path.parent == AIRCRAFT_DIR:
        raise ConfigError(f"unknown aircraft {str(name_or_path)!r}: expected one of "
                          f"{', '.join(available_profiles())} (profiles in {AIRCRAFT_DIR})")
    doc, text = load_toml(path, remember=True)
    overlay: dict[str, Any] = {}
    source = str(path)
    if gains is not None:
        if isinstance(gains, Mapping):
            overlay, gsource = copy.deepcopy(dict(gains)), "the scenario's [gains] table"
        else:
            overlay, gsource = load_gains(gains), str(gains)
        if overlay:
            doc = apply_gains(doc, overlay, source=gsource, profile=str(path))
            text = scenario_toml(doc, header=f"profile {path} with the gains overlay of {gsource}")
            source = f"{path} with gains {gsource}"
    d = check_table(source, doc, _SCHEMA)
    path_for_errors = source
    c, e = d["commands"], d["envelope"]
    for lo, hi in (("elevator_min", "elevator_max"), ("throttle_min", "throttle_max"),
                   ("aileron_min", "aileron_max"), ("rudder_min", "rudder_max")):
        if c[lo] >= c[hi]:
            raise ConfigError(f"{path_for_errors}: commands.{lo} = {c[lo]!r} must be below commands.{hi} = {c[hi]!r}")
    if e["airspeed_min_kts"] >= e["airspeed_max_kts"]:
        raise ConfigError(f"{path_for_errors}: envelope.airspeed_min_kts = {e['airspeed_min_kts']!r} must be below "
                          f"envelope.airspeed_max_kts = {e['airspeed_max_kts']!r}")
    if not e["nz_min_g"] < 1.0 < e["nz_max_g"]:
        raise ConfigError(f"{path_for_errors}: envelope.nz_min_g = {e['nz_min_g']!r}, envelope.nz_max_g = "
                          f"{e['nz_max_g']!r}: expected load limits that bracket 1 g "
                          f"(nz_min_g < 1 < nz_max_g)")
    la = d.get("lateral") or check_table(str(path), {}, _SCHEMA.fields["lateral"], "lateral.")
    sh = _shaping(path, d)
    loops: dict[str, dict[str, LoopGains]] = {}
    for ctrl in ("fpid_lqr", "fpid", "jsbsim_ap"):
        if ctrl not in d:
            continue
        loops[ctrl] = {}
        for loop, g in d[ctrl].items():
            if g["out_min"] >= g["out_max"]:
                raise ConfigError(f"{path_for_errors}: {ctrl}.{loop}.out_min = {g['out_min']!r} must be below "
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
        aileron_cmd=c["aileron"], rudder_cmd=c["rudder"],
        aileron_limits=(c["aileron_min"], c["aileron_max"]),
        rudder_limits=(c["rudder_min"], c["rudder_max"]),
        bank_max_deg=e["bank_max_deg"], nz_limits_g=(e["nz_min_g"], e["nz_max_g"]),
        saturation_warn_s=e["saturation_warn_s"],
        elevator_hysteresis_rad=c["elevator_hysteresis_rad"],
        elevator_lag_per_s=c["elevator_lag_per_s"],
        elevator_surface_rad=_elevator_surface(path_for_errors, c),
        lateral=LateralGains(q=tuple(la["q"]), r=tuple(la["r"]), heading_kp=la["heading_kp"],
                             heading_ki=la["heading_ki"],
                             bank_demand_max_deg=la["bank_demand_max_deg"]),
        baselines={k: dict(d[k]) for k in ("tecs", "cascade_pid") if k in d},
        shaping=ShapingLimits(**sh),
        mixture=_mixture_schedule(path, d["mixture"]) if "mixture" in d else None,
        airspeed_by_altitude=(_airspeed_by_altitude(path, e["by_altitude"], e)
                              if "by_altitude" in e else None),
        tune={k: dict(v) for k, v in d.get("tune", {}).items() if isinstance(v, Mapping)},
        doc=d, gains=overlay,
        fuzzy=_fuzzy_config(path, path_for_errors, d["fuzzy"], fuzzy_rules_text) if "fuzzy" in d else None,
    )


def _shaping(path: Path, d: Mapping[str, Any]) -> dict[str, Any]:
    """[shaping] with its defaults, checked across keys."""
    sh = d.get("shaping") or check_table(str(path), {}, _SCHEMA.fields["shaping"], "shaping.")
    if sh["vs_default_fpm"] > min(sh["climb_max_fpm"], sh["sink_max_fpm"]):
        raise ConfigError(f"{path}: shaping.vs_default_fpm = {sh['vs_default_fpm']!r}: expected at "
                          f"most shaping.climb_max_fpm and shaping.sink_max_fpm")
    if sh["vc_min_kts"] >= sh["vc_max_kts"]:
        raise ConfigError(f"{path}: shaping.vc_min_kts = {sh['vc_min_kts']!r} must be below "
                          f"shaping.vc_max_kts = {sh['vc_max_kts']!r}")
    return sh


def _elevator_surface(source: str, c: Mapping[str, Any]) -> tuple[float, float] | None:
    """[commands] elevator_surface_rad, checked: needed beside a hysteresis, -1 maps below zero
    and +1 above."""
    surf = c.get("elevator_surface_rad")
    if c["elevator_hysteresis_rad"] > 0.0 and surf is None:
        raise ConfigError(f"{source}: commands.elevator_hysteresis_rad = "
                          f"{c['elevator_hysteresis_rad']!r}: expected "
                          f"commands.elevator_surface_rad beside it (the surface angle at "
                          f"command -1 and +1, rad)")
    if surf is not None and not surf[0] < 0.0 < surf[1]:
        raise ConfigError(f"{source}: commands.elevator_surface_rad = {surf!r}: expected "
                          f"[at command -1 (< 0), at command +1 (> 0)]")
    return tuple(surf) if surf is not None else None


def profile_as_dict(p: AircraftProfile) -> dict[str, Any]:
    """The profile's identity, for logs and JSON output."""
    return {"name": p.name, "model": p.model, "path": str(p.path)}
