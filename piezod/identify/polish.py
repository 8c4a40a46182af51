"""Step 3 of the dynamic identification (``piezod.identify.dynamic``), the polish: variable
projection over everything together, scipy ``least_squares`` over θ with (κx, κw) projected out
inside every residual and the forward-difference Jacobian simulated in one batched call."""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import least_squares

from piezod.identify.dynamic_problem import DynamicFit, DynamicProblem, Ranges, lin_row, make_fit
from piezod.identify.linear import LinearPart
from piezod.model.dynamic import MAX_RESIDUE

POLISH_DIFF_STEP = 1e-5  # the polish's forward-difference step in θ (the linear part's numbers)
HYSTERESIS_DIFF_STEP = 1e-3  # … in (log ρ, σ, n): 1000x the polish's hysteresis tolerance
POLISH_FTOL = 1e-7  # a step that lowers the SSE by less than 1e-7 of it ends the polish (far below Δχ² = 1)
POLISH_RTOL = 1e-6  # the polish's hysteresis tolerance (n > 1): w within 5e-6, 1e-4 nm on a 300 nm loop


class _Theta:
    """The polish's vector θ and its bounds: (log ρ, σ, [n], [L/T], [τ/T], (log f_i, log ζ_i)·M,
    r_1 … r_{M−1}); r_M = 1 − Σ r_i."""

    def __init__(self, prob: DynamicProblem, order: int, ranges: Ranges, held: np.ndarray | None = None) -> None:
        self.prob, self.order, self.R, self.held = prob, order, ranges, held
        T = prob.dt_s
        names, lo, hi = [], [], []
        if held is None:
            names += ["log_rho", "sigma"]
            lo += [ranges.log_rho[0], ranges.sigma[0]]
            hi += [ranges.log_rho[1], ranges.sigma[1]]
        if prob.n_fixed is None and held is None:
            names.append("n")
            lo.append(ranges.n[0])
            hi.append(ranges.n[1])
        if prob.delay_fixed is None:
            names.append("delay")
            lo.append(ranges.delay_s[0] / T)
            hi.append(ranges.delay_s[1] / T)
        if prob.lag_fixed is None:
            names.append("lag")
            lo.append(ranges.lag_s[0] / T)
            hi.append(ranges.lag_s[1] / T)
        for i in range(order):
            names += [f"log_f{i}", f"log_zeta{i}"]
            lo += [math.log(ranges.f_hz[0]), math.log(ranges.zeta[0])]
            hi += [math.log(ranges.f_hz[1]), math.log(ranges.zeta[1])]
        for i in range(order - 1):
            names.append(f"r{i}")
            lo.append(-MAX_RESIDUE)
            hi.append(MAX_RESIDUE)
        self.names = names
        self.lo, self.hi = np.array(lo), np.array(hi)
        self.hyst = [i for i, k in enumerate(names) if k in ("log_rho", "sigma", "n")]

    def pack(self, fit: DynamicFit) -> np.ndarray:
        q, T = fit.params, self.prob.dt_s
        v = {"log_rho": math.log(q.rho), "sigma": q.sigma, "n": q.n, "delay": fit.delay_s / T, "lag": fit.lag_s / T}
        for i, m in enumerate(fit.modes):
            v[f"log_f{i}"] = math.log(m.frequency_hz)
            v[f"log_zeta{i}"] = math.log(m.damping_ratio)
            v[f"r{i}"] = m.residue
        th = np.array([v[k] for k in self.names])
        return np.clip(th, self.lo, self.hi)

    def unpack(self, th: np.ndarray) -> tuple[np.ndarray, LinearPart]:
        d = dict(zip(self.names, th, strict=True))
        p, T = self.prob, self.prob.dt_s
        if self.held is not None:
            rsn = self.held
        else:
            rsn = np.array([math.exp(d["log_rho"]), d["sigma"], d.get("n", p.n_fixed)])
        M = self.order
        r = [d[f"r{i}"] for i in range(M - 1)]
        r.append(1.0 - math.fsum(r))
        part = LinearPart(delay_s=d["delay"] * T if p.delay_fixed is None else p.delay_fixed,  # in θ when not fixed
                          lag_s=d["lag"] * T if p.lag_fixed is None else p.lag_fixed,
                          freqs_hz=np.exp([d[f"log_f{i}"] for i in range(M)]),
                          zetas=np.exp([d[f"log_zeta{i}"] for i in range(M)]), residues=np.array(r))
        return rsn, part


