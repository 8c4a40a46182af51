"""The bridge between one piezod daemon (an axis or a stage) and an asyncio event loop — the
RunEngine's, where ophyd-async devices live.

piezod.client is blocking and calls back on Zenoh's threads; here every blocking request runs in a
worker thread (``asyncio.to_thread``) and every callback is handed to the event loop with
``call_soon_threadsafe``, so the devices' state is only ever touched on the loop.

A move is a short run: a table from where the axis is (its held setpoint, or its reading when
idle) to the target on a half-cosine, submitted to the daemon, which validates it by its own rules
(reach, position limits, slew) and refuses what it cannot do — that refusal is the move's error,
word for word. Moves asked for together (``bps.mv(x, 1, y, 2)`` on a stage) become one run; a
move asked for while another runs waits for it. The move is done when the run has finished and
the readback is within the tolerance of the target.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from piezod.bus import telemetry
from piezod.client import Client, ClientError
from piezod.errors import PiezodError
from piezod.runtime.states import State

MIN_MOVE_S = 0.02  # a move lasts at least this [s] (as the daemon's own approach of a stage path)
MOVE_POINTS_MAX = 64  # table rows of one move's half-cosine
COALESCE_S = 0.005  # moves asked for within this [s] of each other become one run
END_MARGIN_S = 10.0  # a run's end event may come this long [s] after its duration
ENDPOINT_SCHEMES = ("tcp/", "tls/", "udp/", "quic/", "ws/", "unixsock-stream/", "unixpipe/", "vsock/")
STATE_NAMES = {int(s): s.name.lower() for s in State}


class PiezodDeviceError(PiezodError, RuntimeError):
    """A move, a fly scan or a connection that piezod refused or that failed; the message carries
    piezod's own reason (the daemon's refusal, the run's end cause, the fault's text)."""


def connect_args(connect: str | Path | list[str] | tuple[str, ...]) -> tuple[list[str] | None, str | None]:
    """``connect`` as piezod.client takes it: endpoints, or a Zenoh config file. A string that
    starts with a Zenoh locator scheme (``tcp/127.0.0.1:7447``) is an endpoint; any other string
    or a Path is a config file (``~/.config/piezod/operator.json5``)."""
    if isinstance(connect, list | tuple):
        return [str(c) for c in connect], None
    text = str(connect)
    if isinstance(connect, str) and text.startswith(ENDPOINT_SCHEMES):
        return [text], None
    path = Path(text).expanduser()
    if not path.is_file():
        raise PiezodDeviceError(f"connect={text!r}: neither a Zenoh endpoint ({', '.join(ENDPOINT_SCHEMES[:3])}…) "
                                "nor a Zenoh config file that exists")
    return None, str(path)


@dataclass
class Sample:
    """One axis's newest tick: what the devices' signals show."""

    t_s: float  # loop time [s]
    unix_s: float  # the same instant on the daemon's unix clock [s]
    position_nm: float  # the newest finite reading [nm] (NaN before any)
    setpoint_nm: float
    voltage_v: float
    state: str


@dataclass
class _Want:
    target_nm: float
    tolerance_nm: float
    speed_nm_per_s: float
    settle_timeout_s: float
    fut: asyncio.Future


@dataclass
class Recording:
    """Telemetry batches kept while a fly scan runs, and its events."""

    batches: list[telemetry.TelemetryBatch] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)


def _quiet(fut: asyncio.Future) -> None:
    """Mark a future's exception as retrieved (a move whose caller went away)."""
    fut.add_done_callback(lambda f: f.cancelled() or f.exception())


