"""A fake ``nidaqmx`` package for tests: the library's surface that piezod_nidaqmx uses, behaving
like it at the boundary (channel setup recorded, hardware-timed single point paced by a sample
clock, AO limits enforced by the task, a watchdog timer per device, NI-DAQmx error codes), over a
simulated plate.

Put ``tests/fakes`` on sys.path (or PYTHONPATH for a subprocess) so that ``import nidaqmx`` finds
it. Settings for a subprocess: FAKE_NIDAQMX_DEVICES (comma list, default Dev1), FAKE_NIDAQMX_LATE_AT
(tick indices whose AI read is late), FAKE_NIDAQMX_LATE_WRITE_AT (indices of hardware-timed AO
writes that are late), FAKE_NIDAQMX_NM_PER_V (the plate's output scale, default 100),
FAKE_NIDAQMX_STALL_AT / FAKE_NIDAQMX_STALL_S (at those AI sample indices the host "stalls" for
STALL_S seconds, default 1, on the watchdog's clock: nothing sleeps), FAKE_NIDAQMX_NO_WATCHDOG and
FAKE_NIDAQMX_NO_AO_WATCHDOG (devices without a watchdog; see ``nidaqmx.system.watchdog``),
FAKE_NIDAQMX_NO_RUNTIME (the package without the NI-DAQmx runtime: ``System()``, ``Task()`` and
``WatchdogTask()`` raise ``DaqNotFoundError``), FAKE_NIDAQMX_NO_HWTSP (see ``nidaqmx.system``).

In-process knobs: ``clock`` (the fake hardware's time base [s], time.monotonic; replace it to move
time by hand), ``skip(seconds)``, ``ao_pin_v(physical_channel)`` (the pin's volts now, after the
watchdog timers had their say), ``AO_PINS``, ``PLATES``, ``plate(k)``, ``CALLS``, ``IO``, ``LATE_AT``,
``LATE_WRITE_AT``.

A task may hold several channels, as a real one: ``read()`` of n AI channels returns n values (one
sample each), ``write`` of a list of n values to n AO channels writes one sample to each. Plate k
sits between the AO and the AI channels whose names end in k (ao1 drives the plate ai1 reads), so
the axes of a stage on one device each have a plate of their own. ``IO`` counts each task's
single-point reads and writes (``IO[task, "read"]``): how many calls a tick made.

The rest mirrors the real package (nidaqmx 1.7.0): the same modules, and in them the same names,
classes, methods (with the real signatures, defaults included), properties and enum members, so
that what the driver meets here is what it meets on a lab PC. A class the real package builds
itself and does not export (a task's channel collections, timing, triggers; a system's device
collection) has its real name with a leading underscore and is returned by a property annotated
with it. Every other name a fake module defines is in its ``FAKE_ONLY``.
tests/drivers/test_nidaqmx_conformance.py holds all of this to the real package.
"""

from __future__ import annotations

import os
import time
import weakref

import numpy as np

from nidaqmx import constants, error_codes, errors, system, types  # noqa: F401  (the real package's submodules)
from nidaqmx.error_codes import DAQmxErrors as _E
from nidaqmx.errors import DaqError

FAKE_ONLY = ("CALLS", "IO", "RUNNING", "clock", "SKIPPED_S", "now_s", "skip", "FakePlate", "PLATES", "AO_PINS",
             "BUFFERED_AO", "BUFFERED_CHANNEL", "BUFFERED_POS", "LATE_AT", "LATE_WRITE_AT", "STALL_AT", "STALL_S",
             "plate", "set_ao", "ao_pin_v")

CALLS: list[tuple] = []  # every configuration call, in order: what the tests inspect
IO: dict[tuple[str, str], int] = {}  # (task, "read" | "write") → how many single-point calls

clock = time.monotonic  # the fake hardware's time base [s]: what the watchdog timers run on
SKIPPED_S = 0.0  # time [s] the fake passed without sleeping (buffered reads, injected stalls)


def now_s() -> float:
    """The fake hardware's time [s]."""
    return clock() + SKIPPED_S


def skip(seconds: float) -> None:
    """Let ``seconds`` pass on the hardware's time without sleeping (a stall, a buffered block)."""
    global SKIPPED_S
    SKIPPED_S += seconds


