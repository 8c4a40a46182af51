"""The request decoders: bounded before parsing, strictly typed, and RequestError for anything else.

Hypothesis (derandomized, tests/conftest.py) throws arbitrary bytes and arbitrary JSON — deep
nesting, huge integers, NaN/Infinity, long strings, bools, nulls — at every decoder; each answer
must be a value of the right type or a RequestError with a known code and a message. The
targeted tests reproduce the fault-injection findings one by one.
"""

import json
import math

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from piezod.bus import codec, requests
from piezod.bus.codec import RequestError, decode_request, structure
from piezod.bus.requests import (
    COMMANDS,
    CalibrateRequest,
    RunRequest,
    check_size,
    decode_calibrate,
    decode_cmd,
    decode_profile,
    decode_run,
    decode_setpoint,
)

CODES = {"bad_json", "bad_request", "schema", "too_large", "bad_field", "unknown_command"}
NOW = 1_800_000_000.0  # a fixed "now" [unix s] for start_at


def _run(payload):
    return decode_run(payload, now_unix_s=NOW)


DECODERS = {"cmd": decode_cmd, "run": _run, "setpoint": decode_setpoint, "profile": decode_profile,
            "calibrate": decode_calibrate}


def answer(decoder, payload):
    """The decoder's value, or its RequestError; anything else fails the test."""
    try:
        return DECODERS[decoder](payload)
    except RequestError as exc:
        assert exc.code in CODES, exc.code
        assert isinstance(exc.message, str) and exc.message
        assert exc.field is None or isinstance(exc.field, str)
        return exc


def assert_typed(decoder, value):
    if isinstance(value, RequestError):
        return
    if decoder == "cmd":
        assert value in COMMANDS
    elif decoder == "run":
        assert type(value) is RunRequest and type(value.trajectory) is dict
        assert value.start_at is None or (type(value.start_at) is float and math.isfinite(value.start_at))
    elif decoder == "calibrate":
        assert type(value) is CalibrateRequest
        assert value.range_v is None or (value.range_v[0] < value.range_v[1] and all(map(math.isfinite, value.range_v)))
        assert 1 <= value.cycles <= 100 and 50 <= value.points <= 100_000 and 0 <= value.seed <= 2**31
        assert math.isfinite(value.rate_hz) and value.rate_hz > 0
    elif decoder == "profile":
        op, name = value
        assert op in ("list", "show", "use")
        if op == "list":
            assert name is None
        else:  # a store name, never a path
            assert type(name) is str and 1 <= len(name) <= 128 and "/" not in name and not name.startswith(".")
    else:
        assert type(value) is float and math.isfinite(value)


# -- strategies ---------------------------------------------------------------------------------

TRICKY = "[]{}\",:\\ \u00e9\u2603\n"
leaves = (st.none() | st.booleans()
          | st.integers(min_value=-10**450, max_value=10**450)
          | st.floats(allow_nan=True, allow_infinity=True)  # json.dumps writes NaN and Infinity
          | st.text(alphabet=st.sampled_from(TRICKY) | st.characters(), max_size=40)
          | st.sampled_from(list(COMMANDS)))
json_values = st.recursive(
    leaves,
    lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(TRICKY + "ab", max_size=8), inner,
                                                                max_size=6),
    max_leaves=30)


@st.composite
def deep_texts(draw):
    """JSON text nested up to 3000 deep, balanced or not, arrays and objects mixed."""
    n = draw(st.integers(0, 3000))
    opens = draw(st.lists(st.sampled_from(["[", '{"a":']), min_size=n, max_size=n))
    closes = "".join("]" if o == "[" else "}" for o in reversed(opens))
    if draw(st.booleans()):
        closes = closes[:draw(st.integers(0, len(closes)))]
    return "".join(opens) + draw(st.sampled_from(["1", "[]", '"x"', "NaN", "1e999", "9" * 400])) + closes


