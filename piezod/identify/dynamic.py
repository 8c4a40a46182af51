r"""Identification of the dynamic stage model: hysteresis, then a mechanical mode (``--model dynamic``).

The model (``piezod.model.dynamic``): y_k = κx·𝓛[x]_k + κw·𝓛[w]_k, where w is the normalized
Bouc–Wen state of the drive x [V] (ρ, σ, n) and 𝓛 the exact zero-order-hold response of the
linear part: the data's known lag τ and sensor latency L (from the collect settings, 0 where the
file does not say) around one mode (f_n [Hz], ζ) that is searched.

**Variable projection, kept.** For each (ρ, σ, n, f_n, ζ) the output is linear in (κx, κw): they
are solved exactly by least squares, so the swarm searches five numbers — (ρ, σ, n) as the static
identification does, plus log f_n over [rate/2000, 0.45·rate] and log ζ over [1e-3, 1]. For n > 1
the swarm steps the hysteresis at a tolerance of 1e-6 (``SWARM_RTOL``: 4× faster than the default
1e-8, an error of 2e-4 of the loop, i.e. about 5e-3 nm on the lab plate's), the polish at the
default. The polish
(scipy ``least_squares``, trust-region reflective) moves the five from the swarm's best with (κx, κw)
still projected out, its forward-difference Jacobian simulated in one batched call; the Jacobian of
all seven at the answer gives the relative standard errors, and a parameter above 0.5 % is
reported weak.

**Can the data show the mode?** A mode is only identified by data that excites it. Two checks,
after the fit:

* the share of the drive's power within an octave of the identified f_n, [f_n/2, 2 f_n], from the
  periodogram of x − mean(x): below ``MIN_BAND_POWER`` (1e-4) the data is refused
  (``ExcitationError``: ``piezocal identify`` exits 2);
* f_n at the edge of its search range (within 1 %) is refused as well: the data says only that the
  mode lies beyond what it can show.

Either way the message says what would show it: a chirp up to at least 2 f_n
(``piezocal collect --chirp-to``) at a sample rate of at least 10 f_n.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from piezod.errors import PiezodError
from piezod.identify.pso import WEAK_REL_SE, Fit, _pso, warmup_index
from piezod.model.dynamic import StageMode, discretize, zoh_filter_batch
from piezod.model.params import NormalizedParams
from piezod.model.simulate import DEFAULT_RTOL, simulate_batch

MIN_BAND_POWER = 1e-4
ZETA_RANGE = (1e-3, 1.0)
F_RANGE_OF_RATE = (1.0 / 2000.0, 0.45)
SWARM_RTOL = 1e-5  # the swarm's hysteresis tolerance: 0.03 nm on a 300 nm loop, far below a sensor's noise
POLISH_DIFF_STEP = 1e-5  # the polish's forward-difference step in θ: far above the kernel's 1e-8 tolerance
NAMES = ("rho", "sigma", "n", "kappa_x", "kappa_w", "frequency_hz", "damping_ratio")


class ExcitationError(PiezodError, ValueError):
    """The data cannot show the mode; the message says why and what excitation would."""


def band_power_fraction(x_v: np.ndarray, dt_s: float, f_lo_hz: float, f_hi_hz: float) -> float:
    """The share of the drive's power (x − mean x) within [f_lo, f_hi] [Hz], from its periodogram."""
    x = np.asarray(x_v, dtype=np.float64)
    spec = np.abs(np.fft.rfft(x - x.mean())) ** 2
    f = np.fft.rfftfreq(x.size, dt_s)
    total = float(spec[1:].sum())
    if total <= 0:
        return 0.0
    sel = (f >= f_lo_hz) & (f <= f_hi_hz)
    return float(spec[sel].sum() / total)


def sample_period_s(t_s: np.ndarray, where: str = "data") -> float:
    """The sample period [s] of a uniformly sampled record; ValueError when it is not uniform (the
    zero-order-hold model needs one period)."""
    t = np.asarray(t_s, dtype=np.float64)
    dt = (t[-1] - t[0]) / (t.size - 1)
    dev = float(np.max(np.abs(np.diff(t) - dt)))
    if not (dt > 0 and dev <= 1e-3 * dt):
        raise ValueError(f"{where}: the time column is not uniformly sampled (period {dt:.6g} s, a step deviates "
                         f"by {dev:.3g} s): the dynamic model needs one sample period")
    return float(dt)


@dataclass
class DynamicFit(Fit):
    """A static fit (``piezod.identify.pso.Fit``: params, sse, n_samples, rmse_nm) and its mode."""

    mode: StageMode


