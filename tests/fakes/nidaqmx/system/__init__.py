"""Fake nidaqmx.system: System.local().devices from FAKE_NIDAQMX_DEVICES (default Dev1), and the
watchdog (``nidaqmx.system.watchdog``) exported as the real package does."""

import os


def device_names() -> list[str]:
    return [d for d in os.environ.get("FAKE_NIDAQMX_DEVICES", "Dev1").split(",") if d]


class _Device:
    def __init__(self, name):
        self.name = name


class System:
    @staticmethod
    def local():
        return System()

    @property
    def devices(self):
        return [_Device(n) for n in device_names()]


from nidaqmx.system import watchdog  # noqa: E402  (needs device_names above)
from nidaqmx.system.watchdog import AOExpirationState, WatchdogTask  # noqa: E402

__all__ = ["AOExpirationState", "System", "WatchdogTask", "device_names", "watchdog"]
