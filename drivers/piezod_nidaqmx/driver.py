"""NidaqmxDriver: a real DAQ (NI-DAQmx), registered as driver ``nidaqmx``.

Two tasks on one device: an AO task drives the amplitude input of the piezo amplifier or function
generator (the command x [V] of eq. 1, scaled and offset to the pin, the AO limits set in the task
so the hardware itself refuses beyond them), an AI task reads the vibrometer controller's
displacement output (nm/V from config).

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

import logging
import math
import time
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
    fault,
)
from piezod_nidaqmx import daq
from piezod_nidaqmx.config import PETS_PER_TIMEOUT, NidaqmxConfig, parse

log = logging.getLogger("piezod.nidaqmx")
DEVICE_FAULT = fault(Reason.DEVICE_FAULT)


class NidaqmxDriver(Driver):
    name = "nidaqmx"

    def __init__(self) -> None:
        super().__init__()
        self.config: NidaqmxConfig | None = None
        self.voltage_v = 0.0
        self.watchdog_note = ""  # what open decided about the hardware watchdog: armed, or why not
        self._pending: TickResult = OK  # the last AI sample's result, for read()
        self._fault_next: TickResult | None = None  # a DAQmx error on write: the next read reports it too
        self._latched: TickResult | None = None  # FAULT on every read and write until recover()
        self._tick = 0
        # the nidaqmx module and its tasks (None until open): the package has no type information (no
        # py.typed), so to mypy they are Any whatever they are annotated with
        self._ni: Any = None
        self._ai: Any = None
        self._ao: Any = None
        self._running = False  # the AI and AO tasks are started
        self._begin_pending = False  # start() left the timer and the tasks to the first tick
        self._wd: Any = None  # the watchdog task, when armed
        self._wd_running = False
        self._wd_expired = False  # this driver saw the timer expire
        self._device_expired = False  # open found the device's watchdog expired (an earlier process)
        self._pet_every_s = math.inf
        self._pet_every_ticks = 0
        self._pet_due_t = -math.inf
        self._pet_left = 0

    @staticmethod
    def availability() -> str | None:
        return daq.available()

    @property
    def _cfg(self) -> NidaqmxConfig:
        """The config ``open`` parsed (the hooks run only on an opened driver)."""
        if self.config is None:
            raise LifecycleError(f"{self.name}: the driver was never opened")
        return self.config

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
        self.config, self._ni = cfg, ni
        const = ni.constants
        try:
            self._ai = ni.Task(f"piezod-ai-{cfg.device}")
            self._ai.ai_channels.add_ai_voltage_chan(cfg.ai_physical_channel, terminal_config=self._terminal(),
                                                     min_val=cfg.ai_limits_v[0], max_val=cfg.ai_limits_v[1])
            self._ao = ni.Task(f"piezod-ao-{cfg.device}")
            self._ao.ao_channels.add_ao_voltage_chan(cfg.ao_physical_channel,
                                                     min_val=cfg.ao_limits_v[0], max_val=cfg.ao_limits_v[1])
            if cfg.timing == "hw_single_point":
                mode = const.AcquisitionType.HW_TIMED_SINGLE_POINT
                self._ai.timing.cfg_samp_clk_timing(cfg.rate_hz, sample_mode=mode)
                self._ao.timing.cfg_samp_clk_timing(cfg.rate_hz, source=f"/{cfg.device}/ai/SampleClock",
                                                    sample_mode=mode)
        except ni.errors.DaqError as exc:
            self._close()
            raise DriverConfigError(f"nidaqmx driver: {exc}") from None
        try:
            self._write_safe(cfg.safe_voltage_v)
        except ni.errors.DaqError as exc:
            if exc.error_code not in daq.WATCHDOG_EXPIRED_CODES:
                self._close()
                raise DriverConfigError(f"nidaqmx driver: {exc}") from None
            # an earlier process stopped petting the watchdog: the AO sits at its expiration state,
            # locked until the expiration is cleared (start() and safe_output() do)
            self._device_expired = True
            self.voltage_v = math.nan
        self._arm_watchdog()
        if self._device_expired and self._wd is None:
            self._close()
            raise DriverConfigError(f"nidaqmx driver: {cfg.device}'s hardware watchdog expired (an earlier run stopped "
                                    f"petting it) and this configuration arms none to clear it: set watchdog.enabled "
                                    f"to auto or true, or reset the device in NI MAX")
        self._tick = 0
        armed = self._wd is not None
        return Capabilities(voltage_range_v=cfg.voltage_range_v, max_tick_rate_hz=cfg.rate_hz,
                            safe_voltage_v=cfg.safe_voltage_v, hardware_clock=cfg.timing == "hw_single_point",
                            sweep=False, acquire=True, sensor_delay_s=cfg.sensor_delay_s,
                            hardware_watchdog=armed, watchdog_timeout_s=cfg.watchdog.timeout_s if armed else None)

    def _terminal(self):
        """The AI terminal configuration of ``ai_terminal`` (the loop's and acquire's AI channel alike)."""
        tc = self._ni.constants.TerminalConfiguration
        return {"diff": tc.DIFF, "rse": tc.RSE, "nrse": tc.NRSE, "default": tc.DEFAULT}[self._cfg.ai_terminal]

    def _arm_watchdog(self) -> None:
        """Create the watchdog task with the safe pin volts as the AO's expiration state (not started)."""
        cfg, ni = self._cfg, self._ni
        w = cfg.watchdog
        if w.enabled is False:
            self.watchdog_note = "hardware watchdog off (watchdog.enabled: false)"
            return
        dev, phys, pin_v = cfg.device, cfg.ao_physical_channel, cfg.to_pin_v(cfg.safe_voltage_v)
        wd = None
        try:
            wd = daq.watchdog_task(ni, dev, w.timeout_s)
            wd.cfg_watchdog_ao_expir_states([daq.ao_voltage_expiration(ni, phys, pin_v)])
        except ni.errors.DaqError as exc:
            if wd is not None:
                wd.close()
            why = daq.WATCHDOG_UNSUPPORTED_CODES.get(exc.error_code)
            first = str(exc).splitlines()[0]
            if why is not None and w.enabled == "auto":
                self.watchdog_note = (f"hardware watchdog not armed: {why} ({dev}, {phys}; NI-DAQmx {exc.error_code}: "
                                      f"{first})")
                log.warning("%s", self.watchdog_note)
                return
            self._close()
            enabled = str(w.enabled).lower()
            if why is not None:
                raise DriverConfigError(f"nidaqmx driver config: watchdog.enabled: {enabled}, but {why} ({dev}, "
                                        f"{phys}); set it to auto or false to run without one. "
                                        f"NI-DAQmx: {exc}") from None
            raise DriverConfigError(f"nidaqmx driver config: watchdog: {dev}'s watchdog could not be armed (set "
                                    f"watchdog.enabled: false to run without it). NI-DAQmx: {exc}") from None
        self._wd = wd
        self._pet_every_s = w.timeout_s / PETS_PER_TIMEOUT
        self._pet_every_ticks = max(1, int(self._pet_every_s * cfg.rate_hz))
        self.watchdog_note = (f"hardware watchdog armed on {dev}: {phys} goes to {pin_v:g} V at the pin "
                              f"(safe_voltage_v {cfg.safe_voltage_v:g} V) after {w.timeout_s:g} s without a pet")
        log.info("%s", self.watchdog_note)

    def _start(self) -> None:
        self._latched = self._fault_next = None
        self._pending = OK
        if self._wd is not None:
            self._begin_pending = True  # the timer and the tasks start at the first tick
            return
        try:
            self._start_tasks()
        except self._ni.errors.DaqError as exc:
            raise DriverConfigError(f"nidaqmx driver: start: {exc}") from None

    def _start_watchdog(self) -> None:
        """Start the timer (before any other task: cDAQ chassis require it); clear an expiration an
        earlier process left, then drive the safe output."""
        wd = self._wd
        if wd is None or self._wd_running:
            return
        wd.start()
        self._wd_running = True
        if self._device_expired or wd.expired:
            wd.clear_expiration()
            self._write_safe(self._cfg.safe_voltage_v)
            self._device_expired = False
            log.warning("nidaqmx: cleared a hardware watchdog expiration left by an earlier run on %s",
                        self._cfg.device)
        self._pet_due_t, self._pet_left = -math.inf, 0  # the first read pets

    def _start_tasks(self) -> None:
        if self._cfg.timing == "hw_single_point":
            self._ao.start()
            self._ai.start()  # AO is clocked by the AI sample clock: start AI last
        self._running = True

    def _begin(self) -> bool:
        """The first tick after start(): start the timer, then the tasks. False (and a latched
        FAULT, NI's text in last_error) when the device refuses."""
        self._begin_pending = False
        try:
            self._start_watchdog()
            self._start_tasks()
        except self._ni.errors.DaqError as exc:
            self.last_error = f"start: {exc}"
            self._latched = DEVICE_FAULT
            return False
        return True

    def _stop(self, safe_voltage_v: float) -> None:
        self._begin_pending = False
        errors = self._ni.errors
        try:
            self._write_safe(safe_voltage_v)
        except errors.DaqError as exc:
            if self._wd is not None and exc.error_code in daq.WATCHDOG_EXPIRED_CODES:
                self._wd_expired = True  # expired while nobody looked: the AO is locked at the safe state
            else:
                self.last_error = str(exc)
        if self._wd_expired:  # leave the device unlocked, at the safe output
            self._clear_expiration(safe_voltage_v)
        for task in (self._ai, self._ao):
            try:
                task.stop()
            except errors.DaqError:
                pass
        self._running = False
        if self._wd_running:  # the output is safe: disarm
            try:
                self._wd.stop()
            except errors.DaqError:
                pass
            self._wd_running = False
        self._latched = self._fault_next = None

    def _clear_expiration(self, safe_voltage_v: float) -> None:
        """Clear an expiration this driver saw and drive the safe output again; a timer that is not
        running (or a device that refuses) is left to the next start, which clears it."""
        self._wd_expired = False
        if not self._wd_running:
            self._device_expired = True
            return
        try:
            self._wd.clear_expiration()
            self._write_safe(safe_voltage_v)
        except self._ni.errors.DaqError as exc:
            self.last_error = str(exc)
            self._device_expired = True

    def _close(self) -> None:
        for task in (self._ai, self._ao, self._wd):
            if task is not None:
                try:
                    task.close()
                except Exception:  # noqa: BLE001 - closing what may be half open
                    pass
        self._ai = self._ao = self._wd = None
        self._running = self._wd_running = False

    def _recover(self, safe_voltage_v: float) -> None:
        """Clear the watchdog's expiration, drive the safe output and restart the tasks (at the
        next tick when the watchdog is armed). Tick time goes on from where it was."""
        if self._wd_expired and self._wd_running:
            try:
                self._wd.clear_expiration()
            except self._ni.errors.DaqError as exc:
                raise DriverConfigError(f"nidaqmx driver: recover: clearing the watchdog expiration: {exc}") from None
            self._wd_expired = False
        self._stop(safe_voltage_v)
        self._start()

    def _force_safe(self, safe_voltage_v: float) -> None:
        """The dead-process path. open already wrote the safe output, unless the device's watchdog
        had expired and locked the AO: then clear the expiration and write it now."""
        if not self._device_expired:
            return
        wd = self._wd
        try:
            wd.start()
            try:
                wd.clear_expiration()
                self._write_safe(safe_voltage_v)
                self._device_expired = False
            finally:
                wd.stop()
        except self._ni.errors.DaqError as exc:
            raise DriverConfigError(f"nidaqmx driver: safe_output: {exc}") from None

    # -- per tick --------------------------------------------------------------------------------
    def _to_pin(self, voltage_v: float) -> float:
        c = self._cfg
        return c.ao_scale * voltage_v + c.ao_offset_v

    def _write_safe(self, safe_voltage_v: float) -> None:
        self._ao.write(self._to_pin(safe_voltage_v))
        self.voltage_v = safe_voltage_v

    def _daq_fault(self, exc) -> TickResult:
        """A DAQmx error in a tick: FAULT / DEVICE_FAULT with NI's text in last_error. A watchdog
        expiry is latched until recover(); anything else is reported once more by the next read."""
        if self._wd is not None and exc.error_code in daq.WATCHDOG_EXPIRED_CODES:
            c = self._cfg
            self._wd_expired = True
            self.voltage_v = c.safe_voltage_v  # the DAQ holds the expiration state: the safe output
            self.last_error = (f"hardware watchdog expired: no pet within {c.watchdog.timeout_s:g} s, so "
                               f"{c.device} drove {c.ao_physical_channel} to "
                               f"{c.to_pin_v(c.safe_voltage_v):g} V at the pin (safe_voltage_v "
                               f"{c.safe_voltage_v:g} V) by itself; recover() clears it. NI-DAQmx: {exc}")
            self._latched = DEVICE_FAULT
            return DEVICE_FAULT
        self.last_error = str(exc)
        self._fault_next = DEVICE_FAULT
        return DEVICE_FAULT

    def _sample(self) -> None:
        """One AI read: in hardware-timed single point it returns at the next sample clock edge."""
        c = self._cfg
        try:
            v = self._ai.read(timeout=c.timeout_s)
        except self._ni.errors.DaqError as exc:
            self.position_nm = math.nan
            # a late sample in hardware-timed mode (or any other DAQmx error on read) ends control:
            # the loop faults to the safe output; last_error says what NI-DAQmx reported
            self._daq_fault(exc)
            self._pending = OK
            return
        self.position_nm = c.nm_per_v * float(v) + c.ai_offset_nm
        if not (c.ai_limits_v[0] < v < c.ai_limits_v[1]):
            self._pending = error(Reason.SENSOR_SATURATED)
        else:
            self._pending = OK

    def wait_tick(self) -> float:
        """Block until the DAQ's next sample clock edge (the AI read) and return its time [s]."""
        if self._begin_pending:
            self._begin()
        if self._running:
            self._sample()
        else:  # the tasks would not start (a latched FAULT): keep the loop's pace without a clock
            time.sleep(1.0 / self._cfg.rate_hz)
        t = self._tick / self._cfg.rate_hz
        self.measured_at_s = t
        self._tick += 1
        return t

    def _read(self, t: float, dt: float) -> TickResult:
        if self._begin_pending and not self._begin():
            return DEVICE_FAULT  # latched by _begin
        if self._running and (self._cfg.timing != "hw_single_point" or self._tick == 0):
            self._sample()
            self.measured_at_s = t
        if self._wd_running and self._latched is None:
            self._pet_left -= 1
            if self._pet_left <= 0 or t >= self._pet_due_t:
                self._pet(t)
        if self._latched is not None:
            return self._latched
        res, self._pending = self._pending, OK
        if self._fault_next is not None:
            res, self._fault_next = self._fault_next, None
        return res

    def _write(self, t: float, dt: float, voltage_v: float) -> TickResult:
        if self._begin_pending and not self._begin():
            return DEVICE_FAULT  # latched by _begin
        if self._latched is not None:  # the device is locked (watchdog expired) or never started
            return self._latched
        try:
            self._ao.write(self._to_pin(voltage_v))
        except self._ni.errors.DaqError as exc:
            return self._daq_fault(exc)
        self.voltage_v = voltage_v
        return OK

    def _pet(self, t: float) -> TickResult:
        """Reset the watchdog timer (from the tick's read); the next pet is due timeout_s / 4 of tick
        time on, or after as many ticks at rate_hz, whichever comes first."""
        try:
            self._wd.reset_timer()
        except self._ni.errors.DaqError as exc:
            return self._daq_fault(exc)
        self._pet_due_t = t + self._pet_every_s
        self._pet_left = self._pet_every_ticks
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
        ni, c = self._ni, self._cfg
        const = ni.constants
        if self._latched is not None:
            raise DriverConfigError(f"nidaqmx driver: acquire: the device is faulted, recover() first: "
                                    f"{self.last_error}")
        for task in (self._ai, self._ao):
            task.stop()
        self._running = False
        self._begin_pending = False
        ai, ao = ni.Task("piezod-acq-ai"), ni.Task("piezod-acq-ao")
        part = v.size if self._wd is None else max(1, int(self._pet_every_s * rate_hz))
        try:
            self._start_watchdog()  # guards the block too (a cDAQ starts it before the block's tasks)
            ai.ai_channels.add_ai_voltage_chan(c.ai_physical_channel, terminal_config=self._terminal(),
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
                if self._wd is not None:
                    self._wd.reset_timer()
            self.voltage_v = float(v[-1])
        except ni.errors.DaqError as exc:
            if self._wd is not None and exc.error_code in daq.WATCHDOG_EXPIRED_CODES:
                self._daq_fault(exc)
                raise DriverConfigError(f"nidaqmx driver: acquire: {self.last_error}") from None
            raise DriverConfigError(f"nidaqmx driver: acquire: {exc}") from None
        finally:
            for task in (ai, ao):
                task.close()
            latched = self._latched
            self._start()
            self._latched = latched  # an expiry during the block stays a FAULT until recover()
            self._pet_due_t = -math.inf  # the next read pets
        t = np.arange(1, v.size + 1) / rate_hz
        return Acquisition(t_s=t, voltage_v=v.copy(), position_nm=c.nm_per_v * np.asarray(y) + c.ai_offset_nm)
