"""Bumpless engagement (issue 10): start any autopilot at the steady state the aircraft is in.

An autopilot designed at one trim and engaged at another would, with its integrators at zero,
command the design trim's elevator and throttle on its first frame: a jolt. Each autopilot
declares the state slots of the integrators that carry its steady commands
(``ENGAGE_SLOTS``, at most one per command), and `engage` sets them so that the first frame
commands exactly what the aircraft is flying with.

The map from those integrators to the first frame's (elevator, throttle) is found by the
autopilot's own compiled step, evaluated on copies of its state: it is affine wherever no
output limit binds, so a Newton step with a finite-difference Jacobian lands on the target
in one iteration (a second confirms it); nothing about a controller's internals is repeated
here.

Where a limit binds at the integrators' starting values (an autopilot designed at another
point than the one flown, [design]: its first frame from zero integrators asks for full
throttle), the clipped command does not move with the integrator and the Newton step cannot
leave the limit. An autopilot that declares ``ENGAGE_LIMITS`` (pairs of parameter slots, low
and high, of its command limits) is then solved again with those limits lifted, where the map
is affine, and the solution is checked on the limited law: the targets are inside the limits,
so the limited law gives them too. A solve that met its target the first time is kept as it
was (engagements that worked before are bit for bit what they were).
"""

from __future__ import annotations

import numpy as np

__all__ = ["engage"]


def engage(ap, inputs: tuple[float, ...], elevator: float, throttle: float,
           *, iterations: int = 4) -> float:
    """Set ``ap``'s integrators so that ``ap.step(*inputs)`` returns (elevator, throttle).

    Parameters
    ----------
    ap : autopilot
        With a state array ``_st``, ``step`` and ``ENGAGE_SLOTS`` (indices into ``_st``).
    inputs : tuple of float
        The first frame's arguments of ``ap.step``.
    elevator, throttle : float
        The commands at engagement (elevator about the design trim's pitch trim).

    Returns
    -------
    float
        The largest remaining difference of the first frame's commands from the targets
        (0 when the integrators' limits allowed an exact match). The state is left as it was
        but for the integrators: the first frame is still to be flown.
    """
    slots = list(getattr(ap, "ENGAGE_SLOTS", ()))
    target = np.array([elevator, throttle])
    st = ap._st
    base = st.copy()

    def commands(values: np.ndarray) -> np.ndarray:
        st[:] = base
        st[slots] = values
        out = ap.step(*inputs)
        return np.array(out[:2], dtype=float)

    outputs = list(getattr(ap, "ENGAGE_OUTPUTS", (0, 1)[:len(slots)]))

    def solve(values: np.ndarray) -> np.ndarray:
        for _ in range(iterations if slots else 0):
            r = commands(values)[outputs] - target[outputs]
            if float(np.max(np.abs(r))) < 1e-12:
                break
            J = np.zeros((len(outputs), len(slots)))
            for j in range(len(slots)):
                h = 1e-6 * max(1.0, abs(values[j]))
                dv = values.copy()
                dv[j] += h
                J[:, j] = (commands(dv)[outputs] - target[outputs] - r) / h
            try:
                step = np.linalg.lstsq(J, r, rcond=None)[0]
            except np.linalg.LinAlgError:
                break
            values = values - step
        return values

    values = solve(base[slots].copy())
    final = commands(values) - target
    limits = [k for pair in getattr(ap, "ENGAGE_LIMITS", ()) for k in pair]
    if slots and limits and float(np.max(np.abs(final[outputs]))) > 1e-9:
        pa = ap._pa
        held = pa[limits].copy()
        pa[limits[0::2]] = -np.inf
        pa[limits[1::2]] = np.inf
        try:
            lifted = solve(base[slots].copy())
        finally:
            pa[limits] = held
        again = commands(lifted) - target
        if float(np.max(np.abs(again[outputs]))) < float(np.max(np.abs(final[outputs]))):
            values, final = lifted, again
    st[:] = base
    st[slots] = values
    return float(np.max(np.abs(final)))
