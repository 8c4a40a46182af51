"""JSON messages of the protocol (docs/protocol.md): every one carries ``"schema": 1``."""

from __future__ import annotations

import json
import math
from typing import Any

from piezod.bus.keys import SCHEMA

MAX_REQUEST_BYTES = 16 * 1024 * 1024


class RequestError(Exception):
    """A refused request: code (machine), field (or None), message (human)."""

    def __init__(self, code: str, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.code, self.field, self.message = code, field, message

    def as_dict(self) -> dict:
        return {"schema": SCHEMA, "ok": False, "code": self.code, "field": self.field, "message": self.message}


def decode_request(payload: bytes | None) -> dict:
    """Parse and check the envelope of a request: JSON object, right schema version."""
    if payload is None or len(payload) == 0:
        raise RequestError("bad_request", "an empty request; a JSON object with \"schema\": 1 is needed")
    if len(payload) > MAX_REQUEST_BYTES:
        raise RequestError("too_large", f"{len(payload)} bytes exceed the limit of {MAX_REQUEST_BYTES}")
    try:
        doc = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RequestError("bad_json", f"not JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise RequestError("bad_request", f"a JSON object is needed, got {type(doc).__name__}")
    if doc.get("schema") != SCHEMA:
        raise RequestError("schema", f"schema {doc.get('schema')!r} is not supported (this daemon speaks {SCHEMA})",
                           "schema")
    return doc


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
