"""Scenarios: TOML files that say what to fly, validated on load.

A scenario names the aircraft, the trim point, the duration, rate and seed, the controller
and estimator, reference schedules (steps and ramps of altitude and true airspeed, as
changes from trim), open-loop overrides (hold or step an input, section 5.2), disturbances
(elevator pulses as in Fig. 16, vertical gusts through JSBSim's wind), sensor noise and the
initial conditions. See scenarios/paper/*.toml.
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from autopilot.config import Field, Table, check_input_file, check_table, load_toml
from autopilot.errors import ConfigError

__all__ = ["SHAPINGS", "Scenario", "Reference", "Override", "Disturbance", "load_scenario", "scenario_from_dict",
           "CONTROLLERS", "ESTIMATORS", "apply_overrides", "check_altitude_references",
           "check_scenario_envelope",
           "check_references_in_envelope", "resolve_gains"]

CONTROLLERS = ("fpid-lqr", "pid-lqr", "fpid", "pid", "jsbsim-ap", "tecs", "cascade-pid")
ESTIMATORS = ("none", "ukf", "aukf")
SHAPINGS = ("autopilot", "none")
from autopilot.interfaces import SCHEDULABLE  # noqa: E402 - the controllers that can be scheduled
_SIGNALS = ("h_ft", "vt_fps")
_INPUTS = ("elevator", "throttle")
_DISTURBANCES = ("elevator_pulse", "vertical_gust")

_REFERENCE = Table({
    "signal": Field(str, choices=_SIGNALS, doc="h_ft or vt_fps"),
    "kind": Field(str, choices=("step", "ramp")),
    "t_s": Field(float, lo=0.0, doc="when it starts"),
    "change": Field(float, doc="change from the value before it (ft or ft/s)"),
    "ramp_s": Field(float, required=False, default=0.0, lo=0.0, doc="ramp duration"),
    "vs_fpm": Field(float, required=False, positive=True,
                    doc="with shaping: the vertical speed of this altitude change, ft/min"),
})
_OVERRIDE = Table({
    "input": Field(str, choices=_INPUTS),
    "t_s": Field(float, lo=0.0, doc="from when the input is held"),
    "end_s": Field(float, required=False, default=math.inf, lo=0.0),
    "value": Field(float, doc="command as a change from trim (normalised)"),
})
_DISTURBANCE = Table({
    "kind": Field(str, choices=_DISTURBANCES),
    "t_s": Field(float, lo=0.0),
    "duration_s": Field(float, positive=True),
    "amplitude": Field(float, doc="elevator_pulse: normalised command; vertical_gust: ft/s, positive down"),
})
#: The largest sensor noise or bias: its variance (the filter's R) must stay a finite float.
SENSOR_MAX = 1e100
_SENSOR = Table({
    "q_rad_s": Field(float, required=False, default=0.0, lo=0.0, hi=SENSOR_MAX),
    "theta_rad": Field(float, required=False, default=0.0, lo=0.0, hi=SENSOR_MAX),
    "vt_fps": Field(float, required=False, default=0.0, lo=0.0, hi=SENSOR_MAX),
    "h_ft": Field(float, required=False, default=0.0, lo=0.0, hi=SENSOR_MAX),
}, required=False)
#: A sensor's constant bias, either sign, as large as a noise may be.
_BIAS = Table({c: Field(float, required=False, default=0.0, lo=-SENSOR_MAX, hi=SENSOR_MAX)
               for c in ("q_rad_s", "theta_rad", "vt_fps", "h_ft")}, required=False)
#: The filter's defaults (ukf and aukf), one place: README "The estimator" documents them.
#: Process noise Q per frame on [u w q theta h], in (ft/s)^2, (ft/s)^2, (rad/s)^2, rad^2, ft^2:
#: about the model error of the linearisation at the frame rate (sigmas 0.05 ft/s, 0.05 ft/s,
#: 0.002 rad/s, 1e-4 rad, 0.02 ft).
DEFAULT_PROCESS_NOISE = [0.05 ** 2, 0.05 ** 2, 0.002 ** 2, 1e-4 ** 2, 0.02 ** 2]
#: Initial covariance P0 on [u w q theta h], same units: the trim state known to about 1 ft/s,
#: 0.01 rad/s, 0.01 rad and 3 ft.
DEFAULT_INITIAL_COVARIANCE = [1.0, 1.0, 1e-4, 1e-4, 9.0]
#: Table 1's sigma-point spread; 1 makes every covariance weight positive.
DEFAULT_ALPHA = 1.0

ESTIMATOR_TABLE = Table({
    "alpha": Field(float, required=False, default=DEFAULT_ALPHA, lo=1e-4, hi=1.0,
                   doc="Table 1's sigma-point spread alpha"),
    # Q and R must be positive definite: every diagonal entry > 0 (issue 15).
    "process_noise": Field(list, required=False, default=DEFAULT_PROCESS_NOISE, item=float,
                           length=5, positive=True,
                           doc="diagonal of Q per frame on [u w q theta h] (units squared)"),
    "initial_covariance": Field(list, required=False, default=DEFAULT_INITIAL_COVARIANCE,
                                item=float, length=5, positive=True,
                                doc="diagonal of P0 on [u w q theta h] (units squared)"),
    "measurement_noise": Field(list, required=False, item=float, length=4, positive=True,
                               doc="diagonal of R on [q theta vt h] (default: the sensors' "
                                   "variances, floored)"),
}, required=False)
"""The scenario's [estimator] table; its defaults apply whether or not the table is there."""


