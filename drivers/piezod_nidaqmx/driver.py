"""NidaqmxDriver: a real DAQ (NI-DAQmx), registered as driver ``nidaqmx``.

Two tasks on one device: an AO task drives the amplitude input of the piezo amplifier or function
generator (the command x [V] of eq. 1, scaled and offset to the pin, the AO limits set in the task
so the hardware itself refuses beyond them), an AI task reads the vibrometer controller's
displacement output (nm/V from config).

Timing ``hw_single_point`` (default): both tasks run hardware-timed single-point on the AI sample
clock; ``wait_tick()`` is the AI read, which returns at the next sample clock edge, so the loop is
paced by the DAQ (``realtime.clock: driver``). A read or write that misses its sample clock is
NI-DAQmx error −209800…−209803: the next ``read()`` returns FAULT / DEVICE_FAULT and
``last_error`` holds NI's text; the daemon faults to the safe output. ``on_demand``: software-timed
reads and writes, for devices without hardware-timed single point (the real-time clock paces).

``acquire`` runs a finite buffered AO/AI pair, the AO started by the AI start trigger, so sample i
of the output and of the input share one clock. ``sweep`` is not supported: an AO amplitude input
cannot set a generator's frequency.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from piezod.driver import (
    OK,
    Acquisition,
    Capabilities,
    Driver,
    DriverConfigError,
    Reason,
    TickResult,
    error,
    fault,
)
from piezod_nidaqmx import daq
from piezod_nidaqmx.config import NidaqmxConfig, parse


class NidaqmxDriver(Driver):
    name = "nidaqmx"

    def __init__(self) -> None:
        super().__init__()
        self.config: NidaqmxConfig | None = None
        self.last_error = ""
        self.voltage_v = 0.0
        self._pending: TickResult = OK
        self._tick = 0
        self._ni = None
        self._ai = self._ao = None

    @staticmethod
    def availability() -> str | None:
        return daq.available()

    # -- lifecycle -------------------------------------------------------------------------------
    def _open(self, config: dict[str, Any]) -> Capabilities:
        cfg = parse(config)
        try:
            ni = daq.load()
        except ImportError as exc:
            raise DriverConfigError(f"nidaqmx driver: {exc}") from None
        names = [d.name for d in ni.system.System.local().devices]
        if cfg.device not in names:
            raise DriverConfigError(f"nidaqmx driver config: device: {cfg.device!r} not found; devices on this "
                                    f"host: {', '.join(names) or 'none'}")
        self.config, self._ni = cfg, ni
        const = ni.constants
        terminal = {"diff": const.TerminalConfiguration.DIFF, "rse": const.TerminalConfiguration.RSE,
                    "nrse": const.TerminalConfiguration.NRSE, "default": const.TerminalConfiguration.DEFAULT}
        try:
            self._ai = ni.Task(f"piezod-ai-{cfg.device}")
            self._ai.ai_channels.add_ai_voltage_chan(f"{cfg.device}/{cfg.ai_channel}",
                                                     terminal_config=terminal[cfg.ai_terminal],
                                                     min_val=cfg.ai_limits_v[0], max_val=cfg.ai_limits_v[1])
            self._ao = ni.Task(f"piezod-ao-{cfg.device}")
            self._ao.ao_channels.add_ao_voltage_chan(f"{cfg.device}/{cfg.ao_channel}",
                                                     min_val=cfg.ao_limits_v[0], max_val=cfg.ao_limits_v[1])
            if cfg.timing == "hw_single_point":
                mode = const.AcquisitionType.HW_TIMED_SINGLE_POINT
                self._ai.timing.cfg_samp_clk_timing(cfg.rate_hz, sample_mode=mode)
                self._ao.timing.cfg_samp_clk_timing(cfg.rate_hz, source=f"/{cfg.device}/ai/SampleClock",
                                                    sample_mode=mode)
            self._ao.write(self._to_pin(cfg.safe_voltage_v))
        except ni.errors.DaqError as exc:
            self._close()
            raise DriverConfigError(f"nidaqmx driver: {exc}") from None
        self.voltage_v = cfg.safe_voltage_v
        return Capabilities(voltage_range_v=cfg.voltage_range_v, max_tick_rate_hz=cfg.rate_hz,
                            safe_voltage_v=cfg.safe_voltage_v, hardware_clock=cfg.timing == "hw_single_point",
                            sweep=False, acquire=True, sensor_delay_s=cfg.sensor_delay_s)

    def _start(self) -> None:
        try:
            if self.config.timing == "hw_single_point":
                self._ao.start()
                self._ai.start()  # AO is clocked by the AI sample clock: start AI last
            self._tick = 0
        except self._ni.errors.DaqError as exc:
            raise DriverConfigError(f"nidaqmx driver: start: {exc}") from None

    def _stop(self, safe_voltage_v: float) -> None:
        try:
            self._ao.write(self._to_pin(safe_voltage_v))
            self.voltage_v = safe_voltage_v
        except self._ni.errors.DaqError as exc:
            self.last_error = str(exc)
        for task in (self._ai, self._ao):
            try:
                task.stop()
            except self._ni.errors.DaqError:
                pass

    def _close(self) -> None:
        for task in (self._ai, self._ao):
            if task is not None:
                try:
                    task.close()
                except Exception:  # noqa: BLE001 - closing what may be half open
                    pass
        self._ai = self._ao = None

    # -- per tick --------------------------------------------------------------------------------
    def _to_pin(self, voltage_v: float) -> float:
        c = self.config
        return c.ao_scale * voltage_v + c.ao_offset_v

    def _sample(self) -> None:
        """One AI read: in hardware-timed single point it returns at the next sample clock edge."""
        try:
            v = self._ai.read(timeout=self.config.timeout_s)
        except self._ni.errors.DaqError as exc:
            self.last_error = str(exc)
            self.position_nm = math.nan
            # a late sample in hardware-timed mode (or any other DAQmx error on read) ends control:
            # the loop faults to the safe output; last_error says what NI-DAQmx reported
            self._pending = fault(Reason.DEVICE_FAULT)
            return
        c = self.config
        self.position_nm = c.nm_per_v * float(v) + c.ai_offset_nm
        if not (c.ai_limits_v[0] < v < c.ai_limits_v[1]):
            self._pending = error(Reason.SENSOR_SATURATED)
        else:
            self._pending = OK

    def wait_tick(self) -> float:
        """Block until the DAQ's next sample clock edge (the AI read) and return its time [s]."""
        self._sample()
        t = self._tick / self.config.rate_hz
        self.measured_at_s = t
        self._tick += 1
        return t

    def _read(self, t: float, dt: float) -> TickResult:
        if self.config.timing != "hw_single_point" or self._tick == 0:
            self._sample()
            self.measured_at_s = t
        res, self._pending = self._pending, OK
        return res

    def _write(self, t: float, dt: float, voltage_v: float) -> TickResult:
        try:
            self._ao.write(self._to_pin(voltage_v))
        except self._ni.errors.DaqError as exc:
            self.last_error = str(exc)
            return fault(Reason.DEVICE_FAULT)
        self.voltage_v = voltage_v
        return OK

    # -- calibration -----------------------------------------------------------------------------
    def acquire(self, waveform_v, rate_hz: float) -> Acquisition:
        """A finite buffered AO/AI pair on one clock: AO started by the AI start trigger."""
        self._require_started("acquire")
        v = np.asarray(waveform_v, dtype=np.float64)
        lo, hi = self.capabilities.voltage_range_v
        if v.ndim != 1 or v.size == 0 or not np.all(np.isfinite(v)) or v.min() < lo or v.max() > hi:
            raise DriverConfigError(f"acquire: waveform_v must be finite volts within [{lo}, {hi}]")
        ni, c = self._ni, self.config
        const = ni.constants
        for task in (self._ai, self._ao):
            task.stop()
        ai, ao = ni.Task("piezod-acq-ai"), ni.Task("piezod-acq-ao")
        try:
            ai.ai_channels.add_ai_voltage_chan(f"{c.device}/{c.ai_channel}", min_val=c.ai_limits_v[0],
                                               max_val=c.ai_limits_v[1])
            ao.ao_channels.add_ao_voltage_chan(f"{c.device}/{c.ao_channel}", min_val=c.ao_limits_v[0],
                                               max_val=c.ao_limits_v[1])
            ai.timing.cfg_samp_clk_timing(rate_hz, sample_mode=const.AcquisitionType.FINITE, samps_per_chan=v.size)
            ao.timing.cfg_samp_clk_timing(rate_hz, sample_mode=const.AcquisitionType.FINITE, samps_per_chan=v.size)
            ao.triggers.start_trigger.cfg_dig_edge_start_trig(f"/{c.device}/ai/StartTrigger")
            ao.write((c.ao_scale * v + c.ao_offset_v).tolist(), auto_start=False)
            ao.start()
            ai.start()
            y = np.asarray(ai.read(number_of_samples_per_channel=v.size, timeout=v.size / rate_hz + 10.0))
        except ni.errors.DaqError as exc:
            raise DriverConfigError(f"nidaqmx driver: acquire: {exc}") from None
        finally:
            for task in (ai, ao):
                task.close()
            self._start()
        t = np.arange(1, v.size + 1) / rate_hz
        self.voltage_v = float(v[-1])
        return Acquisition(t_s=t, voltage_v=v.copy(), position_nm=c.nm_per_v * y + c.ai_offset_nm)
