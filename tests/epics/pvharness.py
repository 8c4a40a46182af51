"""The tests' EPICS clients: pyepics (libca) for Channel Access, p4p for pvAccess, and a bounded poll."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable

import epics


def wait_for(pred: Callable[[], object], timeout_s: float, what: str, poll_s: float = 0.02):
    """Poll pred until it returns something true; its value, or AssertionError naming what."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout_s} s: {what} (last: {v!r})")
        time.sleep(poll_s)


OPEN: list[epics.PV] = []  # every PV the harness made: disconnected before the test's context ends


def disconnect_all() -> None:
    while OPEN:
        pv = OPEN.pop()
        pv.clear_callbacks()
        pv.disconnect()


PVS = ("VAL", "RBV", "DRVH", "DRVL", "DMOV", "MOVN", "STOP", "ESTOP", "RESET", "STATE", "FAULT", "VOLT", "MISSED",
       "RUN", "RUN_ID", "RUN_MSG", "RDBD", "VELO")
INVALID, MAJOR, NO_ALARM = 3, 2, 0


class CA:
    """A prefix's PVs through pyepics."""

    def __init__(self, prefix: str) -> None:
        self.prefix = prefix
        self.pvs: dict[str, epics.PV] = {}

    def pv(self, name: str) -> epics.PV:
        if name not in self.pvs:
            pv = epics.PV(self.prefix + name, auto_monitor=False)
            OPEN.append(pv)
            assert pv.wait_for_connection(timeout=10), f"{self.prefix}{name} not connected"
            self.pvs[name] = pv
        return self.pvs[name]

    def get(self, name: str, as_string: bool = False):
        return self.pv(name).get(use_monitor=False, as_string=as_string, timeout=5)

    def text(self, name: str) -> str:
        return str(self.get(name, as_string=True))

    def put(self, name: str, value, wait: bool = True):
        return self.pv(name).put(value, wait=wait, timeout=30)

    def severity(self, name: str) -> int | None:
        md = self.pv(name).get_with_metadata(form="time", use_monitor=False, timeout=5)
        return None if md is None else md["severity"]

    def ready(self) -> None:
        """The IOC hears the daemon: limits known, no alarm."""
        wait_for(lambda: self.severity("RBV") == NO_ALARM and self.get("DRVH") == self.get("DRVH"), 30,
                 "RBV without alarm and DRVH known")


class Monitor:
    """Every update of a PV: (value, EPICS timestamp, arrival time)."""

    def __init__(self, name: str) -> None:
        self.lock = threading.Lock()
        self.updates: list[tuple[float, float, float]] = []
        self.pv = epics.PV(name, form="time", callback=self._cb)
        OPEN.append(self.pv)
        assert self.pv.wait_for_connection(timeout=10)

    def _cb(self, value=None, timestamp=None, **_):
        with self.lock:
            self.updates.append((value, timestamp, time.monotonic()))

    def values(self) -> list:
        with self.lock:
            return [u[0] for u in self.updates]

    def close(self) -> None:
        self.pv.clear_callbacks()
        self.pv.disconnect()




def pva_context(p4p_thread, **kw):
    """A p4p client context on this test's pvAccess ports, loopback only (not the environment's);
    kw: Context's own (nt=False: raw Values, every field by name)."""
    conf = {k: os.environ[k] for k in ("EPICS_PVA_ADDR_LIST", "EPICS_PVA_AUTO_ADDR_LIST", "EPICS_PVA_BROADCAST_PORT",
                                       "EPICS_PVA_SERVER_PORT")}
    return p4p_thread.Context("pva", conf=conf, useenv=False, **kw)