def estimator_options(table: Mapping[str, Any], *, source: str = "<scenario>") -> dict:
    """The [estimator] table checked, with every default filled in (fresh lists)."""
    return copy.deepcopy(check_table(source, table, ESTIMATOR_TABLE, "estimator."))

_SCHEMA = Table({
    "scenario": Table({
        "name": Field(str),
        "description": Field(str, required=False, default=""),
        "aircraft": Field(str, required=False, default="c172p"),
        "controller": Field(str, required=False, default="fpid-lqr", choices=CONTROLLERS),
        "estimator": Field(str, required=False, default="none", choices=ESTIMATORS),
        "shaping": Field(str, required=False, default="autopilot", choices=SHAPINGS,
                         doc="autopilot: altitude preselect, capture, speed protection and "
                             "rate limits in front of the controller; none: the raw reference"),
        "schedule": Field(str, required=False, default="fixed", choices=("fixed", "scheduled"),
                          doc="fixed: the inner loop designed once at [trim]; scheduled: K, N "
                              "and the trim references interpolated each frame in airspeed and "
                              "altitude (fpid-lqr, pid-lqr; autopilot/controllers/schedule.py)"),
        "duration_s": Field(float, positive=True, hi=3600.0),
        "rate_hz": Field(float, required=False, default=120.0, lo=10.0, hi=1000.0),
        "seed": Field(int, required=False, default=0, lo=0, hi=2**63 - 1),
        "gains": Field(str, required=False,
                       doc="a gains overlay TOML (autopilot tune's tuned-<controller>.toml), "
                           "relative to this file; inlined as [gains] at load"),
    }),
    # The gains overlay as flown (tables mirroring the aircraft profile), inlined from
    # scenario.gains or --gains so that the log's scenario_doc carries it (replay --resim).
    "gains": Table({}, required=False, open=True),
    "trim": Table({
        "altitude_ft": Field(float),
        "airspeed_kts": Field(float, doc="calibrated airspeed, knots"),
        "gamma_deg": Field(float, required=False, default=0.0),
    }),
    "reference": Field(list, required=False, default=[], item=dict),
    "override": Field(list, required=False, default=[], item=dict),
    "disturbance": Field(list, required=False, default=[], item=dict),
    "sensors": Table({
        "noise_std": _SENSOR,
        "bias": _BIAS,
        "noise_scale_after_s": Field(float, required=False, default=math.inf, lo=0.0,
                                     doc="from this time the noise is scaled by noise_scale"),
        "noise_scale": Field(float, required=False, default=1.0, lo=0.0),
    }, required=False),
    "estimator": ESTIMATOR_TABLE,
    "initial": Table({
        "du_fps": Field(float, required=False, default=0.0),
        "dtheta_rad": Field(float, required=False, default=0.0),
        "dq_rad_s": Field(float, required=False, default=0.0),
    }, required=False),
    "mass": Table({
        "pointmass_lbs": Field(float, required=False, default=0.0, lo=0.0, hi=1000.0),
        "pointmass_x_in": Field(float, required=False, default=0.0, lo=-200.0, hi=200.0),
    }, required=False),
    "engage": Table({
        "altitude_ft": Field(float, doc="where the aircraft flies when the autopilot engages"),
        "airspeed_kts": Field(float, doc="calibrated airspeed at engagement, knots"),
        "climb_fpm": Field(float, required=False, default=0.0, lo=-2000.0, hi=2000.0,
                           doc="its steady climb (negative: descent) at engagement, ft/min"),
    }, required=False),
    # Robustness (issue 12): the autopilot designed at another point than the one flown.
    "design": Table({
        "altitude_ft": Field(float, required=False,
                             doc="altitude the autopilot is designed at (default: [trim]'s)"),
        "airspeed_kts": Field(float, required=False,
                              doc="calibrated airspeed it is designed at, knots (default: [trim]'s)"),
        "gamma_deg": Field(float, required=False,
                           doc="flight-path angle it is designed at (default: [trim]'s)"),
    }, required=False),
    "lateral": Table({
        "mode": Field(str, required=False, default="hold", choices=("hold", "free"),
                      doc="hold: the harness holds wings level and heading; free: hands off"),
        "heading_deg": Field(float, required=False, lo=0.0,
                             doc="heading to hold, deg true in [0, 360) (default: at trim)"),
    }, required=False),
    "atmosphere": Table({
        "wind_down_fps": Field(float, required=False, default=0.0, lo=-50, hi=50),
        "turbulence_severity": Field(int, required=False, default=0, lo=0, hi=7),
        "windspeed_20ft_fps": Field(float, required=False, default=15.0, positive=True, hi=200.0,
                                    doc="Milspec turbulence: the wind speed at 20 ft AGL, ft/s"),
    }, required=False),
})


