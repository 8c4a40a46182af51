"""tests/integration/conftest.py (RunningDaemon, free_port, daemon_factory) as one module, loaded
by its path once per process, for the test directories outside tests/integration that start real
daemons (tests/faults, tests/epics, tests/panel). tests/ is not a package: each puts this
directory on sys.path and imports ``load`` from here."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

NAME = "piezod_tests_integration_conftest"


def load() -> ModuleType:
    if NAME not in sys.modules:
        path = Path(__file__).resolve().parent / "integration" / "conftest.py"
        spec = importlib.util.spec_from_file_location(NAME, path)
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        sys.modules[NAME] = mod
        spec.loader.exec_module(mod)
    return sys.modules[NAME]
