r"""Baselines for side-by-side comparison: PI tuned by Ziegler–Nichols, and open loop.

**Linear gain of a profile** (both baselines): the chord of its major loop over the voltage
range, G = (y(v_max) − y(v_min))/(v_max − v_min) [nm/V] through the loop's tips — what a static
full-range calibration of the actuator measures. lab-plate: G = 15.18 nm/V.

**Open loop**: x = v_min + (y_m − y(v_min))/G, the linear inverse; what the hysteresis does when
nothing compensates it (the seed's §2.1: 10–15 % errors).

**Ziegler–Nichols PI** (the seed's introduction, ref. [8]), tuned on the profile by the ultimate
-gain method applied to the *discrete* loop the controller runs in: the plant seen by the
controller is the linear gain G, the profile's dynamics (lag τ, delay L) and the one-tick delay
between a reading and the write it causes. Its pulse response h_j is sampled exactly, the
frequency response P(e^{jωT}) = Σ h_j e^{−jωjT} is scanned for the phase crossover ω_u
(arg P = −π), and the ultimate gain and period are K_u = 1/|P(e^{jω_u T})|, T_u = 2π/ω_u.
Then the classic PI rule: K_p = 0.45 K_u, T_i = T_u/1.2. Without dynamics the crossover is at
Nyquist: K_u = 1/G, T_u = 2T. The PI runs in velocity form, Δx = K_p(e_k − e_{k−1}) + K_p T/T_i e_k
with e = y_m − y, which cannot wind up when the loop clamps the output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezod.control.base import LAW_OPEN, LAW_PI, N_LAW_K, Controller, LawArrays
from piezod.model.loops import major_loop
from piezod.model.profile import Profile

PI_KP, PI_KI_DT, PI_E_PREV = 0, 1, 2  # LawArrays.k columns of a PI
OPEN_V0, OPEN_Y0, OPEN_G = 0, 1, 2  # … and of the open loop


def linear_gain(profile: Profile) -> tuple[float, float, float]:
    """(G [nm/V], v_min [V], y(v_min) [nm]): the major loop's chord through its tips."""
    lo, hi = profile.voltage_range_v
    y_lo, y_hi = major_loop(profile.params, lo, hi).reach_nm
    return (y_hi - y_lo) / (hi - lo), lo, y_lo


@dataclass(frozen=True)
class ZNTuning:
    ku_v_per_nm: float
    tu_s: float
    kp_v_per_nm: float
    ti_s: float


def ziegler_nichols(gain_nm_per_v: float, dt_s: float, lag_s: float = 0.0, delay_s: float = 0.0) -> ZNTuning:
    """Ultimate gain and period of the discrete loop, and the ZN PI gains (module docstring)."""
    taps = int(np.ceil((delay_s + 40.0 * lag_s) / dt_s)) + 2  # the pulse response has died out by then
    j = np.arange(taps + 1)
    tj = j * dt_s - delay_s
    if lag_s > 0:
        step = np.where(tj > 0, 1.0 - np.exp(-np.clip(tj, 0, None) / lag_s), 0.0)
    else:
        step = np.where(tj > 0, 1.0, 0.0)
    h = gain_nm_per_v * np.diff(step, prepend=0.0)
    w = np.linspace(1e-4, np.pi, 8192)
    P = np.exp(-1j * np.outer(w, j)) @ h
    phase = np.unwrap(np.angle(P))
    idx = np.flatnonzero(phase <= -np.pi + 1e-12)
    k = int(idx[0]) if idx.size else w.size - 1
    wu = w[k]
    ku = 1.0 / abs(P[k])
    tu = 2 * np.pi / wu * dt_s
    return ZNTuning(ku_v_per_nm=ku, tu_s=tu, kp_v_per_nm=0.45 * ku, ti_s=tu / 1.2)


class ZieglerNicholsPI(Controller):
    """PI on e = y_m − y, tuned by Ziegler–Nichols on the profile (module docstring)."""

    name = "pi"

    def __init__(self, profile: Profile, dt_s: float) -> None:
        self.profile = profile
        self.dt_s = dt_s
        self.gain_nm_per_v, _, _ = linear_gain(profile)
        self.tuning = ziegler_nichols(self.gain_nm_per_v, dt_s, profile.dynamics.lag_s, profile.dynamics.delay_s)
        # kp, ki·dt, e_prev in one array: the compiled tick runs the same law on it (PI_* columns)
        self._k = np.zeros(N_LAW_K)
        self._kv = self._k.data.cast("B").cast("d")
        self._kv[PI_KP] = self.tuning.kp_v_per_nm
        self._kv[PI_KI_DT] = self.tuning.kp_v_per_nm * dt_s / self.tuning.ti_s
        self._kv[PI_E_PREV] = math.nan

    def reset(self, x0_v, y0_nm, dt_s) -> None:
        self._kv[PI_E_PREV] = math.nan

    def update(self, t_s, dt_s, y_nm, ym_nm, ym_next_nm, x_applied_v) -> float:
        if y_nm != y_nm:  # no reading: hold
            return 0.0
        k = self._kv
        e = ym_nm - y_nm
        e_prev = k[PI_E_PREV]
        prev = e if e_prev != e_prev else e_prev
        k[PI_E_PREV] = e
        return (k[PI_KP] * (e - prev) + k[PI_KI_DT] * e) / dt_s

    @property
    def law_kind(self) -> int:
        return LAW_PI

    def adopt_law_arrays(self, arrays: LawArrays, axis: int) -> None:
        row = arrays.k[axis]
        row[:] = self._k
        self._k = row
        self._kv = row.data.cast("B").cast("d")

    def describe(self) -> dict:
        t = self.tuning
        return {"controller": self.name, "kp_v_per_nm": t.kp_v_per_nm, "ti_s": t.ti_s, "ku_v_per_nm": t.ku_v_per_nm,
                "tu_s": t.tu_s, "gain_nm_per_v": self.gain_nm_per_v, "profile": self.profile.name}


class OpenLoop(Controller):
    """The linear inverse of the profile's gain: x = v_min + (y_m − y(v_min))/G. Ignores y."""

    name = "open"

    def __init__(self, profile: Profile, dt_s: float) -> None:
        self.profile = profile
        self.gain_nm_per_v, self._v0, self._y0 = linear_gain(profile)

    def reset(self, x0_v, y0_nm, dt_s) -> None:
        pass

    def update(self, t_s, dt_s, y_nm, ym_nm, ym_next_nm, x_applied_v) -> float:
        return (self._v0 + (ym_next_nm - self._y0) / self.gain_nm_per_v - x_applied_v) / dt_s

    @property
    def law_kind(self) -> int:
        return LAW_OPEN

    def adopt_law_arrays(self, arrays: LawArrays, axis: int) -> None:
        arrays.k[axis, OPEN_V0], arrays.k[axis, OPEN_Y0], arrays.k[axis, OPEN_G] = \
            self._v0, self._y0, self.gain_nm_per_v  # constants: nothing to share

    def describe(self) -> dict:
        return {"controller": self.name, "gain_nm_per_v": self.gain_nm_per_v, "profile": self.profile.name}
