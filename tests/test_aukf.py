"""Tests of autopilot.estimation.aukf: the bounded fuzzy-adaptive UKF of Table 2."""

import copy
import math

import numpy as np
import pytest
import skfuzzy
from filterpy.kalman import MerweScaledSigmaPoints
from filterpy.kalman import UnscentedKalmanFilter as FilterpyUKF
from hypothesis import given, settings
from hypothesis import strategies as st

from autopilot.errors import EstimatorError
from autopilot.estimation import kernels
from autopilot.estimation.aukf import (
    MU_SETS,
    RULES_FADING,
    RULES_R,
    XI_SETS,
    AdaptationConfig,
    AdaptiveUnscentedKalmanFilter,
    fuzzy_adaptation,
    trapezoid,
)
from autopilot.estimation.sensors import NoiseStep, SensorModel, ideal_measurement
from autopilot.estimation.ukf import UnscentedKalmanFilter, discretise_zoh
from tests.plants import light_aircraft

DT = 1.0 / 120.0
SIGMA = {"q_rad_s": 0.005, "theta_rad": 0.005, "vt_fps": 1.0, "h_ft": 3.0}
Q = np.diag([0.05, 0.05, 0.002, 1e-4, 0.02]) ** 2
P0 = np.diag([1.0, 1.0, 1e-4, 1e-4, 9.0])
SCALE = np.array([170.0, 170.0, 1.0, 1.0, 5000.0])   # magnitude of each state, for tolerances
ERROR_SCALE = np.array([1.0, 1.0, 0.01, 0.01, 3.0])  # typical estimate errors, to pool them


F, G, X_TRIM, U_TRIM = light_aircraft()
R = np.diag([SIGMA[c] for c in ("q_rad_s", "theta_rad", "vt_fps", "h_ft")]) ** 2


def filter_kwargs(**kwargs):
    return {**dict(dt_s=DT, x_trim=X_TRIM, u_trim=U_TRIM, P0=P0, Q=Q, R=R), **kwargs}


def flight(seed, frames, noise_steps=()):
    """A seeded flight of the linear plant with process noise: inputs, truths, measurements."""
    rng = np.random.default_rng(seed)
    Ad, Bd = discretise_zoh(F, G, DT)
    sensors = SensorModel(sigma=SIGMA, rng=rng, dt_s=DT, noise_steps=noise_steps)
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


def pooled_rms(errors):
    """RMS of the estimate errors, each state divided by its typical error."""
    return float(np.sqrt(np.mean((errors / ERROR_SCALE) ** 2)))


# --- The fuzzy system ----------------------------------------------------------------------

def test_trapezoids_match_scikit_fuzzy():
    grid = np.linspace(0.0, 6.0, 1201)
    for sets in (MU_SETS, XI_SETS):
        for abcd in sets:
            # scikit-fuzzy wants finite corners: put the shoulders' ends beyond the grid.
            finite = np.clip(abcd, -10.0, 10.0)
            expected = skfuzzy.trapmf(grid, finite)
            ours = np.array([trapezoid(x, abcd) for x in grid])
            np.testing.assert_allclose(ours, expected, rtol=0, atol=1e-12)
        # The sets of each input sum to 1 everywhere, so some rule always fires.
        total = sum(skfuzzy.trapmf(grid, np.clip(abcd, -10.0, 10.0)) for abcd in sets)
        np.testing.assert_allclose(total, 1.0, rtol=0, atol=1e-12)


@pytest.mark.parametrize("mu, xi, expected", [
    (1.0, 1.0, (0.0, 0.0)),     # consistent: change nothing
    (0.5, 5.0, (1.0, 0.0)),     # noisier sensors, no bias: raise R at the full rate
    (0.5, 0.2, (-1.0, 0.0)),    # quieter sensors: lower R
    (5.0, 5.0, (0.0, 1.0)),     # biased innovation: fade the memory, leave R alone
    (3.0, 1.0, (0.0, 0.625)),   # half M, half B: f = (0.25 + 1) / 2
    (1.0, 1.25, (0.25, 0.0)),   # half Z, half H: d = (0 + 0.5) / 2
])
def test_fuzzy_rules_at_known_points(mu, xi, expected):
    np.testing.assert_allclose(fuzzy_adaptation(mu, xi), expected, rtol=0, atol=1e-12)


