"""One frame of the closed loop as one compiled call (issue 14): the envelope checks, the gain
schedule, the command shaping, the controller, the command limits, the scenario's holds and
pulses, the lateral hold, and (for `frame_sensed`) the sensors and the estimator.

A run's frames are flown by `fly_truth` / `fly_sensed`: a chunk of frames in one compiled
call, which reads the JSBSim properties, calls the frame, writes the commands and steps
JSBSim through JSBSim's own C++ entry points (`autopilot.plant.native`), and writes the
log's full chunks (`autopilot.log.pack.write_chunk`). Where those entry points are not
found, autopilot/loop.py makes the same calls through JSBSim's Python API, the frame one
numba call each (the same bits). The frame writes the frame's row
into preallocated columns (``cols``, one row a frame, `autopilot.loop.FRAME_FIELDS` order;
the sensed kernel also the measurement and estimate rows), so a run keeps no per-frame
Python objects and the log packs a chunk of rows at a time.

The laws are called, not copied: `autopilot.controllers.fast` (fpid-lqr, pid-lqr, fpid, pid,
jsbsim-ap's throttle and the gain schedule), `autopilot.controllers.tecs`,
`autopilot.controllers.cascade`, `autopilot.controllers.lateral`,
`autopilot.controllers.shaping` and `autopilot.estimation.kernels`. A kernel here is cached
on disk keyed by the source of every one of those modules (`autopilot.kernel_cache`), so a
change to a callee is never served a stale compiled frame. ``NUMBA_DISABLE_JIT=1`` runs the
same source as plain Python.

Layout of ``aux`` (float64): the frame's own slots below, then the lateral hold's parameters
and state (`LAT_P`, `LAT_S`) and the shaper's (`SH_P`, `SH_S`); the loop binds the
`LateralHold` and `Shaper` objects' arrays to those views, so they read the run's state.
"""

from __future__ import annotations

import math

import numpy as np

from autopilot.controllers import fast, lateral, shaping
from autopilot.controllers.cascade import cascade_step
from autopilot.controllers.tecs import tecs_step
from autopilot.estimation import kernels
from autopilot.kernel_cache import cache_on_sources, kernel
from autopilot.log import pack
from autopilot.plant import native

__all__ = ["frame_truth", "frame_sensed", "fly_truth", "fly_sensed", "NO_WIND", "FLOWN", "COL_ELEVATOR",
           "COL_H_SHAPED", "Kind",
           "Code", "AUX_SLOTS", "COLUMNS", "SCHEDULE", "LAT_P", "LAT_S", "SH_P", "SH_S",
           "NO_TABLE"]


class Kind:
    """Which controller kernel the frame calls (slot KIND)."""

    DUAL = 0         # fpid-lqr, pid-lqr: fast.dual_step
    DIRECT = 1       # fpid, pid: fast.direct_step
    THROTTLE_PI = 2  # jsbsim-ap: fast.throttle_pi_step (the elevator is JSBSim's own hold)
    TECS = 3
    CASCADE = 4


class Code:
    """What a frame returns first: 0 to fly on, else why the run ends here (the loop maps
    these to `autopilot.interfaces.Termination`; ESTIMATOR carries the filter's status)."""

    OK = 0
    NAN = 1
    GROUND = 2
    STALL = 3
    OVERSPEED = 4
    BANK = 5
    LOAD = 6
    NAN_COMMAND = 7
    ESTIMATOR = 8


# The frame's own slots of aux: envelope limits, the trim the logged commands are about, the
# raw-measurement alpha, what is on, and the state carried from frame to frame.
(ALPHA_MAX, VT_MAX, H_MIN, PHI_MAX, NZ_LO, NZ_HI, THR0, AIL0, RUD0, COS_A, SIN_A, KIND,
 HAS_SCHED, HAS_SHAPER, HAS_LAT, HAS_EL_HOLD, HAS_THR_HOLD, HAS_PULSE,
 MODE, HDS, AIL, RUD, U_EL, U_THR) = range(24)
LAT_P = 24
LAT_S = LAT_P + lateral.P_SLOTS
SH_P = LAT_S + lateral.S_SLOTS
SH_S = SH_P + shaping.P_SLOTS
TRUTH = SH_S + shaping.S_SLOTS          # the sensed frame's true [u w q theta h], scratch
X_EST = TRUTH + 5                       # the filter's estimate x (`FramePlan.sensed` binds it)
X_NEW = X_EST + 5                       # and the frame's new one, scratch
FLOWN = X_NEW + 5                       # frames flown by `fly_truth` / `fly_sensed` so far
AUX_SLOTS = FLOWN + 1

