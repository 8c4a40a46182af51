"""The only module of piezod that imports nidaqmx (an optional extra: pip install 'piezod[nidaqmx]').

Everything the driver needs from NI-DAQmx goes through here: tasks, channels, timing, the error
type and its codes, the device list.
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


def load():
    """The nidaqmx module, or ImportError with the install hint."""
    try:
        import nidaqmx
        import nidaqmx.constants
        import nidaqmx.errors
        import nidaqmx.system
    except ImportError as exc:
        raise ImportError(f"nidaqmx is not installed: {INSTALL_HINT}") from exc
    return nidaqmx


def available() -> str | None:
    """None when nidaqmx imports, else why not and how to fix it."""
    try:
        load()
    except ImportError as exc:
        return str(exc)
    return None
