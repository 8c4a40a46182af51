"""The Zenoh API over real sessions on loopback: runs, telemetry exactly once, refusals that do
not disturb a run, two axes starting together."""

import json
import threading
import time

import numpy as np
import pytest

from piezod.client import Client, ClientError, concat
from piezod.control.trajectory import from_spec
from piezod.testing import tied_run

from .tracking import settled_rms


def client_for(d) -> Client:
    return Client(d.axis, connect=[d.endpoint])


@pytest.mark.serial  # its tracking figure needs stretches of ticks the loop kept (docs/testing.md)
def test_run_telemetry_finished_every_tick_exactly_once(daemon_factory):
    d = daemon_factory()
    spec = {"kind": "trapezoid", "duration_s": 0.2}
    traj = from_spec(spec)

    def check(res) -> None:
        assert res.finished and res.end_event["cause"] == "trajectory finished"
        seq = res.seq
        t = res.telemetry["t_s"]
        # the run keeps to the clock: sample i belongs to the start tick + i, so every setpoint is the
        # trajectory at (t - t_start) plus the reference offset (lab-plate: -(20 µs mod 100 µs)), however
        # many ticks a busy machine missed. The reference has one sample past the run's ticks 0 … 2000
        # (the last tick's feed-forward y_m(t + T), piezod.control.trajectories.limits.loop_times_s),
        # the loop's last: a busy machine that missed its tick gives it on the first tick it runs after,
        # and the run ends there — at most one row past 0.2 s, holding sample 2001
        t_start = next(e for e in res.events if e["kind"] == "run_started")["t_s"]
        run_ticks = np.round((t - t_start) * 1e4).astype(np.int64)
        assert run_ticks[0] >= 0 and np.count_nonzero(run_ticks > 2000) <= 1
        expect = traj.position_nm(np.clip(np.minimum(run_ticks, 2001) * 1e-4 - 2e-5, 0.0, None))
        np.testing.assert_allclose(res.telemetry["setpoint_nm"], expect, rtol=0, atol=1e-9)
        assert 200 <= seq.size <= 2001  # the run's ticks on the clock (a missed deadline skips whole ticks)
        np.testing.assert_array_equal(np.diff(seq), 1)  # no gap, no duplicate
        # ticks are 100 µs apart; a missed deadline skips whole ticks (counted in status), never a sample
        steps = np.diff(res.telemetry["t_s"]) / 1e-4
        np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
        assert np.all(np.round(steps) >= 1)

    with client_for(d) as c:
        # FL through the daemon is lockstep's FL wherever the clock did not skip: a missed tick is a
        # reference step the law meets in the ticks after it (docs/control.md), and 20 ticks after the
        # last skip (and 20 ms after the start) the error is at the noise floor — lockstep's 0.401 nm
        # rms (README "Tracking"), bounded here at 0.6 nm, which no missed tick excuses (30 samples
        # put the rms within ±0.06 nm of its value; a busy stretch without them costs another run)
        rms = settled_rms(lambda: c.run_and_wait(spec), check, n=20, need=30)
    assert rms < 0.6


def test_telemetry_batches_are_contiguous_across_idle_and_a_run(daemon_factory):
    d = daemon_factory()
    got, probe, seen = [], [], threading.Event()
    with client_for(d) as c:
        c.on_telemetry(lambda b: (probe.append(b.first_seq), seen.set()))
        assert seen.wait(60.0), "no telemetry batch within 60 s"
        before = max(probe)  # a batch published before the subscription below was declared
        c.on_telemetry(got.append)
        # a run makes a known stretch of ticks to wait for, event-driven
        c.run_and_wait({"kind": "sine", "amplitude_nm": 20, "frequency_hz": 50, "duration_s": 0.1})
    cols, seq = concat(got)
    # a new subscriber gets what is published from then on, not the ring's history: its first
    # batch is later than one published before it subscribed, however far the publisher lags the
    # loop on a busy machine (a fixed tick count behind the status was a bound on that lag)
    assert seq[0] > before
    np.testing.assert_array_equal(np.diff(seq), 1)
    # the batches span idle ticks before the run and the run's own (how many: the machine's business)
    assert {0, 1} <= set(np.unique(cols["state"]).tolist())
    assert all(b.n <= 2000 for b in got)  # batches of 10-100 ms at 10 kHz: 100-1000 samples (+ catch-up)


