"""Fixtures of the fault tests (the harness is in harness.py)."""

from __future__ import annotations

import pytest

from .harness import FaultDaemon


@pytest.fixture
def fault_daemon():
    made: list[FaultDaemon] = []

    def make(config: dict | None = None, **kw) -> FaultDaemon:
        d = FaultDaemon(config, **kw)
        made.append(d)
        return d

    yield make
    for d in made:
        d.close()
