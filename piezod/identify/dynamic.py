r"""Identification of the dynamic stage model from any uniformly sampled record (``--model dynamic``):
the hysteresis, the sensor's latency, a first-order lag and 1 to 4 mechanical modes, all from the data.

The model (``piezod.model.dynamic``): y_k = κx·𝓛[x]_k + κw·𝓛[w]_k, where w is the normalized
Bouc–Wen state of the drive x [V] (ρ, σ, n) and 𝓛 the exact zero-order-hold response of

.. math::

    G(s) = \frac{e^{-sL}}{1 + s\tau} \sum_{i=1}^{M} \frac{r_i \omega_i^2}{s^2 + 2\zeta_i\omega_i s + \omega_i^2},
    \qquad \sum_i r_i = 1 .

**Variable projection.** For every (ρ, σ, n, L, τ, f_i, ζ_i, r_i) the output is linear in
(κx, κw): they are solved exactly by least squares and never searched.

**The steps** (docs/identify.md#dynamic-identification):

1. *The linear part from the frequency response* (``piezod.identify.linear``): the record's H(f)
   and a modal fit of 1, 2, … modes to it, each whole-sample latency a start (the coarse search
   over the delay). Latency and lag are searched unless fixed (``delay_s``/``lag_s``).
2. *The hysteresis with that linear part held*: PSO (pyswarms, as ``piezod.identify.pso``) over
   (ρ, σ, n) in the unit cube, the swarm's hysteresis in one batched compiled call and its
   responses in another.
3. *The polish, everything together*: scipy ``least_squares`` over θ = (log ρ, σ, n, L/T, τ/T,
   log f_i, log ζ_i, r_1 … r_{M−1}) — the latency continuous now — with (κx, κw) projected out
   inside every residual, the forward-difference Jacobian simulated in one batched parallel call
   (a column of the linear part re-filters, only the hysteresis' three re-simulate).
4. *The order*: M = 1, 2, … is fitted (steps 1–3) until Schwarz's criterion
   BIC = N ln(SSE/N) + p ln N (p = 7 + 3M − 1 numbers) stops falling; the lowest is kept
   (Schwarz, "Estimating the dimension of a model", Ann. Stat. 6(2), 1978). A spurious mode fits
   only noise: it lowers SSE by about p_extra·σ², far less than the ln N per number it costs.
5. *Several starts*: the chosen order is fitted again from ``starts`` − 1 more swarm seeds; the
   best is kept and the spread of every number across the starts that reach its SSE within 1 %
   is reported (``spread``): a result that depends on the seed shows there.
6. *Bounds*: a number that ends at a bound of its search range (not at a limit of its domain —
   n = 1, σ = ½, L = 0, τ = 0 are physical) is named (``at_bound``) and the polish restarts with
   that range widened, once; a latency still at its bound is refused (``DelayRangeError``).

**Can the data show each mode?** A mode is only identified by data that excites it; after the
fit, each identified mode is checked: the share of the drive's power within an octave of f_i,
[f_i/2, 2 f_i], below ``MIN_BAND_POWER`` (1e-4), or f_i within 1 % of the edge of its search
range, is refused (``ExcitationError``, exit 2) with the excitation that would show it.

**The noise floor** the fit is judged against (``noise_floor``): a fast excitation is not slow,
so the second difference of the record is no longer noise. Two estimates, the smaller kept: the
second difference over the quietest quarter of 512-sample blocks, and the median level of the
residual's spectrum (Welch, 256-line segments: hundreds of averages) — white sensor noise is flat
across the band, what the model cannot explain is concentrated where the excitation and the
modes are, and a median over the band is blind to it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import welch

from piezod.errors import PiezodError
from piezod.identify.linear import FrfFitter, LinearPart, branch_matrices, filter_rows, frequency_response
from piezod.identify.pso import WEAK_REL_SE, Fit, Problem, _pso, noise_floor_nm, w_rows
from piezod.model.dynamic import MAX_MODES, MAX_RESIDUE, StageMode
from piezod.model.params import NormalizedParams
from piezod.model.simulate import DEFAULT_RTOL

MIN_BAND_POWER = 1e-4
MIN_PEAK = 0.02  # a mode's resonance |r|/(2ζ) of at least 2 % of the static gain
ZETA_RANGE = (1e-3, 1.0)
F_RANGE_OF_RATE = (1.0 / 2000.0, 0.45)
MAX_DELAY_SAMPLES = 8.0  # the latency's search range: 0 … 8 samples (widened once to 16 if it ends there)
MAX_LAG_SAMPLES = 10.0  # the lag's: 0 … 10 samples
POLISH_DIFF_STEP = 1e-5  # the polish's forward-difference step in θ (the linear part's numbers)
HYSTERESIS_DIFF_STEP = 1e-3  # … in (log ρ, σ, n): 1000x the polish's hysteresis tolerance
SWARM_RTOL = 1e-5  # the swarm's hysteresis tolerance (n > 1): a start only, w within 5e-5
POLISH_FTOL = 1e-7  # a step that lowers the SSE by less than 1e-7 of it ends the polish (far below Δχ² = 1)
POLISH_RTOL = 1e-6  # the polish's hysteresis tolerance (n > 1): w within 5e-6, 1e-4 nm on a 300 nm loop
DEFAULT_STARTS = 3
START_NFEV = 15  # the polish of a further start: enough to tell whether it reaches the best's SSE
SPREAD_SSE = 1.01  # the starts whose SSE lies within 1 % of the best are the spread's
NOISE_BLOCK = 512
MIN_SAMPLES = 2000
NAMES = ("rho", "sigma", "n", "kappa_x", "kappa_w", "delay_s", "lag_s")


class ExcitationError(PiezodError, ValueError):
    """The data cannot show a mode; the message says why and what excitation would."""


class DelayRangeError(PiezodError, ValueError):
    """The latency lies beyond the search range; the message says how to widen or fix it."""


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
    steps = np.diff(t)
    dev = float(np.max(np.abs(steps - dt)))
    if not (dt > 0 and dev <= 1e-3 * dt):
        i = int(np.argmax(np.abs(steps - dt)))
        raise ValueError(f"{where}: the time column is not uniformly sampled (period {dt:.6g} s; the step after "
                         f"sample {i}, t = {t[i]:.9g} s, is {steps[i]:.6g} s): the dynamic model needs one sample "
                         f"period — resample the record uniformly, or identify with --model static")
    return float(dt)


def quiet_noise_floor_nm(y_nm: np.ndarray) -> float:
    """``noise_floor_nm`` (the second difference) over blocks of 512 samples, the quietest quarter's
    (25th percentile) taken: a record fast in places is slow in others."""
    y = np.asarray(y_nm, dtype=np.float64)
    if y.size < 4 * NOISE_BLOCK:
        return noise_floor_nm(y)
    blocks = [noise_floor_nm(y[i:i + NOISE_BLOCK]) for i in range(0, y.size - NOISE_BLOCK + 1, NOISE_BLOCK)]
    return float(np.percentile(blocks, 25))


def spectral_noise_floor_nm(resid_nm: np.ndarray, dt_s: float) -> float:
    """White noise of σ has the one-sided density 2σ²T: σ̂ = √(median(P)/(2T)) of the residual's
    Welch spectrum (256-sample segments; the median of hundreds of averages is its mean)."""
    r = np.asarray(resid_nm, dtype=np.float64)
    if r.size < 1024:
        return math.inf
    f, p = welch(r, 1.0 / dt_s, nperseg=256)
    return float(math.sqrt(np.median(p[1:]) / (2.0 * dt_s)))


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


@dataclass
class DynamicResult:
    pso: DynamicFit
    polished: DynamicFit
    history: list[float]
    std_errors: dict[str, float] = field(default_factory=dict)
    weak: list[str] = field(default_factory=list)
    evaluations: int = 0
    band_power: list[float] = field(default_factory=list)
    orders: list[OrderTrial] = field(default_factory=list)
    starts: list[DynamicFit] = field(default_factory=list)
    spread: dict[str, float] = field(default_factory=dict)
    at_bound: list[str] = field(default_factory=list)
    noise_floor_nm: float = math.nan
    noise_estimates_nm: dict[str, float] = field(default_factory=dict)
    lag_dropped: bool = False  # the lag was insignificant (Schwarz's criterion) and is 0
    residual_nm: np.ndarray | None = None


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


# -- step 3: the polish -------------------------------------------------------------------------------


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
        part = LinearPart(delay_s=d["delay"] * T if "delay" in d else p.delay_fixed,
                          lag_s=d["lag"] * T if "lag" in d else p.lag_fixed,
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


def bic(fit: DynamicFit, prob: DynamicProblem) -> float:
    """Schwarz's criterion N ln(SSE/N) + p ln N (module docstring, step 4)."""
    n = fit.n_samples
    p = 2 + (3 if prob.n_fixed is None else 2) + (prob.delay_fixed is None) + (prob.lag_fixed is None) + \
        3 * len(fit.modes) - 1
    return n * math.log(max(fit.sse, 1e-300) / n) + p * math.log(n)


