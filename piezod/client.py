"""piezod.client: the Python client of a piezod axis over Zenoh (docs/protocol.md is the contract;
this is its reference user, as is piezoctl).

    from piezod.client import Client
    with Client("x") as c:                      # tcp/127.0.0.1:7447 by default
        print(c.status()["state"])
        result = c.run_and_wait({"kind": "trapezoid", "duration_s": 0.1})
        print(result.telemetry["error_nm"].std())

    with Client("xy") as c:                     # a stage: its name, then each axis's columns
        result = c.run_and_wait({"kind": "raster", "lines": 10})
        print(result.axes["y"]["error_nm"].std())
"""

from __future__ import annotations

import json
import math
import numbers
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from piezod.bus import keys, telemetry
from piezod.bus.keys import SCHEMA
from piezod.bus.session import Reach, make_config, why_unreachable
from piezod.errors import PiezodError

STAGE_NAMES = ("raster", "spiral", "lissajous")  # 2-D kinds a client names; the daemon has their defaults
USE_TIMEOUT_S = 30.0  # profile use restarts the loop process: the driver reopens, numba's cache loads


class ClientError(PiezodError, RuntimeError):
    """A refused request: ``code``, ``field`` and the daemon's message."""

    def __init__(self, code: str, message: str, field: str | None = None) -> None:
        super().__init__(f"{code}: {message}")
        self.code, self.field, self.message = code, field, message


class TelemetryGap(PiezodError, RuntimeError):
    """Samples were lost between two batches (sequence numbers not contiguous)."""


@dataclass
class RunResult:
    """A finished (or ended) run: the accept reply, the final event, and every tick's sample."""

    run: dict
    end_event: dict
    telemetry: dict[str, np.ndarray]  # the first axis's columns (a single axis: its only one)
    seq: np.ndarray
    events: list[dict] = field(default_factory=list)
    axes: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # a stage: every axis's columns

    @property
    def finished(self) -> bool:
        return self.end_event.get("kind") == "run_finished"


def trajectory_spec(traj, axes: list[str] | None = None) -> dict:
    """A spec mapping from a mapping, a piezod Trajectory, a shipped name or a spec/CSV file.
    axes: a stage's axis names, for a file holding a stage path (a CSV ``t_s,x_nm,y_nm`` or a
    raster/spiral/lissajous/per-axis spec)."""
    if isinstance(traj, dict):
        return traj
    if hasattr(traj, "spec") and not isinstance(traj, str | Path):
        if traj.kind == "table":
            return {"kind": "table", "points": np.column_stack([traj.t_s, traj.position_nm_]).tolist(),
                    "interpolation": traj.interpolation, "duration_s": traj.duration_s}
        return traj.spec()
    from piezod.control.trajectory import PAPER, load_trajectory

    if str(traj) in PAPER:
        return PAPER[str(traj)].spec()
    if str(traj) in STAGE_NAMES:  # the daemon fills the defaults on its own axes
        return {"kind": str(traj)}
    if axes and len(axes) > 1:
        return _stage_file_spec(traj, axes)
    return trajectory_spec(load_trajectory(traj))


def _stage_file_spec(path, axes: list[str]) -> dict:
    """A stage path file as the spec a run request carries (a table with its points)."""
    from piezod.control.paths import load_stage_path
    from piezod.control.trajectory import Table

    sp = load_stage_path(path, axes)
    names = list(sp.axes)
    tables = [t for t in sp.axes.values() if isinstance(t, Table)]
    if sp.kind != "table" or len(tables) != len(names):
        return sp.spec()
    cols = [t.position_nm_ for t in tables]
    return {"kind": "table", "axes": names, "points": np.column_stack([tables[0].t_s, *cols]).tolist(),
            "interpolation": tables[0].interpolation, "duration_s": sp.duration_s}


