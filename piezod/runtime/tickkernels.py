"""The compiled tick's kernels (numba, without its runtime: a call allocates nothing): the per-axis
steps — the sensor checks, the trip, each law, the clamp, the ring row — the two paths through a
tick (fused on the twin, split around Python I/O) and the status, on a stage's arrays. The
Python side that owns those arrays and drives these kernels is ``piezod.runtime.compiled``
(its docstring says how the tick goes); ``piezod.runtime.loop.LoopCore`` is the same tick in
Python, the reference the tests hold these kernels to bit for bit.
"""

from __future__ import annotations

import math

import numpy as np

from piezod.control.base import LAW_FL, LAW_FL_MODE, LAW_PI
from piezod.control.baselines import OPEN_G, OPEN_V0, OPEN_Y0, PI_E_PREV, PI_KI_DT, PI_KP
from piezod.control.fl import S_Z, fl_step
from piezod.control.fl_mode import MS_Z, fl_mode_step
from piezod.driver import Reason, Status
from piezod.model import twin
from piezod.model.kernels import loop_kernel
from piezod.runtime.loop import HOLD, SAFE, TRACK
from piezod.runtime.ring import COLUMNS, write_row
from piezod.runtime.states import Fault

MAX_AXES = 4
COMPUTE_COL = COLUMNS.index("compute_us")

# S columns: the core's state, its limits, the tick's scratch (ints below 64: a*N_COLS + col < 256)
(S_X_V, S_TICKS, S_K0, S_FAULT, S_STATE, S_RUN, S_BAD, S_STALE, S_ERR_RUN, S_Y_LAST, S_MODE, S_REF_I, S_REF_LAST,
 S_STEP, S_TRACKED, S_PLAYBACK, S_HOLD, S_REF_SRC, S_REF_HALF, S_MAX_STEP, S_LO, S_HI, S_SAFE_V, S_PMIN, S_PMAX,
 S_MAX_ERR, S_GRACE, S_MAX_BAD, S_STALE_MAX, S_MAX_JUMP, S_MAX_ERR_TICKS, S_DT, S_LAW, S_HROWS, S_HCOLS,
 S_NMODEL,
 S_IN_STATUS, S_IN_REASON, S_IN_Y, S_MEAS_T, S_W_OK, S_Y, S_YM, S_YM_ROW, S_I_TICK, S_CMD, S_U, S_CLAMPED,
 S_DONE, S_ALL_SAFE, S_N_FUSED, S_N_SPLIT, N_COLS) = range(53)
# S_DONE, S_ALL_SAFE (row 0 only): after a tick, axis 0's track_done and whether every axis is at its
# safe output — what the engine asks right after the tick (Engine._after_tick), from the call itself;
# S_N_FUSED, S_N_SPLIT (row 0): the ticks run each way
REF_RUN, REF_HOLD = 0.0, 1.0  # S_REF_SRC: the run's reference in the link's arena, or the held setpoint

_ST_OK, _ST_ERROR, _ST_FAULT = float(Status.OK), float(Status.ERROR), float(Status.FAULT)
_R_SATURATED = float(Reason.SENSOR_SATURATED)
_F_NONFINITE, _F_STALE, _F_RANGE, _F_JUMP, _F_SATURATED, _F_TRACKING, _F_DRIVER = (
    float(Fault.SENSOR_NONFINITE), float(Fault.SENSOR_STALE), float(Fault.SENSOR_OUT_OF_RANGE),
    float(Fault.SENSOR_JUMP), float(Fault.SENSOR_SATURATED), float(Fault.TRACKING_ERROR), float(Fault.DRIVER_FAULT))
_TRACK, _HOLD, _SAFE = float(TRACK), float(HOLD), float(SAFE)
_BIG = float(1 << 62)  # a count limit that is off


# -- the per-axis steps, shared by both paths ----------------------------------------------------

@loop_kernel
def _set_fault(S, a, reason):
    if S[a, S_FAULT] == 0.0:
        S[a, S_FAULT] = reason
    S[a, S_MODE] = _SAFE


