"""Tests of autopilot.estimation.sensors: the measurement model and the seeded noisy sensors."""

import math

import numpy as np
import pytest

from autopilot.errors import ConfigError, EstimatorError
from autopilot.estimation.sensors import (
    DEFAULT_CHANNELS,
    SENSOR_CHANNELS,
    NoiseStep,
    SensorModel,
    ideal_measurement,
    measurement_deviation,
    measurement_jacobian,
)

DT = 1.0 / 120.0
SIGMA = {"q_rad_s": 0.005, "theta_rad": 0.004, "vt_fps": 1.0, "h_ft": 3.0}
X_TRIM = np.array([169.97, 3.4, 0.0, 0.02, 5000.0])


def random_states(rng, N):
    """States around a light aircraft's trim: u, w in ft/s, q in rad/s, theta in rad, h in ft."""
    return X_TRIM + rng.normal(size=(N, 5)) * [10.0, 5.0, 0.1, 0.05, 200.0]


def test_ideal_measurement_is_each_sensors_formula():
    x = np.array([160.0, 12.0, 0.03, 0.07, 4321.0])
    z = ideal_measurement(x, SENSOR_CHANNELS)
    expected = [0.03, 0.07, math.hypot(160.0, 12.0), 4321.0, math.atan(12.0 / 160.0)]
    np.testing.assert_allclose(z, expected, rtol=1e-15)
    # The default set is gyro, attitude, pitot, baro in that order.
    np.testing.assert_allclose(ideal_measurement(x), expected[:4], rtol=1e-15)
    assert DEFAULT_CHANNELS == ("q_rad_s", "theta_rad", "vt_fps", "h_ft")


def test_jacobian_matches_central_differences():
    rng = np.random.default_rng(1)
    for x in random_states(rng, 5):
        H = measurement_jacobian(x, SENSOR_CHANNELS)
        steps = np.array([1e-3, 1e-3, 1e-6, 1e-6, 1e-2])
        H_fd = np.empty_like(H)
        for i, h in enumerate(steps):
            e = np.zeros(5)
            e[i] = h
            H_fd[:, i] = (ideal_measurement(x + e, SENSOR_CHANNELS)
                          - ideal_measurement(x - e, SENSOR_CHANNELS)) / (2 * h)
        np.testing.assert_allclose(H, H_fd, rtol=1e-6, atol=1e-9)


def test_deviation_equals_the_difference_without_its_cancellation():
    rng = np.random.default_rng(2)
    x = random_states(rng, 1)[0]
    D = rng.normal(size=(11, 5)) * [1.0, 1.0, 0.01, 0.01, 3.0]
    dZ = measurement_deviation(x, D, SENSOR_CHANNELS)
    plain = ideal_measurement(x + D, SENSOR_CHANNELS) - ideal_measurement(x, SENSOR_CHANNELS)
    np.testing.assert_allclose(dZ, plain, rtol=1e-9, atol=1e-12)
    # The linear channels pass the deviation through exactly (no rounding of h = 5000 ft).
    np.testing.assert_array_equal(dZ[:, [0, 1, 3]], D[:, [2, 3, 4]])
    # Tiny deviations (alpha = 1e-4 sigma points) keep their relative accuracy.
    tiny = D * 1e-9
    dZ_tiny = measurement_deviation(x, tiny, SENSOR_CHANNELS)
    H = measurement_jacobian(x, SENSOR_CHANNELS)
    np.testing.assert_allclose(dZ_tiny, tiny @ H.T, rtol=1e-6)


