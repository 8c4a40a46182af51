r"""The dynamic stage model: Bouc–Wen hysteresis on the drive, then linear dynamics on the displacement.

A stage scanned fast shows its mechanics: the rate-independent hysteresis output of seed eq. (1),

.. math::

    F_k = \kappa_x x_k + \kappa_w w_k \quad [\mathrm{nm}]

(normalized form, docs/science.md#the-normalized-identifiable-form), drives a linear part with unit
static gain before the sensor reads it. The linear part is, in series (each optional):

* a first-order lag τ [s] (``dynamics.lag_s``: a resonantly driven plate's envelope),
  τ ḟ + f = F;
* the stage's mechanical modes (``dynamics.modes``, 1 to ``MAX_MODES``), a modal sum of unit
  static gain: mode i of natural frequency f_i [Hz], damping ratio ζ_i [-] and residue r_i [-]
  (its share of the static gain, Σ r_i = 1), ω_i = 2π f_i, each driven by f:
  ÿ_i + 2ζ_iω_i ẏ_i + ω_i² y_i = ω_i² f, y = Σ r_i y_i; in the Laplace domain

  .. math::

      G(s) = \frac{e^{-sL}}{1 + s\tau} \sum_i \frac{r_i \omega_i^2}{s^2 + 2\zeta_i\omega_i s + \omega_i^2},
      \qquad \sum_i r_i = 1

  (the usual form of a piezo stage's dynamics: Devasia, Eleftheriou & Moheimani, "A survey of
  control issues in nanopositioning", IEEE TCST 15(5), 2007); one mode is r = 1;
* the sensor's latency L [s] (``dynamics.delay_s``).

**Zero-order hold and the reading convention** (as a DAQ's sample clock, and as the simulator's
``acquire``): sample k's drive x_k is held during (t_k − T, t_k] and its reading is the
displacement at t_k − L. With L = mT + r (0 ≤ r < T), the state s (continuous A, B, C) evolves
exactly between samples,

.. math::

    s_k = \Phi(T) s_{k-1} + \Gamma(T) F_k, \qquad
    y_k = C\,[\Phi(T - r)\, s_{k-m-1} + \Gamma(T - r)\, F_{k-m}],

Φ(h) = e^{Ah}, Γ(h) = ∫₀ʰ e^{Aσ} dσ B (one matrix exponential of the augmented [[A, B], [0, 0]]).
Before sample 0 the stage is at rest at F_0 (s = −A⁻¹B F_0: the static displacement, velocity 0).
With no lag, no mode and no delay the reading is y_k = F_k: the static model, unchanged.

The linear part is linear in F, so y = κx·𝓛[x] + κw·𝓛[w]: given (ρ, σ, n) and the dynamics, the
output is still linear in (κx, κw) and the identification keeps its variable projection
(``piezod.identify.pso``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np
from scipy.linalg import expm

from piezod.errors import ParameterError
from piezod.model.params import BoucWenParams
from piezod.model.simulate import simulate

MAX_DAMPING_RATIO = 10.0
MAX_MODES = 4
MAX_RESIDUE = 10.0  # |r_i|: a mode may carry more than the whole static gain (cancelled by another), not 10x
RESIDUE_SUM_TOL = 1e-6


@dataclass(frozen=True, slots=True)
class StageMode:
    """One mechanical mode of the stage: natural frequency f_n [Hz], damping ratio ζ [-] and
    residue r [-], r·(ÿ + 2ζω_n ẏ + ω_n² y = ω_n² F) with ω_n = 2π f_n: its share of the static
    gain (1 for a stage of one mode; the residues of a stage's modes sum to 1)."""

    frequency_hz: float
    damping_ratio: float
    residue: float = 1.0

    def __post_init__(self) -> None:
        for name in ("frequency_hz", "damping_ratio", "residue"):
            v = getattr(self, name)
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise ParameterError(name, "a real number", v) from None
            object.__setattr__(self, name, v)
        if not (math.isfinite(self.frequency_hz) and self.frequency_hz > 0):
            raise ParameterError("frequency_hz", "0 < frequency_hz < inf", self.frequency_hz)
        if not (math.isfinite(self.damping_ratio) and 0 < self.damping_ratio <= MAX_DAMPING_RATIO):
            raise ParameterError("damping_ratio", f"0 < damping_ratio <= {MAX_DAMPING_RATIO:g}", self.damping_ratio)
        if not (math.isfinite(self.residue) and self.residue != 0 and abs(self.residue) <= MAX_RESIDUE):
            raise ParameterError("residue", f"0 < |residue| <= {MAX_RESIDUE:g}", self.residue)

    @property
    def omega_rad_s(self) -> float:
        return 2.0 * math.pi * self.frequency_hz

    def as_dict(self) -> dict[str, float]:
        """The mode's numbers; ``residue`` only when it is not 1 (a spec-2 profile's one mode)."""
        d = {"frequency_hz": self.frequency_hz, "damping_ratio": self.damping_ratio}
        if self.residue != 1.0:
            d["residue"] = self.residue
        return d


def as_modes(mode: StageMode | None = None, modes=()) -> tuple[StageMode, ...]:
    """The modes of a linear part given either as one ``mode`` or as ``modes`` (not both), checked:
    at most ``MAX_MODES``, residues summing to 1 (unit static gain). ParameterError otherwise."""
    if mode is not None and len(modes):
        raise ParameterError("modes", "either mode or modes, not both", (mode, modes))
    out = (mode,) if mode is not None else tuple(modes)
    if len(out) > MAX_MODES:
        raise ParameterError("modes", f"at most {MAX_MODES} modes", len(out))
    if out:
        total = math.fsum(m.residue for m in out)
        if abs(total - 1.0) > RESIDUE_SUM_TOL:
            raise ParameterError("modes[].residue", f"the residues sum to 1 (unit static gain), they sum to "
                                 f"{total:.9g}", [m.residue for m in out])
    return out


def continuous(lag_s: float = 0.0, mode: StageMode | None = None,
               modes=()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C) of the linear part, unit static gain (module docstring): states [f] for the lag,
    then [y_i, ẏ_i/ω_i] for each mode (scaled so that the matrices stay of order ω_i), each mode
    driven by f (or by F without a lag), the reading Σ r_i y_i. Zero states: A, B, C of shape
    (0, 0), (0,), (0,) (the reading is F itself)."""
    ms = as_modes(mode, modes)
    n = (1 if lag_s > 0 else 0) + 2 * len(ms)
    A = np.zeros((n, n))
    B = np.zeros(n)
    C = np.zeros(n)
    i = 0
    if lag_s > 0:
        A[0, 0] = -1.0 / lag_s
        B[0] = 1.0 / lag_s
        i = 1
    for m in ms:
        w, z = m.omega_rad_s, m.damping_ratio
        A[i:i + 2, i:i + 2] = w * np.array([[0.0, 1.0], [-1.0, -2.0 * z]])
        if lag_s > 0:
            A[i + 1, 0] = w
        else:
            B[i + 1] = w
        C[i] = m.residue
        i += 2
    if lag_s > 0 and not ms:
        C[0] = 1.0
    return A, B, C


@dataclass(frozen=True)
class Discrete:
    """The exact ZOH discretization at period T [s], with the reading delayed by L = mT + r.

    phi, gam: Φ(T) (n, n), Γ(T) (n,); phi_r, gam_r: Φ(T − r), Γ(T − r); c (n,); m whole samples;
    rest (n,): the state at rest for a unit input (−A⁻¹B)."""

    phi: np.ndarray
    gam: np.ndarray
    phi_r: np.ndarray
    gam_r: np.ndarray
    c: np.ndarray
    m: int
    rest: np.ndarray


def _phi_gamma(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A
    M[:n, n] = B
    E = expm(M * h)
    return np.ascontiguousarray(E[:n, :n]), np.ascontiguousarray(E[:n, n])


def discretize(dt_s: float, lag_s: float = 0.0, mode: StageMode | None = None, delay_s: float = 0.0,
               modes=()) -> Discrete:
    """The linear part at sample period dt_s [s] (module docstring); one ``mode`` or ``modes``."""
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s = {dt_s!r}: the sample period must be > 0")
    if not (math.isfinite(delay_s) and delay_s >= 0):
        raise ValueError(f"delay_s = {delay_s!r}: the sensor latency must be >= 0")
    A, B, C = continuous(lag_s, mode, modes)
    m_f, r = divmod(delay_s, dt_s)
    m = int(m_f)
    if r > dt_s * (1 - 1e-9):  # a latency of whole samples that rounding put just below
        m, r = m + 1, 0.0
    phi, gam = _phi_gamma(A, B, dt_s)
    phi_r, gam_r = _phi_gamma(A, B, dt_s - r)
    rest = -np.linalg.solve(A, B) if A.size else np.zeros(0)
    return Discrete(phi=phi, gam=gam, phi_r=phi_r, gam_r=gam_r, c=C, m=m, rest=np.ascontiguousarray(rest))


@nb.njit(cache=True)
def zoh_filter_into(phi, gam, phi_r, gam_r, c, m, rest, u, out):
    """out[k] = the reading of sample k for the input u [any unit], shape (N,) (module docstring):
    s_k = Φ s_{k−1} + Γ u_k from rest at u_0; out[k] = C(Φ_r s_{k−m−1} + Γ_r u_{k−m})."""
    n = phi.shape[0]
    N = u.shape[0]
    s = np.empty(n)
    s_new = np.empty(n)
    u0 = u[0]
    for i in range(n):
        s[i] = rest[i] * u0
    # s holds s_{j−1} at the top of iteration j
    for j in range(N):
        uj = u[j]
        k = j + m
        if k < N:
            acc = 0.0
            for i in range(n):
                v = gam_r[i] * uj
                for q in range(n):
                    v += phi_r[i, q] * s[q]
                acc += c[i] * v
            out[k] = acc if n else uj
        for i in range(n):
            v = gam[i] * uj
            for q in range(n):
                v += phi[i, q] * s[q]
            s_new[i] = v
        for i in range(n):
            s[i] = s_new[i]
    for k in range(min(m, N)):
        out[k] = u0  # the reading of a time before sample 0: the stage at rest at u_0


def filter_zoh(d: Discrete, u: np.ndarray) -> np.ndarray:
    """The reading series of input u (N,) through the discretized linear part ``d``."""
    u = np.ascontiguousarray(u, dtype=np.float64)
    out = np.empty_like(u)
    if u.size:
        zoh_filter_into(d.phi, d.gam, d.phi_r, d.gam_r, d.c, d.m, d.rest, u, out)
    return out


@dataclass(frozen=True)
class DynamicPrediction:
    """A prediction from rest. x_v, force_nm (the hysteresis output F), z, y_nm (the reading): (N,)."""

    x_v: np.ndarray
    force_nm: np.ndarray
    z: np.ndarray
    y_nm: np.ndarray


def predict(params: BoucWenParams, x_v, dt_s: float, lag_s: float = 0.0, mode: StageMode | None = None,
            delay_s: float = 0.0, z_init: float = 0.0, modes=()) -> DynamicPrediction:
    """The open-loop reading for the voltage path x_v [V] sampled at dt_s [s], from rest (z = z_init,
    the stage still at the first sample's voltage). With no lag, mode or delay: seed eq. (1)."""
    ms = as_modes(mode, modes)
    sim = simulate(params, x_v, z_init=z_init).require_bounded()
    F = sim.y_nm
    if lag_s == 0.0 and not ms and delay_s == 0.0:
        return DynamicPrediction(x_v=sim.x_v, force_nm=F, z=sim.z, y_nm=F.copy())
    y = filter_zoh(discretize(dt_s, lag_s, delay_s=delay_s, modes=ms), F)
    return DynamicPrediction(x_v=sim.x_v, force_nm=F, z=sim.z, y_nm=y)
