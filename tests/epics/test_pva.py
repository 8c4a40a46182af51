"""pvAccess, with p4p (the IOC serves PVA through EPICS base's QSRV): the same checks as
test_ca.py, through the other protocol."""

from __future__ import annotations

import time

import pytest

pytest.importorskip("epics", reason="the epics extra: pip install 'piezod[epics]' (pyepics)")
pytest.importorskip("softioc", reason="the epics extra: pip install 'piezod[epics]'")

from pvharness import INVALID, MAJOR, NO_ALARM, pva_context, wait_for  # noqa: E402

p4p_thread = pytest.importorskip("p4p.client.thread", reason="the epics extra: pip install 'piezod[epics]' (p4p)")
Value = pytest.importorskip("p4p").Value


class PVA:
    def __init__(self, prefix: str) -> None:
        self.prefix = prefix
        self.ctx = pva_context(p4p_thread, nt=False)  # raw Values: value, alarm, timeStamp

    def raw(self, name: str):
        return self.ctx.get(self.prefix + name, timeout=5)

    def get(self, name: str):
        v = self.raw(name).value
        return v.index if isinstance(v, Value) else v  # an enum (bi, mbbi): its index

    def state(self) -> str:
        v = self.raw("STATE").value
        return v.choices[v.index]

    def text(self, name: str) -> str:
        v = self.raw(name).value
        return v if isinstance(v, str) else bytes(v).split(b"\0")[0].decode()

    def severity(self, name: str) -> int:
        return int(self.raw(name).alarm.severity)

    def put(self, name: str, value) -> None:
        self.ctx.put(self.prefix + name, value, timeout=30, wait=True)

    def ready(self) -> None:
        wait_for(lambda: self.severity("RBV") == NO_ALARM and self.get("DRVH") == self.get("DRVH"), 30,
                 "RBV without alarm and DRVH known")

    def close(self) -> None:
        self.ctx.close()


@pytest.fixture
def pva(axis):
    d, _, prefix = axis
    c = PVA(prefix)
    yield d, c
    c.close()


def test_pva_move_dmov_0_then_1_and_rbv(pva):
    d, c = pva
    c.ready()
    seen: list[int] = []
    sub = c.ctx.monitor(c.prefix + "DMOV", lambda v: seen.append(int(v.value.index)))
    try:
        wait_for(lambda: seen, 5, "DMOV's first update")
        c.put("VAL", 50.0)
        wait_for(lambda: 0 in seen and seen[-1] == 1, 10, "DMOV 0 then 1")
    finally:
        sub.close()
    assert seen.index(0) < len(seen) - 1
    assert abs(c.get("RBV") - 50.0) <= 3 * c.get("RDBD")  # a later readback: the sensor's noise on top
    assert c.state() == "holding"


def test_pva_stop_holds(pva):
    d, c = pva
    c.ready()
    c.put("VELO", 100.0)
    c.ctx.put(c.prefix + "VAL", 100.0, wait=False)
    wait_for(lambda: c.get("MOVN") == 1 and c.get("RBV") > 10.0, 10, "moving past 10 nm")
    c.put("STOP", 1)
    wait_for(lambda: c.state() == "holding" and c.get("DMOV") == 1, 5, "holding, DMOV 1")
    held = c.get("RBV")
    assert 10.0 < held < 90.0
    st0 = d.status()
    wait_for(lambda: d.status()["loop"]["ticks"] > st0["loop"]["ticks"] + 300, 10, "300 more ticks")
    assert abs(d.status()["position_nm"] - held) < 2.0


def test_pva_estop_and_refusals(pva):
    d, c = pva
    c.ready()
    c.put("VAL", 10.0)
    hi = c.get("DRVH")
    c.put("VAL", hi + 10.0)  # QSRV completes the put; the record keeps its value, FAULT says why
    assert c.get("VAL") == 10.0 and "above DRVH" in c.text("FAULT")
    assert d.status()["run"] is None and abs(d.status()["setpoint_nm"] - 10.0) < 1e-9
    c.put("ESTOP", 1)
    wait_for(lambda: c.state() == "fault", 5, "STATE fault")
    wait_for(lambda: c.get("VOLT") == 0.0, 5, "VOLT 0")
    assert c.severity("STATE") == MAJOR
    c.put("RESET", 1)
    wait_for(lambda: c.state() == "idle", 10, "idle after RESET")


@pytest.mark.serial  # a bound in wall-clock time (2 s): alone, as docs/testing.md says
def test_pva_killed_daemon_invalid_then_restart_clears(pva, daemons):
    d, c = pva
    c.ready()
    names = ("VAL", "RBV", "DMOV", "STATE", "VOLT", "STOP")
    d.proc.kill()
    t0 = time.monotonic()
    wait_for(lambda: all(c.severity(n) == INVALID for n in names), 2.0, "every PV INVALID", poll_s=0.05)
    assert time.monotonic() - t0 <= 2.0
    d.proc.wait()
    daemons(axis=d.axis, endpoint=d.endpoint)
    wait_for(lambda: all(c.severity(n) == NO_ALARM for n in names), 60, "every PV without alarm", poll_s=0.1)
