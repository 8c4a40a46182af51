"""1-D reference trajectories — kinds ``square``, ``trapezoid``, ``sine``, ``triangle``,
``staircase``, ``table`` — their specs and their validation on the loop's own samples. A
re-export: the code lives in ``piezod.control.trajectories`` (``periodic``, ``tables``, ``spec``;
``limits`` validates).
"""

from piezod.control.trajectories.base import MAX_DURATION_S, MAX_SAMPLES, MAX_TABLE_POINTS, Trajectory, TrajectoryError
from piezod.control.trajectories.limits import (
    TrajectoryLimits,
    check_content,
    loop_ticks,
    loop_times_s,
    reference_nm,
    sample,
    validate,
)
from piezod.control.trajectories.periodic import Sine, Square, Trapezoid, Triangle
from piezod.control.trajectories.spec import PAPER, from_spec, load_trajectory, named_or_file, read_spec_file
from piezod.control.trajectories.tables import Staircase, Table, make_table

__all__ = [
    "MAX_DURATION_S", "MAX_SAMPLES", "MAX_TABLE_POINTS", "PAPER", "Sine", "Square", "Staircase", "Table", "Trajectory",
    "TrajectoryError", "TrajectoryLimits", "Trapezoid", "Triangle", "check_content", "from_spec", "load_trajectory",
    "loop_ticks", "loop_times_s", "make_table", "named_or_file", "read_spec_file", "reference_nm", "sample",
    "validate",
]
