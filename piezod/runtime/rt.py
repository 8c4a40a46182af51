"""Real-time setup of the loop process, each step from config, each one degrading with a
warning where the system does not permit it (an unprivileged user, a container without
CAP_SYS_NICE, RLIMIT_MEMLOCK too small)."""

from __future__ import annotations

import ctypes
import ctypes.util
import os

PR_SET_TIMERSLACK = 29
MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4


def _libc():
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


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
