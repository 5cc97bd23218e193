"""The whole envelope (issue 10): the mixture schedule, what trims, and why a trim fails."""

from __future__ import annotations

import dataclasses
import re

import pytest

from autopilot.errors import ConfigError, TrimError
from autopilot.plant.session import JSBSimSession
from autopilot.plant.trim import apply_mixture_schedule, full_throttle_power_hp, trim
from autopilot.profile import load_profile
from tests.conftest import run_cli


def _trim(profile, altitude_ft, airspeed_kts, gamma_deg=0.0, *, setup=None):
    with JSBSimSession(profile) as s:
        if setup is not None:
            setup(s.fdm)
        return trim(s, altitude_ft=altitude_ft, airspeed_kts=airspeed_kts, gamma_deg=gamma_deg)


def _wide(profile, **kw):
    """The profile with the declared envelope opened (to reach points that do not trim)."""
    return dataclasses.replace(profile, airspeed_by_altitude=None, airspeed_min_kts=30.0,
                               airspeed_max_kts=160.0, **kw)


def test_c172p_trims_at_12000_ft_with_the_schedule():
    t = _trim(load_profile("c172p"), 12000.0, 85.0)
    assert t.mixture == pytest.approx(0.73, abs=1e-9)       # the schedule's row at 12,000 ft
    assert t.density_altitude_ft == pytest.approx(12000.0, abs=1.0)
    assert 0.6 < t.throttle < 0.85                            # measured 0.746


def test_c172p_full_rich_fails_at_12000_ft_naming_the_mixture():
    full_rich = dataclasses.replace(load_profile("c172p"), mixture=None)
    with pytest.raises(TrimError, match=r"^JSBSim cannot trim the c172p at 12000 ft, 85 KCAS, gamma 0 deg: "
                                        r"mixture: full throttle makes -?\d+ hp at mixture 1\.00 \(density "
                                        r"altitude 12,000 ft\); the best-power mixture 0\.7\d makes 1[45]\d hp "
                                        r"and trims here") as e:
        _trim(full_rich, 12000.0, 85.0)
    assert "\n" not in str(e.value) and "too high" not in str(e.value)


def test_the_mixture_command_is_a_real_input():
    """fcs/mixture-cmd-norm exists and moves the engine: full throttle at 12,000 ft makes no power
    full rich and about 158 hp at the scheduled 0.73."""
    with JSBSimSession(load_profile("c172p")) as s:
        s.check_properties(["fcs/mixture-cmd-norm"], source="test")
        rich = full_throttle_power_hp(s, altitude_ft=12000.0, airspeed_kts=85.0, mixture=1.0)
        lean = full_throttle_power_hp(s, altitude_ft=12000.0, airspeed_kts=85.0, mixture=0.73)
    assert rich < 10.0 and lean > 140.0


def test_apply_mixture_schedule_follows_density_altitude():
    p = load_profile("c172p")
    # Full rich to 5,000 ft (the paper's points), best power from 6,000 ft.
    assert p.mixture.at(5000.0) == 1.0 and p.mixture.at(8000.0) == 0.85
    assert p.mixture.at(5500.0) == pytest.approx(0.96)
    assert p.mixture.at(-2000.0) == 1.0 and p.mixture.at(20000.0) == 0.64
    with JSBSimSession(p) as s:
        s.fdm["ic/h-sl-ft"] = 11000.0
        s.fdm.run_ic()
        assert apply_mixture_schedule(s) == pytest.approx(0.76)
        assert s.fdm["fcs/mixture-cmd-norm"] == pytest.approx(0.76)
    assert apply_mixture_schedule.__doc__ and "every N frames" in apply_mixture_schedule.__doc__


def test_c172x_trims_at_its_declared_ceiling():
    p = load_profile("c172x")
    lo, hi = p.airspeed_by_altitude.at(p.altitude_max_ft)
    for kts in (lo, 85.0, hi):
        t = _trim(p, p.altitude_max_ft, kts)
        assert t.throttle <= 1.0 and t.mixture < 0.65   # its own automatic mixture, P / 2117 psf