#: The columns of a frame row: FRAME_FIELDS of autopilot.loop, in order (checked there).
COLUMNS = ("u_fps", "w_fps", "q_rad_s", "theta_rad", "h_ft", "vt_fps", "alpha_rad", "elevator",
           "throttle", "h_ref_ft", "vt_ref_fps", "alt_kp", "alt_ki", "alt_kd", "spd_kp",
           "spd_ki", "spd_kd", "phi_rad", "psi_rad", "beta_rad", "p_rad_s", "r_rad_s", "nz_g",
           "hdot_fps", "aileron", "rudder", "phi_ref_rad", "vc_kts", "h_shaped_ft",
           "hdot_ref_fps", "vt_shaped_fps", "mode")

# The run's table ``cols`` (n, ...) holds every per-frame column, one argument of the frame
# (a numba call costs about 120 ns an array): the frame row (`COLUMNS`), then the schedule,
# then with sensors the noise (m columns), the measurement (m) and the estimate (12).
# The schedule: the scenario's targets, the selected vertical speed, and the held elevator,
# held throttle offset (NaN: not held) and pulse. A schedule column is read only when the
# run has it (HAS_SHAPER, HAS_EL_HOLD, ...); one it has not is left as np.zeros made it,
# pages never touched, which cost no memory (`FramePlan`).
(S_H_REF, S_V_REF, S_VS, S_EL_HOLD, S_THR_HOLD, S_PULSE) = range(len(COLUMNS), len(COLUMNS) + 6)
SCHEDULE = 6
SENSED = len(COLUMNS) + SCHEDULE        # the first sensed column (the noise of channel 0)

#: The table argument of a frame without a gain schedule (never read).
NO_TABLE = np.zeros((1, fast.SCHED_COLS))
NO_TABLE.flags.writeable = False


@kernel
def _envelope(aux, u, w, q, th, h, vt, al, agl, phi, nz):
    """The termination code of this state (Code.OK inside the envelope)."""
    if u != u or w != w or q != q or th != th or h != h or phi != phi or nz != nz:
        return 1
    if agl < aux[H_MIN]:
        return 2
    if al > aux[ALPHA_MAX]:
        return 3
    if vt > aux[VT_MAX]:
        return 4
    if phi > aux[PHI_MAX] or phi < -aux[PHI_MAX]:
        return 5
    if nz > aux[NZ_HI] or nz < aux[NZ_LO]:
        return 6
    return 0


@kernel
def _references(st, pa, aux, stab, cols, k, vc, h):
    """The gain schedule at this flight condition, and the references the controller flies:
    (h, hdot, vt) shaped, or the scenario's targets."""
    if aux[HAS_SCHED] != 0.0:
        fast.schedule_step(pa, stab, vc, h)
    hr = cols[k, S_H_REF]
    vr = cols[k, S_V_REF]
    if aux[HAS_SHAPER] != 0.0:
        hr, hds, vr, mode = shaping.shape_step(aux[SH_S:TRUTH], aux[SH_P:SH_S], hr,
                                               cols[k, S_VS], vr, vc, h)
        aux[HDS] = hds
        aux[MODE] = mode
    return hr, aux[HDS], vr


@kernel
def _control(st, pa, tab, aux, u, w, q, th, h, vt, hr, hds, vr):
    """The controller of slot KIND on these inputs: (elevator, throttle, the six gains)."""
    kind = int(aux[KIND])
    if kind == 0:
        return fast.dual_step(st, pa, tab, u, w, q, th, h, vt, hr, vr, hds)
    if kind == 1:
        return fast.direct_step(st, pa, tab, u, w, q, th, h, vt, hr, vr, hds)
    if kind == 2:
        return fast.throttle_pi_step(st, pa, tab, vt, vr)
    if kind == 3:
        return tecs_step(st, pa, u, w, q, th, h, vt, hr, vr, hds)
    return cascade_step(st, pa, u, w, q, th, h, vt, hr, vr, hds)


