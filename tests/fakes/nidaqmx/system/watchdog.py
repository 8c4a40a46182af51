"""Fake nidaqmx.system.watchdog: ``WatchdogTask`` over one watchdog timer per device, the hardware's.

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
follow NI's error names; the codes are NI's (``nidaqmx.error_codes.DAQmxErrors``).
"""

from __future__ import annotations

import os

import nidaqmx
from nidaqmx.error_codes import DAQmxErrors as _E
from nidaqmx.errors import DaqError as _DaqError
from nidaqmx.types import AOExpirationState  # noqa: F401  (exported here, as the real package does)

FAKE_ONLY = ("MAX_TIMEOUT_S", "TIMERS", "settle", "guarded_and_expired", "_Timer")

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


class WatchdogTask:
    """nidaqmx.system.watchdog.WatchdogTask as piezod uses it."""

    def __init__(self, device_name, task_name="", timeout=10, grpc_options=None):
        nidaqmx.system.require_runtime()
        if device_name not in nidaqmx.system.device_names():
            raise _DaqError(f"Device identifier is invalid.\nDevice Specified: {device_name}", _E.INVALID_DEVICE_ID,
                            task_name)
        if _listed("FAKE_NIDAQMX_NO_WATCHDOG", device_name):
            raise _DaqError(f"Watchdog timer is not supported by the device.\nDevice: {device_name}",
                            _E.WATCHDOG_TIMER_NOT_SUPPORTED, task_name)
        if not (timeout == -1 or 0 < timeout <= MAX_TIMEOUT_S):
            raise _DaqError(f"Watchdog timer timeout is out of range and is not a special value.\n"
                            f"Requested Value: {timeout}", _E.WATCHDOG_TIMEOUT_OUT_OF_RANGE_AND_NOT_SPECIAL_VAL,
                            task_name)
        self._name = task_name
        self._device = device_name
        self._timeout = float(timeout)
        self._states: tuple = ()
        self._running = False
        nidaqmx.CALLS.append((self._name, "WatchdogTask", device_name, timeout))

    @property
    def name(self):
        return self._name

    @property
    def timeout(self):
        return self._timeout

    def cfg_watchdog_ao_expir_states(self, expiration_states):
        if _listed("FAKE_NIDAQMX_NO_AO_WATCHDOG", self._device):
            chans = ", ".join(e.physical_channel for e in expiration_states)
            raise _DaqError("Specified property is not supported by the device or is not applicable to the task.\n"
                            f"Property: DAQmx_Watchdog_AO_ExpirState\nChannel Name: {chans}",
                            _E.ATTRIBUTE_NOT_SUPPORTED_IN_TASK_CONTEXT, self._name)
        states = []
        for e in expiration_states:
            if e.physical_channel.split("/")[0] not in nidaqmx.system.device_names():
                raise _DaqError(f"Physical channel specified does not exist on this device.\n"
                                f"Physical Channel Name: {e.physical_channel}", _E.PHYSICAL_CHAN_DOES_NOT_EXIST,
                                self._name)
            e.output_type.value  # noqa: B018 - the real method reads the enum's value
            states.append((e.physical_channel, float(e.expiration_state), e.output_type))
        self._states = tuple(states)
        nidaqmx.CALLS.append((self._name, "cfg_watchdog_ao_expir_states", self._states))
        return list(expiration_states)

    def start(self):
        settle()
        tm = TIMERS.setdefault(self._device, _Timer())
        tm.running, tm.timeout_s, tm.states, tm.owner = True, self._timeout, self._states, self
        tm.last_pet_s = nidaqmx.now_s()  # an expiration latched before stays latched
        self._running = True
        nidaqmx.CALLS.append((self._name, "start"))

    def _timer(self, action: str) -> _Timer:
        if not self._running:  # not modelled: piezod must only pet or clear a started task
            raise RuntimeError(f"fake nidaqmx: {action}() on watchdog task {self._name!r}, which is not running")
        settle()
        return TIMERS[self._device]

    def reset_timer(self):
        tm = self._timer("reset_timer")
        if tm.expired:
            raise _DaqError("Watchdog timer expired; an expired watchdog timer cannot be reset. Clear the expiration "
                            "first.", _E.CANT_RESET_EXPIRED_WATCHDOG, self._name)
        tm.last_pet_s = nidaqmx.now_s()
        nidaqmx.CALLS.append((self._name, "reset_timer"))

    @property
    def expired(self):
        if not self._running:
            raise _DaqError("Cannot get property when task is not reserved, committed or running.\n"
                            "Property: DAQmx_Watchdog_HasExpired",
                            _E.CANNOT_GET_PROPERTY_WHEN_TASK_NOT_RESERVED_COMMITTED_OR_RUNNING, self._name)
        settle()
        return TIMERS[self._device].expired

    def clear_expiration(self):
        tm = self._timer("clear_expiration")
        tm.expired = False
        tm.last_pet_s = nidaqmx.now_s()
        nidaqmx.CALLS.append((self._name, "clear_expiration"))

    def stop(self):
        settle()
        tm = TIMERS.get(self._device)
        if self._running and tm is not None and tm.owner is self:
            tm.running = False
        self._running = False
        nidaqmx.CALLS.append((self._name, "stop"))

    def close(self):
        if self._running:
            self.stop()
        nidaqmx.CALLS.append((self._name, "close"))