def at_bounds(prob: DynamicProblem, fit: DynamicFit, ranges: Ranges) -> list[str]:
    """The numbers of ``fit`` within 0.1 % of a search bound that is not a limit of their domain."""
    out = []

    def near(v, lo_hi, log=False):
        a, b = (math.log(lo_hi[0]), math.log(lo_hi[1])) if log else lo_hi
        x = math.log(v) if log else v
        return abs(x - b) <= 1e-3 * (b - a), abs(x - a) <= 1e-3 * (b - a)

    q = fit.params
    if near(math.log(q.rho), ranges.log_rho)[0] or near(math.log(q.rho), ranges.log_rho)[1]:
        out.append("rho")
    if near(q.sigma, ranges.sigma)[0]:
        out.append("sigma")
    if prob.n_fixed is None and near(q.n, ranges.n)[0]:
        out.append("n")
    if prob.delay_fixed is None and near(fit.delay_s, ranges.delay_s)[0]:
        out.append("delay_s")
    if prob.lag_fixed is None and near(fit.lag_s, ranges.lag_s)[0]:
        out.append("lag_s")
    for i, m in enumerate(fit.modes):
        if near(m.damping_ratio, ranges.zeta, log=True)[0]:
            out.append(f"modes[{i}].damping_ratio")
    return out


