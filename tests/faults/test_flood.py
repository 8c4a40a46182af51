"""Setpoint floods at ~100 k puts/s from a client thread: the stream coalesces to the newest value
(nothing older is applied after the last one), refusals are rate-limited warnings, and queries
are still answered meanwhile."""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np

from piezod.bus import telemetry
from piezod.bus.session import open_session

RATE = 100_000  # puts/s at most


def flood(endpoint: str, key: str, payloads: list[bytes], seconds: float, final: bytes | None = None) -> dict:
    """Put payloads round-robin from a thread of its own session for `seconds` (at most RATE/s);
    then `final`. Returns {"puts", "seconds"} once done (the caller joins via the returned thread)."""
    out: dict = {}
    session = open_session(connect=[endpoint])
    pub = session.declare_publisher(key)

    def work():
        n = len(payloads)
        i = 0
        t0 = time.monotonic()
        end = t0 + seconds
        while (now := time.monotonic()) < end:
            if i > RATE * (now - t0):
                continue
            pub.put(payloads[i % n])
            i += 1
        if final is not None:
            pub.put(final)
        out.update(puts=i, seconds=time.monotonic() - t0)

    th = threading.Thread(target=work, daemon=True)
    th.start()
    out["thread"], out["session"] = th, session
    return out


def finish(job: dict) -> None:
    job["thread"].join(timeout=30.0)
    assert not job["thread"].is_alive()
    job["session"].close()


def test_a_setpoint_flood_coalesces_to_the_last_value_and_nothing_older_is_applied_after(fault_daemon):
    d = fault_daemon({"safety": {"stream_timeout_s": 30.0, "max_error_nm": None}})
    batches: list = []
    lock = threading.Lock()

    def on_batch(sample):
        b = telemetry.decode(sample.payload.to_bytes())
        with lock:
            batches.append(b)

    sub = d.session.declare_subscriber(d.key("telemetry"), on_batch)
    try:
        assert d.cmd("stream")["ok"]
        missed0 = d.status()["loop"]["missed"]
        older = [json.dumps({"schema": 1, "position_nm": 10.0 + 1e-4 * i}).encode() for i in range(100_000)]
        final = 42.0  # distinct: every older value is in [10, 20) nm
        job = flood(d.endpoint, d.key("setpoint"), older, 1.0, json.dumps({"schema": 1, "position_nm": final}))
        asked = time.monotonic()
        st = d.status()  # answered during the flood
        status_s = time.monotonic() - asked
        finish(job)
        assert st["state"] == "streaming"
        _, applied = d.poll(lambda: d.status()["setpoint_nm"] == final, 10.0, 0.01, "the final setpoint applied")
        seq_final = d.status()["loop"]["ticks"]
        # 5000 more ticks (0.5 s of loop time) of telemetry after the final value was seen applied
        d.poll(lambda: batches and batches[-1].seq[-1] > seq_final + 5000, 20.0, 0.01, "telemetry after the flood")
        missed = d.status()["loop"]["missed"] - missed0
    finally:
        sub.undeclare()
    with lock:
        setpoint = np.concatenate([b["setpoint_nm"] for b in batches])
        seq = np.concatenate([b.seq for b in batches])
    assert np.all(np.diff(seq) == 1)  # every sample once: the column is complete
    first = int(np.argmax(setpoint == final))
    assert setpoint[first] == final
    after = setpoint[first:]
    assert np.all(after == final), np.unique(after)
    distinct = np.unique(setpoint[(setpoint >= 10.0) & (setpoint < 20.0)]).size
    print(f"\nsetpoint flood: {job['puts']} puts in {job['seconds']:.2f} s ({job['puts'] / job['seconds']:.0f}/s), "
          f"{distinct} distinct values applied, status in {1e3 * status_s:.0f} ms during it, "
          f"{missed} deadlines missed over {1e-4 * (seq[-1] - seq[0]):.1f} s of loop time")


def test_a_flood_of_bad_setpoints_is_a_handful_of_warnings_with_a_suppressed_count(fault_daemon):
    d = fault_daemon()
    hi = d.status()["limits"]["position_nm"][1]
    kinds = {
        "nan": [b'{"schema":1,"position_nm":NaN}'],
        "out_of_range": [json.dumps({"schema": 1, "position_nm": 10 * hi + i}).encode() for i in range(100)],
    }
    seconds = 2.5
    for name, payloads in kinds.items():
        started = time.monotonic()
        job = flood(d.endpoint, d.key("setpoint"), payloads, seconds)
        answers = []
        while job["thread"].is_alive():  # status answered all along the flood
            asked = time.monotonic()
            st = d.get("status", timeout_s=5.0)
            answers.append(time.monotonic() - asked)
            assert st["axis"] == d.axis
            time.sleep(0.1)  # pacing only: ~20 status queries over the flood
        finish(job)
        # a marker of a kind not seen before is admitted at once: every earlier warning was published
        marker = f"marker-{name}"
        d.put_setpoint(json.dumps({"schema": 1, marker: 1}))
        t_marker, _ = d.wait_for_event(lambda e, m=marker: e["kind"] == "warning" and m in e["text"], after=started)
        warnings = [e for e in d.events_of(lambda e: e["kind"] == "warning", after=started)
                    if "setpoint ignored" in e["text"] and marker not in e["text"]]
        rate = job["puts"] / job["seconds"]
        print(f"\n{name} flood: {job['puts']} puts in {job['seconds']:.2f} s ({rate:.0f}/s) → {len(warnings)} "
              f"warnings, suppressed {[w['suppressed'] for w in warnings]}; status worst "
              f"{1e3 * max(answers):.0f} ms over {len(answers)} queries")
        assert job["puts"] > 10_000, job  # a flood, not a trickle
        assert 1 <= len(warnings) <= math.ceil(seconds) + 2, [w["text"] for w in warnings]
        later = [w for w in warnings[1:] if w["suppressed"] > 0]
        assert later and all("suppressed" in w["text"] for w in later), warnings
        assert sum(w["suppressed"] for w in warnings) + len(warnings) <= job["puts"]
    assert d.proc.poll() is None and d.status()["state"] == "idle"
