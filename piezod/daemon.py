"""The daemon's own process: it holds the axis lock, starts and supervises the loop process,
serves the Zenoh API, fans out events, records runs and speaks systemd's notify protocol. It
never runs the loop: that process shares no GIL with the network and logging work done here
(docs/architecture.md).

Supervision (docs/safety.md): the serve thread wakes at once when the loop process ends (its
sentinel) and watches the loop's heartbeat. A dead loop, or one stalled longer than
``supervision.loop_dead_s`` (then killed), is a LOOP_DIED fault: the output is brought to its safe
value through the driver's recovery path (``Driver.safe_output``: a fresh instance opens the
device and drives the safe output), the fault is published (status, event, STATUS= line; WATCHDOG
pings stop), the run in progress is closed as faulted, and the daemon stays up in the fault state
(``supervision.on_loop_death: stay``, where ``reset`` starts a new loop) or exits 1 for systemd
to restart it (``exit``).
"""

from __future__ import annotations

import fcntl
import logging
import math
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from multiprocessing.connection import wait as wait_any
from pathlib import Path

import numpy as np

from piezod import __version__
from piezod.bus.codec import RequestError
from piezod.config import DaemonConfig, axis_configs, profiles_dir
from piezod.control.paths import NAMED as PLANE_KINDS
from piezod.control.paths import StagePath, stage_from_spec, validate_stage
from piezod.control.trajectory import TrajectoryError, from_spec, validate
from piezod.driver import driver_class
from piezod.errors import PiezodError
from piezod.model.profile import load_profile
from piezod.model.store import ProfileStore, StoreError
from piezod.runlog.index import RunIndex
from piezod.runtime.engine import CAUSE_LOOP_DIED, build_controller, cause_text, loop_main
from piezod.runtime.link import CommandRecord, Link
from piezod.runtime.lockstep import trajectory_limits
from piezod.runtime.notify import Notifier
from piezod.runtime.ring import COLUMNS
from piezod.runtime.runs import RunInfo, RunRegistry
from piezod.runtime.states import FAULT_TEXT, Command, Event, Fault, Refusal, State

log = logging.getLogger("piezod")

STARTUP_TIMEOUT_S = 60.0
SHUTDOWN_TIMEOUT_S = 1.2
SERVE_PERIOD_S = 0.005
COMMAND_TIMEOUT_S = 1.0  # the loop takes a command within this, or it is cancelled
TAKEN_TIMEOUT_S = 2.0  # once taken, the loop answers within this, or the command is reported stalled
ESTOP_TIMEOUT_S = 0.25  # an estop the loop does not acknowledge within this: the loop is killed, output safe
APPROACH_MIN_NM = 0.5  # a stage's path starting farther than this from an axis: an approach first
APPROACH_MIN_S = 0.02  # the approach lasts at least this
APPROACH_NM_PER_S = 10_000.0  # and no faster than 10 um/s on average
REFUSAL_CODE = {Refusal.BUSY: "busy", Refusal.IN_FAULT: "in_fault", Refusal.NOT_APPLICABLE: "not_applicable",
                Refusal.BAD_REQUEST: "bad_request", Refusal.FAILED: "failed"}
COMMANDS = {"stop": Command.STOP, "hold": Command.HOLD, "estop": Command.ESTOP, "reset": Command.RESET,
            "stream": Command.STREAM}
_LATE_COL = COLUMNS.index("lateness_us")


class AxisLockError(PiezodError, RuntimeError):
    """Another daemon holds this axis (the message names its pid)."""


class AxisLock:
    """One daemon per axis and runs directory: an exclusive flock on ``<runs_dir>/<axis>/piezod.lock``
    holding the owner's pid, taken before the driver is opened; the kernel drops it when the
    process ends, however it ends."""

    def __init__(self, runs_dir: str, axis: str) -> None:
        self.path = Path(runs_dir) / axis / "piezod.lock"
        self.fd: int | None = None

    def acquire(self) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise AxisLockError(f"runs_dir: cannot create {self.path}: {exc.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise AxisLockError(f"axis {self.path.parent.name!r} is already driven by piezod pid {owner} "
                                f"(lock {self.path}); stop it first or use another axis name") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self.fd = fd

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


class WarningLimiter:
    """At most one warning per kind per ``period_s``; the next one says how many were suppressed."""

    def __init__(self, period_s: float = 1.0) -> None:
        self.period_s = period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def admit(self, kind: str) -> int | None:
        """None: suppress this one; else how many were suppressed since the last admitted."""
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(kind, -math.inf) < self.period_s:
                self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
                return None
            self._last[kind] = now
            return self._suppressed.pop(kind, 0)


class LoopSamples:
    """The sample source the telemetry publisher and the run logger read (narrow: no Daemon)."""

    def __init__(self, daemon: Daemon) -> None:
        self._d = daemon
        self.dt = daemon.dt
        self.axes = tuple(daemon.axes)  # the stage's axis names, in the ring's order

    @property
    def capacity(self) -> int:
        return self._d.link.daemon.capacity

    @property
    def generation(self) -> int:
        """Changes when a new loop process (and a new ring) replaces a dead one."""
        return self._d.generation

    def seq(self) -> int:
        return self._d.link.daemon.sample_seq()

    def rows(self, start: int, end: int, axis: int = 0) -> np.ndarray:
        return self._d.link.daemon.rows(start, end, axis)

    def ticks(self, start: int, end: int) -> np.ndarray:
        """Every axis's samples of ticks [start, end): shape (n, axes, columns)."""
        return self._d.link.daemon.ticks(start, end)

    @property
    def t0_unix(self) -> float:
        return self._d.link.daemon.t0_unix

    def finished(self) -> bool:
        """True when no more samples will come from this loop (it has exited or died)."""
        return self._d.loop_dead or self._d.link.daemon.get("exited") == 1.0