class Client:
    def __init__(self, axis: str = "x", connect: list[str] | None = None, config_file: str | None = None,
                 timeout_s: float = 5.0) -> None:
        self.axis = axis
        self.timeout_s = timeout_s
        where = config_file or ", ".join(connect or [keys.DEFAULT_ENDPOINT])
        self._reach: Reach | None = None
        try:
            cfg = make_config(None, connect or [keys.DEFAULT_ENDPOINT], config_file)
            self._reach = Reach.of(cfg)
            self.session = zenoh.open(cfg)
        except zenoh.ZError as exc:
            why = why_unreachable(self._reach, min(timeout_s, 2.0)) if self._reach is not None else None
            if why is not None:  # a listener is there and refused this session: say how
                raise ClientError(why[0], f"{why[1]} (config {where})") from None
            raise ClientError("connect", f"cannot open a Zenoh session ({where}): {str(exc).split(' at ')[0]} — "
                                         "nothing listens there, or the router refused this client (its user "
                                         "and password, or a connection without TLS: docs/deployment.md)") from None
        self._subs: list[zenoh.Subscriber] = []

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self.session.close()

    def key(self, leaf: str) -> str:
        return keys.key(self.axis, leaf)

    # -- requests ------------------------------------------------------------------------------
    def request(self, leaf: str, doc: dict | None = None, timeout_s: float | None = None) -> dict:
        """Query piezod/<axis>/<leaf>; the reply's JSON object, or ClientError.

        Codes beyond the daemon's own (docs/protocol.md): ``no_daemon`` — no reply at all (nothing
        serves the key, or the client waited timeout_s for nothing); ``timeout`` — Zenoh ended the
        query after timeout_s without the daemon's answer (a run or command may still have been
        carried out: check the status); ``refused`` — the daemon answers status but not this key: an
        access-control rule drops this user's query (docs/deployment.md); ``auth_failed`` — the
        session reaches no one because the router or daemon there refuses it: its user and password
        (or its TLS certificate); ``connect`` — it reaches no one because this client does not trust
        that listener's TLS certificate, or speaks plain TCP to a TLS port; ``bad_reply`` — an answer
        that is not a JSON object; ``error`` — an error reply that is not piezod's (its text is the message)."""
        key = self.key(leaf)
        payload = None if doc is None else json.dumps({"schema": SCHEMA, **doc}).encode()
        t0 = time.monotonic()
        timeout = self.timeout_s if timeout_s is None else timeout_s
        for reply in self.session.get(key, payload=payload, timeout=timeout):
            if reply.ok is not None:
                return self._reply_ok(key, reply.ok.payload.to_bytes())
            if reply.err is not None:  # a reply is one or the other
                raise self._reply_err(key, leaf, reply.err.payload.to_bytes())
        waited = time.monotonic() - t0
        if waited >= 0.9 * timeout:
            raise ClientError("no_daemon", f"no answer from {key} within {timeout:g} s (client timeout): "
                                           "no piezod answered")
        if leaf != keys.STATUS and self._status_answers():
            raise ClientError("refused", f"{key}: refused — the daemon answers {self.key(keys.STATUS)} but nothing "
                                         f"answers {leaf} for this session: an access-control rule (the router's "
                                         "ACL) does not let this user send it (docs/deployment.md)")
        self._raise_if_refused()
        raise ClientError("no_daemon", f"no piezod answered on {key}: nothing serves it (is the daemon up, the "
                                       "axis right, the endpoint reachable?)")

    def _raise_if_refused(self) -> None:
        """A session connected to no one, whose router or daemon is there but refuses it (its user
        and password, its TLS certificate): ClientError ``auth_failed`` (or ``connect`` for TLS
        this client does not trust), rather than ``no_daemon``. A peer session opens whether or
        not its endpoints take it; Zenoh only logs why they did not (piezod.bus.session)."""
        info = self.session.info
        if self._reach is None or info.peers_zid() or info.routers_zid():
            return
        why = why_unreachable(self._reach, min(self.timeout_s, 2.0))
        if why is not None:
            raise ClientError(*why)

    def _status_answers(self) -> bool:
        """Whether the daemon answers status to this session (tells an ACL's refusal — a query
        dropped, ended at once without a reply — from a daemon that is not there)."""
        return any(r.ok is not None for r in self.session.get(self.key(keys.STATUS), timeout=self.timeout_s))

    def _reply_ok(self, key: str, data: bytes) -> dict:
        doc = _json_or_none(data)
        if not isinstance(doc, dict):
            raise ClientError("bad_reply", f"{key} answered with something that is not a JSON object: "
                                           f"{_text(data)}")
        return doc

    def _reply_err(self, key: str, leaf: str, data: bytes) -> ClientError:
        err = _json_or_none(data)
        if isinstance(err, dict) and isinstance(err.get("code"), str):
            field = err.get("field")
            return ClientError(err["code"], str(err.get("message", "")), field if isinstance(field, str) else None)
        if data.strip() == b"Timeout":  # Zenoh's own error reply when the query times out
            maybe = "; the request may still have been carried out: check the status" if leaf in (
                keys.RUN, keys.CMD) else ""
            return ClientError("timeout", f"no answer from {key} within {self.timeout_s:g} s (Zenoh ended the query)"
                                          f"{maybe}")
        return ClientError("error", f"{key} replied with an error: {_text(data)}")
    def status(self) -> dict:
        return self.request(keys.STATUS)

    def runs(self) -> list[dict]:
        runs = self.request(keys.RUNS).get("runs")
        if not isinstance(runs, list):
            raise ClientError("bad_reply", f"{self.key(keys.RUNS)} answered without a list of runs")
        return runs

    def run(self, trajectory, start_at: float | None = None) -> dict:
        """Submit a run; returns the accept reply (run_id, duration_s, ticks) or raises ClientError.
        A file is read for the daemon's axes (a stage's path: one status query first)."""
        axes = None
        if isinstance(trajectory, str | Path) and Path(trajectory).is_file():
            axes = list(self.status().get("axes") or [])
        doc: dict[str, Any] = {"trajectory": trajectory_spec(trajectory, axes)}
        if start_at is not None:
            doc["start_at"] = start_at
        return self.request(keys.RUN, doc)

    def command(self, name: str) -> dict:
        return self.request(keys.CMD, {"command": name})

    def stop(self) -> dict:
        return self.command("stop")

    def calibrate(self, range_v: tuple[float, float] | None = None, cycles: int | None = None,
                  points: int | None = None, rate_hz: float | None = None, seed: int | None = None) -> dict:
        """Start a calibration (idle only): the accepted run, with ``calibration: collecting``; then
        events ``calibration`` (phase, iteration, iters, best_rmse_nm) and one of
        ``calibration_done`` (name: the stored profile), ``calibration_rejected``,
        ``calibration_failed``, ``calibration_cancelled``."""
        doc = {k: v for k, v in (("range_v", None if range_v is None else list(range_v)), ("cycles", cycles),
                                 ("points", points), ("rate_hz", rate_hz), ("seed", seed)) if v is not None}
        return self.request(keys.CALIBRATE, doc)

    def profiles(self) -> dict:
        """The axis's profile store: {dir, active, running, profiles: [{name, active, ok, error,
        profile, source, date, fit, mode}]}."""
        return self.request(keys.PROFILE, {"op": "list"})

    def profile_show(self, name: str) -> dict:
        """{name, profile: the file's own mapping (bouc_wen included)}."""
        return self.request(keys.PROFILE, {"op": "show", "name": name})

    def profile_use(self, name: str, timeout_s: float = USE_TIMEOUT_S) -> dict:
        """Make the stored profile ``name`` the axis's (idle only; the loop restarts on it, which
        takes a few seconds: hence the longer timeout)."""
        return self.request(keys.PROFILE, {"op": "use", "name": name}, timeout_s=max(timeout_s, self.timeout_s))

    def hold(self) -> dict:
        return self.command("hold")

    def estop(self) -> dict:
        return self.command("estop")

    def reset(self) -> dict:
        return self.command("reset")

    def stream(self) -> dict:
        """Enter streaming mode; then send setpoints with ``setpoint`` faster than the watchdog."""
        return self.command("stream")

    def setpoint(self, position_nm) -> None:
        """Put a setpoint [nm] (streaming state): a number, or on a stage {axis: nm} (an axis not
        named keeps its last); a non-finite one is refused here (ClientError)."""
        value: float | dict[str, float]
        if isinstance(position_nm, dict):
            value = {str(k): _finite_nm(f"position_nm.{k}", v) for k, v in position_nm.items()}
        else:
            value = _finite_nm("position_nm", position_nm)
        self.session.put(self.key(keys.SETPOINT), json.dumps({"schema": SCHEMA, "position_nm": value}))

    # -- subscriptions -------------------------------------------------------------------------
    def on_events(self, fn: Callable[[dict], None]):
        """Call fn with each event (a JSON object); a put that is not one is skipped."""
        def deliver(sample) -> None:
            ev = _json_or_none(sample.payload.to_bytes())
            if isinstance(ev, dict):
                fn(ev)

        sub = self.session.declare_subscriber(self.key(keys.EVENTS), deliver)
        self._subs.append(sub)
        return sub

    def on_telemetry(self, fn: Callable[[telemetry.TelemetryBatch], None], arrow: bool = False):
        """Call fn with each telemetry batch; a put that is not one is skipped (a gap in the
        sequence numbers then shows it: ``concat`` raises TelemetryGap). arrow: take the batches
        as Arrow IPC from ``telemetry/arrow`` (the daemon encodes them only while subscribed to);
        fn gets the same TelemetryBatch either way."""
        decode = telemetry.decode_arrow if arrow else telemetry.decode

        def deliver(sample) -> None:
            try:
                batch = decode(sample.payload.to_bytes())
            except ValueError:  # TelemetryError: not a batch of this schema
                return
            fn(batch)

        sub = self.session.declare_subscriber(self.key(keys.TELEMETRY_ARROW if arrow else keys.TELEMETRY), deliver)
        self._subs.append(sub)
        return sub

    def events(self, timeout_s: float | None = None) -> Iterator[dict]:
        q: queue.Queue = queue.Queue()
        self.on_events(q.put)
        while True:
            try:
                yield q.get(timeout=timeout_s)
            except queue.Empty:
                return

    def alive(self) -> list[str]:
        """Axes whose daemons are running (their liveliness tokens); ClientError ``auth_failed``
        when this session reaches no one because its router or daemon refuses it."""
        out = []
        for reply in self.session.liveliness().get("piezod/*/alive", timeout=self.timeout_s):
            if reply.ok is not None:
                out.append(str(reply.ok.key_expr).split("/")[1])
        if not out:
            self._raise_if_refused()
        return out

    def run_and_wait(self, trajectory, start_at: float | None = None, timeout_s: float | None = None,
                     on_progress: Callable[[telemetry.TelemetryBatch], None] | None = None) -> RunResult:
        """Run a trajectory, collect every tick's telemetry while it runs, return when it ends."""
        batches: list[telemetry.TelemetryBatch] = []
        events: queue.Queue = queue.Queue()
        cond = threading.Condition()

        def on_batch(b):
            with cond:
                batches.append(b)
                cond.notify_all()
            if on_progress is not None:
                on_progress(b)

        def wait_batch(pred, timeout):
            with cond:
                if not cond.wait_for(lambda: batches and pred(batches[-1]), timeout):
                    raise ClientError("no_telemetry", f"no telemetry from {self.axis} within {timeout} s")

        tsub = self.on_telemetry(on_batch)
        esub = self.on_events(events.put)
        try:
            # the daemon publishes telemetry all the time: a first batch proves the subscription is live
            wait_batch(lambda b: True, self.timeout_s)
            accepted = self.run(trajectory, start_at)
            run_id = accepted["run_id"]
            wait = timeout_s if timeout_s is not None else accepted["duration_s"] + 30.0 + (
                max(0.0, start_at - time.time()) if start_at else 0.0)
            deadline = time.monotonic() + wait
            seen: list[dict] = []
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ClientError("timeout", f"run {run_id} did not end within {wait:.3g} s")
                try:
                    ev = events.get(timeout=left)
                except queue.Empty:
                    continue
                if ev.get("run_id") == run_id:
                    seen.append(ev)
                    if ev.get("kind") in ("run_finished", "run_ended"):
                        end = ev
                        break
            # the batch holding the run's last tick follows its end event by at most one batch period
            wait_batch(lambda b: b.n and b["t_s"][-1] >= end["t_s"], self.timeout_s)
        finally:
            tsub.undeclare()
            esub.undeclare()
            self._subs = [s for s in self._subs if s not in (tsub, esub)]
        with cond:
            by_axis, seq = _run_samples(batches, seen, end)
        first = next(iter(by_axis.values()))
        return RunResult(run=accepted, end_event=end, telemetry=first, seq=seq, events=seen,
                         axes=by_axis if len(by_axis) > 1 else {})


