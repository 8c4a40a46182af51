"""Each axis as process variables of a real IOC: pythonSoftIOC's records (EPICS base's IOC core,
serving Channel Access and pvAccess) over an AxisLink (piezod/epics/link.py). docs/epics.md lists
the PVs and what a put does.

Threads: the CA/PVA servers' threads run a record's ``validate`` (the checks and the daemon's
verdict on a put, synchronously: a refused put leaves the record at its previous value); the
asyncio dispatcher's thread runs ``on_update`` (VAL's put callback, completed when the move is
done); one updater thread refreshes every axis's PVs at ``rbv_rate_hz``."""

from __future__ import annotations

import asyncio
import functools
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from softioc import alarm, builder

from piezod.client import ClientError, trajectory_spec
from piezod.epics.link import AxisLink
from piezod.epics.moves import FAULT_STATE, RUNNING_STATE, STATES, Move, move_spec, target_refusal

log = logging.getLogger("piezod.epics")

FAULT_CHARS = 1024  # FAULT and RUN_MSG: long strings (a char waveform; `caget -S`)
ALARM_REFRESH_S = 1.0  # while the daemon is silent, the output records' INVALID alarm is put again this often
CONTROL_ASG = "PIEZO_CONTROL"  # access security groups (docs/epics.md#access-security)
ESTOP_ASG = "PIEZO_ESTOP"
RUN_NAMES = ("square", "trapezoid")  # the shipped trajectories RUN takes by name (piezod.control.trajectory.PAPER)
RUN_SUFFIXES = (".yaml", ".yml", ".json", ".csv")


@dataclass(frozen=True)
class AxisOptions:
    prefix: str  # e.g. "PIEZO:x:"
    tolerance_nm: float = 1.0  # RDBD: DMOV needs the readback this close to VAL
    velocity_nm_per_s: float = 2000.0  # VELO: a move's ramp speed
    settle_s: float = 0.5  # after the move's run: how long RBV may take to come within RDBD
    trajectory_dir: str | None = None  # RUN also takes NAME for NAME.yaml/.json/.csv in this directory


class _Internal(threading.local):
    active = False


_internal = _Internal()


def _internally(fn: Callable[[], None]) -> None:
    """Run fn, which sets an output record itself (its alarm): that record's validate refuses the
    put as a request, so nothing is sent to the daemon, while the alarm is applied."""
    _internal.active = True
    try:
        fn()
    finally:
        _internal.active = False