class Daemon:
    def __init__(self, cfg: DaemonConfig) -> None:
        self.store = ProfileStore(profiles_dir(cfg))
        self.store_warning: str | None = None
        active = self.store.active()
        if active is not None:  # the store's choice (piezoctl profile use) outlives a restart
            try:
                self.store.usable(active)
                cfg = cfg.model_copy(update={"profile": str(self.store.path(active))})
            except StoreError as exc:
                self.store_warning = (f"the store's active profile {active!r} cannot be used ({exc.message}); "
                                      f"running the configured {cfg.profile!r}")
                log.error("%s", self.store_warning)
        self.active_name = active if self.store_warning is None else None
        self.cfg = cfg
        self.dt = 1.0 / cfg.rate_hz
        self.axis_cfgs = axis_configs(cfg)  # (name, effective config) per axis of the stage
        self.axes = [n for n, _ in self.axis_cfgs]
        self.stage = len(self.axes) > 1  # a stage of several axes (a single axis is a stage of one)
        self.axis_profiles = {}
        for name, acfg in self.axis_cfgs:
            try:
                self.axis_profiles[name] = load_profile(acfg.profile)
            except PiezodError as exc:
                if not self.stage:
                    raise
                raise type(exc)(f"axes.{name}.profile: {exc}") from None
        self.profile = self.axis_profiles[self.axes[0]]
        self.swapping = threading.Event()  # a planned loop restart (profile use): not a death
        self.model_drift: dict | None = None  # the last model_drift, until another profile is used
        self.calibration: dict | None = None  # the calibration in progress (status), or None
        self.cal_lock = threading.Lock()
        self.cal_logged: dict[str, threading.Event] = {}  # run_id → set when its recording is final
        self.cal_worker = None
        self.axis_limits = {name: trajectory_limits(self.axis_profiles[name], self.dt, acfg.safety.slew_v_per_s,
                                                    acfg.safety.position_limits_nm) for name, acfg in self.axis_cfgs}
        self.limits = self.axis_limits[self.axes[0]]
        self.driver_cls = None
        self.driver_classes = []  # per axis: the recovery path's class
        self.notifier = Notifier()
        self._cpu_warned: set[str] = set()
        self.stop_event = threading.Event()
        self.cmd_lock = threading.Lock()
        self.run_lock = threading.Lock()
        self.run_num = 0
        self.runs = RunRegistry()
        self.event_listeners = []
        self.link: Link | None = None
        self.proc = None
        self.conn = None
        self.bus = None
        self.logger = None
        self.repair = None
        self.lock = AxisLock(cfg.runs_dir, cfg.axis)
        self.started_wall = time.time()
        self.exit_code = 0
        self.last_voltage_v = math.nan
        self.loop_error: str | None = None
        self.loop_dead = False  # the loop process ended (or was killed): the output went through recovery
        self.dead_status: dict | None = None
        self.wedged_seq = 0  # a command the loop took and did not finish: no other command until it does
        self.warnings = WarningLimiter()
        self.death_lock = threading.Lock()  # one recovery, whoever sees the loop die first
        self.events_lock = threading.Lock()
        self.old_links: list[Link] = []  # links of dead loops: closed at shutdown (a reader may still hold a view)
        self.generation = 0  # loop processes started: consumers of the sample ring restart their cursor on a change
        self.index = None
        self.axis_controllers = {name: build_controller(acfg, self.axis_profiles[name], self.dt).describe()
                                 for name, acfg in self.axis_cfgs}
        self.controller_desc = self.axis_controllers[self.axes[0]]
        self.samples = None

    # -- start-up ------------------------------------------------------------------------------
    def start(self) -> None:
        """Lock the axis, open Zenoh (the port is checked before the driver opens), start the loop,
        then serve. Raises PiezodError for what the operator must fix (exit 2), RuntimeError when
        the loop failed to start (exit 1)."""
        self.lock.acquire()
        try:
            self.index = RunIndex(self.cfg.runs_dir, self.cfg.axis)
        except OSError as exc:
            raise AxisLockError(f"runs_dir: {self.cfg.runs_dir}: {exc.strerror}") from None
        # loaded now: the recovery path must not import
        self.driver_classes = [driver_class(acfg.driver) for _, acfg in self.axis_cfgs]
        self.driver_cls = self.driver_classes[0]
        from piezod.bus.server import BusServer

        self.samples = LoopSamples(self)
        self._off_loop_cpu()  # before any thread starts: what they start inherits the mask
        self.bus = BusServer(self.cfg, self, self.samples)  # opens the session: a taken port fails here
        sys.setswitchinterval(0.0005)  # a busy thread of this process holds the GIL for 0.5 ms, not 5
        self.start_loop()
        if self.cfg.rerun.enabled:
            # the logger reads the ring from here on before the API takes a run: every run is recorded
            from piezod.runlog.logger import RunLogger

            self.logger = RunLogger(self.cfg, self.index, self.samples, self.runs, self.run_properties,
                                    self.publish_event, watch=self.model_watch, on_logged=self.on_run_logged)
            self.event_listeners.append(self.logger.on_event)
            self.logger.start()
        self.bus.start()
        self.event_listeners.append(self.bus.publish_event)
        if self.cfg.rerun.enabled:
            # a crash's incomplete recordings get their footer in the background: READY does not wait
            self.repair = self.index.start_recovery(on_done=self._recovered)
        self._off_loop_cpu()  # and again: threads a library started from a thread of its own
        self.notifier.send("READY=1", f"STATUS={self.status_line()}", f"MAINPID={os.getpid()}")
        log.info("piezod %s axis %s ready: driver %s, profile %s, %s at %g Hz, loop pid %d",
                 __version__, self.cfg.axis, self.cfg.driver, self.profile.name, self.cfg.controller.kind,
                 self.cfg.rate_hz, int(self.link.daemon.get("pid")))

    def _off_loop_cpu(self) -> None:
        """With a dedicated loop core (realtime.cpu), every thread of the daemon's process runs
        elsewhere (docs/daemon.md#the-real-time-clock)."""
        if self.cfg.realtime.cpu is None:
            return
        from piezod.runtime import rt

        why = rt.keep_off_cpu(self.cfg.realtime.cpu)
        if why is not None and why not in self._cpu_warned:
            self._cpu_warned.add(why)
            log.warning("%s", why)

    def abort(self) -> None:
        """Undo a start that failed part way (nothing is left running, the lock is released)."""
        if self.proc is not None and self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=2)
            if not self.loop_dead:
                try:
                    self.safe_outputs()
                except Exception:  # noqa: BLE001
                    log.exception("recovery after a failed start")
        if self.bus is not None:
            self.bus.close()
        if self.conn is not None:
            self.conn.close()
        if self.link is not None:
            self.link.close()
        self.lock.release()
        self.notifier.close()

    def _recovered(self, run_ids) -> None:
        for run_id in run_ids:
            log.warning("run %s was cut short by a crash; its recording was given a footer", run_id)
            self.publish_event({"kind": "recording_repaired", "run_id": run_id,
                                "text": "cut short by a crash; the recording was given its footer"})

    def start_loop(self) -> None:
        """Create the link, spawn the loop process (which opens the driver) and wait for it to loop."""
        ctx = mp.get_context("spawn")
        capacity = int(self.cfg.ring_seconds * self.cfg.rate_hz)
        if self.link is not None:
            self.old_links.append(self.link)
        self.link = Link(capacity, ctx=ctx, n_axes=len(self.axes))
        self.generation += 1
        self.conn, child = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(target=loop_main, args=(self.cfg.model_dump(), self.link.names, self.link.token, child),
                                name=f"piezod-loop-{self.cfg.axis}", daemon=True)
        self.proc.start()
        child.close()
        self.loop_error = None
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        d = self.link.daemon
        while d.get("ready") == 0.0:
            self.drain_loop_messages()
            if not self.proc.is_alive() or time.monotonic() > deadline or self.stop_event.is_set():
                break
            wait_any([self.proc.sentinel, self.conn], 0.01)
        self.drain_loop_messages()
        if d.get("ready") != 1.0:
            if self.proc.is_alive():
                self.proc.kill()
            self.proc.join(timeout=5)
            raise RuntimeError(self.loop_error or "the loop process did not start")
        self.loop_dead = False
        self.dead_status = None
        self.wedged_seq = 0

    def safe_outputs(self) -> list[float]:
        """The recovery path, for every axis: a fresh driver instance opens the device and drives its
        safe output. Every axis is tried; the first failure is raised after (naming its axis)."""
        volts, failed = [], None
        for (name, acfg), cls in zip(self.axis_cfgs, self.driver_classes, strict=True):
            try:
                volts.append(cls.safe_output(acfg.driver_config))
            except Exception as exc:  # noqa: BLE001 - the other axes still get their safe output
                volts.append(math.nan)
                failed = failed or (name, exc)
        if failed is not None:
            name, exc = failed
            if not self.stage:
                raise exc
            raise RuntimeError(f"axis {name}: {type(exc).__name__}: {exc}") from exc
        return volts

    def run_properties(self) -> dict:
        props = {"profile": self.profile.name, "profile_file": self.cfg.profile, "profile_store_name": self.active_name,
                 "controller": self.controller_desc, "driver": self.cfg.driver,
                 "driver_config": self.cfg.driver_config, "rate_hz": self.cfg.rate_hz, "stage": self.cfg.axis,
                 "axes": list(self.axes)}
        if self.stage:
            props["axis_config"] = {name: {"profile": self.axis_profiles[name].name, "profile_file": acfg.profile,
                                           "controller": self.axis_controllers[name], "driver": acfg.driver,
                                           "driver_config": acfg.driver_config}
                                    for name, acfg in self.axis_cfgs}
        return props

    def drain_loop_messages(self) -> None:
        while self.conn is not None and not self.conn.closed:
            try:
                if not self.conn.poll():
                    return
                msg = self.conn.recv()
            except (EOFError, OSError):  # the loop process is gone: nothing more will come
                self.conn.close()
                return
            if msg[0] == "warning":
                log.warning("loop: %s", msg[1])
                self.publish_event({"kind": "warning", "text": msg[1]})
            elif msg[0] == "error":
                self.loop_error = msg[1]
                log.error("loop process failed: %s\n%s", msg[1], msg[2])

    # -- the serve loop ------------------------------------------------------------------------
    def serve(self) -> int:
        wd_period = self.notifier.watchdog_s / 2 if self.notifier.watchdog_s else self.cfg.watchdog_s
        next_wd = next_status = time.monotonic()
        last_beat, beat_at, last_poll, stall_reported = -1, time.monotonic(), time.monotonic(), False
        sup = self.cfg.supervision
        while not self.stop_event.is_set():
            if self.swapping.is_set():  # a planned restart of the loop: alive, nothing to judge
                self.stop_event.wait(SERVE_PERIOD_S)
                now = time.monotonic()
                if wd_period and now >= next_wd:
                    self.notifier.send("WATCHDOG=1")
                    next_wd = now + wd_period
                last_beat, beat_at, last_poll = -1, now, now
                continue
            if self.loop_dead:  # nothing to watch until reset starts a new loop
                self.stop_event.wait(SERVE_PERIOD_S)
            else:
                try:
                    wait_any([self.proc.sentinel, self.conn], SERVE_PERIOD_S)
                except OSError:
                    pass
            self.drain_events()
            self.drain_loop_messages()
            now = time.monotonic()
            if not self.loop_dead:
                if not self.proc.is_alive() or self.link.daemon.get("exited") == 1.0:
                    self.on_loop_death(f"the loop process ended ({self._exit_text()})")
                    if self.stop_event.is_set():
                        break
                    continue
                beat = int(self.link.daemon.get("heartbeat"))
                if beat != last_beat:
                    last_beat, beat_at, stall_reported = beat, now, False
                elif now - last_poll > 0.1:
                    beat_at = now  # this process itself was not running: the loop gets fresh time
                elif now - beat_at > sup.loop_dead_s:
                    self.kill_loop(f"the loop process stalled: no tick for {now - beat_at:.3g} s "
                                   f"(supervision.loop_dead_s = {sup.loop_dead_s:g} s); it was killed")
                    continue
                elif now - beat_at > self.cfg.safety.max_gap_s and not stall_reported:
                    stall_reported = True
                    self.publish_event({"kind": "stall", "text": f"the loop has not ticked for "
                                        f"{1e3 * (now - beat_at):.0f} ms", "gap_s": now - beat_at})
                if wd_period and now >= next_wd:
                    if beat_at == now:  # only a loop that still ticks is reported alive
                        self.notifier.send("WATCHDOG=1")
                    next_wd = now + wd_period
            last_poll = now
            if now >= next_status:
                self.notifier.send(f"STATUS={self.status_line()}")
                next_status = now + 1.0
        return self.shutdown()

    def _exit_text(self) -> str:
        code = self.proc.exitcode
        if code is None:
            return "exited flag set"
        if code < 0:
            return f"killed by {signal.Signals(-code).name}"
        return f"exit code {code}" + (f": {self.loop_error}" if self.loop_error else "")

    def kill_loop(self, why: str) -> None:
        """Kill a loop that does not answer, then handle it as a dead loop."""
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=2)
        self.on_loop_death(why)

    def on_loop_death(self, why: str) -> None:
        """The loop is gone: output to safe through the recovery path, fault published, run closed."""
        with self.death_lock:
            if not self.loop_dead and not self.swapping.is_set():
                self._handle_death(why)

    def _handle_death(self, why: str) -> None:
        self.loop_dead = True
        t_dead = time.monotonic()
        self.drain_loop_messages()
        self.drain_events()
        st = self.link.daemon.status()
        safe_v, recovery = math.nan, ""
        try:
            volts = self.safe_outputs()
            safe_v = volts[0]
            if self.stage:
                recovery = "outputs brought to " + ", ".join(f"{n} {v:g} V" for n, v in zip(self.axes, volts,
                                                                                            strict=True))
                recovery += " by the recovery path"
            else:
                recovery = f"output brought to {safe_v:g} V by the recovery path"
        except Exception as exc:  # noqa: BLE001 - nothing more can be done from here: say so loudly
            recovery = f"RECOVERY FAILED, the output may hold its last value: {type(exc).__name__}: {exc}"
            log.critical("%s", recovery)
        self.last_voltage_v = safe_v
        recovery_s = time.monotonic() - t_dead
        self.dead_status = {"why": why, "recovery": recovery, "voltage_v": safe_v, "recovery_s": recovery_s}
        log.error("%s; %s", why, recovery)
        fault = {"code": Fault.LOOP_DIED.name.lower(), "text": FAULT_TEXT[Fault.LOOP_DIED]}
        unix = time.time()
        for info in self.runs.open_runs():
            self.runs.ended(info.num, why, fault["code"])
            self.publish_event({"kind": "run_ended", "t_s": st.t_s, "unix_s": unix, "run_id": info.run_id,
                                "cause": cause_text(CAUSE_LOOP_DIED), "fault": fault})
        self.publish_event({"kind": "state", "t_s": st.t_s, "unix_s": unix, "run_id": None,
                            "from": State(st.state).name.lower(), "to": "fault",
                            "cause": cause_text(CAUSE_LOOP_DIED), "fault": fault, "text": why})
        if math.isfinite(safe_v):
            self.publish_event({"kind": "output_safe", "t_s": st.t_s, "unix_s": time.time(), "run_id": None,
                                "cause": recovery, "voltage_v": safe_v, "recovery_s": recovery_s})
        self.notifier.send(f"STATUS=fault: {why}; {recovery}")
        if self.cfg.supervision.on_loop_death == "exit":
            self.exit_code = 1
            self.stop_event.set()

    def shutdown(self) -> int:
        self.notifier.send("STOPPING=1", "STATUS=stopping: bringing the output to its safe value")
        d = self.link.daemon
        if not self.loop_dead and self.proc.is_alive() and d.get("exited") != 1.0:
            try:
                self.command(CommandRecord(Command.SHUTDOWN), timeout_s=0.5)
            except RequestError as exc:
                log.error("the loop did not acknowledge shutdown: %s", exc.message)
            self.proc.join(timeout=SHUTDOWN_TIMEOUT_S)
            if self.proc.is_alive():
                log.error("the loop process did not exit; killing it and driving the output safe")
                self.kill_loop("the loop did not exit at shutdown")
                self.exit_code = 1
        self.drain_events()
        self.drain_loop_messages()
        volts = None
        if not self.loop_dead:
            st = d.status()
            self.last_voltage_v = st.voltage_v
            volts = {name: ax[0] for name, ax in zip(self.axes, st.axes, strict=True)}
        if self.repair is not None:
            self.repair.stop()
        if self.logger is not None:
            self.logger.stop()  # writes what is left, closes open runs as ended by the shutdown
        doc = {"kind": "shutdown", "voltage_v": self.last_voltage_v}
        if self.stage and volts is not None:
            doc["axes"] = {name: {"voltage_v": v} for name, v in volts.items()}
        self.publish_event(doc)
        if self.stage and volts is not None:
            log.info("stopped: outputs at %s", ", ".join(f"{n} {v:.6g} V" for n, v in volts.items()))
        else:
            log.info("stopped: output at %.6g V", self.last_voltage_v)
        if self.bus is not None:
            self.bus.close()  # ends every serving thread and joins it: nothing left in native code
        self.proc.join(timeout=0.5)
        self.conn.close()
        for link in (*self.old_links, self.link):
            link.close()
        self.lock.release()
        self.notifier.close()
        return self.exit_code

    # -- commands to the loop ------------------------------------------------------------------
    def command(self, rec: CommandRecord, timeout_s: float = COMMAND_TIMEOUT_S) -> Refusal:
        """Post a command and return the loop's verdict. The answer is the truth: a command the loop
        did not take within timeout_s is cancelled (RequestError ``timeout``) and never executes."""
        name = rec.kind.name.lower()
        with self.cmd_lock:
            d = self.link.daemon
            if self.loop_dead:
                raise RequestError("in_fault", f"{name} refused: the loop process is not running "
                                   f"({self.dead_status['why']}); reset starts a new one")
            if self.wedged_seq and d.answered(self.wedged_seq) is None:
                raise RequestError("stalled", f"{name} refused: the loop has not finished the previous command")
            self.wedged_seq = 0
            seq = d.post(rec)
            res = d.wait_answer(seq, timeout_s, self.proc.is_alive)
            if res is not None:
                return res
            if d.cancel():
                raise RequestError("timeout", f"the loop did not take {name} within {timeout_s:g} s; it was "
                                   "cancelled and will not execute")
            res = d.wait_answer(seq, TAKEN_TIMEOUT_S, self.proc.is_alive)
            if res is not None:
                return res
            self.wedged_seq = seq
            raise RequestError("stalled", f"the loop took {name} but has not finished it within "
                               f"{timeout_s + TAKEN_TIMEOUT_S:g} s; it is stalled or dead (see status)")

    def busy_reason(self) -> RequestError | None:
        """Why a run would be refused right now (cheap: before any validation), or None."""
        if self.loop_dead:
            return RequestError("in_fault", "run refused: the loop process is not running; reset starts a new one")
        st = self.link.daemon.status()
        state = State(st.state)
        if state is State.FAULT:
            return RequestError("in_fault", "run refused: the daemon is in fault (reset first)")
        if state in (State.RUNNING, State.STREAMING) or st.armed:
            what = "a run is armed" if st.armed else f"the daemon is {state.name.lower()}"
            return RequestError("busy", f"run refused: {what}")
        return None

    def submit_run(self, spec, start_at: float | None = None) -> dict:
        """Check the daemon is free (cheap, first), then validate the path of every axis it names
        (piezod.control.paths), sample it where the loop will, hand it to the loop; returns the
        accepted run. An axis of the stage the path does not name holds its present setpoint."""
        with self.run_lock:
            if (busy := self.busy_reason()) is not None:
                raise busy
            try:
                if (not self.stage and isinstance(spec, dict) and spec.get("kind") not in PLANE_KINDS
                        and "axis" not in spec and "axes" not in spec):
                    traj = from_spec(spec)  # a single axis: its trajectory as it always was
                    path = StagePath(traj.kind, {self.axes[0]: traj}, traj.duration_s, traj.spec())
                    refs = {self.axes[0]: validate(traj, self.limits)}
                else:
                    path = stage_from_spec(spec, self.axes)
                    refs = validate_stage(path, self.axis_limits)  # the very samples the loop follows
            except TrajectoryError as exc:
                raise RequestError("trajectory", str(exc), f"trajectory.{exc.field}") from None
            n = next(iter(refs.values())).size
            st = self.link.daemon.status()
            here = [y if y == y else (sp if sp == sp else 0.0) for _, y, sp in st.axes]
            ordered = [refs[name] if name in refs else np.full(n, here[a])  # not in the path: it holds
                       for a, name in enumerate(self.axes)]
            spec_doc, duration_s = path.spec(), path.duration_s
            if self.stage:
                ordered, approach_s = self._approach(ordered, here)
                if approach_s:
                    spec_doc = {**spec_doc, "approach_s": approach_s}
                    duration_s += approach_s
            return self._submit(ordered, spec_doc, duration_s, start_at)

    def _approach(self, refs: list[np.ndarray], here: list[float]) -> tuple[list[np.ndarray], float]:
        """A stage's run begins where its axes are: when a path starts more than APPROACH_MIN_NM
        from an axis's reading, every axis first moves to the path's start on a half-cosine,
        y(s) = here + (start - here)(1 - cos(pi s))/2, over max(APPROACH_MIN_S, distance /
        APPROACH_NM_PER_S) (docs/daemon.md#stages). Returns the references and the approach [s]."""
        dist = max(abs(r[0] - h) for r, h in zip(refs, here, strict=True))
        if not dist > APPROACH_MIN_NM:
            return refs, 0.0
        n = int(math.ceil(max(APPROACH_MIN_S, dist / APPROACH_NM_PER_S) / self.dt))
        shape = 0.5 - 0.5 * np.cos(np.pi * np.arange(n) / n)
        out = []
        for name, r, h in zip(self.axes, refs, here, strict=True):
            pre = h + (r[0] - h) * shape
            lim = self.axis_limits[name]
            need = float(np.max(np.abs(np.diff(np.append(pre, r[0]))))) / self.dt / lim.gain_min_nm_per_v
            if need > lim.slew_v_per_s or not lim.position_min_nm <= h <= lim.position_max_nm:
                raise RequestError("trajectory", f"axis {name}: the approach from {h:.6g} nm to the path's start "
                                   f"{r[0]:.6g} nm cannot be made within the slew and position limits",
                                   "trajectory")
            out.append(np.concatenate([pre, r]))
        return out, n * self.dt

    def _submit(self, refs: list[np.ndarray], spec: dict, duration_s: float, start_at: float | None,
                playback: bool = False) -> dict:
        """Hand checked references (one per axis, one length) to the loop as a run (run_lock held)."""
        ref = refs[0]
        n_ticks = ref.size - 1
        self.run_num += 1
        num = self.run_num
        run_id = f"{self.cfg.axis}-{time.strftime('%Y%m%dT%H%M%S')}-{num:04d}"
        info = RunInfo(run_id=run_id, num=num, spec=spec, duration_s=duration_s, ticks=n_ticks, start_at=start_at)
        self.runs.add(info)
        for a, r in enumerate(refs):
            half = self.link.daemon.write_reference(r, a)
        try:
            result = self.command(CommandRecord(Command.RUN, num, half, ref.size,
                                                math.nan if start_at is None else float(start_at), playback))
        except RequestError:
            self.runs.remove(num)
            raise
        if result is not Refusal.OK:
            self.runs.remove(num)
            raise RequestError(REFUSAL_CODE[result], f"run refused: the daemon is {self.state_name()}")
        if self.cfg.rerun.enabled:
            try:
                self.index.started(run_id, self.cfg.axis, info.spec, duration_s,
                                   {"profile": self.profile.name, "profile_file": self.cfg.profile,
                                    "profile_store_name": self.active_name, "controller": self.controller_desc})
            except OSError as exc:
                self.warn("index", f"run index not written for {run_id}: {exc}")
        return {"ok": True, "run_id": run_id, "start_at": start_at, "duration_s": duration_s,
                "ticks": n_ticks, "trajectory": spec,
                "file": str(self.index.rrd_path(run_id)) if self.cfg.rerun.enabled else None}

    def simple_command(self, name: str) -> dict:
        if name not in COMMANDS:
            raise RequestError("unknown_command", f"unknown command {name!r}; known: {', '.join(COMMANDS)}", "command")
        if name == "estop":
            return self.estop()
        if name == "reset" and self.loop_dead:
            return self.restart_loop()
        if name == "stop" and self.cancel_calibration():  # and the stop still goes to the loop
            result = self.command(CommandRecord(COMMANDS[name]))
            return {"ok": True, "command": name, "state": self.state_name(), "calibration": "cancelled",
                    "loop": "stopped" if result is Refusal.OK else "nothing to stop"}
        result = self.command(CommandRecord(COMMANDS[name]))
        if result is not Refusal.OK:
            raise RequestError(REFUSAL_CODE[result], f"{name} refused: the daemon is {self.state_name()}")
        return {"ok": True, "command": name, "state": self.state_name()}

    # -- model drift ----------------------------------------------------------------------------
    def model_watch(self):
        """A new run's model-error watch: FL's observer on a profile without a mode, else None."""
        from piezod.runlog.drift import Watch
        from piezod.runlog.logger import SETTLE_S

        if self.cfg.controller.kind != "fl" or self.profile.dynamics.modes:
            return None
        return Watch(self.profile, self.dt, SETTLE_S)

    def fit_rmse_nm(self) -> float | None:
        """The profile's own fit RMSE [nm] (its provenance), or None."""
        fit = (self.profile.provenance or {}).get("fit") or {}
        v = fit.get("rmse_nm")
        return float(v) if isinstance(v, int | float) and math.isfinite(v) and v > 0 else None

    def on_run_logged(self, run_id: str, metrics: dict) -> None:
        """A run's recording and figures are final (the run logger's thread)."""
        ev = self.cal_logged.get(run_id)
        if ev is not None:
            ev.set()
        self.check_drift(run_id, metrics)

    def check_drift(self, run_id: str, metrics: dict) -> None:
        """After a run: its model error against factor × the profile's fit RMSE (docs/daemon.md#model-drift)."""
        model, fit = metrics.get("model_rms_nm"), self.fit_rmse_nm()
        if model is None or fit is None:
            return
        limit = self.cfg.drift.factor * fit
        if model > limit:
            self.model_drift = {"run_id": run_id, "model_rms_nm": model, "fit_rmse_nm": fit, "ratio": model / fit,
                                "limit_nm": limit, "profile": self.profile.name}
            text = (f"run {run_id}: the model error is {model:.3g} nm rms, {model / fit:.2g} x the profile's fit "
                    f"({fit:.3g} nm; limit {self.cfg.drift.factor:g} x): the actuator has drifted from profile "
                    f"{self.profile.name}; recalibrate")
            log.warning("%s", text)
            self.publish_event({"kind": "model_drift", "run_id": run_id, **self.model_drift, "text": text})

    # -- calibration ----------------------------------------------------------------------------
    def calibrate(self, req) -> dict:
        """Play the identification excitation open loop as a run, then identify it in a worker
        process (piezod.runlog.calibration); progress and the result as events. Idle only."""
        from piezod.identify.data import excitation

        if self.stage:
            raise RequestError("not_applicable", f"calibrate refused: stage {self.cfg.axis} has {len(self.axes)} axes; "
                               "calibration identifies one axis at a time: run piezocal on each axis's driver, "
                               "or a single-axis daemon (docs/daemon.md#stages)")
        if not self.cfg.rerun.enabled:
            raise RequestError("not_applicable", "calibrate needs rerun.enabled: the data is read back from the "
                               "run's recording")
        with self.cal_lock:
            if self.calibration is not None:
                raise RequestError("busy", f"calibrate refused: calibration {self.calibration['run_id']} is "
                                   f"{self.calibration['phase']}")
        d = self.link.daemon
        v_lo, v_hi = d.get("volt_lo_v"), d.get("volt_hi_v")
        lo, hi = req.range_v if req.range_v is not None else (v_lo, v_hi)
        if not (v_lo <= lo < hi <= v_hi):
            raise RequestError("bad_field", f"range_v [{lo:g}, {hi:g}] V is outside the axis's output range "
                               f"[{v_lo:g}, {v_hi:g}] V (the driver's and the profile's)", "range_v")
        hold = round(self.cfg.rate_hz / req.rate_hz)
        if not (hold >= 1 and abs(hold * req.rate_hz - self.cfg.rate_hz) <= 1e-6 * self.cfg.rate_hz):
            raise RequestError("bad_field", f"rate_hz {req.rate_hz:g}: needs the loop rate {self.cfg.rate_hz:g} Hz "
                               "divided by a whole number (each sample is held for whole ticks)", "rate_hz")
        wave = excitation(lo, hi, req.cycles, req.points)
        ref = np.concatenate([wave[:1], np.repeat(wave, hold)])
        if ref.size - 1 > 3600 * self.cfg.rate_hz:
            raise RequestError("bad_field", f"{ref.size - 1} ticks: a calibration longer than an hour", "points")
        spec = {"kind": "calibration", "range_v": [lo, hi], "cycles": req.cycles, "points": req.points,
                "rate_hz": req.rate_hz, "seed": req.seed}
        with self.run_lock:
            if (busy := self.busy_reason()) is not None:
                raise RequestError(busy.code, "calibrate refused: " + busy.message.removeprefix("run refused: "))
            with self.cal_lock:
                accepted = self._submit([ref], spec, (ref.size - 1) / self.cfg.rate_hz, None, playback=True)
                run_id = accepted["run_id"]
                self.cal_logged[run_id] = threading.Event()
                self.calibration = {"run_id": run_id, "phase": "collecting", "iteration": 0, "iters": 40,
                                    "best_rmse_nm": None}
        # the rig's lag and latency are not in an open-loop excitation read at each sample's end:
        # the identified profile keeps those of the profile in use (a sweep or the driver found them)
        dyn = self.profile.dynamics
        settings = {"piezoctl": "calibrate", "range_v": [lo, hi], "cycles": req.cycles, "points": req.points,
                    "rate_hz": req.rate_hz, "seed": req.seed, "iters": 40, "driver": self.cfg.driver,
                    "driver_config": self.cfg.driver_config, "lag_s": dyn.lag_s, "delay_s": dyn.delay_s,
                    "from_profile": self.profile.name}
        threading.Thread(target=self._calibration, args=(run_id, hold, settings), name="calibration",
                         daemon=True).start()
        self.publish_event({"kind": "calibration", "run_id": run_id, "phase": "collecting",
                            "text": f"calibration {run_id}: collecting ({accepted['duration_s']:.3g} s)"})
        return {**accepted, "calibration": "collecting"}

    def _cal_event(self, run_id: str, kind: str, /, **doc) -> None:
        self.publish_event({"kind": kind, "run_id": run_id, "unix_s": time.time(), **doc})

    def _calibration(self, run_id: str, hold: int, settings: dict) -> None:
        from piezod.runlog.calibration import identify_run

        try:
            ev = self.cal_logged[run_id]
            while not ev.wait(0.2):
                if self.stop_event.is_set():
                    return
            info = next((r for r in self.runs.all() if r.run_id == run_id), None)
            if info is None or info.state != "finished":
                why = info.outcome if info is not None else "the run is gone"
                self._cal_event(run_id, "calibration_cancelled", text=f"calibration {run_id}: the excitation did "
                                f"not finish ({why}); nothing identified")
                return
            with self.cal_lock:
                if self.calibration is None:  # cancelled meanwhile
                    return
                self.calibration["phase"] = "identifying"
                ctx = mp.get_context("spawn")
                conn, child = ctx.Pipe(duplex=False)
                self.cal_worker = ctx.Process(
                    target=identify_run, args=(self.cfg.runs_dir, self.cfg.axis, run_id, hold, settings,
                                               str(self.store.dir), child, self.cfg.realtime.cpu),
                    name=f"piezod-calibrate-{self.cfg.axis}", daemon=True)
                self.cal_worker.start()
                child.close()
            self._cal_event(run_id, "calibration", phase="identifying",
                            text=f"calibration {run_id}: identifying (PSO + polish) in a worker process")
            result = None
            while result is None:
                try:
                    if not conn.poll(0.2):
                        if not self.cal_worker.is_alive() and not conn.poll():
                            break
                        continue
                    msg = conn.recv()
                except (EOFError, OSError):
                    break
                if msg[0] == "progress":
                    _, i, iters, best = msg
                    with self.cal_lock:
                        if self.calibration is not None:
                            self.calibration.update(iteration=i, iters=iters, best_rmse_nm=best)
                    self._cal_event(run_id, "calibration", phase="identifying", iteration=i, iters=iters,
                                    best_rmse_nm=best)
                else:
                    result = msg
            self.cal_worker.join(timeout=5)
            if result is None:
                cancelled = self.calibration is None
                kind = "calibration_cancelled" if cancelled else "calibration_failed"
                text = "cancelled by stop" if cancelled else f"the worker ended without a result (exit code " \
                                                               f"{self.cal_worker.exitcode})"
                self._cal_event(run_id, kind, text=f"calibration {run_id}: {text}")
            elif result[0] == "done":
                doc = result[1]
                self._cal_event(run_id, "calibration_done", **doc, text=f"calibration {run_id}: profile "
                                f"{doc['name']} stored (fit {doc['fit']['rmse_nm']:.4g} nm, class {doc['class']}); "
                                f"piezoctl profile use {doc['name']}")
            elif result[0] == "rejected":
                doc = result[1]
                self._cal_event(run_id, "calibration_rejected", **doc, text=f"calibration {run_id}: the profile "
                                f"failed the check ({doc['reason']}); kept for inspection in {doc['kept']}, "
                                "not offered")
            else:
                self._cal_event(run_id, "calibration_failed", text=f"calibration {run_id}: {result[1]}")
        except Exception as exc:  # noqa: BLE001 - a calibration's defect must not touch the axis
            log.exception("calibration %s", run_id)
            self._cal_event(run_id, "calibration_failed", text=f"calibration {run_id}: {type(exc).__name__}: {exc}")
        finally:
            with self.cal_lock:
                if self.calibration is not None and self.calibration["run_id"] == run_id:
                    self.calibration = None
                self.cal_logged.pop(run_id, None)
                self.cal_worker = None

    def cancel_calibration(self) -> bool:
        """stop during a calibration's identification: the worker is terminated. True if one was."""
        with self.cal_lock:
            if self.calibration is None or self.calibration["phase"] != "identifying" or self.cal_worker is None:
                return False
            self.calibration = None
            self.cal_worker.terminate()
            return True

    # -- the profile store ----------------------------------------------------------------------
    def profile_request(self, op: str, name: str | None) -> dict:
        """list | show NAME | use NAME (docs/daemon.md#the-profile-store)."""
        if op == "use" and self.stage:
            raise RequestError("not_applicable", f"profile use refused: stage {self.cfg.axis} has {len(self.axes)} "
                               "axes, each with its profile in the configuration (axes.<name>.profile)", "op")
        if op == "list":
            return {"ok": True, "dir": str(self.store.dir), "active": self.active_name, "running": self.profile.name,
                    "profiles": [p.as_dict() for p in self.store.list()]}
        try:
            if op == "show":
                return {"ok": True, "name": name, "profile": self.store.mapping(name)}
            return self.use_profile(name)
        except StoreError as exc:
            raise RequestError(exc.code, exc.message, "name") from None

    def use_profile(self, name: str) -> dict:
        """Make the stored profile ``name`` the axis's: refused unless idle; the profile must load and
        pass the check; the loop process is restarted on it (the driver reopened, the output safe
        meanwhile); the choice is written to the store, so a restart keeps it."""
        with self.run_lock:
            if (busy := self.busy_reason()) is not None:
                raise RequestError(busy.code, "profile use refused: " + busy.message.removeprefix("run refused: "))
            profile = self.store.usable(name)
            path = self.store.path(name)
            new_cfg = self.cfg.model_copy(update={"profile": str(path)})
            try:
                desc = build_controller(new_cfg, profile, self.dt).describe()
                limits = trajectory_limits(profile, self.dt, new_cfg.safety.slew_v_per_s,
                                           new_cfg.safety.position_limits_nm)
            except (PiezodError, ValueError) as exc:
                raise RequestError("bad_profile", f"{path}: {exc}", "name") from None
            old_cfg, old_name = self.cfg, self.profile.name
            self._restart_loop_with(new_cfg, old_cfg)
            self.profile, self.limits, self.controller_desc = profile, limits, desc
            self.store.set_active(name)
            self.active_name, self.store_warning, self.model_drift = name, None, None
        self.publish_event({"kind": "profile", "run_id": None, "from": old_name, "to": profile.name, "name": name,
                            "text": f"profile {name} ({profile.name}) in use; the loop restarted on it"})
        log.info("profile %s (%s) in use", name, profile.name)
        return {"ok": True, "name": name, "profile": profile.name, "state": self.state_name()}

    def _restart_loop_with(self, new_cfg: DaemonConfig, old_cfg: DaemonConfig) -> None:
        """Stop the loop cleanly (its output to safe), start a new one on new_cfg; if that fails,
        the old configuration again; if that fails too, the axis is in fault (the recovery path)."""
        self.swapping.set()
        try:
            try:
                self.command(CommandRecord(Command.SHUTDOWN), timeout_s=1.0)
            except RequestError as exc:
                log.error("profile use: the loop did not acknowledge shutdown: %s", exc.message)
            self.proc.join(timeout=SHUTDOWN_TIMEOUT_S)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join(timeout=2)
                self.safe_outputs()
            self.drain_events()
            self.drain_loop_messages()
            with self.cmd_lock:
                self.cfg = new_cfg
                try:
                    self.start_loop()
                    return
                except RuntimeError as exc:
                    why = str(exc)
                self.cfg = old_cfg
                try:
                    self.start_loop()
                except RuntimeError as exc2:
                    why = f"{why}; the previous profile did not start either: {exc2}"
                    self.swapping.clear()
                    self.on_loop_death(f"profile use: {why}")
                    raise RequestError("failed", f"profile use: the loop did not start: {why}") from None
            raise RequestError("failed", f"profile use: the loop did not start on the new profile ({why}); "
                               "the previous one is back in use")
        finally:
            self.swapping.clear()

    def estop(self) -> dict:
        """Emergency stop, behind nothing: its own counter on the link, no command lock. A loop that
        does not acknowledge within ESTOP_TIMEOUT_S is killed and the output driven safe by the
        recovery path — the answer says which happened."""
        if self.loop_dead:
            return {"ok": True, "command": "estop", "state": "fault", "via": "recovery (the loop is not running)",
                    "voltage_v": self.last_voltage_v}
        d = self.link.daemon
        n = d.estop()
        deadline = time.monotonic() + ESTOP_TIMEOUT_S
        while not d.estop_acked(n):
            if time.monotonic() > deadline or not self.proc.is_alive():
                self.kill_loop(f"the loop did not acknowledge estop within {ESTOP_TIMEOUT_S:g} s; it was killed")
                return {"ok": True, "command": "estop", "state": "fault", "via": "recovery (the loop did not answer)",
                        "voltage_v": self.last_voltage_v}
            time.sleep(0.0001)
        return {"ok": True, "command": "estop", "state": self.state_name(), "via": "loop"}

    def restart_loop(self) -> dict:
        """reset after the loop process died: a new loop process, idle at the safe output."""
        with self.cmd_lock:
            self.proc.join(timeout=1)
            try:
                self.start_loop()
            except RuntimeError as exc:
                raise RequestError("failed", f"reset: the new loop process did not start: {exc}") from None
        self.publish_event({"kind": "state", "from": "fault", "to": "idle", "cause": "command reset",
                            "text": "a new loop process started", "run_id": None})
        return {"ok": True, "command": "reset", "state": self.state_name()}

    def put_setpoint(self, position_nm) -> None:
        """A streamed setpoint [nm]: a number (a single axis) or {axis: nm} (a stage; an axis not
        named keeps its last setpoint). Every value is checked before any is posted."""
        if not isinstance(position_nm, dict):
            if self.stage:
                raise RequestError("bad_field", f"position_nm: stage {self.cfg.axis} has axes {', '.join(self.axes)}: "
                                   "send {axis: nm, ...}", "position_nm")
            position_nm = {self.axes[0]: position_nm}
        values: list[float | None] = [None] * len(self.axes)
        for name, v in position_nm.items():
            if name not in self.axis_limits:
                raise RequestError("bad_field", f"position_nm.{name}: no such axis; stage {self.cfg.axis} has "
                                   f"{', '.join(self.axes)}", "position_nm")
            lim = self.axis_limits[name]
            lo, hi = lim.position_min_nm, lim.position_max_nm
            if not (math.isfinite(v) and lo <= v <= hi):
                where = f"position_nm.{name}" if self.stage else "position_nm"
                raise RequestError("bad_field", f"{where} = {v!r} outside [{lo:.6g}, {hi:.6g}] nm", "position_nm")
            values[self.axes.index(name)] = v
        if not self.loop_dead:
            self.link.daemon.put_setpoint(values)

    def warn(self, kind: str, text: str) -> None:
        """A warning event, rate-limited per kind (one a second, then a count of the suppressed)."""
        suppressed = self.warnings.admit(kind)
        if suppressed is None:
            return
        if suppressed:
            text += f" ({suppressed} more like it suppressed in the last {self.warnings.period_s:g} s)"
        log.warning("%s", text)
        self.publish_event({"kind": "warning", "text": text, "suppressed": suppressed})

    # -- events and status ---------------------------------------------------------------------
    def drain_events(self) -> None:
        if self.link is None:
            return
        with self.events_lock:
            for row in self.link.daemon.new_events():
                self.publish_event(self.describe_event(row))

    def describe_event(self, row) -> dict:
        seq, t, kind, frm, to, cause, run, fault, unix, arg, axis = row
        kind = Event(int(kind))
        num = int(run)
        cause_s = cause_text(int(cause))
        fault_doc = None
        if int(fault):
            f = Fault(int(fault))
            fault_doc = {"code": f.name.lower(), "text": FAULT_TEXT[f]}
        info = self.runs.get(num) if num else None
        start_doc = None
        if info is not None:
            if kind is Event.RUN_STARTED:
                info = self.runs.started(num)
                start_doc = self._start_record(info, float(unix))
            elif kind is Event.RUN_FINISHED:
                info = self.runs.finished(num, cause_s)
            elif kind is Event.RUN_ENDED:
                info = self.runs.ended(num, cause_s, fault_doc and fault_doc["code"])
        doc = {"kind": kind.name.lower(), "seq": int(seq), "t_s": float(t),
               "unix_s": float(unix if unix else self.link.daemon.t0_unix + t),
               "run_id": info.run_id if info else None}
        if start_doc is not None and start_doc.get("start_at") is not None:
            doc["start_skew_s"] = start_doc["skew_s"]
        if kind is Event.OUTPUT_SAFE:
            doc["voltage_v"] = float(arg)
        if kind is Event.STATE:
            doc.update({"from": State(int(frm)).name.lower(), "to": State(int(to)).name.lower()})
        doc["cause"] = cause_s
        if kind is Event.STALL or (kind is Event.STATE and int(fault) == Fault.LOOP_STALL):
            doc["gap_s"] = float(arg)
            doc["text"] = f"no tick for {1e3 * float(arg):.1f} ms"
        if fault_doc is not None:
            if int(axis):
                fault_doc["axis"] = self.axes[int(axis) - 1]
            doc["fault"] = fault_doc
        return doc

    def _start_record(self, info, started_unix: float) -> dict:
        """The run's start in its record (docs/daemon.md#across-hosts): the first tick's unix time on
        this host's clock, the start_at asked and the skew between them (≥ 0, under one tick unless
        the loop missed the start tick), and the kernel's view of how synchronized that clock is."""
        from piezod.runtime.clocksync import clock_sync

        doc = {"started_unix": started_unix, "start_at": info.start_at,
               "skew_s": None if info.start_at is None else started_unix - info.start_at, "clock": clock_sync()}
        self.runs.set_start(info.num, doc)
        if self.index is not None and self.cfg.rerun.enabled:
            try:
                self.index.start(info.run_id, doc)
            except OSError as exc:
                self.warn("index", f"run index not written for {info.run_id}: {exc}")
        return doc

    def publish_event(self, doc: dict) -> None:
        text = " ".join(f"{k}={v}" for k, v in doc.items() if v is not None and k != "seq")
        log.info("event %s", text)
        for fn in list(self.event_listeners):
            try:
                fn(doc)
            except Exception:  # noqa: BLE001 - a listener's failure must not stop the others
                log.exception("event listener failed")

    def state_name(self, st=None) -> str:
        """The state's name, from ``st`` (a status snapshot already read) or a fresh one."""
        if self.loop_dead:
            return "fault"
        return State((st or self.link.daemon.status()).state).name.lower()

    def status_line(self) -> str:
        st = self.link.daemon.status()
        if self.loop_dead:
            return f"fault: {self.dead_status['why']}; {self.dead_status['recovery']}"
        return (f"{self.state_name(st)}; ticks {st.heartbeat}, missed {st.missed}, "
                f"max lateness {st.late_max_us:.0f} us")

    def missed_by_class(self) -> dict:
        """The loop's missed deadlines by class (docs/daemon.md#missed-deadlines): its own work
        overran, it woke late (preempted), or the host stalled."""
        get = self.link.daemon.get
        return {"overrun": int(get("missed_overrun")), "late_wake": int(get("missed_late_wake")),
                "host_stall": int(get("missed_host_stall"))}

    def lateness_stats(self, seconds: float = 1.0) -> dict:
        d = self.link.daemon
        end = d.sample_seq()
        n = min(int(seconds * self.cfg.rate_hz), end, d.capacity - 1)
        if n <= 0:
            return {"p50_us": None, "p99_us": None, "max_us": None}
        late = d.rows(end - n, end)[:, _LATE_COL]
        return {"p50_us": float(np.percentile(late, 50)), "p99_us": float(np.percentile(late, 99)),
                "max_us": float(late.max())}

    def status(self) -> dict:
        st = self.link.daemon.status()
        run = self.runs.get(st.run) if st.run else None
        armed = self.runs.get(st.armed) if st.armed else None  # one snapshot: state, run, armed agree
        fault = Fault(st.fault)
        fault_doc = None if fault is Fault.NONE else {"code": fault.name.lower(), "text": FAULT_TEXT[fault]}
        if fault_doc is not None and st.fault_axis:
            fault_doc["axis"] = self.axes[st.fault_axis - 1]
        if self.loop_dead:
            fault_doc = {"code": Fault.LOOP_DIED.name.lower(), "text": FAULT_TEXT[Fault.LOOP_DIED],
                         **self.dead_status}
            run = None
        return {
            "axis": self.cfg.axis, "version": __version__, "state": self.state_name(st), "fault": fault_doc,
            "profile": self.profile.name, "driver": self.cfg.driver, "rate_hz": self.cfg.rate_hz,
            "profile_store": {"dir": str(self.store.dir), "active": self.active_name, "warning": self.store_warning},
            "model_drift": self.model_drift,
            "calibration": None if self.calibration is None else dict(self.calibration),
            "controller": {"kind": self.cfg.controller.kind},
            "voltage_v": self.last_voltage_v if self.loop_dead else st.voltage_v,
            "position_nm": st.position_nm, "setpoint_nm": st.setpoint_nm,
            "loop": {"ticks": st.heartbeat, "missed": st.missed, "missed_by_class": self.missed_by_class(),
                     "gc_runs": int(self.link.daemon.get("gc_runs")),
                     "max_lateness_us": st.late_max_us,
                     "last_second": self.lateness_stats(), "pid": int(self.link.daemon.get("pid")),
                     "alive": not self.loop_dead},
            "run": None if run is None else {"run_id": run.run_id, "tick": st.run_i, "ticks": st.run_n,
                                             "duration_s": run.duration_s},
            "armed": armed.run_id if armed is not None else None,
            "limits": {"position_nm": [self.limits.position_min_nm, self.limits.position_max_nm],
                       "slew_v_per_s": self.limits.slew_v_per_s},
            "stage": self.cfg.axis,
            "axes": {name: {"voltage_v": math.nan if self.loop_dead else v, "position_nm": y, "setpoint_nm": sp,
                            "profile": self.axis_profiles[name].name,
                            "controller": {"kind": acfg.controller.kind},
                            "limits": {"position_nm": [self.axis_limits[name].position_min_nm,
                                                       self.axis_limits[name].position_max_nm],
                                       "slew_v_per_s": self.axis_limits[name].slew_v_per_s}}
                     for (name, acfg), (v, y, sp) in zip(self.axis_cfgs, st.axes, strict=True)},
            "pid": os.getpid(), "uptime_s": time.time() - self.started_wall,
        }

    def runs_index(self) -> list[dict]:
        """The index on disk (every run of this axis, also before this start), with the live state
        of this process's runs."""
        live = {r.run_id: r for r in self.runs.all()}
        out = []
        for doc in self.index.runs():
            r = live.pop(doc["run_id"], None)
            if r is not None and doc["outcome"] == "incomplete":  # not ended yet, or its record not closed yet
                doc["outcome"] = r.outcome
            out.append(doc)
        for r in live.values():  # rerun logging off: only what this process knows
            out.append({"run_id": r.run_id, "axis": self.cfg.axis, "trajectory": r.spec, "duration_s": r.duration_s,
                        "outcome": r.outcome, "metrics": r.metrics, "file": None, "ticks": r.logged_ticks})
        return out

    def install_signals(self) -> None:
        def handler(signum, frame):
            self.stop_event.set()

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)
