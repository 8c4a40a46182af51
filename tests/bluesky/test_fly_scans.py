"""Fly scans with a real RunEngine: a raster on the XY stage, every tick of its run in the
documents, equal to piezod.runs.load of the same run; a trapezoid on one axis."""

from __future__ import annotations

import numpy as np

from piezod import runs
from piezod.bluesky import Flight, fly
from piezod.client import Client, wait_until

RASTER = {"kind": "raster", "fast_axis": "x", "slow_axis": "y", "fast_range_nm": [-50, 50],
          "slow_range_nm": [-30, 30], "lines": 4, "line_rate_hz": 50}


def recorded(d, run_id: str):
    """The run as piezod.runs loads it, once the daemon has closed its recording."""
    with Client(d.axis, connect=[d.endpoint]) as c:
        assert wait_until(lambda: next(r for r in c.runs() if r["run_id"] == run_id)["ticks"] is not None, 30)
    return runs.load(run_id, runs_dir=d.dir / "runs")


def test_a_raster_fly_scan_holds_every_tick_of_the_run_equal_to_its_recording(RE, docs, stage, stage_daemon):
    xy = stage()
    RE(fly(xy, Flight(RASTER)))
    (start,) = docs.of("start")
    assert start["flight"]["kind"] == "raster"
    ticks = docs.events("xy-flight")
    (metrics,) = docs.events("xy-flight-metrics")
    run_id = metrics["data"]["xy-run_id"]
    assert metrics["data"]["xy-outcome"] == "trajectory finished"
    table = recorded(stage_daemon, run_id)
    assert len(ticks) == table.num_rows == metrics["data"]["xy-ticks"] > 100
    got = {k: np.array([e["data"][k] for e in ticks]) for k in ticks[0]["data"]}
    np.testing.assert_array_equal(got["xy-tick"], table.column("tick").to_numpy())
    np.testing.assert_allclose(got["xy-t_s"], table.column("t_s").to_numpy(), rtol=0, atol=1e-9)
    for a in ("x", "y"):
        for col in ("setpoint_nm", "position_nm", "voltage_v", "z"):
            np.testing.assert_array_equal(got[f"xy-{a}-{col}"], table.column(f"{a}_{col}").to_numpy(), err_msg=col)
        np.testing.assert_allclose(got[f"xy-{a}-error_nm"], table.column(f"{a}_error_nm").to_numpy(), rtol=0,
                                   atol=1e-9)
    # the run's figures, as the daemon's run index has them
    with Client(stage_daemon.axis, connect=[stage_daemon.endpoint]) as c:
        index = next(r for r in c.runs() if r["run_id"] == run_id)["metrics"]
    for k in ("rms_error_nm", "max_error_nm", "peak_voltage_v"):
        assert np.isclose(metrics["data"][f"xy-{k}"], index[k], rtol=1e-6), (k, metrics["data"], index)
    for a in ("x", "y"):
        assert np.isclose(metrics["data"][f"xy-{a}-rms_error_nm"], index["axes"][a]["rms_error_nm"], rtol=1e-6)
    desc = next(d for d in docs.of("descriptor") if d["name"] == "xy-flight")
    assert desc["data_keys"]["xy-x-position_nm"]["units"] == "nm"
    assert desc["data_keys"]["xy-y-voltage_v"]["units"] == "V"
    # every tick's timestamp is its own instant on the daemon's clock, one loop period apart
    stamps = np.array([e["timestamps"]["xy-x-position_nm"] for e in ticks])
    assert np.all(np.diff(stamps) > 0)


def test_a_trapezoid_fly_scan_of_one_axis(RE, docs, axis, axis_daemon):
    x = axis()
    RE(fly(x, {"kind": "trapezoid", "low_nm": 0, "high_nm": 40, "duration_s": 0.1}))
    ticks = docs.events("x-flight")
    (metrics,) = docs.events("x-flight-metrics")
    table = recorded(axis_daemon, metrics["data"]["x-run_id"])
    assert len(ticks) == table.num_rows
    np.testing.assert_array_equal([e["data"]["x-setpoint_nm"] for e in ticks], table.column("setpoint_nm").to_numpy())
    np.testing.assert_array_equal([e["data"]["x-position_nm"] for e in ticks], table.column("position_nm").to_numpy())