@kernel
def _actuate(aux, cols, k, out, hr, hds, vr, u, w, q, th, h, vt, al, v, p, r, phi, psi,
             beta, nz, hdot, vc):
    """The command limits, holds and pulse, the lateral hold, the non-finite-command check
    and the frame's row: returns (code, elevator, throttle, aileron, rudder)."""
    el = out[0]
    thr = out[1]
    if aux[HAS_SHAPER] != 0.0:
        el, thr = shaping.limit_step(aux[SH_S:TRUTH], aux[SH_P:SH_S], el, thr)
    if aux[HAS_EL_HOLD] != 0.0:
        held = cols[k, S_EL_HOLD]
        if held == held:
            el = held
    if aux[HAS_THR_HOLD] != 0.0:
        held = cols[k, S_THR_HOLD]
        if held == held:
            thr = aux[THR0] + held
    pulse = 0.0
    if aux[HAS_PULSE] != 0.0:
        pulse = cols[k, S_PULSE]
        el += pulse
    if aux[HAS_LAT] != 0.0:
        # The harness's lateral hold flies on the true lateral state (the estimator is
        # longitudinal, like the paper's).
        ail, rud, phr = lateral.lateral_step(aux[LAT_S:SH_P], aux[LAT_P:LAT_S], v, p, r, phi, psi)
        aux[AIL] = ail
        aux[RUD] = rud
    else:
        ail = aux[AIL]
        rud = aux[RUD]
        phr = 0.0
    if el != el or thr != thr or ail != ail or rud != rud:
        return 7, el, thr, ail, rud
    # What an estimator knows was applied: the command, not the unknown upset.
    aux[U_EL] = el - pulse
    aux[U_THR] = thr
    row = cols[k]
    row[0] = u
    row[1] = w
    row[2] = q
    row[3] = th
    row[4] = h
    row[5] = vt
    row[6] = al
    row[7] = el
    row[8] = thr
    row[9] = row[S_H_REF]
    row[10] = row[S_V_REF]
    for i in range(6):
        row[11 + i] = out[2 + i]
    row[17] = phi
    row[18] = psi
    row[19] = beta
    row[20] = p
    row[21] = r
    row[22] = nz
    row[23] = hdot
    row[24] = ail - aux[AIL0]
    row[25] = rud - aux[RUD0]
    row[26] = phr
    row[27] = vc
    row[28] = hr
    row[29] = hds
    row[30] = vr
    row[31] = aux[MODE]
    return 0, el, thr, ail, rud


@cache_on_sources
@kernel
def frame_truth(st, pa, tab, aux, stab, cols, k, u, w, q, th, h, vt, al, agl, v, p, r, phi,
                psi, beta, nz, hdot, vc):
    """One frame on the true state: returns (code, elevator, throttle, aileron, rudder).

    st, pa, tab: the controller's state, parameters and fuzzy table; aux: this module's
    layout; stab: the gain schedule's table (`NO_TABLE` without one); cols: the run's table
    (`FramePlan.table`: the frame rows, row k written unless the code is not OK, then the
    schedule); then JSBSim's values.
    """
    code = _envelope(aux, u, w, q, th, h, vt, al, agl, phi, nz)
    if code != 0:
        return code, 0.0, 0.0, 0.0, 0.0
    hr, hds, vr = _references(st, pa, aux, stab, cols, k, vc, h)
    out = _control(st, pa, tab, aux, u, w, q, th, h, vt, hr, hds, vr)
    return _actuate(aux, cols, k, out, hr, hds, vr, u, w, q, th, h, vt, al, v, p, r, phi, psi,
                    beta, nz, hdot, vc)


