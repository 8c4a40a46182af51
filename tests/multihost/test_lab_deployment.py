"""Two daemons on two hosts, a router on a third, clients on others — the lab deployment of
docs/deployment.md, across network namespaces: scans started together, both streams received
whole, and who may do what (the refusals seen, not assumed from a silence)."""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest
from conftest import AgentError, daemon_config, wait_for

from piezod import runs

TRAJ = {"kind": "sine", "amplitude_nm": 40.0, "offset_nm": 70.0, "frequency_hz": 5.0, "duration_s": 0.6}


def finished(agent, session, axis, run_id):
    """The run's entry in the daemon's runs reply once it has ended and its ticks are logged; else None."""
    for r in agent.call("request", session=session, axis=axis, leaf="runs")["runs"]:
        if r["run_id"] == run_id and r["outcome"].startswith(("finished", "ended")) and r.get("ticks") is not None:
            return r
    return None


def every_tick(path, ticks):
    """The recording on the daemon's host holds the run's ticks 0..ticks-1, each once."""
    tab = runs.load(path)
    tick = tab.column("tick").to_numpy()
    np.testing.assert_array_equal(tick, np.arange(ticks))


def test_two_daemons_on_two_hosts_start_together_and_a_client_on_a_third_gets_both_streams_whole(deployment):
    dep = deployment
    dep.router.start()
    da = dep.daemon("stage-a", daemon_config("xa"))
    db = dep.daemon("stage-b", daemon_config("xb"))
    ws = dep.agent("workstation", op="operator")
    for d in (da, db):
        wait_for(lambda d=d: ws.try_call("status", session="op", axis=d.axis)["ok"], 20, f"{d.axis} via the router")
        ws.call("subscribe", session="op", axis=d.axis, name=d.axis)
    wait_for(lambda: all(ws.call("telemetry", name=d.axis)["batches"] >= 2 for d in (da, db)), 20, "telemetry")
    start_at = time.time() + 1.5
    accepted = {d.axis: ws.call("run", session="op", axis=d.axis, trajectory=TRAJ, start_at=start_at) for d in (da, db)}
    ends = {d.axis: wait_for(lambda d=d: finished(ws, "op", d.axis, accepted[d.axis]["run_id"]), 30, "run end")
            for d in (da, db)}
    # a batch later than the run's end on each stream, then nothing is missing from either
    wait_for(lambda: all(ws.call("telemetry", name=a)["batches"] > 0 for a in ends), 10, "batches")
    for d in (da, db):
        s = ws.call("telemetry", name=d.axis)
        assert s["gaps"] == [] and s["missing"] == 0 and s["lost_flags"] == 0, s
        assert s["running"] > 0, (s, ends[d.axis])  # the run's ticks are in the stream
        assert ends[d.axis]["outcome"].startswith("finished"), ends[d.axis]
    for d in (da, db):
        assert d.terminate() == 0
    for d in (da, db):
        entry = ends[d.axis]
        # every tick the run ran (the client saw them live: state "running") is in the recording, once
        assert entry["ticks"] == ws.call("telemetry", name=d.axis)["running"], entry
        every_tick(entry["file"], entry["ticks"])
        # both armed with the same start time; each run's record has the skew it measured
        assert abs(entry["start"]["start_at"] - start_at) < 1e-6, entry["start"]


