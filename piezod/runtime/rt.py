"""Real-time setup of the loop process, each step from config, each one degrading with a
warning where the system does not permit it (an unprivileged user, a container without
CAP_SYS_NICE, RLIMIT_MEMLOCK too small). Also ``die_with_parent``: a child process that ends
with the process that started it (the recording repair's Rerun child; the tests' and tools'
children, through ``piezod.testing``). And ``QuietCollector``: Python's garbage collector kept
out of the loop."""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import signal
from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from piezod.runtime.link import LoopSide

PR_SET_PDEATHSIG = 1
PR_SET_TIMERSLACK = 29
MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4


def _libc():
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def set_parent_death_signal(sig: int, parent: int) -> None:
    """This process gets ``sig`` when its parent dies (Linux's PR_SET_PDEATHSIG, kept across exec).
    Linux counts the *thread* that started this process as its parent. ``parent``: the pid this
    process was started by; if it is gone already (it died before the prctl), ``sig`` comes now."""
    _libc().prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
    if os.getppid() != parent:
        os.kill(os.getpid(), sig)


def die_with_parent(sig: int = signal.SIGKILL) -> Callable[[], None]:
    """A ``preexec_fn`` for ``subprocess.Popen``: the child gets ``sig`` when its parent dies
    (``set_parent_death_signal``). The parent is the thread that calls Popen: start a child that
    must outlive a worker thread from a thread that outlives it (a thread that waits for its child
    is fine). libc is looked up here, in the parent; the child only makes the one call."""
    prctl = _libc().prctl
    parent = os.getpid()

    def preexec() -> None:
        prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
        if os.getppid() != parent:
            os.kill(os.getpid(), sig)

    return preexec


def apply(priority: int, cpu: int | None, lock_memory: bool) -> list[str]:
    """Apply what was asked; return a warning per thing that could not be done."""
    warnings: list[str] = []
    libc = _libc()
    # 1 ns timer slack: sleeps end when asked, not up to 50 µs later (Linux's default slack)
    if libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0) != 0:
        warnings.append(f"timer slack not set: {os.strerror(ctypes.get_errno())}")
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError as exc:
            warnings.append(f"realtime.cpu = {cpu}: cannot pin the loop: {exc.strerror}")
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, PermissionError) as exc:
            warnings.append(f"realtime.priority = {priority}: SCHED_FIFO refused ({exc.strerror}); "
                            "running at normal priority")
    # ONFAULT: lock pages as they are touched, not the whole sparse reference arena at once
    if lock_memory and libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) != 0:
        warnings.append(f"realtime.lock_memory: mlockall failed ({os.strerror(ctypes.get_errno())}); "
                        "raise LimitMEMLOCK")
    return warnings


def keep_off_cpu(cpu: int) -> str | None:
    """Keep every thread of this process (and the threads and processes they start later, which
    inherit the mask) off ``cpu``, the loop's own core: Zenoh's, Rerun's, the logger's, the
    telemetry's. Linux sets affinity per thread, so each task in /proc/self/task is set. Returns a
    warning when it cannot be done (this is the only CPU allowed, or the kernel refused)."""
    allowed = os.sched_getaffinity(0)
    rest = allowed - {cpu}
    if not rest:
        return f"realtime.cpu = {cpu}: no other CPU for the daemon's threads (allowed: {sorted(allowed)})"
    failed = []
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), rest)
        except OSError as exc:  # a thread that ended meanwhile, or a refusal
            if exc.errno != 3:  # ESRCH: gone
                failed.append(f"{tid}: {exc.strerror}")
    return f"realtime.cpu = {cpu}: threads left on the loop's CPU: {', '.join(failed)}" if failed else None


class QuietCollector:
    """Python's garbage collector around the loop: the loop makes no reference cycles, so ``start``
    collects what set-up left, freezes the survivors (no later collection looks at them) and turns
    automatic collection off; any collection that runs anyway (an explicit ``gc.collect()``) is
    counted in the link's ``gc_runs``, status ``loop.gc_runs``: a collection is a pause of the loop.
    ``stop`` ends the count and (``restore``) gives the collector back as ``start`` found it."""

    def __init__(self, link: LoopSide) -> None:
        self.link = link
        self._was_enabled = False
        self._started = False

    def _on_gc(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self.link.count_gc()

    def start(self) -> None:
        gc.collect()
        gc.freeze()
        self._was_enabled = gc.isenabled()
        gc.disable()
        gc.callbacks.append(self._on_gc)
        self._started = True

    def stop(self, restore: bool = True) -> None:
        """Idempotent; before the link's blocks close (a collection after would write to them)."""
        if not self._started:
            return
        self._started = False
        gc.callbacks.remove(self._on_gc)
        if restore:
            gc.unfreeze()
            if self._was_enabled:
                gc.enable()