@loop_kernel
def _ref(S, refs, a, i):
    """The reference [nm] (or a playback's voltage [V]) at float index i."""
    if S[a, S_REF_SRC] == REF_HOLD:
        return S[a, S_HOLD]
    return refs[a, int(S[a, S_REF_HALF]), int(i)]


@loop_kernel
def _sense(S, refs, a, k, status, reason, y):
    """LoopCore.sense after the read: the sensor checks, the tick's reference, the tracking check."""
    if status != _ST_OK or y - y != 0.0:  # a failed read, NaN or ±inf
        if status == _ST_FAULT:
            _set_fault(S, a, _F_DRIVER)
        elif reason == _R_SATURATED:
            _set_fault(S, a, _F_SATURATED)
        y = math.nan
        S[a, S_BAD] += 1.0
        if S[a, S_BAD] > S[a, S_MAX_BAD]:
            _set_fault(S, a, _F_NONFINITE)
    else:
        S[a, S_BAD] = 0.0
        y_last = S[a, S_Y_LAST]
        if y == y_last:
            S[a, S_STALE] += 1.0
            if S[a, S_STALE] > S[a, S_STALE_MAX]:
                _set_fault(S, a, _F_STALE)
        else:
            S[a, S_STALE] = 0.0
            if abs(y - y_last) > S[a, S_MAX_JUMP]:
                _set_fault(S, a, _F_JUMP)
        if y < S[a, S_PMIN] or y > S[a, S_PMAX]:
            _set_fault(S, a, _F_RANGE)
        S[a, S_Y_LAST] = y
    mode = S[a, S_MODE]
    if mode == _TRACK:
        if S[a, S_K0] != S[a, S_K0]:
            S[a, S_K0] = k
        i = k - S[a, S_K0]
        if i > S[a, S_REF_LAST]:
            i = S[a, S_REF_LAST]
    else:
        i = S[a, S_REF_I]
    ym = _ref(S, refs, a, i)
    if mode != _SAFE and not (mode == _TRACK and S[a, S_PLAYBACK] != 0.0):
        if S[a, S_TRACKED] <= S[a, S_GRACE]:  # counts to the end of the grace, no further
            S[a, S_TRACKED] += 1.0
        if y == y and abs(y - ym) > S[a, S_MAX_ERR] and S[a, S_TRACKED] > S[a, S_GRACE]:
            S[a, S_ERR_RUN] += 1.0
            if S[a, S_ERR_RUN] > S[a, S_MAX_ERR_TICKS]:
                _set_fault(S, a, _F_TRACKING)
        else:
            S[a, S_ERR_RUN] = 0.0
    S[a, S_Y] = y
    S[a, S_YM] = ym
    S[a, S_I_TICK] = i
    S[a, S_IN_STATUS] = status


@loop_kernel
def _trip_all(S, n):
    """A fault on any axis brings every axis to safe in this tick (the stage is one mechanism).
    Returns 1.0 when some axis has a fault."""
    tripped = 0.0
    for a in range(n):
        if S[a, S_FAULT] != 0.0:
            tripped = 1.0
    if tripped != 0.0:
        for a in range(n):
            S[a, S_MODE] = _SAFE
    return tripped


@loop_kernel
def _law(S, LP, LC, LS, LH, LM, LV, LK, a, t, dt, y, ym, ym_next, x):
    """controller.update(t, dt, y, ym, ym_next, x) of the axis's law [V/s]."""
    kind = S[a, S_LAW]
    if kind == LAW_FL or kind == LAW_FL_MODE:
        rows, cols = int(S[a, S_HROWS]), int(S[a, S_HCOLS])
        hist = LH[a, :rows * cols].reshape((rows, cols))
        if kind == LAW_FL:
            return fl_step(LP[a], LC[a], LS[a], hist, y, ym, ym_next, x, t) / dt
        N = int(S[a, S_NMODEL])
        mats = LM[a, :3 * N * N].reshape((3, N, N))
        vecs = LV[a, :8 * N].reshape((8, N))
        return fl_mode_step(LP[a], LC[a], LS[a], mats, vecs, hist, y, ym, ym_next, x, t) / dt
    if kind == LAW_PI:
        if y != y:  # no reading: hold
            return 0.0
        e = ym - y
        e_prev = LK[a, PI_E_PREV]
        prev = e if e_prev != e_prev else e_prev
        LK[a, PI_E_PREV] = e
        return (LK[a, PI_KP] * (e - prev) + LK[a, PI_KI_DT] * e) / dt
    return (LK[a, OPEN_V0] + (ym_next - LK[a, OPEN_Y0]) / LK[a, OPEN_G] - x) / dt


