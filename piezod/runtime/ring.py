"""A preallocated ring of per-tick samples: the loop writes, consumers (telemetry, run log,
metrics) read by sequence number. Columns are numpy arrays; nothing is allocated per push."""

from __future__ import annotations

import numpy as np

COLUMNS = (
    ("tick", np.int64),
    ("t_s", np.float64),  # the tick's time
    ("measured_at_s", np.float64),  # when the reading was taken (sensor latency)
    ("setpoint_nm", np.float64),  # y_m(t)
    ("position_nm", np.float64),  # the reading (NaN when none)
    ("voltage_v", np.float64),  # the voltage written this tick
    ("u_v_per_s", np.float64),  # what the controller asked
    ("z", np.float64),  # the controller's hysteresis state estimate
    ("read_status", np.int8),  # piezod.driver.Status of read()
    ("clamped", np.int8),  # bit 0: voltage range, bit 1: slew rate
)


class SampleRing:
    """capacity samples; ``seq`` counts every push since creation."""

    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self.seq = 0
        for name, dtype in COLUMNS:
            setattr(self, name, np.zeros(self.capacity, dtype=dtype))

    def columns(self, start_seq: int | None = None) -> dict[str, np.ndarray]:
        """Copies of the samples from start_seq (default: the oldest kept) to the newest."""
        end = self.seq
        first = max(end - self.capacity, 0)
        start = first if start_seq is None else max(start_seq, first)
        idx = np.arange(start, end) % self.capacity
        return {name: getattr(self, name)[idx].copy() for name, _ in COLUMNS}
