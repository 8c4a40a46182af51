r"""Simulation of the Bouc–Wen model (seed eq. 1) from a voltage path.

The model is rate independent (docs/science.md#rate-independence): z depends on the path of the voltage x, not on
its speed, so every function here takes the sampled voltage path x [V] and no time axis. On each
monotone piece between samples the kernels integrate dz/dx exactly (n = 1) or with a controlled
local error (n > 1); see :mod:`piezod.model.kernels`.

Accuracy (measured by tests/unit/model/test_simulate.py against scipy ``solve_ivp`` at
rtol = 1e-12 on dz/dx):

* n = 1: exact up to rounding (relative error < 1e-12), for any D > 0 and any sampling.
* n > 1: local error per sub-step ≤ ``rtol · z_char`` (default rtol = 1e-8) on the order-2
  estimate, while the accepted value is the Richardson-extrapolated one. The flow of a scalar
  autonomous ODE maps an error δ at z_a to δ·f(z_b)/f(z_a), which class I keeps ≤ 1 on the
  approach to saturation, so local errors do not grow. Measured: relative error ≤ 3e-9 of max|z|
  over a ±10 V, 1 Hz sine sampled at 1 kHz (n = 1.5); the tests assert ≤ 1e-7 against the
  reference at several sampling rates. rtol = 1e-10 gives ≤ 1e-10 at about half the speed.

A finite escape (seed Example 1) is not spilled as inf/NaN: the result says ``escaped``, the
sample index and voltage where it happened, and holds the last bounded sample after it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from piezod.errors import FiniteEscapeError
from piezod.model import kernels
from piezod.model.params import BoucWenParams

DEFAULT_RTOL = 1e-8


def _path(x_v) -> np.ndarray:
    x = np.ascontiguousarray(x_v, dtype=np.float64)
    if x.ndim != 1 or x.shape[0] < 1:
        raise ValueError(f"x_v: a 1-D voltage path with at least one sample, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        bad = int(np.flatnonzero(~np.isfinite(x))[0])
        raise ValueError(f"x_v[{bad}] = {x[bad]!r}: voltage samples must be finite")
    return x


@dataclass(frozen=True)
class Simulation:
    """One simulated run.

    x_v, y_nm, z: shape (N,). escape_index: the first sample where z left every bound, or None.
    """

    x_v: np.ndarray
    y_nm: np.ndarray
    z: np.ndarray
    escape_index: int | None

    @property
    def escaped(self) -> bool:
        return self.escape_index is not None

    @property
    def escape_voltage_v(self) -> float | None:
        return None if self.escape_index is None else float(self.x_v[self.escape_index])

    def require_bounded(self) -> Simulation:
        """Return self, or raise FiniteEscapeError naming where z escaped."""
        if self.escape_index is not None:
            raise FiniteEscapeError(self.escape_index, float(self.x_v[self.escape_index]))
        return self


def simulate(params: BoucWenParams, x_v, z_init: float = 0.0, rtol: float = DEFAULT_RTOL) -> Simulation:
    """Simulate seed eq. (1) along the voltage path x_v [V], shape (N,), from z(0) = z_init."""
    x = _path(x_v)
    y = np.empty_like(x)
    z = np.empty_like(x)
    esc = kernels.simulate_into(params.as_array(), x, float(z_init), float(rtol), y, z)
    return Simulation(x_v=x, y_nm=y, z=z, escape_index=None if esc < 0 else int(esc))


@dataclass(frozen=True)
class BatchSimulation:
    """M parameter sets over one path: y_nm, z shape (M, N); escape_index shape (M,), −1 = bounded."""

    x_v: np.ndarray
    y_nm: np.ndarray
    z: np.ndarray
    escape_index: np.ndarray

    @property
    def escaped(self) -> np.ndarray:
        return self.escape_index >= 0


def params_matrix(params: Sequence[BoucWenParams] | np.ndarray) -> np.ndarray:
    """Stack parameter sets into the kernel layout, shape (M, 7): alpha, k, D, A, beta, gamma, n.

    A raw array is taken as already validated (the identification cost builds it from bounds).
    """
    if isinstance(params, np.ndarray):
        P = np.ascontiguousarray(params, dtype=np.float64)
        if P.ndim != 2 or P.shape[1] != 7:
            raise ValueError(f"params: shape (M, 7) expected, got {P.shape}")
        return P
    return np.stack([p.as_array() for p in params])


def simulate_batch(
    params: Sequence[BoucWenParams] | np.ndarray,
    x_v,
    z_init: float | np.ndarray = 0.0,
    rtol: float = DEFAULT_RTOL,
) -> BatchSimulation:
    """Simulate M parameter sets along one voltage path x_v [V] in parallel (the PSO cost)."""
    P = params_matrix(params)
    x = _path(x_v)
    m = P.shape[0]
    z0 = np.broadcast_to(np.asarray(z_init, dtype=np.float64), (m,)).copy()
    y = np.empty((m, x.shape[0]))
    z = np.empty((m, x.shape[0]))
    esc = np.empty(m, dtype=np.int64)
    kernels.simulate_batch_into(P, x, z0, float(rtol), y, z, esc)
    return BatchSimulation(x_v=x, y_nm=y, z=z, escape_index=esc)


def step_z(params: BoucWenParams, z: float, dx_v: float, rtol: float = DEFAULT_RTOL) -> float:
    """The observer step: z after the applied voltage changes by dx_v [V] (seed eq. 1 over x).

    For the loop path call ``piezod.model.kernels.advance(p_array, z, dx_v, rtol)`` from
    compiled code; it returns NaN where this raises.
    """
    z_new = kernels.advance(params.as_array(), float(z), float(dx_v), float(rtol))
    if not np.isfinite(z_new):
        raise FiniteEscapeError(0, float(dx_v))
    return float(z_new)