@given(mu=st.floats(0.0, 1e6), xi=st.floats(0.0, 1e6))
def test_fuzzy_outputs_are_bounded(mu, xi):
    d, f = fuzzy_adaptation(mu, xi)
    assert np.min(RULES_R) <= d <= np.max(RULES_R) and -1.0 <= d <= 1.0
    assert np.min(RULES_FADING) <= f <= np.max(RULES_FADING) and 0.0 <= f <= 1.0


# --- Adaptation off, and compiled against the reference -------------------------------------

def test_with_adaptation_off_it_is_the_ukf_and_matches_filterpy():
    us, _, zs = flight(seed=1, frames=500, noise_steps=[NoiseStep(time_s=1.0, scale=3.0)])
    off = AdaptiveUnscentedKalmanFilter(F, G, **filter_kwargs(), adaptive=False)
    ukf = UnscentedKalmanFilter(F, G, **filter_kwargs())
    Ad, Bd = ukf.Ad, ukf.Bd
    theirs = FilterpyUKF(5, 4, DT, lambda x: ideal_measurement(x),
                         lambda x, dt, u: X_TRIM + Ad @ (x - X_TRIM) + Bd @ (u - U_TRIM),
                         MerweScaledSigmaPoints(5, alpha=1.0, beta=2.0, kappa=0.0))
    theirs.x, theirs.P, theirs.Q, theirs.R = X_TRIM.copy(), P0.copy(), Q.copy(), R.copy()
    for u, z in zip(us, zs):
        np.testing.assert_array_equal(off.step(z, u), ukf.step(z, u))
        theirs.predict(u=u)
        theirs.update(z)
        # 1e-9 of each state's magnitude and of P's largest entry.
        np.testing.assert_allclose(off.x / SCALE, theirs.x / SCALE, rtol=0, atol=1e-9)
        np.testing.assert_allclose(off.P, theirs.P, rtol=0, atol=1e-9 * np.abs(theirs.P).max())
    assert off.adaptive_factor == 1.0 and off.fading_factor == 1.0


def test_until_the_window_is_full_it_is_the_ukf():
    us, _, zs = flight(seed=2, frames=30)
    aukf = AdaptiveUnscentedKalmanFilter(
        F, G, **filter_kwargs(), adaptation=AdaptationConfig(window_frames=30))
    ukf = UnscentedKalmanFilter(F, G, **filter_kwargs())
    for u, z in zip(us, zs):
        np.testing.assert_array_equal(aukf.step(z, u), ukf.step(z, u))
    assert aukf.dod_mean != 0.0   # the 30th frame filled the window and adapted


def test_compiled_adaptation_is_its_plain_python_source_bit_for_bit():
    us, _, zs = flight(seed=3, frames=300, noise_steps=[NoiseStep(time_s=1.0, scale=3.0)])
    config = AdaptationConfig(window_frames=30, rate_per_s=2.0, fading_max=1.05)
    fast = AdaptiveUnscentedKalmanFilter(F, G, **filter_kwargs(), adaptation=config)
    ref = AdaptiveUnscentedKalmanFilter(F, G, **filter_kwargs(), adaptation=config,
                                        compiled=False)
    for u, z in zip(us, zs):
        assert np.array_equal(fast.step(z, u), ref.step(z, u))
    assert np.array_equal(fast._memory, ref._memory) and np.array_equal(fast._state, ref._state)
    assert fast.adaptive_factor > 1.5   # the adaptation did act during the comparison


def _dot(a, b, s=0.0, sign=1.0):
    """s + sign * a[k] b[k] for k in order, one rounding a step (what a plain loop does)."""
    for ak, bk in zip(a, b):
        s = s + ak * bk if sign > 0 else s - ak * bk
    return s


