"""ophyd-async devices for piezod: ``PiezodAxis`` (one axis, or one axis of a stage) and
``PiezodStage`` (a stage of several axes ticked in one loop). docs/bluesky.md is the guide."""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from bluesky.protocols import (
    EventPageCollectable,
    Flyable,
    PartialEventPage,
    Preparable,
    Reading,
    Stoppable,
)
from event_model import DataKey, Limits
from ophyd_async.core import (
    DEFAULT_TIMEOUT,
    AsyncStatus,
    Device,
    DeviceConnector,
    MovableLogic,
    SignalR,
    SignalRW,
    SoftSignalBackend,
    StandardMovable,
    StandardReadable,
    TimeoutCalculator,
    soft_signal_r_and_setter,
)
from ophyd_async.core import StandardReadableFormat as Format

from piezod.bluesky._link import Link, PiezodDeviceError, Recording, Sample
from piezod.bus import keys
from piezod.client import Client, concat_axes, trajectory_spec
from piezod.control.metrics import RunFigures, combined
from piezod.control.trajectories.base import TrajectoryError
from piezod.control.trajectories.limits import TrajectoryLimits, validate, validate_stage
from piezod.control.trajectories.spec import from_spec
from piezod.control.trajectories.stage import stage_from_spec

DEFAULT_CONNECT = keys.DEFAULT_ENDPOINT  # "tcp/127.0.0.1:7447"
TOLERANCE_NM = 2.0  # a move is done within this of its target [nm] (the sim's noise: 1/3 nm rms)
SETTLE_TIMEOUT_S = 2.0  # after the move's run ends, the readback must come within the tolerance in this [s]
SPEED_NM_PER_S = 10_000.0  # a move's mean speed (10 um/s, as the daemon's approach of a stage path)
KICKOFF_LEAD_S = 0.2  # a fly scan starts this long after kickoff [s] unless given a start time
PAGE_TICKS = 10_000  # ticks per event page of a fly scan
PER_AXIS = ("setpoint_nm", "position_nm", "error_nm", "voltage_v", "z")  # piezod.runs' columns per axis
UNITS = {"tick": None, "t_s": "s", "setpoint_nm": "nm", "position_nm": "nm", "error_nm": "nm", "voltage_v": "V",
         "z": None, "lateness_us": "us", "compute_us": "us"}


class _PushedBackend(SoftSignalBackend[Any]):
    """A soft signal whose readings (value and timestamp) come from piezod's telemetry."""

    def __init__(self, datatype: type, initial: Any, units: str | None, source: str) -> None:
        super().__init__(datatype, initial, units, 3 if datatype is float else None)
        self._source = source

    def push(self, value: Any, timestamp: float) -> None:
        self.reading = Reading(value=value, timestamp=timestamp, alarm_severity=0)
        if self.callback:
            self.callback(self.reading)

    def source(self, name: str, read: bool) -> str:
        return self._source


def _pushed(datatype: type, initial: Any, units: str | None, source: str) -> tuple[SignalR, _PushedBackend]:
    backend = _PushedBackend(datatype, initial, units, source)
    return SignalR(backend=backend), backend


@dataclass(frozen=True)
class Flight:
    """What a fly scan flies (``prepare``): a trajectory or stage path — a spec mapping, a piezod
    Trajectory, a shipped name (``"trapezoid"``, ``"raster"``, …) or a spec/CSV file — and when
    it starts: ``start_at`` (unix time [s]; several devices given the same one start within one
    tick of each other), else ``lead_s`` [s] after kickoff."""

    trajectory: Any
    start_at: float | None = None
    lead_s: float = KICKOFF_LEAD_S


class _Connector(DeviceConnector):
    """Opens the device's link to its daemon (once for a stage and its axes), then its signals."""

    def __init__(self, link: Link) -> None:
        self.link = link

    async def connect_real(self, device: Device, timeout: float, force_reconnect: bool) -> None:
        await self.link.open(timeout)
        await super().connect_real(device, timeout, force_reconnect)
        on_link = getattr(device, "_on_link", None)
        if on_link is not None:
            on_link()


