"""THE plug-in contract that drivers implement (docs/driver.md).

Lifecycle, as ros2_control's hardware_interface, enforced here rather than left to drivers::

    CLOSED --open(config)--> OPEN --start()--> STARTED --stop()--> OPEN --close()--> CLOSED
                                                 |  per tick: read(t, dt) / write(t, dt, voltage_v)

* ``open`` validates the configuration and connects; ``start`` arms the output; ``stop`` drives
  the safe output (``capabilities.safe_voltage_v``) and disarms; ``close`` releases everything
  (stopping first if needed).
* ``write`` is refused unless started: it returns ``TickResult`` ERROR / NOT_STARTED and the
  output is not touched. It also refuses a non-finite voltage or one outside the declared range.
* Per-tick calls never raise for device conditions; they return a ``TickResult`` from a closed
  set (OK, or ERROR / FAULT with a ``Reason``) and the loop decides what follows. ``read`` leaves
  the measurement in ``position_nm`` (NaN when there is none) and its time in
  ``measured_at_s``. Results are interned singletons: a tick allocates nothing for them.
* Time reaches a driver only as (t, dt) [s]; a simulated driver advances on that alone.
* What callers read is declared here, not guessed with ``getattr``: ``voltage_v`` (the output
  last applied [V], NaN until known), ``last_error`` (the device's own words for its last
  error, "" if none) and ``excitation_hz`` (the excitation frequency [Hz] where the driver has
  one, else None).
* FAULT means "cannot go on until it is reset": ``recover()`` is that reset (as ros2_control's
  ``on_error``). It drives the safe output and clears what the device latched; the daemon calls
  it on ``reset``. ``safe_output(config)`` is the recovery path when the process that held the
  device is gone: a fresh instance opens the device, drives the safe output and closes, so a
  real DAQ does not hold its last voltage.

Capabilities are declared, not guessed (``Capabilities``). Drivers register under the entry-point
group ``piezod.drivers``; ``available_drivers()`` lists the installed ones and ``driver_class``
loads one by name. A driver imports only piezod.driver, piezod.errors and piezod.model.
"""

from __future__ import annotations

import abc
import enum
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import metadata
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike

from piezod.errors import PiezodError

ENTRY_POINT_GROUP = "piezod.drivers"


class LifecycleError(PiezodError, RuntimeError):
    """A lifecycle call out of order (e.g. start before open)."""


class DriverNotFoundError(PiezodError, LookupError):
    """No installed driver has that name; the message lists the installed ones."""


class UnsupportedError(PiezodError, NotImplementedError):
    """The driver does not declare this capability."""


class DriverConfigError(PiezodError, ValueError):
    """A driver configuration is invalid; names the field and the constraint."""


class Status(enum.IntEnum):
    OK = 0
    ERROR = 1  # this tick failed; the device may recover on the next one
    FAULT = 2  # the device cannot go on until it is reset


class Reason(enum.IntEnum):
    NONE = 0
    NOT_STARTED = 1
    NON_FINITE_OUTPUT = 2
    OUTPUT_OUT_OF_RANGE = 3
    SENSOR_DROPOUT = 4
    SENSOR_SATURATED = 5
    SENSOR_TIMEOUT = 6
    DEVICE_FAULT = 7


@dataclass(frozen=True, slots=True)
class TickResult:
    """The outcome of one read or write: a closed set, interned (compare with ``is`` or ==)."""

    status: Status
    reason: Reason

    @property
    def ok(self) -> bool:
        return self.status is Status.OK

    def __str__(self) -> str:
        return "ok" if self.ok else f"{self.status.name.lower()}: {self.reason.name.lower()}"


_RESULTS = {(s, r): TickResult(s, r) for s in Status for r in Reason}
OK = _RESULTS[(Status.OK, Reason.NONE)]


def error(reason: Reason) -> TickResult:
    return _RESULTS[(Status.ERROR, reason)]


def fault(reason: Reason) -> TickResult:
    return _RESULTS[(Status.FAULT, reason)]


@dataclass(frozen=True)
class TwinArrays:
    """A simulated driver's per-tick state as ``piezod.model.twin``'s kernels take it (the layout is
    that module's): ps the scalars, C the envelope rows (complex, (5, poles)), ring the sensor's
    samples, noise a block of normals, nstate its generator's state (uint64), p the twin's Bouc–Wen
    parameters. ``Driver.twin_arrays`` offers them to the loop's compiled tick."""

    ps: np.ndarray
    C: np.ndarray
    ring: np.ndarray
    noise: np.ndarray
    nstate: np.ndarray
    p: np.ndarray


@dataclass(frozen=True)
class Capabilities:
    """What a driver can do. voltage_range_v: (min, max) [V] it accepts on write."""

    voltage_range_v: tuple[float, float]
    max_tick_rate_hz: float
    safe_voltage_v: float = 0.0
    hardware_clock: bool = False  # wait_tick() paces the loop from the device's sample clock
    sweep: bool = False  # sweep(frequencies_hz) for the excitation frequency
    acquire: bool = False  # acquire(waveform_v, rate_hz) for identification data
    sensor_delay_s: float = 0.0  # the sensor's latency, when the driver knows it
    hardware_watchdog: bool = False  # the device drives the safe output by itself when not petted
    watchdog_timeout_s: float | None = None  # how long the device waits for a pet before it goes safe [s]


