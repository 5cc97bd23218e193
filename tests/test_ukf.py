"""Tests of autopilot.estimation.ukf: Table 1, against filterpy and the formulas."""

import copy
import pickle

import control
import numpy as np
import pytest
import scipy.signal
from filterpy.kalman import MerweScaledSigmaPoints
from filterpy.kalman import UnscentedKalmanFilter as FilterpyUKF
from hypothesis import given, settings
from hypothesis import strategies as st

from autopilot.bench import benchmark_frame_us
from autopilot.errors import EstimatorError
from autopilot.estimation.sensors import (
    SensorModel,
    ideal_measurement,
    measurement_jacobian,
)
from autopilot.estimation.ukf import (
    UnscentedKalmanFilter,
    discretise_zoh,
    sigma_deviations,
    sigma_lambda,
    sigma_points,
    sigma_weights,
    unscented_transform,
)
from tests.plants import light_aircraft

DT = 1.0 / 120.0
SIGMA = {"q_rad_s": 0.005, "theta_rad": 0.005, "vt_fps": 1.0, "h_ft": 3.0}
Q = np.diag([0.05, 0.05, 0.002, 1e-4, 0.02]) ** 2
R = np.diag([0.005, 0.005, 1.0, 3.0]) ** 2
P0 = np.diag([1.0, 1.0, 1e-4, 1e-4, 9.0])


F, G, X_TRIM, U_TRIM = light_aircraft()
X0 = X_TRIM + [2.0, -1.0, 0.0, 0.01, 10.0]
SCALE = np.array([170.0, 170.0, 1.0, 1.0, 5000.0])   # magnitude of each state, for tolerances


def assert_states_close(a, b, tol):
    """States agree within tol of each state's magnitude SCALE."""
    np.testing.assert_allclose(np.asarray(a) / SCALE, np.asarray(b) / SCALE, rtol=0, atol=tol)


def make_ukf(**kwargs):
    base = dict(dt_s=DT, x_trim=X_TRIM, u_trim=U_TRIM, P0=P0, Q=Q, R=R, x0=X0)
    return UnscentedKalmanFilter(F, G, **{**base, **kwargs})


def recorded_flight(seed, frames):
    """A seeded flight of the linear plant with process noise: inputs, truths, measurements."""
    rng = np.random.default_rng(seed)
    Ad, Bd = discretise_zoh(F, G, DT)
    sensors = SensorModel(sigma=SIGMA, rng=rng, dt_s=DT)
    Lq = np.linalg.cholesky(Q)
    x = X_TRIM.copy()
    us, xs, zs = [], [], []
    for k in range(frames):
        u = U_TRIM + [0.02 * np.sin(0.7 * k * DT), 0.05 * np.sin(0.3 * k * DT)]
        x = X_TRIM + Ad @ (x - X_TRIM) + Bd @ (u - U_TRIM) + Lq @ rng.standard_normal(5)
        us.append(u)
        xs.append(x)
        zs.append(sensors.measure(x))
    return np.array(us), np.array(xs), np.array(zs)


# --- Table 1: weights and sigma points -----------------------------------------------------

@pytest.mark.parametrize("n", [1, 2, 5, 9])
@pytest.mark.parametrize("alpha", [1e-4, 1e-3, 0.1, 0.5, 1.0])
def test_weights_are_table_1s_formulas(n, alpha):
    lam = alpha**2 * (n + 0.0) - n
    Wm, Wc = sigma_weights(n, alpha=alpha)
    assert sigma_lambda(n, alpha=alpha) == pytest.approx(lam, rel=1e-15, abs=1e-15)
    np.testing.assert_allclose(Wm[0], lam / (n + lam), rtol=1e-12)
    np.testing.assert_allclose(Wc[0], lam / (n + lam) + 1 - alpha**2 + 2.0, rtol=1e-12)
    np.testing.assert_allclose(Wm[1:], 1.0 / (2 * (n + lam)), rtol=1e-12)
    np.testing.assert_allclose(Wc[1:], 1.0 / (2 * (n + lam)), rtol=1e-12)
    # The weights sum to 1 up to the rounding of their magnitudes (1e7 at alpha = 1e-4).
    assert abs(Wm.sum() - 1.0) < 1e-14 * np.abs(Wm).sum()
    points = MerweScaledSigmaPoints(n, alpha=alpha, beta=2.0, kappa=0.0)
    np.testing.assert_allclose(Wm, points.Wm, rtol=1e-12)
    np.testing.assert_allclose(Wc, points.Wc, rtol=1e-12)