@dataclass
class DynamicResult:
    pso: DynamicFit
    polished: DynamicFit
    history: list[float]
    std_errors: dict[str, float] = field(default_factory=dict)
    weak: list[str] = field(default_factory=list)
    evaluations: int = 0
    band_power: float = 0.0


class DynamicProblem:
    """The data (x_v [V], y_nm [nm], shape (N,), sampled at dt_s [s]), the known lag and latency,
    and the bounds. The simulation starts from rest at sample 0; the cost counts from the warm-up
    index (``warmup_index``) as the static identification's does."""

    def __init__(self, x_v, y_nm, dt_s: float, lag_s: float = 0.0, delay_s: float = 0.0,
                 n_fixed: float | None = None) -> None:
        self.x = np.ascontiguousarray(x_v, dtype=np.float64)
        self.y_all = np.ascontiguousarray(y_nm, dtype=np.float64)
        self.k0 = warmup_index(self.x)
        if self.x.size - self.k0 < 100:
            self.k0 = 0
        self.y = self.y_all[self.k0:]
        self.dt_s, self.lag_s, self.delay_s, self.n_fixed = float(dt_s), float(lag_s), float(delay_s), n_fixed
        span = float(np.ptp(self.x))
        rate = 1.0 / self.dt_s
        self.log_rho = (math.log(0.01 / span), math.log(1000.0 / span))
        self.sigma = (0.5, 1.5)
        self.n = (1.0, 3.0)
        self.log_f = (math.log(F_RANGE_OF_RATE[0] * rate), math.log(F_RANGE_OF_RATE[1] * rate))
        self.log_zeta = (math.log(ZETA_RANGE[0]), math.log(ZETA_RANGE[1]))
        self.evaluations = 0

    @property
    def dims(self) -> int:
        return 4 if self.n_fixed is not None else 5

    def decode(self, u: np.ndarray) -> np.ndarray:
        """Unit cube (M, d) → rows (ρ, σ, n, f_n, ζ), shape (M, 5)."""
        u = np.atleast_2d(u)
        j = 2 if self.n_fixed is not None else 3

        def lin(col, lo_hi):
            return lo_hi[0] + col * (lo_hi[1] - lo_hi[0])

        rho = np.exp(lin(u[:, 0], self.log_rho))
        sigma = lin(u[:, 1], self.sigma)
        n = np.full(u.shape[0], self.n_fixed) if self.n_fixed is not None else lin(u[:, 2], self.n)
        f = np.exp(lin(u[:, j], self.log_f))
        zeta = np.exp(lin(u[:, j + 1], self.log_zeta))
        return np.column_stack([rho, sigma, n, f, zeta])

    def responses(self, rows: np.ndarray, rtol: float = DEFAULT_RTOL) -> tuple[np.ndarray, np.ndarray]:
        """(𝓛[x], 𝓛[w]) for each row (ρ, σ, n, f_n, ζ), each of shape (M, N − k0); NaN rows where w escaped.
        rtol: the hysteresis kernel's tolerance (``piezod.model.simulate``)."""
        rows = np.atleast_2d(rows)
        M = rows.shape[0]
        rho, sigma, n = rows[:, 0], rows[:, 1], rows[:, 2]
        rn = rho**n
        P = np.column_stack([np.full(M, 0.5), np.ones(M), np.ones(M), np.ones(M), sigma * rn, (1.0 - sigma) * rn, n])
        sim = simulate_batch(P, self.x, rtol=rtol)
        w = sim.z * rho[:, None]
        ds = [discretize(self.dt_s, self.lag_s, StageMode(f, z), self.delay_s) for f, z in rows[:, 3:5]]
        phis = np.stack([d.phi for d in ds])
        gams = np.stack([d.gam for d in ds])
        phirs = np.stack([d.phi_r for d in ds])
        gamrs = np.stack([d.gam_r for d in ds])
        rests = np.stack([d.rest for d in ds])
        ms = np.array([d.m for d in ds], dtype=np.int64)
        U = np.concatenate([np.broadcast_to(self.x, (M, self.x.size)), w])
        out = np.empty_like(U)
        two = np.concatenate
        zoh_filter_batch(two([phis, phis]), two([gams, gams]), two([phirs, phirs]), two([gamrs, gamrs]), ds[0].c,
                         two([ms, ms]), two([rests, rests]), np.ascontiguousarray(U), out)
        lx, lw = out[:M, self.k0:], out[M:, self.k0:]
        lw[sim.escaped] = np.nan
        self.evaluations += M
        return lx, lw

    def project(self, lx: np.ndarray, lw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Least-squares κx, κw per row; returns (κx, κw, SSE), SSE = inf where κ ≤ 0 or not finite."""
        y = self.y
        sxx = np.einsum("ij,ij->i", lx, lx)
        sww = np.einsum("ij,ij->i", lw, lw)
        sxw = np.einsum("ij,ij->i", lx, lw)
        sxy = lx @ y
        swy = lw @ y
        det = sxx * sww - sxw**2
        with np.errstate(invalid="ignore", divide="ignore"):
            kx = (sww * sxy - sxw * swy) / det
            kw = (sxx * swy - sxw * sxy) / det
            r = y[None, :] - kx[:, None] * lx - kw[:, None] * lw
            sse = np.einsum("ij,ij->i", r, r)
        sse[~np.isfinite(sse) | (kx <= 0) | (kw <= 0)] = np.inf
        return kx, kw, sse

    def cost(self, u: np.ndarray) -> np.ndarray:
        return self.project(*self.responses(self.decode(u), SWARM_RTOL))[2]

    def fit_from(self, row: np.ndarray) -> DynamicFit:
        kx, kw, sse = self.project(*self.responses(row[None, :]))
        return DynamicFit(params=NormalizedParams(rho=row[0], sigma=row[1], n=row[2], kappa_x=kx[0], kappa_w=kw[0]),
                          mode=StageMode(row[3], row[4]), sse=float(sse[0]), n_samples=self.y.size)


def _polish(prob: DynamicProblem, fit: DynamicFit) -> tuple[DynamicFit, dict[str, float]]:
    """Variable projection, polished: scipy ``least_squares`` (trust-region reflective) over the
    five nonlinear numbers θ = (log ρ, σ, n, log f_n, log ζ) — n left out when fixed — with
    (κx, κw) solved exactly inside every residual. The Jacobian is a forward difference
    (``POLISH_DIFF_STEP``) whose rows are simulated in one batched, parallel call. At the answer
    the full Jacobian of the seven numbers (κ held, plus the columns 𝓛[x], 𝓛[w]) gives the
    covariance s²(JᵀJ)⁻¹ and so the relative standard errors."""
    free_n = prob.n_fixed is None
    names = ["rho", "sigma", "n", "frequency_hz", "damping_ratio"] if free_n else [
        "rho", "sigma", "frequency_hz", "damping_ratio"]
    logs = {"rho", "frequency_hz", "damping_ratio"}
    start = {**fit.params.as_dict(), **fit.mode.as_dict()}
    lo = {"rho": -np.inf, "sigma": 0.5, "n": 1.0, "frequency_hz": prob.log_f[0], "damping_ratio": prob.log_zeta[0]}
    hi = {"rho": np.inf, "sigma": 1.5, "n": 3.0, "frequency_hz": prob.log_f[1], "damping_ratio": prob.log_zeta[1]}
    theta0 = np.array([math.log(start[k]) if k in logs else start[k] for k in names])
    lower = np.array([lo[k] for k in names])
    upper = np.array([hi[k] for k in names])
    theta0 = np.clip(theta0, lower, upper)

    def rows_of(thetas: np.ndarray) -> np.ndarray:
        out = np.empty((thetas.shape[0], 5))
        for col, k in enumerate(("rho", "sigma", "n", "frequency_hz", "damping_ratio")):
            if k in names:
                v = thetas[:, names.index(k)]
                out[:, col] = np.exp(v) if k in logs else v
            else:
                out[:, col] = prob.n_fixed
        return out

    def steps(theta: np.ndarray) -> np.ndarray:
        h = POLISH_DIFF_STEP * np.maximum(1.0, np.abs(theta))
        return np.where(theta + h <= upper, h, -h)  # backwards at an upper bound

    def batch(theta: np.ndarray):
        h = steps(theta)
        thetas = np.vstack([theta, theta + np.diag(h)])
        lx, lw = prob.responses(rows_of(thetas))
        return h, lx, lw

    cache: dict = {}

    def evaluate(theta: np.ndarray):
        key = theta.tobytes()
        if key not in cache:
            cache.clear()
            h, lx, lw = batch(theta)
            kx, kw, _ = prob.project(lx, lw)
            r = prob.y[None, :] - kx[:, None] * lx - kw[:, None] * lw
            r = np.where(np.isfinite(r), r, 1e6)
            cache[key] = (h, lx, lw, kx, kw, r)
        return cache[key]

    def resid(theta):
        return evaluate(theta)[5][0]

    def jac(theta):
        h, _, _, _, _, r = evaluate(theta)
        return ((r[1:] - r[0][None, :]) / h[:, None]).T

    sol = least_squares(resid, theta0, jac=jac, bounds=(lower, upper), method="trf", xtol=1e-12, ftol=1e-12,
                        gtol=1e-12, max_nfev=200)
    h, lx, lw, kx, kw, r = evaluate(sol.x)
    row = rows_of(sol.x[None, :])[0]
    polished = DynamicFit(params=NormalizedParams(rho=row[0], sigma=row[1], n=row[2], kappa_x=kx[0], kappa_w=kw[0]),
                          mode=StageMode(row[3], row[4]), sse=float(np.sum(r[0] ** 2)), n_samples=prob.y.size)
    # the full Jacobian of the model output: θ columns with κ held at the answer, then 𝓛[x], 𝓛[w]
    model = kx[0] * lx + kw[0] * lw
    J = np.column_stack([((model[1:] - model[0][None, :]) / h[:, None]).T, lx[0], lw[0]])
    values = [row[0], row[1], row[2], row[3], row[4]]
    full = names + ["kappa_x", "kappa_w"]
    s2 = polished.sse / max(1, prob.y.size - len(full))
    rel: dict[str, float] = {}
    try:
        se = np.sqrt(np.clip(np.diag(np.linalg.inv(J.T @ J)) * s2, 0, None))
        for i, k in enumerate(full):
            if k in logs:
                rel[k] = float(se[i])  # the standard error of log v is the relative one of v
            elif k in ("kappa_x", "kappa_w"):
                rel[k] = float(se[i] / abs(kx[0] if k == "kappa_x" else kw[0]))
            else:
                rel[k] = float(se[i] / abs(values[("rho", "sigma", "n").index(k)]))
    except np.linalg.LinAlgError:
        rel = {k: math.inf for k in full}
    return polished, {k: rel[k] for k in NAMES if k in rel}


def check_excitation(prob: DynamicProblem, mode: StageMode) -> float:
    """The drive's power share within an octave of f_n; raises ``ExcitationError`` when the data
    cannot show the mode (module docstring)."""
    f = mode.frequency_hz
    rate = 1.0 / prob.dt_s
    advice = (f"record a chirp up to at least {2 * f:.4g} Hz (piezocal collect --chirp-to {2 * f:.4g}) at a rate "
              f"of at least {10 * f:.4g} Hz")
    f_lo, f_hi = math.exp(prob.log_f[0]), math.exp(prob.log_f[1])
    if f >= f_hi / 1.01:
        raise ExcitationError(f"the mode fits at f_n = {f:.4g} Hz, the upper end of what {rate:.4g} Hz data can show "
                              f"({f_lo:.4g} .. {f_hi:.4g} Hz): the data cannot show the mode, which if it exists lies "
                              f"higher; record at a rate of at least 10 x the expected f_n with a chirp up to 2 f_n "
                              f"(piezocal collect --rate R --chirp-to F)")
    if f <= 1.01 * f_lo:
        raise ExcitationError(f"the mode fits at f_n = {f:.4g} Hz, the lower end of what {rate:.4g} Hz data over "
                              f"{prob.x.size} samples can show ({f_lo:.4g} .. {f_hi:.4g} Hz): the data cannot show "
                              f"the mode; {advice}")
    share = band_power_fraction(prob.x, prob.dt_s, f / 2, 2 * f)
    if share < MIN_BAND_POWER:
        raise ExcitationError(f"the data cannot show the mode, no excitation near it: {share:.2e} of the drive's "
                              f"power lies within an octave of f_n = {f:.4g} Hz (needs >= {MIN_BAND_POWER:g}); "
                              f"{advice}")
    return share


def identify_dynamic(x_v, y_nm, dt_s: float, *, lag_s: float = 0.0, delay_s: float = 0.0,
                     n_fixed: float | None = None, particles: int = 30, iters: int = 40, seed: int = 0,
                     verbose: bool = False, polish: bool = True) -> DynamicResult:
    """Identify (ρ, σ, n, κx, κw, f_n, ζ) from a uniformly sampled record (module docstring);
    raises ``ExcitationError`` when the data cannot show the mode."""
    prob = DynamicProblem(x_v, y_nm, dt_s, lag_s, delay_s, n_fixed)
    _, best_u, hist = _pso(prob.cost, prob.dims, particles, iters, seed, verbose)
    pso_fit = prob.fit_from(prob.decode(best_u)[0])
    result = DynamicResult(pso=pso_fit, polished=pso_fit, history=[math.sqrt(c / prob.y.size) for c in hist])
    if polish:
        result.polished, result.std_errors = _polish(prob, pso_fit)
        result.weak = [k for k, v in result.std_errors.items() if v > WEAK_REL_SE]
    result.band_power = check_excitation(prob, result.polished.mode)
    result.evaluations = prob.evaluations
    return result
