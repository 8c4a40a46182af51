"""The loop's supervision: start the loop process, post commands to it, watch it, and recover
when it dies (docs/safety.md).

The serve thread calls ``watch()`` every few ms: it wakes at once when the loop process ends (its
sentinel) and tracks the loop's heartbeat. A dead loop, or one stalled longer than
``supervision.loop_dead_s`` (then killed), is a LOOP_DIED fault: the output is brought to its safe
value through the driver's recovery path (``Driver.safe_output``: a fresh instance opens the
device and drives the safe output), the fault is published (status, event, STATUS= line; WATCHDOG
pings stop), the run in progress is closed as faulted, and the daemon stays up in the fault state
(``supervision.on_loop_death: stay``, where ``reset`` starts a new loop) or exits 1 for systemd to
restart it (``exit``).

Owns: the link, the loop process and its pipe, the generation count, the dead/fault record —
``cmd_lock`` serializes commands and (re)starts, ``death_lock`` makes one recovery of each death.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing as mp
import signal
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from multiprocessing.connection import wait as wait_any
from multiprocessing.process import BaseProcess

import numpy as np

from piezod.bus.codec import RequestError
from piezod.config import DaemonConfig, axis_configs
from piezod.daemon.events import Events
from piezod.driver import driver_class
from piezod.runtime.engine import CAUSE_LOOP_DIED, cause_text, loop_main
from piezod.runtime.link import CommandRecord, DaemonSide, Link
from piezod.runtime.notify import Notifier
from piezod.runtime.runs import RunRegistry
from piezod.runtime.states import FAULT_TEXT, Command, Fault, Refusal, State

log = logging.getLogger("piezod")

STARTUP_TIMEOUT_S = 60.0
SHUTDOWN_TIMEOUT_S = 1.2
SERVE_PERIOD_S = 0.005
COMMAND_TIMEOUT_S = 1.0  # the loop takes a command within this, or it is cancelled
TAKEN_TIMEOUT_S = 2.0  # once taken, the loop answers within this, or the command is reported stalled
ESTOP_TIMEOUT_S = 0.25  # an estop the loop does not acknowledge within this: the loop is killed, output safe


class LoopService:
    def __init__(self, cfg: DaemonConfig, events: Events, runs: RunRegistry, notifier: Notifier,
                 stop_event: threading.Event) -> None:
        self.cfg = cfg
        self.events = events
        self.runs = runs
        self.notifier = notifier
        self.stop_event = stop_event
        self.axis_cfgs = axis_configs(cfg)
        self.axes = [n for n, _ in self.axis_cfgs]
        self.stage = len(self.axes) > 1
        self.driver_classes: list = []  # per axis: the recovery path's class (loaded before the loop starts)
        self.on_events: Callable[[], None] = lambda: None  # drains the loop's events (the run service)
        self.link: Link | None = None
        self.proc: BaseProcess | None = None
        self.conn: Connection | None = None
        self.old_links: list[Link] = []  # links of dead loops: closed at shutdown (a reader may still hold a view)
        self.generation = 0  # loop processes started: ring readers restart their cursor on a change
        self.loop_error: str | None = None
        self.dead = False  # the loop process ended (or was killed): the output went through recovery
        self.dead_status: dict | None = None
        self.last_voltage_v = math.nan
        self.wedged_seq = 0  # a command the loop took and did not finish: no other command until it does
        self.swapping = threading.Event()  # a planned loop restart (profile use): not a death
        self.exit_code = 0
        self.cmd_lock = threading.Lock()
        self.death_lock = threading.Lock()
        self.conn_lock = threading.Lock()  # the pipe: read and closed by one thread at a time
        self._beat = _Heartbeat()

    @property
    def p(self) -> BaseProcess:
        """The loop process (started)."""
        assert self.proc is not None, "the loop was not started"
        return self.proc

    @property
    def d(self) -> DaemonSide:
        """The daemon's side of the link (the loop's shared memory)."""
        assert self.link is not None, "the loop was not started"
        return self.link.daemon

    # -- start -----------------------------------------------------------------------------------
    def load_drivers(self) -> None:
        """Import every axis's driver class now: the recovery path must not import."""
        self.driver_classes = [driver_class(acfg.driver) for _, acfg in self.axis_cfgs]

    def start(self) -> None:
        """Create the link, spawn the loop process (which opens the driver) and wait for it to loop.
        Raises RuntimeError (the loop's own error when it sent one) if it does not start."""
        ctx = mp.get_context("spawn")
        capacity = int(self.cfg.ring_seconds * self.cfg.rate_hz)
        if self.link is not None:
            self.old_links.append(self.link)
        self.link = Link(capacity, ctx=ctx, n_axes=len(self.axes))
        self.generation += 1
        conn, child = ctx.Pipe(duplex=False)
        self.conn = conn
        self.proc = ctx.Process(target=loop_main, args=(self.cfg.model_dump(), self.link.names, self.link.token, child),
                                name=f"piezod-loop-{self.cfg.axis}", daemon=True)
        self.proc.start()
        child.close()
        self.loop_error = None
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        d = self.link.daemon
        while d.get("ready") == 0.0:
            self.drain_messages()
            if not self.p.is_alive() or time.monotonic() > deadline or self.stop_event.is_set():
                break
            wait_any([self.p.sentinel, conn], 0.01)
        self.drain_messages()
        if d.get("ready") != 1.0:
            if self.p.is_alive():
                self.p.kill()
            self.p.join(timeout=5)
            raise RuntimeError(self.loop_error or "the loop process did not start")
        self.dead = False
        self.dead_status = None
        self.wedged_seq = 0
        self._beat = _Heartbeat()

    def drain_messages(self) -> None:
        """The loop's warnings (as events) and its start-up error. The serve thread and a death's
        recovery (an estop's thread) both drain: the pipe is read and closed under ``conn_lock``
        — two threads meeting its end together closed its descriptor twice, and the second
        close's EBADF ended the recovery before the output was driven safe."""
        with self.conn_lock:
            while self.conn is not None and not self.conn.closed:
                try:
                    if not self.conn.poll():
                        return
                    msg = self.conn.recv()
                except (EOFError, OSError):  # the loop process is gone: nothing more will come
                    with contextlib.suppress(OSError):  # a descriptor already gone is as closed
                        self.conn.close()
                    return
                if msg[0] == "warning":
                    log.warning("loop: %s", msg[1])
                    self.events.publish({"kind": "warning", "text": msg[1]})
                elif msg[0] == "error":
                    self.loop_error = msg[1]
                    log.error("loop process failed: %s\n%s", msg[1], msg[2])

    def safe_outputs(self) -> list[float]:
        """The recovery path, for every axis: a fresh driver instance opens the device and drives its
        safe output. Every axis is tried; the first failure is raised after (naming its axis)."""
        volts: list[float] = []
        failed: tuple[str, Exception] | None = None
        for (name, acfg), cls in zip(self.axis_cfgs, self.driver_classes, strict=True):
            try:
                volts.append(cls.safe_output(acfg.driver_config))
            except Exception as exc:  # noqa: BLE001 - the other axes still get their safe output
                volts.append(math.nan)
                failed = failed or (name, exc)
        if failed is not None:
            axis, error = failed
            if not self.stage:
                raise error
            raise RuntimeError(f"axis {axis}: {type(error).__name__}: {error}") from error
        return volts

    # -- watching ----------------------------------------------------------------------------------
    def watch(self) -> None:
        """One pass of the serve thread: wait up to SERVE_PERIOD_S for the loop to end or speak,
        drain what it said, judge its heartbeat, ping systemd's watchdog while it ticks."""
        if self.swapping.is_set():  # a planned restart of the loop: alive, nothing to judge
            self.stop_event.wait(SERVE_PERIOD_S)
            self._beat.swapping(time.monotonic(), self.notifier, self._wd_period())
            return
        if self.dead:  # nothing to watch until reset starts a new loop
            self.stop_event.wait(SERVE_PERIOD_S)
        else:
            try:
                wait_any([self.p.sentinel, *([self.conn] if self.conn is not None else [])], SERVE_PERIOD_S)
            except OSError:
                pass
        self.on_events()
        self.drain_messages()
        if self.dead:
            return
        if not self.p.is_alive() or self.d.get("exited") == 1.0:
            self.on_death(f"the loop process ended ({self._exit_text()})")
            return
        verdict = self._beat.judge(time.monotonic(), int(self.d.get("heartbeat")), self.cfg, self.notifier,
                                   self._wd_period())
        if verdict is not None and verdict[0] == "dead":
            self.kill(verdict[1])
        elif verdict is not None:
            self.events.publish({"kind": "stall", "text": verdict[1], "gap_s": verdict[2]})

    def _wd_period(self) -> float:
        return self.notifier.watchdog_s / 2 if self.notifier.watchdog_s else (self.cfg.watchdog_s or 0.0)

    def _exit_text(self) -> str:
        code = self.p.exitcode
        if code is None:
            return "exited flag set"
        if code < 0:
            return f"killed by {signal.Signals(-code).name}"
        return f"exit code {code}" + (f": {self.loop_error}" if self.loop_error else "")

    # -- death and recovery ------------------------------------------------------------------------
    def kill(self, why: str) -> None:
        """Kill a loop that does not answer, then handle it as a dead loop."""
        if self.p.is_alive():
            self.p.kill()
            self.p.join(timeout=2)
        self.on_death(why)

    def on_death(self, why: str) -> None:
        """The loop is gone: output to safe through the recovery path, fault published, run closed."""
        with self.death_lock:
            if not self.dead and not self.swapping.is_set():
                self._handle_death(why)

    def _handle_death(self, why: str) -> None:
        self.dead = True
        t_dead = time.monotonic()
        try:  # what the loop said last; nothing here may keep the output from the recovery path
            self.drain_messages()
            self.on_events()
        except Exception:  # noqa: BLE001
            log.exception("reading the dead loop's last messages and events")
        st = self.d.status()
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
            self.events.publish({"kind": "run_ended", "t_s": st.t_s, "unix_s": unix, "run_id": info.run_id,
                                 "cause": cause_text(CAUSE_LOOP_DIED), "fault": fault})
        self.events.publish({"kind": "state", "t_s": st.t_s, "unix_s": unix, "run_id": None,
                             "from": State(st.state).name.lower(), "to": "fault",
                             "cause": cause_text(CAUSE_LOOP_DIED), "fault": fault, "text": why})
        if math.isfinite(safe_v):
            self.events.publish({"kind": "output_safe", "t_s": st.t_s, "unix_s": time.time(), "run_id": None,
                                 "cause": recovery, "voltage_v": safe_v, "recovery_s": recovery_s})
        self.notifier.send(f"STATUS=fault: {why}; {recovery}")
        if self.cfg.supervision.on_loop_death == "exit":
            self.exit_code = 1
            self.stop_event.set()

    # -- commands ----------------------------------------------------------------------------------
    def command(self, rec: CommandRecord, timeout_s: float = COMMAND_TIMEOUT_S) -> Refusal:
        """Post a command and return the loop's verdict. The answer is the truth: a command the loop
        did not take within timeout_s is cancelled (RequestError ``timeout``) and never executes."""
        name = rec.kind.name.lower()
        with self.cmd_lock:
            d = self.d
            if self.dead:
                why = self.dead_status["why"] if self.dead_status else "it died"
                raise RequestError("in_fault", f"{name} refused: the loop process is not running "
                                   f"({why}); reset starts a new one")
            if self.wedged_seq and d.answered(self.wedged_seq) is None:
                raise RequestError("stalled", f"{name} refused: the loop has not finished the previous command")
            self.wedged_seq = 0
            seq = d.post(rec)
            res = d.wait_answer(seq, timeout_s, self.p.is_alive)
            if res is not None:
                return res
            if d.cancel():
                raise RequestError("timeout", f"the loop did not take {name} within {timeout_s:g} s; it was "
                                   "cancelled and will not execute")
            res = d.wait_answer(seq, TAKEN_TIMEOUT_S, self.p.is_alive)
            if res is not None:
                return res
            self.wedged_seq = seq
            raise RequestError("stalled", f"the loop took {name} but has not finished it within "
                               f"{timeout_s + TAKEN_TIMEOUT_S:g} s; it is stalled or dead (see status)")

    def estop(self) -> dict:
        """Emergency stop, behind nothing: its own counter on the link, no command lock. A loop that
        does not acknowledge within ESTOP_TIMEOUT_S is killed and the output driven safe by the
        recovery path — the answer says which happened."""
        if self.dead:
            return {"ok": True, "command": "estop", "state": "fault", "via": "recovery (the loop is not running)",
                    "voltage_v": self.last_voltage_v}
        d = self.d
        n = d.estop()
        deadline = time.monotonic() + ESTOP_TIMEOUT_S
        while not d.estop_acked(n):
            if time.monotonic() > deadline or not self.p.is_alive():
                self.kill(f"the loop did not acknowledge estop within {ESTOP_TIMEOUT_S:g} s; it was killed")
                return {"ok": True, "command": "estop", "state": "fault", "via": "recovery (the loop did not answer)",
                        "voltage_v": self.last_voltage_v}
            time.sleep(0.0001)
        return {"ok": True, "command": "estop", "state": self.state_name(), "via": "loop"}

    def stop_process(self, why: str, timeout_s: float = 1.0) -> bool:
        """The one way to stop the loop process: shutdown posted (its output ramps to safe and it
        exits); one that does not exit within SHUTDOWN_TIMEOUT_S is killed, and its output then goes
        through the recovery path (as a death, unless a swap is under way: then silently). True if it
        exited by itself."""
        if self.dead or not self.p.is_alive() or self.d.get("exited") == 1.0:
            self.p.join(timeout=SHUTDOWN_TIMEOUT_S)
            return True
        try:
            self.command(CommandRecord(Command.SHUTDOWN), timeout_s=timeout_s)
        except RequestError as exc:
            log.error("%s: the loop did not acknowledge shutdown: %s", why, exc.message)
        self.p.join(timeout=SHUTDOWN_TIMEOUT_S)
        if not self.p.is_alive():
            return True
        log.error("%s: the loop process did not exit; killing it and driving the output safe", why)
        self.p.kill()
        self.p.join(timeout=2)
        if self.swapping.is_set():
            self.safe_outputs()
        else:
            self.on_death(f"the loop did not exit ({why})")
        return False

    def restart(self) -> None:
        """reset after the loop process died: a new loop process, idle at the safe output."""
        with self.cmd_lock:
            self.p.join(timeout=1)
            try:
                self.start()
            except RuntimeError as exc:
                raise RequestError("failed", f"reset: the new loop process did not start: {exc}") from None
        self.events.publish({"kind": "state", "from": "fault", "to": "idle", "cause": "command reset",
                             "text": "a new loop process started", "run_id": None})

    def restart_with(self, new_cfg: DaemonConfig, old_cfg: DaemonConfig) -> None:
        """Stop the loop cleanly (its output to safe), start a new one on new_cfg; if that fails,
        the old configuration again; if that fails too, the axis is in fault (the recovery path)."""
        self.swapping.set()
        try:
            self.stop_process("profile use")
            self.on_events()
            self.drain_messages()
            with self.cmd_lock:
                self.cfg = new_cfg
                try:
                    self.start()
                    return
                except RuntimeError as exc:
                    why = str(exc)
                self.cfg = old_cfg
                try:
                    self.start()
                except RuntimeError as exc2:
                    why = f"{why}; the previous profile did not start either: {exc2}"
                    self.swapping.clear()
                    self.on_death(f"profile use: {why}")
                    raise RequestError("failed", f"profile use: the loop did not start: {why}") from None
            raise RequestError("failed", f"profile use: the loop did not start on the new profile ({why}); "
                               "the previous one is back in use")
        finally:
            self.swapping.clear()

    def close(self) -> None:
        """After the loop has stopped: the pipe and every link this daemon made."""
        if self.proc is not None:
            self.p.join(timeout=0.5)
        if self.conn is not None:
            with self.conn_lock, contextlib.suppress(OSError):
                self.conn.close()
        for link in (*self.old_links, *([self.link] if self.link is not None else [])):
            link.close()

    def abort(self) -> None:
        """Undo a start that failed part way: nothing left running, the output safe."""
        if self.proc is not None and self.p.is_alive():
            self.p.kill()
            self.p.join(timeout=2)
            if not self.dead:
                try:
                    self.safe_outputs()
                except Exception:  # noqa: BLE001
                    log.exception("recovery after a failed start")
        if self.conn is not None:
            with self.conn_lock, contextlib.suppress(OSError):
                self.conn.close()
        if self.link is not None:
            self.link.close()

    def state_name(self, st=None) -> str:
        """The state's name, from ``st`` (a status snapshot already read) or a fresh one."""
        if self.dead:
            return "fault"
        return State((st or self.d.status()).state).name.lower()