class FakePlate:
    """The piezo plate behind the DAQ: lab-plate's Bouc–Wen model from AO pin volts to nm, read
    back as volts at nm_per_v, with 0.3 nm of seeded noise."""

    def __init__(self, seed: int = 0) -> None:
        from piezod.model import kernels
        from piezod.model.profile import load_profile

        self.kernels = kernels
        self.p = load_profile("lab-plate").params.as_array()
        self.params = load_profile("lab-plate").params
        self.x = 0.0
        self.z = 0.0
        self.nm_per_v = float(os.environ.get("FAKE_NIDAQMX_NM_PER_V", "100"))
        self.rng = np.random.default_rng(seed)

    def drive(self, pin_v: float) -> None:
        self.z = self.kernels.advance(self.p, self.z, pin_v - self.x, 1e-8)
        self.x = pin_v

    def ai_volts(self) -> float:
        y = float(self.params.output_nm(self.x, self.z))
        return (y + 0.3 * self.rng.standard_normal()) / self.nm_per_v


def _indices(var: str) -> set[int]:
    return {int(v) for v in os.environ.get(var, "").split(",") if v}


PLATES: dict[int, FakePlate] = {}  # plate k: between the channels whose names end in k
# (device, "ai" | "ao") → the started timed task that holds that engine; weak: a task nobody holds
# any more (its process died) holds nothing
RUNNING: weakref.WeakValueDictionary[tuple[str, str], Task] = weakref.WeakValueDictionary()
AO_PINS: dict[str, float] = {}  # each AO pin's volts, by physical channel
BUFFERED_AO: list[float] | None = None
BUFFERED_CHANNEL = ""
BUFFERED_POS = 0
LATE_AT = _indices("FAKE_NIDAQMX_LATE_AT")
LATE_WRITE_AT = _indices("FAKE_NIDAQMX_LATE_WRITE_AT")
STALL_AT = _indices("FAKE_NIDAQMX_STALL_AT")
STALL_S = float(os.environ.get("FAKE_NIDAQMX_STALL_S", "1.0"))


def plate(k: int = 0) -> FakePlate:
    """Plate k (seeded k), made at its first use."""
    if k not in PLATES:
        PLATES[k] = FakePlate(seed=k)
    return PLATES[k]


def _plate_of(physical_channel: str) -> FakePlate:
    digits = physical_channel[len(physical_channel.rstrip("0123456789")):]
    return plate(int(digits or 0))


def set_ao(physical_channel: str, pin_v: float) -> None:
    """The pin changes (a write, or a watchdog's expiration state); its plate follows it."""
    AO_PINS[physical_channel] = pin_v
    _plate_of(physical_channel).drive(pin_v)


def ao_pin_v(physical_channel: str) -> float:
    """The pin's volts now: what the device holds after its watchdog timer had its say."""
    system.watchdog.settle()
    return AO_PINS.get(physical_channel, float("nan"))


class UnsetNumSamplesSentinel:  # the real defaults of Task.read and Task.write, by their class names
    pass


class UnsetAutoStartSentinel:
    pass


_NUM_SAMPLES_UNSET = UnsetNumSamplesSentinel()
_AUTO_START_UNSET = UnsetAutoStartSentinel()
del UnsetNumSamplesSentinel, UnsetAutoStartSentinel


class _AIChannelCollection:
    def __init__(self, task):
        self._task = task

    def add_ai_voltage_chan(self, physical_channel, name_to_assign_to_channel="",
                            terminal_config=constants.TerminalConfiguration.DEFAULT, min_val=-5.0, max_val=5.0,
                            units=constants.VoltageUnits.VOLTS, custom_scale_name=""):
        _add_channel(self._task, "ai", physical_channel, min_val, max_val, terminal_config)


class _AOChannelCollection:
    def __init__(self, task):
        self._task = task

    def add_ao_voltage_chan(self, physical_channel, name_to_assign_to_channel="", min_val=-10.0, max_val=10.0,
                            units=constants.VoltageUnits.VOLTS, custom_scale_name=""):
        _add_channel(self._task, "ao", physical_channel, min_val, max_val, None)


def _add_channel(task, kind, phys, lo, hi, terminal):
    dev = phys.split("/")[0]
    if dev not in system.device_names():
        raise DaqError(f"Device identifier is invalid.\nDevice Specified: {dev}", _E.INVALID_DEVICE_ID, task.name)
    task._channels.append((phys, lo, hi))
    CALLS.append((task.name, f"add_{kind}_voltage_chan", phys, lo, hi, terminal))


