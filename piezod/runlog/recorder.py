"""One Rerun recording per run (docs/runlog.md): application id ``piezod``, recording id = the
run id, saved to ``<runs_dir>/<axis>/<run_id>.rrd``; an explicit RecordingStream, never the
global one; signals written with ``send_columns`` in batches by the logger, never by the loop.

Entities (all scalars on the ``time`` [s, run time] and ``tick`` [the run's tick index] timelines):

=========================== =====================================================
``<axis>/position/measured`` the reading [nm] (missing where there was none)
``<axis>/position/setpoint`` the reference y_m [nm]
``<axis>/error``             measured − setpoint [nm]
``<axis>/voltage``           the voltage written [V]
``<axis>/hysteresis/z``      the observer's ẑ
``<axis>/hysteresis/loop``   one point (voltage [V], position [nm]) per tick: the hysteresis loop
``<axis>/hysteresis/model``  the profile's prediction κx·v + κz·ẑ [nm] against the voltage [V]
``<axis>/tracking/measured`` one point (setpoint [nm], position [nm]) per tick of a tracking run
``<axis>/tracking/ideal``    the line position = setpoint over the setpoint's range so far (static)
``<axis>/loop/lateness_us``  how late each tick started [µs]
``<axis>/loop/compute_us``   each tick's duration [µs]
``<axis>/events``            text log: run started, finished, faults
=========================== =====================================================

A stage of several axes (docs/daemon.md#stages) records every axis under its own name (``x/…``,
``y/…``: the entities above), one row per tick for every axis on the shared ``tick`` timeline,
the events under ``<stage>/events``, and the path in the plane of its first two axes:
``<stage>/path/setpoint`` and ``<stage>/path/measured``, one point (first axis [nm], second axis
[nm]) per tick. Its default blueprint adds the XY view beside each axis's position and error.

Recording properties: axis, profile, controller (with its gains), trajectory, driver, rate,
version. A default blueprint opens the run on position (measured vs setpoint), error, voltage,
ẑ, loop timing and the hysteresis loop.

The live view (``live_url``, docs/runlog.md "Watching a running axis live") is a second stream of
the same recording id with a gRPC sink, written by a thread of its own (:class:`LiveView`) — never
a second sink of the file's stream: Rerun flushes every sink of a stream together, and a gRPC sink
whose viewer is down makes each flush wait a second and fail, which would stop the file.
"""

from __future__ import annotations

import atexit
import ctypes
import errno
import json
import logging
import math
import os
import queue
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from piezod import __version__
from piezod.runlog.disk import DiskGuard, RecordingError, disk_free_bytes, fit_path
from piezod.runlog.views import (  # noqa: F401 - the blueprints, also reached as recorder.*
    CALIBRATION_LOOP_NAME,
    FITTED_ENTITY,
    LOOP_NAME,
    SCALED_LOOP_NAME,
    TRACKING_NAME,
    blueprint,
    calibration_blueprint,
    loop_name,
    stage_blueprint,
    time_colours,
    whole_run,
)

FLUSH_TIMEOUT_S = 2.0  # a flush of 1 s of 10 kHz samples (~2 MB) takes milliseconds
RECORDER_MIN_FREE_BYTES = 16_000_000  # the recorder's own last line; the logger stops at rerun.min_free_mb
FULL_DISK_BYTES = 1_000_000  # below this much free space a failed flush is reported as a full disk
_ABANDONED: list = []  # wedged streams: kept, never called (see _abandon)
log = logging.getLogger("piezod.runlog")

LIVE_CONNECT_TIMEOUT_S = 1.0  # is anything listening at live_url (one TCP connect, before Rerun is asked)
LIVE_FLUSH_S = 0.5  # the live stream is flushed this often: what it holds unsent stays bounded
LIVE_FLUSH_TIMEOUT_S = 8.0  # a flush longer (Rerun gives up connecting after 5 s): the viewer stopped reading
LIVE_QUEUE = 16  # calls waiting for the live thread (a logger pass is one): 8 s of the run, then dropped
LIVE_EXIT_S = 3.0  # at exit, live threads get this long to close their streams
_LIVE: list = []  # live views whose thread may still run (joined at exit)

