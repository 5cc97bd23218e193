"""The estimation laws, once each: the sensors' h, Table 1's UKF frame and Table 2's AUKF
adaptation, as numba kernels over packed float64 buffers.

sensors.py, ukf.py and aukf.py validate, own the buffers and present the readable interface;
the arithmetic is here. The plain-Python version is the same source (`reference`, or
``NUMBA_DISABLE_JIT=1``); the tests compare it with the compiled one bit for bit and both with
filterpy and scikit-fuzzy.

Every compiled function that calls another is in this module: numba's disk cache keys a
kernel on its own file only, so a chain split over modules could run a stale callee (numba
issue #1833). Kept together, the cache is always right and needs no workaround.

Three buffers a filter, whichever the filter (built by ukf.py and aukf.py; views cut by
`model_views`, `state_views`, `fuzzy_views`, `memory_views`, `ring_view`, `scratch_view`).
The AUKF's are the UKF's with its adaptation's parts after them, so both frames take the
same arguments (a numba call costs about 120 ns an array argument):

- ``model`` (constant): Ad, Bd, x_trim, u_trim, Q, R, Wm, Wc, c2 = n + lambda (`model_size`
  floats); the AUKF's fuzzy part: eta, r_scale_min, r_scale_max, fading_max, the mu and xi
  sets, the two rule tables;
- ``state``: P, K, S, innovation, z_pred (`state_size` floats); the AUKF's memory: s, phi,
  mu, xi, then the whitened-innovation window; last, a frame's scratch (`work_size` floats,
  preallocated with the filter: a frame allocates nothing);
- ``ints``: n, p, m, then the m channel codes; the AUKF's ring: sets of mu, sets of xi,
  window length, frames in the window, head.
"""

from __future__ import annotations

import math
from enum import IntEnum

import numpy as np
from numpy.lib.stride_tricks import as_strided

from autopilot.kernel_cache import kernel
from autopilot.kernel_reference import reference_of

__all__ = ["Status", "STATUS_MESSAGES", "Q_RATE", "THETA", "VT", "H", "ALPHA",
           "h_into", "add_h", "h_dev_into", "h_rows", "h_dev_rows", "ukf_frame",
           "aukf_frame", "adapt_core", "fuzzy_rules", "trapezoid", "reference"]


class Status(IntEnum):
    """What a UKF frame kernel returns: OK, or what made it stop. A frame that stops leaves
    the estimate, P and the adaptation as they were; one stopped at BAD_S has written the
    innovation covariance S that failed and z_pred, its diagnosis."""

    OK = 0
    BAD_Z = 1
    BAD_U = 2
    BAD_P = 3
    BAD_P_PRED = 4
    BAD_S = 5


#: The message of each failure, formatted with the frame ``k``, ``z``, ``u`` and ``channels``.
STATUS_MESSAGES: dict[Status, str] = {
    Status.BAD_Z: "measurement z must be finite; got z={z} at frame {k} (channels {channels})",
    Status.BAD_U: "input u must be finite; got u={u} at frame {k}",
    Status.BAD_P: ("P is not positive definite at frame {k} (Cholesky of (n + lambda) P "
                   "failed): the filter has diverged"),
    Status.BAD_P_PRED: ("predicted P is not positive definite at frame {k} (Cholesky of "
                        "(n + lambda) P_pred failed): check Q"),
    Status.BAD_S: ("innovation covariance S is not positive definite at frame {k} "
                   "(Cholesky failed): check R"),
}

# The same codes as plain ints, the form a kernel returns.
OK, BAD_Z, BAD_U, BAD_P, BAD_P_PRED, BAD_S = (int(s) for s in Status)

# Channel codes: the index of a channel in sensors.SENSOR_CHANNELS.
Q_RATE, THETA, VT, H, ALPHA = range(5)