def widened(ranges: Ranges, names: list[str]) -> Ranges:
    """The ranges with each bound ``names`` reached widened (ρ 10×, n to 5, σ to 3, latency and lag 2×)."""
    import dataclasses

    kw: dict = {}
    if "rho" in names:
        kw["log_rho"] = (ranges.log_rho[0] - math.log(10), ranges.log_rho[1] + math.log(10))
    if "n" in names:
        kw["n"] = (ranges.n[0], 5.0)
    if "sigma" in names:
        kw["sigma"] = (ranges.sigma[0], 3.0)
    if "delay_s" in names:
        kw["delay_s"] = (0.0, 2 * ranges.delay_s[1])
    if "lag_s" in names:
        kw["lag_s"] = (0.0, 2 * ranges.lag_s[1])
    return dataclasses.replace(ranges, **kw)


def check_excitation(prob: DynamicProblem, fit: DynamicFit) -> list[float]:
    """Each mode's drive power share within an octave; raises ``ExcitationError`` when the data
    cannot show one of them (module docstring)."""
    rate = 1.0 / prob.dt_s
    f_lo, f_hi = prob.ranges.f_hz
    shares = []
    for i, m in enumerate(fit.modes):
        f = m.frequency_hz
        which = "the mode" if len(fit.modes) == 1 else f"mode {i + 1} of {len(fit.modes)}"
        advice = (f"record an excitation that reaches it — a chirp, multisine or noise up to at least {2 * f:.4g} Hz "
                  f"(piezocal collect --chirp-to {2 * f:.4g}) at a rate of at least {10 * f:.4g} Hz")
        if f >= f_hi / 1.01:
            raise ExcitationError(f"{which} fits at f_n = {f:.4g} Hz, the upper end of what {rate:.4g} Hz data can "
                                  f"show ({f_lo:.4g} .. {f_hi:.4g} Hz): the data cannot show the mode, which if it "
                                  f"exists lies higher; record at a rate of at least 10 x the expected f_n with a "
                                  f"chirp up to 2 f_n (piezocal collect --rate R --chirp-to F)")
        if f <= 1.01 * f_lo:
            raise ExcitationError(f"{which} fits at f_n = {f:.4g} Hz, the lower end of what {rate:.4g} Hz data over "
                                  f"{prob.x.size} samples can show ({f_lo:.4g} .. {f_hi:.4g} Hz): the data cannot show "
                                  f"the mode; {advice}")
        share = band_power_fraction(prob.x, prob.dt_s, f / 2, 2 * f)
        if share < MIN_BAND_POWER:
            raise ExcitationError(f"the data cannot show {which}, no excitation near it: {share:.2e} of the drive's "
                                  f"power lies within an octave of f_n = {f:.4g} Hz (needs >= {MIN_BAND_POWER:g}); "
                                  f"{advice}")
        shares.append(share)
    return shares