def _plain_loops_frame(f, st, z, u):
    """One AUKF frame written as the plain loops over the sigma points: every sum in
    sigma-point order from 0.0, every sigma point multiplied out, the means subtracted
    point by point. The kernels fuse these loops (autopilot.estimation.kernels); a log
    keeps its bits only if the fused sums are these sums. ``st`` holds x, P, the window,
    its head and count, and [s, phi, mu, xi]; it is updated in place."""
    Ad, Bd, x_trim, u_trim, Q, R, Wm, Wc, c2 = (np.array(a) for a in
                                               kernels.model_views(f._model, f._ints))
    params, mf_mu, mf_xi, rules_r, rules_f = kernels.fuzzy_views(f._model, f._ints)
    c2, codes, x, P, memory = c2[0], f.codes, st["x"], st["P"], st["memory"]
    n, m = len(x), len(z)
    N = 2 * n + 1

    def points(P):
        L = np.zeros((n, n))
        assert kernels.chol_lower(c2 * P, L)
        return [np.zeros(n)] + [L[:, j].copy() for j in range(n)] + [-L[:, j] for j in range(n)]

    def spread(w, rows_a, rows_b, start):
        out = np.array(start, dtype=float)
        for r in range(N):
            out = out + (w[r] * rows_a[r])[:, None] * rows_b[r][None, :]
        return out

    def mean(rows):
        out = np.zeros(len(rows[0]))
        for r in range(N):
            out = out + Wm[r] * rows[r]
        return out

    D = points(P)
    fx = np.array([x_trim[i] + _dot(Ad[i], x - x_trim) + _dot(Bd[i], u - u_trim)
                   for i in range(n)])
    DF = [np.array([_dot(Ad[i], d) for i in range(n)]) for d in D]
    mf = mean(DF)
    E = [d - mf for d in DF]
    P_pred = memory[1] * spread(Wc, E, E, np.zeros((n, n))) + Q
    P_pred = 0.5 * (P_pred + P_pred.T)
    x_pred = fx + mf
    D = points(P_pred)
    DZ = []
    for d in D:
        row = np.empty(m)
        kernels.h_dev_into(x_pred, d, codes, row)
        DZ.append(row)
    hx = np.empty(m)
    kernels.h_into(x_pred, codes, hx)
    mz, mx = mean(DZ), mean(D)
    EZ, EX = [dz - mz for dz in DZ], [d - mx for d in D]
    S = spread(Wc, EZ, EZ, memory[0] * R)
    Pxz = spread(Wc, EX, EZ, np.zeros((n, m)))
    Ls = np.zeros((m, m))
    assert kernels.chol_lower(S, Ls)
    K = np.empty((n, m))
    for i in range(n):
        y = np.empty(m)
        for j in range(m):
            y[j] = _dot(Ls[j, :j], y[:j], Pxz[i, j], -1.0) / Ls[j, j]
        for j in range(m - 1, -1, -1):
            K[i, j] = _dot(Ls[j + 1:, j], K[i, j + 1:], y[j], -1.0) / Ls[j, j]
    v = z - (hx + mz)
    x_new = np.array([x_pred[i] + _dot(K[i], v) for i in range(n)])
    KS = np.array([[_dot(K[i], S[:, j]) for j in range(m)] for i in range(n)])
    P_new = np.array([[P_pred[i, j] - _dot(KS[i], K[j]) for j in range(n)] for i in range(n)])
    st["x"], st["P"] = x_new, 0.5 * (P_new + P_new.T)
    # Table 2: whiten, push, and the window's statistics once it is full.
    window, head = st["window"], st["head"]
    for j in range(m):
        window[head, j] = _dot(Ls[j, :j], window[head, :j], v[j], -1.0) / Ls[j, j]
    st["head"], st["count"] = (head + 1) % len(window), min(st["count"] + 1, len(window))
    if st["count"] < len(window):
        return
    Nw = len(window)
    ebar = np.zeros(m)
    for r in range(Nw):
        ebar = ebar + window[r]
    ebar = ebar / Nw
    ss = 0.0
    for r in range(Nw):
        for j in range(m):
            ss += (window[r, j] - ebar[j]) * (window[r, j] - ebar[j])
    xi = ss / (m * (Nw - 1))
    mu = math.sqrt(Nw / m * _dot(ebar, ebar) / max(xi, 1e-12))
    d, fade = kernels.fuzzy_rules(mu, xi, mf_mu, mf_xi, rules_r, rules_f)
    memory[0] = min(max(memory[0] * math.exp(params[0] * d), params[1]), params[2])
    memory[1] = 1.0 + fade * (params[3] - 1.0)
    memory[2], memory[3] = mu, xi