@kernel
def h_channel(x, c):
    """One channel of eq. 9's h(x), x = [u w q theta h]."""
    if c == Q_RATE:
        return x[2]
    if c == THETA:
        return x[3]
    if c == VT:
        return math.sqrt(x[0] * x[0] + x[1] * x[1])
    if c == H:
        return x[4]
    return math.atan2(x[1], x[0])


@kernel
def h_into(x, codes, out):
    """Write h(x) for the coded channels into out (eq. 9, nonlinear for vt and alpha)."""
    for j in range(codes.shape[0]):
        out[j] = h_channel(x, codes[j])


@kernel
def add_h(x, codes, z):
    """Add h(x) to z in place: z already holds bias + noise."""
    for j in range(codes.shape[0]):
        z[j] += h_channel(x, codes[j])


@kernel
def h_rows(X, codes, Z):
    """h of every row of X (N, 5) into Z (N, m)."""
    for r in range(X.shape[0]):
        h_into(X[r], codes, Z[r])


@kernel
def h_dev_into(x, d, codes, out):
    """Write h(x + d) - h(x) into out, without the cancellation of the plain difference."""
    for j in range(codes.shape[0]):
        c = codes[j]
        if c == Q_RATE:
            out[j] = d[2]
        elif c == THETA:
            out[j] = d[3]
        elif c == H:
            out[j] = d[4]
        else:
            u, w = x[0], x[1]
            u1, w1 = u + d[0], w + d[1]
            if c == VT:
                # vt1 - vt0 = (vt1^2 - vt0^2) / (vt1 + vt0), with vt1^2 - vt0^2 expanded in d.
                num = d[0] * (2.0 * u + d[0]) + d[1] * (2.0 * w + d[1])
                out[j] = num / (math.sqrt(u1 * u1 + w1 * w1) + math.sqrt(u * u + w * w))
            else:
                # Angle between (u, w) and (u1, w1): atan2 of their cross and dot products.
                out[j] = math.atan2(u * d[1] - w * d[0], u * u1 + w * w1)


@kernel
def h_dev_rows(x, D, codes, DZ):
    """h(x + d) - h(x) of every row d of D (N, 5) into DZ (N, m)."""
    for r in range(D.shape[0]):
        h_dev_into(x, D[r], codes, DZ[r])


@kernel
def chol_lower(A, L):
    """L L^T = A for symmetric A; False (L undefined) if A is not positive definite."""
    n = A.shape[0]
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:  # also catches NaN
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@kernel
def deviations(c2P, D, L):
    """Fill D (2n+1, n) with 0, +L[:, j], -L[:, j] for L = chol(c2P); False if not PD."""
    n = c2P.shape[0]
    if not chol_lower(c2P, L):
        return False
    for k in range(n):
        D[0, k] = 0.0
    for j in range(n):
        for k in range(n):
            D[1 + j, k] = L[k, j]
            D[1 + n + j, k] = -L[k, j]
    return True


@kernel
def _centre(X, W, j):
    """Column j's W-weighted mean over the sigma points (summed in their order from 0.0),
    subtracted from the column; returns the mean."""
    s = 0.0
    for r in range(X.shape[0]):
        s += W[r] * X[r, j]
    for r in range(X.shape[0]):
        X[r, j] -= s
    return s


@kernel
def _spread(W, X, i, Y, j, s):
    """s + sum_r W[r] X[r, i] Y[r, j] over the sigma points, in their order: an entry of
    Table 1's weighted covariance of the centred points X and Y."""
    for r in range(W.shape[0]):
        s += W[r] * X[r, i] * Y[r, j]
    return s


@kernel
def _symmetrise(M):
    """M and M^T averaged, in place (the rounding's asymmetry of a covariance)."""
    for i in range(M.shape[0]):
        for j in range(i + 1, M.shape[0]):
            s = 0.5 * (M[i, j] + M[j, i])
            M[i, j] = s
            M[j, i] = s


