"""The record of a tracking run: every tick's columns, the period and what was tracked.

Defined here, beside the metrics that read it, so that the tracking figures depend on nothing
above ``piezod.control``: the lockstep runner (``piezod.runtime.lockstep``) fills one, and so can
a test from synthetic arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezod.control.trajectory import Trajectory


@dataclass(frozen=True)
class RunRecord:
    """Every tick of a run: columns of shape (N,) named as ``piezod.runtime.ring.COLUMNS``.

    The metrics read ``t_s`` [s] (tick times, ``dt_s`` apart), ``measured_at_s`` [s] (when each
    reading was taken), ``position_nm`` [nm] (the reading, NaN when there was none),
    ``setpoint_nm`` [nm] (the reference the loop used) and ``voltage_v`` [V] (what was written).
    ``controller`` is the controller's ``describe()``.
    """

    columns: dict[str, np.ndarray]
    dt_s: float
    trajectory: Trajectory
    controller: dict

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]
