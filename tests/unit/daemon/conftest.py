"""The daemon's services in-process: a real link and a real engine (``piezod.runtime.engine``)
ticked by a thread on a stepped clock over ``piezod.testing``'s doubles, wired to the services as
the daemon wires them — no loop process, no Zenoh, no Rerun."""

from __future__ import annotations

import threading

import pytest

from piezod.config import DaemonConfig
from piezod.daemon.calibration import CalibrationService
from piezod.daemon.events import Events
from piezod.daemon.loop import LoopService
from piezod.daemon.profiles import ProfileService
from piezod.daemon.runs import RunService
from piezod.daemon.status import StatusService
from piezod.runtime.clock import SteppedClock
from piezod.runtime.engine import Engine
from piezod.runtime.link import Link
from piezod.runtime.notify import Notifier
from piezod.runtime.runs import RunRegistry
from piezod.testing import RecordingDriver, started

RATE_HZ = 10_000.0


class InProcessLoop:
    """Where the loop process would be: is_alive() while the ticking thread runs."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.thread = threading.Thread(target=self._run, daemon=True, name="in-process-loop")
        self.exitcode = None

    def _run(self) -> None:
        while not self.stop.is_set():
            with self.lock:
                for _ in range(20):
                    self.engine.tick_once()

    def is_alive(self) -> bool:
        return self.thread.is_alive()

    def join(self, timeout=None) -> None:
        self.stop.set()
        self.thread.join(timeout)


class Services:
    def __init__(self, tmp_path, config: dict | None = None) -> None:
        cfg = DaemonConfig.model_validate({"axis": "u", "runs_dir": str(tmp_path / "runs"), "rate_hz": RATE_HZ,
                                           "realtime": {"clock": "stepped"}, "rerun": {"enabled": False},
                                           "safety": {"max_error_nm": None, "stale_ticks": 0, "max_jump_nm": None},
                                           **(config or {})})
        self.published: list[dict] = []
        self.events = Events()
        self.events.listen(self.published.append)
        self.profiles = ProfileService(cfg, self.events)
        cfg = self.profiles.setup.cfg
        self.registry = RunRegistry()
        self.stop_event = threading.Event()
        self.loop = LoopService(cfg, self.events, self.registry, Notifier(), self.stop_event)
        self.runs = RunService(lambda: self.profiles.setup, self.loop, self.events, self.registry)
        self.loop.on_events = self.runs.drain_events
        self.calibration = CalibrationService(self.profiles, self.runs, self.loop, self.events)
        self.status = StatusService(self.loop, self.profiles, self.registry, self.calibration)
        # the loop, in-process: a real link and engine; the driver a recording double
        link = Link(1 << 14, in_process=True, ref_samples=1 << 16)
        self.driver = started(RecordingDriver())
        s = self.profiles.setup
        from piezod.runtime.engine import build_controller

        self.engine = Engine(cfg, link.loop_side(), self.driver, build_controller(cfg, s.profile, s.dt), s.profile,
                             SteppedClock(s.dt))
        self.proc = InProcessLoop(self.engine)
        self.loop.link, self.loop.proc = link, self.proc
        self.proc.thread.start()

    def drain(self) -> None:
        self.runs.drain_events()

    def wait_event(self, pred, timeout_s: float = 10.0) -> dict:
        """Drain the loop's events (as the serve thread does) until one matches."""
        seen = 0
        done = threading.Event()
        import time

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.drain()
            for ev in self.published[seen:]:
                if pred(ev):
                    return ev
            seen = len(self.published)
            done.wait(0.002)
        raise AssertionError(f"no matching event in {self.published}")

    def close(self) -> None:
        self.proc.join(2)


@pytest.fixture
def services(tmp_path):
    made = []

    def make(config: dict | None = None) -> Services:
        s = Services(tmp_path, config)
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()