class Link:
    """One daemon, one Zenoh session, shared by the devices of its axes (a stage's children)."""

    def __init__(self, target: str, connect: str | Path | list[str] | tuple[str, ...], timeout_s: float = 5.0,
                 axes: tuple[str, ...] | None = None) -> None:
        """target: the daemon's axis or stage name (its keys piezod/<target>/…); axes: a stage's
        axis names, checked against the daemon's at connect (None: a single axis)."""
        self.target = target
        self.connect_to = connect
        self.timeout_s = timeout_s
        self.expect_axes = axes
        self.client: Client | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.status: dict[str, Any] = {}
        self.axes: tuple[str, ...] = axes or (target,)
        self.latest: dict[str, Sample] = {}
        self._watchers: dict[str, list[Callable[[Sample], None]]] = {}
        self._batch_listeners: list[Callable[[telemetry.TelemetryBatch], None]] = []
        self._event_listeners: list[Callable[[dict], None]] = []
        self._pending: dict[str, _Want] = {}
        self._worker: asyncio.Future | None = None
        self._stops = 0  # stop() calls so far: a move accepted across one is held at once
        self._open_lock: asyncio.Lock | None = None

    # -- connecting ------------------------------------------------------------------------------
    @property
    def stage(self) -> bool:
        return self.expect_axes is not None

    @property
    def where(self) -> str:
        return f"piezod/{self.target} at {self.connect_to}"

    async def open(self, timeout_s: float | None = None) -> None:
        """Open the session, check the daemon answers (and, for a stage, has these axes), and wait
        for a first telemetry batch. Idempotent. Raises PiezodDeviceError with the reason within
        about timeout_s."""
        if self._open_lock is None:
            self._open_lock = asyncio.Lock()
        async with self._open_lock:
            if self.client is not None:
                return
            await self._open(self.timeout_s if timeout_s is None else timeout_s)

    async def _open(self, timeout_s: float) -> None:
        self.loop = asyncio.get_running_loop()
        endpoints, config_file = connect_args(self.connect_to)
        try:
            client = await asyncio.to_thread(Client, self.target, endpoints, config_file, timeout_s)
        except ClientError as exc:
            raise PiezodDeviceError(f"cannot connect to {self.where}: {exc}") from None
        try:
            status = await asyncio.to_thread(client.status)
            axes = tuple(status.get("axes") or (self.target,))
            if self.expect_axes is not None and not set(self.expect_axes) <= set(axes):
                raise PiezodDeviceError(f"{self.where} has the axes {', '.join(axes)}, not "
                                        f"{', '.join(self.expect_axes)}")
            if self.expect_axes is None and len(axes) > 1:
                raise PiezodDeviceError(f"{self.where} is a stage of the axes {', '.join(axes)}: use "
                                        f"PiezodStage(stage={self.target!r}, axes={axes!r})")
            self.status, self.axes = status, axes
            first = asyncio.Event()
            self._batch_listeners.append(lambda b: first.set())
            client.on_telemetry(self._from_zenoh(self._on_batch))
            client.on_events(self._from_zenoh(self._on_event))
            try:
                await asyncio.wait_for(first.wait(), timeout_s)
            except TimeoutError:
                raise PiezodDeviceError(f"{self.where} answers but sent no telemetry within {timeout_s:g} s") from None
        except ClientError as exc:
            await asyncio.to_thread(client.close)
            raise PiezodDeviceError(f"cannot connect to {self.where}: {exc}") from None
        except BaseException:
            await asyncio.to_thread(client.close)
            raise
        self.client = client

    def close(self) -> None:
        """Close the Zenoh session (from any thread)."""
        client, self.client = self.client, None
        if client is not None:
            client.close()

    def _from_zenoh(self, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        loop = self.loop
        assert loop is not None

        def handoff(item: Any) -> None:
            with contextlib.suppress(RuntimeError):  # the loop has closed: nobody listens any more
                loop.call_soon_threadsafe(fn, item)

        return handoff

    def _need(self) -> Client:
        if self.client is None:
            raise PiezodDeviceError(f"{self.where}: not connected (connect() the device first, e.g. in init_devices())")
        return self.client

    # -- on the loop: telemetry and events -------------------------------------------------------
    def _on_batch(self, batch: telemetry.TelemetryBatch) -> None:
        if batch.n:
            for axis in self.axes:
                cols = batch.axis(axis) if batch.axes else batch.columns
                pos = cols["position_nm"]
                finite = np.flatnonzero(np.isfinite(pos))
                prev = self.latest.get(axis)
                if finite.size:
                    i = int(finite[-1])
                    position = float(pos[i])
                else:
                    i = batch.n - 1
                    position = prev.position_nm if prev is not None else math.nan
                last = batch.n - 1
                s = Sample(t_s=float(cols["t_s"][i]), unix_s=batch.t0_unix + float(cols["t_s"][i]),
                           position_nm=position, setpoint_nm=float(cols["setpoint_nm"][last]),
                           voltage_v=float(cols["voltage_v"][last]),
                           state=STATE_NAMES.get(int(cols["state"][last]), "unknown"))
                self.latest[axis] = s
                for fn in self._watchers.get(axis, ()):
                    fn(s)
        for listener in list(self._batch_listeners):
            listener(batch)

    def _on_event(self, ev: dict) -> None:
        for listener in list(self._event_listeners):
            listener(ev)

    def watch(self, axis: str, fn: Callable[[Sample], None]) -> None:
        self._watchers.setdefault(axis, []).append(fn)

    def listen(self, on_batch: Callable[[telemetry.TelemetryBatch], None] | None = None,
               on_event: Callable[[dict], None] | None = None) -> Callable[[], None]:
        """Add listeners (called on the loop); returns the function that removes them."""
        if on_batch is not None:
            self._batch_listeners.append(on_batch)
        if on_event is not None:
            self._event_listeners.append(on_event)

        def remove() -> None:
            if on_batch is not None and on_batch in self._batch_listeners:
                self._batch_listeners.remove(on_batch)
            if on_event is not None and on_event in self._event_listeners:
                self._event_listeners.remove(on_event)

        return remove

    # -- requests ----------------------------------------------------------------------------------
    async def request(self, what: str, fn: Callable[..., Any], *args: Any) -> Any:
        """A blocking client call in a worker thread; a refusal becomes PiezodDeviceError with
        piezod's code and message."""
        client = self._need()
        try:
            return await asyncio.to_thread(fn, client, *args)
        except ClientError as exc:
            raise PiezodDeviceError(f"{self.target}: {what} refused — {exc}") from exc

    async def fresh_status(self) -> dict:
        self.status = await self.request("status", Client.status)
        return self.status

    async def hold(self) -> None:
        """Hold where the axes are (a run or a stream stops at its present setpoint); nothing to
        do when idle or holding."""
        self._stops += 1
        for w in self._pending.values():
            if not w.fut.done():
                w.fut.cancel()
        self._pending.clear()
        try:
            await self.request("hold", Client.hold)
        except PiezodDeviceError as exc:
            cause = exc.__cause__
            if not (isinstance(cause, ClientError) and cause.code in ("not_applicable", "in_fault")):
                raise

    async def fault_text(self) -> str:
        try:
            st = await self.fresh_status()
        except PiezodDeviceError as exc:
            return str(exc)
        fault = st.get("fault")
        if not fault:
            return f"state {st.get('state')}"
        on = f" on axis {fault['axis']}" if fault.get("axis") else ""
        return f"fault {fault.get('code')}{on}: {fault.get('text')}"

    # -- moves -------------------------------------------------------------------------------------
    async def move(self, axis: str, target_nm: float, tolerance_nm: float, speed_nm_per_s: float,
                   settle_timeout_s: float) -> None:
        """Move one axis to target_nm [nm]; returns when it has settled within tolerance_nm [nm]."""
        self._need()
        if not math.isfinite(target_nm):
            raise PiezodDeviceError(f"{axis}: a move needs a finite target [nm], got {target_nm!r}")
        loop = asyncio.get_running_loop()
        fut: asyncio.Future = loop.create_future()
        _quiet(fut)
        old = self._pending.get(axis)
        if old is not None and not old.fut.done():
            old.fut.set_exception(PiezodDeviceError(f"{axis}: the move to {old.target_nm:g} nm was replaced by "
                                                    f"a move to {target_nm:g} nm before it started"))
        self._pending[axis] = _Want(target_nm, tolerance_nm, speed_nm_per_s, settle_timeout_s, fut)
        if self._worker is None or self._worker.done():
            self._worker = asyncio.ensure_future(self._work())
        try:
            await asyncio.shield(fut)
        except asyncio.CancelledError:
            fut.cancel()  # the worker leaves it alone; a run already going is held by stop()
            raise

    async def _work(self) -> None:
        while self._pending:
            await asyncio.sleep(COALESCE_S)
            batch, self._pending = self._pending, {}
            live = {a: w for a, w in batch.items() if not w.fut.done()}
            if not live:
                continue
            try:
                await self._one_move(live)
            except Exception as exc:  # noqa: BLE001 — every waiting move gets the error
                for w in live.values():
                    if not w.fut.done():
                        w.fut.set_exception(PiezodDeviceError(str(exc)))
            else:
                for w in live.values():
                    if not w.fut.done():
                        w.fut.set_result(None)

    def start_of_move(self, axis: str) -> float:
        """Where a move of this axis starts [nm]: the setpoint it holds (or tracks), or its reading
        when idle."""
        s = self.latest[axis]
        if s.state in ("holding", "running", "streaming") and math.isfinite(s.setpoint_nm):
            return s.setpoint_nm
        return s.position_nm if math.isfinite(s.position_nm) else 0.0

    def move_spec(self, wants: dict[str, float], speeds: dict[str, float]) -> tuple[dict, dict[str, float]]:
        """The run that moves these axes: one table, a half-cosine from where each is to its
        target over max(MIN_MOVE_S, distance / speed) [s]."""
        here = {a: self.start_of_move(a) for a in self.axes}
        # every axis of a stage is in the table: one that does not move holds its setpoint (the
        # daemon would hold an axis a path leaves out at its reading, noise and all)
        ends = {a: wants.get(a, here[a]) for a in self.axes}
        duration = max([MIN_MOVE_S] + [abs(wants[a] - here[a]) / speeds[a] for a in wants])
        n = int(min(MOVE_POINTS_MAX, max(2, math.ceil(duration / 0.002)))) + 1
        s = np.linspace(0.0, 1.0, n)
        shape = 0.5 - 0.5 * np.cos(np.pi * s)
        names = list(self.axes)
        cols = [here[a] + (ends[a] - here[a]) * shape for a in names]
        points = np.column_stack([s * duration, *cols])
        points[-1, 1:] = [ends[a] for a in names]  # exactly the target at the end
        spec: dict[str, Any] = {"kind": "table", "points": points.tolist(), "interpolation": "linear"}
        if self.stage:
            spec["axes"] = names
        return spec, here

    async def _one_move(self, wants: dict[str, _Want]) -> None:
        targets = {a: w.target_nm for a, w in wants.items()}
        label = ", ".join(f"{a} to {t:g} nm" for a, t in targets.items())
        spec, _ = self.move_spec(targets, {a: w.speed_nm_per_s for a, w in wants.items()})
        events: asyncio.Queue[dict] = asyncio.Queue()
        batches = asyncio.Event()
        remove = self.listen(on_batch=lambda b: batches.set(), on_event=events.put_nowait)
        stops = self._stops
        try:
            accepted = await self.request(f"the move of {label}", Client.run, spec)
            run_id = accepted["run_id"]
            if self._stops != stops:  # stop() came while the run was being accepted
                await self.hold()
            end = await self.wait_end(events, run_id, accepted["duration_s"] + END_MARGIN_S)
            if end.get("kind") != "run_finished":
                raise PiezodDeviceError(f"{self.target}: the move of {label} ended before it arrived: "
                                        f"{end.get('cause')}{await self._fault_suffix(end)} (run {run_id})")
            await self._settle(wants, end["t_s"], batches, label)
        finally:
            remove()

    async def _fault_suffix(self, ev: dict) -> str:
        fault = ev.get("fault")
        if isinstance(fault, dict) and fault.get("code"):
            on = f" on axis {fault['axis']}" if fault.get("axis") else ""
            return f"; fault {fault['code']}{on}: {fault.get('text')}"
        text = await self.fault_text()
        return "" if text.startswith("state ") else f"; {text}"

    async def wait_end(self, events: asyncio.Queue[dict], run_id: str, timeout_s: float,
                       seen: list[dict] | None = None) -> dict:
        """The run's end event (run_finished or run_ended); PiezodDeviceError when none comes."""
        async def end() -> dict:
            while True:
                ev = await events.get()
                if ev.get("run_id") == run_id:
                    if seen is not None:
                        seen.append(ev)
                    if ev.get("kind") in ("run_finished", "run_ended"):
                        return ev

        try:
            return await asyncio.wait_for(end(), timeout_s)
        except TimeoutError:
            raise PiezodDeviceError(f"{self.target}: run {run_id} did not end within {timeout_s:g} s "
                                    f"({await self.fault_text()})") from None

    async def _settle(self, wants: dict[str, _Want], end_t_s: float, batches: asyncio.Event, label: str) -> None:
        timeout_s = max(w.settle_timeout_s for w in wants.values())
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            latest = {a: self.latest[a] for a in wants}
            if any(s.state == "fault" for s in latest.values()):
                raise PiezodDeviceError(f"{self.target}: the move of {label} failed: {await self.fault_text()}")
            if all(s.t_s >= end_t_s and abs(s.position_nm - wants[a].target_nm) <= wants[a].tolerance_nm
                   for a, s in latest.items()):
                return
            left = deadline - loop.time()
            if left <= 0:
                where = ", ".join(f"{a} at {s.position_nm:.4g} nm (target {wants[a].target_nm:g} ± "
                                  f"{wants[a].tolerance_nm:g} nm)" for a, s in latest.items())
                raise PiezodDeviceError(f"{self.target}: the move of {label} did not settle within "
                                        f"{timeout_s:g} s: {where}")
            batches.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(batches.wait(), left)
