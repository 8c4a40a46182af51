"""The loop process: the fixed-rate loop, the state machine and the safety envelope.

It owns the driver, the controller and the clock; it talks to the daemon only through shared
memory (``piezod.runtime.shm``) and a one-way command pipe, which it reads only after the
shared command counter says a command is complete in it — so it never waits on the network, the
disk, a lock or another thread's GIL.

State machine (every transition is an event with its cause):

========== ============================================ ===========================
from       on                                           to
========== ============================================ ===========================
idle       run (accepted)                               running
idle       stream                                       streaming
running    the trajectory's end                         holding (its last setpoint)
running,   hold                                         holding (the current setpoint)
streaming
running,   stop                                         stopping → idle (at the safe
streaming,                                              voltage, at the slew limit)
holding
holding    run / stream                                 running / streaming
any        a safety check fails                         fault (ramp to safe)
any        estop                                        fault (safe at once)
fault      reset                                        idle
any        shutdown (SIGTERM)                           stopping → exit
========== ============================================ ===========================
"""

from __future__ import annotations

import gc
import math
import os
import signal
import time
import traceback

import numpy as np

from piezod.config import DaemonConfig
from piezod.control import make_controller
from piezod.driver import create_driver
from piezod.model.loops import major_loop
from piezod.model.profile import load_profile
from piezod.runtime import rt
from piezod.runtime.clock import DriverClock, RealTimeClock, SteppedClock
from piezod.runtime.loop import SAFE, LoopCore, SafetyLimits
from piezod.runtime.ring import SampleRing
from piezod.runtime.shm import (
    EVENT_CAPACITY,
    H_ACK_RESULT,
    H_ACK_SEQ,
    H_CMD_SEQ,
    H_EVENT_SEQ,
    H_EXITED,
    H_FAULT,
    H_HEARTBEAT,
    H_LATE_MAX_US,
    H_MISSED,
    H_PID,
    H_POSITION,
    H_READY,
    H_RUN,
    H_RUN_I,
    H_RUN_N,
    H_RUN_START_TICK,
    H_SAMPLE_SEQ,
    H_SETPOINT,
    H_SP_NM,
    H_SP_SEQ,
    H_STATE,
    H_T,
    H_T0_UNIX,
    H_TICKS,
    H_VOLTAGE,
    MappedBlock,
    SharedBlocks,
)
from piezod.runtime.states import ACCEPTS, Command, Event, Fault, Refusal, State

# causes of transitions (event field 5)
CAUSE_COMMAND_BASE = 100  # + Command
CAUSE_RUN_DONE = 1
CAUSE_AT_SAFE = 2
CAUSE_FAULT = 3
CAUSE_ARMED_START = 4

SHUTDOWN_RAMP_S = 0.5


def safety_limits(cfg: DaemonConfig, profile, caps) -> SafetyLimits:
    s = cfg.safety
    lo_v = max(caps.voltage_range_v[0], profile.voltage_range_v[0])
    hi_v = min(caps.voltage_range_v[1], profile.voltage_range_v[1])
    if s.position_limits_nm is None:
        y_lo, y_hi = major_loop(profile.params, *profile.voltage_range_v).reach_nm
        margin = 0.1 * (y_hi - y_lo)  # the reach is where the plate can be driven; allow 10 % past it
        limits = (y_lo - margin, y_hi + margin)
    else:
        limits = tuple(s.position_limits_nm)
    dt = 1.0 / cfg.rate_hz
    return SafetyLimits(
        voltage_min_v=lo_v, voltage_max_v=hi_v, slew_v_per_s=s.slew_v_per_s,
        safe_voltage_v=caps.safe_voltage_v if s.safe_voltage_v is None else s.safe_voltage_v,
        position_limits_nm=limits, max_error_nm=s.max_error_nm,
        max_error_ticks=int(round(s.max_error_s / dt)), grace_ticks=int(round(s.grace_s / dt)),
        max_bad_readings=s.max_bad_readings, stale_ticks=s.stale_ticks, max_jump_nm=s.max_jump_nm,
    )


