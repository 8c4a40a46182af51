"""The error hierarchy: one root, specific errors also subclass the builtin they resemble.

Every message says *where* (file, line, field or parameter) and *which constraint* failed, so
a lab engineer can fix the input without reading the source.
"""

from __future__ import annotations


class PiezodError(Exception):
    """Root of every error piezod raises on purpose."""


class ParameterError(PiezodError, ValueError):
    """A model parameter is outside its domain (names the parameter and the constraint)."""

    def __init__(self, parameter: str, constraint: str, value: object) -> None:
        self.parameter = parameter
        self.constraint = constraint
        self.value = value
        super().__init__(f"{parameter} = {value!r} violates {constraint}")


class ProfileError(PiezodError, ValueError):
    """A device profile file cannot be used (names the file, line and field)."""

    def __init__(self, path: str, message: str, *, field: str | None = None, line: int | None = None) -> None:
        self.path = path
        self.field = field
        self.line = line
        where = path if line is None else f"{path}:{line}"
        what = message if field is None else f"{field}: {message}"
        super().__init__(f"{where}: {what}")


class FiniteEscapeError(PiezodError, ArithmeticError):
    """A simulation's hysteretic state z left every bound (the model is not BIBO stable there)."""

    def __init__(self, index: int, voltage_v: float) -> None:
        self.index = index
        self.voltage_v = voltage_v
        super().__init__(f"z escaped to infinity at sample {index} (x = {voltage_v:.6g} V)")