@st.composite
def envelopes(draw):
    """A request of the key's shape, each field drawn from arbitrary JSON."""
    key = draw(st.sampled_from(sorted(DECODERS)))
    doc = {}
    if draw(st.integers(0, 3)):
        doc["schema"] = 1 if draw(st.booleans()) else draw(json_values)
    fields = {"cmd": ["command"], "run": ["trajectory", "start_at"], "setpoint": ["position_nm"],
              "profile": ["op", "name"], "calibrate": ["range_v", "cycles", "points", "rate_hz", "seed"]}[key]
    for f in fields + ["extra"]:
        if draw(st.booleans()):
            doc[f] = draw(json_values)
    if key == "run" and "start_at" in doc and draw(st.booleans()):
        doc["start_at"] = NOW + draw(st.floats(-120, 7200))
    if key == "run" and draw(st.booleans()):
        doc["trajectory"] = draw(st.dictionaries(st.text(max_size=8), json_values, max_size=5))
    return key, json.dumps(doc).encode()


# -- any bytes, any JSON: RequestError or a typed value -----------------------------------------

@settings(max_examples=300)
@given(decoder=st.sampled_from(sorted(DECODERS)), payload=st.binary(max_size=300))
def test_arbitrary_bytes(decoder, payload):
    assert_typed(decoder, answer(decoder, payload))


@settings(max_examples=300)
@given(decoder=st.sampled_from(sorted(DECODERS)), value=json_values)
def test_arbitrary_json(decoder, value):
    assert_typed(decoder, answer(decoder, json.dumps(value).encode()))


@settings(max_examples=300)
@given(case=envelopes())
def test_arbitrary_fields_in_the_right_envelope(case):
    key, payload = case
    assert_typed(key, answer(key, payload))


@given(decoder=st.sampled_from(sorted(DECODERS)), text=deep_texts(), where=st.sampled_from(["top", "field"]))
def test_deep_nesting_is_refused_whatever_its_shape(decoder, text, where):
    field = {"cmd": "command", "run": "trajectory", "setpoint": "position_nm", "profile": "name",
             "calibrate": "range_v"}[decoder]
    payload = text if where == "top" else f'{{"schema": 1, "{field}": {text}}}'
    got = answer(decoder, payload.encode())
    assert_typed(decoder, got)
    depth = text.count("[") + text.count("{")
    if depth > codec.MAX_DEPTH + 1:
        assert isinstance(got, RequestError) and got.code in ("too_large", "bad_json")


@given(value=json_values)
def test_the_prescan_measures_the_depth_json_loads_sees(value):
    def depth(v):
        if isinstance(v, dict):
            return 1 + max(map(depth, v.values()), default=0)
        if isinstance(v, list):
            return 1 + max(map(depth, v), default=0)
        return 0

    text = json.dumps(value, ensure_ascii=False).encode()
    n_values, n_depth = _count(value), depth(value)
    got_depth, got_values = structure(text)
    assert got_depth == n_depth
    assert got_values >= n_values


def _count(v):
    if isinstance(v, dict):
        return len(v) + sum(map(_count, v.values()))
    if isinstance(v, list):
        return len(v) + sum(map(_count, v))
    return 0


@given(payload=st.binary(max_size=200) | json_values.map(lambda v: json.dumps(v).encode()))
def test_decode_request_raises_only_request_error(payload):
    try:
        doc = decode_request(payload)
    except RequestError as exc:
        assert exc.code in CODES
    else:
        assert type(doc) is dict and doc["schema"] == 1 and type(doc["schema"]) is int


# -- the findings, one by one ---------------------------------------------------------------------

def nested(n: int) -> bytes:
    return b"[" * n + b"]" * n


@pytest.mark.parametrize(("decoder", "field"), [("cmd", "command"), ("run", "trajectory"),
                                                ("setpoint", "position_nm")])
def test_a_2kb_payload_nested_1000_deep_is_refused_before_json_loads(decoder, field, monkeypatch):
    payload = b'{"schema":1,"' + field.encode() + b'":' + nested(1000) + b"}"
    assert len(payload) < 2100

    def no_parse(*a, **k):
        raise AssertionError("json.loads reached")

    monkeypatch.setattr(codec.json, "loads", no_parse)
    with pytest.raises(RequestError) as err:
        DECODERS[decoder](payload)
    assert err.value.code == "too_large" and "nesting depth 1001 exceeds the limit of 32" in err.value.message


