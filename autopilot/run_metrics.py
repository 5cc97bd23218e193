"""The metrics, warnings and flown envelope of a run's frames: one code path for `run` and `replay`.

`autopilot.loop` calls these on the frames it flew, `autopilot.replay` on the frames it read
from a log; the command limits come from `command_limits` in both, from the profile and trim
the loop holds or the log's attachments (`autopilot.replay.logged_command_limits`). Kept apart
from both so that neither imports the other (the import contract in pyproject.toml).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from autopilot.metrics import (FlightWarning, FlownEnvelope, RunMetrics, envelope_flown,
                               flight_warnings, protection_warnings, run_metrics)

__all__ = ["command_limits", "frame_metrics", "frame_envelope", "frame_warnings",
           "preselect_figures"]


def command_limits(
    elevator_limits: tuple[float, float],
    throttle_limits: tuple[float, float],
    trim_elevator: float,
    *,
    aileron_limits: tuple[float, float] | None = None,
    rudder_limits: tuple[float, float] | None = None,
    trim_aileron: float = 0.0,
    trim_rudder: float = 0.0,
) -> dict[str, tuple[float, float]]:
    """Limits of the logged command fields, for the effort metrics of a run and of its replay.

    JSBSim trims through ``fcs/pitch-trim-cmd-norm``, so the logged ``elevator`` is the
    deviation from the trimmed elevator: its limits are the profile's shifted by the trim.
    The lateral hold's ``aileron`` and ``rudder`` are logged about their trim values too.
    The throttle is logged as the absolute command.

    Parameters
    ----------
    elevator_limits, throttle_limits : (float, float)
        ``(min, max)`` of the normalised commands, from the aircraft profile.
    trim_elevator : float
        The trimmed elevator (pitch trim) of the run, ``TrimPoint.elevator``.
    aileron_limits, rudder_limits : (float, float), optional
        With ``trim_aileron``, ``trim_rudder``: the lateral commands, when the run logged them.

    Returns
    -------
    dict
        ``{"elevator": (min, max), "throttle": (min, max)}`` in logged units, plus
        ``"aileron"`` and ``"rudder"`` when their limits are given.
    """
    out = {
        "elevator": (elevator_limits[0] - trim_elevator, elevator_limits[1] - trim_elevator),
        "throttle": (throttle_limits[0], throttle_limits[1]),
    }
    if aileron_limits is not None:
        out["aileron"] = (aileron_limits[0] - trim_aileron, aileron_limits[1] - trim_aileron)
    if rudder_limits is not None:
        out["rudder"] = (rudder_limits[0] - trim_rudder, rudder_limits[1] - trim_rudder)
    return out


def frame_metrics(
    data: Mapping[str, np.ndarray], *, commands: Mapping[str, tuple[float, float]]
) -> RunMetrics | None:
    """The metrics `autopilot run` and `autopilot replay` print: None for under 3 frames.

    Parameters
    ----------
    data : Mapping[str, (n,) ndarray]
        Frame columns by field name with ``"t_s"`` (the frame clock ``k / rate_hz``).
    commands : Mapping[str, (float, float)]
        From `command_limits`.
    """
    if len(data["t_s"]) <= 2:
        return None
    return run_metrics(data, commands=commands)


def frame_envelope(data: Mapping[str, np.ndarray]) -> FlownEnvelope | None:
    """The envelope as flown that `run` and `replay` report: None under 2 frames, or for a
    log from before the whole aircraft was logged."""
    if len(data["t_s"]) < 2 or "phi_rad" not in data:
        return None
    return envelope_flown(data)


def frame_warnings(
    data: Mapping[str, np.ndarray], *, commands: Mapping[str, tuple[float, float]],
    saturation_warn_s: float, lateral_hold: bool,
) -> tuple[FlightWarning, ...]:
    """The warnings `autopilot run` logs and `autopilot replay` shows (none under 2 frames)."""
    if len(data["t_s"]) < 2:
        return ()
    out = flight_warnings(data, commands=commands, saturation_warn_s=saturation_warn_s,
                          lateral_hold=lateral_hold)
    out += protection_warnings(data, warn_s=saturation_warn_s)
    return tuple(sorted(out, key=lambda w: (w.t_s, w.kind, w.detail)))


def preselect_figures(data: Mapping[str, np.ndarray], change_ft: float, *, vs_fpm: float = 500.0,
                      rate_hz: float = 120.0) -> tuple[np.ndarray, float, float, float]:
    """What issue 10 measures of an altitude preselect flown with shaping: (the vertical
    speeds of its steady part, from 15 s after the climb or descent began at ``vs_fpm``, fpm;
    the capture overshoot, ft; the largest altitude error from 20 s after the capture began,
    ft; the largest airspeed error, kt). ``data``: a run's frame columns."""
    from autopilot.controllers.shaping import Mode
    from autopilot.controllers.tecs import KT_FPS

    steady = (data["mode"] == Mode.CLIMB) | (data["mode"] == Mode.DESCENT)
    steady &= np.isclose(np.abs(data["hdot_ref_fps"]), vs_fpm / 60, rtol=1e-9)
    vs = np.abs(data["hdot_fps"][steady][int(15 * rate_hz):]) * 60
    target = data["h_ref_ft"][-1]
    sign = 1.0 if change_ft >= 0 else -1.0
    k20 = np.flatnonzero(data["mode"] == Mode.CAPTURE)[0] + int(20 * rate_hz)
    return (vs, float(np.max(sign * (data["h_ft"] - target))),
            float(np.max(np.abs(data["h_ft"][k20:] - target))),
            float(np.max(np.abs(data["vt_fps"] - data["vt_ref_fps"]))) / KT_FPS)
