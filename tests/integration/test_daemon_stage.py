"""The daemon on a stage with a mechanical mode: a spec-2 profile (hysteresis + mode) drives the
sim's DC-driven stage through the loop process, FL compensating the mode (piezod.control.fl_mode).
Lockstep on the same stage gives 0.54 nm rms on the trapezoid with the dynamic profile and 384 nm
(divergent) with the static one: the daemon must stay near the first."""

from __future__ import annotations

import dataclasses

from piezod.client import Client
from piezod.model.dynamic import StageMode
from piezod.model.profile import Dynamics, load_profile, write_profile

from .tracking import settled_rms

MODE = {"frequency_hz": 2500.0, "damping_ratio": 0.03}


def test_a_dynamic_profile_runs_through_the_daemon_and_tracks(daemon_factory, tmp_path):
    lab = load_profile("lab-plate")
    staged = dataclasses.replace(lab, name="lab-stage", dynamics=Dynamics(0.0, 2e-5, StageMode(**MODE)))
    path = write_profile(tmp_path / "lab-stage.yaml", staged)
    d = daemon_factory({"profile": str(path), "driver_config": {"profile": "lab-plate", "stage": MODE}})
    st = d.status()
    assert st["profile"] == "lab-stage", st

    def finished(res) -> None:
        assert res.finished and res.end_event["cause"] == "trajectory finished"

    # 3 ms after a missed tick (the mode's 1/(zeta omega) = 2.1 ms) and 20 ms after the start, the
    # dynamic FL is back at lockstep's figure (0.54 nm rms, bounded here at 2 nm); a static profile
    # on this stage diverges to hundreds of nm, which no missed tick excuses either way
    with Client(d.axis, connect=[d.endpoint]) as c:
        rms = settled_rms(lambda: c.run_and_wait({"kind": "trapezoid", "duration_s": 0.5}), finished,
                          n=30, need=100)
    assert rms < 2.0
    assert d.terminate(timeout_s=10.0) == 0
    assert d.output()["voltage_v"] == 0.0
