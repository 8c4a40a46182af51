"""The daemon's own process, composed of a few services (docs/architecture.md#the-daemons-services).
It never runs the loop: that process shares no GIL with the network and logging work done here.

============== ====================================================== ==============================
service        owns                                                   module
============== ====================================================== ==============================
events         the listeners; the warnings' rate limit                piezod/daemon/events.py
profiles       the profile store; the axis setup (one frozen          piezod/daemon/profiles.py
               snapshot: profile, limits, controller); model drift
loop           the loop process, its link, recovery after its death   piezod/daemon/loop.py
runs           the run counter and registry; acceptance, planning,    piezod/daemon/runs.py
               the hand-over to the loop; the loop's events
calibration    the calibration in progress and its worker             piezod/daemon/calibration.py
status         nothing (it reads a snapshot of each)                  piezod/daemon/status.py
api            nothing (routes the bus's requests)                    piezod/daemon/api.py
============== ====================================================== ==============================

``Daemon`` holds the axis lock, starts the services in order (the loop before the run logger
before the API), serves (the loop's supervision, systemd's notify protocol) and shuts down.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from typing import TYPE_CHECKING

from piezod import __version__
from piezod.config import DaemonConfig
from piezod.daemon.api import DaemonApi
from piezod.daemon.calibration import CalibrationService
from piezod.daemon.events import Events
from piezod.daemon.lock import AxisLock, AxisLockError
from piezod.daemon.loop import LoopSamples, LoopService
from piezod.daemon.profiles import ProfileService
from piezod.daemon.runs import RunService
from piezod.daemon.status import StatusService
from piezod.runlog.index import RecoveryWorker, RunIndex
from piezod.runtime.notify import Notifier
from piezod.runtime.runs import RunRegistry

if TYPE_CHECKING:
    from piezod.bus.server import BusServer
    from piezod.runlog.logger import RunLogger

log = logging.getLogger("piezod")
STATUS_PERIOD_S = 1.0  # systemd's STATUS= line


class Daemon:
    def __init__(self, cfg: DaemonConfig) -> None:
        self.stop_event = threading.Event()
        self.notifier = Notifier()
        self.events = Events()
        self.profiles = ProfileService(cfg, self.events)  # resolves the store's active profile
        cfg = self.profiles.setup.cfg
        self.registry = RunRegistry()
        self.loop = LoopService(cfg, self.events, self.registry, self.notifier, self.stop_event)
        self.runs = RunService(lambda: self.profiles.setup, self.loop, self.events, self.registry)
        self.loop.on_events = self.runs.drain_events
        self.calibration = CalibrationService(self.profiles, self.runs, self.loop, self.events)
        self.status_doc = StatusService(self.loop, self.profiles, self.registry, self.calibration)
        self.api = DaemonApi(self.loop, self.profiles, self.runs, self.calibration, self.status_doc, self.events)
        self.lock = AxisLock(cfg.runs_dir, cfg.axis)
        self.samples = LoopSamples(self.loop, 1.0 / cfg.rate_hz)
        self.bus: BusServer | None = None
        self.logger: RunLogger | None = None
        self.repair: RecoveryWorker | None = None
        self.index: RunIndex | None = None
        self._cpu_warned: set[str] = set()

    # the configuration, the link and the requests as one object (the benches and tests in-process)
    @property
    def cfg(self) -> DaemonConfig:
        return self.profiles.setup.cfg

    @property
    def link(self):
        return self.loop.link

    def status(self) -> dict:
        return self.api.status()

    def submit_run(self, spec, start_at: float | None = None) -> dict:
        return self.api.submit_run(spec, start_at)

    # -- start-up ------------------------------------------------------------------------------
    def start(self) -> None:
        """Lock the axis, open Zenoh (the port is checked before the driver opens), start the loop,
        then serve. Raises PiezodError for what the operator must fix (exit 2), RuntimeError when
        the loop failed to start (exit 1)."""
        cfg = self.cfg
        self.lock.acquire()
        try:
            self.index = RunIndex(cfg.runs_dir, cfg.axis)
        except OSError as exc:
            raise AxisLockError(f"runs_dir: {cfg.runs_dir}: {exc.strerror}") from None
        self.runs.index = index = self.index
        self.loop.load_drivers()  # now: the recovery path must not import
        from piezod.bus.server import BusServer

        self._off_loop_cpu()  # before any thread starts: what they start inherits the mask
        self.bus = bus = BusServer(cfg, self.api, self.samples)  # opens the session: a taken port fails here
        sys.setswitchinterval(0.0005)  # a busy thread of this process holds the GIL for 0.5 ms, not 5
        self.loop.start()
        if cfg.rerun.enabled:
            # the logger reads the ring from here on before the API takes a run: every run is recorded
            from piezod.runlog.logger import RunLogger

            self.logger = logger = RunLogger(cfg, index, self.samples, self.registry, self.run_properties,
                                             self.events.publish, watch=self.profiles.model_watch,
                                             on_logged=self._logged,
                                             on_stopped=self.calibration.on_recording_stopped)
            self.runs.logger = logger
            self.events.listen(logger.on_event)
            logger.start()
        bus.start()
        self.events.listen(bus.publish_event)
        if cfg.rerun.enabled:
            # a crash's incomplete recordings get their footer in the background: READY does not wait
            self.repair = index.start_recovery(on_done=self._recovered,
                                                    min_free_bytes=int(cfg.rerun.min_free_mb * 1e6))
        self._off_loop_cpu()  # and again: threads a library started from a thread of its own
        self.notifier.send("READY=1", f"STATUS={self.status_doc.line()}", f"MAINPID={os.getpid()}")
        log.info("piezod %s axis %s ready: driver %s, profile %s, %s at %g Hz, loop pid %d",
                 __version__, cfg.axis, cfg.driver, self.profiles.setup.profile.name, cfg.controller.kind,
                 cfg.rate_hz, int(self.loop.d.get("pid")))

    def _off_loop_cpu(self) -> None:
        """With a dedicated loop core (realtime.cpu), every thread of the daemon's process runs
        elsewhere (docs/daemon.md#the-real-time-clock)."""
        if self.cfg.realtime.cpu is None:
            return
        from piezod.runtime import rt

        why = rt.keep_off_cpu(self.cfg.realtime.cpu)
        if why is not None and why not in self._cpu_warned:
            self._cpu_warned.add(why)
            log.warning("%s", why)

    def abort(self) -> None:
        """Undo a start that failed part way (nothing is left running, the lock is released)."""
        self.loop.abort()
        if self.bus is not None:
            self.bus.close()
        self.lock.release()
        self.notifier.close()

    def run_properties(self) -> dict:
        """The recording properties common to every run (the setup now)."""
        s = self.profiles.setup
        cfg = s.cfg
        props = {"profile": s.profile.name, "profile_file": cfg.profile, "profile_store_name": s.active_name,
                 "controller": s.controller_desc, "driver": cfg.driver, "driver_config": cfg.driver_config,
                 "rate_hz": cfg.rate_hz, "stage": cfg.axis, "axes": list(s.axes)}
        if s.stage:
            props["axis_config"] = {name: {"profile": s.profiles[name].name, "profile_file": acfg.profile,
                                           "controller": s.controllers[name], "driver": acfg.driver,
                                           "driver_config": acfg.driver_config}
                                    for name, acfg in s.axis_cfgs}
        return props

    def _logged(self, run_id: str, metrics: dict, recording: str = "complete") -> None:
        """A run's recording and figures are final (the run logger's thread)."""
        self.calibration.on_logged(run_id, recording)
        self.profiles.check_drift(run_id, metrics)

    def _recovered(self, run_ids) -> None:
        """Recordings given their footer at start-up: say why each had none (the index knows)."""
        entries = {r["run_id"]: r for r in self.index.runs()} if self.index is not None and run_ids else {}
        for run_id in run_ids:
            rec = (entries.get(run_id) or {}).get("recording") or ""
            if rec.startswith("stopped"):
                why = f"its recording {rec}: the file, closed on a full disk, was given its footer"
            else:
                why = "cut short by a crash; the recording was given its footer"
            log.warning("run %s: %s", run_id, why)
            self.events.publish({"kind": "recording_repaired", "run_id": run_id, "text": why})

    # -- serving ---------------------------------------------------------------------------------
    def serve(self) -> int:
        next_status = time.monotonic()
        while not self.stop_event.is_set():
            self.loop.watch()
            now = time.monotonic()
            if now >= next_status and not self.stop_event.is_set():
                self.notifier.send(f"STATUS={self.status_doc.line()}")
                next_status = now + STATUS_PERIOD_S
        return self.shutdown()

    def shutdown(self) -> int:
        """The output to its safe value, every record closed, the calibration's end announced."""
        loop = self.loop
        self.notifier.send("STOPPING=1", "STATUS=stopping: bringing the output to its safe value")
        self.calibration.stop("the daemon is shutting down (SIGTERM or SIGINT)")
        if not loop.stop_process("shutdown", timeout_s=0.5):
            loop.exit_code = 1
        self.runs.drain_events()
        loop.drain_messages()
        volts = None
        if not loop.dead:
            st = loop.d.status()
            loop.last_voltage_v = st.voltage_v
            volts = {name: ax[0] for name, ax in zip(loop.axes, st.axes, strict=True)}
        if self.repair is not None:
            self.repair.stop()
        if self.logger is not None:
            self.logger.stop()  # writes what is left, closes open runs as ended by the shutdown
        doc: dict = {"kind": "shutdown", "voltage_v": loop.last_voltage_v}
        if loop.stage and volts is not None:
            doc["axes"] = {name: {"voltage_v": v} for name, v in volts.items()}
        self.events.publish(doc)
        if loop.stage and volts is not None:
            log.info("stopped: outputs at %s", ", ".join(f"{n} {v:.6g} V" for n, v in volts.items()))
        else:
            log.info("stopped: output at %.6g V", loop.last_voltage_v)
        if self.bus is not None:
            self.bus.close()  # ends every serving thread and joins it: nothing left in native code
        loop.close()
        self.lock.release()
        self.notifier.close()
        return loop.exit_code

    def install_signals(self) -> None:
        def handler(signum, frame):
            self.stop_event.set()

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)
