"""The run logger: a thread of the daemon's process that reads the loop's sample ring and writes
each run's ticks to its recording, in batches, with ``send_columns`` — every tick of a run once
(the ring's ``run`` column says which run a tick belongs to). It flushes at least every
``rerun.flush_s`` (≤ 1 s), so a killed daemon leaves a file that opens and holds everything up to
the last flush; the run index then shows that run ``incomplete``.

It depends on narrow interfaces only: a sample source (``seq``, ``rows``, ``finished``), the run
registry (piezod/runtime/runs.py) and a callable for events. A full disk — free space below
``rerun.min_free_mb``, or a write that fails — stops the recording with a warning event while the
loop and the API go on; what was written before stays readable (the file is closed with its
footer where the disk allows). The run itself goes on to its real end, and its index line says
both: the outcome (``finished: …``) and ``recording: stopped at T s: why``. Its figures still
cover every tick (they come from the ring, not the file). Until space comes back, new runs are
refused (piezod/daemon/runs.py). An index line that cannot be written is kept and written again
on the next pass (docs/runlog.md#a-full-disk).
"""

from __future__ import annotations

import logging
import queue
import threading
import time

import numpy as np

from piezod.control.metrics import RunFigures, combined
from piezod.runlog.disk import RecordingError, disk_free_bytes
from piezod.runlog.index import RunIndex
from piezod.runlog.recorder import RunRecorder
from piezod.runlog.retention import RetentionPolicy
from piezod.runtime.ring import COLUMNS
from piezod.runtime.runs import RunRegistry

log = logging.getLogger("piezod.runlog")
STOP_TIMEOUT_S = 10.0  # shutdown waits this long for the last runs' records (the unit's TimeoutStopSec: 15 s)
PERIOD_S = 0.5  # 5 000 samples a batch at 10 kHz: send_columns costs ~1 µs a sample (0.1 s: ~2 µs)
_RUN = COLUMNS.index("run")
_T = COLUMNS.index("t_s")


class _Open:
    def __init__(self, num: int, recorder: RunRecorder | None, run_id: str, t0: float, watch=None,
                 axes: tuple[str, ...] = ("",), recording: str = "complete") -> None:
        """watch: the run's model-error watch (``piezod.runlog.drift.Watch``) or None; axes: the
        stage's axis names (figures per axis when there are several); recorder None: the run is
        not (or no longer) written to its file, and ``recording`` says why."""
        self.num, self.recorder, self.run_id, self.t0 = num, recorder, run_id, t0
        self.recording = recording
        self.t_last = t0
        self.watch = watch
        self.start_written = False  # the run's start (piezod.runtime.runs.RunInfo.start) in its properties
        self.ticks = 0
        self.figures = {a: RunFigures(t0) for a in axes}

    def add(self, per_axis: dict[str, dict]) -> None:
        first = next(iter(per_axis.values()))
        self.ticks += first["t_s"].size
        self.t_last = float(first["t_s"][-1])  # the run's latest tick written [s, loop time]
        for a, cols in per_axis.items():
            self.figures[a].add(cols["t_s"], cols["error_nm"], cols["voltage_v"])
        if self.watch is not None:
            cols = first
            self.watch.add(cols["t_s"], cols["voltage_v"], cols["z"], cols["position_nm"], cols["setpoint_nm"])

    def metrics(self) -> dict:
        """The run's figures (``piezod.control.metrics.combined``: a stage's top-level rms_error_nm
        over every axis's samples together); each axis's own under "axes"."""
        doc = combined(self.figures.values())
        if len(self.figures) > 1:
            doc["axes"] = {a: f.doc() for a, f in self.figures.items()}
        if self.watch is not None:
            doc["model_rms_nm"] = self.watch.rms_nm
            doc["hysteresis_width_nm"], doc["hysteresis_width_model_nm"] = self.watch.widths_nm()
        return doc


