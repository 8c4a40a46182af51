r"""Identification of a Bouc–Wen profile from (voltage, displacement) data: PSO, then a local polish.

**The normalized space (default).** Only (ρ, σ, n, κx, κw) are identifiable
(docs/science.md#the-normalized-identifiable-form).
Given (ρ, σ, n) the output y = κx x + κw w is *linear* in (κx, κw), so those two are solved
exactly by least squares for every candidate (variable projection): the swarm searches only
(ρ, σ, n) — or (ρ, σ) with ``--n-fixed`` — mapped to the unit cube (log ρ), which also answers
pyswarms' pitfalls (initial velocities U[0,1) whatever the bounds; wrap-around boundaries —
piezod uses reflective ones; no seed argument — piezod seeds numpy's global RNG). The whole swarm
is simulated in one batched, compiled call per iteration (``simulate_batch``). Options: the
constriction values w = 0.7298, c1 = c2 = 1.49618.

**The polish.** scipy ``least_squares`` (trust-region reflective) on all five numbers from the
swarm's best; its Jacobian gives the standard errors: a parameter whose relative standard error
exceeds 0.5 % is reported as weakly identified by this excitation.

**The paper space (``space="paper"``).** The seed's seven numbers (α, k, D, A, β, γ, n), searched
directly (log scale where positive) — the flat 2-D valley of exact equivalents makes the swarm
wander; the report shows it (``bench`` compares both across seeds).

Class I is enforced (σ ≥ ½, ρ > 0): the identified model is BIBO stable and dissipative.
"""

from __future__ import annotations

import logging
import math
import os
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from piezod.model.params import BoucWenParams, NormalizedParams
from piezod.model.simulate import DEFAULT_RTOL, simulate_batch

log = logging.getLogger("piezod.identify")
LOG_CFG = "LOG_CFG"  # the environment variable pyswarms' Reporter reads its logging configuration from
PYSWARMS_LOGGING = Path(__file__).with_name("pyswarms-logging.yaml")
OPTIONS = {"w": 0.7298, "c1": 1.49618, "c2": 1.49618}
WEAK_REL_SE = 0.005


@dataclass
class Fit:
    params: NormalizedParams
    sse: float
    n_samples: int

    @property
    def rmse_nm(self) -> float:
        return math.sqrt(self.sse / self.n_samples)


@dataclass
class IdentifyResult:
    pso: Fit
    polished: Fit
    space: str
    history: list[float]  # best RMSE [nm] per iteration
    std_errors: dict[str, float] = field(default_factory=dict)  # relative standard errors
    weak: list[str] = field(default_factory=list)
    evaluations: int = 0


def warmup_index(x_v: np.ndarray) -> int:
    """Where the plate's unknown initial state has been forgotten: after the voltage has been to
    one end of its range and then to the other (a full-range sweep, which in class I drives z to
    its attractor from any start). The simulation starts at z(0) = 0 at sample 0; the cost counts
    only from here."""
    x = np.asarray(x_v)
    hi = np.flatnonzero(x >= x.max() - 1e-9 * max(1.0, abs(x.max())))
    lo = np.flatnonzero(x <= x.min() + 1e-9 * max(1.0, abs(x.min())))
    if not hi.size or not lo.size:
        return 0
    first_hi, first_lo = hi[0], lo[0]
    if first_hi < first_lo:
        return int(first_lo)
    later_hi = hi[hi > first_lo]
    return int(later_hi[0]) if later_hi.size else int(first_lo)


def w_rows(rsn: np.ndarray, x_v: np.ndarray, rtol: float = DEFAULT_RTOL) -> np.ndarray:
    """The normalized state w(t) along the voltage path x_v [V] for each (ρ, σ, n) row, shape (M, N),
    via the A = D = 1 representative (z0 = 1/ρ, β + γ = ρⁿ:
    docs/science.md#the-normalized-identifiable-form); NaN rows where z escaped. rtol: the
    kernel's tolerance for n > 1."""
    rsn = np.atleast_2d(rsn)
    rho, sigma, n = rsn[:, 0], rsn[:, 1], rsn[:, 2]
    rn = rho**n
    P = np.column_stack([np.full_like(rho, 0.5), np.ones_like(rho), np.ones_like(rho), np.ones_like(rho),
                         sigma * rn, (1.0 - sigma) * rn, n])
    sim = simulate_batch(P, x_v, rtol=rtol)
    w = sim.z * rho[:, None]
    w[sim.escaped] = np.nan
    return w