@loop_kernel
def _control(S, refs, LP, LC, LS, LH, LM, LV, LK, a, t):
    """LoopCore.act up to the write: the law, the safety clamp and slew; the command in S_CMD."""
    dt = S[a, S_DT]
    y = S[a, S_Y]
    i = S[a, S_I_TICK]
    x = S[a, S_X_V]
    mode = S[a, S_MODE]
    last = S[a, S_REF_LAST]
    ym = S[a, S_YM]
    safe = S[a, S_SAFE_V]
    if mode == _TRACK and S[a, S_PLAYBACK] != 0.0:
        _law(S, LP, LC, LS, LH, LM, LV, LK, a, t, dt, y, y, y, x)  # its observer follows the applied voltage
        u = ((_ref(S, refs, a, i + 1.0) if i < last else ym) - x) / dt
        S[a, S_REF_I] = i + 1.0 if i < last else last
        ym = math.nan  # a voltage path has no position reference
    elif mode != _SAFE:
        u = _law(S, LP, LC, LS, LH, LM, LV, LK, a, t, dt, y, ym, _ref(S, refs, a, i + 1.0) if i < last else ym, x)
        step = S[a, S_STEP]
        S[a, S_REF_I] = i + step if i + step <= last else last
    else:
        _law(S, LP, LC, LS, LH, LM, LV, LK, a, t, dt, y, ym, ym, x)
        u = (safe - x) / dt
    clamped = 0.0
    if u - u == 0.0:  # finite
        max_step = S[a, S_MAX_STEP]
        step = u * dt
        if step > max_step:
            step, clamped = max_step, 2.0
        elif step < -max_step:
            step, clamped = -max_step, 2.0
        cmd = x + step
        if mode == _SAFE and abs(safe - x) <= max_step:
            cmd = safe  # the last step lands exactly
        if cmd > S[a, S_HI]:
            cmd, clamped = S[a, S_HI], 3.0 if clamped == 2.0 else 1.0
        elif cmd < S[a, S_LO]:
            cmd, clamped = S[a, S_LO], 3.0 if clamped == 2.0 else 1.0
    else:
        cmd = x
    S[a, S_CMD] = cmd
    S[a, S_U] = u
    S[a, S_CLAMPED] = clamped
    S[a, S_YM_ROW] = ym


@loop_kernel
def _record(S, LS, ticks, seq, a, k, t, late_us, measured_at_s, write_ok):
    """After the write: the applied voltage, the ring row, the tick count."""
    if write_ok:
        S[a, S_X_V] = S[a, S_CMD]
    kind = S[a, S_LAW]
    z = LS[a, S_Z] if kind == LAW_FL else (LS[a, MS_Z] if kind == LAW_FL_MODE else math.nan)
    write_row(ticks, seq, a, k, t, measured_at_s, S[a, S_YM_ROW], S[a, S_Y], S[a, S_X_V], S[a, S_U], z,
              S[a, S_IN_STATUS], S[a, S_CLAMPED], late_us, S[a, S_STATE], S[a, S_RUN])
    S[a, S_TICKS] += 1.0


@loop_kernel
def setpoint_of(S, refs, a):
    """LoopCore.setpoint_nm: the reference at the current index (NaN during a voltage playback)."""
    if S[a, S_MODE] == _TRACK and S[a, S_PLAYBACK] != 0.0:
        return math.nan
    i = S[a, S_REF_I]
    last = S[a, S_REF_LAST]
    return _ref(S, refs, a, i if i < last else last)


