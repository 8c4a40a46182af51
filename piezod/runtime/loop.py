"""The loop core: one tick = read → sensor check → setpoint → controller → safety clamp →
write → record (DESIGN.md "Data flow").

The same ``LoopCore.tick`` runs under every clock: the stepped clock in lockstep simulation and
tests, the real-time clock in the daemon. It allocates nothing in steady state beyond Python's
float objects, never touches the network, the disk or a lock.

Safety clamp (the part of the envelope that acts on every command): the command x_applied + u·dt
is limited to the voltage range and to the slew rate |Δx| ≤ slew·dt. A non-finite u holds the
voltage. A failed read passes NaN to the controller, which holds what it knows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezod.control.base import Controller
from piezod.driver import Driver, Status
from piezod.runtime.ring import N_COLUMNS, SampleRing

DEFAULT_SLEW_V_PER_S = 20_000.0  # 20 V/ms: a common piezo amplifier's small-signal slew


@dataclass(frozen=True)
class SafetyLimits:
    """voltage_min_v, voltage_max_v [V]; slew_v_per_s [V/s]."""

    voltage_min_v: float
    voltage_max_v: float
    slew_v_per_s: float = DEFAULT_SLEW_V_PER_S


class LoopCore:
    """Binds a started driver, a controller, the sampled reference and the safety limits."""

    def __init__(self, driver: Driver, controller: Controller, setpoints_nm: np.ndarray, dt_s: float,
                 limits: SafetyLimits, ring: SampleRing, x0_v: float = 0.0) -> None:
        self.driver = driver
        self.controller = controller
        self.ym = np.ascontiguousarray(setpoints_nm, dtype=np.float64)
        self.dt_s = float(dt_s)
        self.limits = limits
        self.ring = ring
        self.x_v = float(x0_v)
        self._max_step = limits.slew_v_per_s * self.dt_s
        self._lo = limits.voltage_min_v
        self._hi = limits.voltage_max_v
        self.ticks = 0

    def tick(self, k: int, t: float) -> None:
        """Run tick k at time t [s] (k indexes the reference)."""
        dt = self.dt_s
        drv = self.driver
        status = drv.read(t, dt).status
        y = drv.position_nm if status is not Status.FAULT else math.nan
        if y - y != 0.0:  # NaN or ±inf
            y = math.nan
        ym = self.ym[k]
        u = self.controller.update(t, dt, y, ym, self.ym[k + 1], self.x_v)
        x = self.x_v
        clamped = 0
        if u - u == 0.0:
            step = u * dt
            if step > self._max_step:
                step, clamped = self._max_step, 2
            elif step < -self._max_step:
                step, clamped = -self._max_step, 2
            cmd = x + step
            if cmd > self._hi:
                cmd, clamped = self._hi, clamped | 1
            elif cmd < self._lo:
                cmd, clamped = self._lo, clamped | 1
        else:
            cmd = x
        if drv.write(t, dt, cmd).status is Status.OK:
            self.x_v = cmd
        r = self.ring
        f = r.flat
        j = (r.seq % r.capacity) * N_COLUMNS  # column order: piezod.runtime.ring.COLUMNS
        f[j] = k
        f[j + 1] = t
        f[j + 2] = drv.measured_at_s
        f[j + 3] = ym
        f[j + 4] = y
        f[j + 5] = self.x_v
        f[j + 6] = u
        f[j + 7] = self.controller.z
        f[j + 8] = status
        f[j + 9] = clamped
        r.seq += 1
        self.ticks += 1
