"""The default blueprints of a run's recording (piezod.runlog.recorder writes them into each file)
and the time colours of its 2-D views: a single axis's run, a calibration's, a stage's
(docs/runlog.md#what-the-viewer-shows)."""

from __future__ import annotations

import numpy as np
import rerun.blueprint as rrb


def whole_run() -> list[rrb.VisibleTimeRange]:
    """A 2-D view's visible range: every point from the run's start up to the time cursor, on both
    timelines (without it Rerun shows only the latest point: one dot, not the loop)."""
    return [rrb.VisibleTimeRange("tick", start=rrb.TimeRangeBoundary.infinite(),
                                 end=rrb.TimeRangeBoundary.cursor_relative(seq=0)),
            rrb.VisibleTimeRange("time", start=rrb.TimeRangeBoundary.infinite(),
                                 end=rrb.TimeRangeBoundary.cursor_relative())]


LOOP_NAME = "hysteresis loop: position [nm] vs voltage [V], early (blue) to late (red); the profile's (grey)"
SCALED_LOOP_NAME = ("hysteresis loop: position [nm] (up) vs voltage [V] (drawn k nm/V wide: y = k·v at 45°), "
                    "early (blue) to late (red); the profile's (grey)")


FITTED_ENTITY = "hysteresis/loop/fitted"  # under the loop: drawn with its transform (the view's k nm/V)


def loop_name(gain_nm_per_v: float | None) -> str:
    return LOOP_NAME if gain_nm_per_v is None else SCALED_LOOP_NAME


TRACKING_NAME = ("tracking: position [nm] (up) vs setpoint [nm], early (blue) to late (red); "
                 "the line position = setpoint that FL aims for (grey)")


CALIBRATION_LOOP_NAME = ("loop traced by the excitation: position [nm] (up) vs voltage [V], early (blue) to late "
                         "(red); the profile in use (grey); the fitted model (black), once identified")


def _loop_and_events(a: str, gain_nm_per_v: float | None, tracking: bool = False,
                     calibration: bool = False) -> rrb.Vertical:
    """A single axis's right column: the loop drawn whole with the profile's prediction (a
    calibration's also with the fitted model's, from its companion file ``fit_path``); for a
    tracking run the position against its setpoint beside the straight line FL aims for (open loop
    the same plane shows the hysteresis left uncompensated); the events."""
    contents = [f"/{a}/hysteresis/loop", f"/{a}/hysteresis/model"]
    if calibration:
        contents.append(f"/{a}/{FITTED_ENTITY}")
    views: list = [rrb.Spatial2DView(origin=f"/{a}/hysteresis", contents=contents,
                                     name=CALIBRATION_LOOP_NAME if calibration else loop_name(gain_nm_per_v),
                                     time_ranges=whole_run())]
    if tracking:
        views.append(rrb.Spatial2DView(origin=f"/{a}/tracking",
                                       contents=[f"/{a}/tracking/measured", f"/{a}/tracking/ideal"],
                                       name=TRACKING_NAME, time_ranges=whole_run()))
    views.append(rrb.TextLogView(origin=f"/{a}/events", name="events"))
    return rrb.Vertical(*views, row_shares=[3, 3, 1] if tracking else [3, 1])


def blueprint(axis: str, gain_nm_per_v: float | None = None) -> rrb.Blueprint:
    """A single axis's run. gain_nm_per_v: the profile's k, by which the loop view draws the
    voltage axis (the data stay in V), so that the loop is as wide as it is tall."""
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
            _loop_and_events(a, gain_nm_per_v, tracking=True),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def calibration_blueprint(axis: str, gain_nm_per_v: float | None = None) -> rrb.Blueprint:
    """A calibration run: the excitation (the voltage played, open loop) and the plate's answer
    over time, beside the loop it traced (whole) and the profile's prediction of it."""
    a = axis
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin=f"/{a}/voltage", name="excitation: voltage played [V]"),
                rrb.TimeSeriesView(origin=f"/{a}/position/measured", name="the plate's answer: position [nm]"),
                rrb.TimeSeriesView(origin=f"/{a}/hysteresis/z", name="hysteresis state z"),
            ),
            _loop_and_events(a, gain_nm_per_v, calibration=True),
            column_shares=[1, 1],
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
                                  "setpoint (grey) and measured, early (blue) to late (red)",
                                  time_ranges=whole_run()),
                rrb.Vertical(*(rrb.TimeSeriesView(origin=f"/{a}/voltage", name=f"{a}: voltage [V]") for a in axes)),
                rrb.TextLogView(origin=f"/{stage}/events", name="events"),
                row_shares=[3, 2, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


_RAMP = np.array([[31, 119, 180], [44, 160, 44], [255, 127, 14], [214, 39, 40]], dtype=np.float64)


def time_colours(t: np.ndarray, duration_s: float) -> np.ndarray:
    """(n, 3) uint8: blue at the run's start through green and orange to red at its end
    (duration_s [s]; beyond it, red)."""
    f = np.clip(np.asarray(t, dtype=np.float64) / max(duration_s, 1e-9), 0.0, 1.0) * (len(_RAMP) - 1)
    i = np.minimum(f.astype(np.int64), len(_RAMP) - 2)
    w = (f - i)[:, None]
    return np.round(_RAMP[i] * (1 - w) + _RAMP[i + 1] * w).astype(np.uint8)
