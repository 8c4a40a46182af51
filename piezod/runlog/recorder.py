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

Recording properties: axis, profile, controller (with its gains), trajectory, driver, rate,
version. A default blueprint opens the run on position (measured vs setpoint), error, voltage,
ẑ, loop timing and the hysteresis loop.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from piezod import __version__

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


class RunRecorder:
    """Write one run. ``write(columns)`` takes consecutive samples (dict of (n,) arrays with the
    telemetry column names, plus ``t_s``); ``event(t_s, text)``; ``flush()``; ``close()``."""

    def __init__(self, path: str | Path, run_id: str, axis: str, properties: dict, t0_s: float,
                 live_url: str | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.axis = axis
        self.t0_s = t0_s
        self.ticks = 0
        self.rec = rr.RecordingStream("piezod", recording_id=run_id)
        sinks = [rr.FileSink(str(self.path))]
        if live_url:
            sinks.append(rr.GrpcSink(live_url))
        self.rec.set_sinks(*sinks)
        self.rec.send_recording_name(run_id)
        props = {"axis": axis, "run_id": run_id, "version": __version__, **properties}
        for key, value in props.items():
            text = value if isinstance(value, str) else json.dumps(value, default=str)
            self.rec.send_property(key, rr.AnyValues(value=text))
        self.rec.send_blueprint(blueprint(axis), make_active=True, make_default=True)
        a = axis
        self.rec.log(f"{a}/position/measured", rr.SeriesLines(colors=[31, 119, 180], names="measured"), static=True)
        self.rec.log(f"{a}/position/setpoint", rr.SeriesLines(colors=[60, 60, 60], names="setpoint"), static=True)
        self.rec.log(f"{a}/error", rr.SeriesLines(colors=[214, 39, 40], names="error"), static=True)
        self.rec.log(f"{a}/voltage", rr.SeriesLines(colors=[44, 160, 44], names="voltage"), static=True)

    def write(self, cols: dict[str, np.ndarray]) -> None:
        n = int(cols["t_s"].size)
        if n == 0:
            return
        ticks = np.arange(self.ticks, self.ticks + n, dtype=np.int64)
        self.ticks += n
        t = np.asarray(cols["t_s"], dtype=np.float64) - self.t0_s
        index = [rr.TimeColumn("time", duration=t), rr.TimeColumn("tick", sequence=ticks)]
        a = self.axis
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
        self.rec.set_time("time", duration=max(0.0, t_s - self.t0_s))
        self.rec.log(f"{self.axis}/events", rr.TextLog(text, level=level))
        self.rec.reset_time()

    def flush(self) -> None:
        self.rec.flush()

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
