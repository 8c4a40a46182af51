"""The only module of piezod that imports nidaqmx (an optional extra: pip install 'piezod[nidaqmx]').

Everything the driver needs from NI-DAQmx goes through here: tasks, channels, timing, the watchdog
task, the error type and its codes, the device list.
"""

from __future__ import annotations

INSTALL_HINT = "pip install 'piezod[nidaqmx]' (and NI-DAQmx from ni.com on the DAQ host)"

# NI-DAQmx error codes the driver treats as "the loop was late" (hardware-timed single point)
LATE_CODES = {
    -209800: "read not complete before the next sample clock",
    -209801: "write not complete before the next sample clock",
    -209802: "a sample clock was missed",
    -209803: "three or more sample clocks were missed",
}

# arming the watchdog failed because the device cannot do it: watchdog.enabled auto runs without it
WATCHDOG_UNSUPPORTED_CODES = {
    -200662: "the device has no watchdog timer",  # DAQmxErrorWatchdogTimerNotSupported
    -200452: "the device's watchdog cannot set this analog output",  # property not supported by the device
}

# an operation refused because the device's watchdog timer expired (the outputs are at their
# expiration states until the expiration is cleared)
WATCHDOG_EXPIRED_CODES = {
    -200678,  # DAQmxErrorWriteFailedBecauseWatchdogExpired
    -200644,  # DAQmxErrorCantResetExpiredWatchdog
    -201434,  # DAQmxErrorConfigFailedBecauseWatchdogExpired
    -200712,  # DAQmxErrorInputCfgFailedBecauseWatchdogExpired
    -200681,  # DAQmxErrorRouteFailedBecauseWatchdogExpired
}


def load():
    """The nidaqmx module, or ImportError with the install hint."""
    try:
        import nidaqmx
        import nidaqmx.constants
        import nidaqmx.errors
        import nidaqmx.system
        import nidaqmx.system.watchdog
    except ImportError as exc:
        raise ImportError(f"nidaqmx is not installed: {INSTALL_HINT}") from exc
    return nidaqmx


def watchdog_task(ni, device: str, timeout_s: float):
    """A watchdog timer task on ``device`` (not started: the timer runs from ``start()``)."""
    return ni.system.watchdog.WatchdogTask(device, f"piezod-wd-{device}", timeout=timeout_s)


def ao_voltage_expiration(ni, physical_channel: str, pin_v: float):
    """The expiration state that drives ``physical_channel`` to ``pin_v`` [V] when the timer expires."""
    return ni.system.watchdog.AOExpirationState(physical_channel=physical_channel, expiration_state=pin_v,
                                                output_type=ni.constants.WatchdogAOExpirState.VOLTAGE)


def available() -> str | None:
    """None when nidaqmx imports, else why not and how to fix it."""
    try:
        load()
    except ImportError as exc:
        return str(exc)
    return None
