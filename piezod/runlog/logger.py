"""The run logger: a thread of the daemon's process that reads the loop's sample ring and writes
each run's ticks to its recording, in batches, with ``send_columns`` — every tick of a run once
(the ring's ``run`` column says which run a tick belongs to). It flushes at least every
``rerun.flush_s`` (≤ 1 s), so a killed daemon leaves a file that opens and holds everything up to
the last flush; the run index then shows that run ``incomplete``."""

from __future__ import annotations

import logging
import math
import queue
import threading
import time

import numpy as np

from piezod.runlog.index import RunIndex
from piezod.runlog.recorder import RunRecorder
from piezod.runtime.ring import COLUMNS
from piezod.runtime.shm import H_SAMPLE_SEQ

log = logging.getLogger("piezod.runlog")
PERIOD_S = 0.5  # 5 000 samples a batch at 10 kHz: send_columns costs ~1 µs a sample (0.1 s: ~2 µs)
_RUN = COLUMNS.index("run")
SETTLE_S = 0.02  # metrics leave out the first 20 ms (the initial transient)


class _Open:
    def __init__(self, num: int, recorder: RunRecorder, info, t0: float) -> None:
        self.num, self.recorder, self.info, self.t0 = num, recorder, info, t0
        self.ticks = 0
        self.sq = 0.0
        self.n_err = 0
        self.max_err = 0.0
        self.peak_v = 0.0
        self.last_row_t = time.monotonic()

    def add(self, cols: dict) -> None:
        self.ticks += cols["t_s"].size
        e = cols["error_nm"][(cols["t_s"] - self.t0 >= SETTLE_S) & np.isfinite(cols["error_nm"])]
        if e.size:
            self.sq += float(np.sum(e * e))
            self.n_err += e.size
            self.max_err = max(self.max_err, float(np.max(np.abs(e))))
        self.peak_v = max(self.peak_v, float(np.max(np.abs(cols["voltage_v"]))))
        self.last_row_t = time.monotonic()

    def metrics(self) -> dict:
        return {"rms_error_nm": math.sqrt(self.sq / self.n_err) if self.n_err else None,
                "max_error_nm": self.max_err if self.n_err else None, "peak_voltage_v": self.peak_v,
                "metrics_from_s": SETTLE_S}


class RunLogger(threading.Thread):
    def __init__(self, daemon) -> None:
        super().__init__(name="run-logger", daemon=True)
        self.d = daemon
        self.cfg = daemon.cfg.rerun
        self.index: RunIndex = daemon.index
        self.open: dict[int, _Open] = {}
        self.events: queue.Queue = queue.Queue()
        self.stopping = threading.Event()
        self.samples_written = 0
        self.write_s = 0.0
        self.last_run = 0
        daemon.event_listeners.append(self.events.put)

    def run(self) -> None:
        self.cursor = int(self.d.blocks.h[H_SAMPLE_SEQ])
        last_flush = time.monotonic()
        while not self.stopping.wait(PERIOD_S):
            self._pass()
            if time.monotonic() - last_flush >= self.cfg.flush_s:
                for o in self.open.values():
                    o.recorder.flush()
                last_flush = time.monotonic()
        self._pass()  # what the loop wrote before it stopped
        for num in list(self.open):
            self._finalize(num, shutdown=True)

    def _pass(self) -> None:
        h = self.d.blocks.h
        ring = self.d.ring
        cap = ring.capacity
        end = int(h[H_SAMPLE_SEQ])
        if end - self.cursor > cap - 1:
            log.error("run logger fell %d samples behind the ring; samples lost", end - self.cursor - (cap - 1))
            self.cursor = end - (cap - 1)
        if end > self.cursor:
            rows = ring.block[np.arange(self.cursor, end) % cap]
            self.cursor = end
            t0 = time.perf_counter()
            self._write(rows)
            self.write_s += time.perf_counter() - t0
        self._events()
        self._close_finished()

    def _write(self, rows: np.ndarray) -> None:
        runs = rows[:, _RUN]
        self.last_run = int(runs[-1])
        if not np.any(runs):
            return
        change = np.flatnonzero(np.diff(runs)) + 1
        for a, b in zip(np.concatenate([[0], change]), np.concatenate([change, [runs.size]]), strict=True):
            num = int(runs[a])
            if num == 0:
                continue
            block = rows[a:b]
            cols = {name: block[:, i] for i, name in enumerate(COLUMNS)}
            cols["error_nm"] = cols["position_nm"] - cols["setpoint_nm"]
            o = self.open.get(num) or self._open(num, float(cols["t_s"][0]))
            if o is None:
                continue
            o.recorder.write(cols)
            o.add(cols)
            self.samples_written += block.shape[0]

    def _open(self, num: int, t0: float) -> _Open | None:
        info = self.d.runs.get(num)
        if info is None:
            return None
        props = {"profile": self.d.profile.name, "controller": self.d.controller_desc, "trajectory": info.spec,
                 "driver": self.d.cfg.driver, "driver_config": self.d.cfg.driver_config, "rate_hz": self.d.cfg.rate_hz}
        rec = RunRecorder(self.index.rrd_path(info.run_id), info.run_id, self.d.cfg.axis, props, t0,
                          live_url=self.cfg.live_url)
        rec.event(t0, f"run {info.run_id} started: {info.spec['kind']}, {info.duration_s:g} s")
        o = _Open(num, rec, info, t0)
        self.open[num] = o
        return o

    def _events(self) -> None:
        while True:
            try:
                ev = self.events.get_nowait()
            except queue.Empty:
                return
            for o in self.open.values():
                mine = ev.get("run_id") == o.info.run_id
                if mine or (ev.get("kind") in ("state", "warning") and o.info.ended is None):
                    text = ev["kind"] + ": " + ", ".join(f"{k}={v}" for k, v in ev.items()
                                                           if k not in ("schema", "kind", "seq", "t_s", "unix_s"))
                    o.recorder.event(ev.get("t_s", o.t0), text, "WARN" if "fault" in ev else "INFO")

    def _close_finished(self) -> None:
        for num in list(self.open):
            o = self.open[num]
            # ended: the daemon saw the run's end event and the loop has moved on to other ticks
            if o.info.ended is not None and self.last_run != num:
                self._finalize(num)

    def _finalize(self, num: int, shutdown: bool = False) -> None:
        o = self.open.pop(num)
        outcome = o.info.state if o.info.ended is not None else "ended"
        cause = o.info.ended or "daemon shutdown"
        o.recorder.event(o.t0 + o.ticks * self.d.dt, f"run {o.info.run_id} {outcome}: {cause}")
        o.recorder.close()
        metrics = o.metrics()
        self.index.ended(o.info.run_id, f"{outcome}: {cause}" if cause else outcome, metrics, o.ticks)
        o.info.metrics = metrics
        o.info.logged_ticks = o.ticks

    def stop(self) -> None:
        self.stopping.set()
        self.join(timeout=5)

    def cost_us_per_sample(self) -> float | None:
        return 1e6 * self.write_s / self.samples_written if self.samples_written else None