@loop_kernel
def _publish_status(header, layout, S, refs, n, state, run, armed, t_s, missed, late_max_us, fault_axis, ticks,
                    finish_seq, compute_us):
    """The status fields of ``LoopSide.publish`` (layout: i0, i_fault_axis, j0, stride, many —
    state … late_max_us from header[i0] on, in the link's FIELDS order; fault_axis; on a stage of
    several (many), each axis's voltage_v, position_nm, setpoint_nm from header[j0 + a·stride]) —
    what ``Engine._publish`` gives the Python cores' publish, from S. finish_seq ≥ 0: first the
    tick's compute time [µs] in every axis's row of tick finish_seq (``ring.finish_tick``; the
    caller publishes the tick after).
    Called through ``publish_status`` by ``LoopSide.publish_stage``, inside its seqlock."""
    i0, i_fault_axis, j0, stride, many = layout[0], layout[1], layout[2], layout[3], layout[4] != 0
    if finish_seq >= 0.0:
        row = ticks[int(finish_seq) % ticks.shape[0]]
        for a in range(row.shape[0]):
            row[a, COMPUTE_COL] = compute_us
    if fault_axis != 0.0:
        fault = S[int(fault_axis) - 1, S_FAULT]
    else:
        fault = 0.0
        for a in range(n):
            if fault == 0.0 and S[a, S_FAULT] != 0.0:
                fault = S[a, S_FAULT]
    header[i0] = state
    header[i0 + 1] = fault
    header[i0 + 2] = run
    header[i0 + 3] = S[0, S_REF_I] if run != 0.0 else 0.0
    header[i0 + 4] = S[0, S_REF_LAST] if run != 0.0 else 0.0
    header[i0 + 5] = armed
    header[i0 + 6] = S[0, S_X_V]
    header[i0 + 7] = S[0, S_IN_Y]
    header[i0 + 8] = setpoint_of(S, refs, 0)
    header[i0 + 9] = t_s
    header[i0 + 10] = missed
    header[i0 + 11] = late_max_us
    header[i_fault_axis] = fault_axis
    if many:
        for a in range(n):
            j = j0 + a * stride
            header[j] = S[a, S_X_V]
            header[j + 1] = S[a, S_IN_Y]
            header[j + 2] = setpoint_of(S, refs, a)


# -- the two paths ---------------------------------------------------------------------------------

@loop_kernel
def _split_sense(S, refs, LP, LC, LS, LH, LM, LV, LK, n, k, t):
    """The split path's first call, after Python read every axis into S_IN_*: every axis sensed,
    the trip, every law and clamp (commands in S_CMD). Returns 1.0 when some axis has a fault."""
    for a in range(n):
        _sense(S, refs, a, k, S[a, S_IN_STATUS], S[a, S_IN_REASON], S[a, S_IN_Y])
    tripped = _trip_all(S, n)
    for a in range(n):
        _control(S, refs, LP, LC, LS, LH, LM, LV, LK, a, t)
    return tripped


@loop_kernel
def _split_record(S, LS, ticks, seq, n, k, t, late_us):
    """The split path's second call, after Python wrote every axis (S_W_OK, S_MEAS_T)."""
    for a in range(n):
        _record(S, LS, ticks, seq, a, k, t, late_us, S[a, S_MEAS_T], S[a, S_W_OK] != 0.0)
    _flags(S, n)
    S[0, S_N_SPLIT] += 1.0


@loop_kernel
def _flags(S, n):
    """S_DONE and S_ALL_SAFE of row 0 (LoopCore.track_done of axis 0; every axis's at_safe)."""
    S[0, S_DONE] = 1.0 if S[0, S_MODE] == _TRACK and S[0, S_REF_I] >= S[0, S_REF_LAST] else 0.0
    safe = 1.0
    for a in range(n):
        if S[a, S_X_V] != S[a, S_SAFE_V]:
            safe = 0.0
    S[0, S_ALL_SAFE] = safe


