"""Fake nidaqmx.stream_readers: ``AnalogMultiChannelReader``, one sample of every channel of a
task into the caller's array (one DAQmx read, no per-call channel queries), as piezod's loop reads."""

from __future__ import annotations

from nidaqmx.error_codes import DAQmxErrors as _E
from nidaqmx.errors import DaqError as _DaqError


class AnalogMultiChannelReader:
    """nidaqmx.stream_readers.AnalogMultiChannelReader as piezod uses it."""

    def __init__(self, task_in_stream):
        self._task = task_in_stream._task
        self._verify_array_shape = True

    @property
    def verify_array_shape(self):
        return self._verify_array_shape

    @verify_array_shape.setter
    def verify_array_shape(self, val):
        self._verify_array_shape = val

    def read_one_sample(self, data, timeout=10):
        n = len(self._task._channels)
        if self._verify_array_shape and data.shape != (n,):
            raise _DaqError(f"Read cannot be performed because the NumPy array passed into this function is not "
                           f"shaped correctly.\n\nShape of NumPy Array provided: {data.shape}\nShape of NumPy Array "
                           f"required: {(n,)}", _E.UNKNOWN, self._task.name)
        if data.size < n:  # what DAQmx itself says of a buffer too small (the check above off)
            raise _DaqError("Buffer is too small to fit read data.", _E.UNKNOWN, self._task.name)
        values = self._task._read_point()
        for j in range(n):
            data[j] = values[j]