@dataclass(frozen=True)
class Reference:
    signal: str
    kind: str
    t_s: float
    change: float
    ramp_s: float = 0.0
    vs_fpm: float | None = None


@dataclass(frozen=True)
class Override:
    input: str
    t_s: float
    end_s: float
    value: float


@dataclass(frozen=True)
class Disturbance:
    kind: str
    t_s: float
    duration_s: float
    amplitude: float


@dataclass(frozen=True)
class Scenario:
    """A validated scenario; `text` is the TOML it came from (it goes into the log)."""

    source: str
    text: str
    doc: dict
    name: str
    description: str
    aircraft: str
    controller: str
    estimator: str
    duration_s: float
    rate_hz: float
    seed: int
    altitude_ft: float
    airspeed_kts: float
    gamma_deg: float
    references: tuple[Reference, ...] = ()
    overrides: tuple[Override, ...] = ()
    disturbances: tuple[Disturbance, ...] = ()
    noise_std: dict = field(default_factory=dict)
    bias: dict = field(default_factory=dict)
    noise_scale_after_s: float = math.inf
    noise_scale: float = 1.0
    estimator_options: dict = field(default_factory=lambda: estimator_options({}))
    initial: dict = field(default_factory=dict)
    mass: dict = field(default_factory=dict)
    atmosphere: dict = field(default_factory=dict)
    lateral_mode: str = "hold"
    heading_deg: float | None = None
    shaping: str = "autopilot"
    schedule: str = "fixed"
    engage: dict = field(default_factory=dict)
    gains: dict = field(default_factory=dict)
    design: dict = field(default_factory=dict)

    @property
    def frames(self) -> int:
        return int(round(self.duration_s * self.rate_hz))

    @property
    def design_point(self) -> tuple[float, float, float] | None:
        """(altitude_ft, airspeed_kts, gamma_deg) the autopilot is designed at, when the
        scenario's [design] table moves it off [trim]; None otherwise (designed where flown).
        """
        if not self.design:
            return None
        d = (self.design["altitude_ft"], self.design["airspeed_kts"], self.design["gamma_deg"])
        return None if d == (self.altitude_ft, self.airspeed_kts, self.gamma_deg) else d

    def with_options(self, **changes: Any) -> "Scenario":
        """The same scenario with dotted keys changed (e.g. scenario.controller='pid')."""
        doc = copy.deepcopy(self.doc)
        for key, value in changes.items():
            apply_overrides(doc, {key: value})
        return scenario_from_dict(doc, source=self.source, text=self.text)