class Problem:
    """The data and the bounds. x_v, y_nm: shape (N,); the cost counts from ``k0`` (warm-up)."""

    def __init__(self, x_v: np.ndarray, y_nm: np.ndarray, n_fixed: float | None = None) -> None:
        self.x_all = np.ascontiguousarray(x_v, dtype=np.float64)
        self.k0 = warmup_index(self.x_all)
        if self.x_all.size - self.k0 < 100:
            self.k0 = 0
        self.x = self.x_all[self.k0:]
        self.y = np.ascontiguousarray(y_nm, dtype=np.float64)[self.k0:]
        self.n_fixed = n_fixed
        span = float(np.ptp(self.x))
        # ρ [1/V]: from a loop 100× wider than the range to one 1000× narrower
        self.log_rho = (math.log(0.01 / span), math.log(1000.0 / span))
        self.sigma = (0.5, 1.5)
        self.n = (1.0, 3.0)
        self.evaluations = 0
        self.rtol = DEFAULT_RTOL  # the hysteresis kernel's tolerance (n > 1)

    @property
    def dims(self) -> int:
        return 2 if self.n_fixed is not None else 3

    def decode(self, u: np.ndarray) -> np.ndarray:
        """Unit cube (M, d) → (ρ, σ, n) rows, shape (M, 3)."""
        u = np.atleast_2d(u)
        rho = np.exp(self.log_rho[0] + u[:, 0] * (self.log_rho[1] - self.log_rho[0]))
        sigma = self.sigma[0] + u[:, 1] * (self.sigma[1] - self.sigma[0])
        n = np.full(u.shape[0], self.n_fixed) if self.n_fixed is not None else self.n[0] + u[:, 2] * (
            self.n[1] - self.n[0])
        return np.column_stack([rho, sigma, n])

    def w_batch(self, rsn: np.ndarray) -> np.ndarray:
        """w(t) for each (ρ, σ, n) row, shape (M, N − k0) (``w_rows``)."""
        self.evaluations += rsn.shape[0]
        return w_rows(rsn, self.x_all, self.rtol)[:, self.k0:]

    def project(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Least-squares κx, κw for every row of w (M, N); returns (κx, κw, SSE)."""
        x, y = self.x, self.y
        sxx = x @ x
        sxw = w @ x
        sww = np.einsum("ij,ij->i", w, w)
        sxy = x @ y
        swy = w @ y
        det = sxx * sww - sxw**2
        with np.errstate(invalid="ignore", divide="ignore"):
            kx = (sww * sxy - sxw * swy) / det
            kw = (sxx * swy - sxw * sxy) / det
        r = y[None, :] - kx[:, None] * x[None, :] - kw[:, None] * w
        sse = np.einsum("ij,ij->i", r, r)
        bad = ~np.isfinite(sse) | (kx <= 0) | (kw <= 0)
        sse[bad] = np.inf
        return kx, kw, sse

    def cost(self, u: np.ndarray) -> np.ndarray:
        _, _, sse = self.project(self.w_batch(self.decode(u)))
        return sse

    def fit_from(self, rsn: np.ndarray) -> Fit:
        kx, kw, sse = self.project(self.w_batch(rsn[None, :]))
        q = NormalizedParams(rho=rsn[0], sigma=rsn[1], n=rsn[2], kappa_x=kx[0], kappa_w=kw[0])
        return Fit(params=q, sse=float(sse[0]), n_samples=self.y.size)


@contextmanager
def _pyswarms_logging():
    """While pyswarms is imported and builds an optimizer, each Reporter it makes (pyswarms 1.3)
    reads the logging configuration that $LOG_CFG names (its documented override) instead of its
    default one, which attaches a StreamHandler and a RotatingFileHandler on ./report.log to the
    root logger: piezod's (PYSWARMS_LOGGING) only sets pyswarms' level. $LOG_CFG is restored."""
    before = os.environ.get(LOG_CFG)
    os.environ[LOG_CFG] = str(PYSWARMS_LOGGING)
    try:
        yield
    finally:
        if before is None:
            del os.environ[LOG_CFG]
        else:
            os.environ[LOG_CFG] = before


def _pso(cost, dims: int, particles: int, iters: int, seed: int, verbose: bool, progress=None):
    """progress(iteration, best_cost): called after every iteration's cost (the swarm's best so far)."""
    if progress is not None:
        inner, state = cost, {"i": 0, "best": math.inf}

        def cost(u):  # noqa: F811 - the same cost, reporting each iteration
            c = inner(u)
            state["i"] += 1
            finite = c[np.isfinite(c)]
            if finite.size:
                state["best"] = min(state["best"], float(finite.min()))
            progress(state["i"], state["best"])
            return c
    np.random.seed(seed)  # noqa: NPY002 - pyswarms draws from the global generator and has no seed argument
    lb, ub = np.zeros(dims), np.ones(dims)
    with _pyswarms_logging():  # pyswarms builds Reporters on import too
        import pyswarms as ps

        opt = ps.single.GlobalBestPSO(n_particles=particles, dimensions=dims, options=OPTIONS, bounds=(lb, ub),
                                      bh_strategy="reflective", velocity_clamp=(-0.25, 0.25))
    best_cost, best_pos = opt.optimize(cost, iters=iters, verbose=verbose)
    return best_cost, best_pos, list(opt.cost_history)


def identify(x_v, y_nm, n_fixed: float | None = None, particles: int = 30, iters: int = 60, seed: int = 0,
             verbose: bool = False, polish: bool = True, progress=None) -> IdentifyResult:
    """progress(iteration, best_rmse_nm): after each swarm iteration."""
    prob = Problem(x_v, y_nm, n_fixed)
    report = None if progress is None else (lambda i, sse: progress(i, math.sqrt(sse / prob.y.size)))
    best_cost, best_u, hist = _pso(prob.cost, prob.dims, particles, iters, seed, verbose, report)
    pso_fit = prob.fit_from(prob.decode(best_u)[0])
    result = IdentifyResult(pso=pso_fit, polished=pso_fit, space="normalized",
                            history=[math.sqrt(c / prob.y.size) for c in hist])
    if polish:
        result.polished, result.std_errors = _polish(prob, pso_fit.params)
        result.weak = [k for k, v in result.std_errors.items() if v > WEAK_REL_SE]
    result.evaluations = prob.evaluations
    return result


def _polish(prob: Problem, q: NormalizedParams) -> tuple[Fit, dict[str, float]]:
    names = ["rho", "sigma", "n", "kappa_x", "kappa_w"] if prob.n_fixed is None else [
        "rho", "sigma", "kappa_x", "kappa_w"]
    p0 = np.array([getattr(q, k) for k in names])
    lower = np.array([1e-9, 0.5, 1.0, 1e-9, 1e-9][: len(names)] if prob.n_fixed is None else [1e-9, 0.5, 1e-9, 1e-9])
    upper = np.array([np.inf, 1.5, 3.0, np.inf, np.inf] if prob.n_fixed is None else [np.inf, 1.5, np.inf, np.inf])

    def unpack(p):
        d = dict(zip(names, p, strict=True))
        return np.array([d["rho"], d["sigma"], d.get("n", prob.n_fixed)]), d["kappa_x"], d["kappa_w"]

    def resid(p):
        rsn, kx, kw = unpack(p)
        w = prob.w_batch(rsn[None, :])[0]
        r = prob.y - kx * prob.x - kw * w
        return np.where(np.isfinite(r), r, 1e6)

    sol = least_squares(resid, np.clip(p0, lower, upper), bounds=(lower, upper), x_scale=np.abs(p0) + 1e-12,
                        method="trf")
    rsn, kx, kw = unpack(sol.x)
    fit = Fit(params=NormalizedParams(rho=rsn[0], sigma=rsn[1], n=rsn[2], kappa_x=kx, kappa_w=kw),
              sse=float(2 * sol.cost), n_samples=prob.y.size)
    dof = max(1, prob.y.size - len(names))
    s2 = 2 * sol.cost / dof
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * s2
        se = np.sqrt(np.clip(np.diag(cov), 0, None))
        rel = {k: float(se[i] / abs(sol.x[i])) for i, k in enumerate(names)}
    except np.linalg.LinAlgError:
        rel = {k: math.inf for k in names}
    return fit, rel


def identify_paper(x_v, y_nm, particles: int = 30, iters: int = 60, seed: int = 0, verbose: bool = False):
    """The seed's 7-parameter search (for comparison): α ∈ (0, 1), log k, log D, log A, log β,
    γ/β ∈ (−1, 1] (class I), n ∈ [1, 3]. Returns (BoucWenParams, rmse_nm, history)."""
    x = np.ascontiguousarray(x_v, dtype=np.float64)
    y = np.ascontiguousarray(y_nm, dtype=np.float64)
    span = float(np.ptp(x))
    gain = float(np.ptp(y)) / span
    lo = np.array([0.01, math.log(0.1 * gain), math.log(1e-3), math.log(1e-3), math.log(1e-3 / span), -0.99, 1.0])
    hi = np.array([0.99, math.log(10 * gain), math.log(1e3), math.log(1e3), math.log(1e3 / span), 1.0, 3.0])

    def decode(u):
        v = lo + np.atleast_2d(u) * (hi - lo)
        beta = np.exp(v[:, 4])
        return np.column_stack([v[:, 0], np.exp(v[:, 1]), np.exp(v[:, 2]), np.exp(v[:, 3]), beta, v[:, 5] * beta,
                                v[:, 6]])

    def cost(u):
        sim = simulate_batch(decode(u), x)
        r = sim.y_nm - y[None, :]
        sse = np.einsum("ij,ij->i", r, r)
        sse[sim.escaped] = np.inf
        return sse

    best, u, hist = _pso(cost, 7, particles, iters, seed, verbose)
    row = decode(u)[0]
    return BoucWenParams(*row), math.sqrt(best / y.size), [math.sqrt(c / y.size) for c in hist]


def noise_floor_nm(y_nm: np.ndarray) -> float:
    """The sensor noise estimated from the data itself: the second difference of white noise has
    variance 6σ², and a slow signal contributes almost nothing to it."""
    d2 = np.diff(np.asarray(y_nm, dtype=np.float64), 2)
    mad = np.median(np.abs(d2 - np.median(d2)))
    return float(1.4826 * mad / math.sqrt(6.0))
