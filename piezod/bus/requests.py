"""Typed decoders of the requests the daemon takes: ``cmd``, ``run`` (queries) and ``setpoint``
(puts). docs/protocol.md is the contract; ``piezod.bus.codec`` does the bounded parsing.

Each decoder takes the payload as Zenoh hands it over — a ``zenoh.ZBytes`` — or as bytes,
bytearray or memoryview, or None (an empty query), checks its length first (``len()``, no copy),
then the nesting depth and the number of values, then parses, and returns a typed value or raises
``RequestError(code, message, field)`` — nothing else, whatever the bytes. A server that wants to
refuse an oversized payload before touching it calls ``check_size(key, len(payload))``.

Limits (module constants, read at each call, so a deployment or a test may change them):

======================= ============== ===================================================
``MAX_CMD_BYTES``        4 KiB          a cmd query (a real one is ~40 bytes)
``MAX_SETPOINT_BYTES``   4 KiB          a setpoint put (~40 bytes)
``MAX_RUN_BYTES``        16 MiB         a run query (a 100 000-point table is ~3.6 MB)
``MAX_RUN_VALUES``       1 000 000      values in a run query (a 100 000-point table: 300 001)
``codec.MAX_DEPTH``      32             nesting levels (a table needs 4)
``codec.MAX_INT_DIGITS`` 20             digits of an integer literal
``codec.MAX_FLOAT_CHARS`` 64            characters of a float literal; it must be finite
``MAX_STRING_CHARS``     4096           characters of any string (command, kind, keys)
``MAX_OBJECT_KEYS``      64             members of any object
``MAX_ARRAY_ITEMS``      4096           items of any array, except inside a run's trajectory
                                        (tables, levels), bounded by MAX_RUN_VALUES and by
                                        trajectory validation (100 000 points)
``START_AT_PAST_S``      60 s           a run's start_at may lie this far in the past ...
``START_AT_AHEAD_S``     3600 s         ... and this far in the future of the daemon's clock
======================= ============== ===================================================

Types are strict: a number is a JSON number (not ``true``, not ``"50"``), ``schema`` is the
integer 1 (not ``true``, not ``1.0``), a field a request does not have is refused, a key may not
appear twice. A refusal's ``code`` is one of docs/protocol.md's: ``too_large`` (size, depth,
value count, string/array/object length), ``bad_json`` (not UTF-8 JSON), ``bad_request`` (not an
object, empty, a duplicate key), ``schema``, ``bad_field`` (a field's type or value; a number
beyond the limits), ``unknown_command``; ``field`` names the field when there is one.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass
from typing import Any

from piezod.bus import keys
from piezod.bus.codec import (
    MAX_ARRAY_ITEMS,
    MAX_OBJECT_KEYS,
    MAX_STRING_CHARS,
    JsonLimits,
    RequestError,
    brief,
    check_schema,
    parse_bounded,
)
from piezod.bus.codec import check_size as _check_bytes

MAX_CMD_BYTES = 4 * 1024
MAX_SETPOINT_BYTES = 4 * 1024
MAX_RUN_BYTES = 16 * 1024 * 1024
MAX_RUN_VALUES = 1_000_000
START_AT_PAST_S = 60.0
START_AT_AHEAD_S = 3600.0
COMMANDS = ("stop", "hold", "estop", "reset", "stream")
PROFILE_OPS = ("list", "show", "use")
MAX_PROFILE_BYTES = 4 * 1024

__all__ = ["COMMANDS", "MAX_CMD_BYTES", "MAX_RUN_BYTES", "MAX_RUN_VALUES", "MAX_SETPOINT_BYTES", "START_AT_AHEAD_S",
           "START_AT_PAST_S", "RequestError", "RunRequest", "check_size", "decode_cmd", "decode_run",
           "decode_setpoint", "decode_profile", "decode_calibrate", "CalibrateRequest", "max_bytes"]


@dataclass(frozen=True)
class RunRequest:
    """A decoded run request. trajectory: the raw spec object, only envelope-checked (bounded, an
    object) — ``piezod.control.trajectory.from_spec`` and ``validate`` do the rest, after the
    daemon's busy check. start_at: unix time [s] (finite, within the window of the daemon's clock
    at decoding) or None (start on the next tick)."""

    trajectory: dict
    start_at: float | None = None


def max_bytes(key: str) -> int:
    """The byte limit of a key's messages: ``cmd``, ``run`` or ``setpoint``."""
    limits = {keys.CMD: MAX_CMD_BYTES, keys.RUN: MAX_RUN_BYTES, keys.SETPOINT: MAX_SETPOINT_BYTES,
              keys.PROFILE: MAX_PROFILE_BYTES, keys.CALIBRATE: MAX_PROFILE_BYTES}
    if key not in limits:
        raise RequestError("bad_request", f"no request is taken on {key!r}")
    return limits[key]


