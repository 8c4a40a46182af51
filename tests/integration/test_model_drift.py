"""Model drift, watched, and the axis recalibrated: a daemon on the drifting sim (the twin's κw
steps +20 % at 8 s of loop time, as from a temperature rise) runs a trapezoid before and after;
the run after the step raises ``model_drift`` with its figures and status shows it; a calibration
through the daemon identifies the drifted device, ``profile use`` clears the drift, the model
error is back at the sensor's noise and the trapezoid's FL RMS within 10 % of the drifted
device's exact profile's."""

from __future__ import annotations

import dataclasses
import queue
import time

import pytest

from piezod.client import Client
from piezod.model.params import NormalizedParams
from piezod.model.profile import load_profile, write_profile

from .tracking import settled_rms

STEP_S = 5.0  # of loop time: the first run (0.5 s, started at READY) ends well before it, even on a busy machine
# a loop starved by a busy machine (no real-time priority in tests) is a loop_stall fault after
# 0.1 s: right for a rig, beside the point here — these tests are about drift and calibration
STARVED_OK = {"safety": {"max_gap_s": 2.0}, "supervision": {"loop_dead_s": 10.0}}
FIT_NM = 0.334  # what piezocal identify leaves on the sim twin: the MSN-400 emulator's 1/3 nm noise
SIGMA = 1.0 / 3.0


def with_fit(profile, name):
    return dataclasses.replace(profile, name=name, provenance={"fit": {"rmse_nm": FIT_NM}})


def drifted(profile):
    q = profile.params.normalized()
    moved = NormalizedParams(rho=q.rho, sigma=q.sigma, n=q.n, kappa_x=q.kappa_x, kappa_w=1.2 * q.kappa_w)
    return dataclasses.replace(profile, params=moved.paper())


def metrics_of(c, run_id, timeout_s=20.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        entry = next((e for e in c.runs() if e["run_id"] == run_id), None)
        if entry is not None and entry["metrics"] is not None:
            return entry["metrics"]
        time.sleep(0.05)
    raise AssertionError(f"no metrics for {run_id} within {timeout_s} s")


def past_the_step(d, timeout_s=60.0):
    """Wait until the loop's clock (ticks / rate, a lower bound) is past the step."""
    deadline = time.monotonic() + timeout_s
    while d.status()["loop"]["ticks"] / 10_000 < STEP_S + 0.2:
        assert time.monotonic() < deadline, "the loop did not reach the step"
        time.sleep(0.05)


def tracking_rms(c, first) -> float:
    """The settled error's RMS [nm] of the 0.5 s trapezoid: the run `first`, then as many more as a
    busy machine takes to leave 200 samples 20 ticks after a missed one (tracking.settled_rms)."""
    given = [first]

    def run():
        return given.pop() if given else c.run_and_wait({"kind": "trapezoid", "duration_s": 0.5})

    return settled_rms(run, lambda res: None, n=20, need=200)


def test_a_drifted_actuator_is_reported_and_a_new_profile_clears_it(daemon_factory, tmp_path):
    twin = load_profile("sim-twin")
    store = tmp_path / "store"
    store.mkdir()
    write_profile(tmp_path / "twin.yaml", with_fit(twin, "twin"))
    write_profile(store / "twin-warm.yaml", with_fit(drifted(twin), "twin-warm"))
    d = daemon_factory({"profile": str(tmp_path / "twin.yaml"), "profiles_dir": str(store), **STARVED_OK,
                        "driver_config": {"faults": [{"kind": "parameter_step", "start_s": STEP_S,
                                                      "kappa_w_factor": 1.2}]}})
    with Client(d.axis, connect=[d.endpoint]) as c:
        before = c.run_and_wait({"kind": "trapezoid", "duration_s": 0.5})
        assert before.finished
        t_end = before.end_event["t_s"]
        assert t_end < STEP_S, f"the first run ended at {t_end:.2f} s of loop time, after the step"
        m = metrics_of(c, before.run["run_id"])
        assert m["model_rms_nm"] < 1.5 * SIGMA  # the exact profile: the sensor's noise
        assert d.status()["model_drift"] is None
        past_the_step(d)
        assert d.status()["fault"] is None, d.status()["fault"]
        after = c.run_and_wait({"kind": "trapezoid", "duration_s": 0.5})
        ev = d.wait_event(lambda e: e["kind"] == "model_drift", 30)
        assert ev["run_id"] == after.run["run_id"] and ev["ratio"] > 5 and ev["fit_rmse_nm"] == pytest.approx(FIT_NM)
        assert "recalibrate" in ev["text"]
        st = d.status()["model_drift"]
        assert st["run_id"] == after.run["run_id"] and st["model_rms_nm"] > 5 * FIT_NM
        # recalibrate on the drifted rig, through the daemon, and use what it identified
        events: queue.Queue = queue.Queue()
        c.on_events(events.put)
        acc = c.calibrate(seed=1)
        while True:
            try:
                ev = events.get(timeout=120)
            except queue.Empty:  # a nice-19 worker beside a busy machine: as long as status names it
                assert (d.status()["calibration"] or {}).get("run_id") == acc["run_id"], "the calibration ended unheard"
                continue
            if ev.get("run_id") == acc["run_id"] and ev["kind"].startswith("calibration_"):
                break
        assert ev["kind"] == "calibration_done", ev
        k_w = load_profile("sim-twin").params.normalized().kappa_w
        assert ev["normalized"]["kappa_w"] == pytest.approx(1.2 * k_w, rel=0.01)  # it sees the drifted device
        c.profile_use(ev["name"])
        assert d.status()["model_drift"] is None
        past_the_step(d)  # the new loop reopened the sim: its clock, and so the step, start again
        calibrated = c.run_and_wait({"kind": "trapezoid", "duration_s": 0.5})
        m3 = metrics_of(c, calibrated.run["run_id"])
        assert m3["model_rms_nm"] < 1.5 * SIGMA and d.status()["model_drift"] is None
        c.profile_use("twin-warm")  # the drifted device's exact profile: the reference figure
        past_the_step(d)
        exact_run = c.run_and_wait({"kind": "trapezoid", "duration_s": 0.5})
        exact = tracking_rms(c, exact_run)
        c.profile_use(ev["name"])
        past_the_step(d)
        calibrated_rms = tracking_rms(c, calibrated)
    assert calibrated_rms == pytest.approx(exact, rel=0.10)
    assert d.terminate(timeout_s=10.0) == 0