@dataclass(frozen=True)
class SweepResult:
    """Displacement magnitude per excitation frequency (the seed's Fig. 4). Shapes (F,)."""

    frequency_hz: np.ndarray
    magnitude_nm: np.ndarray
    drive_amplitude_v: float


@dataclass(frozen=True)
class Acquisition:
    """A calibration block: sample times t_s, applied voltages voltage_v, measured position_nm (N,)."""

    t_s: np.ndarray
    voltage_v: np.ndarray
    position_nm: np.ndarray


class State(enum.Enum):
    CLOSED = "closed"
    OPEN = "open"
    STARTED = "started"


_CLOSED, _STARTED = State.CLOSED, State.STARTED  # read per tick: an enum member read from its class makes an object


class Driver(abc.ABC):
    """Base of every driver. Subclasses implement the ``_``-prefixed hooks; the public methods
    enforce the lifecycle around them."""

    name: ClassVar[str] = "driver"

    def __init__(self) -> None:
        self.state = State.CLOSED
        self.position_nm = math.nan  # the last reading [nm] (NaN when there is none)
        self.measured_at_s = math.nan  # when it was taken [s]
        self.voltage_v = math.nan  # the output last applied [V] (NaN until the driver knows it)
        self.last_error = ""  # the device's own words for its last error
        self._capabilities: Capabilities | None = None
        self._v_lo = self._v_hi = 0.0

    @property
    def capabilities(self) -> Capabilities:
        """What ``open`` declared (kept after ``close``). ``LifecycleError`` before the first ``open``."""
        caps = self._capabilities
        if caps is None:
            raise LifecycleError(f"{self.name}: no capabilities before open(): the driver was never opened")
        return caps

    @property
    def excitation_hz(self) -> float | None:
        """The excitation frequency [Hz] where the driver has one (a resonant drive), else None."""
        return None

    # -- lifecycle ------------------------------------------------------------------------
    def open(self, config: Mapping[str, Any] | None = None) -> Capabilities:
        """Validate ``config``, connect, and return the declared capabilities."""
        self._require(State.CLOSED, "open")
        caps = self._open(dict(config or {}))
        lo, hi = caps.voltage_range_v
        if not (lo <= caps.safe_voltage_v <= hi):
            raise DriverConfigError(
                f"safe_voltage_v = {caps.safe_voltage_v} outside voltage range [{lo}, {hi}]")
        self._capabilities = caps
        self._v_lo, self._v_hi = float(lo), float(hi)
        self.state = State.OPEN
        return caps

    def start(self) -> None:
        """Arm the output; from now on write() drives it."""
        self._require(State.OPEN, "start")
        self._start()
        self.state = State.STARTED

    def stop(self) -> None:
        """Drive the safe output and disarm."""
        self._require(State.STARTED, "stop")
        self._stop(self.capabilities.safe_voltage_v)
        self.state = State.OPEN

    def close(self) -> None:
        """Release the device; stops it first if it is started. Closing twice is harmless."""
        if self.state is State.STARTED:
            self.stop()
        if self.state is State.OPEN:
            self._close()
        self.state = State.CLOSED

    def recover(self) -> None:
        """Leave a FAULT: drive the safe output and clear what the device latched (the reset that
        FAULT promises). Needs a started driver; raises ``LifecycleError`` otherwise, and the
        driver's own error when the device cannot be recovered."""
        self._require_started("recover")
        self._recover(self.capabilities.safe_voltage_v)
        self.last_error = ""

    def bind_stage(self, axis: str, peers: Mapping[str, Driver]) -> None:  # noqa: B027 - a default that does nothing
        """Join a stage: this driver is axis ``axis`` and ``peers`` is every axis of the stage by
        name (this driver included), in the loop's tick order. Called once by the loop process
        after every axis's driver is opened (all of them before any is started) and started,
        before the first tick; in each tick the peers then all read, in that order, and then all
        write, in that order, on the same (t, dt) (docs/driver.md#a-stage-the-order-of-the-calls).

        The default does nothing: real hardware needs nothing, its axes couple physically. A
        driver that couples its axes in software (the sim's ``coupling``) resolves its peers here,
        once, so that a tick does no look-up, and raises ``DriverConfigError`` when its config
        names a peer that is not in ``peers`` (the message names it and lists the stage's axes).
        """

    # -- the compiled tick (optional) ---------------------------------------------------------
    def twin_arrays(self) -> TwinArrays | None:
        """A driver whose plant is piezod.model's compiled twin (the sim) returns its arrays: the
        loop's compiled tick then reads and writes it inside one compiled call for every axis
        (``piezod.runtime.compiled``, whenever ``ps[SIMPLE]`` and ``ps[STARTED]`` say the twin is on
        its plain path). None (the default): the tick calls ``read`` and ``write``."""
        return None

    def adopt_twin_arrays(self, arrays: TwinArrays) -> None:
        """Use ``arrays`` (same shapes as ``twin_arrays``'s; their contents copied in) from now on."""
        raise UnsupportedError(f"{self.name}: not a compiled twin")

    def twin_mirror(self) -> Callable[[], None] | None:
        """What the compiled tick calls after a tick it wrote inside (a twin's output register
        outside the process, kept in step with the drive), or None."""
        return None

    @classmethod
    def safe_output(cls, config: Mapping[str, Any] | None = None) -> float:
        """The recovery path after the process that held the device died: a fresh instance opens
        the device, drives the safe output and closes it. Returns the safe voltage [V]."""
        drv = cls()
        safe_v = drv.open(config).safe_voltage_v
        try:
            drv._force_safe(safe_v)
        finally:
            drv.close()
        return safe_v

    def __enter__(self) -> Driver:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- per tick ---------------------------------------------------------------------------
    def read(self, t: float, dt: float) -> TickResult:
        """Sample the sensor at time t [s]; leaves position_nm [nm] and measured_at_s [s]."""
        if self.state is _CLOSED:
            return error(Reason.NOT_STARTED)
        return self._read(t, dt)

    def write(self, t: float, dt: float, voltage_v: float) -> TickResult:
        """Drive voltage_v [V] from time t [s] on. Refused unless started, finite and in range."""
        if self.state is not _STARTED:
            return error(Reason.NOT_STARTED)
        if not math.isfinite(voltage_v):
            return error(Reason.NON_FINITE_OUTPUT)
        if not self._v_lo <= voltage_v <= self._v_hi:
            return error(Reason.OUTPUT_OUT_OF_RANGE)
        return self._write(t, dt, voltage_v)

    @staticmethod
    def availability() -> str | None:
        """None when the driver can run on this host, else why not and how to fix it."""
        return None

    def wait_tick(self) -> float:
        """Block until the device's next sample clock edge; return its time [s]."""
        raise UnsupportedError(f"driver {self.name!r} has no hardware clock")

    # -- calibration ------------------------------------------------------------------------
    def sweep(self, frequencies_hz: ArrayLike, drive_amplitude_v: float) -> SweepResult:
        raise UnsupportedError(f"driver {self.name!r} cannot sweep the excitation frequency")

    def acquire(self, waveform_v, rate_hz: float) -> Acquisition:
        raise UnsupportedError(f"driver {self.name!r} cannot acquire a block")

    # -- hooks ------------------------------------------------------------------------------
    @abc.abstractmethod
    def _open(self, config: dict[str, Any]) -> Capabilities: ...

    @abc.abstractmethod
    def _start(self) -> None: ...

    @abc.abstractmethod
    def _stop(self, safe_voltage_v: float) -> None: ...

    @abc.abstractmethod
    def _close(self) -> None: ...

    @abc.abstractmethod
    def _read(self, t: float, dt: float) -> TickResult: ...

    def _recover(self, safe_voltage_v: float) -> None:
        """Clear a device fault (default: stop and start again, which drives the safe output)."""
        self._stop(safe_voltage_v)
        self._start()

    def _force_safe(self, safe_voltage_v: float) -> None:
        """Drive the safe output on a just-opened device (default: start, then stop)."""
        self._start()
        self._stop(safe_voltage_v)

    @abc.abstractmethod
    def _write(self, t: float, dt: float, voltage_v: float) -> TickResult: ...

    def _require(self, state: State, action: str) -> None:
        if self.state is not state:
            raise LifecycleError(
                f"{self.name}: {action}() needs state {state.value}, driver is {self.state.value}")

    def _require_started(self, action: str) -> None:
        self._require(State.STARTED, action)


