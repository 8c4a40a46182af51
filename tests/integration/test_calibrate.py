"""Calibrating a running axis: piezoctl calibrate plays the excitation open loop through the
daemon's own loop, identifies in a worker process while a client keeps receiving every telemetry
sample, stores a checked profile; profile use swaps it in and FL tracks as with the exact profile.
Refusals and cancel keep the daemon up and the output safe."""

from __future__ import annotations

import dataclasses
import json
import queue
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from piezod.client import Client, ClientError
from piezod.identify.data import read_csv
from piezod.model.profile import load_profile, write_profile
from piezod.runlog.disk import fit_path
from piezod.runlog.read import read_run
from piezod.testing import tied_run

from .tracking import settled_rms

PIEZOCTL = Path(sys.executable).parent / "piezoctl"
# a loop starved by a busy machine (no real-time priority in tests) is a loop_stall fault after
# 0.1 s: right for a rig, beside the point here
STARVED_OK = {"safety": {"max_gap_s": 2.0}, "supervision": {"loop_dead_s": 10.0}}


def tracking_rms(c: Client) -> float:
    """The settled error's RMS [nm] of the 0.5 s trapezoid (tracking.settled_rms: 200 samples 20
    ticks after a missed one, over as many runs as a busy machine takes)."""
    return settled_rms(lambda: c.run_and_wait({"kind": "trapezoid", "duration_s": 0.5}),
                       lambda res: None, n=20, need=200)