@pytest.mark.parametrize("n", [1, 3, 5, 8])
@pytest.mark.parametrize("alpha", [1e-3, 0.3, 1.0])
def test_sigma_points_match_filterpy_and_the_lower_cholesky_columns(n, alpha):
    rng = np.random.default_rng(n)
    A = rng.normal(size=(n, n))
    P = A @ A.T + n * np.eye(n)
    x = rng.normal(size=n) * 10
    X = sigma_points(x, P, alpha=alpha)
    points = MerweScaledSigmaPoints(n, alpha=alpha, beta=2.0, kappa=0.0)
    np.testing.assert_allclose(X, points.sigma_points(x, P), rtol=1e-12, atol=1e-12)
    lam = alpha**2 * n - n
    L = np.linalg.cholesky((n + lam) * P)
    np.testing.assert_allclose(X[1:n + 1], x + L.T, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(X[n + 1:], x - L.T, rtol=1e-12, atol=1e-12)


def test_sigma_points_match_the_moments_and_table_1s_division_would_not():
    n, alpha = 5, 0.5
    rng = np.random.default_rng(0)
    A = rng.normal(size=(n, n))
    P = A @ A.T + np.eye(n)
    x = rng.normal(size=n)
    Wm, Wc = sigma_weights(n, alpha=alpha)
    mean, cov = unscented_transform(sigma_points(x, P, alpha=alpha), Wm, Wc)
    np.testing.assert_allclose(mean, x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(cov, P, rtol=1e-12, atol=1e-12)
    # Table 1 as printed divides the columns by 2 (n + lambda): the spread is then wrong.
    lam = sigma_lambda(n, alpha=alpha)
    D = sigma_deviations(P, alpha=alpha) / (2 * (n + lam))
    _, cov_typo = unscented_transform(x + D, Wm, Wc)
    assert not np.allclose(cov_typo, P, rtol=0.1)


def test_unscented_transform_of_a_linear_map_is_exact():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(5, 5))
    P = A @ A.T + np.eye(5)
    M = rng.normal(size=(3, 5))
    Wm, Wc = sigma_weights(5, alpha=1e-2)
    noise = np.diag([1.0, 2.0, 3.0])
    mean, cov = unscented_transform(sigma_deviations(P, alpha=1e-2) @ M.T, Wm, Wc, noise)
    np.testing.assert_allclose(mean, 0.0, atol=1e-9)
    np.testing.assert_allclose(cov, M @ P @ M.T + noise, rtol=1e-9)


def test_zero_order_hold_matches_scipy():
    Ad, Bd = discretise_zoh(F, G, DT)
    Ad_s, Bd_s, *_ = scipy.signal.cont2discrete((F, G, np.eye(5), np.zeros((5, 2))), DT,
                                                method="zoh")
    np.testing.assert_allclose(Ad, Ad_s, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Bd, Bd_s, rtol=1e-12, atol=1e-15)


def test_default_sensors_make_the_linearised_pair_observable_at_trim():
    f = make_ukf()
    H = measurement_jacobian(X_TRIM)
    assert np.linalg.matrix_rank(control.obsv(f.Ad, H)) == 5
    assert np.linalg.matrix_rank(control.obsv(F, H)) == 5
    # The gyro and attitude alone cannot see the airspeed or the altitude.
    H_attitude = measurement_jacobian(X_TRIM, ("q_rad_s", "theta_rad"))
    assert np.linalg.matrix_rank(control.obsv(f.Ad, H_attitude)) < 5


# --- The filter against filterpy and the reference -----------------------------------------

@pytest.mark.parametrize("alpha", [1.0, 0.5, 0.2])
def test_filter_matches_filterpy_on_a_recorded_flight(alpha):
    us, _, zs = recorded_flight(seed=3, frames=600)
    ours = make_ukf(alpha=alpha)
    Ad, Bd = ours.Ad, ours.Bd

    def fx(x, dt, u):
        return X_TRIM + Ad @ (x - X_TRIM) + Bd @ (u - U_TRIM)

    points = MerweScaledSigmaPoints(5, alpha=alpha, beta=2.0, kappa=0.0)
    theirs = FilterpyUKF(5, 4, DT, lambda x: ideal_measurement(x), fx, points)
    theirs.x, theirs.P, theirs.Q, theirs.R = X0.copy(), P0.copy(), Q.copy(), R.copy()
    for u, z in zip(us, zs):
        ours.step(z, u)
        theirs.predict(u=u)
        theirs.update(z)
        # 1e-9 of each state's magnitude, and of P's and K's largest entries.
        assert_states_close(ours.x, theirs.x, 1e-9)
        np.testing.assert_allclose(ours.P, theirs.P, rtol=0, atol=1e-9 * np.abs(theirs.P).max())
        np.testing.assert_allclose(ours.K, theirs.K, rtol=0, atol=1e-9 * np.abs(theirs.K).max())


@pytest.mark.parametrize("alpha", [1.0, 0.3, 1e-4])
def test_compiled_step_is_its_plain_python_source_bit_for_bit(alpha):
    us, _, zs = recorded_flight(seed=4, frames=150)
    fast, ref = make_ukf(alpha=alpha), make_ukf(alpha=alpha, compiled=False)
    for u, z in zip(us, zs):
        assert np.array_equal(fast.step(z, u), ref.step(z, u))
    assert np.array_equal(fast._state, ref._state) and fast.frame == ref.frame == 150


@pytest.mark.parametrize("alpha", [1.0, 0.3, 1e-4])
def test_compiled_step_matches_the_numpy_formulation(alpha):
    us, _, zs = recorded_flight(seed=4, frames=400)
    fast, ref = make_ukf(alpha=alpha), make_ukf(alpha=alpha)
    for u, z in zip(us, zs):
        ref.predict(u)
        ref.update(z)
        # 1e-12 of each state's magnitude (ft/s, rad/s, rad, ft) and of P's largest entry.
        assert_states_close(fast.step(z, u), ref.x, 1e-12)
        np.testing.assert_allclose(fast.P, ref.P, rtol=0, atol=1e-12 * np.abs(ref.P).max())
    np.testing.assert_allclose(fast.K, ref.K, rtol=1e-12, atol=1e-12 * np.abs(ref.K).max())
    np.testing.assert_allclose(fast.S, ref.S, rtol=1e-12)
    np.testing.assert_allclose(fast.innovation, ref.innovation, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fast.innovation, zs[-1] - fast.z_pred, rtol=1e-12)
    assert fast.frame == ref.frame == 400


def test_status_codes_are_named_with_one_message_each():
    from autopilot.estimation import kernels

    assert [int(s) for s in kernels.Status] == list(range(6)) and kernels.OK == kernels.Status.OK
    assert set(kernels.STATUS_MESSAGES) == set(kernels.Status) - {kernels.Status.OK}


def test_filter_is_consistent_on_the_linear_plant():
    """The normalised estimation error squared averages n = 5 when Q and R are the truth."""
    us, xs, zs = recorded_flight(seed=5, frames=6000)
    f = make_ukf(x0=X_TRIM)
    nees = []
    for k, (u, z) in enumerate(zip(us, zs)):
        e = f.step(z, u) - xs[k]
        if k >= 600:
            nees.append(e @ np.linalg.solve(f.P, e))
    # 5400 correlated samples of a chi-square(5): the mean is 5 within a few per cent.
    assert 4.5 < np.mean(nees) < 5.5
    rms = np.sqrt(np.mean((np.array(zs[600:]) - ideal_measurement(xs[600:])) ** 2, axis=0))
    est = []
    f2 = make_ukf(x0=X_TRIM)
    for k, (u, z) in enumerate(zip(us, zs)):
        est.append(ideal_measurement(f2.step(z, u)) - ideal_measurement(xs[k]))
    rms_est = np.sqrt(np.mean(np.array(est[600:]) ** 2, axis=0))
    # The filter removes most of the sensor noise on every channel.
    assert np.all(rms_est < 0.6 * rms)


def test_step_returns_a_fresh_estimate_each_frame():
    us, _, zs = recorded_flight(seed=6, frames=3)
    f = make_ukf()
    x1 = f.step(zs[0], us[0])
    kept = x1.copy()
    x2 = f.step(zs[1], us[1])
    assert x2 is f.x and x1 is not x2
    np.testing.assert_array_equal(x1, kept)


def test_deepcopy_and_pickle_give_independent_filters_that_continue_identically():
    us, _, zs = recorded_flight(seed=7, frames=20)
    f = make_ukf()
    for u, z in zip(us[:10], zs[:10]):
        f.step(z, u)
    for g in (copy.deepcopy(f), pickle.loads(pickle.dumps(f))):
        assert not np.shares_memory(g.P, f.P)
        h = copy.deepcopy(f)
        for u, z in zip(us[10:], zs[10:]):
            np.testing.assert_array_equal(g.step(z, u), h.step(z, u))
        np.testing.assert_array_equal(g.P, h.P)


def test_retuning_q_and_r_reaches_the_kernel():
    us, _, zs = recorded_flight(seed=8, frames=50)
    a, b = make_ukf(), make_ukf(compiled=False)
    for f in (a, b):
        f.Q = 4 * Q
        f.R = 9 * R
    for u, z in zip(us, zs):
        assert np.array_equal(a.step(z, u), b.step(z, u))
    assert np.array_equal(a.S, b.S)
    c = make_ukf()
    for u, z in zip(us, zs):
        c.step(z, u)
    assert not np.array_equal(a.S, c.S)


def test_benchmark_reports_microseconds_and_leaves_the_filter_alone():
    f = make_ukf()
    P = f.P.copy()
    us_per_frame = benchmark_frame_us(f, frames=50, repeats=2)
    assert isinstance(us_per_frame, float) and us_per_frame > 0
    assert f.frame == 0
    np.testing.assert_array_equal(f.P, P)


@settings(max_examples=25, deadline=None)
@given(alpha=st.floats(1e-4, 1.0), seed=st.integers(0, 2**32 - 1),
       outlier=st.floats(1.0, 1e4), compiled=st.booleans())
def test_covariance_stays_symmetric_positive_definite(alpha, seed, outlier, compiled):
    rng = np.random.default_rng(seed)
    f = make_ukf(alpha=alpha, compiled=compiled)
    z0 = ideal_measurement(X_TRIM)
    for k in range(60):
        z = z0 + rng.normal(size=4) * np.sqrt(np.diag(R)) * (outlier if k % 17 == 3 else 1.0)
        f.step(z, U_TRIM + rng.normal(size=2) * 0.05)
        np.testing.assert_array_equal(f.P, f.P.T)
        assert np.linalg.eigvalsh(f.P).min() > 0
        assert np.all(np.isfinite(f.x))


# --- Bad inputs ----------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, message", [
    ({"P0": -np.eye(5)}, r"P0 must be positive definite; its smallest eigenvalue is -1"),
    ({"Q": np.diag([1.0, 1.0, 1.0, 1.0, 0.0])},
     r"Q must be positive definite; its smallest eigenvalue is 0"),
    ({"R": np.diag([1.0, -1.0, 1.0, 1.0])}, r"R must be positive definite"),
    ({"R": np.eye(3)}, r"Incompatible dimensions of R; expected \(4, 4\) but found \(3, 3\)"),
    ({"Q": np.triu(np.ones((5, 5))) + 5 * np.eye(5)}, r"Q must be symmetric"),
    ({"x0": np.zeros(4)}, r"Incompatible dimensions of x0; expected \(5,\) but found \(4,\)"),
    ({"x_trim": [np.nan, 0, 0, 0, 0]}, r"x_trim must be finite"),
    ({"alpha": 2.0}, r"alpha must be within \[0.0001, 1\] \(Table 1\); got 2\.0"),
    ({"alpha": 0.0}, r"alpha must be within \[0.0001, 1\]"),
    ({"dt_s": -0.01}, r"dt_s must be a finite number > 0; got -0\.01"),
])
def test_bad_construction_is_an_estimator_error(kwargs, message):
    with pytest.raises(EstimatorError, match=message):
        make_ukf(**kwargs)