def test_the_generic_envelope_is_bounded_too():
    with pytest.raises(RequestError) as err:
        decode_request(b'{"schema":1,"trajectory":' + nested(1000) + b"}")
    assert err.value.code == "too_large"


def test_brackets_inside_strings_do_not_count():
    text = json.dumps({"schema": 1, "command": "[" * 1000 + '\\"{' * 100})
    with pytest.raises(RequestError) as err:
        decode_cmd(text.encode())
    assert err.value.code == "unknown_command"  # parsed: the brackets were in a string
    # depth 3; values bounded by 2 commas + 6 brackets + 1
    assert structure(b'["[[[\\"[[", {"a": [1, 2]}]') == (3, 9)


@pytest.mark.parametrize(("payload", "field"), [
    ({"schema": 1, "trajectory": {"kind": "sine", "amplitude_nm": 10**400}}, "trajectory.amplitude_nm"),
    ({"schema": 1, "trajectory": {"kind": "sine"}, "start_at": 10**400}, "start_at"),
    ({"schema": 1, "trajectory": {"kind": "table", "points": [[0, 0], [1, -10**400]]}}, "trajectory.points[1][1]"),
])
def test_a_400_digit_integer_is_refused_naming_its_field(payload, field):
    with pytest.raises(RequestError) as err:
        _run(json.dumps(payload).encode())
    assert err.value.code == "bad_field" and err.value.field == field
    assert "401 digits exceeds the limit of 20 digits" in err.value.message


def test_a_400_digit_setpoint_is_refused():
    with pytest.raises(RequestError) as err:
        decode_setpoint(json.dumps({"schema": 1, "position_nm": 10**400}).encode())
    assert err.value.field == "position_nm" and "20 digits" in err.value.message


@pytest.mark.parametrize("literal", [b"NaN", b"Infinity", b"-Infinity", b"1e999", b"-1e400"])
def test_non_finite_numbers_are_refused(literal):
    with pytest.raises(RequestError) as err:
        decode_setpoint(b'{"schema":1,"position_nm":' + literal + b"}")
    assert err.value.code == "bad_field" and err.value.field == "position_nm"


def test_a_float_literal_of_many_digits_is_refused():
    with pytest.raises(RequestError) as err:
        decode_setpoint(b'{"schema":1,"position_nm":1.' + b"0" * 100 + b"}")
    assert "limit of 64" in err.value.message


@pytest.mark.parametrize("value", ["50", True, False, None, [50], {"v": "50"}, {"x": True}, {"y": [1]}])
def test_a_setpoint_must_be_a_json_number(value):
    with pytest.raises(RequestError) as err:
        decode_setpoint(json.dumps({"schema": 1, "position_nm": value}).encode())
    assert err.value.code == "bad_field" and err.value.field.startswith("position_nm")
    assert "a number" in err.value.message


def test_a_stage_setpoint_names_its_axes():
    assert decode_setpoint(b'{"schema": 1, "position_nm": {"x": 12, "y": -3.5}}') == {"x": 12.0, "y": -3.5}
    for bad, needle in (({}, "1 to 8 axes"), ({f"a{i}": 1 for i in range(9)}, "1 to 8 axes"),
                        ({"X": 1}, "not an axis name"), ({"../x": 1}, "not an axis name"), ({"": 1}, "not an axis")):
        with pytest.raises(RequestError) as err:
            decode_setpoint(json.dumps({"schema": 1, "position_nm": bad}).encode())
        assert err.value.code == "bad_field" and needle in err.value.message, (bad, err.value.message)


@pytest.mark.parametrize("schema", [True, 1.0, "1", 2, None, [1]])
def test_schema_must_be_the_integer_1(schema):
    for decoder, doc in (("cmd", {"command": "stop"}), ("setpoint", {"position_nm": 1.0}),
                         ("run", {"trajectory": {"kind": "square"}})):
        with pytest.raises(RequestError) as err:
            DECODERS[decoder](json.dumps({"schema": schema, **doc}).encode())
        assert err.value.code == "schema" and err.value.field == "schema"