def apply_overrides(doc: dict, overrides: Mapping[str, Any]) -> dict:
    """Set dotted keys in a scenario document in place ("trim.altitude_ft": 3000)."""
    for dotted, value in overrides.items():
        parts = dotted.split(".")
        node = doc
        for i, part in enumerate(parts[:-1]):
            if isinstance(node, list):
                try:
                    node = node[int(part)]
                except (ValueError, IndexError):
                    raise ConfigError(f"key {dotted!r}: {part!r} is not an index of the list "
                                      f"{'.'.join(parts[:i])}") from None
            elif isinstance(node, dict):
                node = node.setdefault(part, {})
            else:
                raise ConfigError(f"key {dotted!r}: {'.'.join(parts[:i])} = {node!r} is not a "
                                  "table or a list, so it has no key " + repr(part))
        last = parts[-1]
        if not isinstance(node, (dict, list)):
            raise ConfigError(f"key {dotted!r}: {'.'.join(parts[:-1])} = {node!r} is not a "
                              "table or a list, so it has no key " + repr(last))
        if isinstance(node, list):
            try:
                node[int(last)] = value
            except (ValueError, IndexError):
                raise ConfigError(f"key {dotted!r}: {last!r} is not an index") from None
        else:
            node[last] = value
    return doc


def _jsbsim_model(aircraft: str) -> str:
    """The JSBSim model a scenario's aircraft names: a profile name or a path to a profile."""
    if aircraft in ("c172p", "c172x"):
        return aircraft
    from autopilot.profile import load_profile

    return load_profile(aircraft).model


