"""Shared test setup. Hypothesis is derandomized (seeded) so every run draws the same cases."""

import itertools
import tracemalloc

import pytest
from hypothesis import settings

settings.register_profile("piezod", derandomize=True, deadline=None, max_examples=60)
settings.load_profile("piezod")


def traced(call, n: int) -> tuple[int, int]:
    """Bytes still allocated after n calls of call, and the most any one call held above what was
    allocated before it (tracemalloc's peak, reset before each call). tracemalloc must be tracing."""
    reset, memory = tracemalloc.reset_peak, tracemalloc.get_traced_memory
    start = memory()[0]
    worst = 0
    for _ in itertools.repeat(None, n):
        before = memory()[0]
        reset()
        call()
        held = memory()[1] - before
        if held > worst:
            worst = held
    return memory()[0] - start, worst


@pytest.fixture
def traced_allocations():
    """``traced`` (above): what a call allocates, for the tests that the loop's path allocates nothing."""
    return traced


@pytest.fixture(autouse=True)
def _sigpipe_kept():
    """piezocal's and piezoctl's ``main`` set SIGPIPE to its default (so that ``piezocal check … |
    head`` ends quietly); a test that calls a ``main`` in-process would leave that in the pytest
    process, and a later test whose socket peer goes away (test_live_view kills a Rerun server)
    would then kill pytest itself. Each test gets the handler back as it found it."""
    import signal

    before = signal.getsignal(signal.SIGPIPE)
    yield
    signal.signal(signal.SIGPIPE, before)