class Engine:
    def __init__(self, cfg: DaemonConfig, blocks: SharedBlocks, conn) -> None:
        self.cfg = cfg
        self.blocks = blocks
        self.conn = conn
        self.dt = 1.0 / cfg.rate_hz
        self.profile = load_profile(cfg.profile)
        self.driver = create_driver(cfg.driver)
        caps = self.driver.open(cfg.driver_config)
        self.driver.start()
        opts = {}
        if cfg.controller.kind == "fl":
            opts = {"lambda_per_s": cfg.controller.lambda_per_s,
                    "allow_lambda_dt_above_1": cfg.controller.allow_lambda_dt_above_1}
        self.controller = make_controller(cfg.controller.kind, self.profile, self.dt, **opts)
        self.limits = safety_limits(cfg, self.profile, caps)
        x0 = float(getattr(self.driver, "voltage_v", self.limits.safe_voltage_v))
        # compile the controller's kernels now, not on the first tick of the first run
        self.controller.update(0.0, self.dt, math.nan, 0.0, 0.0, x0)
        self.controller.reset(x0, math.nan, self.dt)
        self.ring = SampleRing(blocks.capacity, buffer=blocks.samples_buf)
        self.core = LoopCore(self.driver, self.controller, np.zeros(2), self.dt, self.limits, self.ring, x0_v=x0)
        self.core.safe()
        self.state = State.IDLE
        self.run_num = 0
        self.run_ref = None
        self.run_shm = None
        self.pending = None  # (run_num, ref, start_tick)
        self.cmd_seen = 0
        self.sp_seen = 0
        self.sp_tick = 0
        self.stream_timeout_ticks = int(math.ceil(cfg.safety.stream_timeout_s / self.dt))
        self.shutdown_at = None
        self.exit = False
        self.await_safe = False
        self.k = 0
        self.late_max_us = 0.0
        self.t0_unix = time.time()
        self.t = 0.0  # the current tick's time [s]; self.k its index on the clock (gaps where missed)
        self.clock = None
        self.event_seq = 0
        h = blocks.h
        h[H_PID] = os.getpid()
        h[H_STATE] = self.state

    # -- events and transitions ----------------------------------------------------------------
    def emit(self, kind: Event, frm=0, to=0, cause=0, run=0, fault=0, t: float | None = None,
             unix: float = 0.0) -> None:
        ev = self.blocks.events
        i = self.event_seq % EVENT_CAPACITY
        self.event_seq += 1
        ev[i, :] = (self.event_seq, self.t if t is None else t, kind, frm, to, cause, run, fault, unix)
        self.blocks.h[H_EVENT_SEQ] = self.event_seq

    def unix_of_tick(self, k: int) -> float:
        """The wall-clock time of tick k's deadline, on the mapping measured now (the host's wall clock
        may be slewed against the monotonic one since the loop started)."""
        t0_perf = getattr(self.clock, "t0_perf", None)
        if t0_perf is None:
            return self.t0_unix + k * self.dt
        return time.time() - (time.perf_counter() - (t0_perf + k * self.dt))

    def go(self, to: State, cause: int, fault: Fault = Fault.NONE) -> None:
        if to in (State.FAULT, State.STOPPING):
            self.await_safe = True
        frm = self.state
        self.state = to
        self.core.state_code = int(to)
        h = self.blocks.h
        h[H_STATE] = to
        h[H_FAULT] = fault
        self.emit(Event.STATE, frm, to, cause, self.run_num if self.run_ref is not None else 0, fault)

    def end_run(self, kind: Event, cause: int, fault: Fault = Fault.NONE) -> None:
        if self.run_ref is None:
            return
        self.emit(kind, self.state, self.state, cause, self.run_num, fault)
        self.run_ref = None
        self.core.run_code = 0
        self.blocks.h[H_RUN] = 0

    # -- commands ------------------------------------------------------------------------------
    def poll_commands(self) -> None:
        h = self.blocks.h
        seq = int(h[H_CMD_SEQ])
        while self.cmd_seen < seq:
            msg = self.conn.recv()
            self.cmd_seen += 1
            result = self.handle(msg)
            h[H_ACK_RESULT] = result
            h[H_ACK_SEQ] = self.cmd_seen

    def handle(self, msg: tuple) -> Refusal:
        cmd = Command(msg[0])
        if self.state not in ACCEPTS[cmd] and not (cmd is Command.RUN and self.state is State.STOPPING):
            if self.state is State.FAULT:
                return Refusal.IN_FAULT
            if cmd in (Command.RUN, Command.STREAM):
                return Refusal.BUSY
            return Refusal.NOT_APPLICABLE
        cause = CAUSE_COMMAND_BASE + cmd
        core = self.core
        if cmd is Command.RUN:
            run_num, shm_name, n, start_at = msg[1], msg[2], msg[3], msg[4]
            # a common start time (several axes): the first tick whose nominal time is at or after it
            start_tick = self.k + 1  # commands are read after a tick: the run starts on the next one
            if start_at is not None:
                # the first tick whose deadline, on the wall clock as it reads now, is at or after start_at
                k_at = self.k + (start_at - self.unix_of_tick(self.k)) / self.dt
                start_tick = max(start_tick, math.ceil(k_at - 1e-9))
            block = MappedBlock(shm_name)
            ref = block.array(n)
            self.run_shm = block
            self.pending = (run_num, ref, start_tick)
        elif cmd is Command.STREAM:
            core.hold(self._here(), restart_grace=True)
            self.sp_seen = int(self.blocks.h[H_SP_SEQ])
            self.sp_tick = self.k
            self.go(State.STREAMING, cause)
        elif cmd is Command.HOLD:
            self.end_run(Event.RUN_ENDED, cause)
            core.hold(core.setpoint_nm, restart_grace=False)
            self.go(State.HOLDING, cause)
        elif cmd is Command.STOP:
            self.pending = None
            if self.state is not State.IDLE:
                self.end_run(Event.RUN_ENDED, cause)
                core.safe()
                self.go(State.STOPPING, cause)
        elif cmd is Command.ESTOP:
            self.pending = None
            core.safe(immediate=True)
            core.fault = Fault.ESTOP
            self.end_run(Event.RUN_ENDED, cause, Fault.ESTOP)
            self.go(State.FAULT, cause, Fault.ESTOP)
        elif cmd is Command.RESET:
            core.clear_fault()
            core.safe()
            self.go(State.IDLE, cause)
        elif cmd is Command.SHUTDOWN:
            self.pending = None
            self.end_run(Event.RUN_ENDED, cause)
            core.safe()
            self.shutdown_at = self.k
            if self.state is not State.FAULT:
                self.go(State.STOPPING, cause)
        return Refusal.OK

    def _here(self) -> float:
        y = self.core._y_last  # noqa: SLF001 - the last valid reading
        return y if y == y else self.core.setpoint_nm

    def start_pending(self, cause: int) -> None:
        run_num, ref, start_tick = self.pending
        self.pending = None
        self.run_num = run_num
        self.run_ref = ref
        h = self.blocks.h
        h[H_RUN] = run_num
        h[H_RUN_N] = ref.size - 1
        h[H_RUN_START_TICK] = self.k
        # the trajectory's t = 0 is the start tick's nominal time, even if that tick was missed
        start_tick = min(start_tick, self.k)
        self.core.track(ref, k0=start_tick)
        self.core.run_code = run_num
        self.emit(Event.RUN_STARTED, self.state, State.RUNNING, cause, run_num, t=start_tick * self.dt,
                  unix=self.unix_of_tick(start_tick))
        self.go(State.RUNNING, cause)

    # -- after each tick -----------------------------------------------------------------------
    def after_tick(self) -> None:
        core = self.core
        st = self.state
        if core.fault != Fault.NONE and st is not State.FAULT:
            text = getattr(self.driver, "last_error", "")
            if text:  # a driver's own words (NI-DAQmx's error text): sent once, at the fault
                self.conn.send(("warning", f"driver: {text}"))
            self.pending = None
            self.end_run(Event.RUN_ENDED, CAUSE_FAULT, core.fault)
            self.go(State.FAULT, CAUSE_FAULT, core.fault)
            return
        if st is State.RUNNING:
            self.blocks.h[H_RUN_I] = core.ref_i
            if core.track_done:
                self.emit(Event.RUN_FINISHED, st, State.HOLDING, CAUSE_RUN_DONE, self.run_num)
                self.run_ref = None
                core.run_code = 0
                self.blocks.h[H_RUN] = 0
                core.hold(core.setpoint_nm, restart_grace=False)
                self.go(State.HOLDING, CAUSE_RUN_DONE)
        elif st is State.STREAMING:
            h = self.blocks.h
            seq = int(h[H_SP_SEQ])
            if seq != self.sp_seen:
                self.sp_seen = seq
                self.sp_tick = self.k
                core.set_hold(h[H_SP_NM])
            elif self.k - self.sp_tick > self.stream_timeout_ticks:
                core.fault = Fault.STREAM_WATCHDOG
                core.mode = SAFE
                self.go(State.FAULT, CAUSE_FAULT, Fault.STREAM_WATCHDOG)
        elif st is State.STOPPING:
            if core.at_safe:
                self.go(State.IDLE, CAUSE_AT_SAFE)
        if self.await_safe and core.at_safe:
            self.await_safe = False
            self.emit(Event.OUTPUT_SAFE, self.state, self.state, 0, 0, core.fault)
        if self.shutdown_at is not None and (core.at_safe or self.k - self.shutdown_at > SHUTDOWN_RAMP_S / self.dt):
            self.exit = True

    # -- the loop ------------------------------------------------------------------------------
    def run(self, clock) -> None:
        h = self.blocks.h
        core = self.core
        perf = time.perf_counter
        parent = os.getppid()
        self.clock = clock
        self.t0_unix = clock.t0_unix
        h[H_T0_UNIX] = clock.t0_unix
        h[H_READY] = 1.0
        executed = 0
        dt = self.dt
        while not self.exit:
            t = clock.wait()
            start = perf()
            self.t = t
            self.k = int(t / dt + 0.5)
            if self.pending is not None and self.pending[2] <= self.k and self.state is not State.FAULT:
                self.start_pending(CAUSE_ARMED_START)  # an armed run starts on its tick, not after it
            late_us = clock.lateness_s * 1e6
            if late_us > self.late_max_us:
                self.late_max_us = late_us
            core.tick(self.k, t, late_us)
            self.after_tick()
            if h[H_CMD_SEQ] != self.cmd_seen:
                self.poll_commands()
            executed += 1
            h[H_HEARTBEAT] = executed
            h[H_VOLTAGE] = core.x_v
            h[H_POSITION] = self.driver.position_nm
            h[H_SETPOINT] = core.setpoint_nm
            h[H_T] = t
            h[H_MISSED] = clock.missed
            h[H_LATE_MAX_US] = self.late_max_us
            core.commit((perf() - start) * 1e6)
            h[H_SAMPLE_SEQ] = self.ring.seq
            h[H_TICKS] = executed
            if executed % 4096 == 0 and os.getppid() != parent and self.shutdown_at is None:
                self.handle((Command.SHUTDOWN,))  # the daemon died: bring the output to safe and end

    def close(self) -> None:
        try:
            self.driver.close()  # stop() drives the safe output
        finally:
            if self.run_shm is not None:
                self.run_shm.close()
            self.blocks.h[H_VOLTAGE] = self.core.x_v
            self.blocks.h[H_EXITED] = 1.0


