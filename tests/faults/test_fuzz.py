"""Property-based fuzz of every key with arbitrary bytes and arbitrary JSON, against one daemon:
every query is answered (a reply, or an error reply carrying piezod's JSON with ok false and a
code, never ``internal``), a setpoint put never stops the daemon, and afterwards estop still works."""

from __future__ import annotations

import json

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

KEYS = ("cmd", "run", "setpoint", "status", "runs")

scalars = (st.none() | st.booleans() | st.integers() | st.integers(min_value=-10**400, max_value=10**400)
           | st.floats() | st.text(max_size=40)
           | st.sampled_from(["stop", "hold", "estop", "reset", "stream", "square", "sine", "table", "trajectory"]))
json_values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=6)
                           | st.dictionaries(st.text(max_size=12), inner, max_size=6), max_leaves=40)


def dumps(v) -> bytes:
    return json.dumps(v).encode()  # NaN and Infinity come out as the literals the decoders must refuse


# what a client might send: raw bytes, any JSON, and request-shaped objects with arbitrary members
payloads = st.one_of(
    st.none(),
    st.binary(max_size=3000),
    json_values.map(dumps),
    st.fixed_dictionaries({"schema": st.just(1) | json_values, "command": json_values}).map(dumps),
    st.fixed_dictionaries({"schema": st.just(1), "trajectory": json_values | st.dictionaries(
        st.sampled_from(["kind", "duration_s", "amplitude_nm", "frequency_hz", "points", "levels_nm", "low_nm",
                         "high_nm", "period_s", "step_s", "interpolation"]), json_values, max_size=5)},
        optional={"start_at": json_values}).map(dumps),
    st.fixed_dictionaries({"schema": st.just(1), "position_nm": json_values}).map(dumps),
    st.text(max_size=200).map(str.encode),
)


def test_fuzz_every_key_is_answered_and_estop_still_works(fault_daemon):
    d = fault_daemon({"safety": {"stream_timeout_s": 30.0}})
    codes: dict[str, int] = {}

    @settings(max_examples=30, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(payload=payloads)
    def one(payload):
        for key in KEYS:  # the same payload on every key
            if key == "setpoint":  # a put: no reply; the daemon must go on
                d.session.put(d.key("setpoint"), payload or b"")
                r = d.ask("status", timeout_s=10.0)
                assert r.ok and r.doc["axis"] == d.axis, r
                continue
            r = d.ask(key, payload, timeout_s=10.0)
            assert r.doc is not None, (key, r)  # piezod's JSON, not Zenoh's Timeout
            if r.ok:
                assert isinstance(r.doc, dict) and r.doc.get("ok", True) is True, (key, r)
            else:
                assert r.doc["ok"] is False and isinstance(r.doc["code"], str), (key, r)
                assert r.doc["code"] != "internal", (key, r)
                codes[f"{key}:{r.doc['code']}"] = codes.get(f"{key}:{r.doc['code']}", 0) + 1

    one()
    print(f"\nfuzz refusals by key and code: {codes}")
    estop = d.cmd("estop")
    assert estop["ok"] and estop["state"] == "fault", estop
    d.wait_output(0.0, timeout_s=10.0)
    st = d.status()
    assert d.proc.poll() is None and st["state"] == "fault" and st["fault"]["code"] in ("estop", "loop_died"), st
    assert "query failed" not in d.log_text()  # no handler raised a defect
