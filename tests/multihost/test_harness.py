"""The lab itself: hosts reach each other only on their own lab's switch, a pulled cable really
cuts, and a machine without namespaces gets a reason to skip (never a silent pass)."""

from __future__ import annotations

import sys

import pytest
from netns import Lab

PROBE = ("import socket, sys\n"
         "try:\n"
         "    socket.create_connection((sys.argv[1], 9), timeout=1.0)\n"
         "except ConnectionRefusedError: print('reached')\n"   # a host answered: nothing listens on port 9
         "except OSError as e: print('unreachable', type(e).__name__)\n")


def probe(lab: Lab, host: str, addr: str) -> str:
    return lab.run(host, [sys.executable, "-c", PROBE, addr], capture_output=True, text=True, timeout=30).stdout.strip()


def test_without_iproute2_or_root_the_reason_is_given(monkeypatch):
    import netns

    monkeypatch.setattr(netns.shutil, "which", lambda name: None)
    assert Lab.unavailable() == "no iproute2 'ip' command"
    monkeypatch.setattr(netns.shutil, "which", lambda name: "/usr/sbin/ip")
    monkeypatch.setattr(netns.os, "geteuid", lambda: 1000)
    assert "root" in Lab.unavailable()


def test_two_labs_side_by_side_are_separate_and_a_pulled_cable_cuts():
    why = Lab.unavailable()
    if why is not None:
        pytest.skip(f"no network namespaces here: {why}")
    a, b = Lab(), Lab()
    try:
        a1, a2 = a.add_host("one"), a.add_host("two")
        b1 = b.add_host("one")
        assert a1 == b1  # the same addresses, each on its own switch
        assert probe(a, "two", a1) == "reached"
        a.cut("one")
        assert probe(a, "two", a1).startswith("unreachable")
        a.restore("one")
        assert probe(a, "two", a1) == "reached"
        # lab b's only host has no neighbour at a2: lab a's hosts are not on its switch
        assert probe(b, "one", a2).startswith("unreachable")
    finally:
        a.close()
        b.close()
    import subprocess

    left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert a.tag not in left and b.tag not in left  # close() removed every namespace
