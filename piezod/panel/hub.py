"""The panel's view of the daemons: one piezod.client.Client per axis, its telemetry decimated as
it arrives, its events and runs kept, its status polled once a second — five times a second while
no telemetry comes (a daemon whose loop is down still answers), and at once after any event (a
state change shows without waiting for the next poll). A daemon is answering while either its
telemetry or its status answers are fresh: the telemetry that flows anyway is the liveness
signal, so the panel asks a daemon for little more than a plain subscriber does. Nothing here
sends a command on its own; commands go through ``Hub.command``/``Hub.run`` with the panel's
own credential (the Client's session), so the daemon's access rules decide as for piezoctl."""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from typing import Any

import numpy as np
import zenoh

from piezod.bus import keys
from piezod.client import Client, ClientError

POLL_S = 1.0  # status queries while telemetry flows: 1 Hz
FAST_POLL_S = 0.2  # … and while it does not: 5 Hz
TELEMETRY_STALE_S = 0.3  # no batch for this long: telemetry is not flowing (batches come every 10-100 ms)
STATUS_TIMEOUT_S = 0.5  # a status query answered later than this counts as no answer
DEAD_AFTER_S = 0.7  # neither telemetry nor a status answer for this long: "not answering" (the page: within 1 s)
RUNS_EVERY_S = 30.0  # the run index, refreshed (and at once after a run's start or end)
PLOT_HZ = 50.0  # decimation: 50 telemetry samples per second of loop time reach the browser (2 per 40 ms)
PLOT_KEEP = 600  # points kept per axis (12 s at 50 Hz)
EVENTS_KEEP = 20
RUNS_SHOWN = 8