def test_bad_model_shapes_are_named():
    with pytest.raises(EstimatorError,
                       match=r"Incompatible dimensions of F; expected \(5, 5\) but found "
                             r"\(4, 4\)"):
        UnscentedKalmanFilter(np.eye(4), G, dt_s=DT, x_trim=X_TRIM, u_trim=U_TRIM, P0=P0,
                              Q=Q, R=R)
    with pytest.raises(EstimatorError,
                       match=r"Incompatible dimensions of G; expected \(5, 2\) but found \(5,\)"):
        UnscentedKalmanFilter(F, np.ones(5), dt_s=DT, x_trim=X_TRIM, u_trim=U_TRIM, P0=P0,
                              Q=Q, R=R)


@pytest.mark.parametrize("compiled", [True, False])
def test_bad_frame_inputs_raise_and_leave_the_state_alone(compiled):
    f = make_ukf(compiled=compiled)
    z = ideal_measurement(X0)
    f.step(z, U_TRIM)
    x, P = f.x.copy(), f.P.copy()
    with pytest.raises(EstimatorError,
                       match=r"measurement z must be finite; got z=\[.*nan.*\] at frame 2"):
        f.step(np.array([z[0], np.nan, z[2], z[3]]), U_TRIM)
    with pytest.raises(EstimatorError, match=r"input u must be finite; got u=\[inf, 0\.6\]"):
        f.step(z, [np.inf, 0.6])
    with pytest.raises(EstimatorError,
                       match=r"Incompatible dimensions of z; expected \(4,\) but found \(3,\)"):
        f.step(z[:3], U_TRIM)
    with pytest.raises(EstimatorError,
                       match=r"Incompatible dimensions of u; expected \(2,\) but found \(1,\)"):
        f.step(z, [0.1])
    np.testing.assert_array_equal(f.x, x)
    np.testing.assert_array_equal(f.P, P)
    assert f.frame == 1