@pytest.mark.parametrize("channels", [("q_rad_s", "theta_rad", "vt_fps", "h_ft"),
                                      ("q_rad_s", "theta_rad", "vt_fps", "h_ft", "alpha_rad"),
                                      ("vt_fps", "h_ft", "theta_rad")])
def test_the_kernels_fused_sums_are_the_plain_loops_bit_for_bit(channels):
    us, xs, _ = flight(seed=5, frames=400)
    rng = np.random.default_rng(8)
    sigma = {**SIGMA, "alpha_rad": 0.002}
    sensors = SensorModel(sigma={c: sigma[c] for c in channels}, rng=rng, dt_s=DT,
                          channels=channels, noise_steps=[NoiseStep(time_s=1.5, scale=3.0)])
    R_c = np.diag([sigma[c] for c in channels]) ** 2
    config = AdaptationConfig(window_frames=40, rate_per_s=2.0, fading_max=1.05)
    f = AdaptiveUnscentedKalmanFilter(F, G, **filter_kwargs(R=R_c, channels=channels),
                                      adaptation=config)
    st = {"x": f.x.copy(), "P": f.P.copy(), "window": np.zeros((40, len(channels))),
          "head": 0, "count": 0, "memory": np.array([1.0, 1.0, 0.0, 1.0])}
    faded = 0
    for u, x in zip(us, xs):
        z = sensors.measure(x)
        got = f.step(z, u)
        _plain_loops_frame(f, st, z, u)
        assert got.tobytes() == st["x"].tobytes() and f.P.tobytes() == st["P"].tobytes()
        memory = np.array([f.adaptive_factor, f.fading_factor, f.dod_mean, f.dod_covariance])
        assert memory.tobytes() == st["memory"].tobytes()
        faded += f.fading_factor > 1.0
    assert f.adaptive_factor > 1.5 and faded > 0   # both factors acted during the comparison


def test_compiled_adaptation_matches_the_numpy_formulation_through_a_noise_change():
    us, _, zs = flight(seed=3, frames=900, noise_steps=[NoiseStep(time_s=2.0, scale=3.0)])
    config = AdaptationConfig(window_frames=60, rate_per_s=2.0, fading_max=1.05)
    fast = AdaptiveUnscentedKalmanFilter(F, G, **filter_kwargs(), adaptation=config)
    ref = AdaptiveUnscentedKalmanFilter(F, G, **filter_kwargs(), adaptation=config)
    factors = []
    for u, z in zip(us, zs):
        ref.predict(u)
        ref.update(z)
        # 1e-12 of each state's magnitude; the factors to 1e-12 relative.
        np.testing.assert_allclose(fast.step(z, u) / SCALE, ref.x / SCALE, rtol=0, atol=1e-12)
        np.testing.assert_allclose(
            [fast.adaptive_factor, fast.fading_factor, fast.dod_mean, fast.dod_covariance],
            [ref.adaptive_factor, ref.fading_factor, ref.dod_mean, ref.dod_covariance],
            rtol=1e-12, atol=1e-12)
        factors.append(fast.adaptive_factor)
    np.testing.assert_allclose(fast.P, ref.P, rtol=0, atol=1e-12 * np.abs(ref.P).max())
    np.testing.assert_allclose(fast.innovation, zs[-1] - fast.z_pred, rtol=1e-12)
    assert max(factors) > 2.0   # the adaptation did act during the comparison


# --- The experiment: the measurement noise doubles mid-run --------------------------

