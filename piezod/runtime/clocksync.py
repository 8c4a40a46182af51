"""How well this host's wall clock is synchronized, as the kernel knows it (adjtimex(2)).

Stages on different hosts start together only as well as their clocks agree: a run given a
``start_at`` starts on the first tick at or after that unix time *on this host's clock*
(docs/daemon.md#across-hosts). The kernel's NTP/PTP discipline keeps an estimate of its own
error; ``clock_sync`` reads it without changing anything (modes = 0), and the daemon records it
with each run's start.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import struct

_TIMEX_BYTES = 208  # struct timex on x86-64 Linux (glibc): 4 + 4 pad + 8 × … + padding; read-only use
_STA_UNSYNC = 0x0040  # the kernel's status bit: the clock is not synchronized
_TIME_ERROR = 5  # adjtimex's return: the clock is not synchronized


def clock_sync() -> dict:
    """{synchronized, max_error_s, est_error_s} from the kernel (adjtimex with modes 0), or
    {synchronized: None, why} where it cannot be read. max_error_s: the kernel's bound on the
    clock's error; est_error_s: its estimate (both as the NTP/PTP daemon last set them)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        buf = ctypes.create_string_buffer(_TIMEX_BYTES)
        state = libc.adjtimex(buf)
    except (OSError, AttributeError) as exc:
        return {"synchronized": None, "why": f"adjtimex unavailable: {exc}"}
    if state < 0:
        return {"synchronized": None, "why": f"adjtimex failed (errno {ctypes.get_errno()})"}
    raw = buf.raw
    maxerror_us, esterror_us = struct.unpack_from("<qq", raw, 24)
    (status,) = struct.unpack_from("<i", raw, 40)
    synced = state != _TIME_ERROR and not status & _STA_UNSYNC
    return {"synchronized": bool(synced), "max_error_s": maxerror_us * 1e-6, "est_error_s": esterror_us * 1e-6}
