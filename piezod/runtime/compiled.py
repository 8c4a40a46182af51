"""The compiled tick: every axis of a stage sensed, checked, controlled, clamped and recorded in
one compiled call (numba, without its runtime: a call allocates nothing).

``piezod.runtime.loop.LoopCore`` is the same tick written in Python, one object per axis; it
stays the reference (tests/unit/runtime/test_compiled_tick.py runs both over the same inputs and
compares every ring column, fault and event bit for bit) and the path for a controller the
compiled tick does not know (a test double, a controller of a lab's own): the engine uses this
module when every axis's controller has a compiled law (``Controller.law_kind``: FL, FL with
mechanical modes, PI, open loop) and ``realtime.compiled_tick`` is on (the default).

Two ways through a tick, the same arithmetic:

* **fused** — every axis's driver is the digital twin (``Driver.twin_arrays``: the sim on its
  plain path, no fault, parameter step, coupling or carrier) and started: one call reads each
  axis (``piezod.model.twin.sim_read``), runs the checks, brings every axis to safe if one
  tripped, runs each law, clamps, writes (``twin.sim_write``) and writes each ring row.
* **split** — any other driver (a DAQ, a sim with a fault injected): Python reads every axis
  through the driver contract and leaves the result in the axis's row of S, one call runs the
  checks, the trip, the laws and the clamp, Python writes every axis, a second call records.

State: one float64 row per axis in ``S`` (the ``S_*`` columns: the loop core's state, its safety
limits and the tick's scratch), the controllers' state stacked in ``LawArrays`` and the twins'
in stacked arrays — most of them planes of one 3-D block (``planes``), so that a call passes one
array for ten; the controllers and drivers adopt their rows (``adopt_law_arrays``,
``adopt_twin_arrays``), so their Python methods — and ``CompiledCore``, the per-axis view the
engine drives between ticks — see what the compiled tick does. The status the tick publishes
comes from one call too (``publish_status``). Counters are floats, as in the Python core. A
stage of up to 4 axes: S's columns per axis keep every index a Python small int.
"""

from __future__ import annotations

import math

import numpy as np

from piezod.control.base import LAW_NONE, N_LAW_K, Controller, LawArrays
from piezod.driver import Driver, Reason, Status, TwinArrays
from piezod.model import twin
from piezod.runtime.loop import _OK, _STATUS_CODE, SafetyLimits
from piezod.runtime.ring import SampleRing
from piezod.runtime.states import Fault
from piezod.runtime.tickkernels import (
    _BIG,
    _HOLD,
    _SAFE,
    _TRACK,
    B_TPS,
    MAX_AXES,
    N_COLS,
    REF_HOLD,
    REF_RUN,
    S_ALL_SAFE,
    S_BAD,
    S_CMD,
    S_DONE,
    S_DT,
    S_ERR_RUN,
    S_FAULT,
    S_GRACE,
    S_HCOLS,
    S_HI,
    S_HOLD,
    S_HROWS,
    S_IN_REASON,
    S_IN_STATUS,
    S_IN_Y,
    S_K0,
    S_LAW,
    S_LO,
    S_MAX_BAD,
    S_MAX_ERR,
    S_MAX_ERR_TICKS,
    S_MAX_JUMP,
    S_MAX_STEP,
    S_MEAS_T,
    S_MODE,
    S_N_FUSED,
    S_N_SPLIT,
    S_NMODEL,
    S_PLAYBACK,
    S_PMAX,
    S_PMIN,
    S_REF_HALF,
    S_REF_I,
    S_REF_LAST,
    S_REF_SRC,
    S_RUN,
    S_SAFE_V,
    S_STALE,
    S_STALE_MAX,
    S_STATE,
    S_STEP,
    S_TICKS,
    S_TRACKED,
    S_W_OK,
    S_X_V,
    S_Y_LAST,
    planes,
    publish_status,
    setpoint_of,
    tick_split_record,
    tick_split_sense,
    tick_twin,
)

# -- the Python side ---------------------------------------------------------------------------------

_REASON_CODE = tuple(float(r) for r in Reason)
_FAULTS = tuple(Fault)


def _column(col: int, doc: str, writable: bool = False) -> property:
    """A float attribute of ``CompiledCore`` stored in column ``col`` of its axis's row of S."""

    def get(self: CompiledCore) -> float:
        return self._v[self._b + col]

    def put(self: CompiledCore, value: float) -> None:
        self._v[self._b + col] = value

    return property(get, put if writable else None, doc=doc)


def can_compile(controllers: list[Controller]) -> bool:
    """Whether every axis's controller has a compiled law (and the stage is small enough)."""
    return 0 < len(controllers) <= MAX_AXES and all(getattr(c, "law_kind", LAW_NONE) != LAW_NONE for c in controllers)


