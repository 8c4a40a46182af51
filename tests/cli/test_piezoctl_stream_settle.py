"""piezoctl stream holds only after the daemon applied the last line.

A setpoint is a Zenoh put and hold a query; they travel apart, and a fresh-clone CI run beside a CPU
hog saw the hold overtake the last put (the stage held the line before the last). The daemon here is
a FakeDaemonClient whose setpoints land one put late, the reordering made deterministic."""

import argparse

from piezod.cli import piezoctl


class FakeDaemonClient:
    """What cmd_stream calls on piezod.client.Client; a put reaches the 'loop' only at the next call."""

    def __init__(self, axes):
        self.axes = axes
        self.applied = {a: 0.0 for a in axes}
        self.in_flight = None
        self.calls = []

    def _deliver(self):
        if self.in_flight is not None:
            value, self.in_flight = self.in_flight, None
            if isinstance(value, dict):
                self.applied.update(value)
            else:
                self.applied[self.axes[0]] = value

    def status(self):
        self.calls.append("status")
        st = {"state": "streaming", "axes": {a: {"setpoint_nm": v} for a, v in self.applied.items()}}
        if len(self.axes) == 1:
            st = {"state": "streaming", "setpoint_nm": self.applied[self.axes[0]], "axes": {self.axes[0]: {}}}
        self._deliver()
        return st

    def stream(self):
        self.calls.append("stream")
        return {"ok": True}

    def setpoint(self, value):
        self.calls.append("setpoint")
        self.in_flight = value

    def hold(self):
        self.calls.append("hold")
        self.held = dict(self.applied)  # what the hold freezes: what the loop has, not what is in flight
        return {"ok": True}


def run(c, path):
    return piezoctl.cmd_stream(c, argparse.Namespace(source=str(path), json=True))


def test_a_stage_holds_the_last_line_not_the_one_before(tmp_path):
    sp = tmp_path / "xy.csv"
    sp.write_text("x_nm,y_nm\n5.0,-2.0\n10.0,-4.0\n")
    c = FakeDaemonClient(["x", "y"])
    assert run(c, sp) == piezoctl.EXIT_OK
    assert c.held == {"x": 10.0, "y": -4.0}
    assert c.calls[-1] == "hold" and c.calls[-2] == "status"  # the hold came after a status that showed it


def test_a_single_axis_holds_the_last_line(tmp_path):
    sp = tmp_path / "sp.txt"
    sp.write_text("1.5\n2.5\n")
    c = FakeDaemonClient(["x"])
    assert run(c, sp) == piezoctl.EXIT_OK
    assert c.held == {"x": 2.5}


def test_a_setpoint_the_daemon_changed_ends_the_wait_at_the_timeout(tmp_path, monkeypatch):
    sp = tmp_path / "sp.txt"
    sp.write_text("99999.0\n")
    c = FakeDaemonClient(["x"])
    c.setpoint = lambda v: c.calls.append("setpoint")  # the daemon clamps: never the value sent
    monkeypatch.setattr(piezoctl, "SETTLE_TIMEOUT_S", 0.05)
    monkeypatch.setattr(piezoctl._settle, "__defaults__", (0.05,))
    assert run(c, sp) == piezoctl.EXIT_OK
    assert c.calls[-1] == "hold"
