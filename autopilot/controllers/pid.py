"""Fixed-gain PID: the fuzzy-PID law of Fig. 3 with K = K0, the baseline of the comparisons."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot.controllers import fast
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

    The law is one compiled function, `autopilot.controllers.fast.pid_step`; this class checks
    the options, owns the law's state and parameter arrays and reads its attributes from them.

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
        # The law's parameters and state, in fast.py's slots: the one store every attribute
        # below reads (an autopilot rebinds them to views of its own arrays, `_bind`).
        self._pa = np.zeros(fast.LOOP_PARAMS)
        self._st = np.zeros(fast.LOOP_STATE)
        self._tab = fast.NO_SURFACE
        pa = self._pa
        pa[fast.KP0], pa[fast.KI0], pa[fast.KD0] = gains.kp, gains.ki, gains.kd
        pa[fast.DT] = self.dt
        pa[fast.INV_DT] = 1.0 / self.dt
        # Backward-Euler discretisation of 1 / (tau_d s + 1): stable for every tau_d >= 0.
        pa[fast.ALPHA] = self.dt / (self.tau_d + self.dt)
        pa[fast.U_MIN], pa[fast.U_MAX] = self.u_min, self.u_max
        pa[fast.GRID_N], pa[fast.GRID_INV_H] = 2.0, 0.5
        self.reset()

    def _bind(self, st: np.ndarray, pa: np.ndarray, tab: np.ndarray) -> None:
        """Move the state and parameters into ``st`` and ``pa`` (views into an autopilot's
        arrays, `LOOP_STATE` and `LOOP_PARAMS` long) and the surface into ``tab``."""
        st[:] = self._st
        pa[:] = self._pa
        self._st, self._pa, self._tab = st, pa, tab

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
        st = self._st
        st[:] = 0.0
        st[fast.INTEG] = value
        st[fast.KP], st[fast.KI], st[fast.KD] = self.k0.kp, self.k0.ki, self.k0.kd

    def step(self, e: float, *, de: float | None = None, hold: int = 0) -> float:
        """One frame: error in, output out (the law is `fast.pid_step`).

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

        Raises
        ------
        ConfigError
            For a non-finite e or de (the state is left as it was).
        """
        e = float(e)
        has_de = de is not None
        rate = float(de) if has_de else 0.0
        u = fast.pid_step(self._st, 0, self._pa, 0, self._tab, e, rate, has_de, int(hold))
        if u != u:
            name, value = ("e", e) if e - e != 0.0 else ("de", rate)
            raise ConfigError(f"{self.name}.step: {name} = {value!r}; expected a finite number")
        return float(u)

    @property
    def integrator(self) -> float:
        """The integral term I, output units."""
        return float(self._st[fast.INTEG])

    @property
    def de(self) -> float:
        """The error rate used in the last step (filtered, or as passed)."""
        return float(self._st[fast.DE])

    @property
    def u(self) -> float:
        """The last output (0 after a reset)."""
        return float(self._st[fast.U])

    @property
    def saturated(self) -> int:
        """+1 if the last output is at ``u_max``, -1 at ``u_min``, else 0."""
        return int(self._st[fast.SAT])

    @property
    def kp(self) -> float:
        """The proportional gain of the last step (K0 after a reset)."""
        return float(self._st[fast.KP])

    @property
    def ki(self) -> float:
        """The integral gain of the last step."""
        return float(self._st[fast.KI])

    @property
    def kd(self) -> float:
        """The derivative gain of the last step."""
        return float(self._st[fast.KD])

    @property
    def gains(self) -> PIDGains:
        """The gains of the last step as a `PIDGains`."""
        return PIDGains(kp=self.kp, ki=self.ki, kd=self.kd)
