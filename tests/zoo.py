r"""A zoo of stages piezod did not make: records of other acquisition systems, for the identification.

Each ``ZooStage`` is Bouc–Wen hysteresis (seed eq. 1, normalized form) driving a linear part of
unit static gain,

.. math::

    G(s) = \frac{e^{-sL}}{1 + s\tau} \sum_i \frac{r_i \omega_i^2}{s^2 + 2\zeta_i\omega_i s + \omega_i^2},
    \qquad \sum_i r_i = 1,

sampled at ``rate_hz`` with white sensor noise, excited by a signal that is not piezocal's own.

**Independent of piezod's discretization.** The hysteresis output F [nm] (``piezod.model.simulate``:
the seed's rate-independent model, exact for n = 1) is held by the DAC over each sample; the
linear part is simulated on a grid ``SUB`` times finer than the record, each branch
r_i/(1 + sτ)·ω_i²/(…) discretized on that grid by scipy's ``cont2discrete`` (zero-order hold)
and run by ``lfilter`` (parallel branches of an exact ZOH system sum exactly), from rest at F_0;
the reading is the fine-grid displacement at t_k − L (L a multiple of the fine step). piezod's own
model (``piezod.model.dynamic``) uses one matrix exponential per record sample and the modified
z-transform for the fraction of L: a convention or algebra error in either shows as a mismatch.

**Two sample conventions.** ``convention="after"`` (piezod's, and most DAQs' with a sample clock
shared by output and input): voltage k is held over (t_k − T, t_k] and reading k is taken at
t_k − L. ``"before"``: voltage k is written at t_k and held over [t_k, t_k + T), reading k taken
at t_k − L (it responds to the voltages up to k − 1). In piezod's convention the second is the
same stage with one more sample of latency: ``true_delay_s`` says what an identifier must find.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import cont2discrete, lfilter

from piezod.model.params import NormalizedParams
from piezod.model.simulate import simulate

SUB = 40  # fine steps per record sample: latencies are multiples of T/40


@dataclass(frozen=True)
class ZooStage:
    """One stage and its record. modes: ((f_i [Hz], ζ_i, r_i), …); delay_s [s] the sensor latency
    in the stage's own convention; hysteresis: normalized (ρ [1/V], σ, n, κx [nm/V], κw [nm]);
    range_v: the drive's range [V]."""

    name: str
    rate_hz: float
    modes: tuple[tuple[float, float, float], ...]
    delay_s: float = 0.0
    lag_s: float = 0.0
    noise_nm: float = 0.5
    excitation: str = "multisine"
    convention: str = "after"
    samples: int = 30_000
    seed: int = 0
    hysteresis: tuple[float, float, float, float, float] = (0.05833, 0.6, 1.0, 12.6, 25.7)
    range_v: tuple[float, float] = (-10.0, 10.0)
    fast_to_hz: float | None = None  # the fast part's upper frequency [Hz] (default 0.4·rate)
    meta: dict = field(default_factory=dict)

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def true_delay_s(self) -> float:
        """The latency in piezod's convention (reading k after voltage k)."""
        return self.delay_s + (self.dt_s if self.convention == "before" else 0.0)

    @property
    def params(self):
        rho, sigma, n, kx, kw = self.hysteresis
        return NormalizedParams(rho=rho, sigma=sigma, n=n, kappa_x=kx, kappa_w=kw).paper()

    def excite(self) -> np.ndarray:
        return excitation(self.excitation, self.samples, self.rate_hz, self.range_v, self.seed, self.fast_to_hz)

    def record(self, x_v: np.ndarray | None = None, noise: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t [s], x [V], y [nm]) of the stage driven by x_v (default: its excitation)."""
        x = self.excite() if x_v is None else np.asarray(x_v, dtype=np.float64)
        y = respond(self, x)
        if noise:
            y = y + np.random.default_rng(self.seed + 1000).normal(0.0, self.noise_nm, y.size)
        return np.arange(x.size) * self.dt_s, x, y

    def write_csv(self, path, x_v: np.ndarray | None = None, noise: bool = True) -> None:
        """As another system would: the header ``time,voltage,displacement``, no piezod settings."""
        t, x, y = self.record(x_v, noise)
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(f"# exported by a lab's own acquisition ({self.name})\ntime,voltage,displacement\n")
            np.savetxt(fh, np.column_stack([t, x, y]), delimiter=",", fmt=["%.9f", "%.9g", "%.6f"])


def respond(stage: ZooStage, x_v: np.ndarray) -> np.ndarray:
    """The noise-free reading [nm] of the stage for the voltage path x_v [V], from rest (z = 0,
    the stage still at the first sample's displacement)."""
    F = simulate(stage.params, x_v).require_bounded().y_nm
    h = stage.dt_s / SUB
    # the DAC's hold on the fine grid: the ZOH discretization's output at qh responds to the inputs
    # of fine steps [ph, (p+1)h), p < q. "after": the steps of (t_{k-1}, t_k] carry F_k (before t_0
    # the stage rests at F_0); "before": the steps of [t_k, t_{k+1}) carry F_k.
    if stage.convention == "after":
        u = np.repeat(F[1:], SUB)
    elif stage.convention == "before":
        u = np.repeat(F[:-1], SUB)
    else:
        raise ValueError(f"convention {stage.convention!r}: 'after' or 'before'")
    F0 = F[0]
    du = np.concatenate([u - F0, [0.0]])
    fine = np.zeros(du.size)  # the displacement at qh, q = 0 … (N-1)·SUB, minus F_0
    for f_hz, zeta, r in stage.modes:
        w = 2 * math.pi * f_hz
        num = [r * w * w]
        den = [1.0, 2 * zeta * w, w * w]
        if stage.lag_s > 0:
            den = np.polymul([stage.lag_s, 1.0], den)
        b, a, _ = cont2discrete((num, den), h, method="zoh")
        fine += lfilter(np.ravel(b), a, du)
    fine += F0
    lag = stage.delay_s / h
    m = int(round(lag))
    if abs(lag - m) > 1e-6:
        raise ValueError(f"{stage.name}: delay_s must be a multiple of T/{SUB}")
    idx = np.arange(x_v.size) * SUB - m
    return np.where(idx >= 0, fine[np.clip(idx, 0, None)], F0)


def excitation(kind: str, n: int, rate_hz: float, range_v: tuple[float, float], seed: int,
               fast_to_hz: float | None = None) -> np.ndarray:
    """Voltage records [V] of shape (n,) that are not piezocal's: a slow full-range carrier (two
    periods over the record, so the major loop and the minor loops show) with a fast part that
    reaches the modes. kind: multisine (random-phase, 50 Hz … 0.4·rate, flat), noise (band-limited
    Gaussian), steps (a random staircase), chirp (a linear chirp to 0.4·rate, repeated), prbs
    (a pseudo-random binary sequence of 3-sample bits). fast_to_hz: the multisine's and the noise's
    upper frequency (default 0.4·rate)."""
    top = 0.4 * rate_hz if fast_to_hz is None else fast_to_hz
    rng = np.random.default_rng(seed)
    lo, hi = range_v
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    t = np.arange(n) / rate_hz
    slow = np.sin(2 * math.pi * 2.0 * t / (n / rate_hz) - math.pi / 2)  # two periods, starting at the bottom
    fast_amp = 0.06 * half
    if kind == "multisine":
        f = np.arange(50.0, top, rate_hz / n * 7)
        ph = rng.uniform(0, 2 * math.pi, f.size)
        fast = np.sum(np.sin(2 * math.pi * f[:, None] * t[None, :] + ph[:, None]), axis=0) if f.size < 800 else \
            _multisine_fft(n, rate_hz, 50.0, top, rng)
        fast /= np.max(np.abs(fast))
    elif kind == "noise":
        spec = np.fft.rfft(rng.normal(size=n))
        fr = np.fft.rfftfreq(n, 1 / rate_hz)
        spec[(fr < 30.0) | (fr > top)] = 0.0
        fast = np.fft.irfft(spec, n)
        fast /= 3 * np.std(fast)
        fast = np.clip(fast, -1, 1)
    elif kind == "steps":
        out = np.empty(n)
        i = 0
        while i < n:
            hold = int(rng.integers(int(0.002 * rate_hz), int(0.012 * rate_hz)))
            out[i:i + hold] = rng.uniform(-1, 1)
            i += hold
        fast = out
        return np.clip(mid + half * (0.85 * slow + 0.12 * fast), lo, hi)
    elif kind == "chirp":
        period = n // 4
        tc = (np.arange(n) % period) / rate_hz
        T = period / rate_hz
        f0, f1 = 20.0, 0.4 * rate_hz
        fast = np.sin(2 * math.pi * (f0 * tc + 0.5 * (f1 - f0) / T * tc * tc))
    elif kind == "prbs":
        bits = rng.integers(0, 2, n // 3 + 1) * 2.0 - 1.0
        fast = np.repeat(bits, 3)[:n]
    else:
        raise ValueError(f"excitation {kind!r}")
    return np.clip(mid + half * (0.9 * slow) + fast_amp * fast, lo, hi)


def _multisine_fft(n: int, rate_hz: float, f_lo: float, f_hi: float, rng) -> np.ndarray:
    spec = np.zeros(n // 2 + 1, dtype=complex)
    fr = np.fft.rfftfreq(n, 1 / rate_hz)
    sel = (fr >= f_lo) & (fr <= f_hi)
    spec[sel] = np.exp(1j * rng.uniform(0, 2 * math.pi, int(sel.sum())))
    return np.fft.irfft(spec, n)


def fast_path(rate_hz: float, seconds: float = 0.1, peak_v: float = 6.0) -> np.ndarray:
    """An unseen fast path [V]: a 500 Hz triangle over ±peak_v from 0 V, then a burst of 1.7 kHz,
    then a sweep of small steps — fast enough that every mode rings."""
    n = int(round(seconds * rate_hz))
    t = np.arange(n) / rate_hz
    tri = peak_v * (2 * np.abs(2 * ((500.0 * t + 0.25) % 1.0) - 1) - 1)
    burst = 2.0 * np.sin(2 * math.pi * 1700.0 * t)
    steps = 3.0 * np.sign(np.sin(2 * math.pi * 230.0 * t)) - 2.0
    third = n // 3
    return np.concatenate([tri[:third], burst[third:2 * third], steps[2 * third:]])


# The zoo: latency 0–3 samples (fractional), lag 0–50 µs, 1–3 modes in 0.5–8 kHz with ζ 0.01–0.1,
# n 1–2, noise 0.3–1 nm, rates 10–50 kHz, excitations that are not piezocal's chirp.
ZOO = (
    ZooStage("one-mode-daq-before", rate_hz=20_000.0, modes=((2400.0, 0.03, 1.0),), delay_s=0.0,
             noise_nm=1.0, excitation="multisine", convention="before", seed=1),
    ZooStage("two-modes-lag-fraction", rate_hz=20_000.0, modes=((1800.0, 0.02, 0.8), (5200.0, 0.05, 0.2)),
             delay_s=1.35 / 20_000.0, lag_s=2.0e-5, noise_nm=0.7, excitation="noise", seed=2,
             hysteresis=(0.05, 0.7, 1.4, 10.0, 30.0)),
    ZooStage("three-modes-fast", rate_hz=50_000.0, modes=((900.0, 0.015, 0.6), (3100.0, 0.04, 0.3),
                                                         (7600.0, 0.08, 0.1)),
             delay_s=2.7 / 50_000.0, lag_s=5.0e-6, noise_nm=0.3, excitation="chirp", samples=30_000, seed=3),
    ZooStage("slow-rate-low-mode", rate_hz=10_000.0, modes=((520.0, 0.01, 1.0),), delay_s=0.45 / 10_000.0,
             lag_s=5.0e-5, noise_nm=0.5, excitation="steps", samples=60_000, seed=4,
             hysteresis=(0.04, 0.55, 2.0, 14.0, 20.0)),
    ZooStage("two-modes-prbs", rate_hz=25_000.0, modes=((1300.0, 0.1, 0.55), (4100.0, 0.025, 0.45)),
             delay_s=3.0 / 25_000.0, noise_nm=0.4, excitation="prbs", seed=5),
    ZooStage("two-modes-before-lag", rate_hz=40_000.0, modes=((2900.0, 0.03, 0.85), (7900.0, 0.06, 0.15)),
             delay_s=1.6 / 40_000.0, lag_s=3.0e-5, noise_nm=0.8, excitation="multisine", convention="before",
             seed=6, hysteresis=(0.06, 0.65, 1.2, 11.0, 28.0)),
)

BY_NAME = {s.name: s for s in ZOO}
