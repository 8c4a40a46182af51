"""The dynamic identification's problem (``piezod.identify.dynamic``): the data and what is fixed, the
search ranges, a fit and the pieces of the model — the hysteresis simulated, the linear part
filtered, (κx, κw) projected — and the swarm's start (step 2)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezod.identify.linear import LinearPart, branch_matrices, filter_rows
from piezod.identify.pso import Fit, Problem, _pso, w_rows
from piezod.model.dynamic import MAX_RESIDUE, StageMode
from piezod.model.params import NormalizedParams
from piezod.model.simulate import DEFAULT_RTOL

ZETA_RANGE = (1e-3, 1.0)
F_RANGE_OF_RATE = (1.0 / 2000.0, 0.45)
MAX_DELAY_SAMPLES = 8.0  # the latency's search range: 0 … 8 samples (widened once to 16 if it ends there)
MAX_LAG_SAMPLES = 10.0  # the lag's: 0 … 10 samples
SWARM_RTOL = 1e-5  # the swarm's hysteresis tolerance (n > 1): a start only, w within 5e-5


def warmup_index(x_v: np.ndarray, quantile: float = 0.02) -> int:
    """Where the stage's unknown initial state has been forgotten: after the drive has been near one
    end of its range and then near the other (within ``quantile`` of the record's distribution of
    voltages: a class I model has forgotten its start there). The quantiles, not the extremes:
    a noise or multisine record reaches its very extremes late."""
    x = np.asarray(x_v, dtype=np.float64)
    lo, hi = np.quantile(x, [quantile, 1.0 - quantile])
    up = np.flatnonzero(x >= hi)
    down = np.flatnonzero(x <= lo)
    if not up.size or not down.size:
        return 0
    if up[0] < down[0]:
        return int(down[0])
    later = up[up > down[0]]
    return int(later[0]) if later.size else int(down[0])


@dataclass
class DynamicFit(Fit):
    """A fit (``piezod.identify.pso.Fit``: params, sse, n_samples, rmse_nm) and its linear part."""

    modes: tuple[StageMode, ...] = ()
    delay_s: float = 0.0
    lag_s: float = 0.0

    def as_dict(self) -> dict:
        return {**self.params.as_dict(), "delay_s": self.delay_s, "lag_s": self.lag_s,
                "modes": [{**m.as_dict(), "residue": m.residue} for m in self.modes]}


@dataclass
class OrderTrial:
    """One model order's best fit and its criterion."""

    order: int
    fit: DynamicFit
    bic: float


@dataclass(frozen=True)
class Ranges:
    """The search ranges: latency and lag [s], f [Hz], ζ, log ρ [log 1/V], σ, n."""

    delay_s: tuple[float, float]
    lag_s: tuple[float, float]
    f_hz: tuple[float, float]
    zeta: tuple[float, float]
    log_rho: tuple[float, float]
    sigma: tuple[float, float] = (0.5, 1.5)
    n: tuple[float, float] = (1.0, 3.0)