def _excited(prob: DynamicProblem, fit: DynamicFit) -> bool:
    """Is every mode of ``fit`` a mode the data shows? Excited (``check_excitation``), resonant
    (ζ < 1/√2: a heavier damping has no resonance and is a lag, not a mode), of a resonance peak
    |r_i|/(2ζ_i) of at least ``MIN_PEAK`` of the static gain (a smaller one moves nothing a sensor
    sees: it fits what the rest of the model leaves), and distinct: two modes closer than the sum
    of their half-power bandwidths (ζ_i f_i + ζ_j f_j) are one mode split to fit something else."""
    try:
        check_excitation(prob, fit)
    except ExcitationError:
        return False
    ms = fit.modes
    for m in ms:
        if not (m.damping_ratio < 1 / math.sqrt(2) and abs(m.residue) / (2 * m.damping_ratio) >= MIN_PEAK):
            return False
    for i in range(len(ms)):
        for j in range(i + 1, len(ms)):
            a, b = ms[i], ms[j]
            width = a.damping_ratio * a.frequency_hz + b.damping_ratio * b.frequency_hz
            if abs(a.frequency_hz - b.frequency_hz) < width:
                return False
    return True


def _spread(fits: list[DynamicFit]) -> dict[str, float]:
    """The largest relative difference of each number across ``fits`` (latency and lag: absolute [s])."""
    if len(fits) < 2:
        return {}
    out: dict[str, float] = {}
    ref = fits[0]
    keys = ("rho", "sigma", "n", "kappa_x", "kappa_w")
    for k in keys:
        vals = np.array([getattr(f.params, k) for f in fits])
        out[k] = float(np.ptp(vals) / abs(getattr(ref.params, k)))
    out["delay_s"] = float(np.ptp([f.delay_s for f in fits]))
    out["lag_s"] = float(np.ptp([f.lag_s for f in fits]))
    for i in range(len(ref.modes)):
        for k in ("frequency_hz", "damping_ratio"):
            vals = np.array([getattr(f.modes[i], k) for f in fits])
            out[f"modes[{i}].{k}"] = float(np.ptp(vals) / abs(getattr(ref.modes[i], k)))
    return out