SCALARS = (
    ("position/measured", "position_nm"),
    ("position/setpoint", "setpoint_nm"),
    ("error", "error_nm"),
    ("voltage", "voltage_v"),
    ("hysteresis/z", "z"),
    ("loop/lateness_us", "lateness_us"),
    ("loop/compute_us", "compute_us"),
)


def write_fitted(rrd: str | Path, run_id: str, axis: str, voltage_v: np.ndarray, fitted_nm: np.ndarray) -> Path:
    """Write the fitted model's loop of a calibration run beside its recording (``fit_path``): the
    same application and recording id, so that Rerun's viewer, given both files (``piezoctl
    replay`` passes both), shows one recording — the fitted model (static points (voltage [V],
    predicted position [nm]) at each held sample, ``<axis>/hysteresis/loop/fitted``) over the loop
    the excitation traced. Written to a temporary name and renamed: a viewer never loads half a
    file. The run's own recording is closed and never touched again."""
    path = fit_path(rrd)
    part = path.with_name(path.name + ".part")
    pts = np.column_stack([np.asarray(voltage_v, dtype=np.float64), np.asarray(fitted_nm, dtype=np.float64)])
    pts = pts[np.isfinite(pts).all(axis=1)]
    rec = rr.RecordingStream("piezod", recording_id=run_id)
    try:
        rec.set_sinks(rr.FileSink(str(part)))
        rec.log(f"{axis}/{FITTED_ENTITY}", rr.Points2D(pts, colors=[[0, 0, 0]], radii=rr.Radius.ui_points(1.5)),
                static=True)
        rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        rec.disconnect()
    except RuntimeError as exc:
        part.unlink(missing_ok=True)
        raise RecordingError(path, f"the fitted model's recording was not written: {exc}", errno.EIO) from exc
    os.replace(part, path)
    return path