@kernel
def predict_core(x, P, u, Ad, Bd, x_trim, u_trim, Q, Wm, Wc, c2, phi,
                  x_pred, P_pred, A, L, DF, dxu):
    """Eq. 8 through Table 1: x_pred, P_pred = phi * spread + Q. Returns a status code.

    A, L, DF (N, n) and dxu (n + p: x - x_trim, u - u_trim) are scratch. The sums are those
    of the plain loops over the sigma points (every sum in sigma-point order from 0.0) and
    give their bits: the deviation Ad d of the point 0 is 0.0, L's zero upper triangle adds
    nothing to a sum begun at 0.0, and Ad (-d) is exactly 0.0 - Ad d (IEEE rounding is
    symmetric), so the n points -d are not multiplied out again; a sum is kept in a register
    instead of an array."""
    n = x.shape[0]
    p = u.shape[0]
    for k in range(p):
        if not math.isfinite(u[k]):
            return BAD_U
    for i in range(n):
        for j in range(n):
            A[i, j] = c2 * P[i, j]
    if not chol_lower(A, L):
        return BAD_P
    for j in range(n):
        dxu[j] = x[j] - x_trim[j]
    for k in range(p):
        dxu[n + k] = u[k] - u_trim[k]
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += Ad[i, j] * dxu[j]
        t = 0.0
        for k in range(p):
            t += Bd[i, k] * dxu[n + k]
        x_pred[i] = x_trim[i] + s + t
        DF[0, i] = 0.0
    for j in range(n):
        for i in range(n):
            s = 0.0
            for k in range(j, n):
                s += Ad[i, k] * L[k, j]
            DF[1 + j, i] = s
            DF[1 + n + j, i] = 0.0 - s
    for i in range(n):
        x_pred[i] += _centre(DF, Wm, i)
    for i in range(n):
        for j in range(n):
            P_pred[i, j] = phi * _spread(Wc, DF, i, DF, j, 0.0) + Q[i, j]
    _symmetrise(P_pred)
    return OK


@kernel
def gain_and_correct(x_pred, P_pred, z, Pxz, S, Ls, K, v, z_pred, x_new, P_new, y, KS):
    """Table 1's gain K = Pxz S^-1 (Ls the lower Cholesky factor of S), innovation v,
    x_new = x_pred + K v and P_new = P_pred - K S K^T, re-symmetrised."""
    n = x_pred.shape[0]
    m = z.shape[0]
    # K = Pxz S^-1: solve Ls Ls^T K^T = Pxz^T row by row of K.
    for i in range(n):
        for j in range(m):
            t = Pxz[i, j]
            for k in range(j):
                t -= Ls[j, k] * y[k]
            y[j] = t / Ls[j, j]
        for j in range(m - 1, -1, -1):
            t = y[j]
            for k in range(j + 1, m):
                t -= Ls[k, j] * K[i, k]
            K[i, j] = t / Ls[j, j]
    for j in range(m):
        v[j] = z[j] - z_pred[j]
    for i in range(n):
        s = 0.0
        for j in range(m):
            s += K[i, j] * v[j]
        x_new[i] = x_pred[i] + s
    for i in range(n):
        for j in range(m):
            s = 0.0
            for k in range(m):
                s += K[i, k] * S[k, j]
            KS[i, j] = s
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(m):
                s += KS[i, k] * K[j, k]
            P_new[i, j] = P_pred[i, j] - s
    _symmetrise(P_new)