def check_size(key: str, n_bytes: int) -> None:
    """Refuse a payload of n_bytes [bytes] on key (``cmd``, ``run``, ``setpoint``) before it is
    copied or parsed: ``too_large`` above ``max_bytes(key)``, ``bad_request`` when empty."""
    _check_bytes(n_bytes, max_bytes(key), f"a {key} request")


def _limits(key: str) -> JsonLimits:
    if key == keys.RUN:
        return JsonLimits(max_bytes=MAX_RUN_BYTES, max_values=MAX_RUN_VALUES, max_string_chars=MAX_STRING_CHARS,
                          max_object_keys=MAX_OBJECT_KEYS, max_array_items=MAX_ARRAY_ITEMS,
                          free_arrays_under=("trajectory",))
    size = max_bytes(key)
    return JsonLimits(max_bytes=size, max_values=size, max_string_chars=MAX_STRING_CHARS,
                      max_object_keys=MAX_OBJECT_KEYS, max_array_items=MAX_ARRAY_ITEMS)


def _envelope(key: str, payload: Any, fields: tuple[str, ...], required: tuple[str, ...]) -> dict:
    doc = check_schema(parse_bounded(payload, _limits(key), f"a {key} request"))
    for name in doc:
        if name not in fields:
            raise RequestError("bad_field", f"{brief(name)} is not a field of a {key} request; fields: "
                                            f"{', '.join(fields)}", name)
    for name in required:
        if name not in doc:
            raise RequestError("bad_field", f"{name}: required", name)
    return doc


def _number(name: str, v: Any) -> float:
    """A finite JSON number (int or float, never bool or a string) as float."""
    if type(v) not in (int, float):
        raise RequestError("bad_field", f"{name}: a number is needed, got {_kind(v)} {brief(v)}", name)
    x = float(v)  # ints are at most MAX_INT_DIGITS digits: no overflow
    if not math.isfinite(x):
        raise RequestError("bad_field", f"{name}: a finite number is needed", name)
    return x


def _kind(v: Any) -> str:
    return {bool: "a boolean", str: "a string", list: "an array", dict: "an object", type(None): "null",
            int: "an integer", float: "a number"}.get(type(v), type(v).__name__)


def decode_cmd(payload: Any) -> str:
    """``{"schema": 1, "command": NAME}`` → NAME, one of ``COMMANDS``.

    payload: zenoh.ZBytes, bytes, bytearray, memoryview or None; at most ``MAX_CMD_BYTES``.
    Raises RequestError: ``unknown_command`` (field ``command``) for a string that is not a
    command, the envelope codes otherwise.
    """
    doc = _envelope(keys.CMD, payload, ("schema", "command"), ("command",))
    name = doc["command"]
    if type(name) is not str:
        raise RequestError("bad_field", f"command: a string ({', '.join(COMMANDS)}) is needed, got {_kind(name)}",
                           "command")
    if name not in COMMANDS:
        raise RequestError("unknown_command", f"unknown command {brief(name)}; known: {', '.join(COMMANDS)}",
                           "command")
    return name


@dataclass(frozen=True)
class CalibrateRequest:
    """A decoded calibrate request (docs/protocol.md): range_v [V] (None: the axis's), cycles,
    points per full-range sweep, rate_hz [Hz] (each sample held 1/rate_hz), seed (the swarm's)."""

    range_v: tuple[float, float] | None = None
    cycles: int = 2
    points: int = 1000
    rate_hz: float = 1000.0
    seed: int = 0


def _int(name: str, v: Any, lo: int, hi: int) -> int:
    if type(v) is not int or not lo <= v <= hi:
        raise RequestError("bad_field", f"{name}: an integer in [{lo}, {hi}] is needed, got {_kind(v)} {brief(v)}",
                           name)
    return v


def decode_calibrate(payload: Any) -> CalibrateRequest:
    """``{"schema": 1, "range_v": [LO, HI], "cycles": N, "points": P, "rate_hz": R, "seed": S}``, every
    field but schema optional → CalibrateRequest. range_v: two finite numbers LO < HI; cycles 1–100;
    points 50–100000; rate_hz finite > 0 (the daemon checks it against its loop rate); seed
    0–2**31. At most ``MAX_PROFILE_BYTES``. Raises RequestError (``bad_field`` naming the field)."""
    doc = _envelope(keys.CALIBRATE, payload, ("schema", "range_v", "cycles", "points", "rate_hz", "seed"), ())
    rng = doc.get("range_v")
    if rng is not None:
        if type(rng) is not list or len(rng) != 2:
            raise RequestError("bad_field", f"range_v: [LO, HI] in volts is needed, got {_kind(rng)} {brief(rng)}",
                               "range_v")
        lo, hi = _number("range_v", rng[0]), _number("range_v", rng[1])
        if not lo < hi:
            raise RequestError("bad_field", f"range_v: needs LO < HI, got [{lo:g}, {hi:g}]", "range_v")
        rng = (lo, hi)
    rate = _number("rate_hz", doc["rate_hz"]) if "rate_hz" in doc else 1000.0
    if not rate > 0:
        raise RequestError("bad_field", f"rate_hz: needs rate_hz > 0, got {rate:g}", "rate_hz")
    return CalibrateRequest(range_v=rng, cycles=_int("cycles", doc.get("cycles", 2), 1, 100),
                            points=_int("points", doc.get("points", 1000), 50, 100_000), rate_hz=rate,
                            seed=_int("seed", doc.get("seed", 0), 0, 2**31))


