"""Load across the lab: 20 telemetry subscribers on four hosts, a fifth host's subscriber that never
reads, and five clients sending commands at once, on one 10 kHz daemon behind the router. The
daemon keeps ticking (no fault, its run to its end), every subscriber that reads gets every sample,
and the one that does not read costs only itself. The figures (the loop's missed deadlines in the
window, the backlog the slow one left) are printed: ``pytest -m multihost -s``; the loop's timing
with and without 20 subscribers is measured in ``make bench`` (tools/bench/bench_multihost.py)."""

from __future__ import annotations

import threading

from conftest import daemon_config, wait_for

RUN = {"kind": "sine", "amplitude_nm": 40.0, "offset_nm": 70.0, "frequency_hz": 2.0, "duration_s": 20.0}
HOSTS = ("bench-1", "bench-2", "bench-3", "bench-4")


def recv_backlog_bytes(lab, host: str) -> int:
    """The bytes the host's TCP sockets hold unread (Recv-Q): what a subscriber that never reads leaves."""
    r = lab.run(host, ["ss", "-Htn"], capture_output=True, text=True, timeout=30)
    return sum(int(line.split()[1]) for line in r.stdout.splitlines() if line.split())


def test_twenty_subscribers_a_slow_one_and_five_commanding_clients(deployment):
    dep = deployment
    dep.router.start()
    d = dep.daemon("stage-a", daemon_config("xa"))
    viewers = [dep.agent(h, **{f"s{i}": "viewer" for i in range(5)}) for h in HOSTS]
    wait_for(lambda: viewers[0].try_call("status", session="s0", axis=d.axis)["ok"], 30, "the daemon via the router")
    for a in viewers:
        for i in range(5):
            a.call("subscribe", session=f"s{i}", axis=d.axis, name=f"s{i}")
    slow = dep.agent("slow", s="viewer")
    slow.call("slow_subscribe", session="s", axis=d.axis)
    operators = [dep.agent(f"op-{i}", o="operator") for i in range(5)]
    for a in operators:
        wait_for(lambda a=a: a.try_call("status", session="o", axis=d.axis)["ok"], 30, "an operator's session")
    # five operators send the same run at the same moment: one is accepted, four told the axis is busy
    answers: list[dict] = [None] * 5
    go = threading.Barrier(5)

    def send(i):
        go.wait()
        answers[i] = operators[i].try_call("run", session="o", axis=d.axis, trajectory=RUN)

    threads = [threading.Thread(target=send, args=(i,)) for i in range(5)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    accepted = [a for a in answers if a["ok"]]
    assert len(accepted) == 1 and sorted(a.get("code") for a in answers if not a["ok"]) == ["busy"] * 4, answers
    run_id = accepted[0]["result"]["run_id"]
    loop0 = operators[0].call("status", session="o", axis=d.axis)["loop"]
    backlog0 = recv_backlog_bytes(dep.lab, "slow")
    # then all five ask status and the run index, 40 times each, at once: every one answered
    counts = [0] * 5

    def hammer(i):
        for k in range(40):
            r = operators[i].call("status" if k % 2 else "request", session="o", axis=d.axis,
                                  **({} if k % 2 else {"leaf": "runs"}))
            counts[i] += bool(r)

    threads = [threading.Thread(target=hammer, args=(i,)) for i in range(5)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert counts == [40] * 5
    def ended():
        index = operators[0].call("request", session="o", axis=d.axis, leaf="runs")["runs"]
        return next((r for r in index if r["run_id"] == run_id and r["outcome"].startswith(("finished", "ended"))),
                    None)

    entry = wait_for(ended, 90, "the run's end", poll_s=0.5)
    loop1 = operators[0].call("status", session="o", axis=d.axis)["loop"]
    assert entry["outcome"].startswith("finished"), entry  # no fault: the loop kept its ticks coming
    backlog = recv_backlog_bytes(dep.lab, "slow")
    # every one of the 20 that read got every sample of the window, in order
    worst_silence = 0.0
    for a in viewers:
        for i in range(5):
            s = a.call("telemetry", name=f"s{i}")
            assert s["gaps"] == [] and s["lost_flags"] == 0 and s["running"] > 0, (a.host, i, s)
            worst_silence = max(worst_silence, s["max_silence_s"])
    # the slow one truly did not read: stuck in its first sample, its socket filling up unread
    assert slow.call("slow_calls") == 1
    assert backlog > backlog0 and backlog > 10_000, (backlog0, backlog)
    ticks, missed = loop1["ticks"] - loop0["ticks"], loop1["missed"] - loop0["missed"]
    print(f"\n20 subscribers + 1 that never reads + 5 clients: the loop missed {missed} of {ticks + missed} "
          f"deadlines ({100 * missed / max(1, ticks + missed):.2f} %) during the run; the longest silence any "
          f"reading subscriber saw {worst_silence:.3f} s; the slow host holds {backlog / 1e3:.0f} kB unread")