def _check_reference_frames(source: str, i: int, r: "Reference", duration_s: float,
                            rate_hz: float) -> None:
    """A change must start after frame 0 (it is measured from the value before it) and leave a
    frame after its own, on the loop's frame clock ``k / rate_hz`` (`autopilot.loop`)."""
    if r.t_s <= 0.0:
        raise ConfigError(f"{source}: reference[{i}].t_s = {r.t_s!r}: expected a time after the "
                          "start (t_s > 0): a change is measured from the value before it")
    n = int(round(duration_s * rate_hz))
    dt = 1.0 / rate_hz
    k0 = max(0, math.ceil(r.t_s * rate_hz) - 1)
    while k0 * dt < r.t_s:   # the first frame with t >= t_s, as reference_schedule has it
        k0 += 1
    if k0 > n - 2:
        raise ConfigError(f"{source}: reference[{i}].t_s = {r.t_s!r}: the change would start at "
                          f"frame {k0} of a {n}-frame run; expected a time at least two frames "
                          f"before the end (t_s <= {(n - 2) * dt:.6g} s)")


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; ConfigError names the file, the key and the value."""


def resolve_gains(doc: Mapping[str, Any], *, root: str | Path, source: str,
                  gains: str | Path | None = None) -> dict:
    """A copy of ``doc`` with its gains overlay inlined as the ``[gains]`` table.

    ``gains`` (a path, e.g. ``--gains``) or else ``scenario.gains`` (relative to ``root``,
    the folder of the file that names it) is read and validated against the scenario's
    aircraft profile; ``scenario.gains`` is then dropped, so that the document says what
    flies without depending on a file (a remote worker, ``replay --resim`` a year later).
    """
    from autopilot.profile import apply_gains, load_gains, profile_path

    out = copy.deepcopy(dict(doc))
    sc = out.get("scenario")
    named = sc.get("gains") if isinstance(sc, dict) else None
    if gains is None and named is None:
        return out
    if gains is None:
        if not isinstance(named, str):
            raise ConfigError(f"{source}: scenario.gains = {named!r}: expected a string (a path)")
        gpath = Path(named) if Path(named).is_absolute() else Path(root) / named
        if not gpath.is_file():
            why = "is not a file" if gpath.exists() else "does not exist"
            raise ConfigError(f"{source}: scenario.gains = {named!r}: expected a gains overlay "
                              f"file ({gpath} {why})")
    else:
        gpath = check_input_file("--gains", gains)
    overlay = load_gains(gpath)
    aircraft = sc.get("aircraft", "c172p") if isinstance(sc, dict) else "c172p"
    if isinstance(aircraft, str):
        from autopilot.config import load_toml as _load

        ppath = profile_path(aircraft)
        if ppath.is_file():
            pdoc, _ = _load(ppath)
            apply_gains(pdoc, overlay, source=str(gpath), profile=str(ppath))
    if isinstance(sc, dict):
        sc.pop("gains", None)
    out["gains"] = overlay
    return out


def input_files(path: str | Path, *, gains: str | Path | None = None) -> list[Path]:
    """Every file a valid scenario at ``path`` reads: itself, its gains overlay (``gains``,
    else ``scenario.gains``), its aircraft profile and the profile's fuzzy rules file. An
    output must be none of them (`autopilot.outputs.check_outputs`)."""
    from autopilot.profile import load_profile

    doc, _ = load_toml(path)
    sc = doc.get("scenario", {})
    files = [Path(path)]
    named = sc.get("gains") if gains is None else gains
    if isinstance(named, str):
        g = Path(named)
        files.append(g if gains is not None or g.is_absolute() else Path(path).parent / g)
    profile = load_profile(sc.get("aircraft", "c172p"))
    files.append(Path(profile.path))
    if profile.fuzzy is not None and profile.fuzzy.rules_path:
        files.append(Path(profile.fuzzy.rules_path))
    return files


def load_scenario(path: str | Path, *, gains: str | Path | None = None) -> Scenario:
    """Read and validate a scenario file; ConfigError names the file, the key and the value.

    ``gains`` (``--gains``) replaces the gains overlay the file names, if any.
    """
    doc, text = load_toml(path)
    doc = resolve_gains(doc, root=Path(path).parent, source=str(path), gains=gains)
    return scenario_from_dict(doc, source=str(path), text=text)


def scenario_from_dict(doc: Mapping[str, Any], *, source: str, text: str = "") -> Scenario:
    if isinstance(doc.get("scenario"), Mapping) and "gains" in doc["scenario"]:
        p = Path(source)
        doc = resolve_gains(doc, root=p.parent if p.is_file() else Path.cwd(), source=source)
    d = check_table(source, doc, _SCHEMA)
    sc = d["scenario"]
    refs = tuple(Reference(**check_table(source, r, _REFERENCE, f"reference[{i}]."))
                 for i, r in enumerate(d["reference"]))
    ovs = tuple(Override(**check_table(source, o, _OVERRIDE, f"override[{i}]."))
                for i, o in enumerate(d["override"]))
    dists = tuple(Disturbance(**check_table(source, o, _DISTURBANCE, f"disturbance[{i}]."))
                  for i, o in enumerate(d["disturbance"]))
    if not sc["name"].strip():
        raise ConfigError(f"{source}: scenario.name = {sc['name']!r}: expected a non-empty name")
    for i, r in enumerate(refs):
        if r.t_s >= sc["duration_s"]:
            raise ConfigError(f"{source}: reference[{i}].t_s = {r.t_s!r}: expected a time before "
                              f"the end of the run (scenario.duration_s = {sc['duration_s']!r})")
        _check_reference_frames(source, i, r, sc["duration_s"], sc["rate_hz"])
    for i, o in enumerate(ovs):
        if o.end_s <= o.t_s:
            raise ConfigError(f"{source}: override[{i}].end_s = {o.end_s!r}: expected a time after "
                              f"override[{i}].t_s = {o.t_s!r}")
    if sc["controller"] == "jsbsim-ap" and _jsbsim_model(sc["aircraft"]) != "c172x":
        raise ConfigError(f"{source}: scenario.controller = 'jsbsim-ap': JSBSim's stock altitude "
                          f"hold exists only on the c172x, not on {sc['aircraft']!r}")
    if sc["schedule"] == "scheduled" and sc["controller"] not in SCHEDULABLE:
        raise ConfigError(f"{source}: scenario.schedule = 'scheduled': gain scheduling applies "
                          f"only to the controllers with an LQR inner loop ({', '.join(SCHEDULABLE)}),"
                          f" not to {sc['controller']!r}")
    sensors = d.get("sensors", {})
    lat = d.get("lateral", {})
    heading = lat.get("heading_deg")
    if heading is not None and not 0.0 <= heading < 360.0:
        raise ConfigError(f"{source}: lateral.heading_deg = {heading!r}: expected a heading in "
                          f"[0, 360) deg")
    tr = d["trim"]
    design = {}
    if "design" in d:
        if d.get("engage"):
            raise ConfigError(f"{source}: [design] and [engage] both given: expected one of them "
                              "([design]: the autopilot designed elsewhere, flown at [trim]; "
                              "[engage]: designed at [trim], engaged elsewhere)")
        if ovs:
            raise ConfigError(f"{source}: [design] with override[0] (input "
                              f"{ovs[0].input!r}): expected no [[override]]: an open-loop input "
                              "is about the flown trim, the autopilot's commands about its design")
        design = {k: d["design"].get(k, tr[k]) for k in ("altitude_ft", "airspeed_kts", "gamma_deg")}
    return Scenario(
        source=source, text=text, doc=copy.deepcopy(dict(doc)), name=sc["name"],
        description=sc["description"], aircraft=sc["aircraft"], controller=sc["controller"],
        estimator=sc["estimator"], duration_s=sc["duration_s"], rate_hz=sc["rate_hz"],
        seed=sc["seed"], altitude_ft=tr["altitude_ft"], airspeed_kts=tr["airspeed_kts"],
        gamma_deg=tr["gamma_deg"], references=refs, overrides=ovs, disturbances=dists,
        noise_std=dict(sensors.get("noise_std", {})), bias=dict(sensors.get("bias", {})),
        noise_scale_after_s=sensors.get("noise_scale_after_s", math.inf),
        noise_scale=sensors.get("noise_scale", 1.0),
        estimator_options=estimator_options(d.get("estimator", {}), source=source),
        initial=dict(d.get("initial", {})),
        mass=dict(d.get("mass", {})), atmosphere=dict(d.get("atmosphere", {})),
        lateral_mode=lat.get("mode", "hold"), heading_deg=heading, shaping=sc["shaping"],
        schedule=sc["schedule"],
        engage=dict(d.get("engage", {})),
        gains=copy.deepcopy(d.get("gains", {})),
        design=design,
    )


def check_scenario_envelope(s: Scenario, *, source: str | None = None,
                            profiles: dict | None = None):
    """The scenario's aircraft profile, once its trim point and altitude references are known
    to lie in the declared envelope; every error names the file and the key (``trim.``).

    `profiles` caches the loaded profiles by (aircraft, gains), for a campaign's many runs.
    """
    from autopilot.config import is_file
    from autopilot.plant.trim import check_operating_point
    from autopilot.profile import load_profile, profile_path

    where = s.source if source is None else source
    profiles = {} if profiles is None else profiles
    key = (s.aircraft, json.dumps(s.gains, sort_keys=True, default=str))
    if key not in profiles:
        if not is_file(profile_path(s.aircraft)):   # a name or path that is no profile
            try:
                load_profile(s.aircraft)
            except ConfigError as exc:
                raise ConfigError(f"{where}: scenario.aircraft = {s.aircraft!r}: {exc}") from None
        profiles[key] = load_profile(s.aircraft, gains=s.gains or None)   # names the profile
    p = profiles[key]
    check_operating_point(p, altitude_ft=s.altitude_ft, airspeed_kts=s.airspeed_kts,
                          gamma_deg=s.gamma_deg, source=where, prefix="trim.")
    check_altitude_references(s, p, source=where)
    return p


def check_altitude_references(s: Scenario, profile, *, source: str | None = None) -> None:
    """Refuse altitude references that would leave the profile's envelope (needs no trim)."""
    where = s.source if source is None else source
    h = s.altitude_ft
    sh = profile.shaping
    for i, r in enumerate(s.references):
        if r.vs_fpm is not None:
            if r.signal != "h_ft":
                raise ConfigError(f"{where}: reference[{i}].vs_fpm = {r.vs_fpm!r}: a vertical speed "
                                  f"belongs to an altitude change (signal = 'h_ft'), not {r.signal!r}")
            lim, name = ((sh.climb_max_fpm, "climb_max_fpm") if r.change >= 0
                         else (sh.sink_max_fpm, "sink_max_fpm"))
            if r.vs_fpm > lim:
                raise ConfigError(f"{where}: reference[{i}].vs_fpm = {r.vs_fpm!r}: expected at most "
                                  f"the {profile.name} profile's shaping.{name} = {lim:g} ft/min")
        if r.signal == "h_ft":
            h += r.change
            if not profile.h_min_agl_ft < h <= profile.altitude_max_ft:
                raise ConfigError(f"{where}: reference[{i}].change = {r.change!r}: the altitude "
                                  f"reference {h:g} ft leaves the {profile.name} envelope "
                                  f"({profile.h_min_agl_ft:g} to {profile.altitude_max_ft:g} ft)")


