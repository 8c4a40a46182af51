r"""The linear part of a stage from its record: the frequency response, a modal fit to it, and the
exact zero-order-hold filters the time-domain fit runs (``piezod.identify.dynamic``).

The linear part (``piezod.model.dynamic``) is

.. math::

    G(s) = \frac{e^{-sL}}{1 + s\tau} \sum_{i=1}^{M} \frac{r_i \omega_i^2}{s^2 + 2\zeta_i\omega_i s + \omega_i^2},
    \qquad \sum_i r_i = 1 .

**The frequency response** of the record, H(f) = P_xy/P_xx (Welch's averaged cross- and
auto-spectra, Hann windows of ``nperseg`` samples, half overlapping; the H1 estimator), with the
coherence γ² = |P_xy|²/(P_xx P_yy). Between the drive and the reading lies the hysteresis, which is
not linear: H is the best linear approximation of the stage around the record's path — at the
fast, small part of the excitation the hysteresis acts as a gain, so the modes, the lag and the
latency show in H as they are. The drive is held over (t_k − T, t_k] before reading k, so the
sampled response is G(jω)·(e^{jωT} − 1)/(jωT) (the hold, half a sample early), aliasing aside.

**The modal fit** (``FrfFitter``): given (L, τ, f_i, ζ_i), H is linear in the gains c_i = K r_i
(K: the hysteresis's effective gain), solved by least squares (variable projection); scipy
``least_squares`` moves the 2M + 2 nonlinear numbers from several starts and the best is kept: for
one mode, each whole-sample latency 0 … L_max (the coarse search) with the most prominent peaks
of |H|; for M + 1 modes, the fit of M plus a mode where it errs most, and the M + 1 most
prominent peaks afresh (around M's latency, ±1 sample). The error of each frequency
line is relative (a mode's peak and its anti-resonance weigh alike) and weighted by γ²/(1 − γ²),
the inverse variance of H's estimate (Bendat & Piersol, *Random Data*, 4th ed., 2010, §9.2).
This is a start for the time-domain fit, which alone decides.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np
from scipy.linalg import expm
from scipy.optimize import least_squares
from scipy.signal import csd, find_peaks, welch

COHERENCE_MIN = 0.3  # lines below this coherence carry no weight in the modal fit
WEIGHT_MAX = 100.0  # γ²/(1 − γ²) capped: a line of coherence 0.99 counts as much as a perfect one


@dataclass(frozen=True)
class FrequencyResponse:
    """f_hz (K,), h (K,) complex [nm/V], coherence (K,), px (K,) the drive's power spectrum [V²/Hz];
    dt_s the sample period [s]."""

    f_hz: np.ndarray
    h: np.ndarray
    coherence: np.ndarray
    px: np.ndarray
    dt_s: float

    @property
    def weights(self) -> np.ndarray:
        g = np.clip(self.coherence, 0.0, 1.0)
        w = np.where(g >= COHERENCE_MIN, g / np.maximum(1.0 - g, 1.0 / WEIGHT_MAX), 0.0)
        w[self.f_hz <= 0] = 0.0
        return w


def frequency_response(x_v: np.ndarray, y_nm: np.ndarray, dt_s: float) -> FrequencyResponse:
    """H(f) of the record (module docstring), lines up to 0.45/dt_s. nperseg: a power of two near
    N/4 (at least 4 averages, half overlapping: 7), at most 2¹⁶."""
    x = np.asarray(x_v, dtype=np.float64)
    y = np.asarray(y_nm, dtype=np.float64)
    n = x.size
    nperseg = int(min(2 ** 16, 2 ** max(6, int(math.floor(math.log2(max(64, n // 4)))))))
    fs = 1.0 / dt_s
    f, pxx = welch(x, fs, nperseg=nperseg)
    _, pyy = welch(y, fs, nperseg=nperseg)
    _, pxy = csd(x, y, fs, nperseg=nperseg)
    with np.errstate(invalid="ignore", divide="ignore"):
        h = pxy / pxx
        coh = np.abs(pxy) ** 2 / (pxx * pyy)
    keep = (f > 0) & (f <= 0.45 * fs) & np.isfinite(h) & np.isfinite(coh)
    return FrequencyResponse(f_hz=f[keep], h=h[keep], coherence=coh[keep], px=pxx[keep], dt_s=float(dt_s))


def hold_response(w_rad_s: np.ndarray, dt_s: float) -> np.ndarray:
    """(e^{jωT} − 1)/(jωT): the drive held over (t_k − T, t_k] before reading k."""
    wt = w_rad_s * dt_s
    return np.where(wt == 0, 1.0 + 0j, (np.exp(1j * wt) - 1.0) / (1j * np.where(wt == 0, 1.0, wt)))


def modal_basis(f_hz: np.ndarray, dt_s: float, delay_s: float, lag_s: float, freqs_hz, zetas) -> np.ndarray:
    """B_i(jω) = hold·e^{−jωL}/(1 + jωτ)·ω_i²/(ω_i² − ω² + 2jζ_iω_iω), shape (M, K)."""
    w = 2 * np.pi * np.asarray(f_hz)
    common = hold_response(w, dt_s) * np.exp(-1j * w * delay_s) / (1.0 + 1j * w * lag_s)
    wi = 2 * np.pi * np.asarray(freqs_hz, dtype=np.float64)[:, None]
    zi = np.asarray(zetas, dtype=np.float64)[:, None]
    return common[None, :] * wi**2 / (wi**2 - w[None, :] ** 2 + 2j * zi * wi * w[None, :])


@dataclass(frozen=True)
class LinearPart:
    """A linear part: delay_s L [s], lag_s τ [s], freqs_hz (M,), zetas (M,), residues (M,) (Σ = 1)."""

    delay_s: float
    lag_s: float
    freqs_hz: np.ndarray
    zetas: np.ndarray
    residues: np.ndarray

    @property
    def order(self) -> int:
        return int(np.asarray(self.freqs_hz).size)


@dataclass(frozen=True)
class FrfFit:
    part: LinearPart
    gain: float  # K = Σ c_i [nm/V]: the hysteresis's effective gain on the fast part
    cost: float  # the weighted relative SSE of the fit
    lines: int


def mode_candidates(frf: FrequencyResponse, count: int) -> np.ndarray:
    """Up to ``count`` peaks of |H| [Hz] among the lines of good coherence (γ² ≥ 0.5), the most
    prominent first (prominence in log |H| after a light smoothing, so that the noise between
    lines does not rank)."""
    ok = frf.coherence >= 0.5
    if not ok.any():
        return np.zeros(0)
    mag = np.convolve(np.log(np.abs(frf.h) + 1e-300), np.ones(3) / 3, mode="same")
    mag = np.where(ok, mag, mag[ok].min())
    peaks, props = find_peaks(mag, prominence=0.05)
    if not peaks.size:
        return np.zeros(0)
    order = np.argsort(props["prominences"])[::-1]
    return frf.f_hz[peaks[order[:count]]]


def _worst_line_hz(frf_f: np.ndarray, resid_c: np.ndarray, taken: np.ndarray) -> float:
    """The frequency [Hz] where the weighted relative misfit (smoothed over 5 lines) is largest,
    away (> 5 %) from the modes already taken: where a further mode would explain most."""
    e = np.convolve(np.abs(resid_c) ** 2, np.ones(5) / 5, mode="same")
    for i in np.argsort(e)[::-1]:
        if not taken.size or np.all(np.abs(np.log(frf_f[i] / taken)) > 0.05):
            return float(frf_f[i])
    return float(frf_f[int(np.argmax(e))])


class FrfFitter:
    """The modal fits of 1, 2, … modes to one frequency response (module docstring). delay_s /
    lag_s: fixed when given, else searched over their ranges. ``fit(order)`` starts from the fit
    of order − 1 (its latency, lag and modes) plus a mode where that fit errs most, and, for one
    mode, from each whole-sample latency of the range and the most prominent peaks."""

    def __init__(self, frf: FrequencyResponse, *, delay_range_s: tuple[float, float],
                 lag_range_s: tuple[float, float], f_range_hz: tuple[float, float],
                 zeta_range: tuple[float, float], delay_s: float | None = None, lag_s: float | None = None,
                 starts_zeta: tuple[float, ...] = (0.02, 0.08), delay_hint_s: float | None = None) -> None:
        self.delay_hint_s = delay_hint_s
        self.frf = frf
        wts = np.sqrt(frf.weights)
        sel = wts > 0
        self.f = frf.f_hz[sel]
        self.h = frf.h[sel]
        self.wr = wts[sel] / np.abs(self.h)
        self.delay_range_s, self.lag_range_s = delay_range_s, lag_range_s
        self.f_range_hz, self.zeta_range = f_range_hz, zeta_range
        self.delay_s, self.lag_s = delay_s, lag_s
        self.starts_zeta = starts_zeta
        self.fits: dict[int, FrfFit] = {}

    def _bounds(self, order: int):
        T = self.frf.dt_s
        lo, hi = [], []
        if self.delay_s is None:
            lo.append(self.delay_range_s[0] / T)
            hi.append(self.delay_range_s[1] / T)
        if self.lag_s is None:
            lo.append(self.lag_range_s[0] / T)
            hi.append(self.lag_range_s[1] / T)
        lo += [math.log(self.f_range_hz[0]), math.log(self.zeta_range[0])] * order
        hi += [math.log(self.f_range_hz[1]), math.log(self.zeta_range[1])] * order
        return np.array(lo), np.array(hi)

    def _unpack(self, p):
        T = self.frf.dt_s
        i = 0
        L = self.delay_s if self.delay_s is not None else p[i] * T
        i += self.delay_s is None
        tau = self.lag_s if self.lag_s is not None else p[i] * T
        i += self.lag_s is None
        return L, tau, np.exp(p[i::2]), np.exp(p[i + 1::2])

    def _solve(self, p):
        L, tau, fr, zs = self._unpack(p)
        B = modal_basis(self.f, self.frf.dt_s, L, tau, fr, zs) * self.wr[None, :]
        A = np.vstack([B.real.T, B.imag.T])
        hw = self.h * self.wr
        b = np.concatenate([hw.real, hw.imag])
        c, *_ = np.linalg.lstsq(A, b, rcond=None)
        return c, A @ c - b

    def _start(self, L_samples: float | None, tau_samples: float | None, freqs, zetas, lo, hi):
        p = ([L_samples] if self.delay_s is None else []) + ([tau_samples] if self.lag_s is None else [])
        for f, z in zip(freqs, zetas, strict=True):
            p += [math.log(f), math.log(z)]
        return np.clip(np.array(p, dtype=np.float64), lo + 1e-9, hi - 1e-9)

    def _latencies(self, lo: np.ndarray, hi: np.ndarray) -> list[float | None]:
        """The coarse search's starts [samples]: each whole sample of the range (and a latency the
        file states: one start more, not a constraint); [None] when the latency is fixed."""
        if self.delay_s is not None:
            return [None]
        T = self.frf.dt_s
        lats: list[float | None] = [m + 0.25 for m in range(math.floor(self.delay_range_s[0] / T),
                                                           math.floor(self.delay_range_s[1] / T) + 1)]
        if self.delay_hint_s is not None and lo[0] <= self.delay_hint_s / T <= hi[0]:
            lats.append(self.delay_hint_s / T)
        return lats

    def fit(self, order: int) -> FrfFit:
        if order in self.fits:
            return self.fits[order]
        if self.f.size < 3 * order + 3:
            raise ValueError(f"{self.f.size} frequency lines have a coherence of at least {COHERENCE_MIN:g} between "
                             f"drive and reading: too few for {order} mode(s)")
        T = self.frf.dt_s
        lo, hi = self._bounds(order)
        starts = []
        if order == 1:
            peaks = mode_candidates(self.frf, 3)
            if not peaks.size:
                peaks = np.array([math.sqrt(self.f_range_hz[0] * self.f_range_hz[1])])
            for lat in self._latencies(lo, hi):
                for fp in peaks[:2]:
                    starts.append(self._start(lat, 0.0, [fp], [0.03], lo, hi))
        else:
            prev = self.fit(order - 1)
            pp = prev.part
            c, r = self._solve(self._start(pp.delay_s / T, pp.lag_s / T, pp.freqs_hz, pp.zetas,
                                           *self._bounds(order - 1)))
            K = self.f.size
            worst = _worst_line_hz(self.f, r[:K] + 1j * r[K:], pp.freqs_hz)
            extra = [worst] + [float(v) for v in mode_candidates(self.frf, order + 1)
                               if np.all(np.abs(np.log(v / pp.freqs_hz)) > 0.05)][:1]
            for fn in dict.fromkeys(extra):
                for z0 in self.starts_zeta:
                    starts.append(self._start(pp.delay_s / T, pp.lag_s / T, [*pp.freqs_hz, fn], [*pp.zetas, z0],
                                              lo, hi))
            peaks = np.sort(mode_candidates(self.frf, order))
            if peaks.size == order:  # afresh: the ``order`` most prominent peaks (the greedy chain can stray)
                for shift in (-1.0, 0.0, 1.0):  # around the latency so far: a wrong order bends it by a sample
                    starts.append(self._start(pp.delay_s / T + shift, 0.0, peaks, [0.03] * order, lo, hi))
        best = None
        for p0 in starts:
            sol = least_squares(lambda p: self._solve(p)[1], p0, bounds=(lo, hi), method="trf",
                                max_nfev=40 * p0.size, x_scale="jac")
            if best is None or sol.cost < best.cost:
                best = sol
        assert best is not None
        c, r = self._solve(best.x)
        L, tau, fr, zs = self._unpack(best.x)
        gain = float(np.sum(c))
        res = c / gain if gain != 0 else np.full(order, 1.0 / order)
        idx = np.argsort(fr)
        part = LinearPart(delay_s=float(L), lag_s=float(tau), freqs_hz=fr[idx], zetas=zs[idx], residues=res[idx])
        self.fits[order] = FrfFit(part=part, gain=gain, cost=float(r @ r), lines=int(self.f.size))
        return self.fits[order]


# --- the exact ZOH filters of the time-domain fit ------------------------------------------------


def branch_matrices(dt_s: float, part_rows: np.ndarray, order: int) -> tuple[np.ndarray, ...]:
    """The exact ZOH form (piezod.model.dynamic's convention) of each linear part of
    ``part_rows`` (P, 2 + 3·order): (L [s], τ [s], f_1, ζ_1, …, f_M, ζ_M, r_1, …, r_M).

    State: [f (the lag; inert and 0 when τ = 0), y_1, ẏ_1/ω_1, …]: n = 1 + 2M for every row, so that
    rows with and without a lag share one batch. Returns phi, gam, phir, gamr (P, n, n)/(P, n),
    c (P, n) (the residues on the y_i), m (P,) whole samples of L, rest (P, n) for a unit input.
    The matrix exponentials are taken once per distinct row, in one batched call."""
    rows, inv = np.unique(np.atleast_2d(part_rows), axis=0, return_inverse=True)
    inv = np.ravel(inv)
    P = rows.shape[0]
    n = 1 + 2 * order
    L = np.maximum(rows[:, 0], 0.0)
    tau = rows[:, 1]
    lagged = tau > 0
    A = np.zeros((P, n, n))
    B = np.zeros((P, n))
    c = np.zeros((P, n))
    rest = np.zeros((P, n))
    A[:, 0, 0] = np.where(lagged, -1.0 / np.where(lagged, tau, 1.0), -1.0)
    B[:, 0] = np.where(lagged, 1.0 / np.where(lagged, tau, 1.0), 0.0)
    rest[:, 0] = lagged
    for i in range(order):
        w = 2 * math.pi * rows[:, 2 + 2 * i]
        z = rows[:, 3 + 2 * i]
        k = 1 + 2 * i
        A[:, k, k + 1] = w
        A[:, k + 1, k] = -w
        A[:, k + 1, k + 1] = -2 * z * w
        A[:, k + 1, 0] = np.where(lagged, w, 0.0)
        B[:, k + 1] = np.where(lagged, 0.0, w)
        c[:, k] = rows[:, 2 + 2 * order + i]
        rest[:, k] = 1.0
    m_f = np.floor(L / dt_s)
    r = L - m_f * dt_s
    whole = r > dt_s * (1 - 1e-9)  # a latency of whole samples that rounding put just below
    m_f = np.where(whole, m_f + 1, m_f)
    r = np.where(whole, 0.0, np.clip(r, 0.0, dt_s))
    aug = np.zeros((P, n + 1, n + 1))
    aug[:, :n, :n] = A
    aug[:, :n, n] = B
    E = expm(np.concatenate([aug * dt_s, aug * (dt_s - r)[:, None, None]]))
    phi, gam = E[:P, :n, :n], E[:P, :n, n]
    phir, gamr = E[P:, :n, :n], E[P:, :n, n]
    ms = m_f.astype(np.int64)
    pick = (np.ascontiguousarray(a[inv]) for a in (phi, gam, phir, gamr, c, ms, rest))
    return tuple(pick)


@nb.njit(cache=True)
def _filter_row(phi, gam, phir, gamr, c, m, rest, u, out):
    """out[k] = C(Φ_r s_{k−m−1} + Γ_r u_{k−m}), s_k = Φ s_{k−1} + Γ u_k from rest at u_0
    (piezod.model.dynamic.zoh_filter_into, with the reading's C per row). Φ's structure is used:
    the lag's state (index 0) drives the modes' 2×2 blocks, which do not couple to each other, so
    a step costs O(n), and C·Φ_r, C·Γ_r are taken once."""
    n = phi.shape[0]
    N = u.shape[0]
    s = np.empty(n)
    ca = np.zeros(n)
    cb = 0.0
    for i in range(n):
        ci = c[i]
        if ci != 0.0:
            cb += ci * gamr[i]
            for q in range(n):
                ca[q] += ci * phir[i, q]
    u0 = u[0]
    for i in range(n):
        s[i] = rest[i] * u0
    p00 = phi[0, 0]
    g0 = gam[0]
    for j in range(N):
        uj = u[j]
        k = j + m
        if k < N:
            acc = cb * uj
            for q in range(n):
                acc += ca[q] * s[q]
            out[k] = acc
        s0 = s[0]
        for b in range(1, n, 2):
            a = s[b]
            v = s[b + 1]
            s[b] = phi[b, 0] * s0 + phi[b, b] * a + phi[b, b + 1] * v + gam[b] * uj
            s[b + 1] = phi[b + 1, 0] * s0 + phi[b + 1, b] * a + phi[b + 1, b + 1] * v + gam[b + 1] * uj
        s[0] = p00 * s0 + g0 * uj
    for k in range(min(m, N)):
        out[k] = u0


@nb.njit(cache=True, parallel=True)
def filter_rows(phis, gams, phirs, gamrs, cs, ms, rests, which, U, out):
    """Row j of out = input U[which[j]] through linear part j; parallel over the rows."""
    for j in nb.prange(out.shape[0]):
        _filter_row(phis[j], gams[j], phirs[j], gamrs[j], cs[j], ms[j], rests[j], U[which[j]], out[j])
