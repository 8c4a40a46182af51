"""The daemon's side of the Zenoh API (docs/protocol.md).

The server depends on two narrow interfaces, not on the daemon: a ``Control`` (what the
queries ask of the daemon) and a ``SampleSource`` (the loop's sample ring, for telemetry).
Queries are drained by threads of the daemon's process — never worked on inside a Zenoh
callback — and every handler is wrapped: whatever a peer sends is answered (or, for a
subscriber, reported in a rate-limited warning) and the thread goes on.

* ``cmd``: a dispatcher thread decodes each query; ``estop`` is executed there at once, behind
  nothing; the other commands go to one worker thread in order.
* ``run``: its own thread (validation of a long trajectory does not hold up ``cmd``).
* ``setpoint``: a ring channel of depth one — a flood coalesces to the newest sample, so a
  stream never applies stale setpoints after the client stops.
* ``telemetry``: every sample once, in batches (piezod/bus/telemetry.py); the same batches as Arrow
  IPC on ``telemetry/arrow``, encoded and put only while something subscribes to that key.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from typing import Protocol

import numpy as np
import zenoh

from piezod.bus import keys, telemetry
from piezod.bus.codec import RequestError, encode
from piezod.bus.requests import decode_calibrate, decode_cmd, decode_profile, decode_run, decode_setpoint
from piezod.bus.session import open_session
from piezod.errors import PiezodError
from piezod.runtime.ring import COLUMNS as RING_COLUMNS

log = logging.getLogger("piezod.bus")

BATCH_S = 0.02  # 20 ms batches: 200 samples at 10 kHz
MAX_BATCH = 10_000
MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # the transport drops larger messages before they are taken in (4x the run limit)
JOIN_TIMEOUT_S = 1.0


class BusError(PiezodError, RuntimeError):
    """The Zenoh session cannot be opened as configured (names the endpoint or the file)."""


class Control(Protocol):
    """What the API asks of the daemon."""

    def status(self) -> dict: ...
    def runs_index(self) -> list[dict]: ...
    def submit_run(self, spec, start_at: float | None = None) -> dict: ...
    def simple_command(self, name: str) -> dict: ...
    def put_setpoint(self, position_nm: float | dict[str, float]) -> None: ...
    def profile_request(self, op: str, name: str | None) -> dict: ...
    def calibrate(self, req) -> dict: ...
    def warn(self, kind: str, text: str) -> None: ...


class SampleSource(Protocol):
    """The loop's sample ring as consumers read it."""

    dt: float
    axes: tuple[str, ...]  # the stage's axis names, in the ring's order

    @property
    def capacity(self) -> int: ...
    @property
    def t0_unix(self) -> float: ...
    @property
    def generation(self) -> int: ...  # changes when a new ring replaces the old one

    def seq(self) -> int: ...
    def rows(self, start: int, end: int, axis: int = 0) -> np.ndarray: ...
    def ticks(self, start: int, end: int) -> np.ndarray: ...


def _payload(query_or_sample):
    """The payload as Zenoh hands it over (ZBytes, or None): the decoders check its length first."""
    return query_or_sample.payload


