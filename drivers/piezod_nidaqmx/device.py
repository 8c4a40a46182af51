"""One NI-DAQmx device's tasks, shared by every axis of a stage wired to it (docs/nidaqmx.md#a-stage-on-one-device).

A multifunction DAQ has one AI timing engine and one AO timing engine: two hardware-timed AI tasks
on one device cannot run at once (the second start is NI-DAQmx −50103, "the specified resource is
reserved"), and the device has one watchdog timer. So the axes of a process that name the same
``device`` share a ``Device``:

* one AI task holding every axis's AI channel and one AO task holding every AO channel, in the
  order the axes were opened (a *slot* each: 0, 1, …), which is the loop's tick order;
* the device's watchdog task, with every AO channel's safe pin volts as its expiration states.

A tick is then one AI read and one AO write for all the axes. ``Task.read()`` of a task of n
channels returns n values (one sample each): the first axis to read in a tick reads them all and
each axis takes its own (``fresh``). Each axis's write stages its pin volts; the write of the last
slot writes them all in one ``Task.write`` (a list of n values, one sample per channel). The loop
reads every axis, then writes every axis, in its tick order, so every write of a tick reaches the
pins at once. A single axis is a device of one slot: one value read, one written, as ever.

A fault of the device (a late sample, a refused write, the watchdog's expiry) is every slot's: each
axis's next read reports it, with NI's text in its ``last_error``. A device is set up while its axes
open (each open rebuilds the tasks with one channel more, every output at its safe value) and must
not run yet: open every axis of a device before starting any (the loop does). Its slots share the
sample clock, the timing and the watchdog, so their configs must agree on ``rate_hz``, ``timing``,
``timeout_s`` and ``watchdog``; a channel may belong to one axis only.

The registry holds devices weakly: a device lives as long as an axis that opened it, so a process
that forgets its drivers (a test standing in for a dead process) leaves nothing that a new open
would join.
"""

from __future__ import annotations

import logging
import math
import time
import weakref
from typing import Any

import numpy as np

from piezod.driver import OK, DriverConfigError, Reason, TickResult, fault
from piezod_nidaqmx import daq
from piezod_nidaqmx.config import PETS_PER_TIMEOUT, NidaqmxConfig

log = logging.getLogger("piezod.nidaqmx")
DEVICE_FAULT = fault(Reason.DEVICE_FAULT)
SHARED = ("rate_hz", "timing", "timeout_s", "watchdog")  # what the slots of one device must agree on


def _shown(value: Any) -> Any:
    """A config value as the YAML said it (a sub-model as its fields)."""
    return value.model_dump() if hasattr(value, "model_dump") else value