class CompiledCore:
    """Axis ``axis`` of a compiled stage, as the engine drives it between ticks: the same methods and
    properties as ``LoopCore`` (track, hold, set_hold, safe, trip, clear_fault; x_v, mode, fault,
    setpoint_nm, at_safe, track_done, …), on the axis's row of S."""

    def __init__(self, stage: CompiledStage, axis: int, driver: Driver, controller: Controller,
                 limits: SafetyLimits) -> None:
        self.stage = stage
        self.axis = axis
        self.driver = driver
        self.controller = controller
        self.limits = limits
        self.ring = stage.ring
        self.dt_s = stage.dt_s
        self._b = axis * N_COLS  # this axis's first column in the flat view (a small int)
        self._v = stage.Sv
        self._refs = stage.refs

    def _get(self, col: int) -> float:
        return self._v[self._b + col]

    def _put(self, col: int, value: float) -> None:
        self._v[self._b + col] = value

    # the fields the engine reads and sets: columns of the axis's row of S
    x_v = _column(S_X_V, "the output last applied [V]", writable=True)
    mode = _column(S_MODE, "TRACK, HOLD or SAFE (piezod.runtime.loop), as a float")
    state_code = _column(S_STATE, "the state recorded in the ring", writable=True)
    run_code = _column(S_RUN, "the run recorded in the ring (0: none)", writable=True)
    ref_i = _column(S_REF_I, "the reference index reached")
    ref_last = _column(S_REF_LAST, "the reference's last index")
    ticks = _column(S_TICKS, "ticks run")

    @property
    def fault(self) -> Fault:
        return _FAULTS[int(self._v[self._b + S_FAULT])]

    # -- modes, set between ticks (LoopCore's) ---------------------------------------------------
    def track(self, setpoints_nm: np.ndarray, k0: int | None = None, playback: bool = False) -> None:
        """Follow setpoints_nm — a reference in the link's arena (``LoopSide.reference``: this axis's
        row of one half, from its start) — from clock tick k0 (default: the next tick)."""
        half = self.stage.half_of(setpoints_nm, self.axis)
        self._put(S_PLAYBACK, 1.0 if playback else 0.0)
        self._put(S_REF_SRC, REF_RUN)
        self._put(S_REF_HALF, float(half))
        self._put(S_REF_LAST, float(setpoints_nm.size - 1))
        self._put(S_REF_I, 0.0)
        self._put(S_K0, math.nan if k0 is None else float(k0))
        self._put(S_STEP, 1.0)
        self._put(S_TRACKED, 0.0)
        self._put(S_MODE, _TRACK)

    def hold(self, setpoint_nm: float, restart_grace: bool = True) -> None:
        self._put(S_HOLD, setpoint_nm)
        self._put(S_REF_SRC, REF_HOLD)
        self._put(S_REF_LAST, 1.0)
        self._put(S_REF_I, 0.0)
        self._put(S_STEP, 0.0)
        if restart_grace:
            self._put(S_TRACKED, 0.0)
        self._put(S_MODE, _HOLD)

    def set_hold(self, setpoint_nm: float) -> None:
        self._v[self._b + S_HOLD] = setpoint_nm

    def safe(self, immediate: bool = False) -> None:
        self._put(S_MODE, _SAFE)
        if immediate:
            safe_v = self._get(S_SAFE_V)
            if self.driver.write(self._get(S_TICKS) * self.dt_s, self.dt_s, safe_v).status is Status.OK:
                self._put(S_X_V, safe_v)

    @property
    def at_safe(self) -> bool:
        return self._v[self._b + S_X_V] == self._v[self._b + S_SAFE_V]

    @property
    def track_done(self) -> bool:
        return self._v[self._b + S_MODE] == _TRACK and self._v[self._b + S_REF_I] >= self._v[self._b + S_REF_LAST]

    @property
    def setpoint_nm(self) -> float:
        return setpoint_of(self.stage.S, self._refs, self.axis)

    @property
    def last_reading_nm(self) -> float:
        return self._v[self._b + S_Y_LAST]

    def trip(self, reason: Fault) -> None:
        if self._get(S_FAULT) == 0.0:
            self._put(S_FAULT, float(reason))
        self._put(S_MODE, _SAFE)

    def clear_fault(self) -> None:
        for col in (S_FAULT, S_BAD, S_STALE, S_ERR_RUN):
            self._put(col, 0.0)
        self._put(S_Y_LAST, math.nan)


