"""The recording of a lockstep run (``piezocal simulate --rrd``): the run's ticks as a daemon's run
is recorded (piezod/runlog/recorder.py), with the simulation's settings in its properties."""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from piezod.control.record import RunRecord
from piezod.runlog.recorder import RunRecorder


def record_simulation(path: str | Path, run: RunRecord, profile: str, controller: str, rate_hz: float,
                      mismatch_pct: float, sim: Mapping[str, Any], figures: Mapping[str, Any]) -> None:
    """Write ``run`` (a ``piezod.runtime.lockstep.simulate`` on the simulator configured with
    ``sim``) to a recording at ``path``: every tick, its error against the trajectory, an event at
    the start and one at the end with ``figures`` (rms_error_nm, max_error_nm). controller: its
    kind as asked (fl, pi, open)."""
    traj = run.trajectory
    cols = dict(run.columns)
    cols["error_nm"] = cols["position_nm"] - traj.position_nm(cols["measured_at_s"])
    rid = f"simulate-{time.strftime('%Y%m%dT%H%M%S')}"
    sensor = sim.get("sensor") or {}
    rec = RunRecorder(path, rid, "x", {
        "profile": profile, "controller": run.controller, "trajectory": traj.spec(), "driver": "sim",
        "driver_config": {"fidelity": sim.get("fidelity"), "seed": sensor.get("seed")}, "rate_hz": rate_hz,
        "mismatch_pct": mismatch_pct, "source": "piezocal simulate (lockstep)"}, 0.0)
    rec.event(0.0, f"piezocal simulate: {traj.kind} with {controller}")
    rec.write(cols)
    rec.event(float(cols["t_s"][-1]), "run finished: " + json.dumps(
        {k: figures[k] for k in ("rms_error_nm", "max_error_nm")}))
    rec.close()