@dataclass
class _AxisMoveLogic(MovableLogic[float]):
    axis: PiezodAxis

    async def stop(self) -> None:
        await self.axis.link.hold()

    async def calculate_timeout(self, old_position: float, new_position: float) -> float | None:
        a = self.axis
        here = old_position if math.isfinite(old_position) else 0.0
        return abs(new_position - here) / a.speed_nm_per_s + a.settle_timeout_s + 5.0

    async def get_units_precision(self) -> tuple[str | None, int | None]:
        return "nm", 3

    async def move(self, new_position: float, timeout: TimeoutCalculator) -> None:
        a = self.axis
        await a.setpoint.set(float(new_position))
        left = timeout()
        try:
            await asyncio.wait_for(a.link.move(a.axis, float(new_position), a.tolerance_nm, a.speed_nm_per_s,
                                               a.settle_timeout_s), left)
        except TimeoutError:
            await a.link.hold()
            raise PiezodDeviceError(f"{a.axis}: the move to {new_position:g} nm did not finish within "
                                    f"{left:g} s; the axis was held where it was") from None


class _FlyMixin(Device):
    """Fly scans: prepare(Flight or a trajectory), kickoff(), complete(), then every tick of the
    run as event pages (``collect_pages``) in the stream ``<name>-flight``, and the run's figures
    (RMS error, peak voltage, …) as one event in ``<name>-flight-metrics``."""

    link: Link
    _flight: Flight | None = None
    _flight_spec: dict | None = None
    _accepted: dict | None = None
    _recording: Recording | None = None
    _done: asyncio.Future | None = None
    _pages: list[PartialEventPage] | None = None

    def _fly_axes(self) -> tuple[str, ...]:
        raise NotImplementedError

    def _fly_wrap(self, spec: dict) -> dict:
        return spec

    _per_axis_keys = False  # a stage's data keys name the axis: <name>-<axis>-<column>

    def _key(self, axis: str | None, column: str) -> str:
        return f"{self.name}-{column}" if axis is None or not self._per_axis_keys else f"{self.name}-{axis}-{column}"

    @AsyncStatus.wrap
    async def prepare(self, value: Any) -> None:
        """Check the flight by the daemon's rules as far as its status tells them (the spec's fields,
        positions inside the axes' limits, the loop's Nyquist frequency, durations); the daemon checks
        it whole (slew, the plate's band) when kickoff submits it."""
        flight = value if isinstance(value, Flight) else Flight(value)
        st = await self.link.fresh_status()
        axes = list(self.link.axes)
        spec = self._fly_wrap(trajectory_spec(flight.trajectory, axes if self.link.stage else None))
        rate = float(st["rate_hz"])

        def lim(doc: dict) -> TrajectoryLimits:
            lo, hi = doc["limits"]["position_nm"]
            return TrajectoryLimits(float(lo), float(hi), float(doc["limits"]["slew_v_per_s"]), math.inf, 1.0 / rate)

        try:
            if self.link.stage:
                validate_stage(stage_from_spec(spec, axes), {a: lim(st["axes"][a]) for a in axes})
            elif spec.get("kind") in ("raster", "spiral", "lissajous"):
                raise TrajectoryError("kind", f"{self.link.target} is a single axis: a {spec.get('kind')} "
                                              "needs a stage")
            else:
                validate(from_spec(spec), lim(st))
        except TrajectoryError as exc:
            raise PiezodDeviceError(f"{self.link.target}: the flight was refused — trajectory: {exc} "
                                    f"(field trajectory.{exc.field})") from None
        self._flight, self._flight_spec, self._accepted, self._pages = flight, spec, None, None

    @AsyncStatus.wrap
    async def kickoff(self) -> None:
        """Submit the prepared flight to start at its start time; done when its first tick ran."""
        if self._flight is None or self._flight_spec is None:
            raise PiezodDeviceError(f"{self.name}: prepare() a flight before kickoff()")
        flight = self._flight
        rec = Recording()
        events: asyncio.Queue[dict] = asyncio.Queue()

        def on_event(ev: dict) -> None:
            rec.events.append(ev)
            events.put_nowait(ev)

        remove = self.link.listen(on_batch=rec.batches.append, on_event=on_event)
        try:
            start_at = flight.start_at if flight.start_at is not None else (
                float(self.link.latest[self.link.axes[0]].unix_s) + flight.lead_s)
            accepted = await self.link.request("the flight", Client.run, self._flight_spec, start_at)
            run_id = accepted["run_id"]
            wait_s = max(0.0, start_at - self.link.latest[self.link.axes[0]].unix_s) + 10.0
            while True:
                ev = await asyncio.wait_for(events.get(), wait_s)
                if ev.get("run_id") != run_id:
                    continue
                if ev.get("kind") == "run_started":
                    break
                if ev.get("kind") in ("run_finished", "run_ended"):
                    raise PiezodDeviceError(f"{self.link.target}: the flight {run_id} ended before it started: "
                                            f"{ev.get('cause')}")
        except BaseException:
            remove()
            raise
        self._accepted, self._recording = accepted, rec
        loop = asyncio.get_running_loop()
        self._done = loop.create_task(self._fly_end(events, accepted, rec, remove))

    async def _fly_end(self, events: asyncio.Queue[dict], accepted: dict, rec: Recording, remove) -> dict:
        try:
            run_id = accepted["run_id"]
            end = await self.link.wait_end(events, run_id, accepted["duration_s"] + 30.0)
            got = asyncio.Event()
            undo = self.link.listen(on_batch=lambda b: got.set())
            try:
                while not (rec.batches and rec.batches[-1].n and rec.batches[-1]["t_s"][-1] >= end["t_s"]):
                    got.clear()
                    await asyncio.wait_for(got.wait(), 10.0)
            finally:
                undo()
            return end
        finally:
            remove()

    @AsyncStatus.wrap
    async def complete(self) -> None:
        """Done when the run has ended and its last tick's telemetry arrived; fails with the run's
        outcome when it did not finish."""
        if self._done is None or self._accepted is None or self._recording is None:
            raise PiezodDeviceError(f"{self.name}: kickoff() before complete()")
        end = await self._done
        run_id = self._accepted["run_id"]
        if end.get("kind") != "run_finished":
            fault = end.get("fault")
            why = f"; fault {fault.get('code')}: {fault.get('text')}" if isinstance(fault, dict) else ""
            raise PiezodDeviceError(f"{self.link.target}: the flight {run_id} did not finish: {end.get('cause')}{why}")
        self._pages = self._make_pages(end)

    def _make_pages(self, end: dict) -> list[PartialEventPage]:
        assert self._recording is not None and self._accepted is not None
        rec = self._recording
        by_axis, _seq = concat_axes(rec.batches)  # raises TelemetryGap if a tick is missing
        start = next((e for e in rec.events if e.get("kind") == "run_started"
                      and e.get("run_id") == self._accepted["run_id"]), None)
        first = next(iter(by_axis.values()))
        t = first["t_s"]
        keep = (t >= (start["t_s"] if start else -math.inf) - 1e-12) & (t <= end["t_s"] + 1e-12)
        t0_unix = rec.batches[0].t0_unix
        t_run = t[keep]
        stamps = (t0_unix + t_run).tolist()
        data: dict[str, list] = {self._key(None, "tick"): list(range(int(keep.sum()))),
                                 self._key(None, "t_s"): (t_run - t_run[0]).tolist() if t_run.size else []}
        figures = {}
        for axis in self._fly_axes():
            cols = by_axis[axis] if axis in by_axis else first
            for col in PER_AXIS:
                data[self._key(axis, col)] = cols[col][keep].astype(np.float64).tolist()
            fig = RunFigures(float(t_run[0]) if t_run.size else 0.0)
            fig.add(t_run, cols["error_nm"][keep], cols["voltage_v"][keep])
            figures[axis] = fig
        for col in ("lateness_us", "compute_us"):
            data[self._key(None, col)] = first[col][keep].astype(np.float64).tolist()
        pages: list[PartialEventPage] = []
        n = len(stamps)
        for lo in range(0, n, PAGE_TICKS):
            hi = min(n, lo + PAGE_TICKS)
            pages.append(PartialEventPage(data={k: v[lo:hi] for k, v in data.items()},
                                          timestamps={k: stamps[lo:hi] for k in data}, time=stamps[lo:hi]))
        summary = combined(figures.values())
        mdata: dict[str, Any] = {self._key(None, "run_id"): self._accepted["run_id"],
                                 self._key(None, "outcome"): str(end.get("cause")),
                                 self._key(None, "ticks"): n}
        for k in ("rms_error_nm", "max_error_nm", "peak_voltage_v"):
            mdata[self._key(None, k)] = _num(summary[k])
        if self._per_axis_keys:
            for axis, fig in figures.items():
                doc = fig.doc()
                for k in ("rms_error_nm", "max_error_nm", "peak_voltage_v"):
                    mdata[self._key(axis, k)] = _num(doc[k])
        end_unix = t0_unix + float(end["t_s"])
        pages.append(PartialEventPage(data={k: [v] for k, v in mdata.items()},
                                      timestamps={k: [end_unix] for k in mdata}, time=[end_unix]))
        return pages

    def _flight_keys(self) -> dict[str, DataKey]:
        src = f"piezod://{self.link.target}/telemetry"
        out: dict[str, DataKey] = {self._key(None, "tick"): DataKey(source=src, dtype="integer", shape=[]),
                                   self._key(None, "t_s"): DataKey(source=src, dtype="number", shape=[], units="s")}
        for axis in self._fly_axes():
            for col in PER_AXIS:
                dk = DataKey(source=src, dtype="number", shape=[])
                if UNITS[col]:
                    dk["units"] = UNITS[col]
                out[self._key(axis, col)] = dk
        for col in ("lateness_us", "compute_us"):
            out[self._key(None, col)] = DataKey(source=src, dtype="number", shape=[], units="us")
        return out

    def _metric_keys(self) -> dict[str, DataKey]:
        src = f"piezod://{self.link.target}/runs"
        out: dict[str, DataKey] = {self._key(None, "run_id"): DataKey(source=src, dtype="string", shape=[]),
                                   self._key(None, "outcome"): DataKey(source=src, dtype="string", shape=[]),
                                   self._key(None, "ticks"): DataKey(source=src, dtype="integer", shape=[])}
        units = {"rms_error_nm": "nm", "max_error_nm": "nm", "peak_voltage_v": "V"}
        for k, u in units.items():
            out[self._key(None, k)] = DataKey(source=src, dtype="number", shape=[], units=u)
            if self._per_axis_keys:
                for axis in self._fly_axes():
                    out[self._key(axis, k)] = DataKey(source=src, dtype="number", shape=[], units=u)
        return out

    async def describe_collect(self) -> dict[str, dict[str, DataKey]]:
        """Two streams: ``<name>-flight`` (every tick) and ``<name>-flight-metrics`` (one event)."""
        return {f"{self.name}-flight": self._flight_keys(), f"{self.name}-flight-metrics": self._metric_keys()}

    async def collect_pages(self) -> AsyncIterator[PartialEventPage]:
        for page in self._pages or ():
            yield page
        self._pages = None


