"""Test doubles of the driver and controller contracts, one copy for the tests and the benches.

As ros2_control's ``mock_components`` ship beside its interfaces, these ship beside
``piezod.driver`` and ``piezod.control.base``: a device with no physics that honours the
contract, named for what it does. They are *mocks* in the sense of docs/driver.md (the transport
replaced, nothing simulated); the simulated rig with physics is the ``sim`` driver.

* ``NullDriver``: the contract's lifecycle checks and nothing else (the bench's baseline).
* ``RecordingDriver``: a ``NullDriver`` that records every voltage that reaches its output.
* ``ScriptedDriver``: a ``RecordingDriver`` whose readings and read results follow a script
  (arrays or callables): dropouts, a stuck or jumping sensor, saturation, a device FAULT.
* ``NullController``: asks for no change of the voltage, ever (u = 0 V/s).

And the child processes of the tests and the tools, which must not outlive them:

* ``tied_popen`` / ``tied_run``: ``subprocess.Popen`` / ``subprocess.run`` whose child gets a
  signal (SIGKILL unless told) when its parent dies, however it dies (Linux's PR_SET_PDEATHSIG,
  ``piezod.runtime.rt.die_with_parent``); ``tied_popen`` also records the child for the reaper.
* ``record_for_reaper``: what the test session's reaper (tests/reaper.py) must end or remove if
  the session dies without doing so itself: a process, a process group, a network namespace.

No module of piezod imports this one (an import-linter contract keeps it so).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import threading
from collections.abc import Callable, Sequence
from typing import Any

from piezod.control.base import Controller
from piezod.driver import OK, Capabilities, Driver, Status, TickResult
from piezod.runtime.rt import die_with_parent


class NullDriver(Driver):
    """A driver that does nothing but what the base class enforces.

    ``read(t, dt)`` gives ``position_nm`` [nm] (0 by default) measured at ``t`` [s]; ``write``
    accepts every voltage the contract lets through and drives nothing; ``voltage_v`` [V] says
    what it was last given (the safe voltage from ``open``). Its per-tick cost is the contract's
    own overhead, the baseline the benches divide by.

    voltage_range_v: (min, max) [V] declared in ``Capabilities``; max_tick_rate_hz [Hz];
    safe_voltage_v [V], what ``stop()`` drives.
    """

    name = "null"

    def __init__(self, voltage_range_v: tuple[float, float] = (-10.0, 10.0), max_tick_rate_hz: float = 1e6,
                 safe_voltage_v: float = 0.0, position_nm: float = 0.0) -> None:
        super().__init__()
        self._caps = Capabilities(voltage_range_v=voltage_range_v, max_tick_rate_hz=max_tick_rate_hz,
                                  safe_voltage_v=safe_voltage_v)
        self._reading_nm = position_nm

    def _open(self, config: dict[str, Any]) -> Capabilities:
        self.voltage_v = self._caps.safe_voltage_v  # a device at rest holds its safe output
        return self._caps

    def _start(self) -> None:
        pass

    def _stop(self, safe_voltage_v: float) -> None:
        self.voltage_v = safe_voltage_v

    def _close(self) -> None:
        pass

    def _read(self, t: float, dt: float) -> TickResult:
        self.position_nm = self._reading_nm
        self.measured_at_s = t
        return OK

    def _write(self, t: float, dt: float, voltage_v: float) -> TickResult:
        self.voltage_v = voltage_v
        return OK


class RecordingDriver(NullDriver):
    """A ``NullDriver`` that records what reaches the output: what the hardware would have seen.

    Records, in order:

    * ``written`` [V]: every voltage ``write`` accepted (a refused write — not started, not
      finite, out of range — records nothing: it never reached the output), and
      ``write_times_s`` [s], the ``t`` each one was written at;
    * ``output_v`` [V]: every voltage driven to the output, the accepted writes and the safe
      voltage that ``stop()`` (and so ``close()`` when started, and ``recover()``) drives.
    """

    name = "recording"

    def __init__(self, voltage_range_v: tuple[float, float] = (-10.0, 10.0), max_tick_rate_hz: float = 1e6,
                 safe_voltage_v: float = 0.0, position_nm: float = 0.0) -> None:
        super().__init__(voltage_range_v, max_tick_rate_hz, safe_voltage_v, position_nm)
        self.written: list[float] = []
        self.write_times_s: list[float] = []
        self.output_v: list[float] = []

    def _stop(self, safe_voltage_v: float) -> None:
        self.output_v.append(safe_voltage_v)
        super()._stop(safe_voltage_v)

    def _write(self, t: float, dt: float, voltage_v: float) -> TickResult:
        self.written.append(voltage_v)
        self.write_times_s.append(t)
        self.output_v.append(voltage_v)
        return super()._write(t, dt, voltage_v)


class ScriptedDriver(RecordingDriver):
    """A ``RecordingDriver`` whose sensor and device status follow a script: faults on demand.

    Per ``read``, with ``i`` the read's index since that script was given (0: the first read
    after it; ``reads`` counts all reads):

    * ``readings``: the position [nm], either a sequence (its last value repeats once it runs
      out) or a callable ``f(i, t, voltage_v) -> nm``, where ``voltage_v`` [V] is the output last
      applied, so a test can close the loop through a plant of its own. NaN or ±inf: a dropout.
    * ``results``: the read's ``TickResult`` (``piezod.driver.OK``, ``error(reason)``,
      ``fault(reason)``): None for always OK, a sequence (OK once it runs out) or a callable
      ``f(i, t) -> TickResult``. A FAULT sets ``last_error`` to ``fault_text``.

    Either script may be replaced between ticks (``driver.results = [error(Reason.SENSOR_SATURATED)]``:
    the next read saturates). ``position_nm`` is the scripted reading whatever the result (the
    loop ignores a reading whose result is not OK). ``recover()`` counts in ``recovers``, drives
    the safe output (recorded in ``output_v``) and raises ``recover_error`` when one is given: a
    device that cannot be recovered.
    """

    name = "scripted"

    def __init__(self, readings: Sequence[float] | Callable[[int, float, float], float] = (0.0,),
                 results: Sequence[TickResult] | Callable[[int, float], TickResult] | None = None,
                 voltage_range_v: tuple[float, float] = (-10.0, 10.0), max_tick_rate_hz: float = 1e6,
                 safe_voltage_v: float = 0.0, fault_text: str = "scripted device fault",
                 recover_error: Exception | None = None) -> None:
        super().__init__(voltage_range_v, max_tick_rate_hz, safe_voltage_v)
        self.reads = 0
        self.recovers = 0
        self.readings = readings
        self.results = results
        self.fault_text = fault_text
        self.recover_error = recover_error

    @property
    def readings(self):
        return self._readings

    @readings.setter
    def readings(self, script) -> None:
        self._readings, self._readings_from = script, self.reads

    @property
    def results(self):
        return self._results

    @results.setter
    def results(self, script) -> None:
        self._results, self._results_from = script, self.reads

    def _read(self, t: float, dt: float) -> TickResult:
        r, res = self._readings, self._results
        i, j = self.reads - self._readings_from, self.reads - self._results_from
        self.reads += 1
        y = float(r(i, t, self.voltage_v)) if callable(r) else float(r[min(i, len(r) - 1)])
        if res is None:
            out = OK
        elif callable(res):
            out = res(j, t)
        else:
            out = res[j] if j < len(res) else OK
        if out.status is Status.FAULT:
            self.last_error = self.fault_text
        self.position_nm = y
        self.measured_at_s = t
        return out

    def _recover(self, safe_voltage_v: float) -> None:
        self.recovers += 1
        if self.recover_error is not None:
            raise self.recover_error
        super()._recover(safe_voltage_v)


class NullController(Controller):
    """A controller that asks for nothing: u = 0 V/s every tick, so the voltage stays at x0.

    The loop's own cost with no control law (the bench's baseline); also a loop that must hold
    still whatever it reads.
    """

    name = "null"

    def reset(self, x0_v: float, y0_nm: float, dt_s: float) -> None:
        pass

    def update(self, t_s: float, dt_s: float, y_nm: float, ym_nm: float, ym_next_nm: float,
               x_applied_v: float) -> float:
        return 0.0

    def describe(self) -> dict:
        return {"controller": self.name}


def started(driver: Driver, config: dict[str, Any] | None = None) -> Driver:
    """``driver`` opened with ``config`` (default {}) and started: ready for ``write``."""
    driver.open(config or {})
    driver.start()
    return driver


# -- child processes that end with their parent -----------------------------------------------------
REAPER_ENV = "PIEZOD_REAPER"
"""The environment variable naming the reaper's registry file (tests/reaper.py starts the reaper
and sets it; a child inherits it, so what a test's child starts is recorded too). One line per
thing: ``group PID START`` (a process group whose leader is PID, START its start time in clock
ticks since boot, /proc/PID/stat field 22: a pid reused later is not mistaken for it), ``pid PID
START`` (one process) or ``netns NAME`` (a network namespace)."""


def start_time(pid: int) -> int | None:
    """When process ``pid`` started [clock ticks since boot], or None if there is no such process."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            stat = fh.read()
    except OSError:
        return None
    return int(stat[stat.rindex(b")") + 2:].split()[19])  # after "pid (comm) ": field 3 on; 22 is starttime