def identify_dynamic(x_v, y_nm, dt_s: float, *, lag_s: float | None = None, delay_s: float | None = None,
                     modes: int | None = None, n_fixed: float | None = None, particles: int = 16, iters: int = 20,
                     seed: int = 0, starts: int = DEFAULT_STARTS, max_delay_s: float | None = None,
                     verbose: bool = False, polish_fit: bool = True,
                     delay_hint_s: float | None = None) -> DynamicResult:
    """Identify the hysteresis, latency, lag and modes from a uniformly sampled record (module
    docstring). lag_s, delay_s: fix them (None: identified); modes: fix the number of modes (None:
    chosen by BIC, 1 … MAX_MODES); delay_hint_s: a latency [s] to start from as well (a collect
    file's). Raises ``ExcitationError`` when the data cannot show a mode,
    ``DelayRangeError`` when the latency lies beyond the search range, ValueError on unusable data."""
    prob = DynamicProblem(x_v, y_nm, dt_s, delay_s=delay_s, lag_s=lag_s, n_fixed=n_fixed, max_delay_s=max_delay_s)
    if prob.x.size < MIN_SAMPLES:
        raise ValueError(f"{prob.x.size} samples: too short for the dynamic model, whose modes need a frequency "
                         f"response (at least {MIN_SAMPLES} samples; record longer, e.g. piezocal collect --chirp-s)")
    R = prob.ranges
    frf = frequency_response(prob.x, prob.y_all, prob.dt_s)
    fitter = FrfFitter(frf, delay_range_s=R.delay_s, lag_range_s=R.lag_s, f_range_hz=R.f_hz, zeta_range=R.zeta,
                       delay_s=delay_s, lag_s=lag_s, delay_hint_s=delay_hint_s)
    orders = [modes] if modes is not None else list(range(1, MAX_MODES + 1))
    # steps 1-2: the swarm's hysteresis under the frequency response's linear part, from each seed
    try:
        part = fitter.fit(orders[0]).part
    except ValueError as exc:
        raise ExcitationError(f"the data cannot show the mode: {exc}; the record must excite the stage's dynamics "
                              f"— record a chirp, multisine or noise that reaches its modes (piezocal collect "
                              f"--chirp-to F at a rate of at least 10 F)") from None
    swarms = [prob.swarm_hysteresis(part, particles, iters, seed + k, verbose and k == 0)
              for k in range(max(1, starts))]
    pso_fits = [prob.fit_of(rsn_k, part) for rsn_k, _ in swarms]
    first = int(np.argmin([f.sse for f in pso_fits]))
    pso_fit, history = pso_fits[first], swarms[first][1]
    if not polish_fit:
        result = DynamicResult(pso=pso_fit, polished=pso_fit, history=history,
                               orders=[OrderTrial(orders[0], pso_fit, bic(pso_fit, prob))])
        return _finish(prob, result, pso_fit)
    # step 4: the order, tried one mode more at a time with the hysteresis held (only the linear part
    # polished) while the criterion falls and every mode is admissible; the winner polished whole
    # (step 3) and its neighbours tried again against it with the polished hysteresis
    held = np.array([pso_fit.params.rho, pso_fit.params.sigma, pso_fit.params.n])
    trials = _more_orders(prob, fitter, orders, held, R, [])
    best = min(trials, key=lambda t: t.bic)
    kept = polish(prob, best.fit, R)
    polished_orders = {best.order}
    while True:
        q = kept[0].params
        held = np.array([q.rho, q.sigma, q.n])
        M = len(kept[0].modes)
        trials = [t for t in trials if t.order != M] + [OrderTrial(M, kept[0], bic(kept[0], prob))]
        rivals = _neighbours(prob, fitter, orders, M, held, R)
        trials += rivals
        better = [t for t in rivals if t.bic < bic(kept[0], prob) and t.order not in polished_orders]
        if not better:
            break
        challenger = min(better, key=lambda t: t.bic)
        polished_orders.add(challenger.order)
        again = polish(prob, challenger.fit, R)
        if bic(again[0], prob) >= bic(kept[0], prob):
            break
        kept = again
    trials = sorted({t.order: t for t in trials}.values(), key=lambda t: t.order)
    result = DynamicResult(pso=pso_fit, polished=kept[0], history=history, orders=trials)
    fits: list[tuple[DynamicFit, dict]] = [kept]
    # step 5: the other seeds' hysteresis under the chosen linear part, each polished
    held_part = part_of(kept[0])
    for k, (rsn_k, _) in enumerate(swarms):
        if k != first:
            fits.append(polish(prob, prob.fit_of(rsn_k, held_part), R, max_nfev=START_NFEV))
    fits.sort(key=lambda fr: fr[0].sse)
    result.starts = [f for f, _ in fits]
    result.spread = _spread([f for f in result.starts if f.sse <= SPREAD_SSE * fits[0][0].sse])
    final, result.std_errors = fits[0]
    # step 6: a number at a bound of its search range: widen the range and polish again
    reached = at_bounds(prob, final, R)
    result.at_bound = list(reached)
    if reached:
        R2 = widened(R, reached)
        again, rel2 = polish(prob, final, R2)
        if again.sse <= final.sse:
            final, result.std_errors = again, rel2
        if "delay_s" in reached:
            # the coarse search again over the widened range: each whole-sample latency a start
            wide = FrfFitter(frf, delay_range_s=R2.delay_s, lag_range_s=R2.lag_s, f_range_hz=R2.f_hz,
                             zeta_range=R2.zeta, delay_s=delay_s, lag_s=lag_s).fit(len(final.modes)).part
            q = final.params
            again, rel2 = polish(prob, prob.fit_of(np.array([q.rho, q.sigma, q.n]), wide), R2)
            if again.sse < final.sse:
                final, result.std_errors = again, rel2
            if wide.delay_s >= R2.delay_s[1] - 0.5 * prob.dt_s:  # the coarse search ends at its bound too
                raise DelayRangeError(
                    f"the latency fits at {wide.delay_s:.6g} s ({wide.delay_s / prob.dt_s:.3g} samples) in the "
                    f"frequency "
                    f"response, the end of its search range 0 .. {R2.delay_s[1]:.6g} s even widened: the stage's "
                    f"latency lies beyond it; give a larger --max-delay-s, or --delay-s if it is known")
        still = at_bounds(prob, final, R2)
        result.at_bound = sorted(set(reached) | set(still))
        if "delay_s" in still:
            raise DelayRangeError(
                f"the latency fits at {final.delay_s:.6g} s ({final.delay_s / prob.dt_s:.3g} samples), the end of "
                f"its search range 0 .. {R2.delay_s[1]:.6g} s even widened: the stage's latency lies beyond it; "
                f"give a larger --max-delay-s, or --delay-s if it is known")
    if lag_s is None and final.lag_s > 0:
        final, rel_nolag = _without_lag(prob, final, R)
        if rel_nolag is not None:
            result.std_errors = rel_nolag
            result.lag_dropped = True
    result.weak = [k for k, v in result.std_errors.items() if not k.endswith("_s") and v > WEAK_REL_SE]
    return _finish(prob, result, final)