@kernel
def update_core(x_pred, P_pred, z, R, r_scale, codes, Wm, Wc, c2,
                 x_new, P_new, K, S, v, z_pred, Ls, A, L, D, DZ, Pxz, y, KS):
    """Table 1's update from redrawn sigma points, R scaled by r_scale. Returns a status.

    A, L, D (N, n), DZ (N, m), Pxz, y and KS are scratch; the sums as in `predict_core`."""
    n = x_pred.shape[0]
    m = z.shape[0]
    for j in range(m):
        if not math.isfinite(z[j]):
            return BAD_Z
    for i in range(n):
        for j in range(n):
            A[i, j] = c2 * P_pred[i, j]
    if not deviations(A, D, L):
        return BAD_P_PRED
    for r in range(D.shape[0]):
        h_dev_into(x_pred, D[r], codes, DZ[r])
    h_into(x_pred, codes, z_pred)
    for j in range(m):
        z_pred[j] += _centre(DZ, Wm, j)
    for i in range(n):
        _centre(D, Wm, i)
    for i in range(m):
        for j in range(m):
            S[i, j] = _spread(Wc, DZ, i, DZ, j, r_scale * R[i, j])
    for i in range(n):
        for j in range(m):
            Pxz[i, j] = _spread(Wc, D, i, DZ, j, 0.0)
    if not chol_lower(S, Ls):
        return BAD_S
    gain_and_correct(x_pred, P_pred, z, Pxz, S, Ls, K, v, z_pred, x_new, P_new, y, KS)
    return OK


@kernel
def _matrix(flat, o, rows, cols):
    """flat[o:o + rows * cols] as a (rows, cols) matrix stored row by row: a view.

    Not ``reshape``: numba's goes through a C helper, about 50 ns a call, and an AUKF frame
    cuts a dozen matrices out of its buffers; this view costs next to nothing."""
    if o < 0 or rows < 0 or cols < 0 or o + rows * cols > flat.shape[0]:
        raise ValueError("_matrix: the view runs past the end of its buffer")
    a = flat[o:]
    return as_strided(a, shape=(rows, cols), strides=(cols * a.itemsize, a.itemsize))


@kernel
def _take(flat, o, rows, cols):
    """`_matrix` at o, and the offset after it: a buffer's layout is the order of its takes."""
    return _matrix(flat, o, rows, cols), o + rows * cols


@kernel
def _part(flat, o, size):
    """flat[o:o + size], and the offset after it."""
    return flat[o:o + size], o + size


@kernel
def model_size(n, p, m):
    """Floats of the UKF's part of ``model``."""
    return n * n + n * p + n + p + n * n + m * m + 2 * (2 * n + 1) + 1


@kernel
def state_size(n, m):
    """Floats of the UKF's part of ``state``."""
    return n * n + n * m + m * m + 2 * m


@kernel
def model_views(model, ints):
    """Views of the packed constant buffer: Ad, Bd, x_trim, u_trim, Q, R, Wm, Wc, c2."""
    n, p, m = ints[0], ints[1], ints[2]
    N = 2 * n + 1
    Ad, o = _take(model, 0, n, n)
    Bd, o = _take(model, o, n, p)
    x_trim, o = _part(model, o, n)
    u_trim, o = _part(model, o, p)
    Q, o = _take(model, o, n, n)
    R, o = _take(model, o, m, m)
    Wm, o = _part(model, o, N)
    Wc, o = _part(model, o, N)
    c2, o = _part(model, o, 1)
    return Ad, Bd, x_trim, u_trim, Q, R, Wm, Wc, c2


@kernel
def state_views(state, ints):
    """Views of the packed per-frame buffer: P, K, S, innovation, z_pred."""
    n, m = ints[0], ints[2]
    P, o = _take(state, 0, n, n)
    K, o = _take(state, o, n, m)
    S, o = _take(state, o, m, m)
    v, o = _part(state, o, m)
    z_pred, o = _part(state, o, m)
    return P, K, S, v, z_pred


@kernel
def work_size(n, p, m):
    """Floats of one frame's scratch: `filter_frame`'s, in its order, then the m window means
    of `adapt_core`."""
    N = 2 * n + 1
    return 4 * n * n + n + n + p + N * n + N * m + 2 * n * m + m * m + m + m


@kernel
def scratch_view(state, ints):
    """A frame's scratch: the last `work_size` floats of ``state``."""
    return state[state.shape[0] - work_size(ints[0], ints[1], ints[2]):]