class _Timing:
    def __init__(self, task):
        self._task = task

    def cfg_samp_clk_timing(self, rate, source="", active_edge=constants.Edge.RISING,
                            sample_mode=constants.AcquisitionType.FINITE, samps_per_chan=1000):
        phys = self._task._channels[0][0]
        if sample_mode not in system.Device(phys.split("/")[0]).ai_samp_modes:
            raise DaqError(f"Requested value is not a supported value for this property. The property value may be "
                           f"invalid because it conflicts with another property.\nProperty: DAQmx_SampQuant_SampMode\n"
                           f"Requested Value: {sample_mode.name}\nChannel Name: {phys}", _E.INVALID_ATTRIBUTE_VALUE,
                           self._task.name)
        self._task._rate, self._task._mode = rate, sample_mode
        CALLS.append((self._task.name, "cfg_samp_clk_timing", rate, source, sample_mode, samps_per_chan))


class _StartTrigger:
    def __init__(self, task):
        self._task = task

    def cfg_dig_edge_start_trig(self, trigger_source, trigger_edge=constants.Edge.RISING):
        CALLS.append((self._task.name, "cfg_dig_edge_start_trig", trigger_source))


class _Triggers:
    def __init__(self, task):
        self._start_trigger = _StartTrigger(task)

    @property
    def start_trigger(self) -> _StartTrigger:
        return self._start_trigger


class _InStream:
    """A task's read stream: what nidaqmx.stream_readers build on."""

    def __init__(self, task):
        self._task = task


class _OutStream:
    """A task's write stream: what nidaqmx.stream_writers build on."""

    def __init__(self, task):
        self._task = task


