"""The test session's reaper: what the tests started is ended, and the network namespaces they made
are removed, even when pytest itself is killed (SIGKILL included) and its fixtures never tear down.

Three layers, each for what the one before cannot do:

* every child a test starts gets a death signal when the test process dies (``piezod.testing.
  tied_popen``/``tied_run``: PR_SET_PDEATHSIG, SIGKILL unless told); an xdist worker gives itself
  one too (tests/conftest.py), so killing the controller takes the workers and their children;
* a daemon's loop process (a multiprocessing child of the daemon) sees its daemon gone and drives
  the output to its safe value before it exits (``piezod.runtime.engine``: it checks its parent
  every few thousand ticks);
* the reaper, this file: one process per session, started by the top pytest process
  (``Reaper.start``), in a session of its own (a SIGTERM to pytest's process group, as ``timeout``
  sends, does not reach it) and deaf to SIGINT/SIGTERM/SIGHUP. It holds the read end of a pipe
  whose only write end is pytest's; when pytest ends, however, the read sees end-of-file. Then it
  reads the registry (``piezod.testing.REAPER_ENV``: what ``tied_popen`` and ``netns.Lab``
  recorded), gives the recorded processes ``GRACE_S`` to end by themselves (their death signals
  are on the way, a loop process is bringing its output to safe), sends SIGTERM to what is left
  (a daemon whose death signal did not come stops in order), then SIGKILL (a process group: every
  member, the daemon's loop included), deletes the recorded namespaces (a namespace has no
  parent to die with) and removes the registry. At a normal end of the session the same
  happens (pytest closes the pipe in ``pytest_unconfigure``): whatever a test's teardown missed
  is ended, and the reaper says so on stderr.

Run as ``python -I tests/reaper.py REGISTRY`` (stdin: the pipe). Only the standard library: it
must start fast and work whatever state the project is in. tools/bench/bench_multihost.py gets
one through ``netns.Lab`` (``Reaper.ensure``) when no pytest session gave it one."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ENV = "PIEZOD_REAPER"  # piezod.testing.REAPER_ENV (not imported: this file runs without piezod)
PID_ENV = "PIEZOD_REAPER_PID"
GRACE_S = 5.0  # for recorded processes to end by their death signals (a loop by its own check), then after SIGTERM
KILL_WAIT_S = 10.0  # after SIGKILL, for the kernel to take them


def start_time(pid: int) -> int | None:
    """The process's start time [clock ticks since boot], or None if it is gone or a zombie."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            stat = fh.read()
    except OSError:
        return None
    rest = stat[stat.rindex(b")") + 2:].split()
    if rest[0] in (b"Z", b"X"):
        return None
    return int(rest[19])


def processes() -> dict[int, tuple[int, int]]:
    """Every live process: pid → (process group, start time)."""
    out = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat", "rb") as fh:
                stat = fh.read()
        except OSError:
            continue
        rest = stat[stat.rindex(b")") + 2:].split()
        if rest[0] not in (b"Z", b"X"):
            out[int(name)] = (int(rest[2]), int(rest[19]))
    return out


def netns_list() -> set[str]:
    """The network namespaces that have names now."""
    if shutil.which("ip") is None:
        return set()
    r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=30)
    return {line.split()[0] for line in r.stdout.splitlines() if line.split()}


def netns_pids(name: str) -> set[int]:
    r = subprocess.run(["ip", "netns", "pids", name], capture_output=True, text=True, timeout=30)
    return {int(x) for x in r.stdout.split() if x.isdigit()} if r.returncode == 0 else set()


def read_registry(path: Path) -> tuple[dict[int, int], dict[int, int], list[str]]:
    """(groups: leader pid → start time, single processes: pid → start time, namespaces)."""
    groups: dict[int, int] = {}
    pids: dict[int, int] = {}
    names: list[str] = []
    try:
        lines = path.read_text().splitlines()
    except OSError:
        lines = []
    for line in lines:
        kind, *fields = line.split()
        if kind in ("group", "pid") and len(fields) == 2:
            (groups if kind == "group" else pids)[int(fields[0])] = int(fields[1])
        elif kind == "netns" and len(fields) == 1 and fields[0] not in names:
            names.append(fields[0])
    return groups, pids, names


def targets(groups: dict[int, int], pids: dict[int, int], names: list[str] | set[str]) -> dict[int, int]:
    """What is alive of what was recorded: pid → start time. A group's members are the processes
    in that group started no earlier than its leader (the leader may be dead already: a daemon
    killed by its death signal leaves its loop process in its group); a namespace's are the
    processes in it."""
    live = processes()
    out = {}
    for pid, (pgrp, started) in live.items():
        if (pgrp in groups and started >= groups[pgrp]) or pids.get(pid) == started:
            out[pid] = started
    for name in names:
        for pid in netns_pids(name):
            if pid in live:
                out[pid] = live[pid][1]
    out.pop(os.getpid(), None)
    return out