@kernel
def filter_frame(z, u, x, x_new, state, model, ints, phi, r_scale):
    """Table 1's frame, predict with u (spread faded by phi), update with z (R scaled by
    r_scale); P is overwritten only on success. Its scratch is `scratch_view`'s, taken in
    `work_size`'s order. Returns the status, Ls (S's Cholesky factor) and the scratch's
    last part, the adaptation's (m: `adapt_core`'s ebar)."""
    Ad, Bd, x_trim, u_trim, Q, R, Wm, Wc, c2 = model_views(model, ints)
    P, K, S, v, z_pred = state_views(state, ints)
    n = x.shape[0]
    p = u.shape[0]
    m = z.shape[0]
    N = 2 * n + 1
    w = scratch_view(state, ints)
    A, o = _take(w, 0, n, n)
    L, o = _take(w, o, n, n)
    P_pred, o = _take(w, o, n, n)
    P_new, o = _take(w, o, n, n)
    x_pred, o = _part(w, o, n)
    dxu, o = _part(w, o, n + p)
    D, o = _take(w, o, N, n)
    DZ, o = _take(w, o, N, m)
    Pxz, o = _take(w, o, n, m)
    KS, o = _take(w, o, n, m)
    Ls, o = _take(w, o, m, m)
    y, o = _part(w, o, m)
    ebar, o = _part(w, o, m)
    status = predict_core(x, P, u, Ad, Bd, x_trim, u_trim, Q, Wm, Wc, c2[0], phi,
                           x_pred, P_pred, A, L, D, dxu)
    if status != OK:
        return status, Ls, ebar
    status = update_core(x_pred, P_pred, z, R, r_scale, ints[3:3 + m], Wm, Wc, c2[0],
                          x_new, P_new, K, S, v, z_pred, Ls, A, L, D, DZ, Pxz, y, KS)
    if status != OK:
        return status, Ls, ebar
    for i in range(n):
        for j in range(n):
            P[i, j] = P_new[i, j]
    return OK, Ls, ebar


@kernel
def ukf_frame(z, u, x, x_new, state, model, ints):
    """One frame: predict with u, update with z; P is overwritten only on success.

    The arguments are packed buffers because a numba call costs about 120 ns an array.
    """
    return filter_frame(z, u, x, x_new, state, model, ints, 1.0, 1.0)[0]


@kernel
def trapezoid(x, a, b, c, d):
    if x < a or x > d:
        return 0.0
    if x < b:
        return (x - a) / (b - a)
    if x <= c:
        return 1.0
    if x < d:
        return (d - x) / (d - c)
    return 0.0


@kernel
def ring_view(ints):
    """The AUKF's ring, after the UKF's part of ``ints``: sets of mu, sets of xi, window
    length, frames in the window, head."""
    o = 3 + ints[2]
    return ints[o:o + 5]


@kernel
def fuzzy_views(model, ints):
    """Views of the AUKF's fuzzy part of ``model``: params, mu sets, xi sets, the two rule
    tables."""
    ring = ring_view(ints)
    a, b = ring[0], ring[1]
    fuzzy = model[model_size(ints[0], ints[1], ints[2]):]
    params, o = _part(fuzzy, 0, 4)
    mf_mu, o = _take(fuzzy, o, a, 4)
    mf_xi, o = _take(fuzzy, o, b, 4)
    rules_r, o = _take(fuzzy, o, a, b)
    rules_f, o = _take(fuzzy, o, a, b)
    return params, mf_mu, mf_xi, rules_r, rules_f


@kernel
def memory_views(state, ints):
    """Views of the AUKF's memory, after the UKF's part of ``state``: [s, phi, mu, xi] and
    the (N, m) window."""
    m = ints[2]
    N = ring_view(ints)[2]
    memory = state[state_size(ints[0], m):]
    return memory[0:4], _matrix(memory, 4, N, m)


