"""A preallocated ring of per-tick samples: the loop writes, consumers (telemetry, run log,
metrics) read by sequence number. One float64 block of shape (capacity, columns), written by the
loop's compiled ``write_row`` and ``finish_tick`` (numba, without its runtime: a call allocates
nothing); ``seq`` is a float (exact to 2**53 ticks) for the same reason: a Python int above 256
is a new object every increment."""

from __future__ import annotations

import numpy as np

from piezod.model.kernels import loop_kernel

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
    loop writes axis a's sample of tick ``seq`` at ``ticks[seq % capacity, a, column]`` (``write_row``)
    for every axis, then increments ``seq`` once: a tick is published with all its axes or not at
    all."""

    def __init__(self, capacity: int, buffer=None, n_axes: int = 1) -> None:
        """buffer: memory to place the block in (shared memory between processes), or None."""
        self.capacity = int(capacity)
        self.n_axes = int(n_axes)
        self.seq = 0.0  # ticks pushed since creation (a float: see the module docstring)
        shape = (self.capacity * self.n_axes, N_COLUMNS)
        if buffer is None:
            self.block = np.zeros(shape)
        else:
            self.block = np.ndarray(shape, dtype=np.float64, buffer=buffer)
        self.ticks = self.block.reshape(self.capacity, self.n_axes, N_COLUMNS)  # a view: [tick row, axis, column]

    def column(self, name: str, axis: int = 0) -> np.ndarray:
        """The raw column of one axis (a view, in ring order)."""
        return self.ticks[:, axis, _INDEX[name]]

    def columns(self, start_seq: int | None = None, axis: int = 0) -> dict[str, np.ndarray]:
        """Copies of one axis's samples from start_seq (default: the oldest kept) to the newest."""
        end = int(self.seq)
        first = max(end - self.capacity, 0)
        start = first if start_seq is None else max(start_seq, first)
        rows = self.ticks[np.arange(start, end) % self.capacity, axis]
        return {name: rows[:, i].astype(_INTEGER.get(name, np.float64)) for i, name in enumerate(COLUMNS)}


@loop_kernel
def write_row(ticks, seq, axis, k, t_s, measured_at_s, setpoint_nm, position_nm, voltage_v, u_v_per_s, z,
              read_status, clamped, lateness_us, state, run):
    """Axis ``axis``'s sample of tick ``seq`` (not yet published), every column but compute_us.
    ticks: ``SampleRing.ticks``."""
    r = ticks[int(seq) % ticks.shape[0], axis]
    r[0] = k
    r[1] = t_s
    r[2] = measured_at_s
    r[3] = setpoint_nm
    r[4] = position_nm
    r[5] = voltage_v
    r[6] = u_v_per_s
    r[7] = z
    r[8] = read_status
    r[9] = clamped
    r[10] = lateness_us
    r[12] = state
    r[13] = run


@loop_kernel
def finish_tick(ticks, seq, compute_us):
    """The tick's compute time [µs] in every axis's row of tick ``seq``; the caller then publishes
    the tick (seq + 1)."""
    row = ticks[int(seq) % ticks.shape[0]]
    for a in range(row.shape[0]):
        row[a, 11] = compute_us