class _Heartbeat:
    """The loop's heartbeat as the serve thread sees it: a stall is reported once, a loop silent for
    longer than supervision.loop_dead_s is dead; a pause of the daemon's own process gives the loop
    fresh time; the systemd watchdog is pinged only while the loop ticks."""

    def __init__(self) -> None:
        now = time.monotonic()
        self.last_beat, self.beat_at, self.last_poll, self.reported = -1, now, now, False
        self.next_wd = now

    def swapping(self, now: float, notifier: Notifier, wd_period: float) -> None:
        self._ping(now, notifier, wd_period, alive=True)
        self.last_beat, self.beat_at, self.last_poll = -1, now, now

    def judge(self, now: float, beat: int, cfg: DaemonConfig, notifier: Notifier, wd_period: float):
        """None, ("dead", why, 0.0) or ("stall", text, gap_s)."""
        verdict: tuple[str, str, float] | None = None
        if beat != self.last_beat:
            self.last_beat, self.beat_at, self.reported = beat, now, False
        elif now - self.last_poll > 0.1:
            self.beat_at = now  # this process itself was not running: the loop gets fresh time
        elif now - self.beat_at > cfg.supervision.loop_dead_s:
            verdict = ("dead", f"the loop process stalled: no tick for {now - self.beat_at:.3g} s "
                               f"(supervision.loop_dead_s = {cfg.supervision.loop_dead_s:g} s); it was killed", 0.0)
        elif now - self.beat_at > cfg.safety.max_gap_s and not self.reported:
            self.reported = True
            gap = now - self.beat_at
            verdict = ("stall", f"the loop has not ticked for {1e3 * gap:.0f} ms", gap)
        if verdict is None or verdict[0] != "dead":
            self._ping(now, notifier, wd_period, alive=self.beat_at == now)
        self.last_poll = now
        return verdict

    def _ping(self, now: float, notifier: Notifier, wd_period: float, alive: bool) -> None:
        if wd_period and now >= self.next_wd:
            if alive:  # only a loop that still ticks is reported alive
                notifier.send("WATCHDOG=1")
            self.next_wd = now + wd_period


class LoopSamples:
    """The sample source the telemetry publisher and the run logger read (narrow: the loop service
    only; a new loop process brings a new ring, which ``generation`` tells)."""

    def __init__(self, loop: LoopService, dt: float) -> None:
        self._loop = loop
        self.dt = dt
        self.axes = tuple(loop.axes)  # the stage's axis names, in the ring's order

    @property
    def capacity(self) -> int:
        return self._loop.d.capacity

    @property
    def generation(self) -> int:
        return self._loop.generation

    def seq(self) -> int:
        return self._loop.d.sample_seq()

    def rows(self, start: int, end: int, axis: int = 0) -> np.ndarray:
        return self._loop.d.rows(start, end, axis)

    def ticks(self, start: int, end: int) -> np.ndarray:
        """Every axis's samples of ticks [start, end): shape (n, axes, columns)."""
        return self._loop.d.ticks(start, end)

    @property
    def t0_unix(self) -> float:
        return self._loop.d.t0_unix

    def finished(self) -> bool:
        """True when no more samples will come from this loop (it has exited or died)."""
        return self._loop.dead or self._loop.d.get("exited") == 1.0