def test_aukf_beats_the_ukf_when_the_measurement_noise_doubles():
    """Sensor noise std x2 (variance x4) at 30 s: the AUKF raises R and its error is lower."""
    k_step, k_settled = int(30 / DT), int(32 / DT)
    ratios_after, ratios_before = [], []
    for seed in (10, 11, 12):
        us, xs, zs = flight(seed, int(60 / DT), noise_steps=[NoiseStep(time_s=30.0, scale=2.0)])
        ukf = UnscentedKalmanFilter(F, G, **filter_kwargs())
        aukf = AdaptiveUnscentedKalmanFilter(F, G, **filter_kwargs())
        e_ukf = np.empty_like(xs)
        e_aukf = np.empty_like(xs)
        factor = np.empty(len(xs))
        for k, (u, z) in enumerate(zip(us, zs)):
            e_ukf[k] = ukf.step(z, u) - xs[k]
            e_aukf[k] = aukf.step(z, u) - xs[k]
            factor[k] = aukf.adaptive_factor
        ratios_after.append(pooled_rms(e_aukf[k_settled:]) / pooled_rms(e_ukf[k_settled:]))
        ratios_before.append(pooled_rms(e_aukf[600:k_step]) / pooled_rms(e_ukf[600:k_step]))
        # R's factor settles near the true variance ratio of 4, and near 1 before the change.
        assert 2.5 < np.median(factor[int(40 / DT):]) < 6.0
        assert 0.7 < np.median(factor[600:k_step]) < 1.3
    # Measured: about 0.89-0.92 after the change and 1.00 before it.
    assert max(ratios_after) < 0.96, ratios_after
    assert max(ratios_before) < 1.01, ratios_before


# --- Bounds and positive definiteness ------------------------------------------------------

@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), scale=st.floats(0.01, 100.0),
       bias=st.floats(-50.0, 50.0), compiled=st.booleans())
def test_factors_stay_within_their_bounds_and_p_stays_positive_definite(seed, scale, bias,
                                                                         compiled):
    # A short window and a fast rate so that the bounds are reached within the example.
    config = AdaptationConfig(window_frames=8, rate_per_s=200.0, r_scale_min=0.5,
                              r_scale_max=3.0, fading_max=1.3)
    f = AdaptiveUnscentedKalmanFilter(F, G, **filter_kwargs(), adaptation=config,
                                      compiled=compiled)
    rng = np.random.default_rng(seed)
    z0 = ideal_measurement(X_TRIM)
    sigma = np.sqrt(np.diag(R))
    for k in range(80):
        z = z0 + sigma * (scale * rng.normal(size=4) + (bias if k > 40 else 0.0))
        f.step(z, U_TRIM)
        assert config.r_scale_min <= f.adaptive_factor <= config.r_scale_max
        assert 1.0 <= f.fading_factor <= config.fading_max
        np.testing.assert_array_equal(f.P, f.P.T)
        assert np.linalg.eigvalsh(f.P).min() > 0


def test_factors_reach_but_never_pass_their_bounds():
    config = AdaptationConfig(window_frames=8, rate_per_s=200.0, r_scale_max=3.0,
                              fading_max=1.3)
    f = AdaptiveUnscentedKalmanFilter(F, G, **filter_kwargs(), adaptation=config)
    rng = np.random.default_rng(0)
    z0 = ideal_measurement(X_TRIM)
    sigma = np.sqrt(np.diag(R))
    for _ in range(100):
        f.step(z0 + 30 * sigma * rng.normal(size=4), U_TRIM)
    assert f.adaptive_factor == 3.0
    g = AdaptiveUnscentedKalmanFilter(F, G, **filter_kwargs(), adaptation=config)
    for _ in range(100):   # a constant 200-sigma offset on every channel: a biased innovation
        g.step(z0 + 200 * sigma, U_TRIM)
    assert 1.0 < g.fading_factor <= 1.3 and g.dod_mean > 3.5


def test_failed_frame_leaves_the_adaptation_memory_alone():
    for compiled in (True, False):
        f = AdaptiveUnscentedKalmanFilter(F, G, **filter_kwargs(), compiled=compiled,
                                          adaptation=AdaptationConfig(window_frames=4))
        z = ideal_measurement(X_TRIM)
        for _ in range(6):
            f.step(z, U_TRIM)
        before = copy.deepcopy(f)
        with pytest.raises(EstimatorError, match=r"measurement z must be finite"):
            f.step([np.nan, 0.0, 170.0, 5000.0], U_TRIM)
        np.testing.assert_array_equal(f._memory, before._memory)
        np.testing.assert_array_equal(f._ring, before._ring)
        np.testing.assert_array_equal(f.step(z, U_TRIM), before.step(z, U_TRIM))


