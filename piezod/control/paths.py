"""Stage paths — raster, spiral, Lissajous, multi-axis tables, or one 1-D trajectory per axis — their
specs and their validation, every axis against its own limits. A re-export: the code lives in
``piezod.control.trajectories`` (``raster``, ``spiral``, ``lissajous``, ``stage``; ``limits``
validates).
"""

from piezod.control.trajectories.base import CHUNK, MAX_TABLE_POINTS, StagePath, Trajectory, TrajectoryError
from piezod.control.trajectories.limits import TrajectoryLimits, validate, validate_stage
from piezod.control.trajectories.lissajous import LISSAJOUS_DEFAULT_S, LISSAJOUS_MAX_RATIO_TERM, LissajousAxis
from piezod.control.trajectories.raster import MAX_LINES, RasterFast, RasterSlow
from piezod.control.trajectories.spec import from_spec
from piezod.control.trajectories.spiral import CLV_CAP_RATIO, MAX_TURNS, SpiralAxis
from piezod.control.trajectories.stage import (
    NAMED,
    ONE_D_KINDS,
    STAGE_KINDS,
    load_stage_path,
    named_stage,
    stage_from_spec,
)
from piezod.control.trajectories.tables import Table, make_table

__all__ = [
    "CHUNK", "CLV_CAP_RATIO", "LISSAJOUS_DEFAULT_S", "LISSAJOUS_MAX_RATIO_TERM", "MAX_LINES", "MAX_TABLE_POINTS",
    "MAX_TURNS", "NAMED", "ONE_D_KINDS", "STAGE_KINDS", "LissajousAxis", "RasterFast", "RasterSlow", "SpiralAxis",
    "StagePath", "Table", "Trajectory", "TrajectoryError", "TrajectoryLimits", "from_spec", "load_stage_path",
    "make_table", "named_stage", "stage_from_spec", "validate", "validate_stage",
]