class RunRecorder:
    """Write one run. ``write(columns)`` takes consecutive samples (dict of (n,) arrays with the
    telemetry column names, plus ``t_s``); ``event(t_s, text)``; ``flush()``; ``close()``.

    Failures. Rerun's file sink writes on a native thread: a write that fails there (a full disk,
    an I/O error) surfaces only at the next ``flush()`` — as an error, or as a flush that never
    returns (docs/runlog.md, "A full disk"). So ``flush()`` waits at most ``flush_timeout_s`` [s],
    and the first failure — there, or refused by the free-space check (``min_free_bytes``, checked
    before every ``write`` and ``flush``) — raises :class:`RecordingError` and sets ``failed`` (why).
    From then on ``write``/``flush`` raise RecordingError at once without touching Rerun, ``event``
    is dropped and ``close()`` releases what can be released without blocking. ``wedged``: Rerun's
    pipeline stopped answering (a flush timed out); its stream is then abandoned, never called
    again, so that neither this thread nor the process's exit can hang on it.

    What is known of the file: ``bytes_on_disk`` (its size now) and ``bytes_flushed`` (its size after
    the last flush that succeeded: everything up to there is complete messages).
    """

    def __init__(self, path: str | Path, run_id: str, axis: str, properties: dict, t0_s: float,
                 live_url: str | None = None, flush_timeout_s: float = FLUSH_TIMEOUT_S,
                 min_free_bytes: int = RECORDER_MIN_FREE_BYTES, axes: list[str] | None = None,
                 on_live_warning: Callable[[str], None] | None = None, duration_s: float | None = None,
                 model: tuple[float, float, float] | None = None) -> None:
        """axis: the daemon's name (a single axis's, or the stage's); axes: a stage's axis names
        (None or one: a single axis, recorded under ``axis``); live_url: also stream the run to a
        viewer (:class:`LiveView`), whose trouble is logged and given to on_live_warning(text) (from
        the live view's thread), or without it noted in the run's event log — never raised here;
        duration_s: the run's length [s] (the 2-D views' colours run over it; default the
        trajectory's ``duration_s``); model: the profile's (κx, κz, k) = (αk, (1−α)Dk, k), whose
        prediction κx·v + κz·ẑ of each reading is drawn beside the measured loop (a single axis),
        the loop view's voltage axis drawn k nm/V wide (a view transform: the data stay in V)."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.axis = axis
        self.axes = list(axes) if axes and len(axes) > 1 else [axis]
        given = properties.get("trajectory")
        spec: dict = given if isinstance(given, dict) else {}
        if duration_s is None and isinstance(spec.get("duration_s"), int | float) and spec["duration_s"] > 0:
            duration_s = float(spec["duration_s"])
        self.duration_s = duration_s or 10.0
        self.model = model if len(self.axes) == 1 else None
        # a single axis's tracking run (not a calibration's voltage playback, whose setpoint is NaN):
        # the setpoint's range so far [nm], over which the ideal line position = setpoint is drawn
        self.tracking = len(self.axes) == 1 and spec.get("kind") != "calibration"
        self._sp_range = (math.inf, -math.inf)
        self.t0_s = t0_s
        self.ticks = 0
        self.flush_timeout_s = flush_timeout_s
        self.guard = DiskGuard(self.path.parent, min_free_bytes)
        self.failed: str | None = None
        self.wedged = False
        self.closed = False
        self.bytes_flushed = 0
        self._errno: int | None = None
        if not self.guard.ok():
            raise RecordingError(self.path, f"recording refused: {self.guard.why()}", errno.ENOSPC)
        self.rec = rr.RecordingStream("piezod", recording_id=run_id)
        self.live = LiveView(live_url, run_id, on_live_warning) if live_url else None
        self._last_t = 0.0  # run time of the last tick written (where a live-view note goes)
        props = {"axis": axis, "run_id": run_id, "version": __version__, **properties}
        gain = self.model[2] if self.model is not None else None
        bp = (stage_blueprint(axis, self.axes) if len(self.axes) > 1 else
              calibration_blueprint(axis, gain) if spec.get("kind") == "calibration" else blueprint(axis, gain))
        try:
            self.rec.set_sinks(rr.FileSink(str(self.path)))
            self._both(lambda rec: _header(rec, run_id, props, bp, self.axes, gain))
            # the properties on disk before any sample: a run killed in its first second still says
            # what it was (a kill -9 beside a CPU hog once left 5 000 ticks in a file without them)
            self.rec.flush(timeout_sec=self.flush_timeout_s)
        except RuntimeError as exc:  # the sink could not write the recording's first messages
            if self.live is not None:
                self.live.close()
            raise self._fail(f"recording not started: {exc}") from exc

    @property
    def bytes_on_disk(self) -> int:
        """The file's size now [bytes] (0 if it is not there)."""
        try:
            return self.path.stat().st_size
        except OSError:
            return 0

    def _fail(self, why: str, errno_: int | None = None, wedged: bool = False) -> RecordingError:
        if self.failed is None:
            self.failed = why
            self._errno = errno_ if errno_ is not None else (errno.ENOSPC if "space" in why.lower() else errno.EIO)
        if wedged and not self.wedged:
            self.wedged = True
            _abandon(self.rec)
        return RecordingError(self.path, self.failed, self._errno)

    def _usable(self) -> None:
        if self.failed is not None:
            raise RecordingError(self.path, f"recording stopped earlier: {self.failed}", self._errno)
        if self.closed:
            raise RecordingError(self.path, "recording already closed", errno.EBADF)
        if not self.guard.ok():
            raise self._fail(f"recording stopped: {self.guard.why()}", errno.ENOSPC)

    def write(self, cols: dict[str, np.ndarray]) -> None:
        """Consecutive ticks of a single axis."""
        self.write_stage({self.axes[0]: cols})

    def write_stage(self, per_axis: dict[str, dict[str, np.ndarray]]) -> None:
        """Consecutive ticks of every axis of the stage (each axis's columns, the same ticks)."""
        first = next(iter(per_axis.values()))
        n = int(first["t_s"].size)
        if n == 0:
            return
        self._usable()
        ticks = np.arange(self.ticks, self.ticks + n, dtype=np.int64)
        self.ticks += n
        t = np.asarray(first["t_s"], dtype=np.float64) - self.t0_s
        self._last_t = float(t[-1])
        index = [rr.TimeColumn("time", duration=t), rr.TimeColumn("tick", sequence=ticks)]
        calls: list[tuple] = []  # (entity, indexes, columns): built once, sent to the file and the live view
        for a, cols in per_axis.items():
            self._axis(calls, a, cols, t, ticks, index)
        if len(self.axes) > 1:
            a0, a1 = (per_axis[a] for a in self.axes[:2])
            for entity, col in (("setpoint", "setpoint_nm"), ("measured", "position_nm")):
                xy = np.column_stack([np.asarray(a0[col], dtype=np.float64), np.asarray(a1[col], dtype=np.float64)])
                ok = np.isfinite(xy).all(axis=1)
                if ok.any():
                    sub = index if ok.all() else [rr.TimeColumn("time", duration=t[ok]),
                                                  rr.TimeColumn("tick", sequence=ticks[ok])]
                    colours = time_colours(t[ok], self.duration_s) if entity == "measured" else None
                    calls.append((f"{self.axis}/path/{entity}", sub, rr.Points2D.columns(positions=xy[ok],
                                                                                         colors=colours)))
        self._both(lambda rec: _send(rec, calls))
        self._live_notes()

    def _axis(self, calls: list, a: str, cols: dict[str, np.ndarray], t: np.ndarray, ticks: np.ndarray,
              index: list) -> None:
        for entity, name in SCALARS:
            values = np.asarray(cols[name], dtype=np.float64)
            ok = np.isfinite(values)
            if ok.all():
                calls.append((f"{a}/{entity}", index, rr.Scalars.columns(scalars=values)))
            elif ok.any():  # a missing reading stays missing: no row, rather than a NaN point
                sub = [rr.TimeColumn("time", duration=t[ok]), rr.TimeColumn("tick", sequence=ticks[ok])]
                calls.append((f"{a}/{entity}", sub, rr.Scalars.columns(scalars=values[ok])))
        pos = np.asarray(cols["position_nm"], dtype=np.float64)
        ok = np.isfinite(pos)
        if ok.any():
            pts = np.column_stack([np.asarray(cols["voltage_v"])[ok], pos[ok]])
            sub = [rr.TimeColumn("time", duration=t[ok]), rr.TimeColumn("tick", sequence=ticks[ok])]
            calls.append((f"{a}/hysteresis/loop", sub, rr.Points2D.columns(
                positions=pts, colors=time_colours(t[ok], self.duration_s))))
        if self.tracking:
            self._tracking(calls, a, cols, pos, t, ticks)
        if self.model is not None:  # the profile's prediction of the reading from the voltage and ẑ
            v = np.asarray(cols["voltage_v"], dtype=np.float64)
            pred = self.model[0] * v + self.model[1] * np.asarray(cols["z"], dtype=np.float64)
            ok = np.isfinite(pred) & np.isfinite(v)
            if ok.any():
                sub = index if ok.all() else [rr.TimeColumn("time", duration=t[ok]),
                                              rr.TimeColumn("tick", sequence=ticks[ok])]
                calls.append((f"{a}/hysteresis/model", sub,
                              rr.Points2D.columns(positions=np.column_stack([v[ok], pred[ok]]))))

    def _tracking(self, calls: list, a: str, cols: dict[str, np.ndarray], pos: np.ndarray, t: np.ndarray,
                  ticks: np.ndarray) -> None:
        """(setpoint, position) per tick, and the ideal line re-drawn (static) when the setpoint
        leaves the range it covered so far."""
        sp = np.asarray(cols["setpoint_nm"], dtype=np.float64)
        ok = np.isfinite(sp) & np.isfinite(pos)
        if not ok.any():
            return
        sub = [rr.TimeColumn("time", duration=t[ok]), rr.TimeColumn("tick", sequence=ticks[ok])]
        calls.append((f"{a}/tracking/measured", sub, rr.Points2D.columns(
            positions=np.column_stack([sp[ok], pos[ok]]), colors=time_colours(t[ok], self.duration_s))))
        lo, hi = min(self._sp_range[0], float(sp[ok].min())), max(self._sp_range[1], float(sp[ok].max()))
        if (lo, hi) != self._sp_range:
            self._sp_range = (lo, hi)
            pad = max(0.05 * (hi - lo), 1.0)  # a held setpoint still draws a short line
            line = rr.LineStrips2D([[[lo - pad, lo - pad], [hi + pad, hi + pad]]], colors=[[150, 150, 150]])
            self._both(lambda rec: rec.log(f"{a}/tracking/ideal", line, static=True))

    def _both(self, fn: Callable[[rr.RecordingStream], None]) -> None:
        """fn on the file's stream (its errors are the recording's), then queued for the live view."""
        fn(self.rec)
        if self.live is not None:
            self.live.call(fn)

    def _live_notes(self) -> None:
        """What the live view reported (from its thread), into the run's event log (this thread) —
        unless on_live_warning takes it (the daemon's warning events reach the run's log anyway)."""
        if self.live is None or self.live.on_warning is not None or self.failed is not None or self.closed:
            return
        while True:
            try:
                text = self.live.notes.get_nowait()
            except queue.Empty:
                return
            _event(self.rec, f"{self.axis}/events", self._last_t, text, "WARN")

    def property(self, key: str, value) -> None:
        """A recording property learnt after the recording began (e.g. how the run started)."""
        if self.failed is not None or self.closed:
            return
        self.rec.send_property(key, rr.AnyValues(value=value if isinstance(value, str) else json.dumps(value,
                                                                                                    default=str)))

    def event(self, t_s: float, text: str, level: str = "INFO") -> None:
        """Log a text event at run time ``t_s`` [s, the daemon's clock]; dropped once ``failed``."""
        if self.failed is not None or self.closed:
            return
        t = max(0.0, t_s - self.t0_s)
        self._both(lambda rec: _event(rec, f"{self.axis}/events", t, text, level))

    def flush(self) -> None:
        """Wait (at most ``flush_timeout_s``) until everything written so far is in the file."""
        self._usable()
        try:
            self.rec.flush(timeout_sec=self.flush_timeout_s)
        except RuntimeError as exc:  # Rerun reports a dead or stuck file writer this way
            timed_out = "timed out" in str(exc).lower()
            why = (f"the file writer did not finish a flush in {self.flush_timeout_s:g} s ({exc}); "
                   f"{self.bytes_on_disk} bytes on disk" if timed_out else
                   f"the file writer stopped ({exc}); {self.bytes_on_disk} bytes on disk")
            free = disk_free_bytes(self.path.parent)
            raise self._fail(why + (", disk full" if free < FULL_DISK_BYTES else ""),
                             errno.ENOSPC if free < FULL_DISK_BYTES else errno.EIO, wedged=timed_out) from exc
        self.bytes_flushed = self.bytes_on_disk

    def close(self) -> None:
        """Flush and close the file (it gets its footer); raises RecordingError if that fails. After
        a failure seen earlier it only releases, without blocking and without raising: a stopped
        writer is disconnected, a wedged one left alone."""
        if self.closed:
            return
        err = None
        if self.failed is None:
            self._live_notes()
            try:
                self.flush()
            except RecordingError as exc:
                err = exc
        self.closed = True
        if self.live is not None:
            self.live.close()  # it finishes on its own thread: never waited for here
        if not self.wedged:
            clean = err is None and self.failed is None  # a failure seen earlier was raised then
            failure = self._disconnect()
            if failure is not None and clean:
                err = failure
        if err is not None:
            raise err

    def _disconnect(self) -> RecordingError | None:
        """Disconnect the file sink (it writes the footer), waiting at most ``flush_timeout_s``: on a
        disk that filled since the last flush the sink's last write can block for ever (rerun-sdk
        0.41: the daemon's run logger hung in it, so no later run was recorded or indexed). A sink
        that does not finish in time is left to its thread and the stream abandoned (``_abandon``)."""
        done = threading.Event()
        failed: list[RuntimeError] = []

        def disconnect() -> None:
            try:
                self.rec.disconnect()
            except RuntimeError as exc:
                failed.append(exc)
            finally:
                done.set()

        threading.Thread(target=disconnect, name=f"rrd-close-{self.path.stem}", daemon=True).start()
        if not done.wait(self.flush_timeout_s):
            free = disk_free_bytes(self.path.parent)
            return self._fail(f"the file writer did not close the file in {self.flush_timeout_s:g} s; "
                              f"{self.bytes_on_disk} bytes on disk" + (", disk full" if free < FULL_DISK_BYTES else ""),
                              errno.ENOSPC if free < FULL_DISK_BYTES else errno.EIO, wedged=True)
        return self._fail(f"closing failed: {failed[0]}") if failed else None


