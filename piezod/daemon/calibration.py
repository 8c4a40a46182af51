"""Calibration through the daemon (docs/calibration.md): the identification excitation played
open loop as a run, then identified from that run's recording in a worker process
(piezod.runlog.calibration.identify_run); progress and the result as events.

**Every calibration ends in one event**, whatever ends it: ``calibration_done``,
``calibration_rejected`` (the profile failed the check), ``calibration_cancelled`` (stop, or the
daemon shutting down: SIGTERM), or ``calibration_failed`` (the excitation did not finish — a fault,
the loop's death —, its recording stopped on a full disk, the worker died, or a defect), each with
a ``text`` that says why. A client waiting for the end gets it at once. An excitation whose
recording stops (a full disk) is stopped there: its data is all it is played for.

Owns: the calibration in progress (a dict under ``_lock``; ``snapshot()`` copies it), the worker
process and the thread that follows it.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import threading
import time
from multiprocessing.process import BaseProcess

import numpy as np

from piezod.bus.codec import RequestError
from piezod.daemon.events import Events
from piezod.daemon.loop import LoopService
from piezod.daemon.profiles import ProfileService
from piezod.daemon.runs import RunService
from piezod.runtime.link import CommandRecord
from piezod.runtime.states import Command, Refusal

log = logging.getLogger("piezod")
ITERS = 40
FOLLOW_PERIOD_S = 0.2  # how often the following thread looks at the stop flag
STOP_JOIN_S = 5.0


class CalibrationService:
    def __init__(self, profiles: ProfileService, runs: RunService, loop: LoopService, events: Events) -> None:
        self.profiles = profiles
        self.runs = runs
        self.loop = loop
        self.events = events
        self._lock = threading.Lock()
        self._current: dict | None = None  # run_id, phase, iteration, iters, best_rmse_nm
        self._logged: dict[str, tuple[threading.Event, list]] = {}  # run_id → (final, [recording])
        self._worker: BaseProcess | None = None
        self._thread: threading.Thread | None = None
        self._stopping: str | None = None  # why the daemon stops every calibration (shutdown)
        self._cancelled: str | None = None  # why the one in progress was cancelled (stop)
        self._unrecorded: dict[str, str] = {}  # run_id → how its recording stopped (a full disk)

    def snapshot(self) -> dict | None:
        with self._lock:
            return None if self._current is None else dict(self._current)

    # -- start -----------------------------------------------------------------------------------
    def start(self, req) -> dict:
        """Validate, hand the excitation to the loop as a playback run, follow it. Idle only."""
        from piezod.identify.data import excitation

        s = self.profiles.setup
        cfg = s.cfg
        if s.stage:
            raise RequestError("not_applicable", f"calibrate refused: stage {cfg.axis} has {len(s.axes)} axes; "
                               "calibration identifies one axis at a time: run piezocal on each axis's driver, "
                               "or a single-axis daemon (docs/daemon.md#stages)")
        if not cfg.rerun.enabled:
            raise RequestError("not_applicable", "calibrate needs rerun.enabled: the data is read back from the "
                               "run's recording")
        with self._lock:
            if self._current is not None:
                raise RequestError("busy", f"calibrate refused: calibration {self._current['run_id']} is "
                                   f"{self._current['phase']}")
            if self._stopping is not None:
                raise RequestError("busy", f"calibrate refused: {self._stopping}")
        d = self.loop.d
        v_lo, v_hi = d.get("volt_lo_v"), d.get("volt_hi_v")
        lo, hi = req.range_v if req.range_v is not None else (v_lo, v_hi)
        if not (v_lo <= lo < hi <= v_hi):
            raise RequestError("bad_field", f"range_v [{lo:g}, {hi:g}] V is outside the axis's output range "
                               f"[{v_lo:g}, {v_hi:g}] V (the driver's and the profile's)", "range_v")
        hold = round(cfg.rate_hz / req.rate_hz)
        if not (hold >= 1 and abs(hold * req.rate_hz - cfg.rate_hz) <= 1e-6 * cfg.rate_hz):
            raise RequestError("bad_field", f"rate_hz {req.rate_hz:g}: needs the loop rate {cfg.rate_hz:g} Hz "
                               "divided by a whole number (each sample is held for whole ticks)", "rate_hz")
        wave = excitation(lo, hi, req.cycles, req.points)
        ref = np.concatenate([wave[:1], np.repeat(wave, hold)])
        if ref.size - 1 > 3600 * cfg.rate_hz:
            raise RequestError("bad_field", f"{ref.size - 1} ticks: a calibration longer than an hour", "points")
        spec = {"kind": "calibration", "range_v": [lo, hi], "cycles": req.cycles, "points": req.points,
                "rate_hz": req.rate_hz, "seed": req.seed}
        with self.runs.idle("calibrate refused: "), self._lock:
            accepted = self.runs.hand_over([ref], spec, (ref.size - 1) / cfg.rate_hz, None, playback=True)
            run_id = accepted["run_id"]
            self._logged[run_id] = (threading.Event(), [])
            self._current = {"run_id": run_id, "phase": "collecting", "iteration": 0, "iters": ITERS,
                             "best_rmse_nm": None}
            self._cancelled = None
        # the rig's lag and latency are not in an open-loop excitation read at each sample's end:
        # the identified profile keeps those of the profile in use (a sweep or the driver found them)
        dyn = s.profile.dynamics
        settings = {"piezoctl": "calibrate", "range_v": [lo, hi], "cycles": req.cycles, "points": req.points,
                    "rate_hz": req.rate_hz, "seed": req.seed, "iters": ITERS, "driver": cfg.driver,
                    "driver_config": cfg.driver_config, "lag_s": dyn.lag_s, "delay_s": dyn.delay_s,
                    "from_profile": s.profile.name}
        self._thread = threading.Thread(target=self._follow, args=(run_id, hold, settings), name="calibration",
                                        daemon=True)
        self._thread.start()
        self._event(run_id, "calibration", phase="collecting",
                    text=f"calibration {run_id}: collecting ({accepted['duration_s']:.3g} s)")
        return {**accepted, "calibration": "collecting"}

    # -- what ends it ------------------------------------------------------------------------------
    def on_logged(self, run_id: str, recording: str) -> None:
        """A run's recording is final (the run logger's thread); ``recording`` says how complete."""
        with self._lock:
            entry = self._logged.get(run_id)
        if entry is not None:
            entry[1].append(recording)
            entry[0].set()

    def on_recording_stopped(self, run_id: str, recording: str) -> bool:
        """A running run's recording stopped (the run logger's thread: a full disk). A calibration's
        excitation is played for its data alone: it is stopped now, not played to its end for
        nothing (a thread posts the stop: the logger does not wait on the loop). True if it was
        the calibration's excitation."""
        with self._lock:
            cur = self._current
            if cur is None or cur["run_id"] != run_id or cur["phase"] != "collecting":
                return False
            self._unrecorded[run_id] = recording
        threading.Thread(target=self._stop_excitation, args=(run_id,), name="calibration-stop", daemon=True).start()
        return True

    def _stop_excitation(self, run_id: str) -> None:
        try:
            result = self.loop.command(CommandRecord(Command.STOP))
        except RequestError as exc:  # the loop is dead or stalled: its own fault path says so
            log.warning("calibration %s: stopping its excitation: %s", run_id, exc)
            return
        if result is not Refusal.OK:  # it had just ended: the recording's state still decides
            log.info("calibration %s: the excitation had ended before its stop (%s)", run_id, result.name)

    def cancel(self) -> bool:
        """stop during a calibration's identification: the worker is terminated. True if one was
        (its event, ``calibration_cancelled``, comes from the following thread)."""
        with self._lock:
            if self._current is None or self._current["phase"] != "identifying" or self._worker is None:
                return False
            self._cancelled = "cancelled by stop"
            self._current = None  # status says so at once; the event follows from the thread
            self._worker.terminate()
            return True

    def stop(self, why: str) -> None:
        """The daemon is shutting down: a calibration in progress ends now, with its event
        (``calibration_cancelled``, text ``why``) published before this returns."""
        with self._lock:
            self._stopping = why
            for ev, _ in self._logged.values():
                ev.set()
            if self._worker is not None:
                self._worker.terminate()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(STOP_JOIN_S)

    # -- the following thread ----------------------------------------------------------------------
    def _event(self, run_id: str, kind: str, /, **doc) -> None:
        self.events.publish({"kind": kind, "run_id": run_id, "unix_s": time.time(), **doc})

    def _end(self, run_id: str, kind: str, text: str, /, **doc) -> None:
        """The calibration's end: out of the status first, then the event — a client that reads
        status on the event must not see it still in progress (a test once did)."""
        with self._lock:
            if self._current is not None and self._current["run_id"] == run_id:
                self._current = None
        self._event(run_id, kind, **{**doc, "text": f"calibration {run_id}: {text}"})

    def _follow(self, run_id: str, hold: int, settings: dict) -> None:
        try:
            self._collect_then_identify(run_id, hold, settings)
        except Exception as exc:  # noqa: BLE001 - a calibration's defect must not touch the axis
            log.exception("calibration %s", run_id)
            self._end(run_id, "calibration_failed", f"{type(exc).__name__}: {exc}")
        finally:
            with self._lock:
                if self._current is not None and self._current["run_id"] == run_id:
                    self._current = None
                self._logged.pop(run_id, None)
                self._unrecorded.pop(run_id, None)
                if self._current is None:  # not a calibration started since this one's end
                    self._worker = None

    def _collect_then_identify(self, run_id: str, hold: int, settings: dict) -> None:
        from piezod.runlog.calibration import identify_run

        final, recording = self._logged[run_id]
        final.wait()
        if self._stopping is not None:
            self._end(run_id, "calibration_cancelled", f"{self._stopping}; nothing identified")
            return
        with self._lock:
            unrecorded = self._unrecorded.pop(run_id, None)
        if unrecorded is not None:
            self._end(run_id, "calibration_failed", f"its recording is not complete ({unrecorded}): the "
                      "excitation was stopped there; nothing identified")
            return
        info = next((r for r in self.runs.runs.all() if r.run_id == run_id), None)
        if info is None or info.state != "finished":
            why = info.outcome if info is not None else "the run is gone"
            stopped = info is not None and info.fault is None and "command stop" in (info.ended or "")
            self._end(run_id, "calibration_cancelled" if stopped else "calibration_failed",
                      f"the excitation did not finish ({why}); nothing identified")
            return
        rec = recording[0] if recording else "complete"
        if rec != "complete":
            self._end(run_id, "calibration_failed", f"its recording is not complete ({rec}); nothing identified")
            return
        cfg = self.profiles.setup.cfg
        with self._lock:
            if self._current is None or self._stopping is not None:
                return
            self._current["phase"] = "identifying"
            ctx = mp.get_context("spawn")
            conn, child = ctx.Pipe(duplex=False)
            worker = ctx.Process(target=identify_run, args=(cfg.runs_dir, cfg.axis, run_id, hold, settings,
                                                            str(self.profiles.store.dir), child, cfg.realtime.cpu),
                                 name=f"piezod-calibrate-{cfg.axis}", daemon=True)
            worker.start()
            self._worker = worker
            child.close()
        self._event(run_id, "calibration", phase="identifying",
                    text=f"calibration {run_id}: identifying (PSO + polish) in a worker process")
        result = None
        while result is None:
            try:
                if not conn.poll(FOLLOW_PERIOD_S):
                    if not worker.is_alive() and not conn.poll():
                        break
                    continue
                msg = conn.recv()
            except (EOFError, OSError):
                break
            if msg[0] == "progress":
                _, i, iters, best = msg
                with self._lock:
                    if self._current is not None:
                        self._current.update(iteration=i, iters=iters, best_rmse_nm=best)
                self._event(run_id, "calibration", phase="identifying", iteration=i, iters=iters, best_rmse_nm=best)
            else:
                result = msg
        worker.join(timeout=5)
        conn.close()
        if result is None:
            cancelled = self._stopping or self._cancelled
            if cancelled is not None:
                self._end(run_id, "calibration_cancelled", cancelled)
            else:
                self._end(run_id, "calibration_failed", f"the worker ended without a result (exit code "
                          f"{worker.exitcode})")
        elif result[0] == "done":
            doc = result[1]
            self._end(run_id, "calibration_done", f"profile {doc['name']} stored (fit {doc['fit']['rmse_nm']:.4g} "
                      f"nm, class {doc['class']}); piezoctl profile use {doc['name']}", **doc)
        elif result[0] == "rejected":
            doc = result[1]
            self._end(run_id, "calibration_rejected", f"the profile failed the check ({doc['reason']}); kept for "
                      f"inspection in {doc['kept']}, not offered", **doc)
        else:
            self._end(run_id, "calibration_failed", str(result[1]))
