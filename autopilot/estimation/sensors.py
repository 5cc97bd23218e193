"""Noisy longitudinal sensors: the measurement model z = h(x) + v of eq. 9.

The state is x = [u_fps, w_fps, q_rad_s, theta_rad, h_ft] (body-axis velocities, pitch rate,
pitch angle, altitude; the paper's eq. 7 has four states, we add altitude as the fifth). Each
sensor channel is one function of x:

============  ==========================  =================================================
channel       sensor                      what it measures of x = [u, w, q, theta, h]
============  ==========================  =================================================
q_rad_s       pitch-rate gyro             q, directly
theta_rad     attitude (AHRS)             theta, directly
vt_fps        pitot, true airspeed        sqrt(u^2 + w^2): mostly u (d vt / d u = cos alpha)
h_ft          barometric altimeter        h, directly
alpha_rad     angle-of-attack vane        atan2(w, u): mostly w (optional, not default)
============  ==========================  =================================================

The default set is the first four; w is then seen only through the dynamics (the altitude
rate and the airspeed), which is enough for observability at trim (tests/test_ukf.py).

Noise is Gaussian, drawn in blocks of frames from a ``numpy.random.Generator`` passed in, so
a run is reproducible from its seed and the per-frame cost is a row lookup. The draws do not
depend on the block size (a Generator fills arrays sequentially), so the same seed gives the
same measurements whatever ``block_frames`` is. A noise step (``NoiseStep``) multiplies every
channel's standard deviation by a factor from a given time on, to test the adaptive filter
when the noise statistics change mid-run.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from autopilot.errors import ConfigError, EstimatorError
from autopilot.estimation import kernels

__all__ = [
    "STATE_NAMES",
    "SENSOR_CHANNELS",
    "DEFAULT_CHANNELS",
    "NoiseStep",
    "SensorModel",
    "channel_codes",
    "ideal_measurement",
    "measurement_deviation",
    "measurement_jacobian",
]

STATE_NAMES: tuple[str, ...] = ("u_fps", "w_fps", "q_rad_s", "theta_rad", "h_ft")
"""Names (with units) of the five states, in order."""

SENSOR_CHANNELS: tuple[str, ...] = ("q_rad_s", "theta_rad", "vt_fps", "h_ft", "alpha_rad")
"""Every channel a sensor can measure; the code of a channel is its index here."""

DEFAULT_CHANNELS: tuple[str, ...] = ("q_rad_s", "theta_rad", "vt_fps", "h_ft")
"""The default sensor set: gyro, attitude, pitot airspeed, baro altitude."""

_Q, _THETA, _VT, _H, _ALPHA = (kernels.Q_RATE, kernels.THETA, kernels.VT, kernels.H,
                               kernels.ALPHA)


def channel_codes(channels: Sequence[str]) -> np.ndarray:
    """Integer codes of the named channels, as the compiled kernels take them.

    Parameters
    ----------
    channels : sequence of str
        Channel names, each one of ``SENSOR_CHANNELS``, no repeats.

    Returns
    -------
    codes : (m,) int64 ndarray
        Index of each channel in ``SENSOR_CHANNELS``.
    """
    names = tuple(channels)
    if not names:
        raise ConfigError("sensor channels must not be empty; expected some of "
                          f"{SENSOR_CHANNELS}")
    for name in names:
        if name not in SENSOR_CHANNELS:
            raise ConfigError(f"unknown sensor channel {name!r}; expected one of "
                              f"{SENSOR_CHANNELS}")
    if len(set(names)) != len(names):
        raise ConfigError(f"sensor channels {names} repeat a channel; expected each once")
    return np.array([SENSOR_CHANNELS.index(name) for name in names], dtype=np.int64)


def ideal_measurement(x: np.ndarray, channels: Sequence[str] = DEFAULT_CHANNELS
                      ) -> np.ndarray:
    """Noise-free sensor outputs h(x) (eq. 9): `kernels.h_channel`, the filters' own h.

    Parameters
    ----------
    x : (5,) or (N, 5) array_like
        State(s) [u_fps, w_fps, q_rad_s, theta_rad, h_ft].
    channels : sequence of str
        Channels to measure, from ``SENSOR_CHANNELS``.

    Returns
    -------
    z : (m,) or (N, m) ndarray
        One column per channel, in the order of ``channels``.
    """
    codes = channel_codes(channels)
    X = np.asarray(x, dtype=np.float64)
    if X.shape[-1:] != (5,):
        raise EstimatorError(f"Incompatible dimensions of x; expected (..., 5) but found "
                             f"{X.shape}")
    rows = np.ascontiguousarray(X.reshape(-1, 5))
    Z = np.empty((rows.shape[0], codes.shape[0]))
    kernels.h_rows(rows, codes, Z)
    return Z.reshape(X.shape[:-1] + (codes.shape[0],))


def measurement_deviation(x: np.ndarray, D: np.ndarray,
                          channels: Sequence[str] = DEFAULT_CHANNELS) -> np.ndarray:
    """h(x + d) - h(x) for each row d of D, computed without cancellation.

    The filters transform sigma-point deviations rather than absolute sigma points, so that
    the rounding of a large state (h near 5000 ft) never enters the spread; this is the
    measurement half of that (the linear channels pass d through exactly); it is the
    filters' own `kernels.h_dev_into`.

    Parameters
    ----------
    x : (5,) array_like
        Point of expansion (the predicted state).
    D : (N, 5) array_like
        Deviations from x (the sigma-point deviations).
    channels : sequence of str
        Channels to measure, from ``SENSOR_CHANNELS``.

    Returns
    -------
    dZ : (N, m) ndarray
    """
    codes = channel_codes(channels)
    x = np.ascontiguousarray(x, dtype=np.float64)
    D = np.ascontiguousarray(np.atleast_2d(np.asarray(D, dtype=np.float64)))
    if x.shape != (5,) or D.shape[-1] != 5:
        raise EstimatorError(f"Incompatible dimensions of x, D; expected (5,), (N, 5) but "
                             f"found {x.shape}, {D.shape}")
    dZ = np.empty((D.shape[0], codes.shape[0]))
    kernels.h_dev_rows(x, D, codes, dZ)
    return dZ


def measurement_jacobian(x: np.ndarray, channels: Sequence[str] = DEFAULT_CHANNELS
                         ) -> np.ndarray:
    """Jacobian dh/dx at x: the H of eq. 9 for the linearised pair (observability).

    Parameters
    ----------
    x : (5,) array_like
        State at which to linearise, usually the trim state.
    channels : sequence of str
        Channels to measure, from ``SENSOR_CHANNELS``.

    Returns
    -------
    H : (m, 5) ndarray
    """
    codes = channel_codes(channels)
    u, w = float(x[0]), float(x[1])
    vt2 = u * u + w * w
    vt = math.sqrt(vt2)
    H = np.zeros((codes.shape[0], 5))
    for j, c in enumerate(codes):
        if c == _Q:
            H[j, 2] = 1.0
        elif c == _THETA:
            H[j, 3] = 1.0
        elif c == _VT:
            H[j, 0], H[j, 1] = u / vt, w / vt
        elif c == _H:
            H[j, 4] = 1.0
        else:
            H[j, 0], H[j, 1] = -w / vt2, u / vt2
    return H


@dataclass(frozen=True)
class NoiseStep:
    """From ``time_s`` on, every channel's noise standard deviation is ``scale`` times nominal.

    ``scale = 2`` doubles the standard deviation (the variance grows four times). Biases are
    not scaled. Of several steps, the latest one whose time has come applies; a step at
    ``time_s = inf`` never comes (a scenario's "no change").
    """

    time_s: float
    scale: float


class SensorModel:
    """Gaussian sensors with per-channel standard deviation and bias, seeded, block-drawn.

    Parameters
    ----------
    sigma : mapping of str to float
        Noise standard deviation of every channel in ``channels`` (units of the channel
        name), >= 0.
    rng : numpy.random.Generator
        The only source of randomness; the model draws from it in blocks.
    dt_s : float
        Frame period; frame k is at time k * dt_s, used by ``noise_steps``.
    bias : mapping of str to float, optional
        Constant bias per channel (missing channels: 0).
    channels : sequence of str
        Which sensors, from ``SENSOR_CHANNELS``; default ``DEFAULT_CHANNELS``.
    noise_steps : sequence of NoiseStep
        Noise-level changes during the run.
    block_frames : int
        Frames of noise drawn at a time.

    Attributes
    ----------
    channels : tuple of str
    sigma : (m,) ndarray
        Nominal standard deviations.
    bias : (m,) ndarray
    R : (m, m) ndarray
        Nominal measurement covariance diag(sigma^2), the R a filter would be given.
    frame : int
        Frames measured so far.
    """

    def __init__(self, *, sigma: Mapping[str, float], rng: np.random.Generator, dt_s: float,
                 bias: Mapping[str, float] | None = None,
                 channels: Sequence[str] = DEFAULT_CHANNELS,
                 noise_steps: Sequence[NoiseStep] = (), block_frames: int = 1024) -> None:
        self._codes = channel_codes(channels)
        self.channels = tuple(channels)
        if not isinstance(rng, np.random.Generator):
            raise ConfigError(f"rng must be a numpy.random.Generator; got {type(rng).__name__}")
        if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0):
            raise ConfigError(f"dt_s must be a finite number > 0; got {dt_s!r}")
        if not (isinstance(block_frames, int) and block_frames >= 1):
            raise ConfigError(f"block_frames must be an int >= 1; got {block_frames!r}")
        self.sigma = _per_channel("sigma", sigma, self.channels, required=True, lo=0.0)
        self.bias = _per_channel("bias", bias or {}, self.channels, required=False, lo=None)
        self.R = np.diag(self.sigma**2)
        steps = []
        for step in noise_steps:
            if not isinstance(step, NoiseStep):
                raise ConfigError(f"noise_steps items must be NoiseStep; got {step!r}")
            if not (step.time_s >= 0):  # also refuses NaN; inf means never
                raise ConfigError(f"NoiseStep.time_s must be >= 0 (inf: never); got "
                                  f"{step.time_s!r}")
            if not (math.isfinite(step.scale) and step.scale >= 0):
                raise ConfigError(f"NoiseStep.scale must be finite and >= 0; got "
                                  f"{step.scale!r}")
            if math.isinf(step.time_s):
                continue
            # First frame at or after the step time; the 1e-9 absorbs k * dt_s rounding.
            steps.append((math.ceil(step.time_s / dt_s - 1e-9), float(step.scale)))
        self._steps = sorted(steps)
        self.dt_s = float(dt_s)
        self.noise_steps = tuple(noise_steps)
        self._rng = rng
        self._block_frames = block_frames
        self._m = len(self.channels)
        self.frame = 0
        self._block = np.empty((0, self._m))
        self._row = 0

    def noise_scale(self, frame: int) -> float:
        """Standard-deviation scale that applies at a frame index (1 before any step)."""
        scale = 1.0
        for first_frame, step_scale in self._steps:
            if frame >= first_frame:
                scale = step_scale
        return scale

    def _noise(self, k0: int, n: int) -> np.ndarray:
        """Noise and bias of frames k0 .. k0 + n - 1, (n, m): the next n rows of the stream."""
        block = self._rng.standard_normal((n, self._m))
        scale = np.ones(n)
        frames = np.arange(k0, k0 + n)
        for first_frame, step_scale in self._steps:
            scale[frames >= first_frame] = step_scale
        block *= scale[:, None] * self.sigma[None, :]
        block += self.bias[None, :]
        return block

    def _refill(self) -> None:
        # A fresh block each time (never overwritten), so the rows handed out stay valid.
        self._block = self._noise(self.frame, self._block_frames)
        self._row = 0

    def noise_rows(self, n: int) -> np.ndarray:
        """The noise and bias of the next n frames at once, (n, m): what n calls of `measure`
        would add to h(truth) (a Generator fills arrays sequentially, so the values do not
        depend on how the frames are grouped). For a model not yet measured from; the
        compiled closed loop (autopilot/frame.py) adds h(truth) itself."""
        if self.frame or self._row != self._block.shape[0]:
            raise EstimatorError("noise_rows: the sensor model has already measured; "
                                 "expected a fresh model")
        rows = self._noise(0, n)
        self.frame = n
        return rows

    def measure(self, truth: np.ndarray) -> np.ndarray:
        """One frame of sensor outputs z = h(truth) + bias + noise (eq. 9).

        Parameters
        ----------
        truth : (5,) float64 ndarray
            True state [u_fps, w_fps, q_rad_s, theta_rad, h_ft].

        Returns
        -------
        z : (m,) ndarray
            A fresh vector (a row of a block that is never reused), in ``channels`` order.
        """
        x = np.asarray(truth, dtype=np.float64)
        if x.shape != (5,):
            raise EstimatorError(f"Incompatible dimensions of truth; expected (5,) but found "
                                 f"{x.shape}")
        if self._row == self._block.shape[0]:
            self._refill()
        z = self._block[self._row]
        self._row += 1
        self.frame += 1
        kernels.add_h(x, self._codes, z)
        return z


def _per_channel(name: str, values: Mapping[str, float], channels: tuple[str, ...], *,
                 required: bool, lo: float | None) -> np.ndarray:
    """Check a per-channel mapping and return it as an array in channel order."""
    if not isinstance(values, Mapping):
        raise ConfigError(f"{name} must be a mapping of channel name to float; got "
                          f"{type(values).__name__}")
    extra = sorted(set(values) - set(channels))
    if extra:
        raise ConfigError(f"{name} names channel(s) {extra} not measured; expected keys "
                          f"among {channels}")
    out = np.zeros(len(channels))
    for j, channel in enumerate(channels):
        if channel not in values:
            if required:
                raise ConfigError(f"{name} is missing channel {channel!r}; expected a value "
                                  f"for each of {channels}")
            continue
        value = values[channel]
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) \
            and math.isfinite(value)
        if not ok or (lo is not None and value < lo):
            bound = f" >= {lo}" if lo is not None else ""
            raise ConfigError(f"{name}[{channel!r}] must be a finite number{bound}; got "
                              f"{value!r}")
        out[j] = float(value)
    return out
