"""Fake nidaqmx.errors: DaqError with NI's (message, error_code, task_name) and its attributes."""


class DaqError(Exception):
    def __init__(self, message, error_code, task_name=""):
        self._error_code = int(error_code)
        if task_name:
            message = f"{message}\n\nTask Name: {task_name}"
        super().__init__(f"{message}\n\nStatus Code: {self._error_code}")

    @property
    def error_code(self) -> int:
        return self._error_code