def test_good_requests_decode_to_typed_values():
    assert decode_cmd(b'{"schema": 1, "command": "estop"}') == "estop"
    assert decode_setpoint(b'{"schema": 1, "position_nm": 12}') == 12.0
    assert type(decode_setpoint(b'{"schema": 1, "position_nm": 12}')) is float
    req = _run(json.dumps({"schema": 1, "trajectory": {"kind": "square"}, "start_at": NOW + 1}).encode())
    assert req == RunRequest(trajectory={"kind": "square"}, start_at=NOW + 1)
    assert _run(b'{"schema": 1, "trajectory": {"kind": "square"}, "start_at": null}').start_at is None
    assert decode_cmd(bytearray(b'{"schema": 1, "command": "stop"}')) == "stop"
    assert decode_cmd(memoryview(b'{"schema": 1, "command": "stop"}')) == "stop"
    assert decode_cmd(zenoh.ZBytes(b'{"schema": 1, "command": "stop"}')) == "stop"  # as a query hands it over


@pytest.mark.parametrize(("payload", "code", "field"), [
    (b'{"schema": 1, "command": "selfdestruct"}', "unknown_command", "command"),
    (b'{"schema": 1, "command": 3}', "bad_field", "command"),
    (b'{"schema": 1}', "bad_field", "command"),
    (b'{"schema": 1, "command": "stop", "force": true}', "bad_field", "force"),
    (b'{"schema": 1, "command": "stop", "command": "estop"}', "bad_request", None),
    (b'{"schema": 1, "command": "\\ud800"}', "bad_field", "command"),
    (b'\xef\xbb\xbf{"schema": 1, "command": "stop"}', "bad_json", None),  # a BOM: not UTF-8 JSON
    (b'\xff\xfe{\x00}\x00', "bad_json", None),  # UTF-16: refused, not guessed
    (b"[1, 2]", "bad_request", None),
    (None, "bad_request", None),
    (b"", "bad_request", None),
    ("a str", "bad_request", None),
])
def test_bad_commands_name_the_field(payload, code, field):
    with pytest.raises(RequestError) as err:
        decode_cmd(payload)
    assert (err.value.code, err.value.field) == (code, field)


def test_a_string_longer_than_the_limit_is_refused():
    with pytest.raises(RequestError) as err:
        _run(json.dumps({"schema": 1, "trajectory": {"kind": "x" * 5000}}).encode())
    assert err.value.code == "too_large" and err.value.field == "trajectory.kind" and "4096" in err.value.message


def test_objects_and_arrays_are_bounded_but_a_trajectory_table_is_not():
    many = {f"k{i}": 1 for i in range(100)}
    with pytest.raises(RequestError) as err:
        _run(json.dumps({"schema": 1, "trajectory": {"kind": "square", "extra": many}}).encode())
    assert err.value.code == "too_large" and err.value.field == "trajectory.extra"
    with pytest.raises(RequestError) as err:
        decode_cmd(json.dumps({"schema": 1, "command": [0] * 5000}).encode())
    assert err.value.code == "too_large"
    points = [[i * 1e-4, 0.0] for i in range(200_001)]  # over the table limit: trajectory validation's call
    req = _run(json.dumps({"schema": 1, "trajectory": {"kind": "table", "points": points}}).encode())
    assert len(req.trajectory["points"]) == 200_001


def test_the_value_count_is_bounded_before_parsing(monkeypatch):
    monkeypatch.setattr(requests, "MAX_RUN_VALUES", 1000)
    points = [[0, 0]] * 400
    with pytest.raises(RequestError) as err:
        _run(json.dumps({"schema": 1, "trajectory": {"kind": "table", "points": points}}).encode())
    assert err.value.code == "too_large" and "values exceed the limit of 1000" in err.value.message


class HugeZBytes:
    """A ZBytes stand-in: its len() says 1.05 GiB; reading it is a test failure."""

    def __len__(self):
        return int(1.05 * 2**30)

    def to_bytes(self):
        raise AssertionError("the payload was copied before its size was checked")


