"""A preallocated ring of per-tick samples: the loop writes, consumers (telemetry, run log,
metrics) read by sequence number. One float64 block of shape (capacity, columns), written by the
loop through a flat memoryview (the cheapest per-item store Python has); nothing is allocated per
push."""

from __future__ import annotations

import numpy as np

COLUMNS = (
    "tick",  # the tick number (exact in float64 up to 2**53)
    "t_s",  # the tick's time [s]
    "measured_at_s",  # when the reading was taken (sensor latency) [s]
    "setpoint_nm",  # y_m at the reading's instant [nm]
    "position_nm",  # the reading (NaN when none) [nm]
    "voltage_v",  # the voltage written this tick [V]
    "u_v_per_s",  # what the controller asked [V/s]
    "z",  # the controller's hysteresis state estimate
    "read_status",  # piezod.driver.Status of read()
    "clamped",  # bit 0: voltage range, bit 1: slew rate
    "lateness_us",  # how late the tick started against its deadline [µs]
    "compute_us",  # the tick's own duration [µs]
    "state",  # piezod.runtime.states.State during the tick
    "run",  # the run number the tick belongs to (0: none)
)
N_COLUMNS = len(COLUMNS)
_INDEX = {name: i for i, name in enumerate(COLUMNS)}
_INTEGER = {"tick": np.int64, "read_status": np.int8, "clamped": np.int8, "state": np.int8, "run": np.int64}


class SampleRing:
    """capacity ticks of n_axes samples each; ``seq`` counts every tick pushed since creation. The
    loop writes axis a's sample of tick ``seq`` at ``flat[((seq % capacity) * n_axes + a) * N_COLUMNS
    + column]`` for every axis, then increments ``seq`` once: a tick is published with all its axes
    or not at all."""

    def __init__(self, capacity: int, buffer=None, n_axes: int = 1) -> None:
        """buffer: memory to place the block in (shared memory between processes), or None."""
        self.capacity = int(capacity)
        self.n_axes = int(n_axes)
        self.seq = 0
        shape = (self.capacity * self.n_axes, N_COLUMNS)
        if buffer is None:
            self.block = np.zeros(shape)
        else:
            self.block = np.ndarray(shape, dtype=np.float64, buffer=buffer)
        self.ticks = self.block.reshape(self.capacity, self.n_axes, N_COLUMNS)  # a view: [tick row, axis, column]
        self.flat = memoryview(self.block).cast("B").cast("d")

    def column(self, name: str, axis: int = 0) -> np.ndarray:
        """The raw column of one axis (a view, in ring order)."""
        return self.ticks[:, axis, _INDEX[name]]

    def columns(self, start_seq: int | None = None, axis: int = 0) -> dict[str, np.ndarray]:
        """Copies of one axis's samples from start_seq (default: the oldest kept) to the newest."""
        end = self.seq
        first = max(end - self.capacity, 0)
        start = first if start_seq is None else max(start_seq, first)
        rows = self.ticks[np.arange(start, end) % self.capacity, axis]
        return {name: rows[:, i].astype(_INTEGER.get(name, np.float64)) for i, name in enumerate(COLUMNS)}