@pytest.mark.parametrize("aircraft", ["c172p", "c172x"])
def test_every_corner_of_the_declared_envelope_trims(aircraft):
    p = load_profile(aircraft)
    env = p.airspeed_by_altitude
    assert env.altitude_ft[-1] == p.altitude_max_ft
    assert min(env.airspeed_min_kts) == p.airspeed_min_kts and max(env.airspeed_max_kts) == p.airspeed_max_kts
    rows = list(env.altitude_ft)
    # Every row's ends, and between two rows the narrower range's ends (0 ft is flown at 50 ft:
    # the gear is on the ground at 0 ft).
    heights = [max(h, p.h_min_agl_ft) for h in rows] + [(a + b) / 2 for a, b in zip(rows, rows[1:])]
    for h in heights:
        lo, hi = env.at(h)
        for kts in (lo, hi):
            t = _trim(p, h, kts)
            assert 0.0 <= t.throttle <= 1.0, (h, kts)


def test_outside_the_declared_envelope_is_refused_before_jsbsim():
    with pytest.raises(ConfigError, match=r"airspeed_kts = 125.0: too fast for the c172p envelope at "
                                          r"8000 ft \(50 to 120 KCAS, envelope.by_altitude\)"):
        _trim(load_profile("c172p"), 8000.0, 125.0)


def test_beyond_the_power_envelope_fails_on_power_with_the_hp():
    with pytest.raises(TrimError, match=r"^JSBSim cannot trim the c172p at 5000 ft, 135 KCAS, gamma 0 deg: "
                                        r"power: full throttle makes 2\d\d hp at mixture 1\.00 \(density "
                                        r"altitude 5,000 ft\), too little to balance the drag at 135 KCAS"):
        _trim(_wide(load_profile("c172p")), 5000.0, 135.0)
    with pytest.raises(TrimError, match=r"c172p at 14000 ft, 115 KCAS.*: power: full throttle makes 1\d\d hp "
                                        r"at mixture 0\.67"):
        _trim(_wide(load_profile("c172p")), 14000.0, 115.0)


def test_too_steep_a_climb_is_power_not_too_high():
    with pytest.raises(TrimError, match=r"c172p at 5000 ft, 100 KCAS, gamma 10 deg: power: full throttle "
                                        r"makes \d+ hp .*gamma 10 deg, 1,879 lb \(too steep: it holds level "
                                        r"flight there, but not a 10 deg climb\)$") as e:
        _trim(load_profile("c172p"), 5000.0, 100.0, 10.0)
    assert "too high" not in str(e.value)


def test_a_heavy_aircraft_is_power_not_too_high():
    def heavy(fdm):
        fdm["inertia/pointmass-weight-lbs[1]"] = 400.0    # a 400 lb co-pilot (CG stays near)
    with pytest.raises(TrimError, match=r"c172p at 12000 ft, 110 KCAS, gamma 0 deg: power: .* 2,2\d\d lb$"):
        _trim(load_profile("c172p"), 12000.0, 110.0, setup=heavy)


def test_too_slow_is_lift():
    with pytest.raises(TrimError, match=r"c172p at 5000 ft, 40 KCAS, gamma 0 deg: lift: too slow "
                                        r"\(\w+ cannot be trimmed"):
        _trim(_wide(load_profile("c172p")), 5000.0, 40.0)


def test_on_the_ground_is_ground_not_too_high():
    # Below the ground-contact floor the point is refused before JSBSim is asked (issue 15);
    # the trim's own "ground" cause remains for a model whose gear reaches lower.
    p = dataclasses.replace(load_profile("c172p"), airspeed_by_altitude=None)
    with pytest.raises(ConfigError, match=r"altitude_ft = 0.0: below the c172p ground-contact floor"):
        _trim(p, 0.0, 90.0)
    low = dataclasses.replace(p, h_min_agl_ft=0.0)
    with pytest.raises(TrimError, match=r"c172p at 0 ft, 90 KCAS, gamma 0 deg: ground: the gear touches"):
        _trim(low, 0.0, 90.0)