def test_deepcopy_keeps_the_adaptation_running_identically():
    us, _, zs = flight(seed=4, frames=300, noise_steps=[NoiseStep(time_s=1.0, scale=2.0)])
    f = AdaptiveUnscentedKalmanFilter(F, G, **filter_kwargs())
    for u, z in zip(us[:200], zs[:200]):
        f.step(z, u)
    g = copy.deepcopy(f)
    assert not np.shares_memory(g._memory, f._memory)
    for u, z in zip(us[200:], zs[200:]):
        np.testing.assert_array_equal(f.step(z, u), g.step(z, u))
    assert f.adaptive_factor == g.adaptive_factor != 1.0


def test_the_benchs_compiled_probe_flies_the_filters_own_frames():
    """`autopilot bench`'s split of an AUKF frame times `_filter_frames`: it must fly the
    filter's own frames (the estimate, P and the adaptation to the bit), and its predict
    probe must stop each frame before the update, the filter left as it was."""
    from autopilot.bench import _filter_frames, aukf_frame_parts_us

    us, _, zs = flight(seed=5, frames=300, noise_steps=[NoiseStep(time_s=1.0, scale=2.0)])
    u = us[0]
    f = AdaptiveUnscentedKalmanFilter(F, G, **filter_kwargs())
    g = copy.deepcopy(f)
    for z in zs:
        f.step(z, u)
    x, x_new = g._x.copy(), np.empty(5)
    assert _filter_frames(zs, u, x, x_new, g._state, g._model, g._ints, 1) == 0
    np.testing.assert_array_equal(x, f.x)
    np.testing.assert_array_equal(g.P, f.P)
    assert g.adaptive_factor == f.adaptive_factor != 1.0
    P, s = g.P.copy(), g.adaptive_factor
    assert _filter_frames(np.full_like(zs[:10], np.nan), u, x, x_new, g._state, g._model,
                          g._ints, 0) == 10
    np.testing.assert_array_equal(g.P, P)
    np.testing.assert_array_equal(x, f.x)
    before = f._state.copy()
    parts = aukf_frame_parts_us(f, frames=200, repeats=1)
    assert set(parts) == {"frame", "predict", "update", "adaptation"}
    assert parts["frame"] > 0 and parts["predict"] > 0 and g.adaptive_factor == s
    np.testing.assert_array_equal(f._state, before)      # the bench flies copies


@pytest.mark.parametrize("kwargs, message", [
    ({"window_frames": 1}, r"window_frames must be an int >= 2; got 1"),
    ({"rate_per_s": -1.0}, r"rate_per_s must be finite and >= 0; got -1\.0"),
    ({"r_scale_min": 2.0}, r"r_scale bounds must satisfy 0 < min <= 1 <= max < inf; got "
                           r"\[2\.0, 16\.0\]"),
    ({"r_scale_max": 0.5}, r"r_scale bounds must satisfy"),
    ({"fading_max": 0.9}, r"fading_max must be finite and >= 1; got 0\.9"),
])
def test_bad_adaptation_config_is_an_estimator_error(kwargs, message):
    with pytest.raises(EstimatorError, match=message):
        AdaptationConfig(**kwargs)


def test_adaptation_must_be_a_config():
    with pytest.raises(EstimatorError, match=r"adaptation must be an AdaptationConfig; got dict"):
        AdaptiveUnscentedKalmanFilter(F, G, **filter_kwargs(), adaptation={"window_frames": 5})


# --- On JSBSim's c172p: the real aircraft against its own linearisation ---------------------

def _trimmed_c172p():
    import jsbsim

    fdm = jsbsim.FGFDMExec(None)
    fdm.set_debug_level(0)
    assert fdm.load_model("c172p")
    fdm.set_dt(DT)
    fdm["ic/h-sl-ft"] = 5000.0
    fdm["ic/vc-kts"] = 100.0
    fdm["ic/gamma-deg"] = 0.0
    fdm.run_ic()
    fdm["propulsion/set-running"] = -1
    fdm.do_trim(1)
    return fdm


def _c172p_truth(fdm):
    return np.array([fdm["velocities/u-fps"], fdm["velocities/w-fps"],
                     fdm["velocities/q-rad_sec"], fdm["attitude/theta-rad"],
                     fdm["position/h-sl-ft"]])