class RunLogger(threading.Thread):
    def __init__(self, cfg, index: RunIndex, source, runs: RunRegistry, properties, publish, watch=None,
                 on_logged=None, on_stopped=None) -> None:
        """cfg: the daemon's config (axis, rerun, rate); source: the sample source; runs: the run
        registry; properties(): the recording properties common to every run; publish(doc): events;
        watch(): a new run's model-error watch (``piezod.runlog.drift.Watch``) or None;
        on_logged(run_id, metrics): a run's figures are final; on_stopped(run_id, recording): a
        running run's recording stopped (a full disk) — True if the run is stopped for it (a
        calibration's excitation, played for its data alone), False if it goes on."""
        super().__init__(name="run-logger", daemon=True)
        self.cfg = cfg.rerun
        self.axis = cfg.axis
        self.index = index
        self.source = source
        self.axes = tuple(getattr(source, "axes", (cfg.axis,)))  # the stage's axes, in the ring's order
        self.runs = runs
        self.properties = properties
        self.publish = publish
        self.watch = watch or (lambda: None)
        self.on_logged = on_logged
        self.on_stopped = on_stopped
        self.open: dict[int, _Open] = {}
        self.events: queue.Queue = queue.Queue()
        self.stopping = threading.Event()
        self.samples_written = 0
        self.write_s = 0.0
        self.last_run = 0
        self.disk_full: str | None = None  # why recording stopped, once it has
        self.disk_low = False  # it stopped for want of free space (it resumes when space comes back)
        self.pending: list[tuple] = []  # index ended lines not written yet (a full disk): written again each pass
        self.min_free_bytes = self.cfg.min_free_mb * 1e6
        self.retention = RetentionPolicy.from_config(self.cfg.max_total_gb, self.cfg.max_age_days)
        # where it starts reading: now, when it is made (before the API takes a run), not when its
        # thread first runs (a run accepted in between would never be recorded)
        self.cursor = source.seq()
        self.capacity = source.capacity
        self.generation = source.generation

    def on_event(self, doc: dict) -> None:
        self.events.put(doc)

    def _retain(self) -> None:
        """The retention policy: oldest finished recordings deleted above the size or age limits."""
        try:
            deleted = self.retention.apply(self.index, keep={o.run_id for o in self.open.values()})
        except Exception as exc:  # noqa: BLE001 - retention must never stop the recording
            log.error("retention: %s", exc)
            return
        if deleted:
            self.publish({"kind": "warning", "run_id": None, "text": f"retention: {len(deleted)} old recording(s) "
                          f"deleted (rerun.max_total_gb, rerun.max_age_days): {', '.join(deleted[:5])}"
                          + (" …" if len(deleted) > 5 else "")})

    def run(self) -> None:
        self.watch()  # built once now: a run's first pass does not wait for its compilation (~1 s)
        self._retain()
        last_flush = time.monotonic()
        while not self.stopping.wait(PERIOD_S):
            try:
                self._pass()
                if time.monotonic() - last_flush >= self.cfg.flush_s:
                    for o in self.open.values():
                        if o.recorder is not None:
                            o.recorder.flush()
                    last_flush = time.monotonic()
            except Exception as exc:  # noqa: BLE001 - the recording stops; the loop and the API go on
                self._stop_recording(f"recording failed: {type(exc).__name__}: {exc}")
        try:
            self._pass()  # what the loop wrote before it stopped
        except Exception as exc:  # noqa: BLE001
            self._stop_recording(f"recording failed: {type(exc).__name__}: {exc}")
        for num in list(self.open):
            self._finalize(num)
        self._write_pending()

    def _check_disk(self) -> None:
        """Stop recording below min_free_mb; start again (with the next run) once twice that is free."""
        if self.min_free_bytes <= 0:
            return
        free = disk_free_bytes(self.index.dir)
        if self.disk_full is None and free < self.min_free_bytes:
            self._stop_recording(f"recording stopped: {free / 1e6:.0f} MB free on {self.index.dir}, below "
                                 f"rerun.min_free_mb = {self.cfg.min_free_mb:g}")
        elif self.disk_full is not None and self.disk_low and free >= 2 * self.min_free_bytes:
            self.disk_full = None
            self.disk_low = False
            self.publish({"kind": "warning", "text": f"recording resumes with the next run: {free / 1e6:.0f} MB "
                          f"free on {self.index.dir}", "run_id": None})

    def refusal(self) -> str | None:
        """Why a run accepted now could not be recorded, or None. Space that came back counts at
        once: the pass that reads the run's first samples resumes recording before it writes them."""
        why = self.disk_full
        if why is None:
            return None
        if self.disk_low and self.min_free_bytes > 0 and disk_free_bytes(self.index.dir) >= 2 * self.min_free_bytes:
            return None
        return why

    def _stop_recording(self, why: str) -> None:
        if self.disk_full is not None:
            return
        self.disk_full = why
        self.disk_low = why.startswith("recording stopped")
        log.error("%s", why)
        self.publish({"kind": "warning", "text": why, "run_id": None})
        for o in self.open.values():  # the files are closed; the runs go on (and their figures)
            if o.recorder is None:
                continue
            t = o.t_last - o.t0  # the run's time of the last tick in the file [s]
            o.recording = f"stopped at {t:.3f} s: {why.removeprefix('recording stopped: ')}"
            self._close_file(o, f"recording stopped at {t:.3f} s: {why}")
            stopped = False
            if self.on_stopped is not None:
                try:
                    stopped = bool(self.on_stopped(o.run_id, o.recording))
                except Exception:  # noqa: BLE001 - the recording's stop is reported whatever the callback does
                    log.exception("on_stopped(%s)", o.run_id)
            then = "the calibration stops its excitation" if stopped else "the run goes on"
            self.publish({"kind": "warning", "run_id": o.run_id,
                          "text": f"run {o.run_id}: its recording stopped at {t:.3f} s ({why}); {then}"})

    def _close_file(self, o: _Open, text: str) -> None:
        rec, o.recorder = o.recorder, None
        if rec is None:
            return
        try:
            rec.event(o.t0 + o.ticks * self.source.dt, text)
            rec.close()
        except Exception as exc:  # noqa: BLE001 - a full disk: the file keeps what was flushed
            log.error("closing the recording of %s failed: %s", o.run_id, exc)

    def _pass(self) -> None:
        src = self.source
        if src.generation != self.generation:  # a new loop process (reset after its death): a new ring
            self.capacity, self.generation, self.cursor = src.capacity, src.generation, 0
        cap = self.capacity
        end = src.seq()
        if end - self.cursor > cap - 1:
            log.error("run logger fell %d samples behind the ring; samples lost", end - self.cursor - (cap - 1))
            self.cursor = end - (cap - 1)
        self._check_disk()
        if end > self.cursor:
            ticks = src.ticks(self.cursor, end)
            self.cursor = end
            t0 = time.perf_counter()
            self._write(ticks)
            self.write_s += time.perf_counter() - t0
        self._events()
        self._close_finished()
        if self.pending:
            self._write_pending()

    def _write(self, ticks: np.ndarray) -> None:
        """ticks: (n, axes, columns), every axis of n consecutive ticks."""
        runs = ticks[:, 0, _RUN]
        self.last_run = int(runs[-1])
        if not np.any(runs):
            return
        change = np.flatnonzero(np.diff(runs)) + 1
        for a, b in zip(np.concatenate([[0], change]), np.concatenate([change, [runs.size]]), strict=True):
            num = int(runs[a])
            if num == 0:
                continue
            block = ticks[a:b]
            per_axis = {}
            for j, axis in enumerate(self.axes):
                cols = {name: block[:, j, i] for i, name in enumerate(COLUMNS)}
                cols["error_nm"] = cols["position_nm"] - cols["setpoint_nm"]
                per_axis[axis] = cols
            o = self.open.get(num) or self._open(num, float(block[0, 0, _T]))
            if o is None:
                continue
            if o.recorder is not None:
                o.recorder.write_stage(per_axis)
            o.add(per_axis)
            if o.recorder is not None and not o.start_written:  # known once its run_started event was read
                info = self.runs.get(num)
                if info is not None and info.start is not None:
                    o.recorder.property("start", info.start)
                    o.start_written = True
            self.samples_written += block.shape[0] * block.shape[1]

    def _open(self, num: int, t0: float) -> _Open | None:
        info = self.runs.get(num)
        if info is None:
            return None
        props = {**self.properties(), "trajectory": info.spec}
        if info.start is not None:  # how it started: start_at, skew, clock synchronization
            props["start"] = info.start
        rec, recording = None, "complete"
        watch = self.watch()
        model = (watch.kx, watch.kz, watch.k) if watch is not None else None  # its loop beside the measured one
        if self.disk_full is not None:
            recording = f"none: {self.disk_full}"
        else:
            run_id = info.run_id
            try:
                rec = RunRecorder(self.index.rrd_path(run_id), run_id, self.axis, props, t0,
                                  live_url=self.cfg.live_url, axes=list(self.axes),
                                  on_live_warning=lambda text: self.publish(
                                      {"kind": "warning", "text": text, "run_id": run_id}),
                                  duration_s=info.duration_s, model=model)
                rec.event(t0, f"run {info.run_id} started: {info.spec['kind']}, {info.duration_s:g} s")
            except RecordingError as exc:
                recording = f"none: {exc}"
        if rec is None:
            log.error("run %s is not recorded: %s", info.run_id, recording)
            self.publish({"kind": "warning", "run_id": info.run_id,
                          "text": f"run {info.run_id} is not recorded ({recording}); the run goes on"})
        o = _Open(num, rec, info.run_id, t0, watch, self.axes, recording)
        o.start_written = info.start is not None
        self.open[num] = o
        return o

    def _events(self) -> None:
        while True:
            try:
                ev = self.events.get_nowait()
            except queue.Empty:
                return
            for o in self.open.values():
                if o.recorder is None:
                    continue
                info = self.runs.get(o.num)
                mine = ev.get("run_id") == o.run_id
                if mine or (ev.get("kind") in ("state", "warning", "stall") and info is not None
                            and info.ended is None):
                    text = ev["kind"] + ": " + ", ".join(f"{k}={v}" for k, v in ev.items()
                                                           if k not in ("schema", "kind", "seq", "t_s", "unix_s"))
                    o.recorder.event(ev.get("t_s", o.t0), text, "WARN" if "fault" in ev else "INFO")

    def _close_finished(self) -> None:
        # the loop writes no more AND this pass read all it wrote: a loop that exits while a pass is
        # under way leaves rows past this pass's end, which the next pass must add to the same file
        drained = self.source.finished() and self.cursor >= self.source.seq()
        for num in list(self.open):
            info = self.runs.get(num)
            # ended: the daemon saw the run's end event and the loop has moved on (or will write no more)
            if info is not None and info.ended is not None and (self.last_run != num or drained):
                self._finalize(num)

    def _finalize(self, num: int) -> None:
        o = self.open.pop(num)
        info = self.runs.get(num)
        if info is not None and info.ended is not None:
            outcome, cause = info.state, info.ended
        else:
            outcome, cause = "ended", "daemon shutdown"
        if o.recorder is not None:
            try:
                if not o.start_written and info is not None and info.start is not None:
                    o.recorder.property("start", info.start)
            except Exception as exc:  # noqa: BLE001 - a full disk: the file keeps what was flushed
                log.error("the recording of %s: %s", o.run_id, exc)
            self._close_file(o, f"run {o.run_id} {outcome}: {cause}")
        metrics = o.metrics()
        self.pending.append((o.run_id, f"{outcome}: {cause}" if cause else outcome, metrics, o.ticks, o.recording))
        self._write_pending()
        self.runs.logged(num, metrics, o.ticks)
        if self.on_logged is not None:
            try:
                self.on_logged(o.run_id, metrics, o.recording)
            except Exception:  # noqa: BLE001 - a consumer of the figures must never stop the recording
                log.exception("on_logged(%s)", o.run_id)
        self._retain()

    def _write_pending(self) -> None:
        """The index's ended lines not written yet, in order; what still fails stays for the next pass."""
        while self.pending:
            run_id, outcome, metrics, ticks, recording = self.pending[0]
            try:
                self.index.ended(run_id, outcome, metrics, ticks, recording)
            except OSError as exc:
                log.error("run index: the end of %s is not written yet: %s", run_id, exc)
                self.publish({"kind": "warning", "run_id": run_id, "text": f"run index: the end of run {run_id} "
                              f"is not on disk yet ({exc}); written again when there is room"})
                return
            self.pending.pop(0)

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> None:
        """The last pass and every open run's end line; waits up to timeout_s [s] (a recorder's
        flush gives up after 2 s itself: this only bounds a pathological stall)."""
        self.stopping.set()
        self.join(timeout=timeout_s)
        if self.is_alive():
            log.error("the run logger did not finish within %g s: open runs may lack their end line", timeout_s)

    def cost_us_per_sample(self) -> float | None:
        return 1e6 * self.write_s / self.samples_written if self.samples_written else None