# The paper's points lie at or below 5,000 ft, where the schedule is full rich: their trims
# are what they were without it, to the last bit (8,000 ft points are leaned since the schedule
# leans from 6,000 ft).
@pytest.mark.parametrize("altitude_ft,airspeed_kts", [(5000.0, 100.0), (3000.0, 90.0),
                                                      (2000.0, 75.0)])
def test_paper_points_unchanged_bit_for_bit(altitude_ft, airspeed_kts):
    p = load_profile("c172p")
    with_schedule = _trim(p, altitude_ft, airspeed_kts)
    without = _trim(dataclasses.replace(p, mixture=None), altitude_ft, airspeed_kts)
    assert with_schedule == without and with_schedule.mixture == 1.0


_GOOD_MIXTURE = """[mixture]
command = "fcs/mixture-cmd-norm"
density_altitude_ft = [0.0, 8000.0, 9000.0, 10000.0, 11000.0, 12000.0, 13000.0, 14000.0, 15000.0]
mixture = [1.0, 1.0, 0.82, 0.79, 0.76, 0.73, 0.70, 0.67, 0.64]
"""


def _profile_with(tmp_path, mixture_text, base="c172p"):
    text = load_profile(base).path.read_text()
    if "\n[mixture]\n" in text:
        start = text.index("\n[mixture]\n")
        end = text.index("\n[lateral]\n")
        text = text[:start] + text[end:]
    path = tmp_path / f"{base}-bad.toml"
    path.write_text(text + "\n" + mixture_text)
    return path


@pytest.mark.parametrize("old,new,match", [
    ("0.82, 0.79", "0.79, 0.82", r"mixture.mixture\[3\] = 0.82: expected a schedule that never richens with "
                                 r"altitude \(<= mixture.mixture\[2\] = 0.79\)"),
    ("0.67, 0.64]", "0.67]", r"mixture.mixture = \[.*\]: expected as many values as "
                             r"mixture.density_altitude_ft \(9\)"),
    ("[1.0, 1.0,", "[1.2, 1.0,", r"mixture.mixture\[0\] = 1.2: expected a number <= 1"),
    ("0.64]", "-0.1]", r"mixture.mixture\[8\] = -0.1: expected a number >= 0"),
    ("9000.0, 10000.0", "9000.0, 9000.0", r"mixture.density_altitude_ft\[3\] = 9000.0: expected strictly "
                                          r"increasing breakpoints"),
])
def test_bad_schedules_are_one_line_errors(tmp_path, old, new, match):
    path = _profile_with(tmp_path, _GOOD_MIXTURE.replace(old, new))
    with pytest.raises(ConfigError, match=re.escape(str(path)) + ": " + match) as e:
        load_profile(path)
    assert "\n" not in str(e.value)


def test_unknown_mixture_property(tmp_path):
    path = _profile_with(tmp_path, _GOOD_MIXTURE.replace("fcs/mixture-cmd-norm", "fcs/mixture-cmd-nrom"))
    with pytest.raises(ConfigError, match=re.escape(str(path)) + r": mixture.command: property "
                                          r"'fcs/mixture-cmd-nrom' does not exist in JSBSim model 'c172p'"):
        JSBSimSession(load_profile(path))


def test_a_mixture_the_model_drives_itself_is_refused(tmp_path):
    """The c172x's automatic mixture control writes fcs/mixture-cmd-norm every frame."""
    path = _profile_with(tmp_path, _GOOD_MIXTURE, base="c172x")
    with pytest.raises(ConfigError, match=r"mixture.command = 'fcs/mixture-cmd-norm': not an input of "
                                          r"JSBSim model 'c172x'"):
        _trim(load_profile(path), 12000.0, 85.0)


def test_bad_schedule_on_the_command_line_exits_2(tmp_path):
    path = _profile_with(tmp_path, _GOOD_MIXTURE.replace("0.82, 0.79", "0.79, 0.82"))
    r = run_cli("trim", "--aircraft", str(path), "--altitude-ft", "9000", "--airspeed-kts", "85")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "mixture.mixture[3] = 0.82: expected a schedule that never richens" in lines[0]