def test_measure_is_truth_plus_bias_plus_sigma_times_the_generators_normals():
    bias = {"theta_rad": 0.01, "h_ft": -20.0}
    sensors = SensorModel(sigma=SIGMA, bias=bias, rng=np.random.default_rng(7), dt_s=DT)
    oracle = np.random.default_rng(7).standard_normal((2048, 4))
    sigma = np.array([SIGMA[c] for c in DEFAULT_CHANNELS])
    b = np.array([0.0, 0.01, 0.0, -20.0])
    X = random_states(np.random.default_rng(3), 1500)
    Z = np.array([sensors.measure(x) for x in X])
    expected = ideal_measurement(X) + b + sigma * oracle[:1500]
    np.testing.assert_allclose(Z, expected, rtol=1e-14, atol=1e-12)
    assert sensors.frame == 1500
    np.testing.assert_allclose(sensors.R, np.diag(sigma**2), rtol=1e-15)


def test_same_seed_same_measurements_whatever_the_block_size():
    X = random_states(np.random.default_rng(4), 300)
    runs = []
    for block_frames in (1, 7, 1024):
        sensors = SensorModel(sigma=SIGMA, rng=np.random.default_rng(11), dt_s=DT,
                              block_frames=block_frames)
        runs.append(np.array([sensors.measure(x) for x in X]))
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(runs[0], runs[2])
    other = SensorModel(sigma=SIGMA, rng=np.random.default_rng(12), dt_s=DT)
    assert not np.allclose(runs[0], [other.measure(x) for x in X])


def test_returned_vectors_are_never_overwritten():
    sensors = SensorModel(sigma=SIGMA, rng=np.random.default_rng(5), dt_s=DT, block_frames=4)
    first = [sensors.measure(X_TRIM) for _ in range(6)]
    kept = [z.copy() for z in first]
    for _ in range(20):  # several block refills
        sensors.measure(X_TRIM)
    for z, z0 in zip(first, kept):
        np.testing.assert_array_equal(z, z0)


def test_noise_step_scales_the_standard_deviation_from_its_frame_on():
    step = NoiseStep(time_s=0.5, scale=2.0)   # frame 60 at 120 Hz
    sensors = SensorModel(sigma=SIGMA, rng=np.random.default_rng(8), dt_s=DT,
                          noise_steps=[step], block_frames=50)
    oracle = np.random.default_rng(8).standard_normal((150, 4))
    sigma = np.array([SIGMA[c] for c in DEFAULT_CHANNELS])
    Z = np.array([sensors.measure(X_TRIM) for _ in range(150)])
    scale = np.where(np.arange(150) >= 60, 2.0, 1.0)[:, None]
    expected = ideal_measurement(X_TRIM) + scale * sigma * oracle
    np.testing.assert_allclose(Z, expected, rtol=1e-14, atol=1e-12)
    assert sensors.noise_scale(59) == 1.0 and sensors.noise_scale(60) == 2.0
    never = SensorModel(sigma=SIGMA, rng=np.random.default_rng(8), dt_s=DT,
                        noise_steps=[NoiseStep(time_s=math.inf, scale=5.0)])
    Z_never = np.array([never.measure(X_TRIM) for _ in range(150)])
    np.testing.assert_allclose(Z_never, ideal_measurement(X_TRIM) + sigma * oracle,
                               rtol=1e-14, atol=1e-12)


def test_noise_statistics_match_sigma_and_bias():
    bias = {"vt_fps": 0.5}
    sensors = SensorModel(sigma=SIGMA, bias=bias, rng=np.random.default_rng(9), dt_s=DT,
                          noise_steps=[NoiseStep(time_s=100.0, scale=3.0)])
    Z = np.array([sensors.measure(X_TRIM) for _ in range(24000)]) - ideal_measurement(X_TRIM)
    sigma = np.array([SIGMA[c] for c in DEFAULT_CHANNELS])
    before, after = Z[:12000], Z[12000:]
    # 12000 samples: the standard deviation's relative error is about 0.65 %, the mean's
    # about 0.9 % of sigma; 4 % and 4 % sigma are far outside chance.
    np.testing.assert_allclose(before.std(axis=0), sigma, rtol=0.04)
    np.testing.assert_allclose(after.std(axis=0), 3.0 * sigma, rtol=0.04)
    np.testing.assert_allclose(before.mean(axis=0) / sigma, [0, 0, 0.5, 0] / sigma, atol=0.04)


