"""A lab of several hosts on one machine: Linux network namespaces joined by veth pairs to a bridge.

Each "host" is a namespace with one interface (eth0, 10.77.0.N/24) whose peer sits on a bridge in
a switch namespace of its own; nothing is added to the machine's own network, and each Lab has its
own switch, so two test runs side by side do not meet (their addresses are the same, their
networks are not). ``cut(host)`` takes the host's switch port down — its cable pulled: packets are
lost without a reset, as on a real LAN, and each side finds out by Zenoh's lease — and
``restore(host)`` plugs it back. Processes run in a host with ``ip netns exec``; the file system is
shared (config files, sockets, recordings are where the test puts them).

Needs root and iproute2 (``ip``). ``Lab.unavailable()`` says why a lab cannot be made here.

Nothing of a lab outlives the process that made it: each namespace is recorded for the reaper
(tests/reaper.py: the pytest session's, or one the Lab starts for itself, as under
tools/bench/bench_multihost.py) before it is made, and each process started in a host is tied to
this process (``piezod.testing.tied_popen``: SIGKILL when it dies) and recorded as a group."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import uuid
from pathlib import Path

from piezod.testing import record_for_reaper, tied_popen, tied_run

if str(Path(__file__).resolve().parents[1]) not in sys.path:  # tests/: the reaper
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from reaper import Reaper  # noqa: E402

SUBNET = "10.77.0"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


class Lab:
    """Hosts by name → address; processes started in them are killed by close()."""

    PREFIX = "pzlab-"

    def __init__(self) -> None:
        self.tag = f"{self.PREFIX}{os.getpid()}-{uuid.uuid4().hex[:4]}"
        self.switch = f"{self.tag}-sw"
        self.hosts: dict[str, str] = {}
        self.procs: list[subprocess.Popen] = []
        self._sweep_stale()
        self.reaper = Reaper.ensure()
        self._add_netns(self.switch)
        _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.switch, "link", "set", "br0", "up")

    @staticmethod
    def unavailable() -> str | None:
        """Why network namespaces cannot be made on this machine, or None."""
        if shutil.which("ip") is None:
            return "no iproute2 'ip' command"
        if os.geteuid() != 0:
            return "network namespaces need root (the multihost tests run as root on CI)"
        probe = f"{Lab.PREFIX}probe-{os.getpid()}"
        r = _ip("netns", "add", probe, check=False)
        if r.returncode != 0:
            return f"'ip netns add' failed: {r.stderr.strip()}"
        try:
            r = _ip("link", "add", "eth0", "netns", probe, "type", "veth", "peer", "name", "eth1",
                    "netns", probe, check=False)
            if r.returncode != 0:
                return f"cannot make a veth pair: {r.stderr.strip()}"
        finally:
            _ip("netns", "del", probe, check=False)
        return None

    def _sweep_stale(self) -> None:
        """Namespaces left by a lab whose test process died (kill -9): its pid is in the name."""
        r = _ip("netns", "list", check=False)
        for line in r.stdout.splitlines():
            name = line.split()[0] if line.split() else ""
            if not name.startswith(self.PREFIX) or name.startswith(f"{self.PREFIX}probe"):
                continue
            try:
                pid = int(name[len(self.PREFIX):].split("-")[0])
            except ValueError:
                continue
            if pid != os.getpid() and not os.path.exists(f"/proc/{pid}"):
                _ip("netns", "del", name, check=False)

    def ns(self, host: str) -> str:
        return f"{self.tag}-{host}"

    @staticmethod
    def _add_netns(name: str) -> None:
        record_for_reaper("netns", name)  # first: a kill between the two leaves nothing unrecorded
        _ip("netns", "add", name)

    def add_host(self, host: str) -> str:
        """A namespace with eth0 on the switch; its address (10.77.0.N)."""
        addr = f"{SUBNET}.{len(self.hosts) + 1}"
        ns = self.ns(host)
        self._add_netns(ns)
        _ip("link", "add", "eth0", "netns", ns, "type", "veth", "peer", "name", f"p-{host}", "netns", self.switch)
        _ip("-n", self.switch, "link", "set", f"p-{host}", "master", "br0")
        _ip("-n", self.switch, "link", "set", f"p-{host}", "up")
        _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", "eth0")
        _ip("-n", ns, "link", "set", "eth0", "up")
        _ip("-n", ns, "link", "set", "lo", "up")
        self.hosts[host] = addr
        return addr

    def cut(self, host: str) -> None:
        """Pull the host's cable: its switch port down."""
        _ip("-n", self.switch, "link", "set", f"p-{host}", "down")

    def restore(self, host: str) -> None:
        _ip("-n", self.switch, "link", "set", f"p-{host}", "up")

    def argv(self, host: str, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns(host), *argv]

    def popen(self, host: str, argv: list[str], **kw) -> subprocess.Popen:
        """A process in the host (``ip netns exec`` execs it: the Popen's pid is the process's)."""
        p = tied_popen(self.argv(host, argv), start_new_session=True, **kw)
        self.procs.append(p)
        return p

    def run(self, host: str, argv: list[str], **kw) -> subprocess.CompletedProcess:
        return tied_run(self.argv(host, argv), **kw)

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait()
        for host in self.hosts:
            _ip("netns", "del", self.ns(host), check=False)
        _ip("netns", "del", self.switch, check=False)
        self.reaper.close()  # a reaper of its own (no pytest session's): it finds nothing left
