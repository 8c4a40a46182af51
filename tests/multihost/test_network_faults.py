"""The network fails, the loop does not notice: the router killed mid-run and restarted, a
client's cable pulled and plugged back, a daemon's host cut from the router — across network
namespaces. Each case: the run goes on or ends by its own rules; the recording on the daemon's
host has every tick; telemetry comes back to subscribers with the gap in its sequence numbers
(the client is told what it missed, nothing is hidden); the clients reconnect by themselves;
``alive`` shows the outage and the return. The figures (how long telemetry was gone, how many
samples the client was told it missed) are printed: ``pytest -m multihost -s``."""

from __future__ import annotations

import numpy as np
from conftest import daemon_config, wait_for

from piezod import runs

LONG_RUN = {"kind": "sine", "amplitude_nm": 40.0, "offset_nm": 70.0, "frequency_hz": 2.0, "duration_s": 30.0}
MAX_GAP_S = daemon_config("x")["safety"]["max_gap_s"]
LEASE_S = 3.0  # transport.link.tx.lease of the shipped lab configs
DETECT_S = 4 * LEASE_S + 10.0  # an outage is seen within a lease; generous for a loaded machine


def run_entry(agent, session, axis, run_id):
    for r in agent.call("request", session=session, axis=axis, leaf="runs")["runs"]:
        if r["run_id"] == run_id:
            return r
    return None


def ended(agent, session, axis, run_id):
    r = run_entry(agent, session, axis, run_id)
    return r if r and r["outcome"].startswith(("finished", "ended")) and r.get("ticks") is not None else None


def recorded_whole(entry, duration_s: float | None = None) -> int:
    """The run's .rrd on the daemon's host: ticks 0..n-1, each once, n the ticks it logged, and
    (when it ran to its end) its samples from the start to the trajectory's end — within the
    daemon's max_gap_s (2 s here): a loaded machine may skip the last ticks' deadlines, a longer
    stall would have faulted the run."""
    tab = runs.load(entry["file"])
    tick = tab.column("tick").to_numpy()
    np.testing.assert_array_equal(tick, np.arange(entry["ticks"]))
    if duration_s is not None:
        t = tab.column("t_s").to_numpy()
        assert t[0] < 0.01 and t[-1] > duration_s - MAX_GAP_S, (t[0], t[-1])
    return tick.size


def alive_kinds(agent, session, axis, since):
    return [e["kind"] for e in agent.call("alive_events", session=session)
            if e["key"] == f"piezod/{axis}/alive" and e["t"] >= since]


def now(agent) -> float:
    return agent.call("ping")["now"]


def start_long_run(dep, axis_host="stage-a", axis="xa", duration_s=None):
    """Router, a daemon, an operator on the workstation with a long run going, a viewer on the laptop."""
    dep.router.start()
    d = dep.daemon(axis_host, daemon_config(axis))
    op = dep.agent("workstation", o="operator")
    viewer = dep.agent("laptop", v="viewer")
    for a, s in ((op, "o"), (viewer, "v")):
        wait_for(lambda a=a, s=s: a.try_call("status", session=s, axis=axis)["ok"], 30, "the daemon via the router")
    viewer.call("watch_alive", session="v", axis=axis)
    viewer.call("subscribe", session="v", axis=axis, name="v")
    traj = dict(LONG_RUN, duration_s=duration_s or LONG_RUN["duration_s"])
    accepted = op.call("run", session="o", axis=axis, trajectory=traj)
    wait_for(lambda: viewer.call("telemetry", name="v")["running"] > 2000, 30, "the run's telemetry")
    return d, op, viewer, accepted, traj


def outage_figures(summary, label):
    print(f"\n{label}: telemetry gone {summary['max_silence_s']:.2f} s, client told it missed "
          f"{summary['missing']} samples in {len(summary['gaps'])} gap(s) (sequence numbers)")


def test_the_router_killed_mid_run_and_restarted(deployment):
    dep = deployment
    d, op, viewer, accepted, traj = start_long_run(dep, duration_s=12.0)
    t_kill = now(viewer)
    dep.router.kill()
    # the outage: the viewer's session loses the router, and with it the daemon's alive token
    wait_for(lambda: "delete" in alive_kinds(viewer, "v", d.axis, t_kill), DETECT_S, "alive shows the outage")
    assert op.try_call("status", session="o", axis=d.axis)["code"] == "no_daemon"  # nothing answers meanwhile
    t_back = now(viewer)
    dep.router.start()
    # everyone reconnects by themselves: telemetry resumes, alive comes back, commands are answered
    wait_for(lambda: (viewer.call("telemetry", name="v")["last_arrival"] or 0) > t_back, DETECT_S, "telemetry back")
    wait_for(lambda: "put" in alive_kinds(viewer, "v", d.axis, t_back), DETECT_S, "alive back")
    assert wait_for(lambda: op.try_call("status", session="o", axis=d.axis)["ok"], DETECT_S, "status back")
    assert op.call("status", session="o", axis=d.axis)["state"] == "running"  # the run went on
    entry = wait_for(lambda: ended(op, "o", d.axis, accepted["run_id"]), 60, "the run's end")
    s = viewer.call("telemetry", name="v")
    outage_figures(s, "router restart")
    assert entry["outcome"].startswith("finished"), entry  # by its own rules: to its end
    # the gap is reported, not hidden: the sequence numbers jump by what the outage took
    assert s["gaps"] and s["missing"] > 0, s
    assert d.terminate() == 0
    n = recorded_whole(entry, traj["duration_s"])
    assert n > s["running"]  # the recording has the ticks the client never saw


