"""Fake nidaqmx.constants: the enums piezod uses, with NI's values."""

from enum import Enum


class AcquisitionType(Enum):
    FINITE = 10178
    CONTINUOUS = 10123
    HW_TIMED_SINGLE_POINT = 12522


class TerminalConfiguration(Enum):
    DEFAULT = -1
    RSE = 10083
    NRSE = 10078
    DIFF = 10106
    PSEUDO_DIFF = 12529


class WatchdogAOExpirState(Enum):
    VOLTAGE = 10322
    CURRENT = 10134
    NO_CHANGE = 10160