@kernel
def fuzzy_rules(mu, xi, mf_mu, mf_xi, rules_r, rules_f):
    """The Sugeno system of Table 2's softening factor: (mu, xi) -> (d, f), weighted mean
    of the rule consequents, AND = product of the trapezoid memberships."""
    num_d = 0.0
    num_f = 0.0
    den = 0.0
    for i in range(mf_mu.shape[0]):
        a = trapezoid(mu, mf_mu[i, 0], mf_mu[i, 1], mf_mu[i, 2], mf_mu[i, 3])
        if a == 0.0:
            continue
        for j in range(mf_xi.shape[0]):
            w = a * trapezoid(xi, mf_xi[j, 0], mf_xi[j, 1], mf_xi[j, 2], mf_xi[j, 3])
            num_d += w * rules_r[i, j]
            num_f += w * rules_f[i, j]
            den += w
    # The sets cover [0, inf), so den > 0 unless mu is NaN (an overflowing innovation).
    d = num_d / den if den > 0.0 else 0.0
    f = num_f / den if den > 0.0 else 0.0
    return d, f


@kernel
def adapt_core(v, Ls, window, ring, adapt, params, mf_mu, mf_xi, rules_r, rules_f, ebar):
    """Whiten v, push it into the window, and update adapt = [s, phi, mu, xi] in place;
    ebar (m) is scratch, the window's means."""
    m = v.shape[0]
    N = window.shape[0]
    head = ring[4]
    # e = Ls^-1 v by forward substitution.
    for j in range(m):
        t = v[j]
        for k in range(j):
            t -= Ls[j, k] * window[head, k]
        window[head, j] = t / Ls[j, j]
    ring[4] = (head + 1) % N
    if ring[3] < N:
        ring[3] += 1
    if ring[3] < N:
        return
    # Each channel's sum in row order from 0.0, four channels a pass: four independent chains
    # in registers (a sum's adds wait on each other; the paper's four channels take one pass).
    j = 0
    while j + 4 <= m:
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        s3 = 0.0
        for r in range(N):
            s0 += window[r, j]
            s1 += window[r, j + 1]
            s2 += window[r, j + 2]
            s3 += window[r, j + 3]
        ebar[j] = s0 / N
        ebar[j + 1] = s1 / N
        ebar[j + 2] = s2 / N
        ebar[j + 3] = s3 / N
        j += 4
    while j < m:
        s0 = 0.0
        for r in range(N):
            s0 += window[r, j]
        ebar[j] = s0 / N
        j += 1
    e2 = 0.0
    for j in range(m):
        e2 += ebar[j] * ebar[j]
    ss = 0.0
    for r in range(N):
        for j in range(m):
            t = window[r, j] - ebar[j]
            ss += t * t
    xi = ss / (m * (N - 1))
    mu = math.sqrt(N / m * e2 / max(xi, 1e-12))
    d, f = fuzzy_rules(mu, xi, mf_mu, mf_xi, rules_r, rules_f)
    eta, s_min, s_max, phi_max = params[0], params[1], params[2], params[3]
    s = adapt[0] * math.exp(eta * d)
    adapt[0] = min(max(s, s_min), s_max)
    adapt[1] = 1.0 + f * (phi_max - 1.0)
    adapt[2] = mu
    adapt[3] = xi


@kernel
def aukf_frame(z, u, x, x_new, state, model, ints):
    """One AUKF frame: faded predict, R-scaled update, then the Table 2 adaptation."""
    adapt, window = memory_views(state, ints)
    status, Ls, ebar = filter_frame(z, u, x, x_new, state, model, ints, adapt[1], adapt[0])
    if status != OK:
        return status
    params, mf_mu, mf_xi, rules_r, rules_f = fuzzy_views(model, ints)
    _, _, _, v, _ = state_views(state, ints)
    adapt_core(v, Ls, window, ring_view(ints), adapt, params, mf_mu, mf_xi, rules_r, rules_f,
               ebar)
    return OK


#: The plain-Python version of one of this module's kernels, callees included: the same
#: source as the compiled kernel, what ``NUMBA_DISABLE_JIT=1`` would run.
reference = reference_of(globals())
