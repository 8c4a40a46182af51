"""The only module of piezod that imports nidaqmx (an optional extra: pip install 'piezod[nidaqmx]').

Everything the driver needs from NI-DAQmx goes through here: tasks, channels, timing, the watchdog
task, the error type and its codes, the device list, whether the NI-DAQmx runtime is there.

Two installs make a working host: the ``nidaqmx`` Python package (PyPI, any machine) and NI's
NI-DAQmx runtime (ni.com), the C library the package calls. With the package alone ``import
nidaqmx`` succeeds and the first call that needs the library (``System.local()``, ``Task()``,
``WatchdogTask()``) raises ``nidaqmx.errors.DaqNotFoundError`` — not a ``DaqError``.
``runtime_problem`` asks ``System.local()`` for the runtime's version: it loads the library and
creates no task, so no output is touched (docs/nidaqmx.md#no-ni-daqmx-runtime-a-clear-answer).
"""

from __future__ import annotations

INSTALL_HINT = "pip install 'piezod[nidaqmx]' (and NI-DAQmx from ni.com on the DAQ host)"
RUNTIME_NOT_FOUND = "nidaqmx package installed, NI-DAQmx runtime not found: install NI-DAQmx from ni.com"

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

# every code above by its name in nidaqmx.error_codes.DAQmxErrors (what a real DaqError's
# error_type is); tests/drivers/test_nidaqmx_conformance.py holds them to the real package
ERROR_NAMES = {
    -209800: "READ_NOT_COMPLETE_BEFORE_SAMP_CLK",
    -209801: "WRITE_NOT_COMPLETE_BEFORE_SAMP_CLK",
    -209802: "WAIT_FOR_NEXT_SAMP_CLK_DETECTED_MISSED_SAMP_CLK",
    -209803: "WAIT_FOR_NEXT_SAMP_CLK_DETECTED_3_OR_MORE_SAMP_CLKS",
    -200662: "WATCHDOG_TIMER_NOT_SUPPORTED",
    -200452: "ATTRIBUTE_NOT_SUPPORTED_IN_TASK_CONTEXT",
    -200678: "WRITE_FAILED_BECAUSE_WATCHDOG_EXPIRED",
    -200644: "CANT_RESET_EXPIRED_WATCHDOG",
    -201434: "CONFIG_FAILED_BECAUSE_WATCHDOG_EXPIRED",
    -200712: "INPUT_CFG_FAILED_BECAUSE_WATCHDOG_EXPIRED",
    -200681: "ROUTE_FAILED_BECAUSE_WATCHDOG_EXPIRED",
}


def load():
    """The nidaqmx module, or ImportError with the install hint."""
    try:
        import nidaqmx
        import nidaqmx.constants
        import nidaqmx.errors
        import nidaqmx.stream_readers
        import nidaqmx.stream_writers
        import nidaqmx.system
        import nidaqmx.system.watchdog
    except ImportError as exc:
        raise ImportError(f"nidaqmx is not installed: {INSTALL_HINT}") from exc
    return nidaqmx


def sample_reader(ni, task):
    """The loop's AI read: one sample of every channel of ``task`` into a preallocated float64 array
    (``read_one_sample(data, timeout)``), one DAQmx call. ``Task.read`` would ask the library for
    the task's channels and their type on every call and build a new list; the array's shape is
    the caller's to get right (the device's, fixed when its tasks are built), so the reader's own
    per-call shape check (another library query) is off."""
    reader = ni.stream_readers.AnalogMultiChannelReader(task.in_stream)
    reader.verify_array_shape = False
    return reader


def sample_writer(ni, task):
    """The loop's AO write: one sample to every channel of ``task`` from a float64 array
    (``write_one_sample(data, timeout)``), one DAQmx call, as ``sample_reader``."""
    writer = ni.stream_writers.AnalogMultiChannelWriter(task.out_stream)
    writer.verify_array_shape = False
    return writer


def watchdog_task(ni, device: str, timeout_s: float):
    """A watchdog timer task on ``device`` (not started: the timer runs from ``start()``)."""
    return ni.system.watchdog.WatchdogTask(device, f"piezod-wd-{device}", timeout=timeout_s)


def ao_voltage_expiration(ni, physical_channel: str, pin_v: float):
    """The expiration state that drives ``physical_channel`` to ``pin_v`` [V] when the timer expires."""
    return ni.system.watchdog.AOExpirationState(physical_channel=physical_channel, expiration_state=pin_v,
                                                output_type=ni.constants.WatchdogAOExpirState.VOLTAGE)


def runtime_problem(ni) -> str | None:
    """None when the NI-DAQmx runtime answers, else why not and how to fix it. Loads NI's library
    (``System.local().driver_version``); creates no task and touches no output."""
    try:
        ni.system.System.local().driver_version  # noqa: B018 - the call is the probe
    except ni.errors.DaqNotFoundError:
        return RUNTIME_NOT_FOUND
    except ni.errors.DaqNotSupportedError as exc:
        return f"nidaqmx package installed, but NI-DAQmx does not run on this platform: {exc}"
    except ni.errors.DaqError as exc:
        return f"nidaqmx package installed, but the NI-DAQmx runtime does not answer: {str(exc).splitlines()[0]}"
    return None


def available() -> str | None:
    """None when nidaqmx imports and the NI-DAQmx runtime answers, else why not and how to fix it."""
    try:
        ni = load()
    except ImportError as exc:
        return str(exc)
    return runtime_problem(ni)
