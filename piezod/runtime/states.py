"""The daemon's states, fault reasons and event kinds: closed sets with stable numeric codes
(they cross process boundaries in shared memory and appear in the protocol)."""

from __future__ import annotations

import enum


class State(enum.IntEnum):
    IDLE = 0  # no run; output at the safe voltage
    RUNNING = 1  # tracking a trajectory
    STREAMING = 2  # tracking setpoints streamed over the bus, under a watchdog
    HOLDING = 3  # closed-loop hold of the last setpoint
    FAULT = 4  # output brought to the safe voltage; needs reset
    STOPPING = 5  # ramping to the safe voltage on the way to idle


class Fault(enum.IntEnum):
    NONE = 0
    SENSOR_NONFINITE = 1
    SENSOR_STALE = 2
    SENSOR_OUT_OF_RANGE = 3
    SENSOR_JUMP = 4
    SENSOR_SATURATED = 5
    TRACKING_ERROR = 6
    STREAM_WATCHDOG = 7
    ESTOP = 8
    DRIVER_FAULT = 9
    LOOP_STALL = 10
    LOOP_DIED = 11


FAULT_TEXT = {
    Fault.NONE: "",
    Fault.SENSOR_NONFINITE: "sensor: no valid reading for more than max_bad_readings ticks",
    Fault.SENSOR_STALE: "sensor: the same reading for more than stale_ticks ticks (stuck)",
    Fault.SENSOR_OUT_OF_RANGE: "sensor: position outside position_limits_nm",
    Fault.SENSOR_JUMP: "sensor: reading jumped by more than max_jump_nm in one tick",
    Fault.SENSOR_SATURATED: "sensor: the driver reports saturation",
    Fault.TRACKING_ERROR: "tracking error above max_error_nm for more than max_error_ticks ticks",
    Fault.STREAM_WATCHDOG: "streaming: no setpoint for stream_timeout_s",
    Fault.ESTOP: "emergency stop",
    Fault.DRIVER_FAULT: "driver: a read or write returned FAULT",
    Fault.LOOP_STALL: "loop: no tick for longer than safety.max_gap_s",
    Fault.LOOP_DIED: "loop: the loop process ended; the output was brought to safe by the recovery path",
}


class Event(enum.IntEnum):
    STATE = 1  # a transition: from, to, reason
    RUN_STARTED = 2
    RUN_FINISHED = 3
    RUN_ENDED = 4  # stopped, held, aborted by a fault or shutdown before its end
    WARNING = 5
    COMMAND_REFUSED = 6
    OUTPUT_SAFE = 7  # after a fault or a stop: the output has reached the safe voltage
    STALL = 8  # the loop had no tick for a while (arg: the gap [s])


class Command(enum.IntEnum):
    RUN = 1
    STOP = 2
    HOLD = 3
    ESTOP = 4
    RESET = 5
    STREAM = 6
    SHUTDOWN = 7


class Refusal(enum.IntEnum):
    OK = 0
    BUSY = 1  # a run or stream is in progress
    IN_FAULT = 2  # only reset and estop are taken in fault
    NOT_APPLICABLE = 3  # e.g. hold while idle, reset while not in fault
    BAD_REQUEST = 4
    FAILED = 5  # taken, but the device could not do it (e.g. recover() failed on reset)

