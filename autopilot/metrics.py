"""Step-response, hold, effort and handling metrics of a logged run (paper section 5, Fig. 7-16).

All are pure functions of the frame columns (numpy arrays keyed by field name, ``"t_s"`` the
frame clock in s). ``run_metrics`` measures each reference change as a segment up to the next
change of any tracked reference (issue 12); ``handling_metrics``, ``envelope_flown`` and
``flight_warnings`` read the load factor, rates, bank and command limits (issue 9).

Every step metric is measured on the *change* from the value just before the step,
``y - y0``, normalised by the size of the change, so that a -100 ft altitude step and a
+10 ft/s airspeed step are read the same way. The conventions are python-control's
``step_info`` (rise 10-90 %, settling band 2 % of the change, overshoot relative to the final
value of the change, first peak); where this module differs it is stated in the docstring:
crossing times (rise, settling) are interpolated linearly between samples, where
``step_info`` returns the first sample past the threshold, so the two agree to within one
sample period.

A value that is not reached (never rises to 90 %, never settles inside the band) is NaN in
the dataclasses and ``None`` in ``to_dict()``; every ``to_dict()`` maps any non-finite float
(NaN, +/-inf) to ``None``, so its output is strict JSON.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

import numpy as np
from numpy.typing import ArrayLike, NDArray

from autopilot.errors import ConfigError, LogError
from autopilot.kernel_cache import kernel

__all__ = [
    "StepBasis",
    "StepMetrics",
    "HoldMetrics",
    "EffortMetrics",
    "SignalMetrics",
    "SegmentMetrics",
    "RunMetrics",
    "HandlingMetrics",
    "FlownEnvelope",
    "FlightWarning",
    "SIGNAL_METRIC_KEYS",
    "SATURATION_TOL",
    "step_metrics",
    "max_abs_deviation",
    "hold_metrics",
    "total_variation",
    "rms_deviation",
    "time_in_saturation",
    "effort_metrics",
    "run_metrics",
    "handling_metrics",
    "envelope_flown",
    "flight_warnings",
    "format_metrics_table",
    "format_flight_lines",
    "protection_warnings",
]

#: The keys of one tracked signal's metrics, in the order tables and JSON show them.
SIGNAL_METRIC_KEYS: tuple[str, ...] = (
    "rise_time_s",
    "settling_time_s",
    "overshoot_pct",
    "peak_time_s",
    "steady_state_error",
    "iae",
    "itae",
    "max_abs_deviation",
)

_NAN = math.nan

#: Tolerance on the command limits, command units: a command within this of a limit is
#: at it (``time_in_saturation`` and the saturation warnings of ``flight_warnings``).
SATURATION_TOL: float = 1e-9


class StepBasis(enum.Enum):
    """What the size of the change is, against which rise, settling and overshoot are read.

    TARGET
        The commanded change, ``y_target - y0``: a response that stops short of the target
        by more than the band never settles. Robust when the response barely moves.
        This is ``step_info(..., yfinal=y_target - y0)``.
    FINAL
        The measured change, ``y_final - y0`` with ``y_final`` the mean over the final
        window: the response is judged against where it ended up, as ``step_info`` does
        without ``yfinal`` on recorded data.
    """

    TARGET = "target"
    FINAL = "final"


class _JsonFields:
    """Mixin of the flat metric records: every field, NaN as None, ready for JSON."""

    def to_dict(self) -> dict[str, float | None]:
        """Return the fields as a JSON-ready dict, with ``None`` for NaN and +/-inf."""
        return {f.name: _json_float(getattr(self, f.name)) for f in fields(self)}


@dataclass(frozen=True)
class StepMetrics(_JsonFields):
    """Step-response characteristics of one signal, measured on the change ``y - y0``.

    Times are seconds from the step time. NaN means "not reached".

    Attributes
    ----------
    rise_time_s : float
        Time from the lower to the upper rise fraction (10 % to 90 %) of the change.
    settling_time_s : float
        Time from the step after which ``|y - y0 - change| < band * |change|`` for good.
    overshoot_pct : float
        Peak excursion beyond the change, in percent of the change (0 if none).
    undershoot_pct : float
        Largest excursion in the direction opposite to the change, in percent of the change
        (0 if none); the altitude response to elevator is non-minimum-phase.
    peak_time_s : float
        Time of the first peak of the change, in the direction of the step.
    peak_change : float
        The change at that peak, ``y(peak) - y0``, signed, in the signal's units.
    steady_state_error : float
        ``y_target - y_final``, in the signal's units.
    iae : float
        Integral of ``|y_target - y|`` from the step to the end, signal units times s.
    itae : float
        Integral of ``(t - t_step) |y_target - y|`` from the step, signal units times s^2.
    y_before : float
        ``y0``, the value the change is measured from.
    y_final : float
        Mean of ``y`` over the final window.
    y_target : float
        The commanded value after the step.
    """

    rise_time_s: float
    settling_time_s: float
    overshoot_pct: float
    undershoot_pct: float
    peak_time_s: float
    peak_change: float
    steady_state_error: float
    iae: float
    itae: float
    y_before: float
    y_final: float
    y_target: float


@dataclass(frozen=True)
class HoldMetrics(_JsonFields):
    """How well a signal was held on a constant reference.

    Attributes
    ----------
    max_abs_deviation : float
        ``max |y - y_ref|`` from ``t_from_s`` to the end, in the signal's units.
    steady_state_error : float
        ``y_ref - y_final``, ``y_final`` the mean over the final window.
    iae : float
        Integral of ``|y_ref - y|`` from ``t_from_s``, signal units times s.
    itae : float
        Integral of ``(t - t_from_s) |y_ref - y|``, signal units times s^2.
    y_ref : float
        The value the signal was held on.
    t_from_s : float
        Start of the interval measured.
    """

    max_abs_deviation: float
    steady_state_error: float
    iae: float
    itae: float
    y_ref: float
    t_from_s: float


@dataclass(frozen=True)
class EffortMetrics(_JsonFields):
    """Control effort of one command channel (normalised JSBSim command units).

    Attributes
    ----------
    total_variation : float
        ``sum |u[k+1] - u[k]|``: how much the actuator was moved, whatever the trim.
    rms_deviation : float
        Time-weighted RMS of ``u - u_trim``: how far from trim the command was held.
    saturation_time_s : float
        Seconds spent at or beyond a command limit (zero-order hold between samples).
    u_trim : float
        The trim value the RMS is taken about.
    """

    total_variation: float
    rms_deviation: float
    saturation_time_s: float
    u_trim: float


@dataclass(frozen=True)
class HandlingMetrics(_JsonFields):
    """Handling-quality figures of a run (issue 9): what a pilot or passenger would feel.

    Attributes
    ----------
    nz_max_g, nz_min_g : float
        Largest and smallest normal load factor, g (1 in level flight).
    dnz_max_g : float
        Largest ``|nz - 1|``, g: the largest departure from level-flight load.
    q_max_deg_s : float
        Largest ``|q|``, deg/s.
    hdot_max_fpm : float
        Largest ``|hdot|``, ft/min.
    elevator_rate_max_per_s, throttle_rate_max_per_s : float
        Largest ``|du/dt|`` of the logged command, normalised command units per s, from
        first differences over the frame time.
    """

    nz_max_g: float
    nz_min_g: float
    dnz_max_g: float
    q_max_deg_s: float
    hdot_max_fpm: float
    elevator_rate_max_per_s: float
    throttle_rate_max_per_s: float


@dataclass(frozen=True)
class FlownEnvelope(_JsonFields):
    """The envelope as flown (issue 9): the extremes the aircraft reached.

    Attributes
    ----------
    bank_max_deg : float
        Largest ``|phi|``, deg.
    nz_max_g, nz_min_g : float
        Largest and smallest normal load factor, g.
    alpha_max_deg : float
        Largest angle of attack (signed), deg.
    vc_min_kts, vc_max_kts : float
        Smallest and largest calibrated airspeed, kts; NaN if the log has no ``vc_kts``.
    """

    bank_max_deg: float
    nz_max_g: float
    nz_min_g: float
    alpha_max_deg: float
    vc_min_kts: float
    vc_max_kts: float


@dataclass(frozen=True)
class FlightWarning:
    """Something in a flight worth a look, at the time it became one.

    Attributes
    ----------
    t_s : float
        When it became a warning, s (see ``flight_warnings``).
    kind : str
        ``"saturation"`` or ``"bank"``.
    detail : str
        One line: what, which limit, how long or how far.
    """

    t_s: float
    kind: str
    detail: str

    def to_dict(self) -> dict:
        """Return ``{"t_s", "kind", "detail"}``, ``t_s`` None if not finite."""
        return {"t_s": _json_float(self.t_s), "kind": self.kind, "detail": self.detail}


@dataclass(frozen=True)
class SignalMetrics:
    """The metrics of one tracked signal of a run, keyed as ``SIGNAL_METRIC_KEYS``.

    A stepped signal has the step metrics and NaN ``max_abs_deviation``; a held signal has
    ``max_abs_deviation``, ``steady_state_error``, ``iae`` and ``itae`` and NaN step metrics.

    Attributes
    ----------
    stepped : bool
        True if the reference changed during the run.
    t_step_s : float
        Step time (stepped) or start of the measured interval (held), s.
    """

    stepped: bool
    t_step_s: float
    rise_time_s: float = _NAN
    settling_time_s: float = _NAN
    overshoot_pct: float = _NAN
    peak_time_s: float = _NAN
    steady_state_error: float = _NAN
    iae: float = _NAN
    itae: float = _NAN
    max_abs_deviation: float = _NAN

    def to_dict(self) -> dict[str, float | None]:
        """Return ``SIGNAL_METRIC_KEYS`` as a JSON-ready dict, ``None`` for NaN and +/-inf."""
        return {k: _json_float(getattr(self, k)) for k in SIGNAL_METRIC_KEYS}


@dataclass(frozen=True)
class SegmentMetrics:
    """One change of a tracked reference, measured up to the next change of any of them.

    Attributes
    ----------
    signal : str
        The stepped signal's field name, e.g. ``"h_ft"``.
    t_s : float
        Start of the segment: the first sample at which the reference differs, s.
    t_end_s : float
        The last sample of the window measured, s (the sample before the next change of
        any tracked reference, or the end of the record).
    change : float
        The reference change, ``r(after) - r(before)``, in the signal's units; for a ramp,
        from the sample before its first change to its last changed sample.
    metrics : SignalMetrics
        The stepped signal's step metrics over the window (NaN ``max_abs_deviation``).
    held_max_abs_deviation : Mapping[str, float]
        For each other tracked signal, ``max |y - y_ref|`` over the same window, in its
        units.
    """

    signal: str
    t_s: float
    t_end_s: float
    change: float
    metrics: SignalMetrics
    held_max_abs_deviation: Mapping[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict:
        """Return ``{"signal", "t_s", "t_end_s", "change", "metrics", "held_max_abs_deviation"}``.

        ``"metrics"`` has the ``SIGNAL_METRIC_KEYS``; non-finite floats are ``None``.
        """
        return {
            "signal": self.signal,
            "t_s": _json_float(self.t_s),
            "t_end_s": _json_float(self.t_end_s),
            "change": _json_float(self.change),
            "metrics": self.metrics.to_dict(),
            "held_max_abs_deviation": {
                k: _json_float(v) for k, v in self.held_max_abs_deviation.items()
            },
        }


@dataclass(frozen=True)
class RunMetrics:
    """The metrics of one run: one ``SignalMetrics`` per tracked signal, effort per command.

    Attributes
    ----------
    signals : Mapping[str, SignalMetrics]
        Keyed by signal field name, e.g. ``"h_ft"``, ``"vt_fps"``.
    effort : Mapping[str, EffortMetrics]
        Keyed by command field name, e.g. ``"elevator"``, ``"throttle"``; may be empty.
    segments : tuple of SegmentMetrics
        Every reference change of every tracked signal, in time order (issue 12).
    handling : HandlingMetrics or None
        Load factor, pitch rate, climb rate and command rates (issue 9); None when the log
        has no ``nz_g`` / ``hdot_fps`` columns (logs from before they were logged).
    """

    signals: Mapping[str, SignalMetrics]
    effort: Mapping[str, EffortMetrics] = field(default_factory=dict)
    segments: tuple[SegmentMetrics, ...] = ()
    handling: HandlingMetrics | None = None

    def to_dict(self) -> dict:
        """Return ``{signal: {key: value}}`` plus the effort, segments and handling, NaN as None.

        The signal names (``"h_ft"``, ``"vt_fps"``) map to the ``SIGNAL_METRIC_KEYS``;
        ``"effort"`` (``{command: {...}}``) is present only when effort was measured,
        ``"handling"`` only when handling was; ``"segments"`` is always there, a list of
        ``SegmentMetrics.to_dict()`` in time order.
        """
        out: dict = {name: m.to_dict() for name, m in self.signals.items()}
        if self.effort:
            out["effort"] = {name: e.to_dict() for name, e in self.effort.items()}
        out["segments"] = [g.to_dict() for g in self.segments]
        if self.handling is not None:
            out["handling"] = self.handling.to_dict()
        return out


# --------------------------------------------------------------------------- validation


def _json_float(v: float) -> float | None:
    """``v`` as a float, or ``None`` if it is not finite (JSON has no NaN or infinity)."""
    v = float(v)
    return v if math.isfinite(v) else None


def _series(t_s: ArrayLike, y: ArrayLike, *, name: str = "y") -> tuple[NDArray, NDArray]:
    """Check a time series: 1-D, equal lengths, >= 2 samples, finite, time increasing."""
    t = np.asarray(t_s, dtype=float)
    v = np.asarray(y, dtype=float)
    if t.ndim != 1 or v.ndim != 1:
        raise LogError(
            f"t_s and {name} must be 1-D arrays; found shapes {t.shape} and {v.shape}"
        )
    if t.shape != v.shape:
        raise LogError(
            f"t_s and {name} must have the same length; found {t.size} and {v.size}"
        )
    if t.size < 2:
        raise LogError(f"a time series needs at least 2 samples; found {t.size}")
    if _finite_increasing(t, v):
        return t, v
    # Which check fails, and where: the same tests again, one at a time.
    if not np.all(np.isfinite(t)):
        raise LogError("t_s has non-finite values; expected finite times in s")
    bad = np.flatnonzero(~np.isfinite(v))
    if bad.size:
        raise LogError(
            f"{name} has {bad.size} non-finite samples (first at t = {t[bad[0]]:g} s); "
            "expected a finite record: cut the run where it terminated"
        )
    dt = np.diff(t)
    if np.any(dt <= 0.0):
        k = int(np.flatnonzero(dt <= 0.0)[0])
        raise LogError(
            f"t_s must be strictly increasing; t_s[{k + 1}] = {t[k + 1]:g} s "
            f"follows t_s[{k}] = {t[k]:g} s"
        )
    return t, v


@kernel
def _finite_increasing(t: NDArray, v: NDArray) -> bool:
    """Whether t and v are finite and t strictly increasing: `_series`' checks in one pass
    (a run's metrics check the same 2,400-sample clock some 30 times)."""
    for i in range(t.shape[0]):
        if not (math.isfinite(t[i]) and math.isfinite(v[i])):
            return False
        if i and not t[i] - t[i - 1] > 0.0:
            return False
    return True


def _final_mean(t: NDArray, y: NDArray, *, t_from_s: float, window_s: float) -> float:
    """Mean of y over the last ``window_s`` seconds, not reaching back before ``t_from_s``."""
    if not window_s > 0.0:
        raise ConfigError(f"final_window_s = {window_s!r}; expected a positive duration in s")
    t0 = max(t_from_s, t[-1] - window_s)
    return float(np.mean(y[t >= t0]))


def _abs_error_integrals(
    tau: NDArray, e: NDArray
) -> tuple[float, float]:
    """IAE and ITAE by the trapezoid rule, tau the time since the event (s)."""
    a = np.abs(e)
    return float(np.trapezoid(a, tau)), float(np.trapezoid(tau * a, tau))


def _first_crossing(tau: NDArray, x: NDArray, level: float) -> float:
    """Time at which x first reaches ``level`` from below, interpolated; NaN if never."""
    hit = np.flatnonzero(x >= level)
    if hit.size == 0:
        return _NAN
    i = int(hit[0])
    if i == 0:
        return float(tau[0])
    x0, x1 = x[i - 1], x[i]
    return float(tau[i - 1] + (level - x0) / (x1 - x0) * (tau[i] - tau[i - 1]))


# --------------------------------------------------------------------------- step


def _settling_time(tau: NDArray, x: NDArray, band: float) -> float:
    """Interpolated time after the last sample of the normalised response ``x`` with
    ``|x - 1| >= band``; ``tau[0]`` if none is outside, NaN if the last one is."""
    dev = np.abs(x - 1.0)
    outside = np.flatnonzero(dev >= band)
    if outside.size == 0:
        return float(tau[0])
    if outside[-1] == x.size - 1:
        return _NAN
    j = int(outside[-1])
    d0, d1 = dev[j], dev[j + 1]
    return float(tau[j] + (d0 - band) / (d0 - d1) * (tau[j + 1] - tau[j]))


def step_metrics(
    t_s: ArrayLike,
    y: ArrayLike,
    *,
    t_step_s: float,
    y_target: float,
    y_before: float | None = None,
    settling_band: float = 0.02,
    rise: tuple[float, float] = (0.1, 0.9),
    final_window_s: float = 2.0,
    basis: StepBasis = StepBasis.TARGET,
) -> StepMetrics:
    """Measure the response of ``y`` to a step of its reference to ``y_target`` at ``t_step_s``.

    Parameters
    ----------
    t_s : (n,) array_like
        Sample times, s, strictly increasing.
    y : (n,) array_like
        The signal, finite, in its own units (ft, ft/s, ...).
    t_step_s : float
        When the reference stepped; ``t_s[0] <= t_step_s < t_s[-1]``. Samples from the first
        at or after ``t_step_s`` are measured; times are reported from ``t_step_s``.
    y_target : float
        The reference after the step.
    y_before : float, optional
        ``y0``, the value the change is measured from. Default: the last sample before
        ``t_step_s`` (the first sample if the step is at ``t_s[0]``).
    settling_band : float
        Half-width of the settling band as a fraction of the change (2 %).
    rise : (float, float)
        Lower and upper fractions of the change for the rise time (10 %, 90 %).
    final_window_s : float
        ``y_final`` is the mean of ``y`` over this last stretch of the record (not reaching
        back before the step).
    basis : StepBasis
        Whether rise, settling, overshoot and peak are read against the commanded change
        (``TARGET``, default) or the measured one (``FINAL``).

    Returns
    -------
    StepMetrics
        NaN for what is not reached: no crossing of the upper rise fraction gives NaN rise
        time; a record whose last sample is outside the band gives NaN settling time.

    Raises
    ------
    LogError
        If the arrays are not a finite, increasing time series of equal lengths.
    ConfigError
        If the step time, band, rise fractions or window are out of range, or the change
        is zero.

    Notes
    -----
    With ``x = (y - y0) / change`` on the samples from the step (python-control's
    ``step_info`` on ``y - y0`` with ``yfinal = change``):

    - rise: interpolated times of the first ``x >= 0.1`` and ``x >= 0.9``;
    - settling: interpolated time after the last sample with ``|x - 1| >= band``; 0 if no
      sample is outside; a signal that is outside at its last sample has not settled;
    - overshoot ``100 max(0, max x - 1)``; undershoot ``100 max(0, -min x)``;
    - peak: first sample of ``max x``. ``step_info`` takes ``max |y|``; they differ only if
      the undershoot is larger than the peak. A response without overshoot peaks where it
      is largest, often the last sample (as in ``step_info``);
    - IAE, ITAE: trapezoid rule from the first sample at or after ``t_step_s``.
    """
    t, v = _series(t_s, y)
    lo, hi = (float(r) for r in rise)
    if not 0.0 <= lo < hi <= 1.0:
        raise ConfigError(f"rise = {rise!r}; expected fractions 0 <= low < high <= 1")
    if not 0.0 < settling_band < 1.0:
        raise ConfigError(
            f"settling_band = {settling_band!r}; expected a fraction of the change in (0, 1)"
        )
    if not t[0] <= t_step_s < t[-1]:
        raise ConfigError(
            f"t_step_s = {t_step_s!r} s is outside the record; expected "
            f"{t[0]:g} <= t_step_s < {t[-1]:g} s"
        )
    if not isinstance(basis, StepBasis):
        raise ConfigError(f"basis = {basis!r}; expected a StepBasis")
    k0 = int(np.searchsorted(t, t_step_s, side="left"))
    if y_before is None:
        y0 = float(v[k0 - 1] if k0 > 0 else v[0])
    else:
        y0 = float(y_before)
    y_target = float(y_target)
    y_final = _final_mean(t, v, t_from_s=t[k0], window_s=final_window_s)

    change = (y_target if basis is StepBasis.TARGET else y_final) - y0
    if change == 0.0 or not math.isfinite(change):
        raise ConfigError(
            f"the {basis.value} change is {change!r} (y_before = {y0!r}, y_target = "
            f"{y_target!r}, y_final = {y_final!r}); expected a non-zero finite step"
        )

    tau = t[k0:] - t_step_s
    ys = v[k0:]
    x = (ys - y0) / change

    t_lo = _first_crossing(tau, x, lo)
    t_hi = _first_crossing(tau, x, hi)
    rise_time = t_hi - t_lo  # NaN propagates when the upper fraction is never reached

    settling_time = _settling_time(tau, x, settling_band)

    x_max = float(np.max(x))
    overshoot = 100.0 * max(0.0, x_max - 1.0)
    undershoot = 100.0 * max(0.0, -float(np.min(x)))
    i_peak = int(np.argmax(x))

    iae, itae = _abs_error_integrals(tau, y_target - ys)
    return StepMetrics(
        rise_time_s=float(rise_time),
        settling_time_s=settling_time,
        overshoot_pct=overshoot,
        undershoot_pct=undershoot,
        peak_time_s=float(tau[i_peak]),
        peak_change=float(ys[i_peak] - y0),
        steady_state_error=y_target - y_final,
        iae=iae,
        itae=itae,
        y_before=y0,
        y_final=y_final,
        y_target=y_target,
    )


# --------------------------------------------------------------------------- hold


def max_abs_deviation(
    t_s: ArrayLike,
    y: ArrayLike,
    *,
    reference: float | None = None,
    t_from_s: float | None = None,
) -> float:
    """Largest ``|y - reference|`` from ``t_from_s`` to the end of the record.

    Parameters
    ----------
    t_s : (n,) array_like
        Sample times, s.
    y : (n,) array_like
        The held signal.
    reference : float, optional
        The value it was held on; default the first sample of the interval.
    t_from_s : float, optional
        Start of the interval; default ``t_s[0]``.

    Returns
    -------
    float
        In the signal's units.
    """
    t, v = _series(t_s, y)
    k0 = _start_index(t, t_from_s)
    ref = float(v[k0]) if reference is None else float(reference)
    return float(np.max(np.abs(v[k0:] - ref)))


def _start_index(t: NDArray, t_from_s: float | None) -> int:
    if t_from_s is None:
        return 0
    if not t[0] <= t_from_s < t[-1]:
        raise ConfigError(
            f"t_from_s = {t_from_s!r} s is outside the record; expected "
            f"{t[0]:g} <= t_from_s < {t[-1]:g} s"
        )
    return int(np.searchsorted(t, t_from_s, side="left"))


def hold_metrics(
    t_s: ArrayLike,
    y: ArrayLike,
    *,
    reference: float | None = None,
    t_from_s: float | None = None,
    final_window_s: float = 2.0,
) -> HoldMetrics:
    """Measure how well ``y`` was held on a constant reference (altitude in a speed step).

    Parameters
    ----------
    t_s : (n,) array_like
        Sample times, s.
    y : (n,) array_like
        The held signal.
    reference : float, optional
        The value it was held on; default the first sample of the interval.
    t_from_s : float, optional
        Start of the interval measured (e.g. the time the other channel stepped or the
        disturbance began); default ``t_s[0]``. ITAE weights by time from here.
    final_window_s : float
        ``y_final`` is the mean over this last stretch of the record.

    Returns
    -------
    HoldMetrics
    """
    t, v = _series(t_s, y)
    k0 = _start_index(t, t_from_s)
    ref = float(v[k0]) if reference is None else float(reference)
    t_from = float(t[0] if t_from_s is None else t_from_s)
    y_final = _final_mean(t, v, t_from_s=t[k0], window_s=final_window_s)
    iae, itae = _abs_error_integrals(t[k0:] - t_from, ref - v[k0:])
    return HoldMetrics(
        max_abs_deviation=float(np.max(np.abs(v[k0:] - ref))),
        steady_state_error=ref - y_final,
        iae=iae,
        itae=itae,
        y_ref=ref,
        t_from_s=t_from,
    )


# --------------------------------------------------------------------------- effort


def total_variation(u: ArrayLike) -> float:
    """``sum |u[k+1] - u[k]|`` of a command sequence: the actuator travel, command units.

    Parameters
    ----------
    u : (n,) array_like
        The command, finite.
    """
    v = np.asarray(u, dtype=float)
    if v.ndim != 1 or not np.all(np.isfinite(v)):
        raise LogError(f"u must be a finite 1-D array; found shape {v.shape}")
    return float(np.sum(np.abs(np.diff(v))))


def rms_deviation(t_s: ArrayLike, u: ArrayLike, *, u_trim: float | None = None) -> float:
    """Time-weighted RMS of ``u - u_trim`` (trapezoid rule over the record).

    Parameters
    ----------
    t_s : (n,) array_like
        Sample times, s.
    u : (n,) array_like
        The command.
    u_trim : float, optional
        The trim value; default ``u[0]`` (a run starts trimmed).
    """
    t, v = _series(t_s, u, name="u")
    ref = float(v[0]) if u_trim is None else float(u_trim)
    return float(np.sqrt(np.trapezoid((v - ref) ** 2, t) / (t[-1] - t[0])))


def time_in_saturation(
    t_s: ArrayLike,
    u: ArrayLike,
    *,
    u_min: float,
    u_max: float,
    tol: float = SATURATION_TOL,
) -> float:
    """Seconds the command spent at or beyond a limit.

    Each sample's command is held until the next sample (zero-order hold, as the loop holds
    it for one frame), so sample ``k`` counts ``t[k+1] - t[k]`` if ``u[k] <= u_min + tol`` or
    ``u[k] >= u_max - tol``; the last sample counts nothing.

    Parameters
    ----------
    t_s : (n,) array_like
        Sample times, s.
    u : (n,) array_like
        The command as written to JSBSim (after clipping, so equal to a limit when saturated).
    u_min, u_max : float
        Command limits, ``u_min < u_max``.
    tol : float
        Tolerance on the limits, command units.
    """
    t, v = _series(t_s, u, name="u")
    if not u_min < u_max:
        raise ConfigError(f"command limits ({u_min!r}, {u_max!r}); expected u_min < u_max")
    sat = (v[:-1] <= u_min + tol) | (v[:-1] >= u_max - tol)
    return float(np.sum(np.diff(t)[sat]))


def effort_metrics(
    t_s: ArrayLike,
    u: ArrayLike,
    *,
    u_min: float,
    u_max: float,
    u_trim: float | None = None,
) -> EffortMetrics:
    """Total variation, RMS from trim and time in saturation of one command channel.

    Parameters
    ----------
    t_s : (n,) array_like
        Sample times, s.
    u : (n,) array_like
        The command.
    u_min, u_max : float
        Command limits.
    u_trim : float, optional
        Trim value for the RMS; default ``u[0]``.
    """
    t, v = _series(t_s, u, name="u")
    ref = float(v[0]) if u_trim is None else float(u_trim)
    return EffortMetrics(
        total_variation=total_variation(v),
        rms_deviation=rms_deviation(t, v, u_trim=ref),
        saturation_time_s=time_in_saturation(t, v, u_min=u_min, u_max=u_max),
        u_trim=ref,
    )


# --------------------------------------------------------------------------- handling, envelope


_FT_PER_MIN_PER_FPS = 60.0


def _columns(frames: Mapping[str, ArrayLike], names: tuple[str, ...]) -> tuple[NDArray, ...]:
    """``t_s`` and the named columns, each checked as a finite series on ``t_s``."""
    t = _series(*(2 * [_field(frames, "t_s", None)]), name="t_s")[0]
    return (t, *(_series(t, _field(frames, name, t.size), name=name)[1] for name in names))


def _max_rate_per_s(t: NDArray, u: NDArray) -> float:
    """Largest ``|du/dt|`` from first differences over the frame time, per s."""
    return float(np.max(np.abs(np.diff(u) / np.diff(t))))


def handling_metrics(frames: Mapping[str, ArrayLike]) -> HandlingMetrics:
    """Load factor, pitch rate, climb rate and command rates of a run (issue 9).

    Parameters
    ----------
    frames : Mapping[str, (n,) array_like]
        Frame columns with ``"t_s"`` (s), ``"nz_g"`` (normal load factor, g),
        ``"q_rad_s"`` (pitch rate), ``"hdot_fps"`` (climb rate), ``"elevator"`` and
        ``"throttle"`` (the logged commands, normalised); at least 2 frames.

    Returns
    -------
    HandlingMetrics

    Raises
    ------
    LogError
        If a column is missing, of another length than ``t_s``, or not finite, or ``t_s``
        is not increasing.
    """
    t, nz, q, hdot, de, dt = _columns(
        frames, ("nz_g", "q_rad_s", "hdot_fps", "elevator", "throttle")
    )
    return HandlingMetrics(
        nz_max_g=float(np.max(nz)),
        nz_min_g=float(np.min(nz)),
        dnz_max_g=float(np.max(np.abs(nz - 1.0))),
        q_max_deg_s=math.degrees(float(np.max(np.abs(q)))),
        hdot_max_fpm=_FT_PER_MIN_PER_FPS * float(np.max(np.abs(hdot))),
        elevator_rate_max_per_s=_max_rate_per_s(t, de),
        throttle_rate_max_per_s=_max_rate_per_s(t, dt),
    )


def envelope_flown(frames: Mapping[str, ArrayLike]) -> FlownEnvelope:
    """The extremes of bank, load factor, angle of attack and airspeed reached (issue 9).

    Parameters
    ----------
    frames : Mapping[str, (n,) array_like]
        Frame columns with ``"t_s"``, ``"phi_rad"`` (bank), ``"nz_g"``, ``"alpha_rad"`` and,
        optionally, ``"vc_kts"`` (calibrated airspeed); at least 2 frames.

    Returns
    -------
    FlownEnvelope
        ``vc_min_kts`` and ``vc_max_kts`` NaN without a ``vc_kts`` column.

    Raises
    ------
    LogError
        As ``handling_metrics``.
    """
    t, phi, nz, alpha = _columns(frames, ("phi_rad", "nz_g", "alpha_rad"))
    vc_min = vc_max = _NAN
    if "vc_kts" in frames:
        (_, vc) = _columns(frames, ("vc_kts",))
        vc_min, vc_max = float(np.min(vc)), float(np.max(vc))
    return FlownEnvelope(
        bank_max_deg=math.degrees(float(np.max(np.abs(phi)))),
        nz_max_g=float(np.max(nz)),
        nz_min_g=float(np.min(nz)),
        alpha_max_deg=math.degrees(float(np.max(alpha))),
        vc_min_kts=vc_min,
        vc_max_kts=vc_max,
    )


# --------------------------------------------------------------------------- warnings


#: Stretches of one warning closer than this (s) are one stretch: a command that leaves its
#: limit for a few frames, or a wing that dips under the threshold and back, is one event.
WARNING_GAP_S = 1.0


@kernel
def _runs(mask: NDArray) -> tuple[NDArray, NDArray]:
    """First and last index of each run of True, in one pass."""
    a = np.empty(mask.shape[0], dtype=np.int64)
    b = np.empty(mask.shape[0], dtype=np.int64)
    m = 0
    for i in range(mask.shape[0]):
        if mask[i] and (i == 0 or not mask[i - 1]):
            a[m] = i
        if mask[i] and (i + 1 == mask.shape[0] or not mask[i + 1]):
            b[m] = i
            m += 1
    return a[:m].copy(), b[:m].copy()


def _stretches(mask: NDArray, t: NDArray | None = None) -> tuple[NDArray, NDArray]:
    """First and last index of each run of True in a boolean array; with the sample times
    ``t``, runs less than ``WARNING_GAP_S`` apart are merged."""
    a, b = _runs(np.asarray(mask, dtype=np.bool_))
    if t is not None and a.size > 1:
        keep = t[a[1:]] - t[b[:-1]] >= WARNING_GAP_S   # gap before each later run
        a = a[np.concatenate(([True], keep))]
        b = b[np.concatenate((keep, [True]))]
    return a, b


def flight_warnings(
    frames: Mapping[str, ArrayLike],
    *,
    commands: Mapping[str, tuple[float, float]],
    saturation_warn_s: float,
    bank_warn_deg: float = 10.0,
    lateral_hold: bool = True,
) -> tuple[FlightWarning, ...]:
    """Stretches of a flight worth a look: a command stuck at a limit, a wing down (issue 9).

    ``"saturation"``: a command at one of its limits (within ``SATURATION_TOL``, as
    ``time_in_saturation``) for more than ``saturation_warn_s`` seconds in a row. As in
    ``time_in_saturation`` each sample's command is held until the next sample, so a stretch
    of saturated samples ``a .. b`` lasts ``t[b + 1] - t[a]`` (the last sample counts
    nothing); the warning's ``t_s`` is ``t[a] + saturation_warn_s``, when it became one. The
    two limits are separate stretches.

    ``"bank"``, only with ``lateral_hold`` (wings held level): a stretch of frames with
    ``|phi| > bank_warn_deg``; ``t_s`` is its first frame, the detail gives its peak bank.

    Parameters
    ----------
    frames : Mapping[str, (n,) array_like]
        Frame columns with ``"t_s"``, each command of ``commands`` and, with
        ``lateral_hold``, ``"phi_rad"``.
    commands : Mapping[str, (float, float)]
        ``{command field: (u_min, u_max)}`` in logged units, as for ``run_metrics``.
    saturation_warn_s : float
        Longest stretch at a limit that is not a warning, s; positive.
    bank_warn_deg : float
        Largest bank that is not a warning, deg; positive.
    lateral_hold : bool
        Whether the wings were to be held level; False: no bank warnings.

    Returns
    -------
    tuple of FlightWarning
        Sorted by ``t_s``, then kind and detail: the same frames give the same tuple.

    Raises
    ------
    ConfigError
        If ``saturation_warn_s`` or ``bank_warn_deg`` is not positive or a command's limits
        are not ``u_min < u_max``.
    LogError
        If a column is missing or not a finite series on ``t_s``.
    """
    if not saturation_warn_s > 0.0:
        raise ConfigError(
            f"saturation_warn_s = {saturation_warn_s!r}; expected a positive duration in s"
        )
    if not bank_warn_deg > 0.0:
        raise ConfigError(f"bank_warn_deg = {bank_warn_deg!r}; expected a positive angle in deg")
    t = _columns(frames, ())[0]
    out: list[FlightWarning] = []
    for name, (u_min, u_max) in commands.items():
        if not u_min < u_max:
            raise ConfigError(
                f"command limits of {name!r} ({u_min!r}, {u_max!r}); expected u_min < u_max"
            )
        u = _columns(frames, (name,))[1][:-1]  # the last sample is held for no time
        for which, limit, at in (
            ("lower", u_min, u <= u_min + SATURATION_TOL),
            ("upper", u_max, u >= u_max - SATURATION_TOL),
        ):
            a, b = _stretches(at, t)
            lasted = t[b + 1] - t[a]
            long = lasted > saturation_warn_s
            out += [
                FlightWarning(
                    t_s=float(t0 + saturation_warn_s),
                    kind="saturation",
                    detail=(f"{name} at its {which} limit {limit:g} for {d:.3g} s "
                            f"from t = {t0:.3f} s (warn after {saturation_warn_s:g} s)"),
                )
                for t0, d in zip(t[a[long]], lasted[long])
            ]
    if lateral_hold:
        phi_deg = np.degrees(np.abs(_columns(frames, ("phi_rad",))[1]))
        above = phi_deg > bank_warn_deg
        a, b = _stretches(above, t)
        if a.size:
            # Frames not above the threshold are -inf, so each reduceat from a stretch's
            # first frame to the next stretch's first frame takes that stretch's peak.
            peak = np.maximum.reduceat(np.where(above, phi_deg, -np.inf), a)
            out += [
                FlightWarning(
                    t_s=float(t[i]),
                    kind="bank",
                    detail=(f"bank up to {p:.3g} deg from t = {t[i]:.3f} s to {t[j]:.3f} s "
                            f"(warn above {bank_warn_deg:g} deg)"),
                )
                for i, j, p in zip(a, b, peak)
            ]
    out.sort(key=lambda w: (w.t_s, w.kind, w.detail))
    return tuple(out)


# --------------------------------------------------------------------------- a whole run


def _ref_tol(r: NDArray) -> float:
    """A reference change smaller than this is float noise, not a command."""
    return 1e-9 * max(1.0, float(np.max(np.abs(r))))


def _change_indices(r: NDArray) -> NDArray:
    """Indices of the samples where the reference differs from the one before."""
    return _above_steps(r, _ref_tol(r))


@kernel
def _above_steps(r: NDArray, tol: float) -> NDArray:
    """Indices i >= 1 where ``|r[i] - r[i - 1]| > tol``, in one pass."""
    out = np.empty(max(r.shape[0] - 1, 0), dtype=np.int64)
    m = 0
    for i in range(1, r.shape[0]):
        if abs(r[i] - r[i - 1]) > tol:
            out[m] = i
            m += 1
    return out[:m].copy()


def _field(frames: Mapping[str, ArrayLike], name: str, n: int | None) -> NDArray:
    if name not in frames:
        raise LogError(
            f"frames have no field {name!r}; found {sorted(frames)}"
        )
    a = np.asarray(frames[name], dtype=float)
    if a.ndim != 1 or (n is not None and a.size != n):
        raise LogError(
            f"field {name!r} must be 1-D with {n} samples like t_s; found shape {a.shape}"
        )
    return a


def _reference_changes(r: NDArray) -> tuple[NDArray, NDArray]:
    """First and last sample index of each change of a reference.

    Consecutive changed samples are one change (a ramp, from its first changed sample until
    it stops changing); a step is a change whose first and last index are equal.
    """
    c = _change_indices(r)
    if c.size == 0:
        return c, c
    brk = np.flatnonzero(np.diff(c) > 1)
    return c[np.r_[0, brk + 1]], c[np.r_[brk, c.size - 1]]


def _window_step(
    t: NDArray,
    y: NDArray,
    r: NDArray,
    *,
    k: int,
    k_end: int,
    ramp: bool,
    settling_band: float,
    final_window_s: float,
    basis: StepBasis,
) -> SignalMetrics:
    """Step metrics of ``y`` on the samples ``k .. k_end - 1``, the reference changing at ``k``.

    ``y0 = y[k - 1]`` and ``y_target = r[k_end - 1]``. A ramp's IAE and ITAE are of the
    tracking error ``r(t) - y`` (for a step the two are the same). A window of one sample or
    a zero change cannot be measured: NaN, but still the integrals.
    """
    t_step = float(t[k])
    y0 = float(y[k - 1])
    y_target = float(r[k_end - 1])
    iae, itae = _abs_error_integrals(t[k:k_end] - t_step, r[k:k_end] - y[k:k_end])
    unmeasurable = SignalMetrics(stepped=True, t_step_s=t_step, iae=iae, itae=itae)
    if k_end - k < 2:
        return unmeasurable
    if basis is StepBasis.FINAL:
        end = _final_mean(t[k:k_end], y[k:k_end], t_from_s=t_step, window_s=final_window_s)
    else:
        end = y_target
    if end == y0:
        return unmeasurable
    # From k - 1: y_before is given, so the samples before it change nothing.
    s = step_metrics(
        t[k - 1 : k_end],
        y[k - 1 : k_end],
        t_step_s=t_step,
        y_target=y_target,
        y_before=y0,
        settling_band=settling_band,
        final_window_s=final_window_s,
        basis=basis,
    )
    if not ramp:
        iae, itae = s.iae, s.itae
    return SignalMetrics(
        stepped=True,
        t_step_s=t_step,
        rise_time_s=s.rise_time_s,
        settling_time_s=s.settling_time_s,
        overshoot_pct=s.overshoot_pct,
        peak_time_s=s.peak_time_s,
        steady_state_error=s.steady_state_error,
        iae=iae,
        itae=itae,
    )


def _segments(t: NDArray, data: Mapping[str, tuple[NDArray, NDArray]],
              changes: Mapping[str, tuple[NDArray, NDArray]], window_end, *,
              settling_band: float, final_window_s: float, basis: StepBasis
              ) -> list[SegmentMetrics]:
    """`run_metrics`' segments: every change of every tracked reference, measured up to
    ``window_end(k)``, with the other signals' largest deviation beside it, in time order."""
    segments: list[SegmentMetrics] = []
    for name, (y, r) in data.items():
        for k, last in zip(*changes[name]):
            k, last = int(k), int(last)
            k_end = window_end(k)
            m = _window_step(t, y, r, k=k, k_end=k_end, ramp=last > k,
                             settling_band=settling_band, final_window_s=final_window_s,
                             basis=basis)
            held = {
                other: float(np.max(np.abs(yo[k:k_end] - ro[k:k_end])))
                for other, (yo, ro) in data.items() if other != name
            }
            segments.append(SegmentMetrics(
                signal=name, t_s=float(t[k]), t_end_s=float(t[k_end - 1]),
                change=float(r[last] - r[k - 1]), metrics=m, held_max_abs_deviation=held,
            ))
    order = list(data)
    segments.sort(key=lambda g: (g.t_s, order.index(g.signal)))
    return segments


def run_metrics(
    frames: Mapping[str, ArrayLike],
    *,
    signals: Mapping[str, str] | None = None,
    commands: Mapping[str, tuple[float, float]] | None = None,
    settling_band: float = 0.02,
    final_window_s: float = 2.0,
    basis: StepBasis = StepBasis.TARGET,
) -> RunMetrics:
    """Metrics of a logged run: each tracked signal against its reference, effort per command.

    **Segments** (issue 12). Each change of a tracked reference is one segment: a step, or a
    ramp from its first changed sample until it stops changing. A segment is measured from
    its start up to the start of the next segment of *any* tracked signal, or to the end of
    the record, with ``y0`` the signal on the sample before it and ``y_target`` the
    reference on the last sample of the window (``_window_step``); the other signals'
    largest deviation from their references over the same window is recorded beside it.

    **Whole-run figures.** A signal whose reference changes is *stepped*; its figures are
    those of its first segment, so the step ends at the next change of either signal
    (before issue 12 it ran to the next change of its own reference: an airspeed step at
    40 s polluted the settling of an altitude step at 5 s). If that leaves less than
    ``final_window_s``, the first step cannot be read alone and the pre-issue-12 reading
    stands: up to the signal's own next change if that is at least ``final_window_s``
    later, else (a fast schedule) over the whole record with ``y_target`` the last
    reference value and IAE, ITAE of the tracking error ``r(t) - y``.

    A signal whose reference is constant is *held*: it is measured with ``hold_metrics``
    from the first step of any tracked signal (or the start), against its reference value.

    Parameters
    ----------
    frames : Mapping[str, (n,) array_like]
        Logged fields by name, with ``"t_s"`` and, for each tracked signal and command,
        its field. With ``"nz_g"`` and ``"hdot_fps"`` present, the handling figures are
        measured too (``handling_metrics``, which also reads ``"q_rad_s"``, ``"elevator"``
        and ``"throttle"``).
    signals : Mapping[str, str], optional
        ``{signal field: reference field}``; default
        ``{"h_ft": "h_ref_ft", "vt_fps": "vt_ref_fps"}``.
    commands : Mapping[str, (float, float)], optional
        ``{command field: (u_min, u_max)}`` for effort metrics; default none. The trim
        value is the first sample.
    settling_band, final_window_s, basis
        As in ``step_metrics``.

    Returns
    -------
    RunMetrics
    """
    if signals is None:
        signals = {"h_ft": "h_ref_ft", "vt_fps": "vt_ref_fps"}
    t = _field(frames, "t_s", None)
    n = t.size
    data = {
        name: (_field(frames, name, n), _field(frames, ref, n)) for name, ref in signals.items()
    }

    changes = {name: _reference_changes(r) for name, (_, r) in data.items()}
    # Every segment start of any signal, sorted: a window ends at the next one.
    bounds = np.unique(np.concatenate([first for first, _ in changes.values()] + [[n]]))

    def window_end(k: int) -> int:
        return int(bounds[np.searchsorted(bounds, k, side="right")])

    segments = _segments(t, data, changes, window_end, settling_band=settling_band,
                         final_window_s=final_window_s, basis=basis)

    first_steps = [t[first[0]] for first, _ in changes.values() if first.size]
    t_event = min(first_steps) if first_steps else None

    out: dict[str, SignalMetrics] = {}
    for name, (y, r) in data.items():
        first, last = changes[name]
        if first.size == 0:
            h = hold_metrics(
                t, y, reference=float(r[0]), t_from_s=t_event, final_window_s=final_window_s
            )
            out[name] = SignalMetrics(
                stepped=False,
                t_step_s=h.t_from_s,
                steady_state_error=h.steady_state_error,
                iae=h.iae,
                itae=h.itae,
                max_abs_deviation=h.max_abs_deviation,
            )
            continue
        k = int(first[0])
        ramp = int(last[0]) > k
        k_end = window_end(k)
        if not t[k_end - 1] - t[k] < final_window_s:
            # The first segment's window: its figures, measured once (by _segments).
            out[name] = next(g.metrics for g in segments if g.signal == name)
            continue
        # Too short to read alone: the pre-issue-12 reading (see the docstring).
        c = _change_indices(r)
        k_end = int(c[1]) if c.size > 1 else n
        if t[k_end - 1] - t[k] < final_window_s:
            k_end, ramp = n, True
        out[name] = _window_step(t, y, r, k=k, k_end=k_end, ramp=ramp,
                                 settling_band=settling_band, final_window_s=final_window_s,
                                 basis=basis)

    effort = {
        name: effort_metrics(t, _field(frames, name, n), u_min=lim[0], u_max=lim[1])
        for name, lim in (commands or {}).items()
    }
    # Logs from before nz_g and hdot_fps were logged still replay, without handling figures.
    handling = (
        handling_metrics(frames) if "nz_g" in frames and "hdot_fps" in frames else None
    )
    return RunMetrics(signals=out, effort=effort, segments=tuple(segments), handling=handling)


# --------------------------------------------------------------------------- tables

_UNITS = {"ft": "ft", "fps": "ft/s", "rad": "rad", "deg": "deg", "rad_s": "rad/s", "s": "s"}

# (key, label, unit template): "{u}" is the signal's unit, "{up}" the same bracketed if
# it is a quotient.
_SIGNAL_ROWS: tuple[tuple[str, str, str], ...] = (
    ("rise_time_s", "rise time", "s"),
    ("settling_time_s", "settling time", "s"),
    ("overshoot_pct", "overshoot", "%"),
    ("peak_time_s", "peak time", "s"),
    ("steady_state_error", "steady-state error", "{u}"),
    ("iae", "IAE", "{up}*s"),
    ("itae", "ITAE", "{up}*s^2"),
    ("max_abs_deviation", "max |deviation|", "{u}"),
)
_HANDLING_ROWS: tuple[tuple[str, str, str], ...] = (
    ("nz_max_g", "max nz", "g"),
    ("nz_min_g", "min nz", "g"),
    ("dnz_max_g", "max |nz - 1|", "g"),
    ("q_max_deg_s", "max |q|", "deg/s"),
    ("hdot_max_fpm", "max |hdot|", "ft/min"),
    ("elevator_rate_max_per_s", "max |d elevator/dt|", "1/s"),
    ("throttle_rate_max_per_s", "max |d throttle/dt|", "1/s"),
)
_EFFORT_ROWS: tuple[tuple[str, str, str], ...] = (
    ("total_variation", "total variation", "-"),
    ("rms_deviation", "RMS from trim", "-"),
    ("saturation_time_s", "time saturated", "s"),
)


def _unit_of(name: str) -> str:
    """The unit from a field name's suffix (``h_ft`` -> ft, ``q_rad_s`` -> rad/s)."""
    for suffix in sorted(_UNITS, key=len, reverse=True):
        if name.endswith("_" + suffix):
            return _UNITS[suffix]
    return "-"


def _fmt(v: float | None) -> str:
    if v is None or not math.isfinite(v):
        return "-"
    return f"{v:.4g}"


def format_metrics_table(
    runs: RunMetrics | Mapping[str, RunMetrics],
    *,
    width: int = 11,
) -> str:
    """Render metrics as a fixed-width text table: one row per (block, metric), a column per run.

    The blocks: each tracked signal's whole-run figures, each command's effort, the
    handling figures (when a run has them) and then one block per reference segment,
    named ``"<signal> @ <t> s"``, with the change, its step metrics and the other signals'
    largest deviation from their references over the segment.

    Parameters
    ----------
    runs : RunMetrics or Mapping[str, RunMetrics]
        One run (one value column headed "value") or several, ``{label: metrics}``, side by
        side as in the paper's controller comparison (section 5.3).
    width : int
        Width of each value column, characters.

    Returns
    -------
    str
        Lines of equal width; units in brackets after each metric; NaN and +/-inf shown as
        "-". Signals, commands and segments appear in the order of the first run, with
        those only some runs have appended; a run without one shows "-" in its rows.
    """
    if isinstance(runs, RunMetrics):
        runs = {"value": runs}
    if not runs:
        raise ConfigError("format_metrics_table needs at least one run; found none")
    labels = list(runs)
    signal_names: list[str] = []
    effort_names: list[str] = []
    segment_keys: list[tuple[str, float]] = []
    for m in runs.values():
        signal_names += [s for s in m.signals if s not in signal_names]
        effort_names += [c for c in m.effort if c not in effort_names]
        segment_keys += [
            (g.signal, g.t_s) for g in m.segments if (g.signal, g.t_s) not in segment_keys
        ]
    # Runs of one scenario have the same segments; others are matched by signal and time.
    segments = [{(g.signal, g.t_s): g for g in m.segments} for m in runs.values()]

    rows: list[tuple[str, str, list[str]]] = []

    def block(name: str, specs, get) -> None:
        """One row per (key, label, unit) spec; get(run index, key) -> float or None."""
        for i, (key, label, unit) in enumerate(specs):
            vals = [_fmt(get(j, key)) for j in range(len(labels))]
            rows.append((name if i == 0 else "", f"{label} [{unit}]", vals))

    def units(name: str) -> dict[str, str]:
        u = _unit_of(name)
        return {"u": u, "up": f"({u})" if "/" in u else u}  # (ft/s)*s, not ft/s*s

    ms = list(runs.values())
    for s in signal_names:
        specs = [(k, lbl, unit.format(**units(s))) for k, lbl, unit in _SIGNAL_ROWS]
        block(s, specs,
              lambda j, k, s=s: getattr(ms[j].signals[s], k) if s in ms[j].signals else None)
    for c in effort_names:
        block(c, _EFFORT_ROWS,
              lambda j, k, c=c: getattr(ms[j].effort[c], k) if c in ms[j].effort else None)
    if any(m.handling is not None for m in ms):
        block("handling", _HANDLING_ROWS,
              lambda j, k: getattr(ms[j].handling, k) if ms[j].handling is not None else None)
    for key in segment_keys:
        sig, t_s = key
        held: list[str] = []
        for seg in segments:
            if key in seg:
                held += [h for h in seg[key].held_max_abs_deviation if h not in held]
        uu = units(sig)
        specs = [("change", "change", uu["u"])] + [
            (k, lbl, unit.format(**uu)) for k, lbl, unit in _SIGNAL_ROWS
            if k != "max_abs_deviation"
        ] + [(h, f"max |{h} - ref|", _unit_of(h)) for h in held]

        def get(j: int, k: str, key=key, held=held) -> float | None:
            g = segments[j].get(key)
            if g is None:
                return None
            if k == "change":
                return g.change
            if k in held:
                return g.held_max_abs_deviation.get(k)
            return getattr(g.metrics, k)

        block(f"{sig} @ {t_s:g} s", specs, get)

    return _render_table(rows, labels, width)


def _render_table(rows: list[tuple[str, str, list[str]]], labels: list[str], width: int) -> str:
    """`format_metrics_table`'s rows under a header, columns as wide as their widest cell."""
    w_name = max([len("signal")] + [len(r[0]) for r in rows])
    w_metric = max([len("metric")] + [len(r[1]) for r in rows])
    w_val = max([width] + [len(lbl) for lbl in labels])
    header = f"{'signal':<{w_name}}  {'metric':<{w_metric}}" + "".join(
        f"  {lbl:>{w_val}}" for lbl in labels
    )
    lines = [header, "-" * len(header)]
    for name, metric, vals in rows:
        lines.append(
            f"{name:<{w_name}}  {metric:<{w_metric}}" + "".join(f"  {v:>{w_val}}" for v in vals)
        )
    return "\n".join(lines)


def format_flight_lines(
    envelope: FlownEnvelope | None,
    warnings: tuple[FlightWarning, ...] | list[FlightWarning] = (),
    *,
    lateral_mode: str = "hold",
) -> list[str]:
    """The lines `run` and `replay` print under the run's header: the envelope as flown and
    the warnings, so that a flight that left the envelope says so before any metric."""
    lines = []
    if envelope is not None:
        e = envelope
        lines.append(f"  envelope as flown: bank {_fmt(e.bank_max_deg)} deg max, nz "
                     f"{_fmt(e.nz_min_g)} to {_fmt(e.nz_max_g)} g, alpha {_fmt(e.alpha_max_deg)} deg "
                     f"max, {_fmt(e.vc_min_kts)} to {_fmt(e.vc_max_kts)} KCAS; lateral {lateral_mode}")
    for w in warnings:
        lines.append(f"  warning at {w.t_s:.2f} s: {w.kind}: {w.detail}")
    return lines


def protection_warnings(frames: Mapping[str, ArrayLike], *, warn_s: float,
                        speed_mode: float = 5.0) -> tuple[FlightWarning, ...]:
    """A "power" warning for each stretch longer than ``warn_s`` in which the shaping layer's
    speed protection held the vertical speed back (``mode`` = SPEED): the climb or descent
    the scenario asked for cannot be flown at a protected airspeed, for lack of power (or
    of drag). Detail: how long, the vertical speed flown and how far from the target it ended."""
    if "mode" not in frames:
        return ()
    t = np.asarray(frames["t_s"], dtype=float)
    m = np.asarray(frames["mode"], dtype=float) == speed_mode
    if not m.any():
        return ()
    starts, last = _stretches(m, t)
    ends = last + 1
    out = []
    h = np.asarray(frames["h_ft"], dtype=float)
    href = np.asarray(frames["h_ref_ft"], dtype=float)
    hd = np.asarray(frames["hdot_fps"], dtype=float)
    for a, b in zip(starts, ends):
        t_end = t[b] if b < t.size else t[-1] + (t[-1] - t[-2] if t.size > 1 else 0.0)
        if t_end - t[a] <= warn_s:
            continue
        k = b - 1
        out.append(FlightWarning(
            t_s=float(t[a] + warn_s), kind="power",
            detail=(f"the speed protection held the vertical speed back for {t_end - t[a]:.1f} s "
                    f"(mean {60 * np.mean(hd[a:b]):.0f} ft/min); {abs(href[k] - h[k]):.0f} ft from "
                    f"the target at {t[k]:.1f} s")))
    return tuple(out)
