"""Step scans with a real RunEngine: bp.scan of an axis, bps.mv, a grid_scan on the XY stage."""

from __future__ import annotations

import bluesky.plan_stubs as bps
import bluesky.plans as bp
import numpy as np


def test_a_scan_of_an_axis_gives_six_events_within_the_tolerance_of_their_setpoints(RE, docs, axis):
    x = axis(tolerance_nm=2.0)
    RE(bp.scan([x], x, 0, 50, 6))
    events = docs.events("primary")
    assert len(events) == 6
    want = np.linspace(0, 50, 6)
    for ev, sp in zip(events, want, strict=True):
        assert ev["data"]["x-setpoint"] == sp
        assert abs(ev["data"]["x"] - sp) <= 2.0, ev["data"]
    desc = next(d for d in docs.of("descriptor") if d["name"] == "primary")
    dk = desc["data_keys"]["x"]
    assert dk["units"] == "nm" and dk["limits"]["control"]["low"] < 0 < 50 < dk["limits"]["control"]["high"]
    conf = desc["configuration"]["x"]["data"]
    assert conf["x-profile"] == "lab-plate" and conf["x-controller"] == "fl" and conf["x-rate_hz"] == 10_000
    assert conf["x-tolerance"] == 2.0
    # the readback's timestamps are the ticks' own (the daemon's clock), increasing from event to event
    stamps = [ev["timestamps"]["x"] for ev in events]
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))


def test_mv_moves_and_locate_reads_where_the_axis_is(RE, axis, axis_daemon):
    x = axis()
    RE(bps.mv(x, 30.0))
    located = []

    def where():
        located.append((yield from bps.locate(x)))

    RE(where())
    assert located[0]["setpoint"] == 30.0 and abs(located[0]["readback"] - 30.0) <= 2.0
    st = axis_daemon.status()
    assert st["state"] == "holding" and st["setpoint_nm"] == 30.0


def test_a_grid_scan_on_the_xy_stage(RE, docs, stage, stage_daemon):
    xy = stage()
    RE(bp.grid_scan([xy], xy.x, -40, 40, 3, xy.y, -20, 20, 3))
    events = docs.events("primary")
    assert len(events) == 9
    want = [(a, b) for a in (-40, 0, 40) for b in (-20, 0, 20)]
    for ev, (sx, sy) in zip(events, want, strict=True):
        d = ev["data"]
        assert d["xy-x-setpoint"] == sx and d["xy-y-setpoint"] == sy
        assert abs(d["xy-x"] - sx) <= 2.0 and abs(d["xy-y"] - sy) <= 2.0, d
    st = stage_daemon.status()
    assert st["axes"]["x"]["setpoint_nm"] == 40 and st["axes"]["y"]["setpoint_nm"] == 20
