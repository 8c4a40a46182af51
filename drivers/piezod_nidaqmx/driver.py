"""NidaqmxDriver: a real DAQ (NI-DAQmx), registered as driver ``nidaqmx``.

Two tasks on one device: an AO task drives the amplitude input of the piezo amplifier or function
generator (the command x [V] of eq. 1, scaled and offset to the pin, the AO limits set in the task
so the hardware itself refuses beyond them), an AI task reads the vibrometer controller's
displacement output (nm/V from config). The axes of a stage wired to one device share its tasks
(one AI and one AO task with a channel per axis, one watchdog): a tick is one read and one write
for all of them (``piezod_nidaqmx.device``, docs/nidaqmx.md#a-stage-on-one-device).

Timing ``hw_single_point`` (default): both tasks run hardware-timed single-point on the AI sample
clock; ``wait_tick()`` is the AI read, which returns at the next sample clock edge, so the loop is
paced by the DAQ (``realtime.clock: driver``). A read or write that misses its sample clock is
NI-DAQmx error −209800…−209803: that call and the next ``read()`` return FAULT / DEVICE_FAULT and
``last_error`` holds NI's text; the daemon faults to the safe output. ``on_demand``: software-timed
reads and writes, for devices without hardware-timed single point (the real-time clock paces).

The hardware watchdog (``watchdog``, docs/nidaqmx.md): where the device's watchdog timer can set an
analog output on expiry, ``open`` arms a watchdog task whose expiration state is the safe voltage
at the AO pin; the loop's per-tick read pets it every ``timeout_s / 4`` of tick time (and at least
every that many ticks at ``rate_hz``), so a stalled host or a dead process leaves the DAQ to drive
the safe output by itself. With it armed, ``start()`` leaves the timer and the tasks to the first tick
(the loop process sets up between the two, and a cDAQ chassis starts its watchdog before any other
task). An expiry is a latched FAULT / DEVICE_FAULT on every read and write until ``recover()``,
which clears it; ``safe_output`` clears one left by a dead process.

``acquire`` runs a finite buffered AO/AI pair, the AO started by the AI start trigger, so sample i
of the output and of the input share one clock (petting the watchdog between blocks). ``sweep`` is
not supported: an AO amplitude input cannot set a generator's frequency.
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
    LifecycleError,
    Reason,
    TickResult,
    error,
)
from piezod_nidaqmx import daq
from piezod_nidaqmx.config import NidaqmxConfig, parse
from piezod_nidaqmx.device import DEVICE_FAULT, Device, join

SATURATED = error(Reason.SENSOR_SATURATED)

_UNOPENED = Device(None, "")  # a driver's device before its first open (the hooks never run on it)


class NidaqmxDriver(Driver):
    name = "nidaqmx"

    def __init__(self) -> None:
        super().__init__()
        self.config: NidaqmxConfig | None = None
        self._ni: Any = None  # the nidaqmx module (None until open)
        self._dev: Device = _UNOPENED  # the device's shared tasks; this axis is its slot _j
        self._j = 0

    @staticmethod
    def availability() -> str | None:
        return daq.available()

    @property
    def _cfg(self) -> NidaqmxConfig:
        """The config ``open`` parsed (the hooks run only on an opened driver)."""
        if self.config is None:
            raise LifecycleError(f"{self.name}: the driver was never opened")
        return self.config

    @property
    def watchdog_note(self) -> str:
        """What open decided about the device's hardware watchdog: armed, or why not."""
        return self._dev.watchdog_note

    @property
    def _ao(self) -> Any:
        """The device's AO task (every axis's AO channel)."""
        return self._dev.ao

    def _sync(self, res: TickResult) -> TickResult:
        """This axis's output and error text as the device left them; returns ``res``."""
        dev, j = self._dev, self._j
        self.voltage_v = dev.volts[j]
        self.last_error = dev.errors[j]
        return res

    # -- lifecycle -------------------------------------------------------------------------------
    def _open(self, config: dict[str, Any]) -> Capabilities:
        cfg = parse(config)
        try:
            ni = daq.load()
        except ImportError as exc:
            raise DriverConfigError(f"nidaqmx driver: {exc}") from None
        why = daq.runtime_problem(ni)  # before any task: the package without NI's runtime fails here
        if why is not None:
            raise DriverConfigError(f"nidaqmx driver: {why}")
        names = [d.name for d in ni.system.System.local().devices]
        if cfg.device not in names:
            raise DriverConfigError(f"nidaqmx driver config: device: {cfg.device!r} not found; devices on this "
                                    f"host: {', '.join(names) or 'none'}")
        self._dev, self._j = join(ni, cfg)  # the device's tasks, rebuilt with this axis's channels
        self.config, self._ni = cfg, ni
        self._sync(OK)
        armed = self._dev.wd is not None
        return Capabilities(voltage_range_v=cfg.voltage_range_v, max_tick_rate_hz=cfg.rate_hz,
                            safe_voltage_v=cfg.safe_voltage_v, hardware_clock=cfg.timing == "hw_single_point",
                            sweep=False, acquire=True, sensor_delay_s=cfg.sensor_delay_s,
                            hardware_watchdog=armed, watchdog_timeout_s=cfg.watchdog.timeout_s if armed else None)

    def _start(self) -> None:
        self._dev.start_slot(self._j)

    def _stop(self, safe_voltage_v: float) -> None:
        self._dev.stop_slot(self._j, safe_voltage_v)
        self._sync(OK)

    def _close(self) -> None:
        self._dev.close_slot()

    def _recover(self, safe_voltage_v: float) -> None:
        """Clear the watchdog's expiration, drive the safe output and restart the tasks (at the
        next tick when the watchdog is armed). Tick time goes on from where it was."""
        self._dev.recover_slot(self._j, safe_voltage_v)
        self._sync(OK)

    def _force_safe(self, safe_voltage_v: float) -> None:
        """The dead-process path. open already wrote the safe output, unless the device's watchdog
        had expired and locked the AO: then clear the expiration and write it now."""
        self._dev.force_safe(safe_voltage_v)
        self._sync(OK)

    # -- per tick --------------------------------------------------------------------------------
    def wait_tick(self) -> float:
        """Block until the DAQ's next sample clock edge (the AI read of every axis on the device)
        and return its time [s]."""
        return self._dev.wait_tick()

    def _read(self, t: float, dt: float) -> TickResult:
        dev, j = self._dev, self._j
        if dev.begin_pending and not dev.begin():
            return self._sync(DEVICE_FAULT)  # latched by begin
        if dev.running and not dev.fresh[j]:  # the tick's first read of the device: every channel
            dev.sample(t)
        res = OK
        if dev.fresh[j]:
            dev.fresh[j] = False
            c = self._cfg
            v = dev.ai_v[j]
            self.position_nm = c.nm_per_v * v + c.ai_offset_nm  # NaN after a failed read
            self.measured_at_s = dev.sampled_at_s
            lo, hi = c.ai_limits_v
            if v == v and not lo < v < hi:
                res = SATURATED
        if j == 0 and dev.wd_running and dev.latched is None:
            dev.pet_left -= 1
            if dev.pet_left <= 0 or t >= dev.pet_due_t:
                dev.pet(t)
        if dev.latched is not None:
            return self._sync(dev.latched)
        nxt = dev.fault_next[j]
        if nxt is not None:
            dev.fault_next[j] = None
            return self._sync(nxt)
        return res

    def _write(self, t: float, dt: float, voltage_v: float) -> TickResult:
        dev, j = self._dev, self._j
        if dev.begin_pending and not dev.begin():
            return self._sync(DEVICE_FAULT)  # latched by begin
        if dev.latched is not None:  # the device is locked (watchdog expired) or never started
            return self._sync(dev.latched)
        c = self._cfg
        dev.pins[j] = c.ao_scale * voltage_v + c.ao_offset_v
        dev.staged[j] = voltage_v
        if j != dev.last:  # staged: the last axis's write sends every channel's
            self.voltage_v = voltage_v
            return OK
        res = dev.flush()
        if res is not OK:
            return self._sync(res)
        self.voltage_v = voltage_v
        return OK

    # -- calibration -----------------------------------------------------------------------------
    def acquire(self, waveform_v, rate_hz: float) -> Acquisition:
        """A finite buffered AO/AI pair on one clock: AO started by the AI start trigger. With the
        watchdog armed the block is read in parts of timeout_s / 4, petting the timer between them."""
        self._require_started("acquire")
        v = np.asarray(waveform_v, dtype=np.float64)
        lo, hi = self.capabilities.voltage_range_v
        if v.ndim != 1 or v.size == 0 or not np.all(np.isfinite(v)) or v.min() < lo or v.max() > hi:
            raise DriverConfigError(f"acquire: waveform_v must be finite volts within [{lo}, {hi}]")
        ni, c, dev = self._ni, self._cfg, self._dev
        const = ni.constants
        if dev.latched is not None:
            raise DriverConfigError(f"nidaqmx driver: acquire: the device is faulted, recover() first: "
                                    f"{self.last_error}")
        for task in (dev.ai, dev.ao):  # the loop's tasks (every axis of the device) pause for the block
            task.stop()
        dev.running = False
        dev.begin_pending = False
        ai, ao = ni.Task("piezod-acq-ai"), ni.Task("piezod-acq-ao")
        wd = dev.wd
        part = v.size if wd is None else max(1, int(dev.pet_every_s * rate_hz))
        try:
            dev.start_watchdog()  # guards the block too (a cDAQ starts it before the block's tasks)
            ai.ai_channels.add_ai_voltage_chan(c.ai_physical_channel, terminal_config=dev._terminal(c),
                                               min_val=c.ai_limits_v[0], max_val=c.ai_limits_v[1])
            ao.ao_channels.add_ao_voltage_chan(c.ao_physical_channel, min_val=c.ao_limits_v[0],
                                               max_val=c.ao_limits_v[1])
            ai.timing.cfg_samp_clk_timing(rate_hz, sample_mode=const.AcquisitionType.FINITE, samps_per_chan=v.size)
            ao.timing.cfg_samp_clk_timing(rate_hz, sample_mode=const.AcquisitionType.FINITE, samps_per_chan=v.size)
            ao.triggers.start_trigger.cfg_dig_edge_start_trig(f"/{c.device}/ai/StartTrigger")
            ao.write([c.to_pin_v(x) for x in v.tolist()], auto_start=False)
            ao.start()
            ai.start()
            y: list[float] = []
            while len(y) < v.size:
                n = min(part, v.size - len(y))
                y.extend(ai.read(number_of_samples_per_channel=n, timeout=n / rate_hz + 10.0))
                if wd is not None:
                    wd.reset_timer()
            j = self._j  # the pin holds the block's last sample
            dev.pins[j], dev.staged[j], dev.volts[j] = c.to_pin_v(float(v[-1])), float(v[-1]), float(v[-1])
            self.voltage_v = float(v[-1])
        except ni.errors.DaqError as exc:
            if wd is not None and exc.error_code in daq.WATCHDOG_EXPIRED_CODES:
                dev.fault(exc)
                self._sync(DEVICE_FAULT)
                raise DriverConfigError(f"nidaqmx driver: acquire: {self.last_error}") from None
            raise DriverConfigError(f"nidaqmx driver: acquire: {exc}") from None
        finally:
            for task in (ai, ao):
                task.close()
            latched = dev.latched
            dev.run()
            dev.latched = latched  # an expiry during the block stays a FAULT until recover()
            dev.pet_due_t = -math.inf  # the next read pets
        t = np.arange(1, v.size + 1) / rate_hz
        return Acquisition(t_s=t, voltage_v=v.copy(), position_nm=c.nm_per_v * np.asarray(y) + c.ai_offset_nm)
