"""What an NI-DAQmx host offers, read before anything touches an output (tools/hil_check.py): the
runtime, and per device whether it supports hardware-timed single point and an AO watchdog
expiration state.

Nothing here starts a task or writes a value. Hardware-timed single point is read from the
device's sample modes (``ai_samp_modes``, ``ao_samp_modes``). The AO watchdog is probed as the
driver arms it — a watchdog task on the device (a cDAQ module's: its chassis) given one AO
expiration state, then closed without being started, so the timer never runs and the state
never reaches the pin. For the configured AO channel the state is the configured safe voltage at
the pin; on other devices their first AO channel at 0 V.
"""

from __future__ import annotations

from dataclasses import dataclass

from piezod_nidaqmx import daq
from piezod_nidaqmx.config import parse


@dataclass(frozen=True)
class DeviceSurvey:
    name: str
    product_type: str
    hw_single_point: bool | None  # None: no analog I/O, or the device would not say
    ao_watchdog: bool | None  # None: no AO channel, or the probe failed for another reason
    notes: tuple[str, ...] = ()  # why None / why not, with NI's code
    analog_io: bool = True  # False: no AI or AO channel of its own (a cDAQ chassis: its modules are listed)

    def line(self) -> str:
        if not self.analog_io:
            return f"{self.name} ({self.product_type}): no analog I/O of its own"

        def word(v):
            return "?" if v is None else ("yes" if v else "no")

        text = (f"{self.name} ({self.product_type}): hardware-timed single point {word(self.hw_single_point)}; "
                f"AO watchdog expiration states {word(self.ao_watchdog)}")
        return text + (f" ({'; '.join(self.notes)})" if self.notes else "")


@dataclass(frozen=True)
class HostSurvey:
    runtime_problem: str | None  # None: the NI-DAQmx runtime answers
    driver_version: str = ""  # the runtime's version, e.g. "25.5.0"
    devices: tuple[DeviceSurvey, ...] = ()

    def device(self, name: str) -> DeviceSurvey | None:
        return next((d for d in self.devices if d.name == name), None)


def survey(config: dict) -> HostSurvey:
    """The runtime and every device on this host. ``config`` is the driver's (``driver_config``):
    it names the AO channel and safe voltage the watchdog probe uses (DriverConfigError when it is
    invalid). Without the nidaqmx package or the NI-DAQmx runtime, ``runtime_problem`` says which."""
    cfg = parse(config)
    try:
        ni = daq.load()
    except ImportError as exc:
        return HostSurvey(runtime_problem=str(exc))
    why = daq.runtime_problem(ni)
    if why is not None:
        return HostSurvey(runtime_problem=why)
    local = ni.system.System.local()
    v = local.driver_version
    version = f"{v.major_version}.{v.minor_version}.{v.update_version}"
    return HostSurvey(None, version, tuple(_device(ni, dev, cfg) for dev in local.devices))


def _first_line(exc) -> str:
    return f"NI-DAQmx {exc.error_code}: {str(exc).splitlines()[0]}"


def _device(ni, dev, cfg) -> DeviceSurvey:
    notes = []
    try:
        product = dev.product_type
    except ni.errors.DaqError:
        product = "unknown product"
    ai = dev.ai_physical_chans.channel_names
    ao = dev.ao_physical_chans.channel_names
    if not ai and not ao:
        return DeviceSurvey(dev.name, product, None, None, analog_io=False)
    hwtsp = None
    try:
        single = ni.constants.AcquisitionType.HW_TIMED_SINGLE_POINT
        hwtsp = (not ai or single in dev.ai_samp_modes) and (not ao or single in dev.ao_samp_modes)
    except ni.errors.DaqError as exc:
        notes.append(f"sample modes: {_first_line(exc)}")
    watchdog = None
    if ao:
        watchdog, note = _probe_ao_watchdog(ni, dev, ao, cfg)
        if note:
            notes.append(note)
    return DeviceSurvey(dev.name, product, hwtsp, watchdog, tuple(notes))


def _probe_ao_watchdog(ni, dev, ao_channels, cfg) -> tuple[bool | None, str]:
    try:
        owner = dev.compact_daq_chassis_device.name  # a C Series module: the chassis owns the timer
    except ni.errors.DaqError:
        owner = dev.name
    configured = cfg.ao_physical_channel in ao_channels
    channel = cfg.ao_physical_channel if configured else ao_channels[0]
    pin_v = cfg.to_pin_v(cfg.safe_voltage_v) if configured else 0.0
    wd = None
    try:
        wd = daq.watchdog_task(ni, owner, 1.0)  # never started: the timer does not run
        wd.cfg_watchdog_ao_expir_states([daq.ao_voltage_expiration(ni, channel, pin_v)])
    except ni.errors.DaqError as exc:
        why = daq.WATCHDOG_UNSUPPORTED_CODES.get(exc.error_code)
        if why is not None:
            return False, f"{why}, {_first_line(exc)}"
        return None, f"watchdog probe on {owner}: {_first_line(exc)}"
    finally:
        if wd is not None:
            wd.close()
    return True, f"{channel} probed on {owner}"