@loop_kernel
def _twin_tick(S, refs, LP, LC, LS, LH, LM, LV, LK, TPS, TC, TRING, TNOISE, TNST, TP, ticks, seq, n, k, t, late_us):
    """The fused path: the whole tick of every axis on the twin. Returns −1.0 (nothing done) when
    some axis's twin is not on its plain path or not started — the split path runs instead —
    else 1.0 when some axis has a fault, 0.0 when none."""
    for a in range(n):
        if TPS[a, twin.SIMPLE] != 1.0 or TPS[a, twin.STARTED] != 1.0:
            return -1.0
    for a in range(n):
        C = TC[a]
        code = twin.sim_read(C, TPS[a], TRING[a], TNOISE[a], TNST[a], t)
        S[a, S_IN_Y] = TPS[a, twin.POS_NM]  # the driver's position_nm, for the status
        _sense(S, refs, a, k, _ST_OK if code == 0 else _ST_ERROR, 0.0 if code == 0 else _R_SATURATED,
               S[a, S_IN_Y])
    tripped = _trip_all(S, n)
    for a in range(n):
        _control(S, refs, LP, LC, LS, LH, LM, LV, LK, a, t)
        v = S[a, S_CMD]
        ok = v - v == 0.0 and TPS[a, twin.V_LO] <= v <= TPS[a, twin.V_HI]  # Driver.write's checks
        if ok:
            twin.sim_write(TC[a], TPS[a], TRING[a], TNOISE[a], TNST[a], TP[a], t, v)
        _record(S, LS, ticks, seq, a, k, t, late_us, TPS[a, twin.READ_T], ok)
    _flags(S, n)
    S[0, S_N_FUSED] += 1.0
    return tripped


# -- the entry points: the stage's stacked float64 arrays are planes of one 3-D block -----------
# B[i] is stacked array i, shape (axes, width): one argument for eight (numba's dispatch costs ~25 ns
# an argument) and each a view by one index (a reshape inside a kernel costs as much again). Every
# plane is as wide as the widest (the noise block's): the rest of a row is unused.
B_LP, B_LC, B_LS, B_LH, B_LM, B_LV, B_LK, B_TPS, B_TNOISE, B_TP, N_PLANES = range(11)


@loop_kernel
def tick_split_sense(S, B, refs, n, k, t):
    """The split path's first call (``_split_sense``)."""
    return _split_sense(S, refs, B[B_LP], B[B_LC], B[B_LS], B[B_LH], B[B_LM], B[B_LV], B[B_LK], n, k, t)


@loop_kernel
def tick_split_record(S, B, ticks, seq, n, k, t, late_us):
    """The split path's second call (``_split_record``)."""
    _split_record(S, B[B_LS], ticks, seq, n, k, t, late_us)


@loop_kernel
def tick_twin(S, B, refs, TC, TRING, TNST, ticks, seq, n, k, t, late_us):
    """The fused path (``_twin_tick``)."""
    return _twin_tick(S, refs, B[B_LP], B[B_LC], B[B_LS], B[B_LH], B[B_LM], B[B_LV], B[B_LK], B[B_TPS], TC, TRING,
                      B[B_TNOISE], TNST, B[B_TP], ticks, seq, n, k, t, late_us)


@loop_kernel
def publish_status(S, header, layout, refs, n, state, run, armed, t_s, missed, late_max_us, fault_axis, ticks,
                   finish_seq, compute_us):
    """``_publish_status`` (15 arguments: a call of 20 or more makes a tuple that Python's free
    lists do not keep, an allocation a tick)."""
    _publish_status(header, layout, S, refs, n, state, run, armed, t_s, missed, late_max_us, fault_axis, ticks,
                    finish_seq, compute_us)


def planes(n: int, widths: list[int]) -> tuple[np.ndarray, list[np.ndarray]]:
    """One zeroed float64 block (len(widths), n, max width) and each plane's first ``width``
    columns (views: each row contiguous)."""
    B = np.zeros((len(widths), n, max(widths)))
    return B, [B[i, :, :w] for i, w in enumerate(widths)]