def test_who_may_do_what_the_router_decides_and_the_refusals_are_seen(deployment):
    dep = deployment
    dep.router.start()
    d = dep.daemon("stage-a", daemon_config("xa"))
    # a viewer and an operator on two hosts; the viewer sees, and is refused what it may not send
    viewer = dep.agent("laptop", v="viewer")
    op = dep.agent("workstation", o="operator")
    wait_for(lambda: viewer.try_call("status", session="v", axis=d.axis)["ok"], 20, "the daemon via the router")
    assert viewer.call("status", session="v", axis=d.axis)["state"] == "idle"
    assert viewer.call("request", session="v", axis=d.axis, leaf="runs")["runs"] == []
    for leaf, call in (("run", {"op": "run", "trajectory": TRAJ}), ("cmd", {"op": "cmd", "name": "hold"})):
        ans = viewer.try_call(call.pop("op"), session="v", axis=d.axis, **call)
        assert not ans["ok"] and ans["code"] == "refused" and "access-control" in ans["error"], ans
        # the router drops the query: it ends at once with no reply, long before the query's timeout
        raw = viewer.call("raw_get", session="v", axis=d.axis, leaf=leaf, timeout_s=30.0)
        assert raw["replies"] == 0 and raw["errors"] == 0 and raw["elapsed_s"] < 10.0, raw
    assert viewer.call("status", session="v", axis=d.axis)["state"] == "idle"  # nothing ran
    # the operator may: the same requests answered
    accepted = op.call("run", session="o", axis=d.axis, trajectory=TRAJ)
    assert accepted["run_id"].startswith(d.axis)
    assert [r["run_id"] for r in viewer.call("request", session="v", axis=d.axis, leaf="runs")["runs"]] == [
        accepted["run_id"]]  # and the viewer sees it
    # no credentials, a wrong password, no TLS: the router refuses the connection, and the client
    # says so at once — an authentication failure as one (auth_failed), no TLS as Zenoh's "Unable to
    # connect" with the reason — while the same endpoint takes the right client
    base = dep.config("operator").read_text()
    dep.render("operator", base.replace('auth: { usrpwd: { user: "operator", password: "CHANGE-ME-operator" } },', ""),
               "nobody")
    dep.render("operator", base.replace("CHANGE-ME-operator", "guessed"), "wrong-password")
    dep.render("operator", base.replace("tls/", "tcp/"), "no-tls")
    assert "usrpwd" not in dep.config("nobody").read_text() and "tcp/" in dep.config("no-tls").read_text()
    for name, code, text in (("nobody", "auth_failed", "gives no user and password"),
                             ("wrong-password", "auth_failed", "user 'operator'"),
                             ("no-tls", "connect", "TLS listener")):
        ans = op.try_call("open", session=name, config=str(dep.config(name)))
        assert not ans["ok"] and ans["code"] == code and text in ans["error"], (name, ans)
    assert op.call("open", session="again", config=str(dep.config("operator")))  # the right one still connects
    # a daemon's credential serves an axis and commands none (a stolen daemon.json5 cannot move a stage)
    # (it may not even ask: its queries are dropped at once, while the operator's are answered)
    op.call("open", session="as-daemon", config=str(dep.config("daemon")))
    for leaf in ("cmd", "run", "status"):
        raw = op.call("raw_get", session="as-daemon", axis=d.axis, leaf=leaf, timeout_s=30.0)
        assert raw["replies"] == 0 and raw["elapsed_s"] < 10.0, (leaf, raw)
    assert op.call("raw_get", session="o", axis=d.axis, leaf="status")["replies"] == 1
    # the daemon listens on no interface: a client on the LAN cannot reach it but through the router
    r = dep.lab.run(d.host, ["ss", "-Hltn"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and r.stdout.strip() == "", r.stdout
    # piezoctl takes the client config: a viewer's run refused with the reason, exit 1
    r = dep.lab.run("laptop", [str(BIN_PIEZOCTL), "--zenoh-config", str(dep.config("viewer")), "--axis", d.axis,
                               "run", "trapezoid"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "refused" in r.stderr, (r.returncode, r.stderr)
    r = dep.lab.run("laptop", [str(BIN_PIEZOCTL), "--zenoh-config", str(dep.config("viewer")), "--axis", d.axis,
                               "--json", "status"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and f'"{d.axis}"' in r.stdout, r.stderr


import sys  # noqa: E402
from pathlib import Path  # noqa: E402

BIN_PIEZOCTL = Path(sys.executable).parent / "piezoctl"
_ = (pytest, subprocess, AgentError)