# refused by the envelope, before anything else (also while a run is in progress)
ENVELOPE = [
    (b"{not json", "bad_json", None),
    (b'"a string"', "bad_request", None),
    (json.dumps({"schema": 2, "trajectory": {"kind": "square"}}).encode(), "schema", "schema"),
    (b'{"schema":1,"trajectory":{"kind":"table","points":[' + b"[0,0]," * 10_000_000 + b"[1,0]]}}", "too_large",
     None),
]
# refused by trajectory validation, which comes after the (cheap) busy check
CONTENT = [
    (json.dumps({"schema": 1, "trajectory": {"kind": "wobble"}}).encode(), "trajectory", "trajectory.kind"),
    (json.dumps({"schema": 1, "trajectory": {"kind": "table", "points": [[0, 0], [0.01, 400]]}}).encode(),
     "trajectory", "trajectory.position_nm"),
    (json.dumps({"schema": 1, "trajectory": {"kind": "table", "points": [[i * 1e-4, 0] for i in range(200_001)]}}
                ).encode(), "trajectory", "trajectory.points"),
]


def test_bad_requests_are_refused_and_the_run_is_not_disturbed(daemon_factory):
    d = daemon_factory()
    with client_for(d) as c:
        # long enough to outlast the bad requests on a busy machine; held at the end
        accepted = c.run({"kind": "trapezoid", "duration_s": 60.0})
        d.wait_event(lambda e: e["kind"] == "run_started")
        for payload, code, field in ENVELOPE:
            reply = d.get("run", payload, timeout_s=30.0)
            assert not reply["ok"] and reply["code"] == code, reply
            assert reply["field"] == field
        for payload, _, _ in CONTENT:  # busy first: a run in progress is not held up validating them
            assert d.get("run", payload, timeout_s=30.0)["code"] == "busy"
        busy = d.get("run", {"schema": 1, "trajectory": {"kind": "square"}})
        assert busy["code"] == "busy"
        bad_cmd = d.get("cmd", {"schema": 1, "command": "selfdestruct"})
        assert bad_cmd["code"] == "unknown_command"
        st = d.status()
        assert st["state"] == "running" and st["run"]["run_id"] == accepted["run_id"]
        assert d.cmd("hold")["ok"]
        end = d.wait_event(lambda e: e["kind"] in ("run_finished", "run_ended"))
        assert end["kind"] == "run_ended" and end["run_id"] == accepted["run_id"] and end["cause"] == "command hold"
    assert d.status()["state"] == "holding"  # a run may start from a hold: now the content is checked
    for payload, code, field in CONTENT:
        reply = d.get("run", payload, timeout_s=30.0)
        assert not reply["ok"] and reply["code"] == code and reply["field"] == field, reply


def test_a_garbage_setpoint_is_ignored_with_a_warning(daemon_factory):
    d = daemon_factory()
    assert d.cmd("stream")["ok"]
    d.session.put(f"piezod/{d.axis}/setpoint", b"\x00\xffgarbage")
    ev = d.wait_event(lambda e: e["kind"] == "warning")
    assert "setpoint ignored" in ev["text"]
    d.session.put(f"piezod/{d.axis}/setpoint", json.dumps({"schema": 1, "position_nm": 1e6}))
    ev = d.wait_event(lambda e: e["kind"] == "warning")
    assert "position_nm" in ev["text"]


def test_client_errors_carry_code_and_field(daemon_factory):
    d = daemon_factory()
    with client_for(d) as c, pytest.raises(ClientError) as err:
        c.run({"kind": "square", "high_nm": 500})
    assert err.value.code == "trajectory" and err.value.field == "trajectory.high_nm"


