"""Fake nidaqmx.types: the named tuples piezod meets (fields as the real package's)."""

import collections

AOExpirationState = collections.namedtuple("AOExpirationState",
                                           ["physical_channel", "expiration_state", "output_type"])

DriverVersion = collections.namedtuple("DriverVersion", ["major_version", "minor_version", "update_version"])