def config_error(driver: str, exc: Any) -> DriverConfigError:
    """A pydantic ValidationError on a driver's config as a DriverConfigError naming the field:
    ``<driver> driver config: <field.path>: <constraint>``."""
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"]) or "config"
    return DriverConfigError(f"{driver} driver config: {loc}: {err['msg']}")


def available_drivers() -> dict[str, metadata.EntryPoint]:
    """The installed drivers by name (entry-point group ``piezod.drivers``)."""
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def driver_class(name: str) -> type[Driver]:
    """Load the driver class registered as ``name``; unknown names list the installed ones."""
    eps = available_drivers()
    if name not in eps:
        known = ", ".join(sorted(eps)) or "none"
        raise DriverNotFoundError(f"unknown driver {name!r}; installed drivers: {known}")
    cls = eps[name].load()
    if not (isinstance(cls, type) and issubclass(cls, Driver)):
        raise DriverNotFoundError(f"entry point {name!r} ({eps[name].value}) is not a piezod.driver.Driver")
    return cls


def create_driver(name: str) -> Driver:
    return driver_class(name)()


def describe_drivers() -> dict[str, str]:
    """Every installed driver: "available", or why it cannot run here (e.g. a missing extra)."""
    out = {}
    for name in sorted(available_drivers()):
        try:
            why = driver_class(name).availability()
        except Exception as exc:  # noqa: BLE001 - a broken plug-in must not hide the others
            why = f"cannot be loaded: {exc}"
        out[name] = "available" if why is None else f"unavailable: {why}"
    return out
