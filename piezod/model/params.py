r"""Bouc–Wen parameters: the seed's paper form and the identifiable normalized form.

Paper form, seed eq. (1), with x the applied voltage [V] and u = ẋ its rate [V/s]:

.. math::

    \dot z = D^{-1}\,(A u - \beta |u| |z|^{n-1} z - \gamma u |z|^n), \qquad
    y = \alpha k x + (1-\alpha) D k z

with n ≥ 1, D > 0, k > 0, 0 < α < 1, β + γ ≠ 0 (seed §2.3). y is the displacement [nm], so k is
in nm/V; z carries the units of A·x/D.

Normalized form (Ikhouane & Rodellar, *Systems with Hysteresis*, 2007;
docs/science.md#the-normalized-identifiable-form), defined
when z0 = (A/(β+γ))^{1/n} exists, with w = z/z0:

.. math::

    y = \kappa_x x + \kappa_w w, \qquad
    \dot w = \rho\,(\dot x - \sigma |\dot x| |w|^{n-1} w + (\sigma - 1)\dot x |w|^n)

ρ = A/(D z0) [1/V], σ = β/(β+γ), κx = αk [nm/V], κw = (1−α) D k z0 [nm]. Only these five numbers
are identifiable from input/output data; A and D are redundant. The unique paper-form
representative fixes A = D = 1.
"""

from __future__ import annotations

import math
from dataclasses import astuple, dataclass

import numpy as np

from piezod.errors import ParameterError

PAPER_FIELDS = ("alpha", "k", "D", "A", "beta", "gamma", "n")
NORMALIZED_FIELDS = ("rho", "sigma", "n", "kappa_x", "kappa_w")


def _require_finite(name: str, value: float) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ParameterError(name, "a real number", value) from None
    if not math.isfinite(value):
        raise ParameterError(name, "a finite number", value)
    return value


def _make_finite(obj, fields: tuple[str, ...]) -> None:
    """Every field of a frozen dataclass as a finite float, or ParameterError naming the first that is not."""
    for name in fields:
        object.__setattr__(obj, name, _require_finite(name, getattr(obj, name)))


@dataclass(frozen=True, slots=True)
class BoucWenParams:
    """Paper-form Bouc–Wen parameters of seed eq. (1); validated on construction.

    Attributes: alpha [-], k [nm/V], D [-], A [-], beta [1/V^n·…], gamma [1/V^n·…], n [-].
    Example (seed Table 1, as printed): ``BoucWenParams(0.3575, 1.9567e5, 1.7339e-6, 1, 0.0364,
    0.0272, 1)``.
    """

    alpha: float
    k: float
    D: float
    A: float
    beta: float
    gamma: float
    n: float

    def __post_init__(self) -> None:
        _make_finite(self, PAPER_FIELDS)
        if self.n < 1:
            raise ParameterError("n", "n >= 1", self.n)
        if self.D <= 0:
            raise ParameterError("D", "D > 0", self.D)
        if self.k <= 0:
            raise ParameterError("k", "k > 0", self.k)
        if not 0 < self.alpha < 1:
            raise ParameterError("alpha", "0 < alpha < 1", self.alpha)
        if self.beta + self.gamma == 0:
            raise ParameterError("beta + gamma", "beta + gamma != 0", self.beta + self.gamma)

    @classmethod
    def from_mapping(cls, values: dict) -> BoucWenParams:
        """Build from a mapping with exactly the keys alpha, k, D, A, beta, gamma, n."""
        missing = [f for f in PAPER_FIELDS if f not in values]
        if missing:
            raise ParameterError(missing[0], "required", None)
        return cls(**{f: values[f] for f in PAPER_FIELDS})

    def as_dict(self) -> dict[str, float]:
        return dict(zip(PAPER_FIELDS, astuple(self), strict=True))

    def as_array(self) -> np.ndarray:
        """The kernel layout: float64 array [alpha, k, D, A, beta, gamma, n], shape (7,)."""
        return np.array(astuple(self), dtype=np.float64)

    @property
    def z0(self) -> float | None:
        """z0 = (A/(β+γ))^(1/n), where the ratio is positive (seed Table 2), else None."""
        ratio = self.A / (self.beta + self.gamma)
        return ratio ** (1.0 / self.n) if ratio > 0 else None

    @property
    def z1(self) -> float | None:
        """z1 = (A/(γ−β))^(1/n), where the ratio is positive (seed Table 2), else None."""
        if self.gamma == self.beta:
            return None
        ratio = self.A / (self.gamma - self.beta)
        return ratio ** (1.0 / self.n) if ratio > 0 else None

    def output_nm(self, x_v, z):
        """y = αkx + (1−α)Dkz [nm] (seed eq. 1), elementwise over arrays of x [V] and z."""
        return self.alpha * self.k * np.asarray(x_v) + (1.0 - self.alpha) * self.D * self.k * np.asarray(z)

    def normalized(self) -> NormalizedParams:
        """The identifiable form (ρ, σ, n, κx, κw); needs A/(β+γ) > 0 so that z0 exists."""
        z0 = self.z0
        if z0 is None:
            raise ParameterError(
                "A/(beta + gamma)", "A/(beta + gamma) > 0 (z0 must exist for the normalized form)",
                self.A / (self.beta + self.gamma),
            )
        return NormalizedParams(
            rho=self.A / (self.D * z0),
            sigma=self.beta / (self.beta + self.gamma),
            n=self.n,
            kappa_x=self.alpha * self.k,
            kappa_w=(1.0 - self.alpha) * self.D * self.k * z0,
        )


