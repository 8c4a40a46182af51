"""Shared memory between the daemon's process and its loop process: nothing the loop waits on.

* ``header``: float64 slots (``H_*``), each written by one side only. The loop publishes its
  heartbeat, state, fault, progress, statistics and the sample/event sequence numbers; the
  daemon publishes command and setpoint sequence numbers (after writing what they announce).
* ``samples``: the per-tick ring (``piezod.runtime.ring``), written by the loop.
* ``events``: a ring of fixed event records [seq, t_s, kind, from, to, cause, run, fault, unix_s]
  (unix_s 0 when not given: the daemon then uses t0_unix + t_s).

x86's store order and CPython's in-order execution make "write the data, then bump the
sequence number" visible in that order to the reader.
"""

from __future__ import annotations

from multiprocessing import shared_memory

import numpy as np

from piezod.runtime.ring import N_COLUMNS

(H_READY, H_HEARTBEAT, H_STATE, H_FAULT, H_RUN, H_RUN_I, H_RUN_N, H_CMD_SEQ, H_ACK_SEQ, H_ACK_RESULT,
 H_SP_SEQ, H_SP_NM, H_VOLTAGE, H_POSITION, H_MISSED, H_TICKS, H_SAMPLE_SEQ, H_EVENT_SEQ, H_T, H_EXITED,
 H_LATE_MAX_US, H_PID, H_SETPOINT, H_RUN_START_TICK, H_T0_UNIX, N_HEADER) = range(26)
N_HEADER_SLOTS = 32
EVENT_FIELDS = 9
EVENT_CAPACITY = 1024


class SharedBlocks:
    """The three blocks; ``create`` in the daemon, ``attach`` in the loop process."""

    def __init__(self, header, samples, events, capacity: int, owner: bool) -> None:
        self._shms = (header, samples, events)
        self.owner = owner
        self.capacity = capacity
        self.header = np.ndarray((N_HEADER_SLOTS,), dtype=np.float64, buffer=header.buf)
        self.h = memoryview(self.header).cast("B").cast("d")
        self.samples_buf = samples.buf
        self.events = np.ndarray((EVENT_CAPACITY, EVENT_FIELDS), dtype=np.float64, buffer=events.buf)

    @classmethod
    def create(cls, capacity: int) -> SharedBlocks:
        header = shared_memory.SharedMemory(create=True, size=N_HEADER_SLOTS * 8)
        samples = shared_memory.SharedMemory(create=True, size=capacity * N_COLUMNS * 8)
        events = shared_memory.SharedMemory(create=True, size=EVENT_CAPACITY * EVENT_FIELDS * 8)
        blocks = cls(header, samples, events, capacity, owner=True)
        blocks.header[:] = 0.0
        return blocks

    @property
    def names(self) -> tuple[str, str, str, int]:
        h, s, e = self._shms
        return h.name, s.name, e.name, self.capacity

    @classmethod
    def attach(cls, names: tuple[str, str, str, int]) -> SharedBlocks:
        h, s, e, capacity = names
        shms = [attach_block(n) for n in (h, s, e)]
        return cls(*shms, capacity=capacity, owner=False)

    def close(self) -> None:
        self.h.release()
        del self.header, self.events, self.samples_buf
        for shm in self._shms:
            shm.close()
            if self.owner:
                shm.unlink()


class MappedBlock:
    """A block the daemon owns, mapped read-only by the loop process while it runs: a plain mmap
    of /dev/shm/<name>, so attaching costs an open and an mmap — no resource-tracker round trip
    (which, the first time, starts a tracker process: milliseconds on the loop path)."""

    def __init__(self, name: str) -> None:
        import mmap
        import os

        fd = os.open(f"/dev/shm/{name.lstrip('/')}", os.O_RDONLY)
        try:
            self.mm = mmap.mmap(fd, 0, prot=mmap.PROT_READ)
        finally:
            os.close(fd)

    def array(self, n: int) -> np.ndarray:
        return np.ndarray((n,), dtype=np.float64, buffer=self.mm)

    def close(self) -> None:
        try:
            self.mm.close()
        except BufferError:  # an array still views it; the mapping goes with the last reference
            pass


def attach_block(name: str) -> shared_memory.SharedMemory:
    """Attach to a block the daemon owns. The loop process is spawned by the daemon and shares
    its resource tracker, so attaching registers nothing new and the daemon's unlink settles it."""
    return shared_memory.SharedMemory(name=name)