@pytest.mark.parametrize("decoder", sorted(DECODERS))
def test_a_1_gib_payload_is_refused_by_its_length_without_a_copy(decoder):
    with pytest.raises(RequestError) as err:
        DECODERS[decoder](HugeZBytes())
    assert err.value.code == "too_large" and "1127428915 bytes exceed" in err.value.message


def test_size_limits_per_key():
    check_size("cmd", 4096)
    check_size("setpoint", 4096)
    check_size("run", 16 * 2**20)
    for key, n in (("cmd", 4097), ("setpoint", 4097), ("run", 16 * 2**20 + 1)):
        with pytest.raises(RequestError) as err:
            check_size(key, n)
        assert err.value.code == "too_large"
    with pytest.raises(RequestError):
        check_size("cmd", 0)
    padded = b'{"schema": 1, "command": "stop"' + b" " * 5000 + b"}"
    with pytest.raises(RequestError) as err:
        decode_cmd(padded)
    assert err.value.code == "too_large"


def test_the_run_limit_is_a_module_constant(monkeypatch):
    payload = json.dumps({"schema": 1, "trajectory": {"kind": "table", "points": [[0, 0]] * 200}}).encode()
    assert _run(payload)
    monkeypatch.setattr(requests, "MAX_RUN_BYTES", 1000)
    with pytest.raises(RequestError) as err:
        _run(payload)
    assert err.value.code == "too_large" and "limit of 1000 bytes" in err.value.message


@pytest.mark.parametrize(("offset_s", "ok"), [(-60.0, True), (-60.5, False), (0.0, True), (3600.0, True),
                                              (3600.5, False), (-NOW, False), (NOW * 999, False)])
def test_start_at_lies_within_a_window_of_now(offset_s, ok):
    payload = json.dumps({"schema": 1, "trajectory": {"kind": "square"}, "start_at": NOW + offset_s}).encode()
    if ok:
        assert _run(payload).start_at == NOW + offset_s
    else:
        with pytest.raises(RequestError) as err:
            _run(payload)
        assert err.value.field == "start_at" and "60 s ago to 3600 s ahead" in err.value.message


@pytest.mark.parametrize("start_at", [True, "1800000000", [NOW]])
def test_start_at_is_a_number(start_at):
    with pytest.raises(RequestError) as err:
        _run(json.dumps({"schema": 1, "trajectory": {"kind": "square"}, "start_at": start_at}).encode())
    assert err.value.field == "start_at"


@pytest.mark.parametrize("trajectory", ["square", [1], None, 5])
def test_the_trajectory_is_an_object(trajectory):
    with pytest.raises(RequestError) as err:
        _run(json.dumps({"schema": 1, "trajectory": trajectory}).encode())
    assert err.value.code == "bad_field" and err.value.field == "trajectory"


@pytest.mark.parametrize(("doc", "want"), [
    ({"schema": 1, "op": "list"}, ("list", None)),
    ({"schema": 1, "op": "show", "name": "20261214T080102-001-stage"}, ("show", "20261214T080102-001-stage")),
    ({"schema": 1, "op": "use", "name": "a"}, ("use", "a")),
])
def test_profile_requests(doc, want):
    assert decode_profile(json.dumps(doc).encode()) == want


@pytest.mark.parametrize(("doc", "field"), [
    ({"schema": 1, "op": "use"}, "name"), ({"schema": 1, "op": "use", "name": "../x"}, "name"),
    ({"schema": 1, "op": "use", "name": ".hidden"}, "name"), ({"schema": 1, "op": "use", "name": "a" * 129}, "name"),
    ({"schema": 1, "op": "use", "name": "a/b"}, "name"), ({"schema": 1, "op": "show", "name": 7}, "name"),
    ({"schema": 1, "op": "list", "name": "a"}, "name"), ({"schema": 1, "op": "delete", "name": "a"}, "op"),
    ({"schema": 1}, "op"), ({"schema": 1, "op": "use", "name": "a", "path": "/etc"}, "path"),
])
def test_bad_profile_requests_name_the_field(doc, field):
    with pytest.raises(RequestError) as exc:
        decode_profile(json.dumps(doc).encode())
    assert exc.value.code == "bad_field" and exc.value.field == field
