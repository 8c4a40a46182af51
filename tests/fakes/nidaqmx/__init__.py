"""A fake ``nidaqmx`` package for tests: the library's surface that piezod_nidaqmx uses, behaving
like it at the boundary (channel setup recorded, hardware-timed single point paced by a sample
clock, AO limits enforced by the task, NI-DAQmx error codes), over a simulated plate.

Put ``tests/fakes`` on sys.path (or PYTHONPATH for a subprocess) so that ``import nidaqmx`` finds
it. Settings for a subprocess: FAKE_NIDAQMX_DEVICES (comma list, default Dev1), FAKE_NIDAQMX_LATE_AT
(a tick index whose AI read is late), FAKE_NIDAQMX_NM_PER_V (the plate's output scale, default 100).
"""

from __future__ import annotations

import os
import time

import numpy as np

from nidaqmx import constants, errors, system  # noqa: F401  (the submodules the driver imports)
from nidaqmx.errors import DaqError

CALLS: list[tuple] = []  # every configuration call, in order: what the tests inspect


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


PLATE: FakePlate | None = None
BUFFERED_AO: list[float] | None = None
LATE_AT = {int(v) for v in os.environ.get("FAKE_NIDAQMX_LATE_AT", "").split(",") if v}


def plate() -> FakePlate:
    global PLATE
    if PLATE is None:
        PLATE = FakePlate()
    return PLATE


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
        global BUFFERED_AO
        phys, lo, hi = self.channel
        values = list(data) if isinstance(data, list | tuple) else [data]
        for v in values:
            if not (lo - 1e-12 <= v <= hi + 1e-12):
                raise DaqError(f"Attempted writing analog data that is too large or too small.\nChannel: {phys}\n"
                               f"Value: {v}\nLimits: {lo} to {hi}", -200561, self.name)
        if len(values) > 1 or auto_start is False and self.mode == constants.AcquisitionType.FINITE:
            BUFFERED_AO = values
            CALLS.append((self.name, "write_buffer", len(values)))
            return len(values)
        plate().drive(float(values[0]))
        return 1

    def read(self, number_of_samples_per_channel=None, timeout=10.0):
        if number_of_samples_per_channel is not None and self.mode == constants.AcquisitionType.FINITE:
            out = []
            for v in BUFFERED_AO or []:
                plate().drive(v)
                out.append(plate().ai_volts())
            return out
        if self.mode == constants.AcquisitionType.HW_TIMED_SINGLE_POINT and self.started:
            deadline = self.t0 + self.k / self.rate
            late = self.k in LATE_AT
            self.k += 1
            if late:
                raise DaqError("Wait for next sample clock detected one or more missed sample clocks since the "
                               "last call to Wait For Next Sample Clock which indicates that your program is not "
                               "keeping up with the sample clock.", -209802, self.name)
            while time.monotonic() < deadline:  # the hardware clock: block until the edge
                time.sleep(max(0.0, min(deadline - time.monotonic() - 5e-5, 1e-3)))
        v = plate().ai_volts()
        lo, hi = self.channel[1], self.channel[2]
        return float(min(max(v, lo), hi))


Task = FakeTask