class DynamicProblem:
    """The data (x_v [V], y_nm [nm], shape (N,), sampled at dt_s [s]), what is fixed, and the ranges.

    The simulation starts from rest at sample 0; the cost counts from the warm-up index. delay_s,
    lag_s, n_fixed: fixed values (None: identified)."""

    def __init__(self, x_v, y_nm, dt_s: float, *, delay_s: float | None = None, lag_s: float | None = None,
                 n_fixed: float | None = None, max_delay_s: float | None = None) -> None:
        self.x = np.ascontiguousarray(x_v, dtype=np.float64)
        self.y_all = np.ascontiguousarray(y_nm, dtype=np.float64)
        self.k0 = warmup_index(self.x)
        if self.x.size - self.k0 < self.x.size // 2:
            self.k0 = 0
        self.y = self.y_all[self.k0:]
        self.dt_s = float(dt_s)
        self.delay_fixed, self.lag_fixed, self.n_fixed = delay_s, lag_s, n_fixed
        span = float(np.ptp(self.x))
        rate = 1.0 / self.dt_s
        self.ranges = Ranges(
            delay_s=(0.0, max_delay_s if max_delay_s is not None else MAX_DELAY_SAMPLES * self.dt_s),
            lag_s=(0.0, MAX_LAG_SAMPLES * self.dt_s),
            f_hz=(F_RANGE_OF_RATE[0] * rate, F_RANGE_OF_RATE[1] * rate), zeta=ZETA_RANGE,
            log_rho=(math.log(0.01 / span), math.log(1000.0 / span)))
        self.evaluations = 0

    # -- the pieces of the model --------------------------------------------------------------------
    def w_rows(self, rsn: np.ndarray, rtol: float = DEFAULT_RTOL) -> np.ndarray:
        """w(t) over the whole record for each (ρ, σ, n) row, shape (P, N) (``piezod.identify.pso.w_rows``)."""
        rsn = np.atleast_2d(rsn)
        self.evaluations += rsn.shape[0]
        return w_rows(rsn, self.x, rtol)

    def filtered(self, lin_rows: np.ndarray, order: int, inputs: np.ndarray, which: np.ndarray) -> np.ndarray:
        """Row j: inputs[which[j]] through linear part lin_rows[j] (L, τ, f_i, ζ_i, r_i), from the
        warm-up index on, shape (P, N − k0). A (part, input) pair asked twice is filtered once."""
        key = np.column_stack([np.atleast_2d(lin_rows), np.asarray(which, dtype=np.float64)])
        uniq, inv = np.unique(key, axis=0, return_inverse=True)
        inv = np.ravel(inv)
        phi, gam, phir, gamr, c, ms, rest = branch_matrices(self.dt_s, uniq[:, :-1], order)
        out = np.empty((uniq.shape[0], self.x.size))
        filter_rows(phi, gam, phir, gamr, c, ms, rest, np.ascontiguousarray(uniq[:, -1], dtype=np.int64),
                    np.ascontiguousarray(inputs), out)
        return out[inv, self.k0:]

    def project(self, lx: np.ndarray, lw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Least-squares κx, κw per row; returns (κx, κw, SSE), SSE = inf where κ ≤ 0 or not finite."""
        y = self.y
        sxx = np.einsum("ij,ij->i", lx, lx)
        sww = np.einsum("ij,ij->i", lw, lw)
        sxw = np.einsum("ij,ij->i", lx, lw)
        sxy = lx @ y
        swy = lw @ y
        det = sxx * sww - sxw**2
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            kx = (sww * sxy - sxw * swy) / det
            kw = (sxx * swy - sxw * sxy) / det
            r = y[None, :] - kx[:, None] * lx - kw[:, None] * lw
            sse = np.einsum("ij,ij->i", r, r)
        sse[~np.isfinite(sse) | (kx <= 0) | (kw <= 0)] = np.inf
        return kx, kw, sse

    # -- step 2: the hysteresis from the record seen slowly -------------------------------------
    def swarm_hysteresis(self, part: LinearPart, particles: int, iters: int, seed: int, verbose: bool):
        """Step 2: PSO over (ρ, σ, n) on the record seen slowly — the drive and the reading, the
        reading shifted back by the part's whole-sample latency, each averaged twice over D samples
        (a triangular window, zero phase: it keeps a step monotone, so the hysteresis of the slow
        path has no loops the record has not) and taken every D samples, D such that what is left
        lies below a quarter of the lowest mode. There the linear part is its static gain, 1, and
        the static model y = κx·x + κw·w (``piezod.identify.pso.Problem``) holds: the swarm costs
        1/D of the record. The fast part's minor loops are missing, so this is a start only (the
        polish fits the whole record). Returns ((ρ, σ, n), the swarm's history of RMSE [nm])."""
        D = slow_factor(self.dt_s, float(np.min(part.freqs_hz)), self.x.size)
        shift = int(round((part.delay_s + part.lag_s) / self.dt_s))
        x, y = self.x[:self.x.size - shift], self.y_all[shift:]
        if D > 1:
            x, y = _slow(x, D), _slow(y, D)
        static = Problem(x, y, self.n_fixed)
        static.log_rho, static.sigma, static.n = self.ranges.log_rho, self.ranges.sigma, self.ranges.n
        static.rtol = SWARM_RTOL

        def cost(u):
            sse = static.cost(u)
            return np.where(np.isfinite(sse), sse, penalty)  # pyswarms needs one finite best

        penalty = 1e6 * float(static.y @ static.y) + 1.0
        _, best_u, hist = _pso(cost, static.dims, particles, iters, seed, verbose)
        self.evaluations += static.evaluations
        return static.decode(best_u)[0], [math.sqrt(c / static.y.size) for c in hist]

    def fit_of(self, rsn: np.ndarray, part: LinearPart) -> DynamicFit:
        """The fit of (ρ, σ, n) and ``part`` with (κx, κw) projected."""
        order = part.order
        w = self.w_rows(rsn[None, :])
        row = lin_row(part)[None, :]
        inputs = np.vstack([self.x, w[0]])
        out = self.filtered(np.repeat(row, 2, axis=0), order, inputs, np.array([0, 1]))
        kx, kw, sse = self.project(out[:1], out[1:])
        return make_fit(rsn, float(kx[0]), float(kw[0]), part, float(sse[0]), self.y.size)


def slow_factor(dt_s: float, lowest_mode_hz: float, n: int) -> int:
    """D for the swarm's slow record: the band kept, 0.4/(D·T), at most a quarter of the lowest mode,
    and at least 2000 samples left (``swarm_hysteresis``)."""
    D = int(math.ceil(0.4 / (dt_s * 0.25 * lowest_mode_hz)))
    return max(1, min(D, n // 2000))


def _slow(v: np.ndarray, D: int) -> np.ndarray:
    """v averaged twice over D samples (centred, zero phase), every D-th sample kept."""
    k = np.ones(D) / D
    tri = np.convolve(k, k)
    pad = tri.size // 2
    padded = np.concatenate([np.full(pad, v[0]), v, np.full(pad, v[-1])])
    return np.convolve(padded, tri, mode="valid")[::D]


def lin_row(part: LinearPart) -> np.ndarray:
    """(L, τ, f_1, ζ_1, …, f_M, ζ_M, r_1, …, r_M) of a linear part."""
    fz = np.column_stack([part.freqs_hz, part.zetas]).ravel()
    return np.concatenate([[part.delay_s, part.lag_s], fz, part.residues])


def make_fit(rsn, kx: float, kw: float, part: LinearPart, sse: float, n: int) -> DynamicFit:
    """The fit of these numbers; a residue outside ±MAX_RESIDUE (or 0) is clipped into the domain and
    the fit marked invalid (SSE inf): a start of the frequency response's fit can be that wild."""
    r = np.clip(np.asarray(part.residues, dtype=np.float64), -MAX_RESIDUE, MAX_RESIDUE)
    r = np.where(r == 0.0, 1e-9, r)
    if not np.array_equal(r, part.residues):
        sse = math.inf
        part = LinearPart(delay_s=part.delay_s, lag_s=part.lag_s, freqs_hz=part.freqs_hz, zetas=part.zetas,
                          residues=r)
    modes = tuple(StageMode(float(f), float(z), float(r))
                  for f, z, r in zip(part.freqs_hz, part.zetas, part.residues, strict=True))
    if not (kx > 0 and kw > 0 and math.isfinite(kx) and math.isfinite(kw)):  # no hysteresis this shape explains
        kx, kw, sse = (kx if kx > 0 and math.isfinite(kx) else 1e-9), (kw if kw > 0 and math.isfinite(kw) else 1e-9), \
            math.inf
    q = NormalizedParams(rho=float(rsn[0]), sigma=float(rsn[1]), n=float(rsn[2]), kappa_x=kx, kappa_w=kw)
    return DynamicFit(params=q, sse=sse, n_samples=n, modes=modes, delay_s=float(part.delay_s),
                      lag_s=float(part.lag_s))


def part_of(fit: DynamicFit) -> LinearPart:
    return LinearPart(delay_s=fit.delay_s, lag_s=fit.lag_s,
                      freqs_hz=np.array([m.frequency_hz for m in fit.modes]),
                      zetas=np.array([m.damping_ratio for m in fit.modes]),
                      residues=np.array([m.residue for m in fit.modes]))