def _header(rec: rr.RecordingStream, run_id: str, props: dict, bp: rrb.Blueprint, axes: list[str],
            gain_nm_per_v: float | None = None) -> None:
    """The recording's first messages: its name, properties, blueprint, the series' styles, and
    how the 2-D views draw their points: position up (Rerun's 2-D y points down), the loop's
    voltage axis gain_nm_per_v wide (a transform of the view, not of the points logged)."""
    rec.send_recording_name(run_id)
    for key, value in props.items():
        text = value if isinstance(value, str) else json.dumps(value, default=str)
        rec.send_property(key, rr.AnyValues(value=text))
    rec.send_blueprint(bp, make_active=True, make_default=True)
    for a in axes:
        rec.log(f"{a}/position/measured", rr.SeriesLines(colors=[31, 119, 180], names="measured"), static=True)
        rec.log(f"{a}/position/setpoint", rr.SeriesLines(colors=[60, 60, 60], names="setpoint"), static=True)
        rec.log(f"{a}/error", rr.SeriesLines(colors=[214, 39, 40], names="error"), static=True)
        rec.log(f"{a}/voltage", rr.SeriesLines(colors=[44, 160, 44], names="voltage"), static=True)
        rec.log(f"{a}/hysteresis/model", rr.Points2D.from_fields(colors=[[150, 150, 150]]), static=True)
        if len(axes) == 1:
            scale = [gain_nm_per_v or 1.0, -1.0, 1.0]
            for entity in ("loop", "model"):
                rec.log(f"{a}/hysteresis/{entity}", rr.Transform3D(scale=scale), static=True)
            for entity in ("measured", "ideal"):  # position up, as in the loop view
                rec.log(f"{a}/tracking/{entity}", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
    if len(axes) > 1:  # the stage's path: the setpoint grey under the measured path's time colours
        rec.log(f"{props['axis']}/path/setpoint", rr.Points2D.from_fields(colors=[[150, 150, 150]]), static=True)
        for entity in ("setpoint", "measured"):
            rec.log(f"{props['axis']}/path/{entity}", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)


def _send(rec: rr.RecordingStream, calls: list[tuple]) -> None:
    for entity, indexes, columns in calls:
        rec.send_columns(entity, indexes=indexes, columns=columns)


def _event(rec: rr.RecordingStream, entity: str, t: float, text: str, level: str) -> None:
    rec.set_time("time", duration=t)  # the time context is the calling thread's, per stream
    rec.log(entity, rr.TextLog(text, level=level))
    rec.reset_time()


_CLOSE = object()


class LiveView(threading.Thread):
    """A run streamed to a Rerun viewer while it is recorded: ``call(fn)`` queues fn(stream) — the
    very calls the recorder made on its file's stream — and this thread makes them on a stream of
    its own (same application and recording id) with a ``GrpcSink(url)``.

    Nothing here can hold up or fail the recording (measured with rerun-sdk 0.41: with nobody at the
    URL, ``set_sinks`` waits 5 s, every ``flush`` waits 1 s and fails, and the unsent data piles up
    in memory; a viewer killed mid-run fails every later flush at once). So: one TCP connect first
    (LIVE_CONNECT_TIMEOUT_S) — nothing listening, and the live view is ``down`` before Rerun is
    asked; a flush every LIVE_FLUSH_S — the first that fails makes it ``down`` and the stream is
    disconnected, one that does not return within LIVE_FLUSH_TIMEOUT_S (a viewer that stopped
    reading) abandons it as a wedged file stream is; once down, calls are dropped at once; calls
    beyond LIVE_QUEUE waiting are dropped (the viewer misses them, the file never does). ``down``
    says why; each problem is logged, put on ``notes`` (the recorder writes them to the run's event
    log) and given to on_warning(text), once."""

    def __init__(self, url: str, run_id: str, on_warning: Callable[[str], None] | None = None) -> None:
        super().__init__(name=f"rerun-live-{run_id}", daemon=True)
        self.url, self.run_id, self.on_warning = url, run_id, on_warning
        self.q: queue.Queue = queue.Queue(LIVE_QUEUE)
        self.notes: queue.Queue = queue.Queue()
        self.down: str | None = None
        self.connected = False
        self.dropped = 0
        self.closing = threading.Event()
        _LIVE[:] = [v for v in _LIVE if v.is_alive()] + [self]
        self.start()

    def call(self, fn: Callable[[rr.RecordingStream], None]) -> None:
        if self.down is not None or self.closing.is_set():
            return
        try:
            self.q.put_nowait(fn)
        except queue.Full:
            self.dropped += 1
            if self.dropped == 1:
                self._warn(f"live view {self.url}: the viewer is {LIVE_QUEUE} batches behind; what it cannot take "
                           "is dropped (the run's file has everything)")

    def close(self) -> None:
        """Finish: flush what is queued (bounded) and disconnect, on this view's own thread."""
        self.closing.set()
        if self.down is not None:
            return  # its thread has ended, or ends without another call
        try:
            self.q.put_nowait(_CLOSE)
        except queue.Full:
            pass  # the thread sees ``closing`` once it has taken what is queued

    def _warn(self, text: str) -> None:
        log.warning("%s", text)
        self.notes.put(text)
        if self.on_warning is not None:
            try:
                self.on_warning(text)
            except Exception:  # noqa: BLE001 - a consumer of the warning must not end the view
                log.exception("live view warning")

    def _go_down(self, text: str) -> None:
        if self.down is None:
            self.down = text
            self._warn(text)
        while True:  # what is queued is dropped: nothing piles up for a viewer that is not there
            try:
                self.q.get_nowait()
            except queue.Empty:
                return

    def run(self) -> None:
        try:
            address = _address(self.url)
            socket.create_connection(address, timeout=LIVE_CONNECT_TIMEOUT_S).close()
        except (OSError, ValueError) as exc:
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc) or type(exc).__name__
            self._go_down(f"live view {self.url}: nothing listens there ({why}); the run is recorded to its file "
                          "only")
            return
        rec = rr.RecordingStream("piezod", recording_id=self.run_id)
        try:
            rec.set_sinks(rr.GrpcSink(self.url))
        except Exception as exc:  # noqa: BLE001 - a URL Rerun refuses: the view is down, the run goes on
            self._go_down(f"live view {self.url}: {exc}; the run is recorded to its file only")
            return
        self.connected = True
        last_flush = time.monotonic()
        while True:
            try:
                fn = self.q.get(timeout=LIVE_FLUSH_S)
            except queue.Empty:
                fn = _CLOSE if self.closing.is_set() else None
            if fn is _CLOSE:
                break
            if fn is not None:
                try:
                    fn(rec)
                except Exception as exc:  # noqa: BLE001
                    self._go_down(f"live view {self.url}: {exc}; the run goes on, recorded to its file")
                    break
            if time.monotonic() - last_flush >= LIVE_FLUSH_S:
                if not self._flush(rec):
                    return
                last_flush = time.monotonic()
        if self.down is None and not self._flush(rec):
            return
        try:
            rec.disconnect()
        except Exception:  # noqa: BLE001
            pass

    def _flush(self, rec: rr.RecordingStream) -> bool:
        try:
            rec.flush(timeout_sec=LIVE_FLUSH_TIMEOUT_S)
            return True
        except Exception as exc:  # noqa: BLE001 - Rerun's RuntimeError: the viewer went away or stopped reading
            text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            self._go_down(f"live view {self.url} lost: {text}; the run goes on, recorded to its file")
            if "timed out" in text.lower():
                _abandon(rec)  # its flush may never return, nor its disconnect, nor Rerun's exit hook
                return False
            try:
                rec.disconnect()
            except Exception:  # noqa: BLE001
                pass
            return False


def _address(url: str) -> tuple[str, int]:
    """host, port of a rerun+http(s):// or rerun:// URL (Rerun's own defaults when no port is given)."""
    parts = urlsplit(url)
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or not parts.hostname:
        raise ValueError("not a rerun+http://HOST:PORT/proxy URL")
    return parts.hostname, parts.port or (80 if parts.scheme == "rerun+http" else 443)


@atexit.register
def _join_live() -> None:
    """Give live views still closing their streams a moment (bounded) before Rerun's own exit hook."""
    deadline = time.monotonic() + LIVE_EXIT_S
    for view in list(_LIVE):
        view.join(timeout=max(0.0, deadline - time.monotonic()))


def _abandon(stream: rr.RecordingStream) -> None:
    """Never call a wedged stream again, not even at exit: its flush would block for ever (measured
    with rerun-sdk 0.41 on a full disk). Rerun's exit hook flushes every stream and so is dropped
    (the recordings still open must be closed explicitly, as the logger does), and the stream is
    kept alive so that its destructor, which flushes too, never runs."""
    atexit.unregister(rr.rerun_shutdown)
    _ABANDONED.append(stream)
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(stream))  # not even collected at interpreter shutdown
