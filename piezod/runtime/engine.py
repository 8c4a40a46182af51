"""The engine: drives the supervisor (piezod/runtime/supervisor.py) around the loop core.

One ``Engine`` owns a stage: for each axis a started driver, a controller and a loop core; a
clock and the loop's side of the link (piezod/runtime/link.py). All are given to it, so tests
build one in-process with test drivers and a stepped clock and call ``tick_once``
(tests/unit/runtime/test_supervisor.py). In the daemon it runs in the loop process
(``loop_main``), which builds them from the config and the driver registry. A single axis is a
stage of one.

Each tick (docs/architecture.md, "A tick"): wait for the clock → an emergency stop first →
a gap longer than ``safety.max_gap_s`` is a STALL → the armed run's start tick → every axis
senses (read, sensor and tracking checks) → a fault on any axis brings every axis to safe, in
this tick → every axis acts (control, clamp, write, record) → what the cores saw (a trip, the
run's end, streamed setpoints, the output at safe) → a posted command → commit the tick (every
axis's row at once), publish the status. Nothing here waits on the network, the disk, a lock or
another thread.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from piezod.config import DaemonConfig, axis_configs
from piezod.control import make_controller
from piezod.driver import Driver, create_driver
from piezod.errors import PiezodError
from piezod.model.loops import major_loop
from piezod.model.profile import load_profile
from piezod.runtime import rt
from piezod.runtime.clock import DriverClock, RealTimeClock, SteppedClock, wall_minus_perf_s
from piezod.runtime.compiled import CompiledStage, can_compile
from piezod.runtime.link import CommandRecord, LinkNames, LoopSide, attach
from piezod.runtime.loop import SAFE, LoopCore, SafetyLimits
from piezod.runtime.ring import finish_tick
from piezod.runtime.states import Command, Event, Fault, Refusal, State
from piezod.runtime.supervisor import Action, Decision, Ev, Situation, step

# causes of transitions (event field "cause")
CAUSE_COMMAND_BASE = 100  # + Command
CAUSE_RUN_DONE = 1
CAUSE_AT_SAFE = 2
CAUSE_FAULT = 3
CAUSE_ARMED_START = 4
CAUSE_STALL = 5
CAUSE_LOOP_DIED = 6
CAUSE_TEXT = {CAUSE_RUN_DONE: "trajectory finished", CAUSE_AT_SAFE: "output at the safe voltage",
              CAUSE_FAULT: "safety check", CAUSE_ARMED_START: "armed start time reached",
              CAUSE_STALL: "loop stalled", CAUSE_LOOP_DIED: "loop process died"}

SHUTDOWN_RAMP_S = 0.5
# states the tick compares with: an enum member read from its class makes an object each time
_FAULT, _RUNNING, _STREAMING, _STOPPING = State.FAULT, State.RUNNING, State.STREAMING, State.STOPPING
PARENT_CHECK_TICKS = 4096.0  # every this many ticks the loop checks that the daemon still lives


class AxisSetupError(PiezodError, RuntimeError):
    """One axis of a stage could not be set up (its profile, driver or controller); names the axis."""


def cause_text(cause: int) -> str:
    if cause >= CAUSE_COMMAND_BASE:
        return f"command {Command(cause - CAUSE_COMMAND_BASE).name.lower()}"
    return CAUSE_TEXT.get(cause, "")


def safety_limits(cfg: DaemonConfig, profile, caps) -> SafetyLimits:
    s = cfg.safety
    lo_v = max(caps.voltage_range_v[0], profile.voltage_range_v[0])
    hi_v = min(caps.voltage_range_v[1], profile.voltage_range_v[1])
    if s.position_limits_nm is None:
        y_lo, y_hi = major_loop(profile.params, *profile.voltage_range_v).reach_nm
        margin = 0.1 * (y_hi - y_lo)  # the reach is where the plate can be driven; allow 10 % past it
        limits = (y_lo - margin, y_hi + margin)
    else:
        limits = s.position_limits_nm
    dt = 1.0 / cfg.rate_hz
    return SafetyLimits(
        voltage_min_v=lo_v, voltage_max_v=hi_v, slew_v_per_s=s.slew_v_per_s,
        safe_voltage_v=caps.safe_voltage_v if s.safe_voltage_v is None else s.safe_voltage_v,
        position_limits_nm=limits, max_error_nm=s.max_error_nm,
        max_error_ticks=int(round(s.max_error_s / dt)), grace_ticks=int(round(s.grace_s / dt)),
        max_bad_readings=s.max_bad_readings, stale_ticks=s.stale_ticks, max_jump_nm=s.max_jump_nm,
    )


def build_controller(cfg: DaemonConfig, profile, dt_s: float):
    opts = {}
    if cfg.controller.kind == "fl":
        opts = {"lambda_per_s": cfg.controller.lambda_per_s,
                "allow_lambda_dt_above_1": cfg.controller.allow_lambda_dt_above_1}
    return make_controller(cfg.controller.kind, profile, dt_s, **opts)


@dataclass
class _Armed:
    run: int
    refs: list  # one reference per axis, in axis order
    start_tick: int
    playback: bool = False


def _per_axis(v) -> list:
    return list(v) if isinstance(v, list | tuple) else [v]


class Engine:
    """The state machine's executor around the stage's loop cores. driver, controller, profile:
    one each for a single axis, or lists in the stage's axis order (drivers opened and started)."""

    def __init__(self, cfg: DaemonConfig, link: LoopSide, driver, controller, profile, clock=None,
                 notes=None, compiled: bool | None = None) -> None:
        """clock: the loop's clock, or None to give it to ``run`` (a real-time clock is made after
        the set-up here, so that the set-up's time is not counted as missed ticks). compiled: run
        the compiled tick (piezod.runtime.compiled) — None: when ``realtime.compiled_tick`` is on
        and every axis's controller has a compiled law; False: the Python loop cores."""
        self.cfg = cfg
        self.link = link
        self.drivers: list[Driver] = _per_axis(driver)
        self.controllers = _per_axis(controller)
        profiles = _per_axis(profile)
        named = axis_configs(cfg)
        if not len(self.drivers) == len(self.controllers) == len(profiles) == len(named) == link.n_axes:
            raise ValueError(f"a stage of {len(named)} axes ({', '.join(n for n, _ in named)}) needs as many drivers, "
                             f"controllers, profiles and link axes, got {len(self.drivers)}, {len(self.controllers)}, "
                             f"{len(profiles)}, {link.n_axes}")
        self.axis_names = [n for n, _ in named]
        self.driver = self.drivers[0]
        self.controller = self.controllers[0]
        self.clock = clock
        self.notes = notes  # where the driver's own error text goes at a fault (a callable), or None
        self.dt = 1.0 / cfg.rate_hz
        self.axis_limits = [safety_limits(acfg, prof, drv.capabilities)
                            for (_, acfg), prof, drv in zip(named, profiles, self.drivers, strict=True)]
        self.limits = self.axis_limits[0]
        link.ring.block[:] = 0.0  # touch every page now: no page fault on the loop path later
        x0s = []
        for drv, ctl, lim in zip(self.drivers, self.controllers, self.axis_limits, strict=True):
            x0 = drv.voltage_v if math.isfinite(drv.voltage_v) else lim.safe_voltage_v
            # compile the controller's kernels now, not on the first tick of the first run
            ctl.update(0.0, self.dt, math.nan, 0.0, 0.0, x0)
            ctl.reset(x0, math.nan, self.dt)
            x0s.append(x0)
        peers = dict(zip(self.axis_names, self.drivers, strict=True))
        for name, drv in peers.items():
            drv.bind_stage(name, peers)  # the sim's cross-coupling; hardware needs nothing
        if compiled is None:
            compiled = cfg.realtime.compiled_tick and can_compile(self.controllers)
        self.stage: CompiledStage | None = None
        self.cores: list = []  # LoopCore, or CompiledCore: the same methods and properties
        if compiled:
            self.stage = CompiledStage(self.drivers, self.controllers, self.axis_limits, link.ring,
                                       link.reference_arena, self.dt, x0s)
            self.cores = list(self.stage.cores)
        else:
            for a, (drv, ctl, lim) in enumerate(zip(self.drivers, self.controllers, self.axis_limits, strict=True)):
                self.cores.append(LoopCore(drv, ctl, np.zeros(2), self.dt, lim, link.ring, x0_v=x0s[a], axis=a))
        self.core = self.cores[0]
        self._many = len(self.cores) > 1
        self._n_axes = len(self.cores)
        self._ring_ticks = link.ring.ticks
        for c in self.cores:
            c.safe()
        self.fault_axis = 0  # the faulted axis's index + 1 (0: the stage as a whole, or none)
        self.sit = Situation()
        self._state_code = float(self.sit.state)  # the status's state field, kept with sit
        self.run_num = 0  # the run in progress (0: none)
        self.armed: _Armed | None = None
        self.sp_tick = 0
        self.stream_timeout_ticks = int(math.ceil(cfg.safety.stream_timeout_s / self.dt))
        self.max_gap_ticks = int(math.ceil(cfg.safety.max_gap_s / self.dt))
        self.exit_by: int | None = None  # the tick by which the loop exits, safe or not (after shutdown)
        self.exit = False
        self.await_safe = False
        self.k = 0
        self.t = 0.0
        self.late_max_us = 0.0
        self.executed = 0.0
        self._parent_check_at = PARENT_CHECK_TICKS
        self._missed_seen = 0
        self._parent = os.getppid()
        self.t0_unix = getattr(clock, "t0_unix", None) or time.time()  # the clock's t = 0 when given one
        link.set("pid", os.getpid())
        link.set("volt_lo_v", self.limits.voltage_min_v)
        link.set("volt_hi_v", self.limits.voltage_max_v)
        self._publish()

    # -- events --------------------------------------------------------------------------------
    def emit(self, kind: Event, frm=0, to=0, cause=0, run=0, fault=0, t: float | None = None, unix: float = 0.0,
             arg: float = 0.0, axis: int = 0) -> None:
        self.link.emit(self.t if t is None else t, kind, frm, to, cause, run, fault, unix, arg, axis)

    def unix_of_tick(self, k: int) -> float:
        """The wall-clock time of tick k's deadline, on the mapping measured now (the host's wall clock
        may be slewed against the monotonic one since the loop started)."""
        t0_perf = getattr(self.clock, "t0_perf", None)
        if t0_perf is None:
            return self.t0_unix + k * self.dt
        return t0_perf + k * self.dt + wall_minus_perf_s()

    # -- the supervisor's decisions, carried out -------------------------------------------------
    def decide(self, ev: Ev, cause: int, fault: Fault = Fault.NONE, arg: float = 0.0, axis: int = 0) -> Decision:
        """axis: where the fault is (index + 1; 0: the stage as a whole). Every action applies to
        every axis of the stage: it is one mechanism."""
        return self.carry_out(step(self.sit, ev), ev, cause, fault, arg, axis)

    def carry_out(self, d: Decision, ev: Ev, cause: int, fault: Fault = Fault.NONE, arg: float = 0.0,
                  axis: int = 0) -> Decision:
        """Carry out the supervisor's decision ``d`` on ``ev`` (``step(self.sit, ev)``)."""
        if not d.taken:
            return d
        if Action.RECOVER in d.actions:
            for drv, c in zip(self.drivers, self.cores, strict=True):
                try:
                    drv.recover()
                except Exception as exc:  # noqa: BLE001 - the device's own error: refuse the reset, say why
                    self._note(f"driver: recover failed: {type(exc).__name__}: {exc}")
                    return Decision(self.sit, (), Refusal.FAILED)
                if math.isfinite(drv.voltage_v):
                    c.x_v = drv.voltage_v  # recover() drove the safe output itself
        frm = self.sit.state
        cores = self.cores
        run = self.run_num
        for a in d.actions:
            if a is Action.ARM:
                pass  # the caller set self.armed
            elif a is Action.CANCEL:
                if self.armed is not None:
                    self.emit(Event.RUN_ENDED, frm, frm, cause, self.armed.run, fault, axis=axis)
                self.armed = None
            elif a is Action.START:
                self._start_armed()
                run = self.run_num
            elif a is Action.END:
                self.emit(Event.RUN_ENDED, frm, frm, cause, self.run_num, fault, axis=axis)
                self._no_run()
            elif a is Action.FINISH:
                self.emit(Event.RUN_FINISHED, frm, d.situation.state, cause, self.run_num)
                self._no_run()
            elif a is Action.HOLD_SETPOINT:
                for core in cores:
                    sp = core.setpoint_nm  # NaN after a voltage playback (calibration): hold where it is
                    if sp != sp:
                        y = core.last_reading_nm
                        core.hold(y if y == y else 0.0, restart_grace=True)
                    else:
                        core.hold(sp, restart_grace=False)
            elif a is Action.HOLD_HERE:
                for core in cores:
                    y = core.last_reading_nm
                    core.hold(y if y == y else core.setpoint_nm, restart_grace=True)
                self.link.skip_setpoints()
                self.sp_tick = self.k
            elif a is Action.SAFE_RAMP:
                for core in cores:
                    core.safe()
                self.await_safe = True
            elif a is Action.SAFE_NOW:
                for core in cores:
                    core.safe(immediate=True)
                self.await_safe = True
            elif a is Action.CLEAR:
                for core in cores:
                    core.clear_fault()
                self.fault_axis = 0
            elif a is Action.WARN:
                self.emit(Event.STALL, frm, frm, cause, run, fault, arg=arg)
            elif a is Action.EXIT:
                self.exit = True
        to = d.situation.state
        if ev is Ev.SHUTDOWN and self.exit_by is None:
            self.exit_by = self.k + int(SHUTDOWN_RAMP_S / self.dt)
        if to is State.FAULT and fault is not Fault.NONE:
            if axis:
                cores[axis - 1].trip(fault)
            else:
                for core in cores:
                    core.trip(fault)
            self.fault_axis = axis
        self.sit = d.situation
        self._state_code = float(self.sit.state)
        for core in cores:
            core.state_code = int(to)
        if to is not frm or (to is State.FAULT and fault is not Fault.NONE and ev is not Ev.TRIP):
            self.emit(Event.STATE, frm, to, cause, run, fault if to is State.FAULT else 0, arg=arg,
                      axis=axis if to is State.FAULT else 0)
        return d

    def _start_armed(self) -> None:
        a = self.armed
        if a is None:
            raise RuntimeError("the supervisor started a run with none armed")
        self.armed = None
        self.run_num = a.run
        # the trajectory's t = 0 is the start tick's nominal time, even if that tick was missed
        start_tick = min(a.start_tick, self.k)
        for core, ref in zip(self.cores, a.refs, strict=True):
            core.track(ref, k0=start_tick, playback=a.playback)
            core.run_code = a.run
        self.emit(Event.RUN_STARTED, self.sit.state, State.RUNNING, CAUSE_ARMED_START, a.run,
                  t=start_tick * self.dt, unix=self.unix_of_tick(start_tick))

    def _no_run(self) -> None:
        self.run_num = 0
        for core in self.cores:
            core.run_code = 0

    def _note(self, text: str) -> None:
        if self.notes is not None:
            self.notes(text)

    # -- commands ------------------------------------------------------------------------------
    def on_command(self, rec: CommandRecord) -> Refusal:
        ev = Ev(int(rec.kind))
        d = step(self.sit, ev)  # the one decision: a run is armed only once it is taken
        if ev is Ev.RUN and d.taken:
            start_tick = self.k + 1  # commands are read after a tick: the run starts on the next one
            if rec.start_at == rec.start_at:  # a common start time (several stages)
                # the first tick whose deadline, on the wall clock as it reads now, is at or after start_at
                k_at = self.k + (rec.start_at - self.unix_of_tick(self.k)) / self.dt
                start_tick = max(start_tick, math.ceil(k_at - 1e-9))
            refs = [self.link.reference(rec.ref_half, rec.ref_n, a) for a in range(len(self.cores))]
            self.armed = _Armed(rec.run, refs, start_tick, rec.playback)
        return self.carry_out(d, ev, CAUSE_COMMAND_BASE + int(rec.kind),
                              Fault.ESTOP if ev is Ev.ESTOP else Fault.NONE).refusal

    # -- one tick ------------------------------------------------------------------------------
    def tick_once(self) -> None:
        link = self.link
        cores = self.cores
        clock = self.clock
        t = clock.wait()
        start = time.perf_counter()
        self.t = t
        self.k = k = (t / self.dt + 0.5) // 1.0  # a float, as every counter of the tick (piezod.runtime.loop)
        if link.estop_requested():
            self.decide(Ev.ESTOP, CAUSE_COMMAND_BASE + Command.ESTOP, Fault.ESTOP)
            self._publish()  # the status first: whoever sees the acknowledgement sees its effect
            link.ack_estop()
        missed = clock.missed
        if missed != self._missed_seen:
            if missed - self._missed_seen > self.max_gap_ticks:
                gap_s = (missed - self._missed_seen + 1) * self.dt
                self.decide(Ev.STALL, CAUSE_STALL, Fault.LOOP_STALL, arg=gap_s)
            self._missed_seen = missed
            link.set("missed_overrun", clock.missed_overrun)  # only when a deadline was missed
            link.set("missed_late_wake", clock.missed_late_wake)
            link.set("missed_host_stall", clock.missed_host_stall)
        if self.armed is not None and self.armed.start_tick <= k:
            self.decide(Ev.START_TIME, CAUSE_ARMED_START)
        late_us = clock.lateness_s * 1e6
        if late_us > self.late_max_us:
            self.late_max_us = late_us
        # the per-tick loops over the axes index with small ints: a `for` over a list makes an
        # iterator object, and the tick allocates nothing (piezod.runtime.loop)
        stage = self.stage
        if stage is not None:  # every axis in one compiled call (piezod.runtime.compiled)
            tripped = stage.tick(k, t, late_us)
        else:
            n = self._n_axes
            tripped = False
            a = 0
            while a < n:
                core = cores[a]
                core.sense(k, t)
                if core.fault:
                    tripped = True
                a += 1
            if tripped:  # the stage is one mechanism: every axis to safe in this very tick
                for core in cores:
                    if core.mode != SAFE:
                        core.safe()
            a = 0
            while a < n:
                cores[a].act(k, t, late_us)
                a += 1
        self._after_tick(tripped)
        if link.command_posted():
            rec = link.take_command()
            if rec is not None:
                verdict = self.on_command(rec)
                self._publish()  # the status first: whoever sees the acknowledgement sees its effect
                link.ack_command(verdict)
        self.executed += 1.0
        compute_us = (time.perf_counter() - start) * 1e6
        ring = link.ring
        if stage is not None:  # the rows' compute time and the status in one compiled call
            seq = ring.seq
            ring.seq = seq + 1.0  # the tick, every axis of it, published at once
            self._publish(seq, compute_us)
        else:
            finish_tick(self._ring_ticks, ring.seq, compute_us)  # each axis's row of this tick: its compute time
            ring.seq += 1.0  # the tick, every axis of it, published at once
            self._publish()
        if self.executed >= self._parent_check_at:
            self._parent_check_at += PARENT_CHECK_TICKS
            if os.getppid() != self._parent and not self.sit.exiting:
                self.decide(Ev.SHUTDOWN, CAUSE_COMMAND_BASE + Command.SHUTDOWN)  # the daemon died: output to safe

    def _after_tick(self, tripped: bool = True) -> None:
        """tripped: a core's check failed in this tick's sense (the only place a tick sets a fault)."""
        cores = self.cores
        st = self.sit.state
        if tripped and st is not _FAULT:
            for a, core in enumerate(cores):
                if core.fault != Fault.NONE:
                    text = core.driver.last_error
                    if text and core.fault == Fault.DRIVER_FAULT:  # the device's own words, once, at the fault
                        self._note(f"driver ({self.axis_names[a]}): {text}" if len(cores) > 1 else f"driver: {text}")
                    self.decide(Ev.TRIP, CAUSE_FAULT, core.fault, axis=a + 1)
                    break
        if self.sit.state is _FAULT:
            pass
        elif st is _RUNNING:
            stage = self.stage
            # every axis's reference has the same length: axis 0's end is the run's
            if stage.track_done if stage is not None else cores[0].track_done:
                self.decide(Ev.RUN_DONE, CAUSE_RUN_DONE)
        elif st is _STREAMING:
            sp = self.link.new_setpoint()
            if sp is not None:
                self.sp_tick = self.k
                cores[0].set_hold(sp)
                for a in range(1, len(cores)):
                    cores[a].set_hold(self.link.setpoint(a))
            elif self.k - self.sp_tick > self.stream_timeout_ticks:
                self.decide(Ev.TRIP, CAUSE_FAULT, Fault.STREAM_WATCHDOG)
        if self.stage is not None:  # the tick's own answer (nothing since has moved an output)
            all_safe = self.stage.all_at_safe
        else:
            a, n = 0, self._n_axes
            while a < n and cores[a].at_safe:
                a += 1
            all_safe = a == n
        if all_safe:  # every axis at its safe output
            if self.sit.state is _STOPPING or self.sit.exiting:
                self.decide(Ev.AT_SAFE, CAUSE_AT_SAFE)
            if self.await_safe:
                self.await_safe = False
                self.emit(Event.OUTPUT_SAFE, self.sit.state, self.sit.state, 0, 0, self._fault(), arg=cores[0].x_v)
        if self.exit_by is not None and self.k >= self.exit_by:
            self.exit = True

    def _fault(self) -> int:
        """The stage's fault: the faulted axis's, else the first axis's with one (all share a stage fault)."""
        cores = self.cores
        if self.fault_axis:
            return int(cores[self.fault_axis - 1].fault)
        a, n = 0, self._n_axes
        while a < n:  # per tick on a stage: small ints, no iterator object
            if cores[a].fault:
                return int(cores[a].fault)
            a += 1
        return 0

    def _publish(self, finish_seq: float = -1.0, compute_us: float = 0.0) -> None:
        """The status; finish_seq ≥ 0 (a compiled stage, at a tick's end): first that tick's rows'
        compute time (``ring.finish_tick``), in the same compiled call."""
        core = self.core
        stage = self.stage
        if stage is not None:  # every status field from one compiled call (piezod.runtime.compiled)
            self.link.publish_stage(stage, self._state_code, self.run_num,
                                    self.armed.run if self.armed is not None else 0, self.t,
                                    self.clock.missed if self.clock is not None else 0, self.late_max_us,
                                    self.executed, core.ring.seq, self.fault_axis, finish_seq, compute_us)
            return
        self.link.publish(int(self.sit.state), self._fault() if self.fault_axis or self._many else int(core.fault),
                          self.run_num, core.ref_i if self.run_num else 0,
                          core.ref_last if self.run_num else 0, self.armed.run if self.armed is not None else 0,
                          core.x_v, self.driver.position_nm, core.setpoint_nm, self.t,
                          self.clock.missed if self.clock is not None else 0,
                          self.late_max_us, self.executed, core.ring.seq, self.fault_axis, self.cores)

    def run(self, clock=None) -> None:
        if clock is not None:
            self.clock = clock
        self.t0_unix = getattr(self.clock, "t0_unix", self.t0_unix)
        self.link.set("t0_unix", self.t0_unix)
        self.link.set("ready", 1.0)
        while not self.exit:
            self.tick_once()

    def close(self) -> None:
        try:
            _close_all(self.drivers)  # stop() drives the safe output
        finally:
            for core in self.cores:
                v = core.driver.voltage_v
                core.x_v = v if math.isfinite(v) else core.x_v
            self._publish()
            self.link.set("exited", 1.0)


