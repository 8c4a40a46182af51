"""The daemon's side of the Zenoh API (docs/protocol.md). Each queryable is drained by its own
thread of the daemon's process (queries are handed off by Zenoh's FIFO channel, never worked on
inside a Zenoh callback); the loop process is reached only through ``Daemon.command``."""

from __future__ import annotations

import json
import logging
import math
import threading

import numpy as np
import zenoh

from piezod.bus import keys, telemetry
from piezod.bus.codec import RequestError, decode_request, encode
from piezod.bus.session import open_session
from piezod.runtime.ring import COLUMNS as RING_COLUMNS
from piezod.runtime.shm import H_SAMPLE_SEQ, H_T0_UNIX

log = logging.getLogger("piezod.bus")

BATCH_S = 0.02  # 20 ms batches: 200 samples at 10 kHz
MAX_BATCH = 10_000


class BusServer:
    def __init__(self, daemon) -> None:
        self.daemon = daemon
        cfg = daemon.cfg
        self.axis = cfg.axis
        self.session = open_session(cfg.zenoh.listen, cfg.zenoh.connect, cfg.zenoh.config_file)
        self.threads: list[threading.Thread] = []
        self.closed = threading.Event()

    def k(self, leaf: str) -> str:
        return keys.key(self.axis, leaf)

    def start(self) -> None:
        s = self.session
        self.events_pub = s.declare_publisher(self.k(keys.EVENTS))
        self.daemon.event_listeners.append(self._publish_event)
        self.queryables = {
            keys.STATUS: (s.declare_queryable(self.k(keys.STATUS)), self._status),
            keys.CMD: (s.declare_queryable(self.k(keys.CMD)), self._cmd),
            keys.RUN: (s.declare_queryable(self.k(keys.RUN)), self._run),
            keys.RUNS: (s.declare_queryable(self.k(keys.RUNS)), self._runs),
        }
        self.setpoint_sub = s.declare_subscriber(self.k(keys.SETPOINT))
        for name, (q, fn) in self.queryables.items():
            th = threading.Thread(target=self._serve, args=(q, fn), name=f"zenoh-{name}", daemon=True)
            th.start()
            self.threads.append(th)
        th = threading.Thread(target=self._setpoints, name="zenoh-setpoint", daemon=True)
        th.start()
        self.threads.append(th)
        # telemetry: reliable, and blocking rather than dropping under congestion — every sample once
        self.telemetry_pub = s.declare_publisher(
            self.k(keys.TELEMETRY), congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE)
        th = threading.Thread(target=self._telemetry, name="telemetry", daemon=True)
        th.start()
        self.threads.append(th)
        self.alive = s.liveliness().declare_token(self.k(keys.ALIVE))

    def _serve(self, queryable, fn) -> None:
        for query in queryable:
            try:
                with query:
                    try:
                        reply = fn(query)
                        query.reply(query.key_expr, encode(reply))
                    except RequestError as exc:
                        query.reply_err(encode(exc.as_dict()))
                    except TimeoutError as exc:
                        query.reply_err(encode(RequestError("timeout", str(exc)).as_dict()))
            except Exception:  # noqa: BLE001 - one bad query must not end the server
                log.exception("query on %s failed", query.key_expr)

    def _status(self, query) -> dict:
        return self.daemon.status()

    def _runs(self, query) -> dict:
        return {"runs": self.daemon.runs_index()}

    def _cmd(self, query) -> dict:
        doc = decode_request(query.payload.to_bytes() if query.payload else None)
        name = doc.get("command")
        if not isinstance(name, str):
            raise RequestError("bad_field", "command: a string (stop, hold, estop, reset, stream)", "command")
        return self.daemon.simple_command(name)

    def _run(self, query) -> dict:
        doc = decode_request(query.payload.to_bytes() if query.payload else None)
        if "trajectory" not in doc:
            raise RequestError("bad_field", "trajectory: required (a spec with a kind)", "trajectory")
        return self.daemon.submit_run(doc["trajectory"], doc.get("start_at"))

    def _setpoints(self) -> None:
        for sample in self.setpoint_sub:
            try:
                doc = decode_request(sample.payload.to_bytes())
                value = doc.get("position_nm")
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise RequestError("bad_field", "position_nm: a number", "position_nm")
                self.daemon.put_setpoint(float(value))
            except RequestError as exc:
                self.daemon.publish_event({"kind": "warning", "text": f"setpoint ignored: {exc.message}"})

    def _telemetry(self) -> None:
        """Every BATCH_S, publish the samples the loop committed since the last batch."""
        d = self.daemon
        h = d.blocks.h
        ring = d.ring
        cap = ring.capacity
        sent = int(h[H_SAMPLE_SEQ])  # clients get what happens from now on
        last_v = math.nan
        while not self.closed.wait(BATCH_S):
            end = int(h[H_SAMPLE_SEQ])
            if end <= sent:
                continue
            lost = end - sent > cap - 1
            if lost:
                sent = end - (cap - 1)
            while sent < end:
                n = min(end - sent, MAX_BATCH)
                rows = ring.block[np.arange(sent, sent + n) % cap]
                cols = {name: rows[:, i] for i, name in enumerate(RING_COLUMNS)}
                v = cols["voltage_v"]
                prev = np.concatenate([[v[0] if last_v != last_v else last_v], v[:-1]])
                out = {**cols, "error_nm": cols["position_nm"] - cols["setpoint_nm"],
                       "voltage_rate_v_per_s": (v - prev) / d.dt}
                last_v = float(v[-1])
                try:
                    self.telemetry_pub.put(telemetry.encode(sent, d.dt, h[H_T0_UNIX], out, lost=lost))
                except Exception:  # noqa: BLE001 - closing
                    return
                lost = False
                sent += n
            self.telemetry_sent = sent

    def _publish_event(self, doc: dict) -> None:
        if not self.closed.is_set():
            try:
                self.events_pub.put(encode(doc), encoding=zenoh.Encoding.APPLICATION_JSON)
            except Exception:  # noqa: BLE001 - the session may be closing
                pass

    def close(self) -> None:
        self.closed.set()
        try:
            self.alive.undeclare()
        except Exception:  # noqa: BLE001
            pass
        self.session.close()


def dumps(doc: dict) -> str:
    return json.dumps(doc)
