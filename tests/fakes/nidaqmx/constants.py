"""Fake nidaqmx.constants: the enums piezod uses, every member with NI's value (held to the real
package by tests/drivers/test_nidaqmx_conformance.py)."""

from enum import Enum


class AcquisitionType(Enum):
    FINITE = 10178
    CONTINUOUS = 10123
    HW_TIMED_SINGLE_POINT = 12522


class Edge(Enum):
    RISING = 10280
    FALLING = 10171


class TerminalConfiguration(Enum):
    RSE = 10083
    NRSE = 10078
    DIFF = 10106
    PSEUDO_DIFF = 12529
    DEFAULT = -1


class VoltageUnits(Enum):
    VOLTS = 10348
    FROM_CUSTOM_SCALE = 10065
    FROM_TEDS = 12516


class WatchdogAOExpirState(Enum):
    VOLTAGE = 10322
    CURRENT = 10134
    NO_CHANGE = 10160