def decode_profile(payload: Any) -> tuple[str, str | None]:
    """``{"schema": 1, "op": "list"}`` or ``{"schema": 1, "op": "show" | "use", "name": NAME}`` →
    (op, name). NAME: a store name, 1–128 characters of A–Z a–z 0–9 . _ - starting with a letter or
    digit (never a path). At most ``MAX_PROFILE_BYTES``. Raises RequestError."""
    from piezod.model.store import NAME_RE

    doc = _envelope(keys.PROFILE, payload, ("schema", "op", "name"), ("op",))
    op = doc["op"]
    if type(op) is not str or op not in PROFILE_OPS:
        raise RequestError("bad_field", f"op: one of {', '.join(PROFILE_OPS)} is needed, got {_kind(op)} {brief(op)}",
                           "op")
    name = doc.get("name")
    if op == "list":
        if name is not None:
            raise RequestError("bad_field", "name: not a field of a list request", "name")
        return op, None
    if type(name) is not str or not NAME_RE.fullmatch(name):
        raise RequestError("bad_field", f"name: a store name (1-128 characters of A-Z a-z 0-9 . _ -, starting with a "
                           f"letter or digit) is needed, got {_kind(name)} {brief(name)}", "name")
    return op, name


def decode_run(payload: Any, now_unix_s: float | None = None) -> RunRequest:
    """``{"schema": 1, "trajectory": SPEC, "start_at": UNIX_S | null}`` → RunRequest.

    payload: zenoh.ZBytes, bytes, bytearray, memoryview or None; at most ``MAX_RUN_BYTES``.
    SPEC must be a JSON object (bounded like the rest; not yet built or validated). start_at,
    optional: a finite unix time [s] within [now − START_AT_PAST_S, now + START_AT_AHEAD_S],
    now = now_unix_s or ``time.time()``: the lower bound catches an unset or relative time while
    allowing some clock skew between hosts (a start in the past starts on the next tick), the upper
    one a time in milliseconds and a run that would hold the axis for more than an hour before it
    starts. Raises RequestError.
    """
    doc = _envelope(keys.RUN, payload, ("schema", "trajectory", "start_at"), ("trajectory",))
    spec = doc["trajectory"]
    if not isinstance(spec, dict):
        raise RequestError("bad_field", f"trajectory: an object with a kind is needed, got {_kind(spec)}",
                           "trajectory")
    start_at = doc.get("start_at")
    if start_at is not None:
        start_at = _number("start_at", start_at)
        now = time.time() if now_unix_s is None else now_unix_s
        if not now - START_AT_PAST_S <= start_at <= now + START_AT_AHEAD_S:
            ahead = start_at - now
            raise RequestError("bad_field", f"start_at: {start_at:.15g} is {ahead:+.6g} s from now; a unix time [s] "
                                            f"from {START_AT_PAST_S:g} s ago to {START_AT_AHEAD_S:g} s ahead is "
                                            "needed", "start_at")
    return RunRequest(trajectory=spec, start_at=start_at)


def decode_setpoint(payload: Any) -> float | dict[str, float]:
    """``{"schema": 1, "position_nm": Y}`` → Y [nm], a finite float; or, on a stage,
    ``{"schema": 1, "position_nm": {"x": X, "y": Y}}`` → {axis: position [nm]} (1–8 axes named
    like the config's axes; the daemon checks the names and each range).

    payload: zenoh.ZBytes, bytes, bytearray, memoryview or None; at most ``MAX_SETPOINT_BYTES``.
    Raises RequestError.
    """
    doc = _envelope(keys.SETPOINT, payload, ("schema", "position_nm"), ("position_nm",))
    v = doc["position_nm"]
    if not isinstance(v, dict):
        return _number("position_nm", v)
    if not 1 <= len(v) <= 8:
        raise RequestError("bad_field", f"position_nm: 1 to 8 axes, got {len(v)}", "position_nm")
    out = {}
    for name, x in v.items():
        if re.fullmatch(r"[a-z0-9][a-z0-9_-]{0,31}", name) is None:
            raise RequestError("bad_field", f"position_nm: {brief(name)} is not an axis name", "position_nm")
        out[name] = _number(f"position_nm.{name}", x)
    return out
