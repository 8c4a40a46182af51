"""One interface for every controller: the loop calls ``update`` once per tick.

A controller computes u = ẋ [V/s], the rate of the voltage command (x is the applied voltage
in seed eq. 1). The loop integrates it (x_cmd = x_applied + u·dt), clamps it to the safety
envelope, writes it, and tells the controller on the next tick what was actually applied.
"""

from __future__ import annotations

import abc
from typing import ClassVar


class Controller(abc.ABC):
    name: ClassVar[str]

    @abc.abstractmethod
    def reset(self, x0_v: float, y0_nm: float, dt_s: float) -> None:
        """Start a run: the voltage in effect x0_v [V], the first reading y0_nm [nm], the period."""

    @abc.abstractmethod
    def update(self, t_s: float, dt_s: float, y_nm: float, ym_nm: float, ym_next_nm: float,
               x_applied_v: float) -> float:
        """u [V/s] for this tick.

        y_nm: the reading (NaN when the sensor failed this tick); ym_nm, ym_next_nm: the reference
        at t and t + dt; x_applied_v: the voltage in effect since the last write.
        """

    @property
    def z(self) -> float:
        """The controller's estimate of the hysteretic state (NaN when it keeps none)."""
        return float("nan")

    @abc.abstractmethod
    def describe(self) -> dict:
        """Name and gains, for status and the run's recording properties."""
