"""Zenoh keys of an axis (docs/protocol.md): lowercase slash paths under piezod/<axis>/."""

from __future__ import annotations

SCHEMA = 1
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def key(axis: str, leaf: str) -> str:
    return f"piezod/{axis}/{leaf}"


STATUS, ALIVE, RUN, CMD, SETPOINT, TELEMETRY, EVENTS, RUNS, PROFILE, CALIBRATE = (
    "status", "alive", "run", "cmd", "setpoint", "telemetry", "events", "runs", "profile", "calibrate")
TELEMETRY_ARROW = "telemetry/arrow"  # the same batches as Arrow IPC, published only while subscribed to
ARROW_MEDIA_TYPE = "application/vnd.apache.arrow.stream"
