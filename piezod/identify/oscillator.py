r"""Grey-box identification of a hysteretic oscillator: the Bouc–Wen benchmark's structure
(Noël & Schoukens, "Hysteretic benchmark with a dynamic nonlinearity", Workshop on Nonlinear
System Identification Benchmarks 2016; docs/benchmark.md).

.. math::

    m\,\ddot y + c\,\dot y + k_L\,y + z = u, \qquad
    \dot z = \alpha\,\dot y - b\,|\dot y|\,|z|^{\nu-1} z - d\,\dot y\,|z|^{\nu},

u: force [N], y: displacement [m], z: hysteretic force [N]; m [kg], c [N s/m], k_L [N/m],
α [N/m], b = β_bw γ_bw and d = β_bw δ_bw [m^(−ν) N^(1−ν)], ν [1] (only the products are
identifiable). In the seed's form (D = 1) the z equation is A = α, β = b, γ = d, n = ν.

**The simulator.** Free run from a force record sampled at fs: the input between samples is
given by an interpolation chosen by the caller (``upsample_periodic``: band-limited, exact for a
periodic band-limited record; ``upsample_cubic``; ``upsample_linear``), evaluated on a grid of
2·sub points per sample, and the state (y, ẏ, z) is advanced by classical RK4 at the step
h = 1/(sub·fs), which uses u at t, t + h/2 and t + h. The right-hand side has kinks (|ẏ| at a
velocity reversal, |z| at z = 0), where RK4 is locally only second order. Measured against a
DOP853 ``solve_ivp`` integration (rtol = 1e-10) of the same equations with the same
(trigonometric) input over the first second of the benchmark's training multisine (response
~6e-4 m RMS), the largest error is 3.7e-6 m at sub = 2, 5.1e-7 at 5, 1.5e-7 at 10 (the swarm's),
5.3e-8 at 20 (the default: 15 kHz, the benchmark's own integration rate) and 1.1e-8 at 40 —
two orders below the benchmark's figures (tests/unit/identify/test_oscillator.py checks it).

**The identification** (``identify_oscillator``):

1. the best linear approximation (BLA) from the record's spectrum gives the scales m̂, ĉ, k̂ and
   the output RMS ŷ, from the training data alone;
2. variable projection: with the hysteresis shape (b, d) fixed, z = α w where w solves
   ẇ = ẏ − b|ẏ|w − d ẏ|w| (ν = 1), a function of the displacement *path* alone, computed from
   the measured, band-limited displacement with the seed's exact rate-independent kernel
   (``piezod.model.kernels``, x = y, A = D = 1); the equation of motion is then *linear* in
   (m, c, k_L, α): U = (k_L − mω² + icω) Y + α W is solved by weighted least squares over the
   excited band. The swarm searches only (b ŷ, d ŷ) ∈ [−B, B]² — dimensionless, so that w
   saturates at ŷ/|b ŷ ± d ŷ| — and scores each candidate by the free-run output error of the
   projected model;
3. the polish: scipy ``least_squares`` (trust-region reflective) on all six parameters by free-run
   output error, its Jacobian from one batched, parallel simulation of the perturbed parameter
   sets; the standard errors come from that Jacobian.

A periodic record (an input that repeats P times) is in periodic steady state: its output is
averaged over the P periods (noise variance / P, the same least-squares estimate as the full
record) and the model is run over ``warmup_periods`` + 1 periods, scoring the last.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numba as nb
import numpy as np
from scipy.interpolate import CubicSpline
from scipy.optimize import least_squares

from piezod.identify.pso import OPTIONS, _pyswarms_logging
from piezod.model import kernels

NAMES = ("m", "c", "k_L", "alpha", "b", "d", "nu")
UNITS = ("kg", "N s/m", "N/m", "N/m", "1/m", "1/m", "1")
#: The benchmark's true values (b = βγ = 1e3·0.8, d = βδ = 1e3·(−1.1)), ν = 1.
TRUE_PARAMS = np.array([2.0, 10.0, 5e4, 5e4, 800.0, -1100.0, 1.0])
ESCAPE_Y = 1e3  # a free run whose |y| exceeds this many times the data's max |y| has escaped


# --- the kernel -----------------------------------------------------------------------------------


@nb.njit(cache=True, inline="always")
def _rhs(m, c, kL, alpha, b, d, nu, u, y, v, z):
    """(ẏ, v̇, ż) of the oscillator; ν = 1 avoids the powers."""
    az = abs(z)
    if nu == 1.0:
        zd = alpha * v - b * abs(v) * z - d * v * az
    elif az > 0.0:
        p = az ** (nu - 1.0)
        zd = alpha * v - b * abs(v) * p * z - d * v * p * az
    else:
        zd = alpha * v
    return v, (u - c * v - kL * y - z) / m, zd


@nb.njit(cache=True)
def simulate_into(theta, u_fine, sub, dt, y_lim, y_out, z_out):
    """Free run of one parameter set theta = [m, c, k_L, α, b, d, ν] from rest (y = ẏ = z = 0).

    u_fine [N]: the input at t_i + j·h/2, h = dt/sub, j = 0 … 2·sub, for every sample interval
    i (length ≥ 2·sub·(N − 1) + 1 for N = y_out.shape[0] outputs). dt [s]: the sample interval.
    Writes y [m] and z [N] at the samples. Returns −1, or the first sample at which |y| > y_lim
    or the state is not finite (the outputs keep the last bounded sample from there on).
    """
    m, c, kL, alpha, b, d, nu = theta[0], theta[1], theta[2], theta[3], theta[4], theta[5], theta[6]
    h = dt / sub
    h2 = 0.5 * h
    h6 = h / 6.0
    y = 0.0
    v = 0.0
    z = 0.0
    y_out[0] = 0.0
    z_out[0] = 0.0
    n_out = y_out.shape[0]
    for i in range(1, n_out):
        base = 2 * sub * (i - 1)
        for j in range(sub):
            q = base + 2 * j
            u0 = u_fine[q]
            um = u_fine[q + 1]
            u1 = u_fine[q + 2]
            k1y, k1v, k1z = _rhs(m, c, kL, alpha, b, d, nu, u0, y, v, z)
            k2y, k2v, k2z = _rhs(m, c, kL, alpha, b, d, nu, um, y + h2 * k1y, v + h2 * k1v, z + h2 * k1z)
            k3y, k3v, k3z = _rhs(m, c, kL, alpha, b, d, nu, um, y + h2 * k2y, v + h2 * k2v, z + h2 * k2z)
            k4y, k4v, k4z = _rhs(m, c, kL, alpha, b, d, nu, u1, y + h * k3y, v + h * k3v, z + h * k3z)
            y += h6 * (k1y + 2.0 * k2y + 2.0 * k3y + k4y)
            v += h6 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
            z += h6 * (k1z + 2.0 * k2z + 2.0 * k3z + k4z)
        if not (abs(y) <= y_lim and math.isfinite(v) and math.isfinite(z)):
            for k in range(i, n_out):
                y_out[k] = y_out[i - 1]
                z_out[k] = z_out[i - 1]
            return i
        y_out[i] = y
        z_out[i] = z
    return -1


@nb.njit(cache=True, parallel=True)
def simulate_batch_into(thetas, u_fine, sub, dt, y_lim, y_out, z_out, escape_out):
    """Many parameter sets thetas, shape (M, 7), over one input; parallel over M."""
    for j in nb.prange(thetas.shape[0]):
        escape_out[j] = simulate_into(thetas[j], u_fine, sub, dt, y_lim, y_out[j], z_out[j])


# --- the input between samples ----------------------------------------------------------------------


def upsample_periodic(u: np.ndarray, factor: int) -> np.ndarray:
    """Band-limited (trigonometric) interpolation of ONE period u, shape (N,), to N·factor points:
    zero-padding of its spectrum. Exact for a periodic input with no content at or above fs/2."""
    u = np.asarray(u, dtype=np.float64)
    n = u.size
    spec = np.fft.rfft(u)
    if n % 2 == 0:
        spec[-1] *= 0.5  # the Nyquist bin is shared by ±fs/2
    padded = np.zeros(n * factor // 2 + 1, dtype=complex)
    padded[: spec.size] = spec
    return np.fft.irfft(padded, n * factor) * factor


def upsample_cubic(u: np.ndarray, factor: int) -> np.ndarray:
    """Not-a-knot cubic spline through the samples, at (N − 1)·factor + 1 points."""
    u = np.asarray(u, dtype=np.float64)
    t = np.arange(u.size, dtype=np.float64)
    return CubicSpline(t, u)(np.arange((u.size - 1) * factor + 1) / factor)


def upsample_linear(u: np.ndarray, factor: int) -> np.ndarray:
    """Straight lines between the samples, at (N − 1)·factor + 1 points."""
    u = np.asarray(u, dtype=np.float64)
    return np.interp(np.arange((u.size - 1) * factor + 1) / factor, np.arange(u.size), u)


def fine_input(u: np.ndarray, sub: int, interpolation: str = "cubic", periods: int = 1) -> np.ndarray:
    """The kernel's input grid (2·sub points per sample) for a record u.

    interpolation "periodic": u is one period; the grid covers ``periods`` repetitions of it
    (len(u)·periods output samples). "cubic" / "linear": u is the whole record (periods = 1).
    """
    f = 2 * sub
    if interpolation == "periodic":
        one = upsample_periodic(u, f)
        return np.ascontiguousarray(np.concatenate([np.tile(one, periods), one[:1]]))
    if periods != 1:
        raise ValueError("periods > 1 needs interpolation='periodic'")
    if interpolation == "cubic":
        return np.ascontiguousarray(upsample_cubic(u, f))
    if interpolation == "linear":
        return np.ascontiguousarray(upsample_linear(u, f))
    raise ValueError(f"unknown interpolation {interpolation!r}")


def simulate(theta, u: np.ndarray, fs: float, interpolation: str = "cubic", sub: int = 20, periods: int = 1,
             y_lim: float = math.inf) -> tuple[np.ndarray, np.ndarray, int]:
    """Free run of one parameter set [m, c, k_L, α, b, d, ν] (ν defaults to 1 if 6 are given) on
    the force record u [N] sampled at fs [Hz]; returns (y [m], z [N], escape index or −1), of
    length len(u)·periods."""
    th = _theta7(theta)
    uf = fine_input(u, sub, interpolation, periods)
    n = np.asarray(u).size * periods
    y, z = np.empty(n), np.empty(n)
    esc = simulate_into(th, uf, sub, 1.0 / fs, y_lim, y, z)
    return y, z, int(esc)


def simulate_periodic_steady(theta, u_period: np.ndarray, fs: float, warmup_periods: int = 2, sub: int = 20):
    """The periodic steady state over one period: run warmup_periods + 1 periods of the
    band-limited periodic input, return the last period's y [m]."""
    y, _, _ = simulate(theta, u_period, fs, "periodic", sub, warmup_periods + 1)
    return y[-np.asarray(u_period).size:]