@cache_on_sources
@kernel
def frame_sensed(st, pa, tab, aux, stab, cols, k, u, w, q, th, h, vt, al, agl, v, p, r, phi,
                 psi, beta, nz, hdot, vc, codes, est_state, est_model, est_ints, estimator):
    """One frame through the sensors (and the estimator): as `frame_truth`, plus

    codes: the sensors' m channels, whose noise and bias (`SensorModel.noise_rows`),
    measurement and estimate rows are the table's columns after the schedule; est_*: the
    filter's three buffers (`autopilot.estimation.kernels`; its estimate x is aux's X_EST
    slots); estimator 0 none (the controller flies the raw measurements), 1 the UKF, 2 the
    AUKF. A failing filter returns Code.ESTIMATOR and its status as the elevator; the
    measurement of frame k is then already written.
    """
    code = _envelope(aux, u, w, q, th, h, vt, al, agl, phi, nz)
    if code != 0:
        return code, 0.0, 0.0, 0.0, 0.0
    hr, hds, vr = _references(st, pa, aux, stab, cols, k, vc, h)
    m = codes.shape[0]
    z = cols[k, SENSED + m:SENSED + 2 * m]
    for i in range(m):
        z[i] = cols[k, SENSED + i]
    truth = aux[TRUTH:X_EST]   # no allocation a frame
    truth[0] = u
    truth[1] = w
    truth[2] = q
    truth[3] = th
    truth[4] = h
    kernels.add_h(truth, codes, z)
    if estimator == 0:
        # Raw measurements: u, w from the measured airspeed at the trim's alpha.
        zvt = z[2]
        out = _control(st, pa, tab, aux, zvt * aux[COS_A], zvt * aux[SIN_A], z[0], z[1], z[3],
                       zvt, hr, hds, vr)
    else:
        ua = aux[U_EL:U_THR + 1]      # the input applied since the last frame, a view
        x = aux[X_EST:X_NEW]
        x_new = aux[X_NEW:FLOWN]
        if estimator == 1:
            status = kernels.ukf_frame(z, ua, x, x_new, est_state, est_model, est_ints)
        else:
            status = kernels.aukf_frame(z, ua, x, x_new, est_state, est_model, est_ints)
        if status != 0:
            return 8, float(status), 0.0, 0.0, 0.0
        for i in range(x.shape[0]):
            x[i] = x_new[i]
        vth = math.hypot(x[0], x[1])
        out = _control(st, pa, tab, aux, x[0], x[1], x[2], x[3], x[4], vth, hr, hds, vr)
        _, _, _, v_inn, _ = kernels.state_views(est_state, est_ints)
        e = cols[k, SENSED + 2 * m:SENSED + 2 * m + 12]
        for i in range(5):
            e[i] = x[i]
        e[5] = vth
        if estimator == 2:
            adapt, _ = kernels.memory_views(est_state, est_ints)
            e[6] = adapt[0]
            e[7] = adapt[1]
        else:
            e[6] = 1.0
            e[7] = 1.0
        for i in range(4):
            e[8 + i] = v_inn[i]
    return _actuate(aux, cols, k, out, hr, hds, vr, u, w, q, th, h, vt, al, v, p, r, phi, psi,
                    beta, nz, hdot, vc)


# -- the frame loop itself, through JSBSim's C++ entry points (autopilot.plant.native) ------

#: The ``wind`` argument of a run without a vertical gust (never read).
NO_WIND = np.zeros(1)
#: The log arguments of `fly_truth` / `fly_sensed` for a run whose loop writes no chunks
#: (``wl[W_ON]`` 0): stand-ins of `autopilot.log.writer.DirectChunks`' arrays, one signature.
NO_LOG = (np.zeros(pack.W_SLOTS, dtype=np.int64), np.zeros(1, dtype=np.uint8),
          np.zeros(1, dtype=np.uint8), np.zeros((1, 4), dtype=np.int64),
          np.zeros(3, dtype=np.int64))
#: jsbsim-ap's columns: its setpoint is the shaped altitude, its elevator JSBSim's own.
COL_ELEVATOR = COLUMNS.index("elevator")
COL_H_SHAPED = COLUMNS.index("h_shaped_ft")


@kernel
def _state(jsb):
    """JSBSim's values the frame reads (`autopilot.loop._READ`, in its order)."""
    g = jsb[native.GET]
    n = native.READS
    return (native.get_double(g, jsb[n]), native.get_double(g, jsb[n + 1]),
            native.get_double(g, jsb[n + 2]), native.get_double(g, jsb[n + 3]),
            native.get_double(g, jsb[n + 4]), native.get_double(g, jsb[n + 5]),
            native.get_double(g, jsb[n + 6]), native.get_double(g, jsb[n + 7]),
            native.get_double(g, jsb[n + 8]), native.get_double(g, jsb[n + 9]),
            native.get_double(g, jsb[n + 10]), native.get_double(g, jsb[n + 11]),
            native.get_double(g, jsb[n + 12]), native.get_double(g, jsb[n + 13]),
            native.get_double(g, jsb[n + 14]), native.get_double(g, jsb[n + 15]),
            native.get_double(g, jsb[n + 16]))