def make_clock(cfg: DaemonConfig, driver):
    dt = 1.0 / cfg.rate_hz
    kind = cfg.realtime.clock
    if kind == "stepped":
        return SteppedClock(dt)
    if kind == "driver":
        return DriverClock(driver, dt)
    return RealTimeClock(dt, cfg.realtime.spin_us)


def loop_main(cfg_data: dict, names, conn) -> None:
    """Entry point of the loop process (multiprocessing, spawn). Set-up warnings and a fatal
    error go back over ``conn`` (before and after the loop, never during it)."""
    # the daemon coordinates shutdown: a SIGINT from the terminal or a SIGTERM to the whole
    # cgroup must not kill the loop before it has brought the output to its safe value
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    blocks = SharedBlocks.attach(names)
    engine = None
    try:
        cfg = DaemonConfig.model_validate(cfg_data)
        for w in rt.apply(cfg.realtime.priority, cfg.realtime.cpu, cfg.realtime.lock_memory):
            conn.send(("warning", w))
        engine = Engine(cfg, blocks, conn)
        # the loop makes no reference cycles: keep the collector from pausing it
        gc.collect()
        gc.freeze()
        gc.disable()
        engine.run(make_clock(cfg, engine.driver))
    except BaseException as exc:  # noqa: BLE001 - report why the loop died, then let the daemon see it
        blocks.h[H_READY] = -1.0
        try:
            conn.send(("error", f"{type(exc).__name__}: {exc}", traceback.format_exc()))
        except OSError:
            pass
    finally:
        if engine is not None:
            engine.close()
        blocks.h[H_EXITED] = 1.0