class Device:
    """A device's AI, AO and watchdog tasks and the state of each slot (an axis).

    Per slot ``j``: ``cfgs[j]``, ``pins[j]`` (the AO pin volts to write [V]), ``staged[j]`` (the
    command of this tick [V]), ``volts[j]`` (the command last written [V], NaN until known),
    ``ai_v[j]`` (the AI volts of the last sample [V]), ``fresh[j]`` (a sample this slot has not
    taken yet), ``fault_next[j]`` (a fault its next read reports), ``errors[j]`` (NI's text)."""

    def __init__(self, ni: Any, name: str) -> None:
        self._ni = ni
        self.name = name
        self.cfgs: list[NidaqmxConfig] = []
        self.pins = np.zeros(0)  # float64, what the writer writes; ai_buf what the reader fills
        self.ai_buf = np.zeros(0)
        self.staged: list[float] = []
        self.volts: list[float] = []
        self.ai_v: list[float] = []
        self.fresh: list[bool] = []
        self.fault_next: list[TickResult | None] = []
        self.errors: list[str] = []
        self.last = -1  # the last slot: its write writes every channel
        self.open_slots = 0
        self.started = 0  # slots started
        # the nidaqmx tasks (None until built): the package has no type information (no py.typed),
        # so to mypy they are Any whatever they are annotated with
        self.ai: Any = None
        self.ao: Any = None
        self.wd: Any = None
        self.reader: Any = None  # the loop's one-call read and write of every channel (daq.sample_reader)
        self.writer: Any = None
        self.watchdog_note = ""  # what the build decided about the hardware watchdog: armed, or why not
        self.running = False  # the AI and AO tasks are started
        self.begin_pending = False  # start left the timer and the tasks to the first tick
        self.wd_running = False
        self.wd_expired = False  # this process saw the timer expire
        self.device_expired = False  # the build found the device's watchdog expired (an earlier process)
        self.latched: TickResult | None = None  # FAULT on every read and write until recover
        self.sampled_at_s = math.nan
        self.tick = 0
        self.pet_every_s = math.inf
        self.pet_every_ticks = 0
        self.pet_due_t = -math.inf
        self.pet_left = 0

    @property
    def cfg(self) -> NidaqmxConfig:
        """The settings every slot shares (SHARED): slot 0's."""
        return self.cfgs[0]

    @property
    def ao_channels(self) -> str:
        return ", ".join(c.ao_physical_channel for c in self.cfgs)

    # -- joining ---------------------------------------------------------------------------------
    def _refuse(self, cfg: NidaqmxConfig) -> None:
        """DriverConfigError when ``cfg`` cannot join this device (named field, the constraint)."""
        if self.started:
            raise DriverConfigError(f"nidaqmx driver: {self.name} already runs the axes of {self.ao_channels}: open "
                                    f"every axis of a device before starting any")
        first = self.cfg
        for field in SHARED:
            mine, theirs = getattr(cfg, field), getattr(first, field)
            if mine != theirs:
                raise DriverConfigError(f"nidaqmx driver config: {field}: {_shown(mine)!r} differs from "
                                        f"{_shown(theirs)!r}, the {field} of {first.ao_physical_channel} on the same "
                                        f"device {self.name}: the axes of one device share its sample clock, timing "
                                        f"and watchdog")
        for c in self.cfgs:
            if c.ao_physical_channel == cfg.ao_physical_channel:
                raise DriverConfigError(f"nidaqmx driver config: ao_channel: {cfg.ao_physical_channel} is already "
                                        f"another axis's output on {self.name}")
            if c.ai_physical_channel == cfg.ai_physical_channel:
                raise DriverConfigError(f"nidaqmx driver config: ai_channel: {cfg.ai_physical_channel} is already "
                                        f"another axis's input on {self.name}")

    def _add(self, cfg: NidaqmxConfig) -> int:
        self.cfgs.append(cfg)
        safe_pin = cfg.to_pin_v(cfg.safe_voltage_v)
        self.pins = np.append(self.pins, safe_pin)
        self.ai_buf = np.zeros(self.pins.size)
        for lst, v in ((self.staged, cfg.safe_voltage_v), (self.volts, math.nan), (self.ai_v, math.nan)):
            lst.append(v)
        self.fresh.append(False)
        self.fault_next.append(None)
        self.errors.append("")
        self.last = len(self.cfgs) - 1
        self.open_slots += 1
        return self.last

    def _drop_last(self) -> None:
        for lst in (self.cfgs, self.staged, self.volts, self.ai_v, self.fresh, self.fault_next, self.errors):
            lst.pop()
        self.pins = self.pins[:-1].copy()
        self.ai_buf = np.zeros(self.pins.size)
        self.last = len(self.cfgs) - 1
        self.open_slots -= 1

    # -- the tasks -------------------------------------------------------------------------------
    def _terminal(self, cfg: NidaqmxConfig):
        tc = self._ni.constants.TerminalConfiguration
        return {"diff": tc.DIFF, "rse": tc.RSE, "nrse": tc.NRSE, "default": tc.DEFAULT}[cfg.ai_terminal]

    def build(self) -> None:
        """(Re)create the AI and AO tasks with every slot's channel and the watchdog with every AO
        channel's expiration state, and drive every output to its safe value."""
        self.close_tasks()
        ni, c0 = self._ni, self.cfg
        const = ni.constants
        try:
            self.ai = ni.Task(f"piezod-ai-{self.name}")
            for c in self.cfgs:
                self.ai.ai_channels.add_ai_voltage_chan(c.ai_physical_channel, terminal_config=self._terminal(c),
                                                        min_val=c.ai_limits_v[0], max_val=c.ai_limits_v[1])
            self.ao = ni.Task(f"piezod-ao-{self.name}")
            for c in self.cfgs:
                self.ao.ao_channels.add_ao_voltage_chan(c.ao_physical_channel, min_val=c.ao_limits_v[0],
                                                        max_val=c.ao_limits_v[1])
            if c0.timing == "hw_single_point":
                mode = const.AcquisitionType.HW_TIMED_SINGLE_POINT
                self.ai.timing.cfg_samp_clk_timing(c0.rate_hz, sample_mode=mode)
                self.ao.timing.cfg_samp_clk_timing(c0.rate_hz, source=f"/{self.name}/ai/SampleClock",
                                                   sample_mode=mode)
            self.reader = daq.sample_reader(ni, self.ai)
            self.writer = daq.sample_writer(ni, self.ao)
        except ni.errors.DaqError as exc:
            self.close_tasks()
            raise DriverConfigError(f"nidaqmx driver: {exc}") from None
        for j, c in enumerate(self.cfgs):
            self.pins[j] = c.to_pin_v(c.safe_voltage_v)
        self.staged = [c.safe_voltage_v for c in self.cfgs]
        try:
            self.write_pins()
            self.volts = [c.safe_voltage_v for c in self.cfgs]
        except ni.errors.DaqError as exc:
            if exc.error_code not in daq.WATCHDOG_EXPIRED_CODES:
                self.close_tasks()
                raise DriverConfigError(f"nidaqmx driver: {exc}") from None
            # an earlier process stopped petting the watchdog: the AO sits at its expiration state,
            # locked until the expiration is cleared (start and safe_output do)
            self.device_expired = True
            self.volts = [math.nan] * len(self.cfgs)
        self._arm_watchdog()
        if self.device_expired and self.wd is None:
            self.close_tasks()
            raise DriverConfigError(f"nidaqmx driver: {self.name}'s hardware watchdog expired (an earlier run "
                                    f"stopped petting it) and this configuration arms none to clear it: set "
                                    f"watchdog.enabled to auto or true, or reset the device in NI MAX")
        self.tick = 0

    def _arm_watchdog(self) -> None:
        """Create the watchdog task with every slot's safe pin volts as its AO's expiration state (not started)."""
        ni, w = self._ni, self.cfg.watchdog
        if w.enabled is False:
            self.watchdog_note = "hardware watchdog off (watchdog.enabled: false)"
            return
        dev, phys = self.name, self.ao_channels
        wd = None
        try:
            wd = daq.watchdog_task(ni, dev, w.timeout_s)
            wd.cfg_watchdog_ao_expir_states([daq.ao_voltage_expiration(ni, c.ao_physical_channel,
                                                                       c.to_pin_v(c.safe_voltage_v))
                                             for c in self.cfgs])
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
            self.close_tasks()
            enabled = str(w.enabled).lower()
            if why is not None:
                raise DriverConfigError(f"nidaqmx driver config: watchdog.enabled: {enabled}, but {why} ({dev}, "
                                        f"{phys}); set it to auto or false to run without one. "
                                        f"NI-DAQmx: {exc}") from None
            raise DriverConfigError(f"nidaqmx driver config: watchdog: {dev}'s watchdog could not be armed (set "
                                    f"watchdog.enabled: false to run without it). NI-DAQmx: {exc}") from None
        self.wd = wd
        self.pet_every_s = w.timeout_s / PETS_PER_TIMEOUT
        self.pet_every_ticks = max(1, int(self.pet_every_s * self.cfg.rate_hz))
        goes = ", ".join(f"{c.ao_physical_channel} goes to {c.to_pin_v(c.safe_voltage_v):g} V at the pin "
                         f"(safe_voltage_v {c.safe_voltage_v:g} V)" for c in self.cfgs)
        self.watchdog_note = f"hardware watchdog armed on {dev}: {goes} after {w.timeout_s:g} s without a pet"
        log.info("%s", self.watchdog_note)

    def close_tasks(self) -> None:
        for task in (self.ai, self.ao, self.wd):
            if task is not None:
                try:
                    task.close()
                except Exception:  # noqa: BLE001 - closing what may be half open
                    pass
        self.ai = self.ao = self.wd = self.reader = self.writer = None
        self.running = self.wd_running = False

    def write_pins(self) -> None:
        """Every channel's ``pins`` in one write."""
        self.writer.write_one_sample(self.pins, timeout=self.cfg.timeout_s)

    def safe_pins(self) -> None:
        """What the device holds after its watchdog expired: every channel's expiration state."""
        for j, c in enumerate(self.cfgs):
            self.pins[j] = c.to_pin_v(c.safe_voltage_v)
            self.staged[j] = self.volts[j] = c.safe_voltage_v

    def start_tasks(self) -> None:
        if self.cfg.timing == "hw_single_point":
            self.ao.start()
            self.ai.start()  # AO is clocked by the AI sample clock: start AI last
        self.running = True

    def start_watchdog(self) -> None:
        """Start the timer (before any other task: cDAQ chassis require it); clear an expiration an
        earlier process left, then drive every safe output."""
        wd = self.wd
        if wd is None or self.wd_running:
            return
        wd.start()
        self.wd_running = True
        if self.device_expired or wd.expired:
            wd.clear_expiration()
            self.safe_pins()
            self.write_pins()
            self.device_expired = False
            log.warning("nidaqmx: cleared a hardware watchdog expiration left by an earlier run on %s", self.name)
        self.pet_due_t, self.pet_left = -math.inf, 0  # the first read pets

    def begin(self) -> bool:
        """The first tick after start: start the timer, then the tasks. False (and a latched FAULT,
        NI's text in every slot's error) when the device refuses."""
        self.begin_pending = False
        try:
            self.start_watchdog()
            self.start_tasks()
        except self._ni.errors.DaqError as exc:
            for j in range(len(self.cfgs)):
                self.errors[j] = f"start: {exc}"
            self.latched = DEVICE_FAULT
            return False
        return True

    def run(self) -> None:
        """Start: at the first tick when the watchdog is armed, else now."""
        self.latched = None
        if self.wd is not None:
            self.begin_pending = True  # the timer and the tasks start at the first tick
            return
        try:
            self.start_tasks()
        except self._ni.errors.DaqError as exc:
            raise DriverConfigError(f"nidaqmx driver: start: {exc}") from None

    def halt(self) -> None:
        """Stop the tasks and the timer (every output already safe); an expiration this process saw
        is cleared, so the device is left unlocked."""
        self.begin_pending = False
        if self.wd_expired:
            self.clear_expiration()
        errors = self._ni.errors
        for task in (self.ai, self.ao):
            try:
                task.stop()
            except errors.DaqError:
                pass
        self.running = False
        if self.wd_running:  # the output is safe: disarm
            try:
                self.wd.stop()
            except errors.DaqError:
                pass
            self.wd_running = False
        self.latched = None
        for j in range(len(self.cfgs)):
            self.fault_next[j] = None

    def clear_expiration(self) -> None:
        """Clear an expiration this process saw and drive the safe outputs again; a timer that is not
        running (or a device that refuses) is left to the next start, which clears it."""
        self.wd_expired = False
        if not self.wd_running:
            self.device_expired = True
            return
        try:
            self.wd.clear_expiration()
            self.safe_pins()
            self.write_pins()
        except self._ni.errors.DaqError as exc:
            for j in range(len(self.cfgs)):
                self.errors[j] = str(exc)
            self.device_expired = True

    # -- per tick --------------------------------------------------------------------------------
    def sample(self, t: float) -> None:
        """One AI read of every channel: in hardware-timed single point it returns at the next
        sample clock edge. A DAQmx error is every slot's fault, their values NaN."""
        buf = self.ai_buf
        try:
            self.reader.read_one_sample(buf, timeout=self.cfg.timeout_s)
        except self._ni.errors.DaqError as exc:
            for j in range(len(self.cfgs)):
                self.ai_v[j] = math.nan
            # a late sample in hardware-timed mode (or any other DAQmx error on read) ends control:
            # the loop faults to the safe output; last_error says what NI-DAQmx reported
            self.fault(exc)
        else:
            for j in range(len(self.cfgs)):
                self.ai_v[j] = buf.item(j)
        self.sampled_at_s = t
        for j in range(len(self.cfgs)):
            self.fresh[j] = True

    def wait_tick(self) -> float:
        """Block until the device's next sample clock edge (the AI read) and return its time [s]."""
        rate = self.cfg.rate_hz
        if self.begin_pending:
            self.begin()
        t = self.tick / rate
        if self.running:
            self.sample(t)
        else:  # the tasks would not start (a latched FAULT): keep the loop's pace without a clock
            time.sleep(1.0 / rate)
        self.tick += 1
        return t

    def flush(self) -> TickResult:
        """This tick's pin volts of every channel in one write."""
        try:
            self.write_pins()
        except self._ni.errors.DaqError as exc:
            return self.fault(exc)
        for j in range(len(self.cfgs)):
            self.volts[j] = self.staged[j]
        return OK

    def fault(self, exc) -> TickResult:
        """A DAQmx error in a tick, every slot's: a watchdog expiry is latched until recover, with
        each slot's safe output held by the device; anything else each slot's next read reports."""
        if self.wd is not None and exc.error_code in daq.WATCHDOG_EXPIRED_CODES:
            self.wd_expired = True
            self.safe_pins()  # the DAQ holds the expiration states: the safe outputs
            timeout = self.cfg.watchdog.timeout_s
            for j, c in enumerate(self.cfgs):
                self.errors[j] = (f"hardware watchdog expired: no pet within {timeout:g} s, so {self.name} drove "
                                  f"{c.ao_physical_channel} to {c.to_pin_v(c.safe_voltage_v):g} V at the pin "
                                  f"(safe_voltage_v {c.safe_voltage_v:g} V) by itself; recover() clears it. "
                                  f"NI-DAQmx: {exc}")
            self.latched = DEVICE_FAULT
            return DEVICE_FAULT
        text = str(exc)
        for j in range(len(self.cfgs)):
            self.errors[j] = text
            self.fault_next[j] = DEVICE_FAULT
        return DEVICE_FAULT

    def pet(self, t: float) -> TickResult:
        """Reset the watchdog timer (from slot 0's read); the next pet is due timeout_s / 4 of tick
        time on, or after as many ticks at rate_hz, whichever comes first."""
        try:
            self.wd.reset_timer()
        except self._ni.errors.DaqError as exc:
            return self.fault(exc)
        self.pet_due_t = t + self.pet_every_s
        self.pet_left = self.pet_every_ticks
        return OK

    # -- a slot's lifecycle ----------------------------------------------------------------------
    def start_slot(self, j: int) -> None:
        self.fault_next[j] = None
        self.fresh[j] = False
        self.errors[j] = ""
        if self.started == 0:
            self.run()
        self.started += 1

    def write_safe(self, j: int, safe_voltage_v: float) -> None:
        """Drive slot j to its safe output now (the other channels keep theirs); an expiry seen here
        is every slot's fault, anything else this slot's error text."""
        c = self.cfgs[j]
        self.pins[j] = c.to_pin_v(safe_voltage_v)
        self.staged[j] = safe_voltage_v
        try:
            self.write_pins()
            self.volts[j] = safe_voltage_v
        except self._ni.errors.DaqError as exc:
            if self.wd is not None and exc.error_code in daq.WATCHDOG_EXPIRED_CODES:
                self.fault(exc)  # expired while nobody looked: the AO is locked at the safe state
            else:
                self.errors[j] = str(exc)

    def stop_slot(self, j: int, safe_voltage_v: float) -> None:
        """Slot j to its safe output; the tasks stop with the last slot that stops."""
        self.write_safe(j, safe_voltage_v)
        self.started -= 1
        self.fault_next[j] = None
        if self.started <= 0:
            self.started = 0
            self.halt()

    def recover_slot(self, j: int, safe_voltage_v: float) -> None:
        """Clear the watchdog's expiration and drive slot j's safe output. Slot 0 (the loop recovers
        every axis in its order), or any slot of a device still latched, restarts the tasks (at the
        next tick when the watchdog is armed). Tick time goes on from where it was."""
        if self.wd_expired and self.wd_running:
            try:
                self.wd.clear_expiration()
            except self._ni.errors.DaqError as exc:
                raise DriverConfigError(f"nidaqmx driver: recover: clearing the watchdog expiration: {exc}") from None
            self.wd_expired = False
        self.write_safe(j, safe_voltage_v)
        self.errors[j] = ""
        self.fault_next[j] = None
        if j == 0 or self.latched is not None:
            self.halt()
            self.run()

    def force_safe(self, safe_voltage_v: float) -> None:
        """The dead-process path (a fresh, lone slot). The build already wrote the safe output, unless
        the device's watchdog had expired and locked the AO: then clear the expiration and write it."""
        if not self.device_expired:
            return
        wd = self.wd
        try:
            wd.start()
            try:
                wd.clear_expiration()
                self.write_safe(self.last, safe_voltage_v)
                self.device_expired = False
            finally:
                wd.stop()
        except self._ni.errors.DaqError as exc:
            raise DriverConfigError(f"nidaqmx driver: safe_output: {exc}") from None

    def close_slot(self) -> None:
        self.open_slots -= 1
        if self.open_slots <= 0:
            self.close_tasks()


_DEVICES: weakref.WeakValueDictionary[str, Device] = weakref.WeakValueDictionary()


def join(ni: Any, cfg: NidaqmxConfig) -> tuple[Device, int]:
    """The device ``cfg.device`` of this process with ``cfg``'s channels in a new slot, its tasks
    rebuilt: (device, slot). DriverConfigError when the slot cannot join (nothing changed then)."""
    dev = _DEVICES.get(cfg.device)
    if dev is None or dev.open_slots <= 0 or dev._ni is not ni:  # (another nidaqmx: a test's fresh fake)
        dev = Device(ni, cfg.device)
        _DEVICES[cfg.device] = dev
    else:
        dev._refuse(cfg)
    j = dev._add(cfg)
    try:
        dev.build()
    except BaseException:
        dev._drop_last()
        if dev.open_slots > 0:
            try:
                dev.build()  # the others as they were
            except Exception:  # noqa: BLE001 - the join's own error is the one raised
                pass
        raise
    return dev, j