def polish(prob: DynamicProblem, start: DynamicFit, ranges: Ranges, max_nfev: int = 60,
           hysteresis: bool = True) -> tuple[DynamicFit, dict]:
    """Variable projection, polished (module docstring, step 3). Returns the fit and the relative
    standard errors (s²(JᵀJ)⁻¹ of the full Jacobian at the answer, κ included). hysteresis=False:
    (ρ, σ, n) held at the start's, only the linear part moves (no hysteresis simulated but one)."""
    order = len(start.modes)
    q0 = start.params
    th = _Theta(prob, order, ranges, None if hysteresis else np.array([q0.rho, q0.sigma, q0.n]))
    theta0 = th.pack(start)
    cache: dict = {}
    held_w: dict = {}

    base_step = np.full(len(th.names), POLISH_DIFF_STEP)
    base_step[th.hyst] = HYSTERESIS_DIFF_STEP

    def steps(theta: np.ndarray) -> np.ndarray:
        h = base_step * np.maximum(1.0, np.abs(theta))
        return np.where(theta + h <= th.hi, h, -h)

    def evaluate(theta: np.ndarray):
        key = theta.tobytes()
        if key in cache:
            return cache[key]
        cache.clear()
        h = steps(theta)
        thetas = np.vstack([theta, theta + np.diag(h)])
        unpacked = [th.unpack(t) for t in thetas]
        # the hysteresis of the base and of its three perturbations; every other row shares the base's w
        hyst_rows = [0] + [1 + i for i in th.hyst]
        if th.held is None:
            w = prob.w_rows(np.array([unpacked[j][0] for j in hyst_rows]), POLISH_RTOL)
        else:  # the hysteresis held: one simulation for the whole polish
            if "w" not in held_w:
                held_w["w"] = prob.w_rows(th.held[None, :], POLISH_RTOL)
            w = held_w["w"]
        inputs = np.vstack([prob.x, w])
        w_of = {j: 1 + k for k, j in enumerate(hyst_rows)}
        P = thetas.shape[0]
        lin = np.array([lin_row(u[1]) for u in unpacked])
        which = np.array([0] * P + [w_of.get(j, 1) for j in range(P)])
        if not np.all(np.isfinite(inputs)):
            bad = ~np.all(np.isfinite(inputs), axis=1)
            inputs = np.where(bad[:, None], 0.0, inputs)
        out = prob.filtered(np.vstack([lin, lin]), order, inputs, which)
        lx, lw = out[:P], out[P:]
        kx, kw, _ = prob.project(lx, lw)
        r = prob.y[None, :] - kx[:, None] * lx - kw[:, None] * lw
        r = np.where(np.isfinite(r), r, 1e6)
        cache[key] = (h, lx, lw, kx, kw, r, unpacked)
        return cache[key]

    def resid(theta):
        return evaluate(theta)[5][0]

    def jac(theta):
        h, _, _, _, _, r, _ = evaluate(theta)
        return ((r[1:] - r[0][None, :]) / h[:, None]).T

    sol = least_squares(resid, theta0, jac=jac, bounds=(th.lo, th.hi), method="trf", xtol=1e-8, ftol=POLISH_FTOL,
                        gtol=1e-8, max_nfev=max_nfev, x_scale="jac")
    h, lx, lw, kx, kw, r, unpacked = evaluate(sol.x)
    rsn, part = unpacked[0]
    fit = make_fit(rsn, float(kx[0]), float(kw[0]), part, float(np.sum(r[0] ** 2)), prob.y.size)
    fit_theta = sol.x
    # the full Jacobian of the model output: θ columns with κ held, then 𝓛[x], 𝓛[w]
    model = kx[0] * lx + kw[0] * lw
    J = np.column_stack([((model[1:] - model[0][None, :]) / h[:, None]).T, lx[0], lw[0]])
    s2 = fit.sse / max(1, prob.y.size - J.shape[1])
    rel: dict[str, float] = {}
    try:
        se = np.sqrt(np.clip(np.diag(np.linalg.pinv(J.T @ J)) * s2, 0, None))
    except np.linalg.LinAlgError:
        se = np.full(J.shape[1], math.inf)
    T = prob.dt_s
    for i, k in enumerate(th.names):
        v = fit_theta[i]
        if k.startswith("log_"):
            rel[k[4:]] = float(se[i])  # the standard error of log v is the relative one of v
        elif k in ("delay", "lag"):
            rel[f"{k}_s"] = float(se[i] * T)  # absolute [s]: 0 is a value, not a scale
        else:
            rel[k] = float(se[i] / max(abs(v), 1e-12))
    rel["kappa_x"] = float(se[-2] / abs(kx[0]))
    rel["kappa_w"] = float(se[-1] / abs(kw[0]))
    return fit, rel
