"""Fake nidaqmx.stream_writers: ``AnalogMultiChannelWriter``, one sample to every channel of a task
from the caller's array (one DAQmx write), as piezod's loop writes."""

from __future__ import annotations

import nidaqmx
from nidaqmx.error_codes import DAQmxErrors as _E
from nidaqmx.errors import DaqError as _DaqError


class AnalogMultiChannelWriter:
    """nidaqmx.stream_writers.AnalogMultiChannelWriter as piezod uses it."""

    def __init__(self, task_out_stream, auto_start=nidaqmx._AUTO_START_UNSET):
        self._task = task_out_stream._task
        self._auto_start = auto_start
        self._verify_array_shape = True

    @property
    def verify_array_shape(self):
        return self._verify_array_shape

    @verify_array_shape.setter
    def verify_array_shape(self, val):
        self._verify_array_shape = val

    def write_one_sample(self, data, timeout=10):
        n = len(self._task._channels)
        if self._verify_array_shape and data.shape != (n,):
            raise _DaqError(f"Write cannot be performed because the NumPy array passed into this function is not "
                           f"shaped correctly.\n\nShape of NumPy Array provided: {data.shape}\nShape of NumPy Array "
                           f"required: {(n,)}", _E.UNKNOWN, self._task.name)
        values = [float(data[j]) for j in range(n)]
        self._task._check_limits(values)
        return self._task._write_point(values)
