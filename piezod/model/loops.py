"""Hysteresis loops: the major loop over a voltage range, its width, ratio and reach.

The hysteresis ratio is the largest loop width (the vertical distance between the descending and
ascending branches at one voltage) divided by the output range, on a full-range cycle repeated
until the loop closes (the seed's §2.1 "10–15 % positioning error" is this ratio).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezod.errors import FiniteEscapeError
from piezod.model.params import BoucWenParams
from piezod.model.simulate import simulate

DEFAULT_POINTS = 2001
DEFAULT_CYCLES = 3


@dataclass(frozen=True)
class MajorLoop:
    """The last of several full-range cycles. v_v shape (P,), ascending; y_up_nm/y_down_nm (P,)."""

    v_v: np.ndarray
    y_up_nm: np.ndarray
    y_down_nm: np.ndarray

    @property
    def width_nm(self) -> float:
        return float(np.max(np.abs(self.y_down_nm - self.y_up_nm)))

    @property
    def range_nm(self) -> float:
        both = np.concatenate([self.y_up_nm, self.y_down_nm])
        return float(both.max() - both.min())

    @property
    def ratio(self) -> float:
        return self.width_nm / self.range_nm

    @property
    def reach_nm(self) -> tuple[float, float]:
        """Positions at the loop's tips: at v_min and at v_max [nm]."""
        return float(self.y_up_nm[0]), float(self.y_up_nm[-1])


def major_loop(
    params: BoucWenParams,
    v_min_v: float,
    v_max_v: float,
    points: int = DEFAULT_POINTS,
    cycles: int = DEFAULT_CYCLES,
) -> MajorLoop:
    """Cycle v_min → v_max → v_min ``cycles`` times from z(0) = 0.

    Raises FiniteEscapeError (with the voltage) when z escapes on the way.
    """
    v = np.linspace(v_min_v, v_max_v, points)
    down = v[::-1][1:]
    up = v[1:]
    path = np.concatenate([v[:1]] + [np.concatenate([up, down])] * cycles)
    sim = simulate(params, path).require_bounded()
    y_last = sim.y_nm[-(2 * points - 1):]
    y_up = y_last[:points]
    y_down = y_last[points - 1:][::-1]
    return MajorLoop(v_v=v, y_up_nm=y_up.copy(), y_down_nm=y_down.copy())


def hysteresis_ratio(params: BoucWenParams, v_min_v: float, v_max_v: float) -> float | None:
    """Largest loop width / output range over a repeated full-range cycle; None if z escapes."""
    try:
        return major_loop(params, v_min_v, v_max_v).ratio
    except FiniteEscapeError:
        return None
