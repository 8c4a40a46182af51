"""Fake nidaqmx.error_codes: the NI-DAQmx error codes the fake raises and the driver reads, named
and numbered as the real ``DAQmxErrors`` names them (a subset of the real enum's members;
tests/drivers/test_nidaqmx_conformance.py holds each to the real one)."""

from enum import IntEnum


class DAQmxErrors(IntEnum):
    # hardware-timed single point: the loop was late
    READ_NOT_COMPLETE_BEFORE_SAMP_CLK = -209800
    WRITE_NOT_COMPLETE_BEFORE_SAMP_CLK = -209801
    WAIT_FOR_NEXT_SAMP_CLK_DETECTED_MISSED_SAMP_CLK = -209802
    WAIT_FOR_NEXT_SAMP_CLK_DETECTED_3_OR_MORE_SAMP_CLKS = -209803
    # the watchdog timer: not there, out of range, expired
    WATCHDOG_TIMER_NOT_SUPPORTED = -200662
    ATTRIBUTE_NOT_SUPPORTED_IN_TASK_CONTEXT = -200452
    WATCHDOG_TIMEOUT_OUT_OF_RANGE_AND_NOT_SPECIAL_VAL = -200668
    WRITE_FAILED_BECAUSE_WATCHDOG_EXPIRED = -200678
    CANT_RESET_EXPIRED_WATCHDOG = -200644
    CANNOT_GET_PROPERTY_WHEN_TASK_NOT_RESERVED_COMMITTED_OR_RUNNING = -200983
    # configuration refused by the device
    INVALID_DEVICE_ID = -200220
    PHYSICAL_CHAN_DOES_NOT_EXIST = -200170
    INVALID_AO_DATA_WRITE = -200561
    WRITE_NUM_CHANS_MISMATCH = -200524
    PAL_RESOURCE_RESERVED = -50103  # a second timed AI (or AO) task started on one device
    ATTR_NOT_SUPPORTED = -200197
    INVALID_ATTRIBUTE_VALUE = -200077
    UNKNOWN = -1