@kernel
def _command(jsb, aux, cols, k, el, thr, ail, rud, wind, terrain):
    """Frame k's commands to JSBSim, in the Python loop's order: elevator, throttle, the
    lateral hold's aileron and rudder, the gust's vertical wind, jsbsim-ap's setpoint (and
    its elevator into the row, as the loop logs it)."""
    s = jsb[native.SET]
    w = native.WRITES
    native.set_double(s, jsb[w], el)
    native.set_double(s, jsb[w + 1], thr)
    if aux[HAS_LAT] != 0.0:
        native.set_double(s, jsb[w + 2], ail)
        native.set_double(s, jsb[w + 3], rud)
    if jsb[native.WIND] != 0:
        native.set_double(s, jsb[native.WIND], wind[k])
    if jsb[native.AP_SETPOINT] != 0:
        native.set_double(s, jsb[native.AP_SETPOINT], cols[k, COL_H_SHAPED] - terrain)
        cols[k, COL_ELEVATOR] = native.get_double(jsb[native.GET], jsb[native.AP_ELEVATOR])


@kernel
def _log_chunk(wl, out, template, lay, t_ns, table, k, io):
    """With the loop writing the log (``wl[W_ON]``) and frames ``wl[W_LOGGED]`` .. k - 1 a
    full chunk, that chunk to the log now that frame k exists (where either loop closes it):
    `autopilot.log.pack.write_chunk` from the run's columns. False if the write failed (its
    errno and bytes in ``wl``; the loop writes no more), else True."""
    lg = wl[pack.W_LOGGED]
    m = k - lg
    if wl[pack.W_ON] == 0 or m != wl[pack.W_PER_CHUNK]:
        return True
    err, done = pack.write_chunk(out, template, wl[pack.W_COPIED] != m, wl[pack.W_FRAME_BYTES],
                                 lay, t_ns[lg:k], lg + 1, table, lg, wl[pack.W_FD], io)
    wl[pack.W_COPIED] = m
    if err != 0:
        wl[pack.W_ERR] = err
        wl[pack.W_DONE] = done
        wl[pack.W_ON] = 0
        return False
    wl[pack.W_LOGGED] = k
    return True


@cache_on_sources
@kernel
def fly_truth(st, pa, tab, aux, stab, cols, a, b, jsb, wind, terrain, wl, out, template, lay,
              io, t_ns):
    """Frames a .. b - 1 of `frame_truth`, JSBSim called directly: returns (the frame
    reached, its code, the frame's elevator or the filter's status).

    A frame is: JSBSim's step of the frame before (``Run()``), the reads, the frame, the
    commands. So a call starts with the step frame a - 1 left (none before frame 0) and
    leaves frame b - 1's step to the next call, or to the loop after the last frame: the
    loop packs a full chunk once the next frame exists, before that frame's step, as the
    Python loop does. ``jsb``: `autopilot.plant.native`'s layout; ``wind``: the vertical
    wind each frame (`NO_WIND` without a gust); ``terrain``: jsbsim-ap's terrain height.

    With ``wl[W_ON]`` (`autopilot.log.writer.RunLogWriter.direct`: ``wl, out, template,
    lay, io``; ``t_ns`` the frames' times) the call writes the log's full chunks itself, at
    the same frames (`_log_chunk`), so it need not return a chunk; a failed write ends the
    call after the frame that opened the chunk, its errno in ``wl``.
    """
    for k in range(a, b):
        if k > 0:
            native.run(jsb[native.RUN], jsb[native.FDM])
        u, w, q, th, h, vt, al, agl, v, p, r, phi, psi, beta, nz, hdot, vc = _state(jsb)
        code, el, thr, ail, rud = frame_truth(st, pa, tab, aux, stab, cols, k, u, w, q, th, h,
                                              vt, al, agl, v, p, r, phi, psi, beta, nz, hdot, vc)
        if code != 0:
            return k, code, el
        aux[FLOWN] = k + 1
        _command(jsb, aux, cols, k, el, thr, ail, rud, wind, terrain)
        if not _log_chunk(wl, out, template, lay, t_ns, cols, k, io):
            return k + 1, 0, 0.0
    return b, 0, 0.0