class CompiledStage:
    """The compiled tick of a stage: S, the stacked controller and twin arrays, one ``CompiledCore``
    per axis (``cores``), and ``tick``. Built by the engine from the started drivers, the controllers
    (each ``law_kind`` not LAW_NONE: ``can_compile``), the safety limits and the link's ring and
    reference arena (refs: shape (axes, 2, capacity))."""

    def __init__(self, drivers: list[Driver], controllers: list[Controller], limits: list[SafetyLimits],
                 ring: SampleRing, refs: np.ndarray, dt_s: float, x0_v: list[float]) -> None:
        n = len(drivers)
        if not can_compile(controllers) or not len(limits) == len(x0_v) == n == ring.n_axes:
            raise ValueError("a compiled stage needs 1 to 4 axes, each with a compiled law")
        self.n = n
        self.dt_s = float(dt_s)
        self.ring = ring
        self.refs = refs
        self.drivers = drivers
        twins = self._twins(drivers)
        self._twin = twins is not None
        shapes = [c.law_shape for c in controllers]
        n_model = max([sh.n_model for sh in shapes] + [1])
        t0 = twins[0] if twins is not None else None
        p_max = twins[0].C.shape[1] if twins is not None else 1  # every twin's (_twins)
        self.S = np.zeros((n, N_COLS))
        self.Sv = self.S.data.cast("B").cast("d")
        self.B, views = planes(n, [
            7, max(sh.c_len for sh in shapes) + 1, max(sh.s_len for sh in shapes) + 1,
            max(sh.hist_rows * sh.hist_cols for sh in shapes) + 1, 3 * n_model * n_model, 8 * n_model, N_LAW_K,
            t0.ps.size if t0 is not None else twin.N_PS, t0.noise.size if t0 is not None else 2,
            t0.p.size if t0 is not None else 7])
        lp, lc, ls, lh, lm, lv, lk, self.TPS, self.TNOISE, self.TP = views
        self.laws = LawArrays(p=lp, c=lc, s=ls, hist=lh, mats=lm, vecs=lv, k=lk)
        self.TC = np.zeros((n, t0.C.shape[0] if t0 is not None else 5, p_max), dtype=np.complex128)
        self.TRING = np.zeros((n, *t0.ring.shape) if t0 is not None else (n, 4, 2))
        self.TNST = np.zeros((n, *t0.nstate.shape) if t0 is not None else (n, 4), dtype=np.uint64)
        for a, (ctl, lim, x0) in enumerate(zip(controllers, limits, x0_v, strict=True)):
            self._init_row(a, ctl, lim, x0)
            self.S[a, S_IN_Y] = drivers[a].position_nm
            ctl.adopt_law_arrays(self.laws, a)
        if twins is not None:
            for a, d in enumerate(drivers):
                d.adopt_twin_arrays(TwinArrays(self.TPS[a], self.TC[a], self.TRING[a], self.TNOISE[a],
                                               self.TNST[a], self.TP[a]))
        self._mirrors = tuple(m for m in (d.twin_mirror() for d in drivers) if m is not None) if self._twin else ()
        self._n_mirrors = len(self._mirrors)
        self._ticks = self.ring.ticks
        self.cores = [CompiledCore(self, a, drv, ctl, lim)
                      for a, (drv, ctl, lim) in enumerate(zip(drivers, controllers, limits, strict=True))]
        self._warm_up()

    def _init_row(self, a: int, ctl: Controller, lim: SafetyLimits, x0_v: float) -> None:
        row = self.S[a]
        pl = lim.position_limits_nm
        row[S_X_V] = x0_v
        row[S_K0] = math.nan
        row[S_Y_LAST] = math.nan
        row[S_MODE] = _TRACK  # as LoopCore: tracking [0, 0] until the engine sends it to safe
        row[S_REF_SRC] = REF_HOLD
        row[S_REF_LAST] = 1.0
        row[S_STEP] = 1.0
        row[S_MAX_STEP] = lim.slew_v_per_s * self.dt_s
        row[S_LO], row[S_HI], row[S_SAFE_V] = lim.voltage_min_v, lim.voltage_max_v, lim.safe_voltage_v
        row[S_PMIN], row[S_PMAX] = (-math.inf, math.inf) if pl is None else pl
        row[S_MAX_ERR] = math.inf if lim.max_error_nm is None else lim.max_error_nm
        row[S_GRACE] = lim.grace_ticks
        row[S_MAX_BAD] = _BIG if lim.max_bad_readings is None else lim.max_bad_readings
        row[S_STALE_MAX] = _BIG if not lim.stale_ticks else lim.stale_ticks
        row[S_MAX_JUMP] = math.inf if lim.max_jump_nm is None else lim.max_jump_nm
        row[S_MAX_ERR_TICKS] = lim.max_error_ticks
        row[S_DT] = self.dt_s
        row[S_LAW] = ctl.law_kind
        sh = ctl.law_shape
        row[S_HROWS], row[S_HCOLS], row[S_NMODEL] = sh.hist_rows, sh.hist_cols, sh.n_model

    @staticmethod
    def _twins(drivers: list[Driver]) -> list[TwinArrays] | None:
        """Every driver's twin arrays when every driver is a twin of one layout — the same arrays'
        shapes, so the same number of poles (modes) on every axis — else None (the split path)."""
        arrays = [d.twin_arrays() for d in drivers]
        first = arrays[0]
        if first is None or any(ta is None or ta.ps.shape != first.ps.shape or ta.ring.shape != first.ring.shape
                                or ta.noise.shape != first.noise.shape or ta.C.shape != first.C.shape
                                for ta in arrays):
            return None
        return [ta for ta in arrays if ta is not None]

    def _warm_up(self) -> None:
        """Compile (or load from numba's cache) every kernel of the tick now, on copies: not on the
        first tick of the first run."""
        S, B, n = self.S.copy(), self.B.copy(), self.n
        S[:, S_MODE] = _SAFE
        ticks = np.zeros_like(self.ring.ticks)
        refs = np.zeros_like(self.refs)
        tick_split_sense(S, B, refs, n, 0.0, 0.0)
        tick_split_record(S, B, ticks, 0.0, n, 0.0, 0.0, 0.0)
        publish_status(S, np.zeros(64), np.array([7, 30, 40, 4, 1]), refs, n, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                       ticks, 0.0, 0.0)
        if self._twin:
            B[B_TPS, :, twin.SIMPLE] = 0.0  # returns at once: nothing of the copies is touched
            tick_twin(S, B, refs, self.TC.copy(), self.TRING.copy(), self.TNST.copy(), ticks, 0.0, n, 0.0, 0.0, 0.0)

    def half_of(self, ref: np.ndarray, axis: int) -> int:
        """Which half of the arena ``ref`` is (axis ``axis``'s row, from its start)."""
        addr = ref.__array_interface__["data"][0]
        for half in (0, 1):
            if addr == self.refs[axis, half].__array_interface__["data"][0] and ref.strides == self.refs.strides[2:]:
                return half
        raise ValueError("a compiled core follows references in the link's arena (LoopSide.reference) only")

    def publish(self, header: np.ndarray, layout: np.ndarray, state: float, run: float, armed: float, t_s: float,
                missed: float, late_max_us: float, fault_axis: float, finish_seq: float = -1.0,
                compute_us: float = 0.0) -> None:
        """``_publish_status`` (above) on this stage; layout: the link's (i0, i_fault_axis, j0, stride, many)."""
        publish_status(self.S, header, layout, self.refs, self.n, state, run, armed, t_s, missed, late_max_us,
                       fault_axis, self._ticks, finish_seq, compute_us)

    @property
    def ticks_by_path(self) -> tuple[int, int]:
        """(fused, split): how many ticks ran each way (not on the tick's path: tests, diagnostics)."""
        return int(self.S[0, S_N_FUSED]), int(self.S[0, S_N_SPLIT])

    @property
    def track_done(self) -> bool:
        """Axis 0's track_done after the last tick (``_flags``)."""
        return self.Sv[S_DONE] != 0.0

    @property
    def all_at_safe(self) -> bool:
        """Every axis at its safe output after the last tick (``_flags``)."""
        return self.Sv[S_ALL_SAFE] != 0.0

    def tick(self, k: float, t: float, late_us: float) -> bool:
        """One tick of every axis; True when some axis has a fault (every axis then at safe)."""
        n = self.n
        if self._twin:
            # explicit arguments: a call with *args builds a list whose buffer is an allocation
            r = tick_twin(self.S, self.B, self.refs, self.TC, self.TRING, self.TNST, self._ticks, self.ring.seq, n, k,
                          t, late_us)
            if r >= 0.0:
                j = 0
                while j < self._n_mirrors:  # small ints, no iterator object
                    self._mirrors[j]()
                    j += 1
                return r != 0.0
        v = self.Sv
        dt = self.dt_s
        drivers = self.drivers
        a = 0
        while a < n:
            drv = drivers[a]
            res = drv.read(t, dt)
            b = a * N_COLS
            v[b + S_IN_STATUS] = _STATUS_CODE[res.status]
            v[b + S_IN_REASON] = _REASON_CODE[res.reason]
            v[b + S_IN_Y] = drv.position_nm
            a += 1
        tripped = tick_split_sense(self.S, self.B, self.refs, n, k, t)
        a = 0
        while a < n:
            drv = drivers[a]
            b = a * N_COLS
            v[b + S_W_OK] = 1.0 if drv.write(t, dt, v[b + S_CMD]).status is _OK else 0.0
            v[b + S_MEAS_T] = drv.measured_at_s
            a += 1
        tick_split_record(self.S, self.B, self.ring.ticks, self.ring.seq, n, k, t, late_us)
        return tripped != 0.0