class BusServer:
    def __init__(self, cfg, control: Control, samples: SampleSource) -> None:
        self.axis = cfg.axis
        self.control = control
        self.samples = samples
        z = cfg.zenoh
        try:
            self.session = open_session(z.listen, z.connect, z.config_file, max_message_bytes=MAX_MESSAGE_BYTES)
        except Exception as exc:  # noqa: BLE001 - zenoh raises ZError with Rust internals in the text
            raise BusError(f"zenoh: cannot open the session ({_zenoh_reason(exc, z)})") from None
        self.threads: list[threading.Thread] = []
        self.closed = threading.Event()
        self.work: queue.Queue = queue.Queue()
        self.telemetry_sent = 0
        self.arrow_batches = 0  # Arrow batches put (none while nothing subscribes to telemetry/arrow)

    def k(self, leaf: str) -> str:
        return keys.key(self.axis, leaf)

    def _thread(self, target, name: str, *args) -> None:
        th = threading.Thread(target=target, args=args, name=name, daemon=True)
        th.start()
        self.threads.append(th)

    def start(self) -> None:
        s = self.session
        self.events_pub = s.declare_publisher(self.k(keys.EVENTS))
        self.queryables = [s.declare_queryable(self.k(leaf))
                           for leaf in (keys.STATUS, keys.RUNS, keys.RUN, keys.CMD, keys.PROFILE, keys.CALIBRATE)]
        q_status, q_runs, q_run, q_cmd, q_profile, q_calibrate = self.queryables
        self.setpoint_sub = s.declare_subscriber(self.k(keys.SETPOINT), zenoh.handlers.RingChannel(1))
        # telemetry: reliable, and blocking rather than dropping under congestion — every sample once
        self.telemetry_pub = s.declare_publisher(
            self.k(keys.TELEMETRY), congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE)
        # the per-subscriber option: Arrow IPC, encoded only while a subscriber matches (docs/protocol.md)
        self.telemetry_arrow_pub = s.declare_publisher(
            self.k(keys.TELEMETRY_ARROW), encoding=zenoh.Encoding(keys.ARROW_MEDIA_TYPE),
            congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
        self._thread(self._serve, "zenoh-status", q_status, lambda q: self.control.status())
        self._thread(self._serve, "zenoh-runs", q_runs, lambda q: {"runs": self.control.runs_index()})
        self._thread(self._serve, "zenoh-run", q_run, self._run)
        self._thread(self._serve, "zenoh-profile", q_profile, self._profile)
        self._thread(self._serve, "zenoh-calibrate", q_calibrate,
                     lambda q: self.control.calibrate(decode_calibrate(_payload(q))))
        self._thread(self._dispatch_cmd, "zenoh-cmd", q_cmd)
        self._thread(self._cmd_worker, "cmd-worker")
        self._thread(self._setpoints, "zenoh-setpoint")
        self._thread(self._telemetry, "telemetry")
        self.alive = s.liveliness().declare_token(self.k(keys.ALIVE))

    # -- queries -------------------------------------------------------------------------------
    def _answer(self, query, fn) -> None:
        """Answer one query with fn(query)'s reply or its error; never raises."""
        try:
            try:
                reply = fn(query)
                query.reply(query.key_expr, encode(reply))
            except RequestError as exc:
                query.reply_err(encode(exc.as_dict()))
            except Exception as exc:  # noqa: BLE001 - a defect must not end the server: answer and go on
                log.exception("query failed")
                query.reply_err(encode(RequestError("internal", f"{type(exc).__name__}: {exc}").as_dict()))
        except Exception:  # noqa: BLE001 - the peer went away (a dropped query): nothing to answer
            pass
        finally:
            try:
                query.drop()
            except Exception:  # noqa: BLE001
                pass

    def _serve(self, queryable, fn) -> None:
        for query in _drain(queryable):
            self._answer(query, fn)

    def _profile(self, query) -> dict:
        op, name = decode_profile(_payload(query))
        return self.control.profile_request(op, name)

    def _run(self, query) -> dict:
        req = decode_run(_payload(query))
        return self.control.submit_run(req.trajectory, req.start_at)

    def _dispatch_cmd(self, queryable) -> None:
        for query in _drain(queryable):
            try:
                name = decode_cmd(_payload(query))
            except RequestError as exc:
                self._answer(query, lambda q, e=exc: _raise(e))
                continue
            except Exception as exc:  # noqa: BLE001
                self._answer(query, lambda q, e=exc: _raise(e))
                continue
            if name == "estop":  # behind nothing: not queued behind a slow stop or reset
                self._answer(query, lambda q: self.control.simple_command("estop"))
            else:
                self.work.put((query, name))

    def _cmd_worker(self) -> None:
        while True:
            item = self.work.get()
            if item is None:
                return
            query, name = item
            self._answer(query, lambda q, n=name: self.control.simple_command(n))

    def _setpoints(self) -> None:
        for sample in _drain(self.setpoint_sub):
            try:
                self.control.put_setpoint(decode_setpoint(_payload(sample)))
            except RequestError as exc:  # rate-limited per kind of refusal: a flood is one warning a second
                self.control.warn(f"setpoint:{exc.code}:{exc.field}", f"setpoint ignored: {exc.message}")
            except Exception as exc:  # noqa: BLE001
                log.exception("setpoint failed")
                self.control.warn("setpoint", f"setpoint ignored: {type(exc).__name__}: {exc}")

    # -- telemetry -----------------------------------------------------------------------------
    def _telemetry(self) -> None:
        """Every BATCH_S, publish the samples the loop committed since the last batch."""
        src = self.samples
        cap, gen = src.capacity, src.generation
        sent = src.seq()  # clients get what happens from now on
        axes = src.axes
        last_v = [math.nan] * len(axes)
        while not self.closed.wait(BATCH_S):
            try:
                if src.generation != gen:  # a new loop (reset after its death): a new ring from 0
                    cap, gen, sent, last_v = src.capacity, src.generation, 0, [math.nan] * len(axes)
                end = src.seq()
                if end <= sent:
                    continue
                lost = end - sent > cap - 1
                if lost:
                    sent = end - (cap - 1)
                while sent < end:
                    n = min(end - sent, MAX_BATCH)
                    ticks = src.ticks(sent, sent + n)  # (n, axes, columns): every axis of every tick
                    per_axis = {}
                    for a, axis in enumerate(axes):
                        rows = ticks[:, a]
                        cols = {name: rows[:, i] for i, name in enumerate(RING_COLUMNS)}
                        v = cols["voltage_v"]
                        prev = np.concatenate([[v[0] if last_v[a] != last_v[a] else last_v[a]], v[:-1]])
                        per_axis[axis] = {**cols, "error_nm": cols["position_nm"] - cols["setpoint_nm"],
                                          "voltage_rate_v_per_s": (v - prev) / src.dt}
                        last_v[a] = float(v[-1])
                    if len(axes) == 1:  # a single axis keeps schema 1 (clients written for it read it unchanged)
                        payload = telemetry.encode(sent, src.dt, src.t0_unix, per_axis[axes[0]], lost=lost)
                    else:
                        payload = telemetry.encode_stage(sent, src.dt, src.t0_unix, per_axis, lost=lost)
                    self.telemetry_pub.put(payload)
                    # a local check, ~0.5 µs (make bench). zenoh's stub types matching_status as a bool; it is a
                    # MatchingStatus (zenoh 1.10's own docs and run time), whose .matching is the bool
                    if self.telemetry_arrow_pub.matching_status.matching:  # type: ignore[attr-defined]
                        self.telemetry_arrow_pub.put(
                            telemetry.encode_arrow(sent, src.dt, src.t0_unix, per_axis, lost=lost))
                        self.arrow_batches += 1
                    lost = False
                    sent += n
                self.telemetry_sent = sent
            except Exception:  # noqa: BLE001 - closing, or a defect: never end the publisher silently
                if self.closed.is_set():
                    return
                log.exception("telemetry batch failed")

    def publish_event(self, doc: dict) -> None:
        if not self.closed.is_set():
            try:
                self.events_pub.put(encode(doc), encoding=zenoh.Encoding.APPLICATION_JSON)
            except Exception:  # noqa: BLE001 - the session may be closing
                pass

    def close(self) -> None:
        """End every thread of the server and join it: closing the session closes every handler's
        channel, which ends the threads blocked in ``recv`` (undeclaring a handler another thread
        is receiving from fails: it is borrowed). No thread is left inside Zenoh's native code
        when the interpreter finalizes — a thread still there then aborts the process."""
        self.closed.set()
        self.work.put(None)
        alive = getattr(self, "alive", None)
        if alive is not None:
            try:
                alive.undeclare()
            except Exception:  # noqa: BLE001
                pass
        try:
            self.session.close()
        except Exception:  # noqa: BLE001
            pass
        for th in self.threads:
            th.join(timeout=JOIN_TIMEOUT_S)
            if th.is_alive():
                log.error("thread %s did not end", th.name)


def _drain(handler):
    """Iterate a Zenoh handler until it is closed (undeclared, or the session closed)."""
    while True:
        try:
            item = handler.recv()
        except Exception:  # noqa: BLE001 - the channel is closed
            return
        if item is None:
            return
        yield item


def _raise(exc):
    raise exc


def _zenoh_reason(exc: Exception, z) -> str:
    """Zenoh's error text without its Rust source locations, with the endpoint or file it is about."""
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    text = text.split(" at /")[0].split(" at src/")[0]
    where = f"config_file {z.config_file}" if z.config_file else f"listen {', '.join(z.listen)}"
    if "Address already in use" in str(exc) or "bind" in str(exc).lower():
        return f"{where}: the address is already in use (another daemon on this port?)"
    return f"{where}: {text}"