@cache_on_sources
@kernel
def fly_sensed(st, pa, tab, aux, stab, cols, a, b, jsb, wind, terrain, wl, out, template, lay,
               io, t_ns, codes, est_state, est_model, est_ints, estimator):
    """`fly_truth` of `frame_sensed` (its trailing arguments as there)."""
    for k in range(a, b):
        if k > 0:
            native.run(jsb[native.RUN], jsb[native.FDM])
        u, w, q, th, h, vt, al, agl, v, p, r, phi, psi, beta, nz, hdot, vc = _state(jsb)
        code, el, thr, ail, rud = frame_sensed(st, pa, tab, aux, stab, cols, k, u, w, q, th, h,
                                               vt, al, agl, v, p, r, phi, psi, beta, nz, hdot,
                                               vc, codes, est_state, est_model, est_ints,
                                               estimator)
        if code != 0:
            return k, code, el
        aux[FLOWN] = k + 1
        _command(jsb, aux, cols, k, el, thr, ail, rud, wind, terrain)
        if not _log_chunk(wl, out, template, lay, t_ns, cols, k, io):
            return k + 1, 0, 0.0
    return b, 0, 0.0


# -- the Python side: a run's arrays, laid out for the kernels ---------------------------------

#: The controller kernel of each autopilot (slot KIND).
KINDS = {"fpid-lqr": Kind.DUAL, "pid-lqr": Kind.DUAL, "fpid": Kind.DIRECT, "pid": Kind.DIRECT,
         "jsbsim-ap": Kind.THROTTLE_PI, "tecs": Kind.TECS, "cascade-pid": Kind.CASCADE}



