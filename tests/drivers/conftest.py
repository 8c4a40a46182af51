"""Fixtures of the NI-DAQmx driver tests: the fake nidaqmx package (tests/fakes/nidaqmx), imported
fresh for each test, and its hardware clock moved by hand."""

import importlib
import sys
from pathlib import Path

import pytest

FAKES = str(Path(__file__).resolve().parents[1] / "fakes")


@pytest.fixture
def fake_ni(monkeypatch):
    monkeypatch.syspath_prepend(FAKES)
    for name in [m for m in sys.modules if m == "nidaqmx" or m.startswith("nidaqmx.")]:
        monkeypatch.delitem(sys.modules, name)
    ni = importlib.import_module("nidaqmx")
    ni.CALLS.clear()
    ni.PLATES.clear()
    ni.LATE_AT.clear()
    yield ni
    for name in [m for m in sys.modules if m == "nidaqmx" or m.startswith("nidaqmx.")]:
        sys.modules.pop(name, None)


@pytest.fixture
def now(fake_ni):
    """The fake hardware's clock, moved by hand: [seconds]."""
    cell = [100.0]
    fake_ni.clock = lambda: cell[0]
    return cell
