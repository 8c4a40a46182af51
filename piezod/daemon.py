"""The daemon's own process: it starts the loop process, serves the Zenoh API, fans out events,
and speaks systemd's notify protocol. It never runs the loop: that process shares no GIL with
the network and logging work done here (DESIGN.md "Data flow").
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
import signal
import threading
import time
from dataclasses import dataclass
from multiprocessing import shared_memory

import numpy as np

from piezod import __version__
from piezod.bus.codec import RequestError
from piezod.config import DaemonConfig
from piezod.control import make_controller
from piezod.control.trajectory import TrajectoryError, from_spec, validate
from piezod.model.profile import load_profile
from piezod.runlog.index import RunIndex
from piezod.runlog.logger import RunLogger
from piezod.runtime.engine import CAUSE_AT_SAFE, CAUSE_COMMAND_BASE, CAUSE_FAULT, CAUSE_RUN_DONE, loop_main
from piezod.runtime.lockstep import reference_offset_s, trajectory_limits
from piezod.runtime.notify import Notifier
from piezod.runtime.ring import COLUMNS, SampleRing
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
    H_SAMPLE_SEQ,
    H_SETPOINT,
    H_SP_NM,
    H_SP_SEQ,
    H_STATE,
    H_T0_UNIX,
    H_VOLTAGE,
    SharedBlocks,
)
from piezod.runtime.states import FAULT_TEXT, Command, Event, Fault, Refusal, State

log = logging.getLogger("piezod")

STARTUP_TIMEOUT_S = 60.0
SHUTDOWN_TIMEOUT_S = 1.5
SERVE_PERIOD_S = 0.005
REFUSAL_CODE = {Refusal.BUSY: "busy", Refusal.IN_FAULT: "in_fault", Refusal.NOT_APPLICABLE: "not_applicable",
                Refusal.BAD_REQUEST: "bad_request"}
_LATE_COL = COLUMNS.index("lateness_us")


def cause_text(cause: int) -> str:
    if cause >= CAUSE_COMMAND_BASE:
        return f"command {Command(cause - CAUSE_COMMAND_BASE).name.lower()}"
    return {CAUSE_RUN_DONE: "trajectory finished", CAUSE_AT_SAFE: "output at the safe voltage",
            CAUSE_FAULT: "safety check", 4: "armed start time reached"}.get(cause, "")


@dataclass
class RunInfo:
    run_id: str
    num: int
    spec: dict
    duration_s: float
    ticks: int
    shm: shared_memory.SharedMemory
    state: str = "accepted"
    ended: str | None = None
    metrics: dict | None = None
    logged_ticks: int | None = None


class Daemon:
    def __init__(self, cfg: DaemonConfig) -> None:
        self.cfg = cfg
        self.dt = 1.0 / cfg.rate_hz
        self.profile = load_profile(cfg.profile)
        self.limits = trajectory_limits(self.profile, self.dt, cfg.safety.slew_v_per_s, cfg.safety.position_limits_nm)
        self.offset_s = reference_offset_s(self.profile, self.dt)
        self.notifier = Notifier()
        self.stop_event = threading.Event()
        self.cmd_lock = threading.Lock()
        self.cmd_seq = 0
        self.run_num = 0
        self.runs: dict[int, RunInfo] = {}
        self.event_seen = 0
        self.event_listeners = []
        self.blocks: SharedBlocks | None = None
        self.proc = None
        self.conn = None
        self.bus = None
        self.started_wall = time.time()
        self.exit_code = 0
        self.last_voltage_v = math.nan
        self.index = RunIndex(cfg.runs_dir, cfg.axis)
        opts = {}
        if cfg.controller.kind == "fl":
            opts = {"lambda_per_s": cfg.controller.lambda_per_s,
                    "allow_lambda_dt_above_1": cfg.controller.allow_lambda_dt_above_1}
        self.controller_desc = make_controller(cfg.controller.kind, self.profile, self.dt, **opts).describe()
        self.logger = None

    # -- start-up ------------------------------------------------------------------------------
    def start(self) -> None:
        capacity = int(self.cfg.ring_seconds * self.cfg.rate_hz)
        self.blocks = SharedBlocks.create(capacity)
        self.ring = SampleRing(capacity, buffer=self.blocks.samples_buf)
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=loop_main, args=(self.cfg.model_dump(), self.blocks.names, child),
                                name=f"piezod-loop-{self.cfg.axis}", daemon=True)
        self.proc.start()
        child.close()
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        h = self.blocks.h
        while h[H_READY] == 0.0:
            self.drain_loop_messages()
            if not self.proc.is_alive() or time.monotonic() > deadline or self.stop_event.is_set():
                break
            self.stop_event.wait(0.01)
        self.drain_loop_messages()
        if h[H_READY] != 1.0:
            raise RuntimeError(getattr(self, "loop_error", None) or "the loop process did not start")
        from piezod.bus.server import BusServer

        self.bus = BusServer(self)
        self.bus.start()
        if self.cfg.rerun.enabled:
            for run_id in self.index.recover():
                log.warning("run %s was cut short by a crash; its recording was given a footer", run_id)
            self.logger = RunLogger(self)
            self.logger.start()
        self.notifier.send("READY=1", f"STATUS={self.status_line()}", f"MAINPID={os.getpid()}")
        log.info("piezod %s axis %s ready: driver %s, profile %s, %s at %g Hz, loop pid %d",
                 __version__, self.cfg.axis, self.cfg.driver, self.profile.name, self.cfg.controller.kind,
                 self.cfg.rate_hz, int(h[H_PID]))

    def drain_loop_messages(self) -> None:
        while self.conn is not None and self.conn.poll():
            try:
                msg = self.conn.recv()
            except (EOFError, OSError):
                return
            if msg[0] == "warning":
                log.warning("loop: %s", msg[1])
                self.publish_event({"kind": "warning", "text": msg[1]})
            elif msg[0] == "error":
                self.loop_error = msg[1]
                log.error("loop process failed: %s\n%s", msg[1], msg[2])

    # -- the serve loop ------------------------------------------------------------------------
    def serve(self) -> int:
        h = self.blocks.h
        wd_period = self.notifier.watchdog_s / 2 if self.notifier.watchdog_s else self.cfg.watchdog_s
        next_wd = time.monotonic()
        next_status = time.monotonic()
        last_beat = -1.0
        while not self.stop_event.is_set():
            self.drain_events()
            self.drain_loop_messages()
            if not self.proc.is_alive() or h[H_EXITED] == 1.0:
                log.error("the loop process ended unexpectedly (%s)", getattr(self, "loop_error", "no message"))
                self.exit_code = 1
                break
            now = time.monotonic()
            if wd_period and now >= next_wd:
                beat = h[H_HEARTBEAT]
                if beat != last_beat:  # only a loop that still ticks is reported alive
                    self.notifier.send("WATCHDOG=1")
                    last_beat = beat
                next_wd = now + wd_period
            if now >= next_status:
                self.notifier.send(f"STATUS={self.status_line()}")
                next_status = now + 1.0
            self.stop_event.wait(SERVE_PERIOD_S)
        return self.shutdown()

    def shutdown(self) -> int:
        self.notifier.send("STOPPING=1", "STATUS=stopping: bringing the output to its safe value")
        h = self.blocks.h
        if self.proc.is_alive() and h[H_EXITED] != 1.0:
            try:
                self.command(Command.SHUTDOWN)
            except TimeoutError:
                log.error("the loop did not acknowledge shutdown")
            deadline = time.monotonic() + SHUTDOWN_TIMEOUT_S
            while h[H_EXITED] != 1.0 and self.proc.is_alive() and time.monotonic() < deadline:
                time.sleep(0.002)
        self.drain_events()
        self.last_voltage_v = h[H_VOLTAGE]
        if self.logger is not None:
            self.logger.stop()  # writes what is left, closes open runs as ended by the shutdown
        self.proc.join(timeout=0.5)
        if self.proc.is_alive():
            log.error("the loop process did not exit; terminating it")
            self.proc.terminate()
            self.proc.join(timeout=0.5)
            self.exit_code = 1
        self.publish_event({"kind": "shutdown", "voltage_v": self.last_voltage_v})
        log.info("stopped: output at %.6g V", self.last_voltage_v)
        if self.bus is not None:
            self.bus.close()
        for info in self.runs.values():
            _release(info.shm)
        self.runs.clear()
        self.conn.close()
        del self.ring
        self.blocks.close()
        self.notifier.close()
        return self.exit_code

    # -- commands to the loop ------------------------------------------------------------------
    def command(self, cmd: Command, *args, timeout_s: float = 1.0) -> Refusal:
        """Send a command to the loop and wait for its verdict (this process only)."""
        h = self.blocks.h
        with self.cmd_lock:
            self.conn.send((int(cmd), *args))
            self.cmd_seq += 1
            h[H_CMD_SEQ] = self.cmd_seq
            deadline = time.monotonic() + timeout_s
            while h[H_ACK_SEQ] < self.cmd_seq:
                if time.monotonic() > deadline or not self.proc.is_alive():
                    alive = "alive" if self.proc.is_alive() else f"exited with {self.proc.exitcode}"
                    raise TimeoutError(f"the loop did not answer {cmd.name.lower()} (loop process {alive})")
                time.sleep(0.0002)
            return Refusal(int(h[H_ACK_RESULT]))

    def submit_run(self, spec, start_at: float | None = None) -> dict:
        """Validate a trajectory spec and hand it to the loop; returns the accepted run."""
        try:
            traj = from_spec(spec)
            validate(traj, self.limits)
        except TrajectoryError as exc:
            raise RequestError("trajectory", str(exc), f"trajectory.{exc.field}") from None
        if start_at is not None and not (isinstance(start_at, int | float) and math.isfinite(start_at)):
            raise RequestError("bad_field", "start_at must be a unix time [s]", "start_at")
        n_ticks = int(np.floor(traj.duration_s / self.dt + 1e-9)) + 1
        t = np.arange(n_ticks + 1) * self.dt + self.offset_s
        ref = traj.position_nm(np.clip(t, 0.0, None))
        shm = shared_memory.SharedMemory(create=True, size=ref.nbytes)
        np.ndarray(ref.shape, dtype=np.float64, buffer=shm.buf)[:] = ref
        self.run_num += 1
        num = self.run_num
        run_id = f"{self.cfg.axis}-{time.strftime('%Y%m%dT%H%M%S')}-{num:04d}"
        info = RunInfo(run_id=run_id, num=num, spec=traj.spec(), duration_s=traj.duration_s, ticks=n_ticks, shm=shm)
        self.runs[num] = info
        result = self.command(Command.RUN, num, shm.name, ref.size, start_at)
        if result is not Refusal.OK:
            del self.runs[num]
            _release(shm)
            raise RequestError(REFUSAL_CODE[result], f"run refused: the daemon is {self.state_name()}")
        if self.cfg.rerun.enabled:
            self.index.started(run_id, self.cfg.axis, info.spec, traj.duration_s,
                               {"profile": self.profile.name, "controller": self.controller_desc})
        self._forget_old_runs()
        return {"ok": True, "run_id": run_id, "start_at": start_at, "duration_s": traj.duration_s,
                "ticks": n_ticks, "trajectory": traj.spec(),
                "file": str(self.index.rrd_path(run_id)) if self.cfg.rerun.enabled else None}

    def _forget_old_runs(self) -> None:
        for num in sorted(self.runs)[:-8]:
            info = self.runs[num]
            if info.ended is not None:
                _release(info.shm)
                del self.runs[num]

    def simple_command(self, name: str) -> dict:
        names = {"stop": Command.STOP, "hold": Command.HOLD, "estop": Command.ESTOP, "reset": Command.RESET,
                 "stream": Command.STREAM}
        if name not in names:
            raise RequestError("unknown_command", f"unknown command {name!r}; known: {', '.join(names)}", "command")
        result = self.command(names[name])
        if result is not Refusal.OK:
            raise RequestError(REFUSAL_CODE[result], f"{name} refused: the daemon is {self.state_name()}")
        return {"ok": True, "command": name, "state": self.state_name()}

    def put_setpoint(self, position_nm: float) -> None:
        lo, hi = self.limits.position_min_nm, self.limits.position_max_nm
        if not (math.isfinite(position_nm) and lo <= position_nm <= hi):
            raise RequestError("bad_field", f"position_nm = {position_nm!r} outside [{lo:.6g}, {hi:.6g}] nm",
                               "position_nm")
        h = self.blocks.h
        h[H_SP_NM] = position_nm
        h[H_SP_SEQ] = h[H_SP_SEQ] + 1

    # -- events and status ---------------------------------------------------------------------
    def drain_events(self) -> None:
        ev = self.blocks.events
        seq = int(self.blocks.h[H_EVENT_SEQ])
        while self.event_seen < seq:
            if seq - self.event_seen > EVENT_CAPACITY:
                self.event_seen = seq - EVENT_CAPACITY
            row = ev[self.event_seen % EVENT_CAPACITY].copy()
            self.event_seen += 1
            self.publish_event(self.describe_event(row))

    def describe_event(self, row) -> dict:
        _, t, kind, frm, to, cause, run, fault, unix = row
        kind = Event(int(kind))
        info = self.runs.get(int(run))
        doc = {"kind": kind.name.lower(), "seq": int(row[0]), "t_s": float(t),
               "unix_s": float(unix if unix else self.blocks.h[H_T0_UNIX] + t),
               "run_id": info.run_id if info else None}
        if kind is Event.OUTPUT_SAFE:
            doc["voltage_v"] = float(self.blocks.h[H_VOLTAGE])
        if kind is Event.STATE:
            doc.update({"from": State(int(frm)).name.lower(), "to": State(int(to)).name.lower(),
                        "cause": cause_text(int(cause))})
        else:
            doc["cause"] = cause_text(int(cause))
        if int(fault):
            doc["fault"] = {"code": Fault(int(fault)).name.lower(), "text": FAULT_TEXT[Fault(int(fault))]}
        if info is not None:
            if kind is Event.RUN_STARTED:
                info.state = "running"
            elif kind in (Event.RUN_FINISHED, Event.RUN_ENDED):
                info.state = "finished" if kind is Event.RUN_FINISHED else "ended"
                info.ended = doc["cause"]
        return doc

    def publish_event(self, doc: dict) -> None:
        text = " ".join(f"{k}={v}" for k, v in doc.items() if v is not None and k != "seq")
        log.info("event %s", text)
        for fn in list(self.event_listeners):
            fn(doc)

    def state_name(self) -> str:
        return State(int(self.blocks.h[H_STATE])).name.lower()

    def status_line(self) -> str:
        h = self.blocks.h
        return (f"{self.state_name()}; ticks {int(h[H_HEARTBEAT])}, missed {int(h[H_MISSED])}, "
                f"max lateness {h[H_LATE_MAX_US]:.0f} us")

    def lateness_stats(self, seconds: float = 1.0) -> dict:
        h = self.blocks.h
        end = int(h[H_SAMPLE_SEQ])
        n = min(int(seconds * self.cfg.rate_hz), end, self.ring.capacity - 1)
        if n <= 0:
            return {"p50_us": None, "p99_us": None, "max_us": None}
        idx = np.arange(end - n, end) % self.ring.capacity
        late = self.ring.block[idx, _LATE_COL]
        return {"p50_us": float(np.percentile(late, 50)), "p99_us": float(np.percentile(late, 99)),
                "max_us": float(late.max())}

    def status(self) -> dict:
        h = self.blocks.h
        run = self.runs.get(int(h[H_RUN]))
        fault = Fault(int(h[H_FAULT]))
        return {
            "axis": self.cfg.axis, "version": __version__, "state": self.state_name(),
            "fault": None if fault is Fault.NONE else {"code": fault.name.lower(), "text": FAULT_TEXT[fault]},
            "profile": self.profile.name, "driver": self.cfg.driver, "rate_hz": self.cfg.rate_hz,
            "controller": {"kind": self.cfg.controller.kind},
            "voltage_v": h[H_VOLTAGE], "position_nm": h[H_POSITION], "setpoint_nm": h[H_SETPOINT],
            "loop": {"ticks": int(h[H_HEARTBEAT]), "missed": int(h[H_MISSED]),
                     "max_lateness_us": h[H_LATE_MAX_US], "last_second": self.lateness_stats(),
                     "pid": int(h[H_PID])},
            "run": None if run is None else {"run_id": run.run_id, "tick": int(h[H_RUN_I]),
                                             "ticks": int(h[H_RUN_N]), "duration_s": run.duration_s},
            "limits": {"position_nm": [self.limits.position_min_nm, self.limits.position_max_nm],
                       "slew_v_per_s": self.limits.slew_v_per_s},
            "pid": os.getpid(), "uptime_s": time.time() - self.started_wall,
        }

    def runs_index(self) -> list[dict]:
        """The index on disk (every run of this axis, also before this start), with the live state
        of this process's runs."""
        live = {r.run_id: r for r in self.runs.values()}
        out = []
        for doc in self.index.runs():
            r = live.pop(doc["run_id"], None)
            if r is not None and doc["outcome"] == "incomplete":  # not ended yet, or its record not closed yet
                doc["outcome"] = r.state if r.ended is None else f"{r.state}: {r.ended}"
            out.append(doc)
        for r in live.values():  # rerun logging off: only what this process knows
            out.append({"run_id": r.run_id, "axis": self.cfg.axis, "trajectory": r.spec, "duration_s": r.duration_s,
                        "outcome": r.state if r.ended is None else f"{r.state}: {r.ended}", "metrics": r.metrics,
                        "file": None, "ticks": r.logged_ticks})
        return out

    def install_signals(self) -> None:
        def handler(signum, frame):
            log.info("signal %s: stopping", signal.Signals(signum).name)
            self.stop_event.set()

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)


def _release(shm: shared_memory.SharedMemory) -> None:
    try:
        shm.close()
        shm.unlink()
    except (FileNotFoundError, BufferError):
        pass