def test_two_axes_with_a_common_start_time_begin_within_one_tick(daemon_factory):
    a, b = daemon_factory(), daemon_factory()
    # the start tick is computed, not measured: each daemon picks the first tick whose deadline, on the
    # wall clock, is at or after start_at — the same instant for both, however busy the machine (3 s
    # leave time for both requests to arrive; the event reports the start tick's nominal time)
    start_at = time.time() + 3.0
    with client_for(a) as ca, client_for(b) as cb:
        ca.run({"kind": "square", "duration_s": 0.05}, start_at=start_at)
        cb.run({"kind": "square", "duration_s": 0.05}, start_at=start_at)
        ea = a.wait_event(lambda e: e["kind"] == "run_started")
        eb = b.wait_event(lambda e: e["kind"] == "run_started")
    assert abs(ea["unix_s"] - eb["unix_s"]) <= 1e-4  # one tick at 10 kHz
    assert 0.0 <= ea["unix_s"] - start_at < 1e-4 + 1e-6


def test_a_client_written_from_the_protocol_alone(daemon_factory):
    import sys
    from pathlib import Path

    d = daemon_factory()
    script = Path(__file__).resolve().parents[2] / "tools" / "examples" / "plain_zenoh_client.py"
    assert "import piezod" not in script.read_text() and "from piezod" not in script.read_text()
    r = tied_run([sys.executable, "-I", str(script), d.endpoint], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert d.axis in out["axes"] and out["state"] == "idle"
    assert out["end"] == "run_finished" and out["contiguous"] and not out["piezod_imported"]


def test_the_acl_lets_only_the_operator_start_a_run(daemon_factory, tmp_path, free_tcp_port):
    """A real Zenoh ACL (tools/zenoh/daemon-acl.json5), not a check in piezod's code."""
    from pathlib import Path

    zdir = Path(__file__).resolve().parents[2] / "tools" / "zenoh"
    port = free_tcp_port
    creds = str(zdir / "credentials.txt")

    def adapted(name):
        text = (zdir / name).read_text().replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}")
        out = tmp_path / name
        out.write_text(text.replace("tools/zenoh/credentials.txt", creds))
        return str(out)

    d = daemon_factory({"zenoh": {"config_file": adapted("daemon-acl.json5")}}, endpoint=f"tcp/127.0.0.1:{port}",
                       client_config=adapted("client-operator.json5"))
    trajectory = {"kind": "square", "duration_s": 0.05}
    with Client(d.axis, config_file=adapted("client-viewer.json5"), timeout_s=2.0) as viewer:
        assert viewer.status()["state"] == "idle"  # watching is allowed
        with pytest.raises(ClientError) as err:
            viewer.run(trajectory)
        # the ACL dropped the query (no reply at all), and status answers: the client says refused
        assert err.value.code == "refused" and "access-control" in str(err.value)
        with pytest.raises(ClientError):
            viewer.estop()
    assert d.status()["state"] == "idle" and d.status()["run"] is None
    with Client(d.axis, config_file=adapted("client-operator.json5")) as operator:
        assert operator.run(trajectory)["ok"]


def test_a_client_that_cannot_open_its_session_says_so(tmp_path, free_tcp_port):
    """A client-mode config (as the lab's, docs/deployment.md) with nothing at its endpoint: the
    session does not open, and the client names the config and the likely causes."""
    cfg = tmp_path / "client.json5"
    cfg.write_text(f'{{mode: "client", connect: {{endpoints: ["tcp/127.0.0.1:{free_tcp_port}"]}}, '
                   'scouting: {multicast: {enabled: false}}}')
    with pytest.raises(ClientError) as err:
        Client("x", config_file=str(cfg))
    assert err.value.code == "connect" and str(cfg) in str(err.value) and "Unable to connect" in str(err.value)

