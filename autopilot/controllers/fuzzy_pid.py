"""Fuzzy-PID (Fig. 3): a PID whose Kp, Ki, Kd are tuned every frame by Table 3 from e and de/dt."""

from __future__ import annotations

import math

from autopilot.controllers import fast
from autopilot.controllers.fuzzy import FuzzySurface, default_surface
from autopilot.controllers.pid import PID, PIDGains, _finite
from autopilot.errors import ConfigError

__all__ = ["FuzzyPID"]


class FuzzyPID(PID):
    """The `PID` law with gains ``K = K0 + s * dK``, dK from the fuzzy surface of Table 3.

    Each frame the error and its rate are scaled onto the universe [-1, 1]
    (``e / e_scale``, ``de / de_scale``, clipped), the precomputed fuzzy surface gives
    (dKp, dKi, dKd) within ``surface.output_range`` (about +-0.82 for the default sets), and
    ``kp = kp0 + s.kp * dKp``, likewise ki and kd. The integrator holds the integral of
    ``ki * e``, so the scheduled Ki changes the integration rate without an output jump.
    The law is `PID`'s one kernel, `autopilot.controllers.fast.pid_step`, with its FUZZY,
    spans, scalings and surface slots set.

    Parameters
    ----------
    k0 : PIDGains
        Gains at dK = 0, each >= 0.
    s : PIDGains
        Span of each gain per unit dK, each >= 0, small enough that no gain turns negative:
        ``k0 + s * output_range[0] >= 0``.
    e_scale : float
        Error that maps onto the edge of the universe (> 0, error units).
    de_scale : float
        Error rate that maps onto the edge of the universe (> 0, error units per second).
    dt : float
        Frame period, s.
    u_min, u_max : float
        Output limits (infinite for none).
    tau_d : float
        Time constant of the low-pass on the differenced error, s; 0 for none.
    surface : FuzzySurface, optional
        By default `default_surface()` (Table 3, the default sets), built once a process.
    name : str
        Used in error messages.

    Attributes
    ----------
    kp, ki, kd : float
        The gains of the last step (K0 after a reset).
    integrator, de, u, saturated
        As in `PID`.
    """

    def __init__(
        self,
        *,
        k0: PIDGains,
        s: PIDGains,
        e_scale: float,
        de_scale: float,
        dt: float,
        u_min: float = -math.inf,
        u_max: float = math.inf,
        tau_d: float = 0.0,
        surface: FuzzySurface | None = None,
        name: str = "FuzzyPID",
    ) -> None:
        for label, gains in (("k0", k0), ("s", s)):
            if not isinstance(gains, PIDGains):
                raise ConfigError(f"{name} {label} = {gains!r}; expected a PIDGains")
        self.e_scale = _finite(name, "e_scale", e_scale, positive=True)
        self.de_scale = _finite(name, "de_scale", de_scale, positive=True)
        self.surface = default_surface() if surface is None else surface
        if not isinstance(self.surface, FuzzySurface):
            raise ConfigError(f"{name} surface = {surface!r}; expected a FuzzySurface")
        lo, hi = self.surface.output_range
        for gain in ("kp", "ki", "kd"):
            g0 = getattr(k0, gain)
            span = getattr(s, gain)
            if g0 < 0.0 or span < 0.0:
                raise ConfigError(
                    f"{name} {gain}: K0 = {g0!r}, s = {span!r}; expected both >= 0"
                )
            if g0 + span * lo < 0.0:
                raise ConfigError(
                    f"{name} {gain}: K0 + s * dK reaches {g0 + span * lo:.6g} < 0 at dK = "
                    f"{lo:.6g} (K0 = {g0!r}, s = {span!r}); expected s <= K0 / {-lo:.6g}"
                )
        self.s = s
        super().__init__(gains=k0, dt=dt, u_min=u_min, u_max=u_max, tau_d=tau_d, name=name)
        pa = self._pa
        pa[fast.SKP], pa[fast.SKI], pa[fast.SKD] = s.kp, s.ki, s.kd
        pa[fast.INV_E_SCALE] = 1.0 / self.e_scale
        pa[fast.INV_DE_SCALE] = 1.0 / self.de_scale
        pa[fast.FUZZY] = 1.0
        pa[fast.TAB_ROW] = 0.0
        pa[fast.GRID_N] = float(self.surface.n)
        pa[fast.GRID_INV_H] = self.surface.inv_h
        self._tab = self.surface.table
