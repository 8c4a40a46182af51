r"""BIBO stability classes of the Bouc–Wen model (seed Table 2; Ikhouane, Mañosa & Rodellar,
Syst. Control Lett. 56, 2007; docs/science.md#bibo-stability-classes).

With z0 = (A/(β+γ))^{1/n} and z1 = (A/(γ−β))^{1/n} where the ratios are positive:

=====  ==========================  ============  =====================
class  condition                   Ω (z(0))      bound on |z(t)|
=====  ==========================  ============  =====================
I      A > 0, β+γ > 0, β−γ ≥ 0     ℝ             max(|z(0)|, z0)
II     A > 0, β−γ < 0, β ≥ 0       [−z1, z1]     max(|z(0)|, z0)
III    A < 0, β−γ > 0, β+γ ≥ 0     ℝ             max(|z(0)|, z1)
IV     A < 0, β+γ < 0, β ≥ 0       [−z0, z0]     max(|z(0)|, z1)
V      A = 0, β+γ > 0, β−γ ≥ 0     ℝ             |z(0)|
=====  ==========================  ============  =====================

Any other parameter set is not BIBO stable for every bounded C¹ input. Only class I gives the
dissipative hysteresis of a real piezo.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from piezod.model.params import BoucWenParams

_INF = math.inf


@dataclass(frozen=True)
class _Condition:
    text: str
    holds: bool
    value_text: str


@dataclass(frozen=True)
class StabilityReport:
    """The class of a parameter set and what it guarantees from a given z(0).

    omega: the allowed z(0) interval (lo, hi), (−inf, inf) for ℝ, or None when no class applies.
    bound: the bound on |z(t)| from this z(0), or None when z(0) ∉ Ω or no class applies.
    """

    bw_class: str | None
    z0: float | None
    z1: float | None
    omega: tuple[float, float] | None
    z_init: float
    bound: float | None
    reason: str

    @property
    def bibo_stable(self) -> bool:
        """True when z stays bounded for every bounded input from this z(0)."""
        return self.bound is not None

    @property
    def omega_text(self) -> str:
        if self.omega is None:
            return "none"
        lo, hi = self.omega
        return "R" if math.isinf(lo) and math.isinf(hi) else f"[{lo:.6g}, {hi:.6g}]"

    def as_dict(self) -> dict:
        return {
            "class": self.bw_class,
            "z0": self.z0,
            "z1": self.z1,
            "omega": None if self.omega is None else [_json_num(v) for v in self.omega],
            "z_init": self.z_init,
            "bound": self.bound,
            "bibo_stable": self.bibo_stable,
            "reason": self.reason,
        }


def _json_num(v: float) -> float | str:
    return v if math.isfinite(v) else ("inf" if v > 0 else "-inf")


def _cond(text: str, holds: bool, name: str, value: float) -> _Condition:
    return _Condition(text, holds, f"{name} = {value:.6g}")


def _ratio_root(A: float, denominator: float, n: float) -> float | None:
    """(A/denominator)^(1/n) where the ratio is positive (seed Table 2's z0, z1), else None."""
    if denominator == 0.0:
        return None
    ratio = A / denominator
    return ratio ** (1.0 / n) if ratio > 0 else None


def classify(params: BoucWenParams, z_init: float = 0.0) -> StabilityReport:
    """Classify ``params`` as class I–V of seed Table 2, or say why no class applies."""
    return classify_coefficients(params.A, params.beta, params.gamma, params.n, z_init)


def classify_coefficients(A: float, beta: float, gamma: float, n: float, z_init: float = 0.0) -> StabilityReport:
    r"""Classify the raw coefficients of seed eq. (1)'s z equation (D = 1 after dividing by D),

    .. math::  \dot z = A\,\dot x - \beta\,|\dot x|\,|z|^{n-1} z - \gamma\,\dot x\,|z|^n,

    as class I–V of seed Table 2, or say why no class applies. Unlike :func:`classify` it needs no
    :class:`BoucWenParams` (whose validation asks 0 < α < 1, k > 0, …): any finite A, β, γ and
    n > 0, e.g. a hysteresis that is not a piezo's (docs/benchmark.md, where A = α [N/m],
    β = β_bw γ_bw and γ = β_bw δ_bw [1/m]). z0 = (A/(β+γ))^(1/n) [units of z], z1 = (A/(γ−β))^(1/n).
    """
    A, beta, gamma, n = float(A), float(beta), float(gamma), float(n)
    if not all(math.isfinite(v) for v in (A, beta, gamma, n)) or n <= 0:
        raise ValueError(f"classify_coefficients needs finite A, beta, gamma and n > 0, got {A}, {beta}, {gamma}, {n}")
    bpg, bmg = beta + gamma, beta - gamma
    z0, z1 = _ratio_root(A, bpg, n), _ratio_root(A, gamma - beta, n)
    c_bpg_pos = _cond("beta + gamma > 0", bpg > 0, "beta + gamma", bpg)
    c_bmg_nonneg = _cond("beta - gamma >= 0", bmg >= 0, "beta - gamma", bmg)
    c_bmg_neg = _cond("beta - gamma < 0", bmg < 0, "beta - gamma", bmg)
    c_beta_nonneg = _cond("beta >= 0", beta >= 0, "beta", beta)
    c_bmg_pos = _cond("beta - gamma > 0", bmg > 0, "beta - gamma", bmg)
    c_bpg_nonneg = _cond("beta + gamma >= 0", bpg >= 0, "beta + gamma", bpg)
    c_bpg_neg = _cond("beta + gamma < 0", bpg < 0, "beta + gamma", bpg)
    if A > 0:
        sign = "A > 0"
        candidates = [
            ("I", (c_bpg_pos, c_bmg_nonneg), (-_INF, _INF), z0),
            ("II", (c_bmg_neg, c_beta_nonneg), (-(z1 or 0.0), z1 or 0.0), z0),
        ]
    elif A < 0:
        sign = "A < 0"
        candidates = [
            ("III", (c_bmg_pos, c_bpg_nonneg), (-_INF, _INF), z1),
            ("IV", (c_bpg_neg, c_beta_nonneg), (-(z0 or 0.0), z0 or 0.0), z1),
        ]
    else:
        sign = "A = 0"
        candidates = [("V", (c_bpg_pos, c_bmg_nonneg), (-_INF, _INF), 0.0)]

    for name, conds, omega, zb in candidates:
        if all(c.holds for c in conds):
            return _report_for_class(name, conds, omega, zb, z0, z1, float(z_init))

    failed = "; ".join(
        f"class {name} needs {' and '.join(c.text for c in conds)}, but "
        + ", ".join(c.value_text for c in conds if not c.holds)
        for name, conds, _, _ in candidates
    )
    return StabilityReport(
        bw_class=None, z0=z0, z1=z1, omega=None, z_init=float(z_init), bound=None,
        reason=f"not BIBO stable: {sign}, but no class of seed Table 2 applies ({failed})",
    )


def _report_for_class(name, conds, omega, z_bound, z0, z1, z_init) -> StabilityReport:
    lo, hi = omega
    conditions = " and ".join(c.text for c in conds)
    if not lo <= z_init <= hi:
        return StabilityReport(
            bw_class=name, z0=z0, z1=z1, omega=omega, z_init=z_init, bound=None,
            reason=f"class {name} ({conditions}), but z(0) = {z_init:.6g} is outside "
            f"Omega = [{lo:.6g}, {hi:.6g}]: z can escape",
        )
    bound = max(abs(z_init), z_bound)
    return StabilityReport(
        bw_class=name, z0=z0, z1=z1, omega=omega, z_init=z_init, bound=bound,
        reason=f"class {name} ({conditions}): |z(t)| <= {bound:.6g} for every bounded input",
    )