@dataclass(frozen=True, slots=True)
class NormalizedParams:
    """Identifiable Bouc–Wen parameters: ρ [1/V], σ [-], n [-], κx [nm/V], κw [nm]
    (docs/science.md#the-normalized-identifiable-form).

    σ ≥ ½ is class I (dissipative hysteresis); ½ > σ ≥ 0 is class II.
    """

    rho: float
    sigma: float
    n: float
    kappa_x: float
    kappa_w: float

    def __post_init__(self) -> None:
        _make_finite(self, NORMALIZED_FIELDS)
        if self.rho <= 0:
            raise ParameterError("rho", "rho > 0", self.rho)
        if self.n < 1:
            raise ParameterError("n", "n >= 1", self.n)
        if self.kappa_x <= 0:
            raise ParameterError("kappa_x", "kappa_x > 0 (alpha k > 0)", self.kappa_x)
        if self.kappa_w <= 0:
            raise ParameterError("kappa_w", "kappa_w > 0 ((1 - alpha) D k z0 > 0)", self.kappa_w)

    def as_dict(self) -> dict[str, float]:
        return dict(zip(NORMALIZED_FIELDS, astuple(self), strict=True))

    def paper(self, A: float = 1.0, D: float = 1.0) -> BoucWenParams:
        """A paper-form member of the equivalence family; A = D = 1 is the unique representative.

        z0 = A/(Dρ), β + γ = A/z0ⁿ, β = σ(β+γ), γ = (1−σ)(β+γ), k = κx + κw/(D z0), α = κx/k.
        With A = D = 1: z0 = 1/ρ, β = σρⁿ, γ = (1−σ)ρⁿ, k = κx + κwρ
        (docs/science.md#the-equivalence-family).
        """
        A = _require_finite("A", A)
        D = _require_finite("D", D)
        if A <= 0:
            raise ParameterError("A", "A > 0 (the normalized form has z0 = A/(D rho) > 0)", A)
        if D <= 0:
            raise ParameterError("D", "D > 0", D)
        z0 = A / (D * self.rho)
        bpg = A / z0**self.n
        k = self.kappa_x + self.kappa_w / (D * z0)
        return BoucWenParams(
            alpha=self.kappa_x / k, k=k, D=D, A=A,
            beta=self.sigma * bpg, gamma=(1.0 - self.sigma) * bpg, n=self.n,
        )
