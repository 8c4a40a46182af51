"""A real piezod on the sim and a real IOC process (``python -m piezod.epics``, i.e. piezod-ioc),
both on loopback with ports of their own per test, and EPICS's own clients: pyepics (libca) for
Channel Access, p4p for pvAccess (docs/epics.md#testing-it).

libca reads its network variables when a context is made: each test sets them (its own ports)
before its first pyepics call and clears pyepics's cache (which destroys the context) at both
ends, so every test's client speaks to its own IOC only."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

if str(Path(__file__).parent) not in sys.path:  # this directory's helpers (pvharness) by name
    sys.path.insert(0, str(Path(__file__).parent))

try:  # the epics extra; without it the tests that need an IOC are skipped (test_moves.py runs)
    import epics
    import pvharness
    import softioc  # noqa: F401
except ImportError as exc:
    epics = pvharness = None
    MISSING = f"the epics extra: pip install 'piezod[epics]' ({exc})"
else:
    MISSING = None

from piezod.epics.net import ports_env  # noqa: E402
from piezod.testing import tied_popen  # noqa: E402

if str(Path(__file__).resolve().parent.parent) not in sys.path:  # tests/: the shared loader
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from integration_conftest import load as _integration_conftest  # noqa: E402

_it = _integration_conftest()
RunningDaemon = _it.RunningDaemon
free_port = _it.free_port

IOC_START_S = 60.0
# the loop at 1 kHz, steady on a loaded 2-core machine: a stall must not fault these tests (they are
# about the PVs, not the loop's timing); no recordings (nothing here reads them)
DAEMON_CONFIG = {"rate_hz": 1000.0, "rerun": {"enabled": False},
                 "safety": {"max_gap_s": 2.0, "max_error_nm": None}, "supervision": {"loop_dead_s": 10.0}}


class Ioc:
    """A piezod-ioc process, ready when it printed its ready line."""

    def __init__(self, args: list[str], env: dict[str, str]) -> None:
        self.lines: list[str] = []
        self.cond = threading.Condition()
        self.proc = tied_popen([sys.executable, "-m", "piezod.epics", *args], env=env, own_group=True,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()
        try:
            with self.cond:
                ok = self.cond.wait_for(lambda: any("piezod-ioc: ready" in ln for ln in self.lines)
                                        or self.proc.poll() is not None, IOC_START_S)
            assert ok and self.proc.poll() is None, f"piezod-ioc did not start:\n{self.output()}"
        except BaseException:
            self.close()
            raise

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self.cond:
                self.lines.append(line.rstrip("\n"))
                self.cond.notify_all()

    def output(self) -> str:
        with self.cond:
            return "\n".join(self.lines[-200:])

    def close(self) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.reader.join(timeout=5)
        return self.proc.returncode


def carepeaters(port: int) -> list[int]:
    """Pids of caRepeater processes serving this repeater port (libca starts one when it finds
    the executable on PATH; it outlives its client)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if "caRepeater" not in (d / "cmdline").read_bytes().decode(errors="replace"):
                continue
            env = (d / "environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if f"EPICS_CA_REPEATER_PORT={port}".encode() in env:
            out.append(int(d.name))
    return out


@pytest.fixture
def epics_env(monkeypatch) -> Iterator[dict[str, str]]:
    """This test's EPICS network: loopback, ports of its own, in this process's environment (for
    libca) and handed to the IOC. No caRepeater is left behind."""
    if MISSING:
        pytest.skip(MISSING)
    env = ports_env(free_port(), free_port(), free_port(), free_port())
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    epics.ca.clear_cache()  # a new context: it reads the variables just set
    yield env
    pvharness.disconnect_all()  # before the context goes (pyepics: else a crash inside libca)
    epics.ca.clear_cache()
    left = carepeaters(int(env["EPICS_CA_REPEATER_PORT"]))
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"a caRepeater outlived the test: {left}"


@pytest.fixture
def daemons() -> Iterator[Callable[..., object]]:
    made: list = []

    def make(axis: str | None = None, endpoint: str | None = None, **config):
        cfg = {**DAEMON_CONFIG, **config}
        if axis is not None:
            cfg["axis"] = axis
        d = RunningDaemon(cfg, endpoint=endpoint)
        made.append(d)
        return d

    yield make
    for d in made:
        d.close()


@pytest.fixture
def ioc_factory(epics_env) -> Iterator[Callable[..., Ioc]]:
    made: list[Ioc] = []

    def make(*daemons, extra: list[str] | None = None) -> Ioc:
        args: list[str] = []
        for d in daemons:
            args += ["--connect", d.endpoint, "--axis", d.axis]
        ioc = Ioc(args + list(extra or []), {**os.environ, **epics_env})
        made.append(ioc)
        return ioc

    yield make
    for ioc in made:
        ioc.close()


@pytest.fixture
def axis(daemons, ioc_factory):
    """One daemon, one IOC serving it: (daemon, ioc, PV prefix)."""
    d = daemons()
    ioc = ioc_factory(d)
    return d, ioc, f"PIEZO:{d.axis}:"
