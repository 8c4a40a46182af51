"""Fake nidaqmx.errors: the real hierarchy — ``Error`` the root, ``DaqError`` (NI's message,
``error_code`` and ``error_type``) for what a DAQmx call refuses, and ``DaqNotFoundError`` /
``DaqNotSupportedError``, which are *not* DaqErrors: the NI-DAQmx runtime is not installed, or
does not run on this platform."""

from nidaqmx.error_codes import DAQmxErrors

FAKE_ONLY = ("DAQ_NOT_FOUND_MESSAGE",)

# the real package's text when its C library (the NI-DAQmx runtime) is not found
DAQ_NOT_FOUND_MESSAGE = ("Could not find an installation of NI-DAQmx. Please ensure that NI-DAQmx is installed on this "
                         "machine or contact National Instruments for support.")


class Error(Exception):
    pass


class DaqNotFoundError(Error):
    pass


class DaqNotSupportedError(Error):
    pass


class DaqError(Error):
    def __init__(self, message, error_code, task_name=""):
        self._error_code = int(error_code)
        try:
            self._error_type = DAQmxErrors(self._error_code)
        except ValueError:
            self._error_type = DAQmxErrors.UNKNOWN
        if task_name:
            message = f"{message}\n\nTask Name: {task_name}"
        if str(self._error_code) not in message:
            message = f"{message}\n\nStatus Code: {self._error_code}"
        super().__init__(message)

    @property
    def error_code(self):
        return self._error_code

    @property
    def error_type(self):
        return self._error_type
