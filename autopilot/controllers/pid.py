"""Fixed-gain PID: the fuzzy-PID law of Fig. 3 with K = K0, the baseline of the comparisons."""

from __future__ import annotations

import math
from dataclasses import dataclass

from autopilot.errors import ConfigError

__all__ = ["PIDGains", "PID"]


@dataclass(frozen=True)
class PIDGains:
    """Proportional, integral and derivative gains (or their fuzzy spans, see `FuzzyPID`).

    Parameters
    ----------
    kp, ki, kd : float
        Output units per error unit, per error unit-second, per error unit per second.
    """

    kp: float
    ki: float
    kd: float

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"PIDGains {name} = {value!r}; expected a finite number")
            if not math.isfinite(value):
                raise ConfigError(f"PIDGains {name} = {value!r}; expected a finite number")
            object.__setattr__(self, name, float(value))


def _finite(owner: str, name: str, value: float, *, positive: bool = False) -> float:
    """The one boundary check of the PID options; returns the value as a float."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{owner} {name} = {value!r}; expected a finite number")
    if positive and not value > 0.0:
        raise ConfigError(f"{owner} {name} = {value!r}; expected a number > 0")
    return float(value)


class PID:
    """Discrete PID at a fixed frame dt with output limits and anti-windup.

    The law, each frame::

        de  = low-pass((e - e_prev) / dt, tau_d)    or the rate the caller passes
        I  += ki * e * dt                            unless that winds up (below)
        u   = clip(kp * e + I + kd * de, u_min, u_max)

    The integrator holds the integral of ``ki * e`` (output units), not of e, so that a gain
    that changes every frame (`FuzzyPID`) does not make the output jump.

    Anti-windup (conditional integration, as TECS and PX4 freeze their integrators): the
    integrator moves toward a limit only until the output reaches that limit (an output
    already past it freezes the integrator in that direction), and never in a direction the
    caller holds: ``hold = +1`` means "the actuator
    downstream is saturated so that a larger output pushes it further: do not integrate
    upward", ``hold = -1`` the opposite (in the dual loop the PID output is a reference for
    the LQR inner loop, whose actuator is the one that saturates). The integrator is also
    kept within ``[u_min, u_max]``.

    Parameters
    ----------
    gains : PIDGains
        kp, ki, kd.
    dt : float
        Frame period, s.
    u_min, u_max : float
        Output limits (infinite for none); ``u_min < u_max``.
    tau_d : float
        Time constant of the first-order low-pass on the differenced error, s; 0 for none.
    name : str
        Used in error messages.

    Attributes
    ----------
    kp, ki, kd : float
        The gains used in the last step (constant here; scheduled in `FuzzyPID`).
    integrator : float
        The integral term I, output units.
    de : float
        The error rate used in the last step (filtered, or as passed).
    u : float
        The last output.
    saturated : int
        +1 if the last output is at ``u_max`` (clipped or reached), -1 at ``u_min``, else 0.
    """

    def __init__(
        self,
        *,
        gains: PIDGains,
        dt: float,
        u_min: float = -math.inf,
        u_max: float = math.inf,
        tau_d: float = 0.0,
        name: str = "PID",
    ) -> None:
        self.name = name
        if not isinstance(gains, PIDGains):
            raise ConfigError(f"{name} gains = {gains!r}; expected a PIDGains")
        self.dt = _finite(name, "dt", dt, positive=True)
        self.tau_d = _finite(name, "tau_d", tau_d)
        if self.tau_d < 0.0:
            raise ConfigError(f"{name} tau_d = {tau_d!r}; expected a number >= 0 (s)")
        for label, value in (("u_min", u_min), ("u_max", u_max)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value:
                raise ConfigError(f"{name} {label} = {value!r}; expected a number (or +-inf)")
        if not u_min < u_max:
            raise ConfigError(
                f"{name} limits u_min = {u_min!r}, u_max = {u_max!r}; expected u_min < u_max"
            )
        self.u_min = float(u_min)
        self.u_max = float(u_max)
        self.k0 = gains
        self._inv_dt = 1.0 / self.dt
        # Backward-Euler discretisation of 1 / (tau_d s + 1): stable for every tau_d >= 0.
        self._alpha = self.dt / (self.tau_d + self.dt)
        self.reset()

    def reset(self, *, integrator: float = 0.0) -> None:
        """Forget the past: integrator (to the given value), error memory, rate filter.

        Parameters
        ----------
        integrator : float
            Initial integral term, within ``[u_min, u_max]`` (for a bumpless start).
        """
        value = _finite(self.name, "integrator", integrator)
        if not self.u_min <= value <= self.u_max:
            raise ConfigError(
                f"{self.name} integrator = {integrator!r}; expected a value within "
                f"[{self.u_min}, {self.u_max}]"
            )
        self.integrator = value
        self.kp = self.k0.kp
        self.ki = self.k0.ki
        self.kd = self.k0.kd
        self.de = 0.0
        self.u = 0.0
        self.saturated = 0
        self._e_prev: float | None = None

    def _schedule(self, e: float, de: float) -> None:
        """Set kp, ki, kd for this frame (fixed here; `FuzzyPID` tunes them)."""

    def step(self, e: float, *, de: float | None = None, hold: int = 0) -> float:
        """One frame: error in, output out.

        Parameters
        ----------
        e : float
            Error, reference minus measurement.
        de : float, optional
            Error rate (e.g. from a measured rate); by default the filtered difference of
            successive errors (0 on the first frame after a reset, so no derivative kick).
        hold : int
            Sign counts: > 0 do not integrate upward, < 0 do not integrate downward.

        Returns
        -------
        float
            The output, within ``[u_min, u_max]``.
        """
        # x - x is 0 for every finite float, NaN for NaN and inf: one cheap check for both.
        if e - e != 0.0:
            raise ConfigError(f"{self.name}.step: e = {e!r}; expected a finite number")
        if de is None:
            e_prev = self._e_prev
            if e_prev is not None:
                self.de += self._alpha * ((e - e_prev) * self._inv_dt - self.de)
        elif de - de != 0.0:
            raise ConfigError(f"{self.name}.step: de = {de!r}; expected a finite number")
        else:
            self.de = de
        self._e_prev = e
        rate = self.de
        self._schedule(e, rate)
        v = self.kp * e + self.kd * rate
        integrator = self.integrator
        di = self.ki * e * self.dt
        u_max = self.u_max
        u_min = self.u_min
        # Conditional integration: integrate only up to the limit ahead, never past it, and
        # never toward a limit the caller holds.
        landed = 0
        if di > 0.0:
            if hold <= 0:
                room = u_max - v - integrator
                if room > 0.0:
                    if di < room:
                        integrator += di
                    else:
                        integrator += room
                        landed = 1
        elif di < 0.0:
            if hold >= 0:
                room = u_min - v - integrator
                if room < 0.0:
                    if di > room:
                        integrator += di
                    else:
                        integrator += room
                        landed = -1
        if integrator > u_max:
            integrator = u_max
            landed = 0
        elif integrator < u_min:
            integrator = u_min
            landed = 0
        self.integrator = integrator
        u = v + integrator
        # "landed" settles the rounding of v + (u_max - v): the output is at the limit.
        if landed > 0 or u >= u_max:
            u = u_max
            self.saturated = 1
        elif landed < 0 or u <= u_min:
            u = u_min
            self.saturated = -1
        else:
            self.saturated = 0
        self.u = u
        return u

    @property
    def gains(self) -> PIDGains:
        """The gains of the last step as a `PIDGains`."""
        return PIDGains(kp=self.kp, ki=self.ki, kd=self.kd)
