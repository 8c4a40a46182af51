"""Fake nidaqmx.system: ``System.local()`` with its ``devices`` (from FAKE_NIDAQMX_DEVICES, default
Dev1) and ``driver_version``, ``Device``, and the watchdog (``nidaqmx.system.watchdog``) exported as
the real package does.

A device named ``cDAQ<n>`` is a CompactDAQ chassis (no analog I/O of its own); ``cDAQ<n>Mod<m>`` is
a module in it (``compact_daq_chassis_device``). Every other device has ai0..ai3 and ao0..ao1.
FAKE_NIDAQMX_NO_HWTSP (comma list): devices whose sample modes lack hardware-timed single point.
FAKE_NIDAQMX_NO_RUNTIME (any value): the host has the package but no NI-DAQmx runtime —
``System()``, ``Task()`` and ``WatchdogTask()`` raise ``DaqNotFoundError`` with the real package's
text, as the real 1.7.0 does on such a host.
"""

from __future__ import annotations

import os
import re

from nidaqmx import constants, errors, types

FAKE_ONLY = ("device_names", "require_runtime", "DRIVER_VERSION")
DRIVER_VERSION = types.DriverVersion(25, 5, 0)  # the fake runtime's NI-DAQmx version


def device_names() -> list[str]:
    return [d for d in os.environ.get("FAKE_NIDAQMX_DEVICES", "Dev1").split(",") if d]


def require_runtime() -> None:
    """What the real package's interpreter does first: load NI's library, or DaqNotFoundError."""
    if os.environ.get("FAKE_NIDAQMX_NO_RUNTIME"):
        raise errors.DaqNotFoundError(errors.DAQ_NOT_FOUND_MESSAGE)


def _chassis(name: str) -> bool:
    return re.fullmatch(r"cDAQ\d+", name) is not None


class _AIPhysicalChannelCollection:
    def __init__(self, device, names):
        self._names = [f"{device}/{n}" for n in names]

    def __len__(self):
        return len(self._names)

    @property
    def channel_names(self):
        return list(self._names)


class _AOPhysicalChannelCollection(_AIPhysicalChannelCollection):
    pass


class Device:
    def __init__(self, name, *, grpc_options=None):
        self._name = name

    @property
    def name(self):
        return self._name

    @property
    def product_type(self):
        if _chassis(self._name):
            return "cDAQ-9189"
        return "NI 9263" if "Mod" in self._name else "PCIe-6363"

    @property
    def ai_samp_modes(self):
        return self._modes()

    @property
    def ao_samp_modes(self):
        return self._modes()

    def _modes(self):
        if _chassis(self._name):
            return []
        modes = [constants.AcquisitionType.FINITE, constants.AcquisitionType.CONTINUOUS]
        if self._name not in os.environ.get("FAKE_NIDAQMX_NO_HWTSP", "").split(","):
            modes.append(constants.AcquisitionType.HW_TIMED_SINGLE_POINT)
        return modes

    @property
    def ai_physical_chans(self) -> _AIPhysicalChannelCollection:
        return _AIPhysicalChannelCollection(self._name, [] if _chassis(self._name) else ["ai0", "ai1", "ai2", "ai3"])

    @property
    def ao_physical_chans(self) -> _AOPhysicalChannelCollection:
        return _AOPhysicalChannelCollection(self._name, [] if _chassis(self._name) else ["ao0", "ao1"])

    @property
    def compact_daq_chassis_device(self) -> Device:
        m = re.fullmatch(r"(cDAQ\d+)Mod\d+", self._name)
        if m is None:
            raise errors.DaqError("Specified property is not supported by the device or is not applicable to the "
                                  f"task.\nProperty: DAQmx_Dev_CompactDAQ_ChassisDevName\nDevice: {self._name}",
                                  errors.DAQmxErrors.ATTR_NOT_SUPPORTED)
        return Device(m.group(1))


class _DeviceCollection:
    def __init__(self, names):
        self._names = names

    def __getitem__(self, index):
        return Device(self._names[index])

    def __iter__(self):
        return (Device(n) for n in self._names)

    def __len__(self):
        return len(self._names)

    @property
    def device_names(self):
        return list(self._names)


class System:
    def __init__(self, grpc_options=None):
        require_runtime()

    @staticmethod
    def local():
        return System()

    @property
    def devices(self) -> _DeviceCollection:
        return _DeviceCollection(device_names())

    @property
    def driver_version(self):
        return DRIVER_VERSION


from nidaqmx.system import watchdog  # noqa: E402  (needs device_names above)
from nidaqmx.system.watchdog import AOExpirationState, WatchdogTask  # noqa: E402

__all__ = ["AOExpirationState", "Device", "System", "WatchdogTask", "watchdog"]