class AxisPVs:
    """One axis's records and what they do."""

    def __init__(self, link: AxisLink, opts: AxisOptions) -> None:
        self.link, self.opts = link, opts
        self._lock = threading.RLock()
        self.move: Move | None = None
        self._move_done = threading.Event()
        self._move_done.set()
        self._val_wait: threading.Event | None = None  # what VAL's put callback waits for
        self._answering: bool | None = None
        self._alarm_put_at = -math.inf
        self._last_sample_unix: float | None = None
        self._last_run: str | None = None
        self._fault_text = ""
        p = opts.prefix
        common: dict[str, Any] = {}
        ctl: dict[str, Any] = {"ASG": CONTROL_ASG}
        self.val = builder.aOut(p + "VAL", initial_value=0.0, EGU="nm", PREC=3, always_update=True, blocking=True,
                                validate=self._validate_val, on_update=self._on_val,
                                DESC="setpoint [nm]: a move", **ctl)
        self.rbv = builder.aIn(p + "RBV", initial_value=math.nan, EGU="nm", PREC=3, TSE=-2, MDEL=-1,
                               DESC="readback [nm], telemetry time", **common)
        self.drvh = builder.aIn(p + "DRVH", initial_value=math.nan, EGU="nm", PREC=3, DESC="high position limit [nm]")
        self.drvl = builder.aIn(p + "DRVL", initial_value=math.nan, EGU="nm", PREC=3, DESC="low position limit [nm]")
        self.rdbd = builder.aOut(p + "RDBD", initial_value=opts.tolerance_nm, EGU="nm", PREC=3,
                                 validate=self._validate_positive, DESC="DMOV tolerance [nm]", **ctl)
        self.velo = builder.aOut(p + "VELO", initial_value=opts.velocity_nm_per_s, EGU="nm/s", PREC=1,
                                 validate=self._validate_positive, DESC="move speed [nm/s]", **ctl)
        self.dmov = builder.boolIn(p + "DMOV", "moving", "done", initial_value=1, DESC="1: move done, settled")
        self.movn = builder.boolIn(p + "MOVN", "stopped", "moving", initial_value=0, DESC="1: a run is moving")
        self.stop = builder.boolOut(p + "STOP", "-", "STOP", initial_value=0, always_update=True,
                                    validate=self._command("STOP", self._do_stop), DESC="stop: hold here", **ctl)
        self.estop = builder.boolOut(p + "ESTOP", "-", "ESTOP", initial_value=0, always_update=True, ASG=ESTOP_ASG,
                                     validate=self._command("ESTOP", self._do_estop), DESC="emergency stop: 0 V")
        self.reset = builder.boolOut(p + "RESET", "-", "RESET", initial_value=0, always_update=True,
                                     validate=self._command("RESET", self._do_reset), DESC="reset a fault", **ctl)
        self.state = builder.mbbIn(p + "STATE", *[(s, "MAJOR") if s == "fault" else s for s in STATES],
                                   initial_value=0, DESC="the daemon's state")
        self.fault = builder.longStringIn(p + "FAULT", length=FAULT_CHARS, initial_value="",
                                          DESC="last fault or refusal")
        self.volt = builder.aIn(p + "VOLT", initial_value=math.nan, EGU="V", PREC=3, DESC="output voltage [V]")
        self.missed = builder.longIn(p + "MISSED", initial_value=0, DESC="missed loop deadlines")
        self.run = builder.stringOut(p + "RUN", initial_value="", always_update=True,
                                     validate=self._validate_run, DESC="start a named trajectory", **ctl)
        self.run_id = builder.stringIn(p + "RUN_ID", initial_value="", DESC="the last run's id")
        self.run_msg = builder.longStringIn(p + "RUN_MSG", length=FAULT_CHARS, initial_value="",
                                            DESC="the last run's outcome")
        self._inputs: list[Any] = [self.rbv, self.drvh, self.drvl, self.dmov, self.movn, self.state, self.fault,
                                   self.volt, self.missed, self.run_id, self.run_msg]
        self._outputs: list[Any] = [self.val, self.rdbd, self.velo, self.stop, self.estop, self.reset, self.run]

    # -- alarms ---------------------------------------------------------------------------------
    def _sev(self) -> tuple[int, int]:
        return (alarm.NO_ALARM, alarm.NO_ALARM) if self._answering else (alarm.INVALID_ALARM, alarm.COMM_ALARM)

    def _put_in(self, rec: Any, value: Any, force: bool = False, **kw: Any) -> None:
        """Set an input record (with the axis's alarm) if its value changed, or if force."""
        if rec is self.fault or rec is self.run_msg:
            value = str(value)[:FAULT_CHARS - 1]
        if force or rec.get() != value:
            sev, stat = self._sev()
            if rec is self.fault and self._answering and self._in_fault():
                sev, stat = alarm.MAJOR_ALARM, alarm.STATE_ALARM
            rec.set(value, severity=sev, alarm=stat, **kw)

    def _in_fault(self) -> bool:
        s = self.link.sample
        return s is not None and s.state == FAULT_STATE

    def _put_alarms(self) -> None:
        """Every record's alarm as the link is now: INVALID/COMM while the daemon is silent."""
        sev, stat = self._sev()
        for rec in self._inputs:
            self._put_in(rec, rec.get(), force=True)
        for rec in self._outputs:
            _internally(functools.partial(rec.set_alarm, sev, stat))
        self._alarm_put_at = time.monotonic()

    # -- refusals -------------------------------------------------------------------------------
    def refuse(self, why: str) -> bool:
        """A put refused: its reason in FAULT, the put rejected (the record keeps its value)."""
        log.warning("%s %s", self.opts.prefix, why)
        self._fault_text = why
        self._put_in(self.fault, why, force=True)
        return False

    def _silent(self) -> str | None:
        if self.link.answering(time.monotonic()):
            return None
        if self.link.unsupported is not None:
            return self.link.unsupported
        return f"no_daemon: piezod axis {self.link.axis} does not answer (no telemetry or status)"

    # -- VAL: a move ----------------------------------------------------------------------------
    def _validate_val(self, rec: Any, value: float) -> bool:
        if _internal.active:
            self._val_wait = None
            return True
        why = self._silent() or target_refusal(float(value), self.link.limits_nm())
        s = self.link.sample
        if why is None and s is not None and s.state == FAULT_STATE:
            why = f"VAL {value:g} nm refused: in_fault: the axis is in fault (RESET first)"
        if why is not None:
            return self.refuse(why)
        assert s is not None
        start = s.position_nm if math.isfinite(s.position_nm) else s.setpoint_nm
        spec = move_spec(start, float(value), float(self.velo.get()))
        try:
            accepted = self.link.client.run(spec)
        except ClientError as exc:
            return self.refuse(f"VAL {value:g} nm refused by piezod: {exc.code}: {exc.message}")
        with self._lock:
            self.move = Move(target_nm=float(value), run_id=str(accepted["run_id"]),
                             duration_s=float(accepted.get("duration_s") or 0.0), accepted_at=time.monotonic(),
                             settle_s=self.opts.settle_s)
            self._move_done = threading.Event()
            self._val_wait = self._move_done
            self._put_in(self.dmov, 0)
            self._put_in(self.movn, 1)
        return True

    async def _on_val(self, value: float) -> None:
        """VAL's put callback completes when the move is done (DMOV 1): `caput -c` waits for it."""
        wait, move = self._val_wait, self.move
        if wait is None or move is None:
            return
        await asyncio.to_thread(wait.wait, move.duration_s + move.settle_s + 10.0)

    def _validate_positive(self, rec: Any, value: float) -> bool:
        if _internal.active:
            return True
        if not (math.isfinite(value) and value > 0):
            return self.refuse(f"{rec.name.rsplit(':', 1)[-1]} {value!r} refused: a positive number is needed")
        return True

    # -- commands -------------------------------------------------------------------------------
    def _command(self, name: str, do: Callable[[], None]) -> Callable[[Any, Any], bool]:
        def validate(rec: Any, value: Any) -> bool:
            if _internal.active:
                return False
            if not value:
                return True  # 0: nothing asked
            try:
                do()
            except ClientError as exc:
                return self.refuse(f"{name} refused by piezod: {exc.code}: {exc.message}")
            return True
        return validate

    def _do_stop(self) -> None:
        """STOP holds where the axis is: a run or a stream is held (``hold``); an axis that is not
        moving has nothing to stop."""
        s = self.link.sample
        if s is not None and STATES[s.state] in ("running", "streaming"):
            self.link.client.hold()

    def _do_estop(self) -> None:
        self.link.client.estop()

    def _do_reset(self) -> None:
        self.link.client.reset()

    def _validate_run(self, rec: Any, value: str) -> bool:
        if _internal.active:
            return False
        name = str(value).strip()
        if not name:
            return True
        why = self._silent()
        if why is not None:
            return self.refuse(f"RUN {name!r} refused: {why}")
        try:
            spec = self._run_spec(name)
        except (ValueError, OSError) as exc:
            return self.refuse(f"RUN {name!r} refused: {exc}")
        try:
            accepted = self.link.client.run(spec)
        except ClientError as exc:
            return self.refuse(f"RUN {name!r} refused by piezod: {exc.code}: {exc.message}")
        self._last_run = str(accepted["run_id"])
        self._put_in(self.run_id, self._last_run[:39])
        self._put_in(self.run_msg, f"accepted: {name}, {accepted.get('duration_s')} s")
        return True

    def _run_spec(self, name: str) -> dict:
        if name in RUN_NAMES:
            return trajectory_spec(name)
        d = self.opts.trajectory_dir
        if d is None or "/" in name or name.startswith("."):
            raise ValueError(f"not a trajectory name: {', '.join(RUN_NAMES)}"
                             + (f", or a file's name in {d}" if d else " (no --trajectory-dir given)"))
        for suffix in ("", *RUN_SUFFIXES):
            path = Path(d) / (name + suffix)
            if path.suffix in RUN_SUFFIXES and path.is_file():
                return trajectory_spec(str(path))
        raise ValueError(f"no trajectory {name!r} in {d}")

    # -- the updater ----------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """Refresh the PVs from what the link heard (the updater thread, rbv_rate_hz times a second)."""
        answering = self.link.answering(now)
        if answering != self._answering:
            self._answering = answering
            self._put_alarms()
            if not answering and self.link.unsupported is not None:
                self.refuse(self.link.unsupported)
            elif not answering:
                log.warning("%s piezod axis %s silent: PVs INVALID", self.opts.prefix, self.link.axis)
            with self._lock:
                if not answering and self.move is not None and not self.move.done:
                    self._end_move(f"ended: piezod axis {self.link.axis} stopped answering")
        elif not answering and self.link.unsupported is not None and self._fault_text != self.link.unsupported:
            self.refuse(self.link.unsupported)  # learnt after the axis was first seen silent (its first status)
        elif not answering and now - self._alarm_put_at > ALARM_REFRESH_S:
            self._put_alarms()  # an output record busy in a put when the daemon went silent takes it now
        self._events(now)
        s = self.link.sample
        if s is not None and answering:
            if s.unix_s != self._last_sample_unix:
                self._last_sample_unix = s.unix_s
                self._put_in(self.rbv, s.position_nm, force=True, timestamp=s.unix_s)
            self._put_in(self.volt, s.voltage_v)
            self._put_in(self.state, s.state)
        st = self.link.status
        if st is not None and answering:
            lim = self.link.limits_nm()
            if lim is not None:
                self._put_in(self.drvl, lim[0])
                self._put_in(self.drvh, lim[1])
            missed = (st.get("loop") or {}).get("missed")
            if isinstance(missed, int):
                self._put_in(self.missed, min(missed, 2**31 - 1))
        with self._lock:
            m = self.move
            if m is not None and not self._move_done.is_set():
                if s is not None:
                    m.check(s.position_nm, float(self.rdbd.get()), now, s.state)
                if m.done:  # by check, or by its run's end event
                    self._end_move(m.outcome)
            moving = (m is not None and not m.done) or (s is not None and s.state == RUNNING_STATE)
            self._put_in(self.movn, int(moving))

    def _end_move(self, outcome: str) -> None:
        m = self.move
        assert m is not None
        if not m.done:
            m.end(outcome)
        if m.outcome != "done":
            self.refuse(f"move to {m.target_nm:g} nm: {m.outcome}")
        self._put_in(self.dmov, 1)
        self._move_done.set()

    def _events(self, now: float) -> None:
        while True:
            try:
                ev = self.link.events.get_nowait()
            except Exception:  # noqa: BLE001 - queue.Empty
                return
            kind = ev.get("kind")
            with self._lock:
                if self.move is not None:
                    self.move.on_event(ev, now)
            fault = ev.get("fault")
            if kind == "state" and ev.get("to") == "fault" and isinstance(fault, dict):
                self.refuse(f"fault: {fault.get('code')}: {fault.get('text') or ev.get('text') or ''}".rstrip(": "))
            run_id = ev.get("run_id")
            if kind == "run_started" and isinstance(run_id, str):
                self._last_run = run_id
                self._put_in(self.run_id, run_id[:39])
                self._put_in(self.run_msg, "running")
            elif kind in ("run_finished", "run_ended") and run_id == self._last_run:
                word = "finished" if kind == "run_finished" else "ended"
                self._put_in(self.run_msg, f"{word}: {ev.get('cause') or ''}".rstrip(": "))


class Ioc:
    """The IOC's axes and their updater thread. Build every axis (``add``) before iocInit."""

    def __init__(self, rbv_rate_hz: float = 10.0) -> None:
        if not (math.isfinite(rbv_rate_hz) and 0 < rbv_rate_hz <= 1000):
            raise ValueError(f"rbv_rate_hz must be in (0, 1000], got {rbv_rate_hz!r}")
        self.period_s = 1.0 / rbv_rate_hz
        self.axes: list[AxisPVs] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pv-updater", daemon=True)

    def add(self, link: AxisLink, opts: AxisOptions) -> AxisPVs:
        pvs = AxisPVs(link, opts)
        self.axes.append(pvs)
        return pvs

    def start(self) -> None:
        """After iocInit: the links' subscriptions and polls, then the updater."""
        for a in self.axes:
            a.link.start()
        self._thread.start()

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            for a in self.axes:
                try:
                    a.tick(now)
                except Exception:  # noqa: BLE001 - one axis's defect must not stop the others' PVs
                    log.exception("%s updating the PVs failed", a.opts.prefix)
            next_t += self.period_s
            if next_t < now:  # fell behind (a stall): keep the rate from now on, no burst
                next_t = now + self.period_s
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        for a in self.axes:
            a.link.close()