def _json_or_none(data: bytes):
    """The JSON value of a reply, or None when it is not JSON (e.g. Zenoh's own "Timeout")."""
    try:
        return json.loads(data)
    except (ValueError, RecursionError):  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        return None


def _text(data: bytes, n: int = 200) -> str:
    text = data.decode("utf-8", "replace")
    return repr(text if len(text) <= n else text[:n] + "...")


def _finite_nm(name: str, v) -> float:
    real = isinstance(v, numbers.Real) and not isinstance(v, bool | np.bool_)
    try:
        y = float(v) if real else math.nan
    except OverflowError:
        y = math.nan
    if not math.isfinite(y):
        raise ClientError("bad_field", f"{name}: a finite number [nm] is needed, got {v!r}", "position_nm")
    return y


def _ordered(batches: list[telemetry.TelemetryBatch]) -> list[telemetry.TelemetryBatch]:
    batches = sorted(batches, key=lambda b: b.first_seq)
    for a, b in zip(batches[:-1], batches[1:], strict=True):
        if b.first_seq != a.first_seq + a.n or b.lost:
            raise TelemetryGap(f"samples {a.first_seq + a.n}..{b.first_seq - 1} were lost")
    return batches


def concat(batches: list[telemetry.TelemetryBatch]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Join batches into columns (a stage's: its first axis's); raises TelemetryGap if a sequence
    number is missing."""
    if not batches:
        return {name: np.empty(0) for name, _ in telemetry.COLUMNS}, np.empty(0, dtype=np.int64)
    batches = _ordered(batches)
    seq = np.concatenate([b.seq for b in batches])
    return {name: np.concatenate([b[name] for b in batches]) for name, _ in telemetry.COLUMNS}, seq


def concat_axes(batches: list[telemetry.TelemetryBatch]) -> tuple[dict[str, dict[str, np.ndarray]], np.ndarray]:
    """Join batches into every axis's columns, {axis: columns} (a single axis's batches: under
    the name ""); raises TelemetryGap if a sequence number is missing."""
    if not batches:
        return {"": {name: np.empty(0) for name, _ in telemetry.COLUMNS}}, np.empty(0, dtype=np.int64)
    batches = _ordered(batches)
    names = batches[0].axes or ("",)
    seq = np.concatenate([b.seq for b in batches])
    out = {a: {name: np.concatenate([(b.axis(a) if a else b.columns)[name] for b in batches])
               for name, _ in telemetry.COLUMNS} for a in names}
    return out, seq


def _run_samples(batches, events, end):
    """Every axis's samples of a run: from the tick its run_started event names to the end event's."""
    by_axis, seq = concat_axes(batches)
    start = next((e for e in events if e["kind"] == "run_started"), None)
    if start is None or not seq.size:
        return by_axis, seq
    t = next(iter(by_axis.values()))["t_s"]
    keep = (t >= start["t_s"] - 1e-12) & (t <= end["t_s"] + 1e-12)
    return {a: {k: v[keep] for k, v in cols.items()} for a, cols in by_axis.items()}, seq[keep]


def wait_until(pred: Callable[[], bool], timeout_s: float) -> bool:
    """Poll pred until it holds (a helper for scripts; piezod's own code never needs it)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


__all__ = ["Client", "ClientError", "RunResult", "TelemetryGap", "concat", "concat_axes", "trajectory_spec",
           "wait_until"]
