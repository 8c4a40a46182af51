"""One interface for every controller: the loop calls ``update`` once per tick.

A controller computes u = ẋ [V/s], the rate of the voltage command (x is the applied voltage
in seed eq. 1). The loop integrates it (x_cmd = x_applied + u·dt), clamps it to the safety
envelope, writes it, and tells the controller on the next tick what was actually applied.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

# the laws the loop's compiled tick runs itself (piezod.runtime.compiled); LAW_NONE: it calls update()
LAW_NONE, LAW_FL, LAW_PI, LAW_OPEN, LAW_FL_MODE = 0, 1, 2, 3, 4
N_LAW_K = 4  # LawArrays.k columns: PI (kp, ki·dt, e_prev), open loop (v0, y(v0), G)


@dataclass(frozen=True)
class LawArrays:
    """A stage's controller state stacked by axis (row a = axis a), for the compiled tick: p (n, 7)
    Bouc–Wen parameters; c and s FL's constants and state (a row's first entries); hist FL's delay
    line, flat (axis a's first rows·cols entries, ``law_shape``); mats and vecs FL-with-modes'
    matrices and vectors, flat (3·N² and 8·N entries); k (n, N_LAW_K) PI's and open loop's."""

    p: np.ndarray
    c: np.ndarray
    s: np.ndarray
    hist: np.ndarray
    mats: np.ndarray
    vecs: np.ndarray
    k: np.ndarray


@dataclass(frozen=True)
class LawShape:
    """The sizes of a compiled law's state (LawArrays): c and s lengths, hist rows × cols, the
    mode model's N (mats 3·N·N, vecs 8·N; 0 without)."""

    c_len: int = 0
    s_len: int = 0
    hist_rows: int = 0
    hist_cols: int = 0
    n_model: int = 0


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

    @property
    def law_kind(self) -> int:
        """Which law the compiled tick runs for this controller (LAW_NONE: none, it calls update())."""
        return LAW_NONE

    @property
    def law_shape(self) -> LawShape:
        """The sizes of this law's state in LawArrays (all 0 but for FL's)."""
        return LawShape()

    def adopt_law_arrays(self, arrays: LawArrays, axis: int) -> None:
        """Move this controller's state into row ``axis`` of the stacked arrays: copied there, used
        from there by update() too, so both paths share it. Only for a law_kind other than LAW_NONE."""
        raise NotImplementedError(f"{type(self).__name__}: no compiled law")