def _num(v: Any) -> float:
    return math.nan if v is None else float(v)


class PiezodAxis(StandardReadable, StandardMovable[float], _FlyMixin, Flyable, Preparable, EventPageCollectable):
    """One piezod axis as an ophyd-async device.

        x = PiezodAxis(axis="x", connect="tcp/127.0.0.1:7447", name="x")

    ``connect``: a Zenoh endpoint, a list of them, or a Zenoh config file (a lab's router, TLS,
    user and password: docs/deployment.md). Signals (nm, V): ``readback`` (the newest reading, with
    the tick's time as its timestamp; read as the device's name), ``setpoint`` (the demand of the
    last move), ``loop_setpoint`` (what the loop tracks now), ``voltage``, ``state``, ``run``
    (the run now, or ""); configuration: ``profile``, ``controller``, ``rate_hz``, and the move's
    ``tolerance_nm``, ``settle_timeout_s``, ``speed_nm_per_s``. ``set(nm)`` moves, ``stop()``
    holds, ``estop()`` is the emergency stop, ``reset()`` clears a fault.
    """

    def __init__(self, axis: str = "x", connect: str | Path | list[str] = DEFAULT_CONNECT, name: str = "", *,
                 tolerance_nm: float = TOLERANCE_NM, settle_timeout_s: float = SETTLE_TIMEOUT_S,
                 speed_nm_per_s: float = SPEED_NM_PER_S, timeout_s: float = 5.0, link: Link | None = None) -> None:
        """link: the stage's (a PiezodStage makes its axes with it); otherwise the axis is a daemon
        of its own, named ``axis``."""
        for what, v in (("tolerance_nm", tolerance_nm), ("settle_timeout_s", settle_timeout_s),
                        ("speed_nm_per_s", speed_nm_per_s), ("timeout_s", timeout_s)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{what} must be finite and > 0, got {v!r}")
        self.axis = axis
        self.link = link or Link(axis, connect, timeout_s)
        self._own_link = link is None
        src = f"piezod://{self.link.target}/{axis}"
        with self.add_children_as_readables(Format.HINTED_SIGNAL):
            self.readback, self._readback = _pushed(float, math.nan, "nm", f"{src}/position_nm")
        with self.add_children_as_readables(Format.UNCACHED_SIGNAL):
            self._setpoint_b = SoftSignalBackend(float, math.nan, "nm", 3)
            self.setpoint = SignalRW(backend=self._setpoint_b)
            self.loop_setpoint, self._loop_setpoint = _pushed(float, math.nan, "nm", f"{src}/setpoint_nm")
            self.voltage, self._voltage = _pushed(float, math.nan, "V", f"{src}/voltage_v")
            self.state, self._state = _pushed(str, "", None, f"{src}/state")
            self.run, self._run = _pushed(str, "", None, f"piezod://{self.link.target}/events")
        with self.add_children_as_readables(Format.CONFIG_SIGNAL):
            self.profile, self._set_profile = soft_signal_r_and_setter(str, "")
            self.controller, self._set_controller = soft_signal_r_and_setter(str, "")
            self.rate_hz, self._set_rate = soft_signal_r_and_setter(float, math.nan, units="Hz")
            self._tolerance_b = SoftSignalBackend(float, tolerance_nm, "nm")
            self._settle_b = SoftSignalBackend(float, settle_timeout_s, "s")
            self._speed_b = SoftSignalBackend(float, speed_nm_per_s, "nm/s")
            self.tolerance = SignalRW(backend=self._tolerance_b)
            self.settle_timeout = SignalRW(backend=self._settle_b)
            self.speed = SignalRW(backend=self._speed_b)
        super().__init__(name=name, connector=_Connector(self.link))

    # the move's settings: the config signals' values (set them with bps.mv(x.tolerance, 1.0) or .set())
    @property
    def tolerance_nm(self) -> float:
        return float(self._tolerance_b.reading["value"])

    @property
    def settle_timeout_s(self) -> float:
        return float(self._settle_b.reading["value"])

    @property
    def speed_nm_per_s(self) -> float:
        return float(self._speed_b.reading["value"])

    @cached_property
    def movable_logic(self) -> _AxisMoveLogic:
        return _AxisMoveLogic(setpoint=self.setpoint, readback=self.readback, axis=self)

    def _on_link(self) -> None:
        """Connected: the signals follow the telemetry and events from now on."""
        st = self.link.status
        doc = st["axes"][self.axis] if self.link.stage else st
        lo, hi = doc["limits"]["position_nm"]
        limits = Limits(control={"low": float(lo), "high": float(hi)}, display={"low": float(lo), "high": float(hi)})
        for backend in (self._readback, self._loop_setpoint):
            backend.metadata["limits"] = limits
        self._set_profile(str(doc.get("profile") or ""))
        self._set_controller(str((doc.get("controller") or {}).get("kind", "")))
        self._set_rate(float(st.get("rate_hz", math.nan)))
        if getattr(self, "_watching", False):
            return
        self._watching = True
        self.link.watch(self.axis, self._on_sample)
        self.link.listen(on_event=self._on_event)
        run = st.get("run")
        self._run.push(str(run["run_id"]) if isinstance(run, dict) else "", _now())
        if (s := self.link.latest.get(self.axis)) is not None:
            self._on_sample(s)
            if math.isnan(self._setpoint_b.reading["value"]):
                self._setpoint_b.set_value(s.setpoint_nm)

    def _on_sample(self, s: Sample) -> None:
        if math.isfinite(s.position_nm):
            self._readback.push(s.position_nm, s.unix_s)
        self._loop_setpoint.push(s.setpoint_nm, s.unix_s)
        self._voltage.push(s.voltage_v, s.unix_s)
        if self._state.reading["value"] != s.state:
            self._state.push(s.state, s.unix_s)

    def _on_event(self, ev: dict) -> None:
        kind = ev.get("kind")
        if kind == "run_started":
            self._run.push(str(ev.get("run_id")), float(ev.get("unix_s") or _now()))
        elif kind in ("run_finished", "run_ended"):
            self._run.push("", float(ev.get("unix_s") or _now()))

    # -- the verbs beyond StandardMovable's -------------------------------------------------------
    async def stop(self, success: bool = False) -> None:
        """Hold: a move or a run stops where it is, closed loop (the RunEngine calls this on pause,
        abort, halt and Ctrl-C). ``estop()`` is the emergency stop."""
        await super().stop(success=success)

    @AsyncStatus.wrap
    async def estop(self) -> None:
        """The emergency stop: every axis of the daemon to its safe output at once, the daemon in
        fault (``reset()`` clears it)."""
        await self.link.request("estop", Client.estop)

    @AsyncStatus.wrap
    async def reset(self) -> None:
        await self.link.request("reset", Client.reset)

    def _fly_axes(self) -> tuple[str, ...]:
        return (self.axis,)

    def _fly_wrap(self, spec: dict) -> dict:
        """On a stage, an axis flies its own path; the other axes hold."""
        if self.link.stage and "axes" not in spec and "axis" not in spec:
            return {"axes": {self.axis: spec}}
        return spec

    def close(self) -> None:
        """Close the Zenoh session (an axis of a stage: the stage closes it)."""
        if self._own_link:
            self.link.close()


class PiezodStage(StandardReadable, _FlyMixin, Flyable, Preparable, EventPageCollectable, Stoppable):
    """A stage of several axes ticked in one daemon (docs/daemon.md#stages):

        xy = PiezodStage(stage="xy", axes=("x", "y"), connect="tcp/127.0.0.1:7447", name="xy")
        RE(bp.grid_scan([xy], xy.x, -50, 50, 5, xy.y, -50, 50, 5))

    Each axis is a ``PiezodAxis`` child (``xy.x``, ``xy.y``), movable on its own; moves asked for
    together become one run of the stage. The stage flies stage paths (raster, spiral, lissajous,
    tables, a path per axis)."""

    def __init__(self, stage: str = "xy", axes: Sequence[str] = ("x", "y"),
                 connect: str | Path | list[str] = DEFAULT_CONNECT, name: str = "", *,
                 tolerance_nm: float = TOLERANCE_NM, settle_timeout_s: float = SETTLE_TIMEOUT_S,
                 speed_nm_per_s: float = SPEED_NM_PER_S, timeout_s: float = 5.0) -> None:
        if not axes:
            raise ValueError("a stage needs at least one axis")
        self.stage_name = stage
        self.link = Link(stage, connect, timeout_s, tuple(axes))
        with self.add_children_as_readables(Format.CHILD):
            for a in axes:
                setattr(self, a, PiezodAxis(a, name="", tolerance_nm=tolerance_nm, settle_timeout_s=settle_timeout_s,
                                            speed_nm_per_s=speed_nm_per_s, link=self.link))
        self.axis_names = tuple(axes)
        self._per_axis_keys = True
        super().__init__(name=name, connector=_Connector(self.link))

    def axis(self, name: str) -> PiezodAxis:
        dev = getattr(self, name)
        assert isinstance(dev, PiezodAxis)
        return dev

    async def stop(self, success: bool = False) -> None:
        """Hold every axis where it is."""
        await asyncio.gather(*(self.axis(a).stop(success=success) for a in self.axis_names))
        await self.link.hold()

    @AsyncStatus.wrap
    async def estop(self) -> None:
        await self.link.request("estop", Client.estop)

    @AsyncStatus.wrap
    async def reset(self) -> None:
        await self.link.request("reset", Client.reset)

    def _fly_axes(self) -> tuple[str, ...]:
        return self.axis_names

    def close(self) -> None:
        self.link.close()


def _now() -> float:
    import time

    return time.time()


__all__ = ["DEFAULT_CONNECT", "DEFAULT_TIMEOUT", "Flight", "PiezodAxis", "PiezodDeviceError", "PiezodStage"]
