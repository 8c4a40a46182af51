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
FAKE_NIDAQMX_NO_AO_WATCHDOG (devices without a watchdog; see ``nidaqmx.system.watchdog``).

In-process knobs: ``clock`` (the fake hardware's time base [s], time.monotonic; replace it to move
time by hand), ``skip(seconds)``, ``ao_pin_v(physical_channel)`` (the pin's volts now, after the
watchdog timers had their say), ``AO_PINS``, ``PLATE``, ``CALLS``, ``LATE_AT``, ``LATE_WRITE_AT``.
"""

from __future__ import annotations

import os
import time

import numpy as np

from nidaqmx import constants, errors, system  # noqa: F401  (the submodules the driver imports)
from nidaqmx.errors import DaqError

CALLS: list[tuple] = []  # every configuration call, in order: what the tests inspect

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

    def __init__(self) -> None:
        from piezod.model import kernels
        from piezod.model.profile import load_profile

        self.kernels = kernels
        self.p = load_profile("lab-plate").params.as_array()
        self.params = load_profile("lab-plate").params
        self.x = 0.0
        self.z = 0.0
        self.nm_per_v = float(os.environ.get("FAKE_NIDAQMX_NM_PER_V", "100"))
        self.rng = np.random.default_rng(0)

    def drive(self, pin_v: float) -> None:
        self.z = self.kernels.advance(self.p, self.z, pin_v - self.x, 1e-8)
        self.x = pin_v

    def ai_volts(self) -> float:
        y = float(self.params.output_nm(self.x, self.z))
        return (y + 0.3 * self.rng.standard_normal()) / self.nm_per_v


def _indices(var: str) -> set[int]:
    return {int(v) for v in os.environ.get(var, "").split(",") if v}


PLATE: FakePlate | None = None
AO_PINS: dict[str, float] = {}  # each AO pin's volts, by physical channel
BUFFERED_AO: list[float] | None = None
BUFFERED_CHANNEL = ""
BUFFERED_POS = 0
LATE_AT = _indices("FAKE_NIDAQMX_LATE_AT")
LATE_WRITE_AT = _indices("FAKE_NIDAQMX_LATE_WRITE_AT")
STALL_AT = _indices("FAKE_NIDAQMX_STALL_AT")
STALL_S = float(os.environ.get("FAKE_NIDAQMX_STALL_S", "1.0"))


def plate() -> FakePlate:
    global PLATE
    if PLATE is None:
        PLATE = FakePlate()
    return PLATE


def set_ao(physical_channel: str, pin_v: float) -> None:
    """The pin changes (a write, or a watchdog's expiration state); the plate follows it."""
    AO_PINS[physical_channel] = pin_v
    plate().drive(pin_v)


def ao_pin_v(physical_channel: str) -> float:
    """The pin's volts now: what the device holds after its watchdog timer had its say."""
    system.watchdog.settle()
    return AO_PINS.get(physical_channel, float("nan"))


class _Channels:
    def __init__(self, task, kind):
        self.task, self.kind = task, kind

    def add_ai_voltage_chan(self, physical_channel, terminal_config=None, min_val=-5.0, max_val=5.0, **kw):
        self._add(physical_channel, min_val, max_val, terminal_config)

    def add_ao_voltage_chan(self, physical_channel, min_val=-10.0, max_val=10.0, **kw):
        self._add(physical_channel, min_val, max_val, None)

    def _add(self, phys, lo, hi, terminal):
        dev = phys.split("/")[0]
        if dev not in system.device_names():
            raise DaqError(f"Device identifier is invalid.\nDevice Specified: {dev}", -200220, self.task.name)
        self.task.channel = (phys, lo, hi)
        CALLS.append((self.task.name, f"add_{self.kind}_voltage_chan", phys, lo, hi, terminal))


class _Timing:
    def __init__(self, task):
        self.task = task

    def cfg_samp_clk_timing(self, rate, source="", active_edge=None, sample_mode=constants.AcquisitionType.FINITE,
                            samps_per_chan=1000):
        self.task.rate, self.task.mode = rate, sample_mode
        CALLS.append((self.task.name, "cfg_samp_clk_timing", rate, source, sample_mode, samps_per_chan))


class _StartTrigger:
    def __init__(self, task):
        self.task = task

    def cfg_dig_edge_start_trig(self, trigger_source, trigger_edge=None):
        CALLS.append((self.task.name, "cfg_dig_edge_start_trig", trigger_source))


class _Triggers:
    def __init__(self, task):
        self.start_trigger = _StartTrigger(task)


class FakeTask:
    """nidaqmx.Task as piezod uses it."""

    def __init__(self, new_task_name=""):
        self.name = new_task_name
        self.ai_channels = _Channels(self, "ai")
        self.ao_channels = _Channels(self, "ao")
        self.timing = _Timing(self)
        self.triggers = _Triggers(self)
        self.channel = None
        self.rate = None
        self.mode = None
        self.started = False
        self.k = 0
        self.t0 = 0.0
        CALLS.append((self.name, "Task"))

    def start(self):
        self.started = True
        self.k = 0
        self.t0 = time.monotonic()
        CALLS.append((self.name, "start"))

    def stop(self):
        self.started = False
        CALLS.append((self.name, "stop"))

    def close(self):
        CALLS.append((self.name, "close"))

    def write(self, data, auto_start=True, timeout=10.0):
        global BUFFERED_AO, BUFFERED_CHANNEL, BUFFERED_POS
        phys, lo, hi = self.channel
        values = list(data) if isinstance(data, list | tuple) else [data]
        for v in values:
            if not (lo - 1e-12 <= v <= hi + 1e-12):
                raise DaqError(f"Attempted writing analog data that is too large or too small.\nChannel: {phys}\n"
                               f"Value: {v}\nLimits: {lo} to {hi}", -200561, self.name)
        if len(values) > 1 or auto_start is False and self.mode == constants.AcquisitionType.FINITE:
            BUFFERED_AO, BUFFERED_CHANNEL, BUFFERED_POS = values, phys, 0
            CALLS.append((self.name, "write_buffer", len(values)))
            return len(values)
        if self.mode == constants.AcquisitionType.HW_TIMED_SINGLE_POINT and self.started:
            late = self.k in LATE_WRITE_AT
            self.k += 1
            if late:
                raise DaqError("DAQmx Write did not complete before the arrival of the next sample clock which "
                               "indicates that your program is not keeping up with the hardware clock.", -209801,
                               self.name)
        if system.watchdog.guarded_and_expired(phys):
            raise DaqError(f"Write failed, because the watchdog timer expired.\nChannel: {phys}", -200678, self.name)
        set_ao(phys, float(values[0]))
        return 1

    def read(self, number_of_samples_per_channel=None, timeout=10.0):
        global BUFFERED_POS
        if number_of_samples_per_channel is not None and self.mode == constants.AcquisitionType.FINITE:
            # the buffered AO and AI share the sample clock; the block takes its duration on the
            # hardware's time, during which an expired watchdog holds the AO at its expiration state
            block = (BUFFERED_AO or [])[BUFFERED_POS:BUFFERED_POS + number_of_samples_per_channel]
            BUFFERED_POS += len(block)
            out = []
            for v in block:
                skip(1.0 / self.rate)
                if not system.watchdog.guarded_and_expired(BUFFERED_CHANNEL):
                    set_ao(BUFFERED_CHANNEL, v)
                out.append(plate().ai_volts())
            return out
        if self.mode == constants.AcquisitionType.HW_TIMED_SINGLE_POINT and self.started:
            deadline = self.t0 + self.k / self.rate
            late = self.k in LATE_AT
            if self.k in STALL_AT:
                skip(STALL_S)
            self.k += 1
            if late:
                raise DaqError("Wait for next sample clock detected one or more missed sample clocks since the "
                               "last call to Wait For Next Sample Clock which indicates that your program is not "
                               "keeping up with the sample clock.", -209802, self.name)
            while time.monotonic() < deadline:  # the hardware clock: block until the edge
                time.sleep(max(0.0, min(deadline - time.monotonic() - 5e-5, 1e-3)))
        system.watchdog.settle()
        v = plate().ai_volts()
        lo, hi = self.channel[1], self.channel[2]
        return float(min(max(v, lo), hi))


Task = FakeTask

