"""Shared test setup. Hypothesis is derandomized (seeded) so every run draws the same cases.

Nothing a session starts outlives it (tests/reaper.py): the top pytest process starts the
session's reaper; an xdist worker dies with the controller that started it, so its children
(tied to it by ``piezod.testing.tied_popen``/``tied_run``) die with it. tests/ is on sys.path, so a
test imports ``reaper`` and ``zoo`` by name."""

# the CLIs' thread defaults (piezod/cli/__init__.py sets them on import), before anything imports
# numpy: the tests' own identifications beside the daemons' loops are as cheap as a CLI's
import piezod.cli  # noqa: F401, I001

import itertools
import os
import signal
import sys
import tracemalloc
from pathlib import Path

import pytest
from hypothesis import settings

if str(Path(__file__).parent) not in sys.path:
    sys.path.insert(0, str(Path(__file__).parent))

settings.register_profile("piezod", derandomize=True, deadline=None, max_examples=60)
settings.load_profile("piezod")

SESSION_PID_ENV = "PIEZOD_TEST_SESSION_PID"  # the top pytest process, for its xdist workers


def pytest_configure(config):
    from piezod.testing import record_for_reaper, start_time

    if hasattr(config, "workerinput"):  # an xdist worker: die with the controller, and be recorded
        from piezod.runtime.rt import set_parent_death_signal

        set_parent_death_signal(signal.SIGKILL, int(os.environ.get(SESSION_PID_ENV, os.getppid())))
        record_for_reaper("pid", os.getpid(), start_time(os.getpid()))
        return
    import reaper

    config._piezod_reaper = reaper.Reaper.start()
    os.environ[SESSION_PID_ENV] = str(os.getpid())


def pytest_unconfigure(config):
    r = getattr(config, "_piezod_reaper", None)
    if r is not None:
        r.close()


def pytest_collection_modifyitems(config, items):
    """Under xdist (``make test``: ``--dist loadgroup``), the tests that share one of the project's
    fixtures of module or session scope run in one worker, so that it is made once and not once
    per worker: an identified zoo stage, a daemon a module's tests share, a large killed
    recording. The group: the test's file for a module-scoped fixture (and the parameter, for a
    parametrized one: each zoo stage is identified once, the stages on every worker), the fixture
    itself for a session-scoped one (the first such fixture a test uses decides). pytest's own fixtures
    (tmp_path_factory, …) are cheap and do not count; a test with a group of its own keeps it."""
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        if info is None or item.get_closest_marker("xdist_group"):
            continue
        group = None
        for name in info.names_closure:
            defs = info.name2fixturedefs.get(name) or ()
            fd = defs[-1] if defs else None
            if fd is None or not fd.baseid:
                continue
            if fd.scope in ("session", "package"):
                group = f"{fd.baseid}::{name}"
            elif fd.scope == "module":
                group = item.nodeid.split("::")[0]
                spec = getattr(item, "callspec", None)
                if spec is not None and name in spec.params:  # parametrized: one instance, so one group, per value
                    group += f"::{name}={spec.params[name]}"
            if group:
                break
        if group:
            item.add_marker(pytest.mark.xdist_group(group))


def traced(call, n: int, rounds: int = 1) -> tuple[int, int]:
    """Bytes still allocated after n calls of call, and the most any one call held above what was
    allocated before it (tracemalloc's peak, reset before each call). tracemalloc must be tracing.

    tracemalloc counts every thread's allocations, and a pytest-xdist worker has one of its own (the
    link to the controller, which allocates when the next tests arrive): each figure is the least of
    ``rounds`` rounds of n calls. An allocation of the call's own shows in every round; another
    thread's, now and then, in one. The tests that trace a loop long enough not to meet that thread
    keep one round (the engine's), since the later rounds also drop the measurement's own first-call
    overhead, which a test's baseline (a call that does nothing) is measured with."""
    reset, memory = tracemalloc.reset_peak, tracemalloc.get_traced_memory
    best_left = best_worst = None
    for _ in range(rounds):
        start = memory()[0]
        worst = 0
        for _ in itertools.repeat(None, n):
            before = memory()[0]
            reset()
            call()
            held = memory()[1] - before
            if held > worst:
                worst = held
        left = memory()[0] - start
        best_left = left if best_left is None else min(best_left, left)
        best_worst = worst if best_worst is None else min(best_worst, worst)
    assert best_left is not None and best_worst is not None
    return best_left, best_worst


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