def test_a_clients_cable_pulled_and_plugged_back(deployment):
    dep = deployment
    d, op, viewer, accepted, traj = start_long_run(dep, duration_s=14.0)
    desk = dep.agent("desk", v="viewer")  # another viewer, on a host that keeps its cable
    desk.call("subscribe", session="v", axis=d.axis, name="v")
    wait_for(lambda: desk.call("telemetry", name="v")["batches"] > 5, 30, "the desk's telemetry")
    t_cut = now(viewer)
    dep.lab.cut("laptop")
    wait_for(lambda: "delete" in alive_kinds(viewer, "v", d.axis, t_cut), DETECT_S, "the laptop sees it is cut off")
    t_back = now(viewer)
    dep.lab.restore("laptop")
    wait_for(lambda: (viewer.call("telemetry", name="v")["last_arrival"] or 0) > t_back, DETECT_S, "telemetry back")
    wait_for(lambda: "put" in alive_kinds(viewer, "v", d.axis, t_back), DETECT_S, "alive back")
    assert viewer.call("status", session="v", axis=d.axis)["state"] == "running"
    entry = wait_for(lambda: ended(op, "o", d.axis, accepted["run_id"]), 60, "the run's end")
    s = viewer.call("telemetry", name="v")
    outage_figures(s, "client cable pulled")
    assert s["gaps"] and s["missing"] > 0, s
    # the desk never noticed: every sample, in order, while the laptop's link was dead
    other = desk.call("telemetry", name="v")
    assert other["gaps"] == [] and other["lost_flags"] == 0, other
    print(f"the other viewer: {other['samples']} samples, no gap, longest silence {other['max_silence_s']:.3f} s")
    assert entry["outcome"].startswith("finished"), entry
    assert d.terminate() == 0
    recorded_whole(entry, traj["duration_s"])


def test_a_daemons_host_cut_from_the_router_runs_on_and_records_everything(deployment):
    dep = deployment
    d, op, viewer, accepted, traj = start_long_run(dep, duration_s=14.0)
    t_cut = now(viewer)
    dep.lab.cut(d.host)
    wait_for(lambda: "delete" in alive_kinds(viewer, "v", d.axis, t_cut), DETECT_S, "alive shows the daemon gone")
    t_back = now(viewer)
    dep.lab.restore(d.host)
    wait_for(lambda: "put" in alive_kinds(viewer, "v", d.axis, t_back), DETECT_S, "alive back")
    wait_for(lambda: (viewer.call("telemetry", name="v")["last_arrival"] or 0) > t_back, DETECT_S, "telemetry back")
    entry = wait_for(lambda: ended(op, "o", d.axis, accepted["run_id"]), 60, "the run's end")
    s = viewer.call("telemetry", name="v")
    outage_figures(s, "daemon host cut")
    assert entry["outcome"].startswith("finished"), entry  # the loop never waited on the network
    assert s["gaps"] and s["missing"] > 0, s
    assert d.terminate() == 0
    recorded_whole(entry, traj["duration_s"])


def test_a_stream_whose_daemon_is_cut_off_ends_by_its_watchdog_at_the_safe_output(deployment):
    from piezod_sim import read_state

    dep = deployment
    dep.router.start()
    d = dep.daemon("stage-a", daemon_config("xa", safety={"max_gap_s": 2.0, "max_error_nm": None,
                                                          "stream_timeout_s": 0.5}))
    op = dep.agent("workstation", o="operator")
    wait_for(lambda: op.try_call("status", session="o", axis=d.axis)["ok"], 30, "the daemon via the router")
    assert op.call("cmd", session="o", axis=d.axis, name="stream")["ok"]
    op.call("pump", session="o", axis=d.axis, position_nm=60.0, rate_hz=100.0)
    wait_for(lambda: abs(op.call("status", session="o", axis=d.axis)["position_nm"] - 60.0) < 5.0, 30,
             "the stream followed")
    assert read_state(str(d.dir / "sim-output.bin"))["voltage_v"] != 0.0
    dep.lab.cut(d.host)
    # no setpoint reaches the daemon: its watchdog ends the stream, the output goes to 0 V
    wait_for(lambda: read_state(str(d.dir / "sim-output.bin"))["voltage_v"] == 0.0, 30, "the output safe")
    dep.lab.restore(d.host)
    op.call("stop_pump", session="o")
    st = wait_for(lambda: (a := op.try_call("status", session="o", axis=d.axis))["ok"] and a["result"], DETECT_S,
                  "status back")
    assert st["state"] == "fault" and st["fault"]["code"] == "stream_watchdog", st
    assert op.call("cmd", session="o", axis=d.axis, name="reset")["ok"]  # the operator takes it from there
