"""What the Zenoh API asks of the daemon (``piezod.bus.server.Control``), routed to the service
that owns it. The bus server sees this object only, never the daemon. Owns no state."""

from __future__ import annotations

import math

from piezod.bus.codec import RequestError
from piezod.daemon.calibration import CalibrationService
from piezod.daemon.events import Events
from piezod.daemon.loop import LoopService
from piezod.daemon.profiles import ProfileService
from piezod.daemon.runs import REFUSAL_CODE, RunService
from piezod.daemon.status import StatusService
from piezod.runtime.link import CommandRecord
from piezod.runtime.states import Command, Refusal

COMMANDS = {"stop": Command.STOP, "hold": Command.HOLD, "estop": Command.ESTOP, "reset": Command.RESET,
            "stream": Command.STREAM}


class DaemonApi:
    def __init__(self, loop: LoopService, profiles: ProfileService, runs: RunService,
                 calibration: CalibrationService, status: StatusService, events: Events) -> None:
        self.loop, self.profiles, self.runs = loop, profiles, runs
        self.calibration, self._status, self.events = calibration, status, events

    def status(self) -> dict:
        return self._status.document()

    def runs_index(self) -> list[dict]:
        return self.runs.runs_index()

    def submit_run(self, spec, start_at: float | None = None) -> dict:
        return self.runs.submit(spec, start_at)

    def calibrate(self, req) -> dict:
        return self.calibration.start(req)

    def warn(self, kind: str, text: str) -> None:
        self.events.warn(kind, text)

    def profile_request(self, op: str, name: str | None) -> dict:
        """list | show NAME | use NAME (docs/daemon.md#the-profile-store)."""
        out = self.profiles.request(op, name, self.runs.idle, self.loop.restart_with)
        if op == "use":
            out["state"] = self.loop.state_name()
        return out

    def simple_command(self, name: str) -> dict:
        if name not in COMMANDS:
            raise RequestError("unknown_command", f"unknown command {name!r}; known: {', '.join(COMMANDS)}", "command")
        loop = self.loop
        if name == "estop":
            return loop.estop()
        if name == "reset" and loop.dead:
            loop.restart()
            return {"ok": True, "command": name, "state": loop.state_name()}
        if name == "stop" and self.calibration.cancel():  # and the stop still goes to the loop
            result = loop.command(CommandRecord(COMMANDS[name]))
            return {"ok": True, "command": name, "state": loop.state_name(), "calibration": "cancelled",
                    "loop": "stopped" if result is Refusal.OK else "nothing to stop"}
        result = loop.command(CommandRecord(COMMANDS[name]))
        if result is not Refusal.OK:
            raise RequestError(REFUSAL_CODE[result], f"{name} refused: the daemon is {loop.state_name()}")
        return {"ok": True, "command": name, "state": loop.state_name()}

    def put_setpoint(self, position_nm) -> None:
        """A streamed setpoint [nm]: a number (a single axis) or {axis: nm} (a stage; an axis not
        named keeps its last setpoint). Every value is checked before any is posted."""
        s = self.profiles.setup
        axes = s.axes
        if not isinstance(position_nm, dict):
            if s.stage:
                raise RequestError("bad_field", f"position_nm: stage {s.cfg.axis} has axes {', '.join(axes)}: "
                                   "send {axis: nm, ...}", "position_nm")
            position_nm = {axes[0]: position_nm}
        values: list[float | None] = [None] * len(axes)
        for name, v in position_nm.items():
            if name not in s.limits:
                raise RequestError("bad_field", f"position_nm.{name}: no such axis; stage {s.cfg.axis} has "
                                   f"{', '.join(axes)}", "position_nm")
            lim = s.limits[name]
            lo, hi = lim.position_min_nm, lim.position_max_nm
            if not (math.isfinite(v) and lo <= v <= hi):
                where = f"position_nm.{name}" if s.stage else "position_nm"
                raise RequestError("bad_field", f"{where} = {v!r} outside [{lo:.6g}, {hi:.6g}] nm", "position_nm")
            values[axes.index(name)] = v
        if not self.loop.dead:
            self.loop.d.put_setpoint(values)