def record_for_reaper(kind: str, *fields: object) -> None:
    """Append one line to the reaper's registry (``REAPER_ENV``); nothing when there is no reaper.
    One ``write`` with O_APPEND: lines from several processes (xdist workers) do not interleave."""
    path = os.environ.get(REAPER_ENV)
    if not path:
        return
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
    try:
        os.write(fd, (" ".join(map(str, (kind, *fields))) + "\n").encode())
    finally:
        os.close(fd)


# The tests' ports come from below the kernel's ephemeral range, where neither bind(port 0) nor an
# outgoing connection takes one. An OS-picked port comes from that range: between the pick and the
# server's bind, another test's client socket can be given it (an EPICS client's UDP search
# socket took an IOC's CA port so, and the IOC aborted: "CAS: No TCP server started").
TEST_PORTS_LOW = 20000
_walk: dict[int, int] = {}  # this process's walk: {its pid: the next candidate} (a fork starts anew)
_walk_lock = threading.Lock()  # two threads never take the same step


def _ephemeral_low() -> int:
    """The lowest port of the kernel's ephemeral range (net.ipv4.ip_local_port_range)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as fh:
            return int(fh.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768  # Linux's default


def port_block(worker: str | None, workers: int, pid: int, low: int, high: int) -> tuple[int, int, int]:
    """Where a process's walk over [low, high) runs: (block start, block end, first port). Each of
    the ``workers`` xdist workers (``worker`` "gwK") has a block of its own, which the processes
    it starts share; the first port is spread over the block by the process's ``pid``, so two
    sessions side by side, or a worker and its child, start far apart."""
    k = int(worker[2:]) if worker and worker.startswith("gw") and worker[2:].isdigit() else 0
    n = max(1, workers)
    size = (high - low) // n
    start = low + (k % n) * size
    return start, start + size, start + (pid * 2654435761) % size


def _free_on_loopback(port: int) -> bool:
    """Whether nothing holds ``port`` on 127.0.0.1, neither for TCP nor for UDP (EPICS serves both
    on one port)."""
    for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM):
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                return False
    return True


def free_port() -> int:
    """A port free on 127.0.0.1 now, for TCP and UDP: the tests' unique ports. Ports are handed
    out in turn from this process's block below the ephemeral range (``port_block``), each once
    until the block wraps; a port something holds is passed over. Where the ephemeral range
    leaves no room below it, the OS's pick (checked for UDP too)."""
    low, high = TEST_PORTS_LOW, _ephemeral_low()
    if high - low < 1024:
        while True:
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
            if _free_on_loopback(port):
                return port
    workers = os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")
    start, end, first = port_block(os.environ.get("PYTEST_XDIST_WORKER"),
                                   int(workers) if workers.isdigit() else 1, os.getpid(), low, high)
    pid = os.getpid()
    for _ in range(end - start):
        with _walk_lock:
            port = _walk.get(pid, first)
            _walk.clear()
            _walk[pid] = port + 1 if port + 1 < end else start
        if _free_on_loopback(port):
            return port
    raise OSError(f"no free port on 127.0.0.1 in {start}..{end - 1}")


