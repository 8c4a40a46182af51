"""The Bouc–Wen model of seed eq. (1): parameters, normalized form, simulation, stability."""

from piezod.model.loops import MajorLoop, hysteresis_ratio, major_loop
from piezod.model.params import BoucWenParams, NormalizedParams
from piezod.model.simulate import BatchSimulation, Simulation, simulate, simulate_batch, step_z
from piezod.model.stability import StabilityReport, classify

__all__ = [
    "BatchSimulation",
    "BoucWenParams",
    "MajorLoop",
    "NormalizedParams",
    "Simulation",
    "StabilityReport",
    "classify",
    "hysteresis_ratio",
    "major_loop",
    "simulate",
    "simulate_batch",
    "step_z",
]