def check_references_in_envelope(s: Scenario, profile, trim) -> None:
    """Refuse references that would leave the trimmable envelope (checked once trimmed: the
    airspeed limits are KCAS, the references TAS, and the ratio comes from the trim)."""
    check_altitude_references(s, profile)
    vt = trim.vt_fps
    tas_per_kcas = trim.vt_fps / trim.airspeed_kts
    vt_lo, vt_hi = profile.airspeed_min_kts * tas_per_kcas, profile.airspeed_max_kts * tas_per_kcas
    for i, r in enumerate(s.references):
        if r.signal == "vt_fps":
            vt += r.change
            if not vt_lo <= vt <= vt_hi:
                raise ConfigError(f"{s.source}: reference[{i}].change = {r.change!r}: the airspeed "
                                  f"reference {vt:.1f} ft/s TAS leaves the {profile.name} envelope "
                                  f"({vt_lo:.0f} to {vt_hi:.0f} ft/s TAS at {s.altitude_ft:g} ft)")


def default_log_path(s: Scenario, controller: str) -> Path:
    """Where `autopilot run` logs when no --out is given: runs/STEM-CONTROLLER-seedN.mcap."""
    stem = Path(s.source).stem if s.source else s.name
    return Path("runs") / f"{stem}-{controller}-seed{s.seed}.mcap"
