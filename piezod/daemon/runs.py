"""Runs: acceptance, planning, the hand-over to the loop, and the run's record (docs/daemon.md).

**One decision.** Whether a run may start is the supervisor's (``piezod.runtime.supervisor.step``
on ``RUN``): ``busy_reason`` asks it of the state the loop last published, before the costly
validation, and the loop asks it again of its own state when the run arrives — the same function,
so the two cannot disagree about the table. Nothing is armed before the loop's decision.

**A run that cannot be recorded is refused** (docs/runlog.md#a-full-disk): with recording on, a run
is accepted only when the runs directory has ``rerun.min_free_mb`` free, the recording is not
stopped, and the run's ``started`` line is on disk (with room reserved for its ``ended`` line);
otherwise the answer is ``unrecordable`` and nothing moves.

Owns: the run counter and the registry of this process's runs (under ``run_lock``, held from the
decision to the hand-over, so no two runs race for the loop).
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

import numpy as np

from piezod.bus.codec import RequestError
from piezod.control.paths import NAMED as PLANE_KINDS
from piezod.control.paths import StagePath, stage_from_spec, validate_stage
from piezod.control.trajectory import TrajectoryError, from_spec, validate
from piezod.daemon.events import Events
from piezod.daemon.loop import LoopService
from piezod.daemon.profiles import AxisSetup
from piezod.runlog.disk import DiskGuard, RecordingError
from piezod.runtime.engine import cause_text
from piezod.runtime.link import CommandRecord
from piezod.runtime.runs import RunInfo, RunRegistry
from piezod.runtime.states import FAULT_TEXT, Command, Event, Fault, Refusal, State
from piezod.runtime.supervisor import Ev, Situation, step

if TYPE_CHECKING:
    from piezod.runlog.index import RunIndex
    from piezod.runlog.logger import RunLogger

APPROACH_MIN_NM = 0.5  # a stage's path starting farther than this from an axis: an approach first
APPROACH_MIN_S = 0.02  # the approach lasts at least this
APPROACH_NM_PER_S = 10_000.0  # and no faster than 10 um/s on average
REFUSAL_CODE = {Refusal.BUSY: "busy", Refusal.IN_FAULT: "in_fault", Refusal.NOT_APPLICABLE: "not_applicable",
                Refusal.BAD_REQUEST: "bad_request", Refusal.FAILED: "failed"}


def approach(refs: list[np.ndarray], here: list[float], setup: AxisSetup) -> tuple[list[np.ndarray], float]:
    """A stage's run begins where its axes are: when a path starts more than APPROACH_MIN_NM from
    an axis's reading, every axis first moves to the path's start on a half-cosine,
    y(s) = here + (start - here)(1 - cos(pi s))/2, over max(APPROACH_MIN_S, distance /
    APPROACH_NM_PER_S) (docs/daemon.md#stages). Returns the references and the approach [s]."""
    dist = max(abs(r[0] - h) for r, h in zip(refs, here, strict=True))
    if not dist > APPROACH_MIN_NM:
        return refs, 0.0
    dt = setup.dt
    n = int(math.ceil(max(APPROACH_MIN_S, dist / APPROACH_NM_PER_S) / dt))
    shape = 0.5 - 0.5 * np.cos(np.pi * np.arange(n) / n)
    out = []
    for name, r, h in zip(setup.axes, refs, here, strict=True):
        pre = h + (r[0] - h) * shape
        lim = setup.limits[name]
        need = float(np.max(np.abs(np.diff(np.append(pre, r[0]))))) / dt / lim.gain_min_nm_per_v
        if need > lim.slew_v_per_s or not lim.position_min_nm <= h <= lim.position_max_nm:
            raise RequestError("trajectory", f"axis {name}: the approach from {h:.6g} nm to the path's start "
                               f"{r[0]:.6g} nm cannot be made within the slew and position limits", "trajectory")
        out.append(np.concatenate([pre, r]))
    return out, n * dt


class RunService:
    def __init__(self, setup: Callable[[], AxisSetup], loop: LoopService, events: Events, runs: RunRegistry) -> None:
        """setup(): the axis's setup now (the profile service's snapshot)."""
        self.setup = setup
        self.loop = loop
        self.events = events
        self.runs = runs
        self.run_lock = threading.Lock()
        self.run_num = 0
        self.index: RunIndex | None = None  # once the daemon has started
        self.logger: RunLogger | None = None  # when recording is on
        self._events_lock = threading.Lock()

    # -- acceptance ----------------------------------------------------------------------------
    def busy_reason(self, what: str = "run") -> RequestError | None:
        """Why a run would be refused right now (cheap: before any validation), or None — the
        supervisor's own decision on RUN in the state the loop last published."""
        if self.loop.dead:
            return RequestError("in_fault", f"{what} refused: the loop process is not running; reset starts a new one")
        st = self.loop.d.status()
        state = State(st.state)
        decision = step(Situation(state, armed=bool(st.armed)), Ev.RUN)
        if decision.taken:
            return None
        if decision.refusal is Refusal.IN_FAULT:
            return RequestError("in_fault", f"{what} refused: the daemon is in fault (reset first)")
        why = "a run is armed" if st.armed else f"the daemon is {state.name.lower()}"
        return RequestError(REFUSAL_CODE[decision.refusal], f"{what} refused: {why}")

    @contextlib.contextmanager
    def idle(self, prefix: str) -> Iterator[None]:
        """Hold the run lock while the axis is free for a run: no run is accepted meanwhile (a
        profile swap, a calibration's hand-over). Raises the busy reason, its message prefixed."""
        with self.run_lock:
            if (busy := self.busy_reason()) is not None:
                raise RequestError(busy.code, prefix + busy.message.removeprefix("run refused: "))
            yield

    def recording_refusal(self) -> str | None:
        """Why a run could not be recorded now (recording on), or None."""
        s = self.setup()
        if not s.cfg.rerun.enabled or self.index is None:
            return None
        if self.logger is not None and (why := self.logger.refusal()) is not None:
            return why
        guard = DiskGuard(self.index.dir, int(s.cfg.rerun.min_free_mb * 1e6))
        if not guard.ok():
            return f"{self.index.dir}: {guard.why()} (rerun.min_free_mb)"
        return None

    # -- a run -----------------------------------------------------------------------------------
    def submit(self, spec, start_at: float | None = None) -> dict:
        """Check the daemon is free (cheap, first), then validate the path of every axis it names
        (piezod.control.paths), sample it where the loop will, hand it to the loop; returns the
        accepted run. An axis of the stage the path does not name holds its present setpoint."""
        with self.run_lock:
            if (busy := self.busy_reason()) is not None:
                raise busy
            s = self.setup()
            axes = s.axes
            try:
                if (not s.stage and isinstance(spec, dict) and spec.get("kind") not in PLANE_KINDS
                        and "axis" not in spec and "axes" not in spec):
                    traj = from_spec(spec)  # a single axis: its trajectory as it always was
                    path = StagePath(traj.kind, {axes[0]: traj}, traj.duration_s, traj.spec())
                    refs = {axes[0]: validate(traj, s.primary_limits)}
                else:
                    path = stage_from_spec(spec, axes)
                    refs = validate_stage(path, s.limits)  # the very samples the loop follows
            except TrajectoryError as exc:
                raise RequestError("trajectory", str(exc), f"trajectory.{exc.field}") from None
            n = next(iter(refs.values())).size
            st = self.loop.d.status()
            here = [y if y == y else (sp if sp == sp else 0.0) for _, y, sp in st.axes]
            ordered = [refs[name] if name in refs else np.full(n, here[a])  # not in the path: it holds
                       for a, name in enumerate(axes)]
            spec_doc, duration_s = path.spec(), path.duration_s
            if s.stage:
                ordered, approach_s = approach(ordered, here, s)
                if approach_s:
                    spec_doc = {**spec_doc, "approach_s": approach_s}
                    duration_s += approach_s
            return self.hand_over(ordered, spec_doc, duration_s, start_at)

    def hand_over(self, refs: list[np.ndarray], spec: dict, duration_s: float, start_at: float | None,
                  playback: bool = False) -> dict:
        """Hand checked references (one per axis, one length) to the loop as a run (run_lock held):
        its record first (refused if it cannot be written), then the loop's decision."""
        s = self.setup()
        cfg = s.cfg
        ref = refs[0]
        n_ticks = ref.size - 1
        if (why := self.recording_refusal()) is not None:
            raise RequestError("unrecordable", f"run refused: it could not be recorded: {why}", "rerun")
        self.run_num += 1
        num = self.run_num
        run_id = f"{cfg.axis}-{time.strftime('%Y%m%dT%H%M%S')}-{num:04d}"
        info = RunInfo(run_id=run_id, num=num, spec=spec, duration_s=duration_s, ticks=n_ticks, start_at=start_at)
        index = self.index
        if cfg.rerun.enabled:
            assert index is not None, "the daemon has not started"
            try:  # on disk before the loop hears of it: a run the index does not hold never moves the stage
                index.started(run_id, cfg.axis, spec, duration_s,
                                   {"profile": s.profile.name, "profile_file": cfg.profile,
                                    "profile_store_name": s.active_name, "controller": s.controller_desc})
            except RecordingError as exc:
                raise RequestError("unrecordable", f"run refused: it could not be recorded: {exc}", "rerun") from None
        self.runs.add(info)
        for a, r in enumerate(refs):
            half = self.loop.d.write_reference(r, a)
        try:
            result = self.loop.command(CommandRecord(Command.RUN, num, half, ref.size,
                                                     math.nan if start_at is None else float(start_at), playback))
        except RequestError as exc:
            self._withdraw(num, run_id, exc.message)
            raise
        if result is not Refusal.OK:
            why = f"run refused: the daemon is {self.loop.state_name()}"
            self._withdraw(num, run_id, why)
            raise RequestError(REFUSAL_CODE[result], why)
        return {"ok": True, "run_id": run_id, "start_at": start_at, "duration_s": duration_s,
                "ticks": n_ticks, "trajectory": spec,
                "file": str(index.rrd_path(run_id)) if cfg.rerun.enabled and index is not None else None}

    def _withdraw(self, num: int, run_id: str, why: str) -> None:
        """The loop refused a run already in the index: the index says it never ran."""
        self.runs.remove(num)
        if self.setup().cfg.rerun.enabled and self.index is not None:
            try:
                self.index.withdrawn(run_id, why)
            except RecordingError as exc:
                self.events.warn("index", f"run index: {exc}")

    # -- the loop's events -------------------------------------------------------------------------
    def drain_events(self) -> None:
        """The loop's new events, as documents, to every listener (the serve thread)."""
        if self.loop.link is None:
            return
        with self._events_lock:
            rows = list(self.loop.d.new_events())
            if rows:  # what the loop said before these events (a driver's own words at its fault) is
                self.loop.drain_messages()  # in the pipe already: logged and published first
            for row in rows:
                self.events.publish(self.describe_event(row))

    def describe_event(self, row) -> dict:
        seq, t, kind, frm, to, cause, run, fault, unix, arg, axis = row
        kind = Event(int(kind))
        num = int(run)
        cause_s = cause_text(int(cause))
        fault_doc: dict[str, str] | None = None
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
                info = self.runs.ended(num, cause_s, fault_doc["code"] if fault_doc else None)
        doc: dict[str, Any] = {"kind": kind.name.lower(), "seq": int(seq), "t_s": float(t),
               "unix_s": float(unix if unix else self.loop.d.t0_unix + t),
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
                fault_doc["axis"] = self.loop.axes[int(axis) - 1]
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
        if self.index is not None and self.setup().cfg.rerun.enabled:
            try:
                self.index.start(info.run_id, doc)
            except OSError as exc:
                self.events.warn("index", f"run index not written for {info.run_id}: {exc}")
        return doc

    # -- the record ----------------------------------------------------------------------------------
    def runs_index(self) -> list[dict]:
        """The index on disk (every run of this axis, also before this start), with the live state
        of this process's runs."""
        live = {r.run_id: r for r in self.runs.all()}
        out = []
        for doc in self.index.runs() if self.index is not None else []:
            r = live.pop(doc["run_id"], None)
            if r is not None and doc["outcome"] == "incomplete":  # not ended yet, or its record not closed yet
                doc["outcome"] = r.outcome
            out.append(doc)
        axis = self.setup().cfg.axis
        for r in live.values():  # rerun logging off: only what this process knows
            out.append({"run_id": r.run_id, "axis": axis, "trajectory": r.spec, "duration_s": r.duration_s,
                        "outcome": r.outcome, "metrics": r.metrics, "file": None, "ticks": r.logged_ticks})
        return out