class Task:
    """nidaqmx.Task as piezod uses it."""

    def __init__(self, new_task_name="", *, grpc_options=None):
        system.require_runtime()
        self._name = new_task_name
        self._ai_channels = _AIChannelCollection(self)
        self._ao_channels = _AOChannelCollection(self)
        self._timing = _Timing(self)
        self._triggers = _Triggers(self)
        self._channels: list[tuple[str, float, float]] = []  # (physical channel, min, max), in order
        self._in_stream = _InStream(self)
        self._out_stream = _OutStream(self)
        self._rate = None
        self._mode = None
        self._started = False
        self._k = 0
        self._t0 = 0.0
        CALLS.append((self._name, "Task"))

    @property
    def name(self):
        return self._name

    @property
    def ai_channels(self) -> _AIChannelCollection:
        return self._ai_channels

    @property
    def ao_channels(self) -> _AOChannelCollection:
        return self._ao_channels

    @property
    def in_stream(self) -> _InStream:
        return self._in_stream

    @property
    def out_stream(self) -> _OutStream:
        return self._out_stream

    @property
    def timing(self) -> _Timing:
        return self._timing

    @property
    def triggers(self) -> _Triggers:
        return self._triggers

    def start(self):
        kind = self._kind()
        if self._mode is not None and kind is not None:
            # one AI and one AO timing engine per device: a second timed task of a kind is refused
            dev = self._channels[0][0].split("/")[0]
            busy = RUNNING.get((dev, kind))
            if busy is not None and busy is not self and busy._started:
                raise DaqError("The specified resource is reserved. The operation could not be completed as "
                               f"specified.\nTask Name: {self._name}", _E.PAL_RESOURCE_RESERVED, self._name)
            RUNNING[dev, kind] = self
        self._started = True
        self._k = 0
        self._t0 = time.monotonic()
        CALLS.append((self._name, "start"))

    def _kind(self) -> str | None:
        """"ai" or "ao" by the task's channels (None: no channel yet)."""
        if not self._channels:
            return None
        return "ai" if self._channels[0][0].rsplit("/", 1)[-1].startswith("ai") else "ao"

    def stop(self):
        self._started = False
        CALLS.append((self._name, "stop"))

    def close(self):
        self._started = False
        CALLS.append((self._name, "close"))

    def write(self, data, auto_start=_AUTO_START_UNSET, timeout=10.0):
        global BUFFERED_AO, BUFFERED_CHANNEL, BUFFERED_POS
        chans = self._channels
        if len(chans) > 1:  # as the real package: a list of one value per channel is one sample each
            values = [float(v) for v in data] if isinstance(data, list | tuple | np.ndarray) else [data]
            if len(values) != len(chans) or isinstance(data, list | tuple) and isinstance(data[0], list | tuple):
                if len(values) == len(chans):  # a block per channel: not what piezod writes
                    raise RuntimeError("fake nidaqmx: a buffered write to several channels is not modelled")
                raise DaqError("Write cannot be performed, because the number of channels in the data does not "
                               "match the number of channels in the task.\n\nNumber of Channels in Task: "
                               f"{len(chans)}\nNumber of Channels in Data: {len(values)}",
                               _E.WRITE_NUM_CHANS_MISMATCH, self._name)
        else:
            values = list(data) if isinstance(data, list | tuple) else [data]
        phys, lo, hi = chans[0]
        if auto_start is _AUTO_START_UNSET:  # as the real package: a block waits for start(), a sample does not
            auto_start = len(values) == 1 or len(chans) > 1
        self._check_limits(values)
        phys = chans[0][0]
        if len(chans) == 1 and (len(values) > 1 or auto_start is False and
                                self._mode == constants.AcquisitionType.FINITE):
            BUFFERED_AO, BUFFERED_CHANNEL, BUFFERED_POS = values, phys, 0
            CALLS.append((self._name, "write_buffer", len(values)))
            return len(values)
        return self._write_point(values)

    def _write_point(self, values: list[float]) -> int:
        """One sample to every AO channel (limits checked by the caller)."""
        chans = self._channels
        IO[self._name, "write"] = IO.get((self._name, "write"), 0) + 1
        if self._mode == constants.AcquisitionType.HW_TIMED_SINGLE_POINT and self._started:
            late = self._k in LATE_WRITE_AT
            self._k += 1
            if late:
                raise DaqError("DAQmx Write did not complete before the arrival of the next sample clock which "
                               "indicates that your program is not keeping up with the hardware clock.",
                               _E.WRITE_NOT_COMPLETE_BEFORE_SAMP_CLK, self._name)
        for phys, _, _ in chans:
            if system.watchdog.guarded_and_expired(phys):
                raise DaqError(f"Write failed, because the watchdog timer expired.\nChannel: {phys}",
                               _E.WRITE_FAILED_BECAUSE_WATCHDOG_EXPIRED, self._name)
        for (phys, _, _), v in zip(chans, values, strict=True):
            set_ao(phys, float(v))
        return 1

    def _check_limits(self, values: list[float]) -> None:
        chans = self._channels
        limits = chans if len(chans) > 1 else chans * len(values)
        for (phys, lo, hi), v in zip(limits, values, strict=True):
            if not (lo - 1e-12 <= v <= hi + 1e-12):
                raise DaqError(f"Attempted writing analog data that is too large or too small.\nChannel: {phys}\n"
                               f"Value: {v}\nLimits: {lo} to {hi}", _E.INVALID_AO_DATA_WRITE, self._name)

    def read(self, number_of_samples_per_channel=_NUM_SAMPLES_UNSET, timeout=10.0):
        global BUFFERED_POS
        n = number_of_samples_per_channel
        if n is not _NUM_SAMPLES_UNSET and self._mode == constants.AcquisitionType.FINITE:
            # the buffered AO and AI share the sample clock; the block takes its duration on the
            # hardware's time, during which an expired watchdog holds the AO at its expiration state
            block = (BUFFERED_AO or [])[BUFFERED_POS:BUFFERED_POS + n]
            BUFFERED_POS += len(block)
            out = []
            for v in block:
                skip(1.0 / self._rate)
                if not system.watchdog.guarded_and_expired(BUFFERED_CHANNEL):
                    set_ao(BUFFERED_CHANNEL, v)
                out.append(_plate_of(self._channels[0][0]).ai_volts())
            return out
        out = self._read_point()
        return out[0] if len(out) == 1 else out

    def _read_point(self) -> list[float]:
        """One sample of every AI channel (hardware-timed single point: at the next clock edge)."""
        if self._mode == constants.AcquisitionType.HW_TIMED_SINGLE_POINT and self._started:
            deadline = self._t0 + self._k / self._rate
            late = self._k in LATE_AT
            if self._k in STALL_AT:
                skip(STALL_S)
            self._k += 1
            if late:
                raise DaqError("Wait for next sample clock detected one or more missed sample clocks since the "
                               "last call to Wait For Next Sample Clock which indicates that your program is not "
                               "keeping up with the sample clock.", _E.WAIT_FOR_NEXT_SAMP_CLK_DETECTED_MISSED_SAMP_CLK,
                               self._name)
            while time.monotonic() < deadline:  # the hardware clock: block until the edge
                time.sleep(max(0.0, min(deadline - time.monotonic() - 5e-5, 1e-3)))
        IO[self._name, "read"] = IO.get((self._name, "read"), 0) + 1
        system.watchdog.settle()
        return [float(min(max(_plate_of(phys).ai_volts(), lo), hi)) for phys, lo, hi in self._channels]
