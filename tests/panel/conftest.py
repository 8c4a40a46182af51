"""tests/panel's fixtures: daemons (tests/integration/conftest.py's daemon_factory) and panels
(panelharness.Panel), each on ports of its own and tied to this process."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

if str(Path(__file__).parent) not in sys.path:  # this directory's helpers (panelharness) by name
    sys.path.insert(0, str(Path(__file__).parent))

from panelharness import Panel, daemon_factory  # noqa: E402, F401  (daemon_factory: the fixture, re-exported)


@pytest.fixture
def panel_factory(tmp_path):
    made: list[Panel] = []

    def make(daemons, extra: list[str] | None = None) -> Panel:
        p = Panel(daemons, tmp_path, extra)
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()