def _c172p_model(fdm):
    """F, G in x = [u w q theta h], u = [elevator throttle] from JSBSim's FGLinearization.

    JSBSim's states are [Vt Alpha Theta Q Rpm0 ... Alt]: the engine rpm is residualised
    (quasi-steady) and (Vt, alpha) converted to (u, w) = Vt (cos alpha, sin alpha).
    """
    import jsbsim

    lin = jsbsim.FGLinearization(fdm)
    A, B = np.array(lin.system_matrix), np.array(lin.input_matrix)
    names = list(lin.x_names)
    idx = [names.index(s) for s in ("Vt", "Alpha", "Theta", "Q", "Alt")]
    r = names.index("Rpm0")
    inputs = [list(lin.u_names).index(s) for s in ("DeCmd", "ThtlCmd")]
    Ax, Bx = A[np.ix_(idx, idx)], B[np.ix_(idx, inputs)]
    Fo = Ax - np.outer(A[idx, r], A[r, idx]) / A[r, r]
    Go = Bx - np.outer(A[idx, r], B[r, inputs]) / A[r, r]
    vt, alpha = lin.x0[idx[0]], lin.x0[idx[1]]
    T = np.zeros((5, 5))
    T[0, :2] = np.cos(alpha), -vt * np.sin(alpha)
    T[1, :2] = np.sin(alpha), vt * np.cos(alpha)
    T[2, 3] = T[3, 2] = T[4, 4] = 1.0
    return T @ Fo @ np.linalg.inv(T), T @ Go


def test_aukf_beats_the_ukf_on_jsbsim_c172p_when_the_noise_doubles(tmp_path, monkeypatch):
    """JSBSim flies open loop (elevator doublet, throttle steps), the filters fly on its
    linearisation: model mismatch is real. The sensor noise std doubles at 45 s."""
    monkeypatch.chdir(tmp_path)  # JSBSim may write files into the working directory
    fdm = _trimmed_c172p()
    F_c, G_c = _c172p_model(fdm)
    fdm = _trimmed_c172p()   # a fresh, untouched trimmed aircraft to fly
    x_trim = _c172p_truth(fdm)
    u_trim = np.array([fdm["fcs/elevator-cmd-norm"], fdm["fcs/throttle-cmd-norm"]])
    frames, k_step = int(90 / DT), int(45 / DT)
    xs, us = np.empty((frames, 5)), np.empty((frames, 2))
    for k in range(frames):
        t = k * DT
        de = 0.03 * ((5 <= t < 7) - (7 <= t < 9)) + 0.02 * (t >= 40)
        dth = 0.1 * (20 <= t < 50) - 0.1 * (t >= 70)
        us[k] = u_trim + [de, dth]
        fdm["fcs/elevator-cmd-norm"], fdm["fcs/throttle-cmd-norm"] = us[k]
        fdm.run()
        xs[k] = _c172p_truth(fdm)
    assert np.ptp(xs[:, 4]) > 100.0   # it did leave the trim point
    kwargs = dict(dt_s=DT, x_trim=x_trim, u_trim=u_trim, P0=P0, Q=Q, R=R)
    for seed in (20, 21):
        sensors = SensorModel(sigma=SIGMA, rng=np.random.default_rng(seed), dt_s=DT,
                              noise_steps=[NoiseStep(time_s=45.0, scale=2.0)])
        ukf = UnscentedKalmanFilter(F_c, G_c, **kwargs)
        aukf = AdaptiveUnscentedKalmanFilter(F_c, G_c, **kwargs)
        e_ukf, e_aukf = np.empty_like(xs), np.empty_like(xs)
        for k in range(frames):
            # xs[k] is the state after JSBSim's step under us[k]: predict with that input.
            z = sensors.measure(xs[k])
            e_ukf[k] = ukf.step(z, us[k]) - xs[k]
            e_aukf[k] = aukf.step(z, us[k]) - xs[k]
        after = pooled_rms(e_aukf[k_step + 240:]) / pooled_rms(e_ukf[k_step + 240:])
        before = pooled_rms(e_aukf[240:k_step]) / pooled_rms(e_ukf[240:k_step])
        # Measured: about 0.75-0.78 after, 0.996-0.997 before.
        assert after < 0.88, after
        assert before < 1.02, before
        assert 1.0 <= aukf.adaptive_factor <= 16.0