class FramePlan:
    """One run's preallocated arrays for `frame_truth` / `frame_sensed`.

    ``table`` holds the run's per-frame columns (the layout above `SCHEDULE`) in column
    order (Fortran), so a field of the flown frames is a contiguous view: ``cols`` (the
    frame rows), ``mcols`` and ``ecols`` (the measurement and estimate rows, with sensors
    and an estimator) are views of it. The lateral hold's and the shaper's arrays become
    views of ``aux``, so those objects read the run's state.
    """

    def __init__(self, s, profile, t0, start, dt: float, n: int, *, ap, hold, shaper, vs_sel,
                 h_ref, v_ref, sched, el_hold, thr_hold, el_pulse, sensors=None,
                 est=None) -> None:
        self.n = n
        m = 0 if sensors is None else len(sensors._codes)
        width = SENSED + (0 if sensors is None else 2 * m)
        width += 0 if est is None else len(ESTIMATE_COLUMNS)
        # At least 2 rows: a (1, k) array would be typed C-contiguous, another compilation.
        # Column by column, and only the schedule columns this run reads: those of what it
        # does not have stay untouched zero pages (a 30-minute flight: 7 MB less).
        table = np.zeros((max(n, 2), width), order="F")
        for col, values in ((S_H_REF, h_ref), (S_V_REF, v_ref), (S_VS, vs_sel),
                            (S_EL_HOLD, el_hold), (S_THR_HOLD, thr_hold), (S_PULSE, el_pulse)):
            if values is not None:
                table[:n, col] = values
        self.table = table
        self.cols = table[:, :len(COLUMNS)]
        self.mcols = None
        self.ecols = None
        self._spans = [(0, len(COLUMNS))]
        self._sensors, self._est = sensors, est
        if sensors is not None:
            table[:n, SENSED:SENSED + m] = sensors.noise_rows(n)
            self.mcols = table[:, SENSED + m:SENSED + 2 * m]
            self._spans.append((SENSED + m, SENSED + 2 * m))
        if est is not None:
            self.ecols = table[:, SENSED + 2 * m:]
            self._spans.append((SENSED + 2 * m, width))
        aux = np.zeros(AUX_SLOTS)
        aux[ALPHA_MAX] = math.radians(profile.alpha_max_deg)
        aux[VT_MAX] = profile.vt_max_fps
        aux[H_MIN] = profile.h_min_agl_ft
        aux[PHI_MAX] = math.radians(profile.bank_max_deg)
        aux[NZ_LO], aux[NZ_HI] = profile.nz_limits_g
        aux[THR0] = t0.throttle
        aux[AIL0], aux[RUD0] = t0.aileron, t0.rudder   # the logged aileron and rudder are about these
        aux[COS_A], aux[SIN_A] = math.cos(t0.alpha_rad), math.sin(t0.alpha_rad)
        aux[KIND] = KINDS[ap.name]
        aux[HAS_SCHED] = float(sched is not None)
        aux[HAS_SHAPER] = float(shaper is not None)
        aux[HAS_LAT] = float(hold is not None)
        aux[HAS_EL_HOLD] = float(el_hold is not None)
        aux[HAS_THR_HOLD] = float(thr_hold is not None)
        aux[HAS_PULSE] = float(el_pulse is not None)
        aux[MODE] = 0.0                     # Mode.NONE
        aux[AIL], aux[RUD] = start.aileron, start.rudder
        aux[U_EL], aux[U_THR] = start.elevator - t0.elevator, start.throttle
        if hold is not None:
            aux[LAT_P:LAT_S] = hold.params
            aux[LAT_S:SH_P] = hold.state
            hold.params, hold.state = aux[LAT_P:LAT_S], aux[LAT_S:SH_P]
        if shaper is not None:
            aux[SH_P:SH_S] = shaper.params
            aux[SH_S:TRUTH] = shaper.state
            shaper.params, shaper.state = aux[SH_P:SH_S], aux[SH_S:TRUTH]
        self.aux = aux
        tab = getattr(ap, "_tab", None)
        stab = ap._sched_table if sched is not None else NO_TABLE
        self.args = (ap._st, ap._pa, fast.NO_SURFACE if tab is None else tab, aux, stab, table)

    def sensed(self) -> tuple:
        """The trailing arguments of `frame_sensed` for the plan's sensors and estimator."""
        est = self._est
        if est is None:
            # Stand-ins of the filter's buffers: writable, of the real ones' types, so the
            # three estimator cases are one compiled signature.
            floats = np.zeros(1)
            return self._sensors._codes, floats, floats, np.zeros(1, dtype=np.int64), 0
        x = self.aux[X_EST:X_NEW]
        x[:] = est._x
        est._x = x                           # the kernel updates the estimate in place
        adaptive = getattr(est, "adaptive", False)
        return self._sensors._codes, est._state, est._model, est._ints, 2 if adaptive else 1

    def spans(self) -> np.ndarray:
        """(first, last + 1) column of ``table`` of each logged topic, in `rows`' order: where
        the compiled loop's chunks take their values (`_log_chunk`)."""
        return np.array(self._spans, dtype=np.int64)

    def rows(self, a: int, b: int) -> list[np.ndarray]:
        """Frames a .. b - 1 of every logged topic (frame, measurement, estimate)."""
        out = [self.cols[a:b]]
        if self.mcols is not None:
            out.append(self.mcols[a:b])
        if self.ecols is not None:
            out.append(self.ecols[a:b])
        return out

    def columns(self, frames: int, dt: float) -> dict[str, np.ndarray]:
        """The flown frames as named columns (views): ``t_s``, every field of `COLUMNS`, and
        the measurement and estimate fields prefixed by their topic."""
        from autopilot.estimation.sensors import DEFAULT_CHANNELS

        data = {"t_s": np.arange(frames) * dt}
        for i, name in enumerate(COLUMNS):
            data[name] = self.cols[:frames, i]
        for prefix, fields, arr in (("measurement", DEFAULT_CHANNELS, self.mcols),
                                    ("estimate", ESTIMATE_COLUMNS, self.ecols)):
            if arr is not None and frames:
                for i, name in enumerate(fields):
                    data[f"/{prefix}/{name}"] = arr[:frames, i]
        return data

    def estimator_failure(self, status: int, k: int, est) -> str:
        """The termination text of a filter that failed at frame k (its own message)."""
        from autopilot.errors import EstimatorError

        est.frame = k
        try:
            est._raise(status, z=self.mcols[k].copy(),
                       u=np.array([self.aux[U_EL], self.aux[U_THR]]))
        except EstimatorError as exc:
            return f"estimator failure: {exc}"
        raise AssertionError("unreachable")


#: The fields of an estimate row (autopilot.loop.ESTIMATE_FIELDS).
ESTIMATE_COLUMNS = ("u_fps", "w_fps", "q_rad_s", "theta_rad", "h_ft", "vt_fps", "adaptive_factor",
                    "fading_factor", "innovation_q_rad_s", "innovation_theta_rad",
                    "innovation_vt_fps", "innovation_h_ft")
