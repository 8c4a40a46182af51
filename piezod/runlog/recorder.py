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
"""

from __future__ import annotations

import atexit
import ctypes
import errno
import json
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from piezod import __version__
from piezod.runlog.disk import DiskGuard, RecordingError, disk_free_bytes

FLUSH_TIMEOUT_S = 2.0  # a flush of 1 s of 10 kHz samples (~2 MB) takes milliseconds
RECORDER_MIN_FREE_BYTES = 16_000_000  # the recorder's own last line; the logger stops at rerun.min_free_mb
FULL_DISK_BYTES = 1_000_000  # below this much free space a failed flush is reported as a full disk
_ABANDONED: list = []  # wedged streams: kept, never called (see _abandon)

SCALARS = (
    ("position/measured", "position_nm"),
    ("position/setpoint", "setpoint_nm"),
    ("error", "error_nm"),
    ("voltage", "voltage_v"),
    ("hysteresis/z", "z"),
    ("loop/lateness_us", "lateness_us"),
    ("loop/compute_us", "compute_us"),
)


def blueprint(axis: str) -> rrb.Blueprint:
    a = axis
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin=f"/{a}/position", name="position: measured vs setpoint [nm]"),
                rrb.TimeSeriesView(origin=f"/{a}/error", name="error [nm]"),
                rrb.TimeSeriesView(origin=f"/{a}/voltage", name="voltage [V]"),
                rrb.TimeSeriesView(origin=f"/{a}/hysteresis/z", name="hysteresis state z"),
                rrb.TimeSeriesView(origin=f"/{a}/loop", name="loop timing [us]"),
            ),
            rrb.Vertical(
                rrb.Spatial2DView(origin=f"/{a}/hysteresis/loop", name="hysteresis loop: voltage [V] vs position [nm]"),
                rrb.TextLogView(origin=f"/{a}/events", name="events"),
                row_shares=[3, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def stage_blueprint(stage: str, axes: list[str]) -> rrb.Blueprint:
    """A stage's run: the XY path (setpoint vs measured) beside every axis's position and error."""
    per_axis = []
    for a in axes:
        per_axis.append(rrb.TimeSeriesView(origin=f"/{a}/position", name=f"{a}: measured vs setpoint [nm]"))
        per_axis.append(rrb.TimeSeriesView(origin=f"/{a}/error", name=f"{a}: error [nm]"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*per_axis),
            rrb.Vertical(
                rrb.Spatial2DView(origin=f"/{stage}/path", name=f"path: {axes[0]} vs {axes[1]} [nm], "
                                  "setpoint (grey) and measured (blue)"),
                rrb.Vertical(*(rrb.TimeSeriesView(origin=f"/{a}/voltage", name=f"{a}: voltage [V]") for a in axes)),
                rrb.TextLogView(origin=f"/{stage}/events", name="events"),
                row_shares=[3, 2, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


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
                 min_free_bytes: int = RECORDER_MIN_FREE_BYTES, axes: list[str] | None = None) -> None:
        """axis: the daemon's name (a single axis's, or the stage's); axes: a stage's axis names
        (None or one: a single axis, recorded under ``axis``)."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.axis = axis
        self.axes = list(axes) if axes and len(axes) > 1 else [axis]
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
        try:
            sinks = [rr.FileSink(str(self.path))]
            if live_url:
                sinks.append(rr.GrpcSink(live_url))
            self.rec.set_sinks(*sinks)
            self.rec.send_recording_name(run_id)
            props = {"axis": axis, "run_id": run_id, "version": __version__, **properties}
            for key, value in props.items():
                text = value if isinstance(value, str) else json.dumps(value, default=str)
                self.rec.send_property(key, rr.AnyValues(value=text))
            bp = blueprint(axis) if len(self.axes) == 1 else stage_blueprint(axis, self.axes)
            self.rec.send_blueprint(bp, make_active=True, make_default=True)
            for a in self.axes:
                self.rec.log(f"{a}/position/measured", rr.SeriesLines(colors=[31, 119, 180], names="measured"),
                             static=True)
                self.rec.log(f"{a}/position/setpoint", rr.SeriesLines(colors=[60, 60, 60], names="setpoint"),
                             static=True)
                self.rec.log(f"{a}/error", rr.SeriesLines(colors=[214, 39, 40], names="error"), static=True)
                self.rec.log(f"{a}/voltage", rr.SeriesLines(colors=[44, 160, 44], names="voltage"), static=True)
        except RuntimeError as exc:  # the sink could not write the recording's first messages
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
        index = [rr.TimeColumn("time", duration=t), rr.TimeColumn("tick", sequence=ticks)]
        for a, cols in per_axis.items():
            self._axis(a, cols, t, ticks, index)
        if len(self.axes) > 1:
            a0, a1 = (per_axis[a] for a in self.axes[:2])
            for entity, col in (("setpoint", "setpoint_nm"), ("measured", "position_nm")):
                xy = np.column_stack([np.asarray(a0[col], dtype=np.float64), np.asarray(a1[col], dtype=np.float64)])
                ok = np.isfinite(xy).all(axis=1)
                if ok.any():
                    sub = index if ok.all() else [rr.TimeColumn("time", duration=t[ok]),
                                                  rr.TimeColumn("tick", sequence=ticks[ok])]
                    self.rec.send_columns(f"{self.axis}/path/{entity}", indexes=sub,
                                          columns=rr.Points2D.columns(positions=xy[ok]))

    def _axis(self, a: str, cols: dict[str, np.ndarray], t: np.ndarray, ticks: np.ndarray, index: list) -> None:
        for entity, name in SCALARS:
            values = np.asarray(cols[name], dtype=np.float64)
            ok = np.isfinite(values)
            if ok.all():
                self.rec.send_columns(f"{a}/{entity}", indexes=index, columns=rr.Scalars.columns(scalars=values))
            elif ok.any():  # a missing reading stays missing: no row, rather than a NaN point
                sub = [rr.TimeColumn("time", duration=t[ok]), rr.TimeColumn("tick", sequence=ticks[ok])]
                self.rec.send_columns(f"{a}/{entity}", indexes=sub, columns=rr.Scalars.columns(scalars=values[ok]))
        pos = np.asarray(cols["position_nm"], dtype=np.float64)
        ok = np.isfinite(pos)
        if ok.any():
            pts = np.column_stack([np.asarray(cols["voltage_v"])[ok], pos[ok]])
            sub = [rr.TimeColumn("time", duration=t[ok]), rr.TimeColumn("tick", sequence=ticks[ok])]
            self.rec.send_columns(f"{a}/hysteresis/loop", indexes=sub, columns=rr.Points2D.columns(positions=pts))

    def event(self, t_s: float, text: str, level: str = "INFO") -> None:
        """Log a text event at run time ``t_s`` [s, the daemon's clock]; dropped once ``failed``."""
        if self.failed is not None or self.closed:
            return
        self.rec.set_time("time", duration=max(0.0, t_s - self.t0_s))
        self.rec.log(f"{self.axis}/events", rr.TextLog(text, level=level))
        self.rec.reset_time()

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
            try:
                self.flush()
            except RecordingError as exc:
                err = exc
        self.closed = True
        if not self.wedged:
            try:
                self.rec.disconnect()
            except RuntimeError as exc:
                if err is None and self.failed is None:
                    err = self._fail(f"closing failed: {exc}")
        if err is not None:
            raise err


def _abandon(stream: rr.RecordingStream) -> None:
    """Never call a wedged stream again, not even at exit: its flush would block for ever (measured
    with rerun-sdk 0.41 on a full disk). Rerun's exit hook flushes every stream and so is dropped
    (the recordings still open must be closed explicitly, as the logger does), and the stream is
    kept alive so that its destructor, which flushes too, never runs."""
    atexit.unregister(rr.rerun_shutdown)
    _ABANDONED.append(stream)
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(stream))  # not even collected at interpreter shutdown
