"""The contracts of the closed loop: what an autopilot and an estimator provide, and how a run ends.

`autopilot.loop` drives two roles every frame (issue 13): an `Autopilot`, which turns the
aircraft's state and the references into the elevator and throttle commands, and an optional
`Estimator`, which turns the sensors' outputs into the state the autopilot flies on. The
shipped implementations are `autopilot.controllers.autopilots` (`DualLQRFuzzyPID`,
`DirectFuzzyPID`, `JSBSimAltitudeHold`), `autopilot.controllers.tecs.TECS`,
`autopilot.controllers.cascade.CascadePID`, and `autopilot.estimation.ukf.UnscentedKalmanFilter`
and `autopilot.estimation.aukf.AdaptiveUnscentedKalmanFilter`. ``tests/test_interfaces.py``
checks that each of them satisfies its protocol.

A run ends either at its duration or with a `Termination`; a campaign's run is recorded with a
`RunStatus`. Both are `enum.StrEnum`, so that a member compares, formats and serialises
(JSON, CSV) as exactly the string the logs and ``results.csv`` hold.
"""

from __future__ import annotations

import enum
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["Autopilot", "Estimator", "Termination", "RunStatus", "AUTOPILOT_STEP_PARAMETERS"]

AUTOPILOT_STEP_PARAMETERS = ("u", "w", "q", "theta", "h", "vt", "h_ref", "vt_ref", "hdot_ref")
"""The parameters of `Autopilot.step`, in order (``hdot_ref`` has the default 0.0)."""


@runtime_checkable
class Autopilot(Protocol):
    """A longitudinal autopilot: one call of `step` a frame, from engagement to the end of the run.

    Rules for implementers:

    1. ``step(u, w, q, theta, h, vt, h_ref, vt_ref, hdot_ref=0.0)`` takes floats, in the
       paper's state order ``x = [u w q theta h]`` plus the true airspeed: body velocities in
       ft/s, pitch rate in rad/s, pitch in rad, altitude in ft, ``vt`` in ft/s; the references
       ``h_ref`` (ft), ``vt_ref`` (ft/s) are the shaped ones the loop flies, and ``hdot_ref``
       (ft/s, up positive) is the shaped climb rate, 0.0 when shaping is off.
    2. It returns an 8-tuple of floats ``(elevator, throttle, alt_kp, alt_ki, alt_kd, spd_kp,
       spd_ki, spd_kd)``: the elevator as a deviation from the design trim's pitch trim
       (normalised), the throttle as the absolute normalised command, then the six gains in
       force this frame (a fixed-gain law repeats its gains; a law without PID loops gives
       its nearest equivalents or 0.0). The loop logs them as `autopilot.loop.GAIN_FIELDS`.
    3. The frame period is fixed at construction (``dt``); `step` is called exactly once a
       frame and may keep any state between calls (integrators, filters, fuzzy gains).
    4. The loop clips the commands to the profile's limits before JSBSim sees them; an
       implementation keeps its own integrators from winding up (the shipped PIDs clamp
       their outputs to ``u_min``/``u_max``).
    5. ``name`` is the controller's name as a scenario and ``--controller`` give it
       (``fpid-lqr``, ``pid-lqr``, ``fpid``, ``pid``, ``jsbsim-ap``, ``tecs``,
       ``cascade-pid``); it is written into the log and the campaign's results.
    6. Optional, for a bumpless engagement (`autopilot.controllers.engage`): a state array
       ``_st`` and ``ENGAGE_SLOTS``, the indices into ``_st`` of the integrators that set
       each command (at most one a command), with ``ENGAGE_OUTPUTS`` when they do not set
       (elevator, throttle) in that order. Without ``ENGAGE_SLOTS`` the autopilot starts from
       its initial state. ``start_at(vt_fps)``, if present, is called first, at an
       engagement only: the autopilot starts its demand filters from the engaged flight.
    7. Determinism: the same construction and the same sequence of calls give the same
       commands, bit for bit (``autopilot replay --resim`` relies on it); no randomness, no
       wall clock.
    """

    name: str

    def step(self, u: float, w: float, q: float, theta: float, h: float, vt: float,
             h_ref: float, vt_ref: float, hdot_ref: float = 0.0) -> tuple[float, ...]:
        """Commands and gains for this frame (rules 1-4)."""
        ...


@runtime_checkable
class Estimator(Protocol):
    """A state estimator of the longitudinal model: one call of `step` a frame.

    Rules for implementers:

    1. ``step(z, u)`` predicts with ``u``, the input applied since the last frame
       ``[elevator, throttle]`` (shape (2,), the elevator about the trim's pitch trim), then
       updates with ``z``, this frame's sensor outputs in the order of
       `autopilot.loop.MEASUREMENT_FIELDS` (shape (m,)).
    2. It returns the new estimate ``x``, shape (5,), states ``[u w q theta h]`` in ft/s,
       ft/s, rad/s, rad, ft; the returned array is never written again by the estimator (the
       loop may keep it).
    3. After `step`, ``innovation`` is the last innovation ``z - z_pred`` (shape (m,), same
       units as ``z``); ``adaptive_factor`` is the factor on R and ``fading_factor`` the factor
       on the predicted covariance of Table 2, both 1.0 for an estimator that does not adapt.
       The loop logs all three on ``/estimate``.
    4. A failure (a covariance that is no longer positive definite, a non-finite input) raises
       `autopilot.errors.EstimatorError` naming the frame and the cause; the estimator never
       returns a non-finite estimate silently.
    5. Determinism as for `Autopilot` (rule 7): randomness belongs to the sensor model, not to
       the estimator.
    """

    @property
    def innovation(self) -> np.ndarray:
        """The last innovation, (m,)."""
        ...

    @property
    def adaptive_factor(self) -> float:
        """The factor on R of the last frame (1.0 when not adaptive)."""
        ...

    @property
    def fading_factor(self) -> float:
        """The factor on the predicted covariance of the last frame (1.0 when not adaptive)."""
        ...

    def step(self, z: ArrayLike, u: ArrayLike) -> np.ndarray:
        """The new estimate (rules 1-2)."""
        ...


class Termination(enum.StrEnum):
    """Why a run stopped before its duration (``RunResult.terminated``; None when it did not).

    The values are the strings the logs' ``terminated`` event, ``run --json`` and a
    campaign's ``results.csv`` hold.
    """

    GROUND = "ground contact"
    STALL = "stall"
    NAN = "non-finite state"
    NAN_COMMAND = "non-finite command"
    OVERSPEED = "overspeed"
    BANK = "bank limit"
    LOAD = "load limit"


class RunStatus(enum.StrEnum):
    """A campaign run's ``status`` in ``results.csv``: it flew its whole duration, or not."""

    OK = "ok"
    FAILED = "failed"


#: The controllers whose inner loop has a linear design that ``scenario.schedule =
#: "scheduled"`` can interpolate across the envelope (autopilot/controllers/schedule.py).
SCHEDULABLE = ("fpid-lqr", "pid-lqr")