def test_calibrate_through_the_daemon_then_use_the_profile(daemon_factory, tmp_path):
    store = tmp_path / "store"
    store.mkdir()
    # the reference figure: the sim's own truth, with the rig's lag and latency (the shipped sim-twin
    # has none; lab-plate, the profile in use, has the sweep's and the sensor's)
    exact = dataclasses.replace(load_profile("sim-twin"), dynamics=load_profile("lab-plate").dynamics)
    write_profile(store / "exact.yaml", exact)
    d = daemon_factory({"profiles_dir": str(store), **STARVED_OK})  # lab-plate on the sim twin: a wrong profile
    seqs: list[tuple[int, int]] = []
    with Client(d.axis, connect=[d.endpoint]) as watcher:
        watcher.on_telemetry(lambda b: seqs.append((b.first_seq, b.n)))
        r = tied_run([str(PIEZOCTL), "--axis", d.axis, "--connect", d.endpoint, "--json", "calibrate",
                      "--seed", "3"], capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr
        done = json.loads(r.stdout)
        n_batches = len(seqs)
    assert done["kind"] == "calibration_done" and done["bibo_stable"] and done["fit_ok"]
    truth = load_profile("sim-twin").params.normalized().as_dict()
    for k in ("rho", "sigma", "kappa_x", "kappa_w"):
        assert done["normalized"][k] == pytest.approx(truth[k], rel=0.01), k
    assert Path(done["csv"]).is_file() and (store / f"{done['name']}.yaml").is_file()
    # the fitted model's loop beside the recording, the same recording for the viewer: at each held
    # sample's voltage, the model's output, which leaves the data the fit's own rms
    assert done["fit_file"] == str(fit_path(Path(done["csv"]).with_suffix(".rrd")))
    fitted = read_run(done["fit_file"])
    assert fitted.recording_id == done["run_id"] and fitted.application_id == "piezod"
    pts = fitted.static_points[f"{d.axis}/hysteresis/loop/fitted"]
    data = read_csv(done["csv"])
    np.testing.assert_allclose(pts[:, 0], data.voltage_v, rtol=1e-6)  # float32 in the file
    resid = pts[:, 1] - data.displacement_nm
    assert np.sqrt(np.mean(resid**2)) == pytest.approx(done["fit"]["rmse_nm"], rel=0.25)
    stored = load_profile(store / f"{done['name']}.yaml")
    lab = load_profile("lab-plate").dynamics  # the rig's lag and latency, kept from the profile in use
    assert (stored.dynamics.lag_s, stored.dynamics.delay_s) == (lab.lag_s, lab.delay_s)
    assert stored.provenance["collect"]["run_id"] == done["run_id"]
    # the client saw every sample while the daemon collected and identified: no gap, no duplicate
    assert n_batches > 20
    firsts = np.array([s for s, _ in seqs[:n_batches]])
    ns = np.array([n for _, n in seqs[:n_batches]])
    np.testing.assert_array_equal(firsts[1:], firsts[:-1] + ns[:-1])
    st = d.status()
    # the excitation ended, as a run does, holding: where the stage was (a voltage path has no setpoint)
    assert st["calibration"] is None and st["state"] == "holding" and st["profile"] == "lab-plate"
    assert abs(st["setpoint_nm"] - st["position_nm"]) < 5.0
    with Client(d.axis, connect=[d.endpoint]) as c:
        c.profile_use("exact")
        exact = tracking_rms(c)
        c.profile_use(done["name"])
        calibrated = tracking_rms(c)
        entry = c.runs()[-1]
    assert calibrated == pytest.approx(exact, rel=0.10)
    assert entry["profile_store_name"] == done["name"]
    assert d.terminate(timeout_s=10.0) == 0


def next_event(events: queue.Queue, d, run_id: str) -> dict:
    """The next event; a silent minute is a busy machine (the calibration's nice-19 worker beside
    CPU hogs takes minutes to start) as long as the daemon's status names the calibration."""
    while True:
        try:
            return events.get(timeout=60)
        except queue.Empty:
            assert (d.status()["calibration"] or {}).get("run_id") == run_id, "the calibration ended unheard"


def test_calibrate_refusals_and_cancel_leave_the_axis_safe(daemon_factory):
    d = daemon_factory(STARVED_OK)
    with Client(d.axis, connect=[d.endpoint]) as c:
        for kwargs, field, needle in [({"range_v": (-20.0, 10.0)}, "range_v", "outside the axis's output range"),
                                      ({"cycles": 0}, "cycles", "an integer in [1, 100]"),
                                      ({"rate_hz": 3000.0}, "rate_hz", "divided by a whole number"),
                                      ({"points": 10}, "points", "an integer in [50, 100000]")]:
            with pytest.raises(ClientError) as exc:
                c.calibrate(**kwargs)
            assert exc.value.code == "bad_field" and exc.value.field == field and needle in str(exc.value)
        c.run({"kind": "trapezoid", "duration_s": 3.0})
        d.wait_event(lambda e: e["kind"] == "state" and e["to"] == "running")
        with pytest.raises(ClientError) as exc:
            c.calibrate()
        assert exc.value.code == "busy" and "calibrate refused" in str(exc.value)
        c.stop()
        d.wait_event(lambda e: e["kind"] == "output_safe")
        # cancel: stop while the worker identifies
        events: queue.Queue = queue.Queue()
        c.on_events(events.put)
        acc = c.calibrate(points=200, cycles=1)
        got_iteration = threading.Event()
        while True:
            ev = next_event(events, d, acc["run_id"])
            if ev.get("run_id") == acc["run_id"] and ev["kind"] == "calibration" and ev.get("iteration"):
                got_iteration.set()
                break
            assert not ev["kind"].startswith("calibration_"), ev
        with pytest.raises(ClientError) as exc:
            c.calibrate()
        assert exc.value.code == "busy" and "identifying" in str(exc.value)
        reply = c.stop()
        assert reply["calibration"] == "cancelled"
        while True:
            ev = events.get(timeout=30)
            if ev.get("run_id") == acc["run_id"] and ev["kind"].startswith("calibration_"):
                break
        assert ev["kind"] == "calibration_cancelled"
        assert d.status()["calibration"] is None and d.status()["state"] in ("stopping", "idle")
        assert reply["loop"] == "stopped"  # the stop reached the loop too: the excitation's hold ended
        assert c.profiles()["profiles"] == []  # nothing stored
    assert d.terminate(timeout_s=10.0) == 0
    assert d.output()["voltage_v"] == 0.0