class AxisView:
    """What the panel knows of one daemon (an axis or a stage), updated by its threads."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.lock = threading.Lock()
        self.status: dict | None = None
        self.last_ok = 0.0  # monotonic time of the last status answer
        self.last_batch = 0.0  # monotonic time of the last telemetry batch
        self.wake = threading.Event()  # an event came: poll the status now
        self.live: dict = {}  # the last telemetry sample's position, setpoint, voltage (fresher than status)
        self.token = False  # its liveliness token is present
        self.error: str | None = None  # why the last status query failed
        self.points: deque[list] = deque(maxlen=PLOT_KEEP)  # [id, unix_s, pos, setpoint, err, volt]
        self.next_id = 0
        self.events: deque[dict] = deque(maxlen=EVENTS_KEEP)
        self.last_fault: dict | None = None
        self.runs: list[dict] = []
        self.runs_due = 0.0
        self.client: Client | None = None

    def answering(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        return self.last_ok > 0 and now - max(self.last_ok, self.last_batch) < DEAD_AFTER_S

    def telemetry_flows(self, now: float) -> bool:
        return now - self.last_batch < TELEMETRY_STALE_S

    def gone(self) -> None:
        """Its liveliness token went: not answering now, not after the timeout."""
        past = time.monotonic() - DEAD_AFTER_S
        with self.lock:
            self.last_ok = min(self.last_ok, past) if self.last_ok else 0.0
            self.last_batch = min(self.last_batch, past)

    def on_batch(self, batch) -> None:
        """Decimate a telemetry batch (called on Zenoh's thread: cheap, never blocks long): per bucket
        of 2/PLOT_HZ of loop time, the samples at the lowest and the highest position (in time
        order), as a scope's peak detect does — a fast trapezoid is not aliased into a flat line."""
        self.last_batch = time.monotonic()
        if not batch.n:
            return
        cols = batch.axis(batch.axes[0]) if batch.axes else batch.columns
        t = batch.columns["t_s"]
        pos = cols["position_nm"]
        bucket = 2.0 / PLOT_HZ
        last = {k: _num(cols[k][-1]) for k in ("position_nm", "setpoint_nm", "voltage_v")}
        with self.lock:
            self.live = last
            for i in _bucket_picks(t, pos, bucket):
                self.points.append([self.next_id, float(batch.t0_unix + t[i]), _num(pos[i]),
                                    _num(cols["setpoint_nm"][i]), _num(cols["error_nm"][i]),
                                    _num(cols["voltage_v"][i])])
                self.next_id += 1

    def on_event(self, ev: dict) -> None:
        with self.lock:
            self.events.append(ev)
            if ev.get("kind") == "state" and self.status is not None and isinstance(ev.get("to"), str):
                self.status = {**self.status, "state": ev["to"]}  # until the poll this wakes answers
            if isinstance(ev.get("fault"), dict):
                self.last_fault = {**ev["fault"], "unix_s": ev.get("unix_s")}
            if ev.get("kind") in ("run_finished", "run_ended", "run_started"):
                self.runs_due = 0.0
        self.wake.set()

    def snapshot(self, since: int, now: float) -> dict:
        with self.lock:
            pts = [p for p in self.points if p[0] >= since] if since >= 0 else list(self.points)
            st = self.status
            if st is not None and self.live and self.telemetry_flows(now):
                st = {**st, **self.live}  # the numbers as of the last batch, not of the last poll
            return {"name": self.name, "answering": self.answering(now), "token": self.token,
                    "error": self.error, "since_ok_s": None if not self.last_ok else round(now - self.last_ok, 3),
                    "status": _trim(st) if st else None, "points": pts,
                    "last_fault": self.last_fault or (st or {}).get("fault"),
                    "events": list(self.events)[-5:], "runs": self.runs[-RUNS_SHOWN:][::-1]}


def _bucket_picks(t: np.ndarray, pos: np.ndarray, bucket: float) -> list[int]:
    """Indices of the lowest and highest finite position in each bucket of ``t`` (time order)."""
    ids = np.floor(t / bucket).astype(np.int64)
    edges = np.flatnonzero(np.diff(ids)) + 1
    out: list[int] = []
    for lo, hi in zip(np.concatenate([[0], edges]), np.concatenate([edges, [len(t)]]), strict=True):
        seg = pos[lo:hi]
        if not np.isfinite(seg).any():
            out.append(int(lo))
            continue
        a, b = int(lo + np.nanargmin(seg)), int(lo + np.nanargmax(seg))
        out += sorted({a, b})
    return out


def _num(v) -> float | None:
    f = float(v)
    return f if f == f else None  # NaN (no reading) as null: JSON has no NaN


STATUS_FIELDS = ("axis", "stage", "state", "fault", "profile", "driver", "rate_hz", "controller", "voltage_v",
                 "position_nm", "setpoint_nm", "run", "armed", "limits", "uptime_s", "axes", "calibration")


def _trim(st: dict) -> dict:
    out = {k: st.get(k) for k in STATUS_FIELDS if k in st}
    loop = st.get("loop") or {}
    out["loop"] = {k: loop.get(k) for k in ("ticks", "missed", "missed_by_class", "max_lateness_us", "alive")}
    return out


class Hub:
    """The daemons behind ``connect``/``config_file``: those named in ``axes``, and any other whose
    liveliness token appears (``discover``)."""

    def __init__(self, connect: list[str] | None, config_file: str | None, axes: list[str] | None = None,
                 discover: bool = True) -> None:
        self.connect, self.config_file = connect, config_file
        self.views: dict[str, AxisView] = {}
        self.lock = threading.Lock()
        self.stop_flag = threading.Event()
        self.threads: list[threading.Thread] = []
        self.base = Client("x", connect=connect, config_file=config_file, timeout_s=5.0)
        for a in axes or []:
            self.add(a)
        self._live_sub = None
        if discover:
            self._live_sub = self.base.session.liveliness().declare_subscriber(
                keys.key("*", keys.ALIVE), self._on_token, history=True)

    def _on_token(self, sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) != 3:
            return
        name = parts[1]
        present = sample.kind == zenoh.SampleKind.PUT
        view = self.views.get(name)
        if view is None and present:
            # a session is not opened on Zenoh's own callback thread: the axis's thread opens it
            view = self.add(name)
        if view is not None:
            view.token = present
            if not present:  # the daemon's session closed: no need to wait for the status timeout
                view.gone()
                view.error = "its liveliness token is gone (the daemon stopped, or its session closed)"

    def add(self, name: str) -> AxisView:
        with self.lock:
            if name in self.views:
                return self.views[name]
            view = self.views[name] = AxisView(name)
        th = threading.Thread(target=self._poll, args=(view,), name=f"panel-{name}", daemon=True)
        self.threads.append(th)
        th.start()
        return view

    def _poll(self, view: AxisView) -> None:
        try:
            client = Client(view.name, connect=self.connect, config_file=self.config_file, timeout_s=5.0)
        except ClientError as exc:
            view.error = str(exc)
            return
        view.client = client
        client.on_telemetry(view.on_batch)
        client.on_events(view.on_event)
        while not self.stop_flag.is_set():
            t0 = time.monotonic()
            try:
                st = client.request(keys.STATUS, timeout_s=STATUS_TIMEOUT_S)
            except ClientError as exc:
                view.error = f"{exc.code}: {exc.message}"
            else:
                with view.lock:
                    view.status, view.last_ok, view.error = st, time.monotonic(), None
                    if st.get("fault"):
                        f = st["fault"]
                        if not view.last_fault or view.last_fault.get("code") != f.get("code"):
                            view.last_fault = dict(f)
                if time.monotonic() >= view.runs_due:
                    view.runs_due = time.monotonic() + RUNS_EVERY_S
                    with contextlib.suppress(ClientError):
                        runs = client.runs()
                        with view.lock:
                            view.runs = runs
            period = POLL_S if view.telemetry_flows(time.monotonic()) else FAST_POLL_S
            view.wake.wait(max(0.0, period - (time.monotonic() - t0)))
            view.wake.clear()
        client.close()

    def client(self, name: str) -> Client:
        view = self.views.get(name)
        if view is None or view.client is None:
            raise ClientError("no_daemon", f"the panel knows no daemon {name!r}")
        return view.client

    def snapshot(self, cursors: dict[str, int]) -> dict[str, Any]:
        now = time.monotonic()
        return {name: v.snapshot(cursors.get(name, -1), now) for name, v in sorted(self.views.items())}

    def close(self) -> None:
        self.stop_flag.set()
        for v in list(self.views.values()):
            v.wake.set()
        for th in self.threads:
            th.join(timeout=2.0)
        with contextlib.suppress(Exception):
            if self._live_sub is not None:
                self._live_sub.undeclare()
        self.base.close()
