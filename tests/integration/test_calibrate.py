"""Calibrating a running axis: piezoctl calibrate plays the excitation open loop through the
daemon's own loop, identifies in a worker process while a client keeps receiving every telemetry
sample, stores a checked profile; profile use swaps it in and FL tracks as with the exact profile.
Refusals and cancel keep the daemon up and the output safe."""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from piezod.client import Client, ClientError
from piezod.model.profile import load_profile, write_profile

from .test_bus import settled_after_skips

PIEZOCTL = Path(sys.executable).parent / "piezoctl"


def settled_rms(res) -> float:
    t, err = res.telemetry["t_s"], res.telemetry["error_nm"]
    ok = settled_after_skips(np.round(t / 1e-4).astype(np.int64), 20) & (t >= t[0] + 0.02)
    assert ok.sum() >= 500
    return float(np.sqrt(np.nanmean(err[ok] ** 2)))


def test_calibrate_through_the_daemon_then_use_the_profile(daemon_factory, tmp_path):
    store = tmp_path / "store"
    store.mkdir()
    write_profile(store / "exact.yaml", load_profile("sim-twin"))  # the sim's own truth, for the reference figure
    d = daemon_factory({"profiles_dir": str(store)})  # runs lab-plate on the sim twin: a wrong profile
    seqs: list[tuple[int, int]] = []
    with Client(d.axis, connect=[d.endpoint]) as watcher:
        watcher.on_telemetry(lambda b: seqs.append((b.first_seq, b.n)))
        r = subprocess.run([str(PIEZOCTL), "--axis", d.axis, "--connect", d.endpoint, "--json", "calibrate",
                            "--seed", "3"], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        done = json.loads(r.stdout)
        n_batches = len(seqs)
    assert done["kind"] == "calibration_done" and done["bibo_stable"] and done["fit_ok"]
    truth = load_profile("sim-twin").params.normalized().as_dict()
    for k in ("rho", "sigma", "kappa_x", "kappa_w"):
        assert done["normalized"][k] == pytest.approx(truth[k], rel=0.01), k
    assert Path(done["csv"]).is_file() and (store / f"{done['name']}.yaml").is_file()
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
        exact = settled_rms(c.run_and_wait({"kind": "trapezoid", "duration_s": 0.5}))
        c.profile_use(done["name"])
        calibrated = settled_rms(c.run_and_wait({"kind": "trapezoid", "duration_s": 0.5}))
        entry = c.runs()[-1]
    assert calibrated == pytest.approx(exact, rel=0.10)
    assert entry["profile_store_name"] == done["name"]
    assert d.terminate(timeout_s=10.0) == 0


def test_calibrate_refusals_and_cancel_leave_the_axis_safe(daemon_factory):
    d = daemon_factory()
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
            ev = events.get(timeout=60)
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
        assert d.status()["calibration"] is None and d.status()["state"] == "holding"
        assert c.profiles()["profiles"] == []  # nothing stored
    assert d.terminate(timeout_s=10.0) == 0
    assert d.output()["voltage_v"] == 0.0
