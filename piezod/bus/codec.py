"""JSON messages of the protocol (docs/protocol.md): every one carries ``"schema": 1``.

Every incoming message is bounded before it is parsed (``parse_bounded``), in this order, each
step cheap and linear in the payload's length:

1. size: ``len(payload)`` (ZBytes, bytes, bytearray, memoryview) against the key's byte limit,
   before the payload is copied out of Zenoh;
2. UTF-8: the payload is decoded strictly (the protocol's encoding; no UTF-16/32 guessing);
3. structure: one regex pass removes the JSON strings (possessive, so it never backtracks, and an
   unterminated string swallows the rest), then the brackets outside strings give the nesting
   depth (a running sum) and the brackets plus commas an upper bound on the number of values —
   both checked before ``json.loads`` (which recurses once per level) ever runs;
4. parse: ``json.loads`` with hooks that keep integers of more than ``MAX_INT_DIGITS`` digits,
   float literals longer than ``MAX_FLOAT_CHARS`` or not finite (``1e999``), the literals
   ``NaN``/``Infinity``, duplicate keys and oversized objects out of the result (a marker takes
   their place);
5. walk: one iterative pass over the result turns a marker into an error naming its field, and
   checks string lengths (and that they are valid Unicode) and array lengths.

Anything refused raises ``RequestError(code, message, field)``; ``parse_bounded`` raises nothing
else, whatever it is given. The typed decoders of each key are in ``piezod.bus.requests``.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from piezod.bus.keys import SCHEMA

MAX_REQUEST_BYTES = 16 * 1024 * 1024
MAX_DEPTH = 32  # nesting levels of arrays/objects; the deepest real message (a table) has 4
MAX_INT_DIGITS = 20  # an integer literal: 20 digits hold every int64 and uint64
MAX_FLOAT_CHARS = 64  # a float literal, sign and exponent included (repr() needs at most 24)
MAX_STRING_CHARS = 4096
MAX_OBJECT_KEYS = 64
MAX_ARRAY_ITEMS = 4096


class RequestError(Exception):
    """A refused request: code (machine), field (or None), message (human)."""

    def __init__(self, code: str, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.code, self.field, self.message = code, field, message

    def as_dict(self) -> dict:
        return {"schema": SCHEMA, "ok": False, "code": self.code, "field": self.field, "message": self.message}


@dataclass(frozen=True)
class JsonLimits:
    """Bounds of one kind of message. Sizes in bytes, string lengths in characters.

    max_values bounds the parsed result's size (and so its memory: at most ~70 bytes a value); it
    is checked before parsing as brackets + commas + 1 outside strings, an upper bound of the
    number of array items and object members. Arrays reached through a top-level key listed in
    ``free_arrays_under`` (a run's trajectory: its table and levels) are bounded by max_values
    only, not by max_array_items.
    """

    max_bytes: int
    max_depth: int = MAX_DEPTH
    max_values: int = 1024
    max_string_chars: int = MAX_STRING_CHARS
    max_object_keys: int = MAX_OBJECT_KEYS
    max_array_items: int = MAX_ARRAY_ITEMS
    free_arrays_under: tuple[str, ...] = ()


DEFAULT_LIMITS = JsonLimits(max_bytes=MAX_REQUEST_BYTES, max_values=1_000_000, free_arrays_under=("trajectory",))


# -- size -------------------------------------------------------------------------------------

def payload_size(payload: Any) -> int:
    """The length [bytes] of a payload without copying it: None, bytes, bytearray, memoryview or
    a zenoh ZBytes (``len()``). Raises RequestError for anything else."""
    if payload is None:
        return 0
    if isinstance(payload, memoryview):
        return payload.nbytes
    if isinstance(payload, bytes | bytearray) or (hasattr(payload, "to_bytes") and hasattr(payload, "__len__")):
        try:
            return int(len(payload))
        except Exception:  # noqa: BLE001 - a foreign object's len() may raise anything
            pass
    raise RequestError("bad_request", f"a payload of bytes is needed, got {type(payload).__name__}")


def check_size(n_bytes: int, max_bytes: int, what: str = "a request") -> None:
    """Refuse n_bytes above max_bytes (code ``too_large``) or none at all (``bad_request``)."""
    if n_bytes > max_bytes:
        raise RequestError("too_large", f"{n_bytes} bytes exceed the limit of {max_bytes} bytes for {what}")
    if n_bytes <= 0:
        raise RequestError("bad_request", "an empty request; a JSON object with \"schema\": 1 is needed")


def to_bytes(payload: Any, max_bytes: int, what: str = "a request") -> bytes:
    """The payload as bytes, its size checked (``check_size``) before it is copied."""
    check_size(payload_size(payload), max_bytes, what)
    if isinstance(payload, bytes):
        return payload
    try:
        data = bytes(payload) if isinstance(payload, bytearray | memoryview) else payload.to_bytes()
    except Exception as exc:  # noqa: BLE001 - a foreign object's conversion may raise anything
        raise RequestError("bad_request", f"the payload cannot be read: {type(exc).__name__}") from None
    if not isinstance(data, bytes):
        raise RequestError("bad_request", "the payload cannot be read as bytes")
    check_size(len(data), max_bytes, what)  # a payload whose len() said otherwise
    return data


# -- structure before parsing -----------------------------------------------------------------

# a JSON string, or an unterminated one to the end; possessive: each byte is looked at once
_STRING = re.compile(rb'"[^"\\]*+(?:\\.[^"\\]*+)*+(?:"|\\?\Z)', re.DOTALL)
_NOT_BRACKET = bytes(b for b in range(256) if b not in b"[]{}")
_CHUNK = 1 << 20


def structure(data: bytes) -> tuple[int, int]:
    """(nesting depth, an upper bound of the number of values) of a UTF-8 JSON text, in linear
    time and without recursion. Exact for valid JSON; for invalid JSON, exact up to the first
    error (so never below what ``json.loads`` reaches before it fails)."""
    bare = _STRING.sub(b'""', data)
    brackets = bare.translate(None, _NOT_BRACKET)
    values = bare.count(b",") + len(brackets) + 1
    depth = 0
    level = 0
    codes = np.frombuffer(brackets, dtype=np.uint8)
    for start in range(0, codes.size, _CHUNK):
        # '[' 0x5B and '{' 0x7B have bit 1 set, ']' 0x5D and '}' 0x7D do not: +1 opens, −1 closes
        steps = (codes[start:start + _CHUNK] & 2).astype(np.int64) - 1
        run = np.cumsum(steps) + level
        depth = max(depth, int(run.max()))
        level = int(run[-1])
    return depth, values


# -- parsing ----------------------------------------------------------------------------------

class _Refused:
    """Stands in the parsed result for a value the hooks refused; the walk reports it."""

    __slots__ = ("code", "what")

    def __init__(self, code: str, what: str) -> None:
        self.code, self.what = code, what


_NAN_LITERAL = _Refused("bad_field", "NaN and Infinity are not JSON numbers; a finite number is needed")


def _parse_int(text: str) -> int | _Refused:
    digits = len(text) - (text[0] == "-")
    if digits > MAX_INT_DIGITS:
        return _Refused("bad_field", f"an integer of {digits} digits exceeds the limit of {MAX_INT_DIGITS} digits")
    return int(text)


def _parse_float(text: str) -> float | _Refused:
    if len(text) > MAX_FLOAT_CHARS:
        return _Refused("bad_field", f"a number written with {len(text)} characters exceeds the limit of "
                                     f"{MAX_FLOAT_CHARS}")
    value = float(text)
    if not math.isfinite(value):
        return _Refused("bad_field", f"{text[:24]} is beyond the range of a double; a finite number is needed")
    return value


def brief(value: Any, n: int = 40) -> str:
    """A value as JSON text (repr() for what JSON cannot show), cut to n characters."""
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= n else text[:n - 3] + "..."


def _pairs_hook(limits: JsonLimits):
    def hook(pairs: list[tuple[str, Any]]) -> dict | _Refused:
        if len(pairs) > limits.max_object_keys:
            return _Refused("too_large", f"an object of {len(pairs)} members exceeds the limit of "
                                         f"{limits.max_object_keys}")
        out = dict(pairs)
        if len(out) != len(pairs):
            seen: set[str] = set()
            for k, _ in pairs:  # the first key seen twice
                if k in seen:
                    return _Refused("bad_request", f"the key {brief(k)} appears twice")
                seen.add(k)
        for k in out:
            if len(k) > limits.max_string_chars:
                return _Refused("too_large", f"a key of {len(k)} characters exceeds the limit of "
                                             f"{limits.max_string_chars}")
        return out
    return hook


def _child(path: str, key: str) -> str:
    key = key if len(key) <= 64 else key[:61] + "..."
    return f"{path}.{key}" if path else key


_NUMBERS = frozenset({int, float})
_LEAVES = frozenset({int, float, bool, type(None)})  # floats are finite: the hook refused the others


def _walk(doc: Any, limits: JsonLimits) -> None:
    """Report the first refused value, over-long string or array, with its field's path.

    Iterative; numbers are skipped without being visited one by one (a table's rows cost one
    ``set(map(type, row))`` each)."""
    stack: list[tuple[Any, str, bool]] = [(doc, "", False)]
    while stack:
        value, path, free = stack.pop()
        kind = type(value)
        if kind is dict:
            for k, v in value.items():
                if type(v) not in _LEAVES:
                    stack.append((v, _child(path, k), free or (not path and k in limits.free_arrays_under)))
        elif kind is list:
            if not free and len(value) > limits.max_array_items:
                raise RequestError("too_large", f"{path or 'the request'}: an array of {len(value)} items exceeds "
                                                f"the limit of {limits.max_array_items}", path or None)
            if not set(map(type, value)) <= _NUMBERS:
                stack.extend((v, f"{path}[{i}]", free) for i, v in enumerate(value) if type(v) not in _LEAVES)
        elif kind is str:
            if len(value) > limits.max_string_chars:
                raise RequestError("too_large", f"{path or 'the request'}: a string of {len(value)} characters "
                                                f"exceeds the limit of {limits.max_string_chars}", path or None)
            if not value.isascii():
                try:
                    value.encode("utf-8")
                except UnicodeEncodeError:
                    raise RequestError("bad_field", f"{path or 'the request'}: a string with a lone surrogate "
                                                    "(\\ud800-\\udfff) is not valid Unicode", path or None) from None
        elif kind is _Refused:
            raise RequestError(value.code, f"{path or 'the request'}: {value.what}", path or None)


def parse_bounded(payload: Any, limits: JsonLimits = DEFAULT_LIMITS, what: str = "a request") -> Any:
    """Parse one JSON message within limits (the module docstring lists the steps).

    payload: bytes, bytearray, memoryview or a zenoh ZBytes (its ``len()`` is checked before it is
    copied), or None. Returns the parsed value (any JSON type; dicts, lists, str, int, float, bool,
    None). Raises RequestError only.
    """
    data = to_bytes(payload, limits.max_bytes, what)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RequestError("bad_json", f"not UTF-8 JSON: byte {exc.start} is not UTF-8") from None
    depth, values = structure(data)
    if depth > limits.max_depth:
        raise RequestError("too_large", f"nesting depth {depth} exceeds the limit of {limits.max_depth}")
    if values > limits.max_values:
        raise RequestError("too_large", f"about {values} values exceed the limit of {limits.max_values}")
    try:
        doc = json.loads(text, parse_int=_parse_int, parse_float=_parse_float,
                         parse_constant=lambda _: _NAN_LITERAL, object_pairs_hook=_pairs_hook(limits))
    except json.JSONDecodeError as exc:
        raise RequestError("bad_json", f"not JSON: {exc}") from None
    except (ValueError, RecursionError, MemoryError) as exc:  # bounded above; kept as a last guard
        raise RequestError("bad_json", f"not JSON: {type(exc).__name__}") from None
    _walk(doc, limits)
    return doc


def check_schema(doc: Any) -> dict:
    """The parsed message must be an object whose ``schema`` is the integer 1 (not 1.0, not true)."""
    if not isinstance(doc, dict):
        kind = "null" if doc is None else {dict: "object", list: "array", str: "string", bool: "boolean"}.get(
            type(doc), "number")
        raise RequestError("bad_request", f"a JSON object is needed, got {kind}")
    if "schema" not in doc:
        raise RequestError("schema", f"schema: required, the integer {SCHEMA}", "schema")
    v = doc["schema"]
    if type(v) is not int or v != SCHEMA:
        raise RequestError("schema", f"schema {brief(v)} is not supported: the integer {SCHEMA} is needed",
                           "schema")
    return doc


def decode_request(payload: Any, limits: JsonLimits = DEFAULT_LIMITS) -> dict:
    """Parse and check the envelope of a request: bounded JSON (``parse_bounded``), an object, the
    integer schema 1. The typed decoders of ``piezod.bus.requests`` build on it."""
    return check_schema(parse_bounded(payload, limits))


def _clean(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if hasattr(obj, "item"):  # numpy scalars
        return _clean(obj.item())
    return obj


def encode(doc: dict) -> bytes:
    """JSON with the schema version; non-finite numbers become null."""
    return json.dumps(_clean({"schema": SCHEMA, **doc}), separators=(",", ":")).encode()