@pytest.mark.parametrize("compiled", [True, False])
def test_a_failed_cholesky_raises_instead_of_producing_nan(compiled):
    f = make_ukf(compiled=compiled)
    z = ideal_measurement(X0)
    # Divergence, simulated by writing an indefinite P past the setter's check.
    f._P[:] = np.diag([1.0, -1.0, 1.0, 1.0, 1.0])
    with pytest.raises(EstimatorError,
                       match=r"P is not positive definite at frame 1 \(Cholesky of "
                             r"\(n \+ lambda\) P failed\)"):
        f.step(z, U_TRIM)
    assert np.all(np.isfinite(f.x))
    g = make_ukf(compiled=compiled)
    g._R[:] = -np.eye(4) * 1e3
    with pytest.raises(EstimatorError,
                       match=r"innovation covariance S is not positive definite at frame 1"):
        g.step(z, U_TRIM)
    with pytest.raises(EstimatorError, match=r"P must be positive definite"):
        f.P = -np.eye(5)


def test_the_numpy_formulation_raises_the_kernels_messages():
    f = make_ukf()
    z = ideal_measurement(X0)
    with pytest.raises(EstimatorError, match=r"input u must be finite; got u=\[inf, 0\.6\]"):
        f.predict([np.inf, 0.6])
    with pytest.raises(EstimatorError,
                       match=r"measurement z must be finite; got z=\[.*nan.*\] at frame 1"):
        f.update(np.array([z[0], np.nan, z[2], z[3]]))
    f._P[:] = np.diag([1.0, -1.0, 1.0, 1.0, 1.0])
    with pytest.raises(EstimatorError, match=r"P is not positive definite at frame 1"):
        f.predict(U_TRIM)
