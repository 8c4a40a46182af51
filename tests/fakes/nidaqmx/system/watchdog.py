"""Fake nidaqmx.system.watchdog: ``WatchdogTask`` (as FakeWatchdogTask) over one watchdog timer per
device, the hardware's.

The timer runs on the fake's clock (``nidaqmx.now_s()``: ``nidaqmx.clock``, which tests replace,
plus the time the fake passed without sleeping), so a test moves time instead of sleeping. The
timer is evaluated whenever anything looks at the fake device (an AO write, an AI read, a pet,
``expired``, ``nidaqmx.ao_pin_v``): if it ran past its timeout since the last pet it has expired
at that moment, whether or not the process that armed it is still there, and the expiration
states are on the pins. The expiration is a latch of the device, not of the task: AO writes to a
guarded channel fail with NI-DAQmx −200678 and a pet with −200644 until a started watchdog task of
that device clears it.

Devices (comma lists, read at each call): FAKE_NIDAQMX_NO_WATCHDOG — no watchdog timer at all
(``WatchdogTask`` raises −200662); FAKE_NIDAQMX_NO_AO_WATCHDOG — a watchdog for digital lines only
(``cfg_watchdog_ao_expir_states`` raises −200452, "Specified property is not supported by the
device …", as NI documents for X Series, whose timer guards DIO and PFI lines). The error texts
follow NI's error names; the codes are NI's.
"""

from __future__ import annotations

import collections
import os

import nidaqmx
from nidaqmx.errors import DaqError

AOExpirationState = collections.namedtuple("AOExpirationState",
                                           ["physical_channel", "expiration_state", "output_type"])

MAX_TIMEOUT_S = (2**32 - 1) * 8e-9  # X Series: a 32-bit counter of 8 ns (about 34 s)


def _listed(var: str, device: str) -> bool:
    return device in [d for d in os.environ.get(var, "").split(",") if d]


class _Timer:
    """A device's watchdog timer: the hardware, which outlives the task (and process) that armed it."""

    def __init__(self) -> None:
        self.running = False
        self.timeout_s = -1.0
        self.last_pet_s = 0.0
        self.expired = False
        self.states: tuple = ()
        self.owner = None


TIMERS: dict[str, _Timer] = {}


def settle() -> None:
    """What the timers have done by now: one past its timeout expires and drives its AO pins."""
    now = nidaqmx.now_s()
    for device, tm in TIMERS.items():
        if tm.running and not tm.expired and tm.timeout_s > 0 and now - tm.last_pet_s > tm.timeout_s:
            tm.expired = True
            nidaqmx.CALLS.append((device, "watchdog_expired", tm.last_pet_s + tm.timeout_s))
            for phys, pin_v, _ in tm.states:
                nidaqmx.set_ao(phys, pin_v)


def guarded_and_expired(physical_channel: str) -> bool:
    """True when an expired watchdog holds this output at its expiration state."""
    settle()
    return any(tm.expired and any(s[0] == physical_channel for s in tm.states) for tm in TIMERS.values())


class FakeWatchdogTask:
    """nidaqmx.system.watchdog.WatchdogTask as piezod uses it."""

    def __init__(self, device_name, task_name="", timeout=10, grpc_options=None):
        if device_name not in nidaqmx.system.device_names():
            raise DaqError(f"Device identifier is invalid.\nDevice Specified: {device_name}", -200220, task_name)
        if _listed("FAKE_NIDAQMX_NO_WATCHDOG", device_name):
            raise DaqError(f"Watchdog timer is not supported by the device.\nDevice: {device_name}", -200662,
                           task_name)
        if not (timeout == -1 or 0 < timeout <= MAX_TIMEOUT_S):
            raise DaqError(f"Watchdog timer timeout is out of range and is not a special value.\n"
                           f"Requested Value: {timeout}", -200668, task_name)
        self.name = task_name
        self.device = device_name
        self.timeout = float(timeout)
        self.states: tuple = ()
        self.running = False
        nidaqmx.CALLS.append((self.name, "WatchdogTask", device_name, timeout))

    def cfg_watchdog_ao_expir_states(self, expiration_states):
        if _listed("FAKE_NIDAQMX_NO_AO_WATCHDOG", self.device):
            chans = ", ".join(e.physical_channel for e in expiration_states)
            raise DaqError("Specified property is not supported by the device or is not applicable to the task.\n"
                           f"Property: DAQmx_Watchdog_AO_ExpirState\nChannel Name: {chans}", -200452, self.name)
        states = []
        for e in expiration_states:
            if e.physical_channel.split("/")[0] not in nidaqmx.system.device_names():
                raise DaqError(f"Physical channel specified does not exist on this device.\n"
                               f"Physical Channel Name: {e.physical_channel}", -200170, self.name)
            e.output_type.value  # noqa: B018 - the real method reads the enum's value
            states.append((e.physical_channel, float(e.expiration_state), e.output_type))
        self.states = tuple(states)
        nidaqmx.CALLS.append((self.name, "cfg_watchdog_ao_expir_states", self.states))
        return list(expiration_states)

    def start(self):
        settle()
        tm = TIMERS.setdefault(self.device, _Timer())
        tm.running, tm.timeout_s, tm.states, tm.owner = True, self.timeout, self.states, self
        tm.last_pet_s = nidaqmx.now_s()  # an expiration latched before stays latched
        self.running = True
        nidaqmx.CALLS.append((self.name, "start"))

    def _timer(self, action: str) -> _Timer:
        if not self.running:  # not modelled: piezod must only pet or clear a started task
            raise RuntimeError(f"fake nidaqmx: {action}() on watchdog task {self.name!r}, which is not running")
        settle()
        return TIMERS[self.device]

    def reset_timer(self):
        tm = self._timer("reset_timer")
        if tm.expired:
            raise DaqError("Watchdog timer expired; an expired watchdog timer cannot be reset. Clear the expiration "
                           "first.", -200644, self.name)
        tm.last_pet_s = nidaqmx.now_s()
        nidaqmx.CALLS.append((self.name, "reset_timer"))

    @property
    def expired(self):
        if not self.running:
            raise DaqError("Cannot get property when task is not reserved, committed or running.\n"
                           "Property: DAQmx_Watchdog_HasExpired", -200983, self.name)
        settle()
        return TIMERS[self.device].expired

    def clear_expiration(self):
        tm = self._timer("clear_expiration")
        tm.expired = False
        tm.last_pet_s = nidaqmx.now_s()
        nidaqmx.CALLS.append((self.name, "clear_expiration"))

    def stop(self):
        settle()
        tm = TIMERS.get(self.device)
        if self.running and tm is not None and tm.owner is self:
            tm.running = False
        self.running = False
        nidaqmx.CALLS.append((self.name, "stop"))

    def close(self):
        if self.running:
            self.stop()
        nidaqmx.CALLS.append((self.name, "close"))


WatchdogTask = FakeWatchdogTask
