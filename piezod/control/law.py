r"""The feedback-linearization law of seed eq. (5)–(8), written out for reference and tests.

From seed eq. (1), with e = y − y_m (docs/science.md#the-control-law-and-its-misprint):

.. math::

    \dot e = g\,u - \dot y_m, \qquad
    g = \alpha k + (1-\alpha) k \left(A - \beta\,\mathrm{sgn}(u)\,|z|^{n-1} z - \gamma |z|^n\right)

and u = (ẏ_m − λe)/g gives ė = −λe (eq. 6–7). The seed prints
g(z) = −1/(αk)·{(1−α)k(A − …)} (``g_printed``): with it ė ≠ −λe. In class I with |z| ≤ z0,
αk ≤ g ≤ αk + 2(1−α)kAβ/(β+γ), so g > 0 and sgn(u) = sgn(ẏ_m − λe) picks the branch.

The loop's controller (``piezod.control.fl``) is the discrete-time form of this law; these
functions are the continuous-time statement it is checked against.
"""

from __future__ import annotations

import math

from piezod.model.params import BoucWenParams


def g_correct(p: BoucWenParams, z: float, sign_u: float) -> float:
    """g = ∂y/∂x along the branch sgn(u) [nm/V]: αk + (1−α)k(A − β sgn(u)|z|^(n−1)z − γ|z|^n)."""
    az = abs(z)
    return p.alpha * p.k + (1 - p.alpha) * p.k * (
        p.A - p.beta * sign_u * az ** (p.n - 1) * z - p.gamma * az**p.n)


def g_printed(p: BoucWenParams, z: float, sign_u: float) -> float:
    """The seed's misprinted g(z) = −1/(αk)·(1−α)k(A − β sgn(u)|z|^(n−1)z − γ|z|^n)."""
    az = abs(z)
    return -1.0 / (p.alpha * p.k) * (1 - p.alpha) * p.k * (
        p.A - p.beta * sign_u * az ** (p.n - 1) * z - p.gamma * az**p.n)


def fl_rate(p: BoucWenParams, z: float, e_nm: float, ym_rate_nm_s: float, lam_per_s: float,
            g=g_correct) -> float:
    """u = (ẏ_m − λe)/g [V/s], seed eq. (6), with the branch sgn(u) = sgn(ẏ_m − λe)."""
    v = ym_rate_nm_s - lam_per_s * e_nm
    s = 1.0 if v >= 0 else -1.0
    gain = g(p, z, s)
    return v / gain if gain != 0 else math.copysign(math.inf, v)