def test_alpha_vane_channel_is_optional():
    channels = ("q_rad_s", "alpha_rad")
    sensors = SensorModel(sigma={"q_rad_s": 0.0, "alpha_rad": 0.0}, channels=channels,
                          rng=np.random.default_rng(0), dt_s=DT)
    z = sensors.measure(X_TRIM)
    np.testing.assert_allclose(z, [0.0, math.atan2(3.4, 169.97)], rtol=1e-15)


@pytest.mark.parametrize("kwargs, message", [
    ({"channels": ("q_rad_s", "gps_ft")}, r"unknown sensor channel 'gps_ft'; expected one of"),
    ({"channels": ()}, r"sensor channels must not be empty"),
    ({"channels": ("h_ft", "h_ft")}, r"repeat a channel"),
    ({"sigma": {"q_rad_s": 0.1}}, r"sigma is missing channel 'theta_rad'"),
    ({"sigma": dict(SIGMA, h_ft=-1.0)}, r"sigma\['h_ft'\] must be a finite number >= 0\.0; "
                                        r"got -1\.0"),
    ({"sigma": dict(SIGMA, alpha_rad=0.1)}, r"sigma names channel\(s\) \['alpha_rad'\] not "
                                            r"measured"),
    ({"bias": {"vt_fps": math.nan}}, r"bias\['vt_fps'\] must be a finite number; got nan"),
    ({"rng": 3}, r"rng must be a numpy.random.Generator; got int"),
    ({"dt_s": 0.0}, r"dt_s must be a finite number > 0; got 0\.0"),
    ({"noise_steps": [NoiseStep(time_s=math.nan, scale=2.0)]},
     r"NoiseStep.time_s must be >= 0 \(inf: never\); got nan"),
    ({"noise_steps": [NoiseStep(time_s=1.0, scale=-2.0)]},
     r"NoiseStep.scale must be finite and >= 0; got -2\.0"),
    ({"noise_steps": [(1.0, 2.0)]}, r"noise_steps items must be NoiseStep"),
    ({"block_frames": 0}, r"block_frames must be an int >= 1; got 0"),
])
def test_bad_configuration_is_a_config_error(kwargs, message):
    base = {"sigma": SIGMA, "rng": np.random.default_rng(0), "dt_s": DT}
    with pytest.raises(ConfigError, match=message):
        SensorModel(**{**base, **kwargs})


def test_truth_of_the_wrong_shape_is_an_estimator_error():
    sensors = SensorModel(sigma=SIGMA, rng=np.random.default_rng(0), dt_s=DT)
    with pytest.raises(EstimatorError,
                       match=r"Incompatible dimensions of truth; expected \(5,\) but found "
                             r"\(4,\)"):
        sensors.measure(np.zeros(4))
    assert sensors.frame == 0


def test_measurement_kernels_are_their_plain_python_source_bit_for_bit():
    from autopilot.estimation import kernels
    from autopilot.estimation.sensors import channel_codes

    rng = np.random.default_rng(12)
    X = X_TRIM + rng.normal(0.0, 1.0, (500, 5)) * np.array([20.0, 5.0, 0.1, 0.1, 300.0])
    codes = channel_codes(SENSOR_CHANNELS)
    for kernel, args in ((kernels.h_rows, (X,)), (kernels.h_dev_rows, (X[0], X - X[0]))):
        a, b = np.empty((500, 5)), np.empty((500, 5))
        kernel(*args, codes, a)
        kernels.reference(kernel)(*args, codes, b)
        assert np.array_equal(a, b)
    z, w = np.zeros(5), np.zeros(5)
    kernels.add_h(X[3], codes, z)
    kernels.reference(kernels.add_h)(X[3], codes, w)
    assert np.array_equal(z, w) and np.array_equal(z, ideal_measurement(X[3], SENSOR_CHANNELS))