def _theta7(theta) -> np.ndarray:
    th = np.asarray(theta, dtype=np.float64).ravel()
    if th.size == 6:
        th = np.append(th, 1.0)
    if th.size != 7:
        raise ValueError(f"theta needs 6 or 7 numbers [m, c, k_L, alpha, b, d(, nu)], got {th.size}")
    return np.ascontiguousarray(th)


# --- identification ----------------------------------------------------------------------------------


def detect_periods(u: np.ndarray, min_period: int = 64) -> int:
    """How many times the record u repeats exactly (1: not periodic, or one period)."""
    u = np.asarray(u, dtype=np.float64)
    n = u.size
    tol = 1e-9 * max(1.0, float(np.max(np.abs(u)))) if n else 0.0
    for p in range(n // min_period, 1, -1):
        if n % p == 0:
            blocks = u.reshape(p, n // p)
            if np.all(np.abs(blocks - blocks[0]) <= tol):
                return p
    return 1


@dataclass(frozen=True)
class LinearApproximation:
    """The best linear approximation m s² + c s + k ≈ U/Y fitted to the excited lines (Levy's
    linearized fit, each line weighted by 1/|U/Y|, i.e. the relative error of the FRF)."""

    m: float  # kg
    c: float  # N s/m
    k: float  # N/m
    y_rms: float  # m, the output's RMS (the displacement scale ŷ)
    band_hz: tuple[float, float]  # the excited band

    @property
    def f0_hz(self) -> float:
        return math.sqrt(self.k / self.m) / (2 * math.pi)

    @property
    def zeta(self) -> float:
        return self.c / (2 * math.sqrt(self.k * self.m))


@dataclass
class OscillatorResult:
    """theta: [m, c, k_L, α, b, d, ν] (units in UNITS); rmse_m: free-run RMSE on the scored
    training data (the period average for a periodic record)."""

    theta: np.ndarray
    rmse_m: float
    pso_theta: np.ndarray
    pso_rmse_m: float
    std_errors: dict[str, float]
    bla: LinearApproximation
    bounds: dict[str, tuple[float, float]]
    periods: int
    history: list[float] = field(default_factory=list)  # the swarm's best RMSE [m] per iteration
    evaluations: int = 0
    seconds: float = 0.0
    nu_free: bool = False
    pso_seconds: float = 0.0

    def params(self) -> dict[str, float]:
        return {k: float(v) for k, v in zip(NAMES, self.theta, strict=True)}

    def rel_std_errors(self) -> dict[str, float]:
        p = self.params()
        return {k: (v / abs(p[k]) if p[k] else math.inf) for k, v in self.std_errors.items()}


class OscillatorProblem:
    """The training record, its scales and the costs. A record whose input repeats P > 1 times is
    scored as one period in periodic steady state (output averaged over the periods); otherwise
    the model runs from rest over the whole record with cubic interpolation of the input."""

    def __init__(self, t, u, y, sub: int = 20, sub_search: int = 10, warmup_periods: int = 1,
                 hysteresis_bound: float = 4.0, interpolation: str | None = None) -> None:
        t = np.asarray(t, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if not (t.shape == u.shape == y.shape and t.ndim == 1 and t.size >= 64):
            raise ValueError("t, u and y must be 1-D records of one length (>= 64 samples)")
        self.fs = 1.0 / float(np.median(np.diff(t)))
        self.periods = detect_periods(u)
        self.sub, self.sub_search = int(sub), int(sub_search)
        if self.periods > 1:
            n = u.size // self.periods
            self.u_period = u[:n].copy()
            self.target = y.reshape(self.periods, n).mean(axis=0)
            self.run_periods = warmup_periods + 1
            self.interpolation = "periodic"
        else:
            n = u.size
            self.u_period, self.target = u.copy(), y.copy()
            self.run_periods = 1
            self.interpolation = interpolation or "cubic"
        self.n = n
        self.y_lim = ESCAPE_Y * float(np.max(np.abs(y)))
        self.penalty = 1e6 * float(self.target @ self.target) + 1.0  # far above any bounded model's SSE
        self.fine = {s: fine_input(self.u_period, s, self.interpolation, self.run_periods)
                     for s in {self.sub, self.sub_search}}
        self.bla = self._bla()
        self.B = float(hysteresis_bound)
        self._prepare_projection()
        self.evaluations = 0

    # the best linear approximation and the scales
    def _bla(self) -> LinearApproximation:
        U, Y = np.fft.rfft(self.u_period), np.fft.rfft(self.target)
        mag = np.abs(U)
        self.excited = np.flatnonzero(mag > 1e-6 * mag.max())
        self.excited = self.excited[self.excited > 0]
        self.kmax = int(self.excited.max())
        w = 2 * np.pi * self.excited * self.fs / self.n
        G = Y[self.excited] / U[self.excited]
        # G·(k − mω² + icω) ≈ 1, real and imaginary parts, unknowns (k, m, c)
        A = np.vstack([np.column_stack([G.real, -w**2 * G.real, -w * G.imag]),
                       np.column_stack([G.imag, -w**2 * G.imag, w * G.real])])
        rhs = np.concatenate([np.ones_like(w), np.zeros_like(w)])
        k, m, c = np.linalg.lstsq(A, rhs, rcond=None)[0]
        f = self.excited * self.fs / self.n
        return LinearApproximation(m=float(m), c=float(c), k=float(k), y_rms=float(np.std(self.target)),
                                   band_hz=(float(f.min()), float(f.max())))

    def _prepare_projection(self) -> None:
        """The spectra the projection needs: the band-limited measured displacement (bins ≤ the
        excitation's upper edge), its path upsampled 4× for the hysteresis kernel."""
        Y = np.fft.rfft(self.target)
        Y[self.kmax + 1:] = 0.0
        self.proj_bins = np.arange(self.kmax + 1)
        self.Yb = Y[: self.kmax + 1]
        self.Ub = np.fft.rfft(self.u_period)[: self.kmax + 1]
        y_bl = np.fft.irfft(Y, self.n)
        up = 4
        one = upsample_periodic(y_bl, up)
        self.path = np.ascontiguousarray(np.concatenate([one, one, one[:1]]))  # two periods: the second is steady
        self.path_up = up
        om = 2 * np.pi * self.proj_bins * self.fs / self.n
        self.omega = om
        bla = self.bla
        self.proj_weight = 1.0 / np.abs(bla.k - bla.m * om**2 + 1j * bla.c * om)

    # the normalized search space
    def scales(self) -> np.ndarray:
        b = self.bla
        return np.array([b.m, abs(b.c), b.k, b.k, 1.0 / b.y_rms, 1.0 / b.y_rms, 1.0])

    def bounds(self) -> dict[str, tuple[float, float]]:
        """The polish's box (natural units), from the training data's scales alone: m within 4× of
        the BLA's, c from 0 to 10× the BLA's (which also holds the hysteretic damping), k_L and α
        from 0 to 4× the BLA stiffness, b and d within ±B/ŷ, ν in [0.5, 3]."""
        s = self.scales()
        return {"m": (s[0] / 4, 4 * s[0]), "c": (0.0, 10 * s[1]), "k_L": (0.0, 4 * s[2]),
                "alpha": (0.0, 4 * s[3]), "b": (-self.B * s[4], self.B * s[4]),
                "d": (-self.B * s[5], self.B * s[5]), "nu": (0.5, 3.0)}

    def hysteresis_w(self, bd: np.ndarray) -> np.ndarray:
        """w over one period for each row (b, d) [1/m] (ν = 1), shape (M, n): the seed kernel's z for
        x = the band-limited measured displacement [m], A = D = 1; NaN rows where z escaped."""
        M = bd.shape[0]
        bd = np.array(bd, dtype=np.float64)
        tie = bd[:, 0] + bd[:, 1] == 0.0  # the seed kernel's z0 = A/(β+γ) needs β+γ ≠ 0
        bd[tie, 1] += 1e-12 * (1.0 + np.abs(bd[tie, 0]))
        P = np.column_stack([np.full(M, 0.5), np.ones(M), np.ones(M), np.ones(M), bd[:, 0], bd[:, 1], np.ones(M)])
        N = self.path.size
        yo, zo = np.empty((M, N)), np.empty((M, N))
        esc = np.empty(M, dtype=np.int64)
        kernels.simulate_batch_into(np.ascontiguousarray(P), self.path, np.zeros(M), 1e-9, yo, zo, esc)
        L = self.n * self.path_up
        w = zo[:, L: 2 * L: self.path_up]
        w[esc >= 0] = np.nan
        return w

    def project(self, bd: np.ndarray) -> np.ndarray:
        """(m, c, k_L, α) by weighted linear least squares on U = (k_L − mω² + icω)Y + αW over the
        bins 0 … the band edge, for each (b, d) row; returns full theta rows (M, 7), NaN if invalid."""
        w = self.hysteresis_w(bd)
        out = np.full((bd.shape[0], 7), np.nan)
        om, wt, Y = self.omega, self.proj_weight, self.Yb
        for j in range(bd.shape[0]):
            if not np.all(np.isfinite(w[j])):
                continue
            W = np.fft.rfft(w[j])[: self.kmax + 1]
            cols = np.column_stack([-om**2 * Y, 1j * om * Y, Y, W]) * wt[:, None]
            rhs = self.Ub * wt
            A = np.vstack([cols.real, cols.imag])
            r = np.concatenate([rhs.real, rhs.imag])
            m, c, kL, alpha = np.linalg.lstsq(A, r, rcond=None)[0]
            if m > 0 and c >= 0 and kL >= 0 and alpha > 0:
                out[j] = [m, c, kL, alpha, bd[j, 0], bd[j, 1], 1.0]
        return out

    def run(self, thetas: np.ndarray, sub: int | None = None) -> np.ndarray:
        """Free runs of the rows of thetas (M, 7), the scored part, shape (M, n); NaN rows escaped."""
        sub = sub or self.sub
        thetas = np.ascontiguousarray(np.atleast_2d(thetas), dtype=np.float64)
        M = thetas.shape[0]
        N = self.n * self.run_periods
        yo, zo = np.empty((M, N)), np.empty((M, N))
        esc = np.empty(M, dtype=np.int64)
        simulate_batch_into(thetas, self.fine[sub], sub, 1.0 / self.fs, self.y_lim, yo, zo, esc)
        self.evaluations += M
        y = yo[:, N - self.n:]
        y[esc >= 0] = np.nan
        return y

    def sse(self, thetas: np.ndarray, sub: int | None = None) -> np.ndarray:
        out = np.full(thetas.shape[0], np.inf)
        ok = np.all(np.isfinite(thetas), axis=1)
        if ok.any():
            r = self.run(thetas[ok], sub) - self.target[None, :]
            s = np.einsum("ij,ij->i", r, r)
            s[~np.isfinite(s)] = np.inf
            out[ok] = s
        return out

    def decode(self, x: np.ndarray) -> np.ndarray:
        """Unit square (M, 2) → (b, d) [1/m]: b ŷ, d ŷ uniform in [−B, B]."""
        x = np.atleast_2d(x)
        return (-self.B + 2 * self.B * x) / self.bla.y_rms

    def cost(self, x: np.ndarray) -> np.ndarray:
        """The swarm's cost: the free-run SSE [m²] of the projected model (coarser steps); an invalid
        projection or an escape costs a finite penalty (pyswarms needs one finite best)."""
        s = self.sse(self.project(self.decode(x)), self.sub_search)
        return np.where(np.isfinite(s), s, self.penalty)


def _pso_minimize(cost, dims: int, particles: int, iters: int, seed: int, verbose: bool):
    np.random.seed(seed)  # noqa: NPY002 - pyswarms draws from the global generator and has no seed argument
    with _pyswarms_logging():
        import pyswarms as ps

        opt = ps.single.GlobalBestPSO(n_particles=particles, dimensions=dims, options=OPTIONS,
                                      bounds=(np.zeros(dims), np.ones(dims)), bh_strategy="reflective",
                                      velocity_clamp=(-0.25, 0.25))
    best_cost, best_pos = opt.optimize(cost, iters=iters, verbose=verbose)
    return best_cost, best_pos, list(opt.cost_history)


def identify_oscillator(t, u, y, nu: float | None = 1.0, particles: int = 16, iters: int = 25, seed: int = 0,
                        sub: int = 20, sub_search: int = 10, warmup_periods: int = 1, hysteresis_bound: float = 4.0,
                        polish: bool = True, verbose: bool = False) -> OscillatorResult:
    """Identify [m, c, k_L, α, b, d, ν] from a training record t [s], u [N], y [m].

    nu: a number fixes ν there (1: the closed-form hysteresis kernel of the projection); None
    searches with ν = 1 and frees ν in the polish (bounds [0.5, 3]).
    """
    t0 = time.perf_counter()
    prob = OscillatorProblem(t, u, y, sub, sub_search, warmup_periods, hysteresis_bound)
    if nu is not None and nu != 1.0:
        raise ValueError("the projection's hysteresis kernel needs nu = 1 (or None: free in the polish)")
    best, xbest, hist = _pso_minimize(prob.cost, 2, particles, iters, seed, verbose)
    pso_seconds = time.perf_counter() - t0
    theta0 = prob.project(prob.decode(xbest))[0]
    sse0 = float(prob.sse(theta0[None, :])[0])
    res = OscillatorResult(theta=theta0, rmse_m=math.sqrt(sse0 / prob.n), pso_theta=theta0.copy(),
                           pso_rmse_m=math.sqrt(sse0 / prob.n), std_errors={}, bla=prob.bla,
                           bounds=prob.bounds(), periods=prob.periods,
                           history=[math.sqrt(c / prob.n) for c in hist], nu_free=nu is None,
                           pso_seconds=pso_seconds)
    if polish and np.all(np.isfinite(theta0)):
        res.theta, sse, res.std_errors = _polish(prob, theta0, free_nu=nu is None)
        res.rmse_m = math.sqrt(sse / prob.n)
    res.evaluations = prob.evaluations
    res.seconds = time.perf_counter() - t0
    return res


def _polish(prob: OscillatorProblem, theta0: np.ndarray, free_nu: bool):
    """Output-error least squares on the normalized parameters θ/scale; the Jacobian by central
    differences, all perturbed sets simulated in one batched call; standard errors s²(JᵀJ)⁻¹."""
    k = 7 if free_nu else 6
    scale = prob.scales()[:k]
    bnds = prob.bounds()
    lo = np.array([bnds[n][0] for n in NAMES[:k]]) / scale
    hi = np.array([bnds[n][1] for n in NAMES[:k]]) / scale

    def full(p):
        th = np.array(theta0, dtype=np.float64)
        th[:k] = np.asarray(p) * scale
        return th

    def resid(p):
        r = prob.run(full(p)[None, :])[0] - prob.target
        return np.where(np.isfinite(r), r, 1.0)

    def jac(p):
        hstep = 1e-6 * np.maximum(1.0, np.abs(p))
        P = np.repeat(np.asarray(p)[None, :], 2 * k, axis=0)
        for i in range(k):
            P[2 * i, i] += hstep[i]
            P[2 * i + 1, i] -= hstep[i]
        ys = prob.run(np.vstack([full(q) for q in P]))
        J = (ys[0::2] - ys[1::2]) / (2 * hstep[:, None])
        return np.where(np.isfinite(J), J, 0.0).T

    p0 = np.clip(theta0[:k] / scale, lo + 1e-12, hi - 1e-12)
    sol = least_squares(resid, p0, jac=jac, bounds=(lo, hi), method="trf", x_scale="jac", xtol=1e-12, ftol=1e-12,
                        gtol=1e-12, max_nfev=100)
    theta = full(sol.x)
    sse = float(2 * sol.cost)
    dof = max(1, prob.n - k)
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * (sse / dof)
        se = np.sqrt(np.clip(np.diag(cov), 0, None)) * scale
    except np.linalg.LinAlgError:
        se = np.full(k, math.inf)
    return theta, sse, {n: float(v) for n, v in zip(NAMES[:k], se, strict=True)}
