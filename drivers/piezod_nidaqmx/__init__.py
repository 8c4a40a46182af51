"""piezod_nidaqmx: the NI-DAQmx driver (``driver: nidaqmx``). Importing this package does not import
nidaqmx; ``NidaqmxDriver.availability()`` says whether it can run here."""

from piezod_nidaqmx.driver import NidaqmxDriver

__all__ = ["NidaqmxDriver"]