@contextlib.contextmanager
def _naming_axis(cfg: DaemonConfig, name: str) -> Iterator[None]:
    """A stage's set-up error as AxisSetupError naming the axis (a single axis's as it is)."""
    try:
        yield
    except Exception as exc:
        if cfg.axes:
            raise AxisSetupError(f"axis {name}: {type(exc).__name__}: {exc}") from exc
        raise


def _close_all(drivers) -> None:
    """Close every driver (each stop() drives its safe output), even when one of them fails."""
    first = None
    for drv in drivers:
        try:
            drv.close()
        except Exception as exc:  # noqa: BLE001 - the others must still be closed
            first = first or exc
    if first is not None:
        raise first


def make_clock(cfg: DaemonConfig, driver):
    dt = 1.0 / cfg.rate_hz
    kind = cfg.realtime.clock
    if kind == "stepped":
        return SteppedClock(dt)
    if kind == "driver":
        return DriverClock(driver, dt)
    return RealTimeClock(dt, cfg.realtime.spin_us)


def loop_main(cfg_data: dict, names: LinkNames, token, conn) -> None:
    """Entry point of the loop process (multiprocessing, spawn). ``conn`` is one-way, loop →
    daemon: set-up warnings, a driver's error text at a fault (never blocking: a full pipe drops
    it), and why the loop died."""
    # the daemon coordinates shutdown: a SIGINT from the terminal or a SIGTERM to the whole
    # cgroup must not kill the loop before it has brought the output to its safe value
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    link, blocks = attach(names, token)
    engine = None
    drivers = []
    collector = rt.QuietCollector(link)

    def note(text: str) -> None:
        try:
            conn.send(("warning", text))
        except (OSError, BlockingIOError):
            pass

    try:
        cfg = DaemonConfig.model_validate(cfg_data)
        for w in rt.apply(cfg.realtime.priority, cfg.realtime.cpu, cfg.realtime.lock_memory):
            note(w)
        profiles, controllers = [], []
        named = axis_configs(cfg)
        # every axis opened before any starts: the axes of one DAQ share its tasks, which are built
        # as the axes open and must not run yet (piezod_nidaqmx.device)
        for name, acfg in named:
            with _naming_axis(cfg, name):
                profile = load_profile(acfg.profile)
                driver = create_driver(acfg.driver)
                drivers.append(driver)
                driver.open(acfg.driver_config)
            profiles.append(profile)
            controllers.append(build_controller(acfg, profile, 1.0 / cfg.rate_hz))
        for (name, _), driver in zip(named, drivers, strict=True):
            with _naming_axis(cfg, name):
                driver.start()
        os.set_blocking(conn.fileno(), False)
        engine = Engine(cfg, link, drivers, controllers, profiles, notes=note)
        collector.start()  # no collection pauses the loop; one that runs anyway is counted
        engine.run(make_clock(cfg, drivers[0]))
    except BaseException as exc:  # noqa: BLE001 - report why the loop died, then let the daemon see it
        link.set("ready", -1.0)
        try:
            os.set_blocking(conn.fileno(), True)
            conn.send(("error", f"{type(exc).__name__}: {exc}", traceback.format_exc()))
        except OSError:
            pass
    finally:
        if engine is not None:
            engine.close()
        elif drivers:
            try:
                _close_all(drivers)
            except Exception:  # noqa: BLE001 - the set-up's error is the one reported
                pass
        link.set("exited", 1.0)
        collector.stop(restore=False)  # the process ends: nothing is left for the collector to do
        del engine, link, collector
        blocks.close()