def alive(found: dict[int, int]) -> dict[int, int]:
    return {pid: t for pid, t in found.items() if start_time(pid) == t}


def wait_gone(procs: dict[int, int], timeout_s: float) -> dict[int, int]:
    """Poll until none of procs is alive or timeout_s has passed; those still alive."""
    deadline = time.monotonic() + timeout_s
    left = alive(procs)
    while left and time.monotonic() < deadline:
        time.sleep(0.02)  # polling a condition (other processes' exits) with a deadline
        left = alive(left)
    return left


def send(procs: dict[int, int], sig: int) -> None:
    for pid, t in procs.items():
        if start_time(pid) == t:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass


def reap(registry: Path) -> tuple[int, int, int]:
    """End what the registry names; (processes that ended by themselves, processes it had to
    signal, namespaces removed). First ``GRACE_S`` for them to end by their death signals (a loop
    process by its own check of its daemon); then SIGTERM, for a daemon whose death signal did
    not come (an orderly stop: the output to its safe value), and ``GRACE_S`` more; then SIGKILL."""
    groups, pids, recorded = read_registry(registry)
    named = netns_list() if recorded else set()
    names = [n for n in recorded if n in named]
    found = targets(groups, pids, names)
    left = wait_gone(found, GRACE_S)
    send(left, signal.SIGTERM)
    stubborn = wait_gone(left, GRACE_S)
    send(stubborn, signal.SIGKILL)
    still = wait_gone(stubborn, KILL_WAIT_S)
    removed = 0
    existing = netns_list() if names else set()
    for name in names:
        if name in existing:
            r = subprocess.run(["ip", "netns", "del", name], capture_output=True, text=True, timeout=30)
            removed += r.returncode == 0
    if still:
        print(f"piezod test reaper: {len(still)} processes would not die: {sorted(still)}", file=sys.stderr)
    return len(found) - len(left), len(left), removed


def main(argv: list[str]) -> int:
    registry = Path(argv[1])
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    while True:
        try:
            if not os.read(0, 4096):
                break  # end-of-file: the session has ended, one way or another
        except InterruptedError:
            continue
        except OSError:
            break
    try:
        by_themselves, signalled, removed = reap(registry)
    finally:
        shutil.rmtree(registry.parent, ignore_errors=True)
    if by_themselves or signalled or removed:  # (ended by themselves: a daemon's loop still seeing it gone, say)
        left = " (left behind by the tests)" if signalled or removed else ""
        print(f"piezod test reaper: {signalled} processes signalled, {removed} network namespaces removed, "
              f"{by_themselves} processes ended by themselves{left}", file=sys.stderr)
    return 0


class Reaper:
    """The session's reaper process (``start``), or the one an enclosing session runs (``ensure``)."""

    def __init__(self, proc: subprocess.Popen | None, write_fd: int | None, registry: Path) -> None:
        self.proc, self.write_fd, self.registry = proc, write_fd, registry

    @classmethod
    def start(cls) -> Reaper:
        """A reaper for this process and its children: started, and named in the environment
        (``ENV``, ``PID_ENV``) for every child started from now on."""
        registry = Path(tempfile.mkdtemp(prefix="pzreap-")) / "registry"
        registry.touch()
        read_fd, write_fd = os.pipe()  # both ends not inherited by later children (PEP 446)
        try:
            proc = subprocess.Popen([sys.executable, "-I", str(Path(__file__).resolve()), str(registry)],
                                    stdin=read_fd, stdout=subprocess.DEVNULL, start_new_session=True)
        finally:
            os.close(read_fd)
        os.environ[ENV] = str(registry)
        os.environ[PID_ENV] = str(proc.pid)
        return cls(proc, write_fd, registry)

    @classmethod
    def ensure(cls) -> Reaper:
        """The reaper named in the environment (a pytest session's), or a new one for this process."""
        if os.environ.get(ENV) and Path(os.environ[ENV]).exists():
            return cls(None, None, Path(os.environ[ENV]))
        return cls.start()

    def close(self, timeout_s: float = 2 * GRACE_S + KILL_WAIT_S + 30.0) -> None:
        """The session's normal end: let the reaper end what is left, and wait for it (only the
        reaper this process started; one from ``ensure`` that was the session's is left alone)."""
        if self.write_fd is None or self.proc is None:
            return
        os.close(self.write_fd)
        self.write_fd = None
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            print(f"piezod test reaper (pid {self.proc.pid}) still reaping after {timeout_s:g} s", file=sys.stderr)
        if os.environ.get(ENV) == str(self.registry):
            del os.environ[ENV]
            os.environ.pop(PID_ENV, None)


if __name__ == "__main__":
    sys.exit(main(sys.argv))
