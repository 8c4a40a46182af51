"""The status document (docs/protocol.md#json-messages) and systemd's STATUS= line, built from one
snapshot of each service: the loop's shared-memory status read once (state, run and armed run
agree), the setup snapshot, the calibration's copy. Owns no state of its own."""

from __future__ import annotations

import math
import os
import time

import numpy as np

from piezod import __version__
from piezod.daemon.calibration import CalibrationService
from piezod.daemon.loop import LoopService
from piezod.daemon.profiles import ProfileService
from piezod.runtime.ring import COLUMNS
from piezod.runtime.runs import RunRegistry
from piezod.runtime.states import FAULT_TEXT, Fault

_LATE_COL = COLUMNS.index("lateness_us")


class StatusService:
    def __init__(self, loop: LoopService, profiles: ProfileService, runs: RunRegistry,
                 calibration: CalibrationService) -> None:
        self.loop = loop
        self.profiles = profiles
        self.runs = runs
        self.calibration = calibration
        self.started_wall = time.time()

    def line(self) -> str:
        loop = self.loop
        if loop.dead and loop.dead_status is not None:
            return f"fault: {loop.dead_status['why']}; {loop.dead_status['recovery']}"
        st = loop.d.status()
        return (f"{loop.state_name(st)}; ticks {st.heartbeat}, missed {st.missed}, "
                f"max lateness {st.late_max_us:.0f} us")

    def missed_by_class(self) -> dict:
        """The loop's missed deadlines by class (docs/daemon.md#missed-deadlines): its own work
        overran, it woke late (preempted), or the host stalled."""
        get = self.loop.d.get
        return {"overrun": int(get("missed_overrun")), "late_wake": int(get("missed_late_wake")),
                "host_stall": int(get("missed_host_stall"))}

    def lateness_stats(self, seconds: float = 1.0) -> dict:
        d = self.loop.d
        end = d.sample_seq()
        n = min(int(seconds * self.profiles.setup.cfg.rate_hz), end, d.capacity - 1)
        if n <= 0:
            return {"p50_us": None, "p99_us": None, "max_us": None}
        late = d.rows(end - n, end)[:, _LATE_COL]
        return {"p50_us": float(np.percentile(late, 50)), "p99_us": float(np.percentile(late, 99)),
                "max_us": float(late.max())}

    def document(self) -> dict:
        loop, s = self.loop, self.profiles.setup
        cfg, d = s.cfg, loop.d
        st = d.status()
        dead = loop.dead
        run = self.runs.get(st.run) if st.run else None
        armed = self.runs.get(st.armed) if st.armed else None  # one snapshot: state, run, armed agree
        fault = Fault(st.fault)
        fault_doc = None if fault is Fault.NONE else {"code": fault.name.lower(), "text": FAULT_TEXT[fault]}
        if fault_doc is not None and st.fault_axis:
            fault_doc["axis"] = s.axes[st.fault_axis - 1]
        if dead:
            fault_doc = {"code": Fault.LOOP_DIED.name.lower(), "text": FAULT_TEXT[Fault.LOOP_DIED],
                         **(loop.dead_status or {})}
            run = None
        lim = s.primary_limits
        store = self.profiles.store
        return {
            "axis": cfg.axis, "version": __version__, "state": loop.state_name(st), "fault": fault_doc,
            "profile": s.profile.name, "driver": cfg.driver, "rate_hz": cfg.rate_hz,
            "profile_store": {"dir": str(store.dir), "active": s.active_name, "warning": s.store_warning},
            "model_drift": self.profiles.model_drift,
            "calibration": self.calibration.snapshot(),
            "controller": {"kind": cfg.controller.kind},
            "voltage_v": loop.last_voltage_v if dead else st.voltage_v,
            "position_nm": st.position_nm, "setpoint_nm": st.setpoint_nm,
            "loop": {"ticks": st.heartbeat, "missed": st.missed, "missed_by_class": self.missed_by_class(),
                     "gc_runs": int(d.get("gc_runs")), "max_lateness_us": st.late_max_us,
                     "last_second": self.lateness_stats(), "pid": int(d.get("pid")), "alive": not dead},
            "run": None if run is None else {"run_id": run.run_id, "tick": st.run_i, "ticks": st.run_n,
                                             "duration_s": run.duration_s},
            "armed": armed.run_id if armed is not None else None,
            "limits": {"position_nm": [lim.position_min_nm, lim.position_max_nm], "slew_v_per_s": lim.slew_v_per_s},
            "stage": cfg.axis,
            "axes": {name: {"voltage_v": math.nan if dead else v, "position_nm": y, "setpoint_nm": sp,
                            "profile": s.profiles[name].name,
                            "controller": {"kind": acfg.controller.kind},
                            "limits": {"position_nm": [s.limits[name].position_min_nm,
                                                       s.limits[name].position_max_nm],
                                       "slew_v_per_s": s.limits[name].slew_v_per_s}}
                     for (name, acfg), (v, y, sp) in zip(s.axis_cfgs, st.axes, strict=True)},
            "pid": os.getpid(), "uptime_s": time.time() - self.started_wall,
        }