def tied_popen(argv: Sequence[str], *, death_signal: int = signal.SIGKILL, own_group: bool = False,
               **kw: Any) -> subprocess.Popen:
    """``subprocess.Popen(argv, **kw)`` whose child gets ``death_signal`` when this process (more
    exactly: the calling thread) dies, even by SIGKILL, and is recorded for the reaper. own_group:
    the child leads a process group of its own (as ``start_new_session=True`` does), recorded as
    a group, so that the reaper also ends what the child starts (a daemon's loop process). A
    ``preexec_fn`` in ``kw`` runs after the death signal is set."""
    tie = die_with_parent(death_signal)
    theirs = kw.pop("preexec_fn", None)
    if theirs is None:
        preexec = tie
    else:
        def preexec() -> None:
            tie()
            theirs()
    if own_group and not kw.get("start_new_session"):
        kw["process_group"] = 0
    proc = subprocess.Popen(argv, preexec_fn=preexec, **kw)
    # the child is not waited for yet, so its pid is not reused: its start time is read safely
    started_at = start_time(proc.pid)
    if started_at is not None:
        record_for_reaper("group" if own_group or kw.get("start_new_session") else "pid", proc.pid, started_at)
    return proc


def tied_run(argv: Sequence[str], *, death_signal: int = signal.SIGKILL, **kw: Any) -> subprocess.CompletedProcess:
    """``subprocess.run(argv, **kw)`` whose child gets ``death_signal`` when this process dies. Not
    recorded for the reaper: the caller waits for it, and its death signal ends it with the caller."""
    return subprocess.run(argv, preexec_fn=die_with_parent(death_signal), **kw)
