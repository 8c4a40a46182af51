"""The loop core: one tick = read → sensor checks → setpoint → controller → safety clamp →
write → record (docs/architecture.md, "A tick").

The same core runs under every clock, its ``sense`` then ``act`` driven by the daemon's engine
(``piezod.runtime.engine``): the stepped clock in lockstep simulation and tests, the real-time
clock in the daemon. It never touches the network, the disk or a lock, and
allocates nothing in steady state (tests/unit/runtime/test_loop_allocations.py): Python floats
come from the interpreter's free list, but a Python int above 256 and a numpy scalar are new
objects, so the tick's counters and indices (tick k, the reference index, ``ticks``) are floats,
and arrays are indexed by compiled kernels (``ref_at``, ``piezod.runtime.ring.write_row``) or
through float64 memoryviews, never from Python with ``a[i]``.

Modes (set by the daemon's state machine between ticks):

* ``TRACK``: the reference array is followed one sample per tick (a run);
* ``HOLD``: a fixed setpoint (holding, and streaming — the daemon rewrites it as setpoints come);
* ``SAFE``: no control; the output moves to the safe voltage at the slew limit, or at once
  after an emergency stop. The controller is still called (and ignored) so that its observer
  keeps following the applied voltage.

Safety envelope (``SafetyLimits``): every command is clamped to the voltage range and to
|Δx| ≤ slew·dt (the range wins); a non-finite u holds the voltage. The sensor checks — no valid
reading for more than ``max_bad_readings`` ticks, the same reading for more than ``stale_ticks``,
outside ``position_limits_nm``, a jump above ``max_jump_nm``, saturation reported by the driver,
a driver FAULT — and the tracking check (|y − y_m| above ``max_error_nm`` for more than
``max_error_ticks``, after ``grace_ticks`` from the start of tracking) switch to SAFE in the same
tick and leave the reason in ``fault``. A check set to None is off.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezod.control.base import Controller
from piezod.driver import Driver, Reason, Status
from piezod.model.kernels import loop_kernel
from piezod.runtime.ring import COLUMNS, SampleRing, write_row
from piezod.runtime.states import Fault

DEFAULT_SLEW_V_PER_S = 20_000.0  # 20 V/ms: a common piezo amplifier's small-signal slew

TRACK, HOLD, SAFE = 0, 1, 2


@dataclass(frozen=True)
class SafetyLimits:
    """voltage_min_v, voltage_max_v [V]; slew_v_per_s [V/s]; the checks (None = off)."""

    voltage_min_v: float
    voltage_max_v: float
    slew_v_per_s: float = DEFAULT_SLEW_V_PER_S
    safe_voltage_v: float = 0.0
    position_limits_nm: tuple[float, float] | None = None
    max_error_nm: float | None = None
    max_error_ticks: int = 20
    grace_ticks: int = 100
    max_bad_readings: int | None = None
    stale_ticks: int | None = None
    max_jump_nm: float | None = None


_OK = Status.OK  # an enum member read from its class makes an object: read once, here
_STATUS_CODE = tuple(float(s) for s in Status)  # the ring's read_status column, by Status
_COMPUTE_COL = COLUMNS.index("compute_us")


@loop_kernel
def ref_at(ref, i):
    """ref[i] [nm] for a float index i (the loop's counters are floats: the module docstring)."""
    return ref[int(i)]


class LoopCore:
    """Binds a started driver, a controller, the reference and the safety limits."""

    def __init__(self, driver: Driver, controller: Controller, setpoints_nm: np.ndarray, dt_s: float,
                 limits: SafetyLimits, ring: SampleRing, x0_v: float = 0.0, axis: int = 0) -> None:
        """axis: this axis's index in the stage (its row in each tick of the ring)."""
        self.driver = driver
        self.axis = int(axis)
        self._n_axes = ring.n_axes
        self.controller = controller
        self.dt_s = float(dt_s)
        self.limits = limits
        self.ring = ring
        self._ring_ticks = ring.ticks
        self.x_v = float(x0_v)
        self._max_step = limits.slew_v_per_s * self.dt_s
        self._lo = limits.voltage_min_v
        self._hi = limits.voltage_max_v
        self._safe = limits.safe_voltage_v
        pl = limits.position_limits_nm
        self._pmin, self._pmax = (-math.inf, math.inf) if pl is None else pl
        self._max_err = math.inf if limits.max_error_nm is None else limits.max_error_nm
        self._grace = limits.grace_ticks
        self._max_bad = 1 << 62 if limits.max_bad_readings is None else limits.max_bad_readings
        self._stale_max = 1 << 62 if not limits.stale_ticks else limits.stale_ticks
        self._max_jump = math.inf if limits.max_jump_nm is None else limits.max_jump_nm
        self.ticks = 0.0
        self._k0: int | None = None
        self.fault = Fault.NONE
        self.state_code = 0
        self.run_code = 0
        self._bad = 0
        self._stale = 0
        self._err_run = 0
        self._y_last = math.nan
        self._y, self._i_tick, self._status = math.nan, 0.0, 0  # what sense() leaves for act()
        self._hold = np.zeros(2)
        self.track(setpoints_nm)

    # -- modes, set between ticks --------------------------------------------------------------
    def track(self, setpoints_nm: np.ndarray, k0: int | None = None, playback: bool = False) -> None:
        """Follow setpoints_nm from clock tick k0 (default: the next tick): sample i belongs to tick
        k0 + i, so a skipped (missed) tick skips its sample and the trajectory keeps to the clock.

        playback: the array is a voltage path [V] applied open loop (the calibration excitation):
        tick i writes sample i + 1 (slew and voltage limits and every sensor check still apply; the
        controller still sees every tick, its observer following the applied voltage; no tracking
        error is judged and the recorded setpoint is NaN)."""
        self._playback = playback
        self.ref = np.ascontiguousarray(setpoints_nm, dtype=np.float64)
        self.ref_last = float(self.ref.size - 1)
        self.ref_i = 0.0
        self._k0 = k0
        self._step = 1
        self._tracked = 0
        self.mode = TRACK

    def hold(self, setpoint_nm: float, restart_grace: bool = True) -> None:
        self._hold[0] = self._hold[1] = setpoint_nm
        self.ref = self._hold
        self.ref_last = 1.0
        self.ref_i = 0.0
        self._step = 0
        if restart_grace:
            self._tracked = 0
        self.mode = HOLD

    def set_hold(self, setpoint_nm: float) -> None:
        """Move the held setpoint (streaming) without restarting anything."""
        self._hold[0] = self._hold[1] = setpoint_nm

    def safe(self, immediate: bool = False) -> None:
        """Bring the output to the safe voltage: at the slew limit, or at once."""
        self.mode = SAFE
        if immediate:
            if self.driver.write(self.ticks * self.dt_s, self.dt_s, self._safe).status is Status.OK:
                self.x_v = self._safe

    @property
    def at_safe(self) -> bool:
        return self.x_v == self._safe

    @property
    def track_done(self) -> bool:
        """True once the last reference sample has been the tick's reference."""
        return self.mode == TRACK and self.ref_i >= self.ref_last

    @property
    def setpoint_nm(self) -> float:
        if self.mode == TRACK and self._playback:
            return math.nan  # a voltage path has no position reference
        i = self.ref_i
        return ref_at(self.ref, i if i < self.ref_last else self.ref_last)

    @property
    def last_reading_nm(self) -> float:
        """The last valid reading [nm] (NaN before the first)."""
        return self._y_last

    def trip(self, reason: Fault) -> None:
        """A check made outside the tick (the stream watchdog, a stall) trips the same way."""
        self._set_fault(reason)

    def clear_fault(self) -> None:
        self.fault = Fault.NONE
        self._bad = self._stale = self._err_run = 0
        self._y_last = math.nan

    # -- the tick ------------------------------------------------------------------------------
    def _set_fault(self, reason: Fault) -> None:
        if self.fault == Fault.NONE:
            self.fault = reason
        self.mode = SAFE

    def tick(self, k: int, t: float, lateness_us: float = 0.0) -> None:
        """Run tick k at time t [s]; the row is written but not committed (see ``commit``)."""
        self.sense(k, t)
        self.act(k, t, lateness_us)

    def sense(self, k: int, t: float) -> None:
        """The tick's first half: read, the sensor checks, the tick's reference and the tracking
        check. A stage senses every axis before any acts, so that a fault on one axis brings all
        of them to safe in the same tick (``piezod.runtime.engine``)."""
        dt = self.dt_s
        drv = self.driver
        res = drv.read(t, dt)
        status = res.status
        y = drv.position_nm
        if status is not _OK or y - y != 0.0:  # a failed read, NaN or ±inf
            if status is Status.FAULT:
                self._set_fault(Fault.DRIVER_FAULT)
            elif res.reason is Reason.SENSOR_SATURATED:
                self._set_fault(Fault.SENSOR_SATURATED)
            y = math.nan
            self._bad += 1
            if self._bad > self._max_bad:
                self._set_fault(Fault.SENSOR_NONFINITE)
        else:
            self._bad = 0
            if y == self._y_last:
                self._stale += 1
                if self._stale > self._stale_max:
                    self._set_fault(Fault.SENSOR_STALE)
            else:
                self._stale = 0
                if abs(y - self._y_last) > self._max_jump:
                    self._set_fault(Fault.SENSOR_JUMP)
            if y < self._pmin or y > self._pmax:
                self._set_fault(Fault.SENSOR_OUT_OF_RANGE)
            self._y_last = y
        mode = self.mode
        i: float  # the tick's sample of the reference (the loop's counters are floats: the module docstring)
        if mode == TRACK:
            if self._k0 is None:
                self._k0 = k
            i = k - self._k0
            if i > self.ref_last:
                i = self.ref_last
        else:
            i = self.ref_i
        ym = ref_at(self.ref, i)
        if mode != SAFE and not (mode == TRACK and self._playback):
            if self._tracked <= self._grace:  # counts to the end of the grace, no further
                self._tracked += 1
            if y == y and abs(y - ym) > self._max_err and self._tracked > self._grace:
                self._err_run += 1
                if self._err_run > self.limits.max_error_ticks:
                    self._set_fault(Fault.TRACKING_ERROR)
            else:
                self._err_run = 0
        self._y = y
        self._ym = ym
        self._i_tick = i
        self._status = status

    def act(self, k: int, t: float, lateness_us: float = 0.0) -> None:
        """The tick's second half: the controller, the safety clamp, the write, the ring row."""
        dt = self.dt_s
        drv = self.driver
        y = self._y
        i = self._i_tick
        x = self.x_v
        mode = self.mode
        last = self.ref_last
        ym = self._ym
        if mode == TRACK and self._playback:
            self.controller.update(t, dt, y, y, y, x)  # its observer follows the applied voltage
            u = ((ref_at(self.ref, i + 1.0) if i < last else ym) - x) / dt
            self.ref_i = i + 1.0 if i < last else last
            ym = math.nan  # a voltage path has no position reference
        elif mode != SAFE:
            u = self.controller.update(t, dt, y, ym, ref_at(self.ref, i + 1.0) if i < last else ym, x)
            self.ref_i = i + self._step if i + self._step <= last else last
        else:
            # the controller still sees every tick (its observer follows the applied voltage);
            # the output ramps to the safe voltage whatever it asks
            self.controller.update(t, dt, y, ym, ym, x)
            u = (self._safe - x) / dt
        clamped = 0
        if u - u == 0.0:  # finite
            step = u * dt
            if step > self._max_step:
                step, clamped = self._max_step, 2
            elif step < -self._max_step:
                step, clamped = -self._max_step, 2
            cmd = x + step
            if self.mode == SAFE and abs(self._safe - x) <= self._max_step:
                cmd = self._safe  # the last step lands exactly: (safe − x)/dt·dt may miss it by an ulp
            if cmd > self._hi:
                cmd, clamped = self._hi, clamped | 1
            elif cmd < self._lo:
                cmd, clamped = self._lo, clamped | 1
        else:
            cmd = x
        if drv.write(t, dt, cmd).status is _OK:
            self.x_v = cmd
        write_row(self._ring_ticks, self.ring.seq, self.axis, k, t, drv.measured_at_s, ym, y, self.x_v, u,
                  self.controller.z, _STATUS_CODE[self._status], clamped, lateness_us, self.state_code, self.run_code)
        self.ticks += 1.0

    def commit(self, compute_us: float = 0.0, publish: bool = True) -> None:
        """Finish the row written by ``tick`` (its compute time) and, unless a stage publishes the
        tick itself once every axis has its row, publish it (seq + 1)."""
        r = self.ring
        r.ticks[int(r.seq) % r.capacity, self.axis, _COMPUTE_COL] = compute_us
        if publish:
            r.seq += 1.0