def _without_lag(prob: DynamicProblem, fit: DynamicFit, R: Ranges) -> tuple[DynamicFit, dict | None]:
    """Is the lag needed? At a few µs a lag and a latency look alike (e^{−sτ} ≈ 1/(1 + sτ) far below
    1/τ): the fit with τ = 0 (one number fewer) is kept when Schwarz's criterion prefers it, so that
    an insignificant lag does not take its share of the latency. Returns (fit, its standard errors)
    or (the fit as given, None)."""
    import copy

    held = copy.copy(prob)
    held.lag_fixed = 0.0
    start = DynamicFit(params=fit.params, sse=fit.sse, n_samples=fit.n_samples, modes=fit.modes,
                       delay_s=fit.delay_s + fit.lag_s, lag_s=0.0)
    nolag = polish(held, start, R, hysteresis=False)[0]
    if bic(nolag, held) < bic(fit, prob):
        return polish(held, nolag, R, max_nfev=10)
    return fit, None


def _held_trial(prob: DynamicProblem, fitter: FrfFitter, M: int, rsn: np.ndarray, R: Ranges) -> OrderTrial | None:
    """Order M from the frequency response's fit, the hysteresis held at rsn (only the linear part
    polished), its criterion inf if a mode is not admissible; None when the response cannot hold M."""
    try:
        part = fitter.fit(M).part
    except ValueError:
        return None
    fit = polish(prob, prob.fit_of(rsn, part), R, hysteresis=False)[0]
    return OrderTrial(M, fit, bic(fit, prob) if _excited(prob, fit) else math.inf)


def _more_orders(prob: DynamicProblem, fitter: FrfFitter, orders: list[int], rsn: np.ndarray, R: Ranges,
                 trials: list[OrderTrial]) -> list[OrderTrial]:
    """Step 4: each order in turn (``_held_trial``) until the criterion stops falling."""
    trials = list(trials)
    for M in orders:
        trial = _held_trial(prob, fitter, M, rsn, R)
        if trial is None:
            break
        trials.append(trial)
        if len(trials) > 1 and trials[-1].bic >= min(t.bic for t in trials[:-1]):
            break
    return trials


def _neighbours(prob: DynamicProblem, fitter: FrfFitter, orders: list[int], M: int, rsn: np.ndarray, R: Ranges,
                ) -> list[OrderTrial]:
    """Orders M − 1 and M + 1 (those allowed), the hysteresis held (``_held_trial``)."""
    trials = (_held_trial(prob, fitter, K, rsn, R) for K in (M - 1, M + 1) if K in orders)
    return [t for t in trials if t is not None]


def _finish(prob: DynamicProblem, result: DynamicResult, final: DynamicFit) -> DynamicResult:
    """The checks and figures of the final fit: each mode's excitation, the residual, the noise floor."""
    result.polished = final
    result.band_power = check_excitation(prob, final)
    resid = prob.y - _model_of(prob, final)
    result.residual_nm = resid
    est = {"second_difference": quiet_noise_floor_nm(prob.y_all),
           "residual_spectrum": spectral_noise_floor_nm(resid, prob.dt_s)}
    result.noise_estimates_nm = est
    result.noise_floor_nm = min(est.values())
    result.evaluations = prob.evaluations
    return result


def _model_of(prob: DynamicProblem, fit: DynamicFit) -> np.ndarray:
    """The fit's reading from the warm-up index on [nm]."""
    q = fit.params
    w = prob.w_rows(np.array([[q.rho, q.sigma, q.n]]))
    row = lin_row(part_of(fit))[None, :]
    out = prob.filtered(np.repeat(row, 2, axis=0), len(fit.modes), np.vstack([prob.x, w[0]]), np.array([0, 1]))
    return q.kappa_x * out[0] + q.kappa_w * out[1]
