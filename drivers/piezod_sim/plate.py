r"""The plate's modal dynamics and the MSN-400 sampling, as compiled kernels.

Signal chain (docs/sim.md): the drive is a carrier at the excitation
frequency ω = 2π f_e whose amplitude x(t) [V] is the commanded voltage. Hysteresis sits between
drive amplitude and displacement: F(t) = y_bw(x) [nm], the twin profile's Bouc–Wen output
(seed eq. 1). The plate is a sum of modes, each a resonator driven by F(t) cos ωt:

.. math::

    \ddot q_m + \frac{\omega_m}{Q_m}\dot q_m + \omega_m^2 q_m = g_m \omega_m^2 F(t)\cos\omega t,
    \qquad d(t) = \sum_m q_m(t)

so the steady displacement amplitude is F·|H(jω)|, H(s) = Σ g_m ω_m²/(s² + (ω_m/Q_m)s + ω_m²),
and a step of F reaches the displacement through the mode's envelope time constant
τ = 2Q/ω_m = Q/(π f_m) (59 µs for the 215 kHz, Q = 40 base mode). The vibrometer's output is
the lock-in measurement of d against the carrier, with the phase calibrated at the excitation
(u_ref = H(jω)/|H(jω)|) and scaled by 1/|H(j ω_base)|: at the base mode the measured in-phase
amplitude equals F in steady state, which is what the seed identified its model on.

Two fidelities compute the same thing:

* ``envelope``: the complex envelope A_i of each pole p_i of H (two per mode, residues r_i),
  Ȧ_i = (p_i − jω) A_i + r_i F, integrated exactly for F held between writes; the measurement
  is conj(u_ref)·Σ A_i / |H(jω_base)|.
* ``carrier``: each mode's real state [q, q̇] at ``samples_per_cycle`` samples per carrier
  cycle, with the exact discretization of the resonator driven by F cos ωt (augmented with the
  carrier oscillator, so F·Γ·[cos, sin] is exact), and a lock-in that averages 2 d e^{−jωt} over
  exactly one carrier cycle (a boxcar that nulls the 2ω term).

A stage (``stage:`` in the config) is the ``envelope`` kernel at excitation frequency ω = 0, u_ref = 1
and the scale 1 (``stage_poles_residues``): its linear part

.. math::

    G(s) = \frac{1}{1 + s\tau} \sum_i \frac{r_i \omega_i^2}{s^2 + 2\zeta_i\omega_i s + \omega_i^2}
         = \sum_j \frac{R_j}{s - p_j}

in partial fractions — each mode's two poles (Q_i = 1/(2ζ_i), gain r_i) with their residues
divided by 1 + p_jτ, and with τ > 0 the lag's real pole −1/τ — so that Ȧ_j = p_j A_j + R_j F and
Σ A_j = y, exact for F held. The poles are distinct whatever τ: a mode's are complex (ζ < 1), the
lag's is real. The sensor's latency L = m/f_s + r is m whole samples of the ring (``LATENCY``) and
a sampling phase: ps[PHASE_S] = r, the sensor samples at s_k = k/f_s − r, so that at a time t on
the grid k/f_s the sample m back was taken at exactly t − L (docs/sim.md#a-stage-with-a-mechanical-mode).

Both write MSN-400 samples at the sensor rate into one ring: noisy in-phase, noisy quadrature,
sample time, and the noise-free in-phase value (for tests). Noise is N(0, σ²) per quadrature,
drawn from a buffer the driver fills from a seeded numpy Generator; values are quantized to the
sensor's resolution.

Cross-coupling from the other axes of a stage (docs/sim.md#cross-coupling-between-axes): ps[COUPLED_NM]
[nm], set by the driver at each read and held in between, is added to every in-phase sample before
noise and quantization (so the latency, noise, resolution and range apply to it); the ring's
noise-free value includes it. ps[OUT_OWN] is the axis's own noise-free in-phase value at its newest
sample, without the coupled-in part and without latency: what the other axes couple from.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.linalg import expm

from piezod.model import kernels

# the twin's state layout and the kernels a tick runs live in piezod.model.twin (its docstring says why)
from piezod.model.twin import (  # noqa: F401 - re-exported: the sim's modules and tests use plate.NAME
    C_A,
    C_E,
    C_G,
    C_RES,
    C_SLOPE,
    COUPLED_NM,
    F_NM,
    FS,
    FS_CARRIER,
    HEAD,
    INV_GAIN,
    KY,
    KZ,
    LATENCY,
    N_CARRIER,
    N_PS,
    NEED_NOISE,
    NEXT_K,
    NOISE_END,
    NOISE_POS,
    NOISE_RMS,
    OFFSET_NM,
    OUT_OWN,
    OUT_T,
    OUT_TRUE,
    OUT_X,
    PHASE_S,
    POS_NM,
    R_T,
    R_TRUE,
    R_X,
    R_Y,
    RANGE_NM,
    READ_OWN,
    READ_T,
    READ_TRUE,
    RESOLUTION,
    SIMPLE,
    STARTED,
    T_PLANT,
    UREF_IM,
    UREF_RE,
    V_HI,
    V_LO,
    X_V,
    Z,
    _env_step,
    _output,
    _record,
    envelope_advance,
)


def response(freq_hz, modes: Sequence) -> np.ndarray:
    """H(j 2π f) of the plate, complex, shape of freq_hz: Σ g ω_m² / (ω_m² − ω² + j ω ω_m / Q)."""
    w = 2 * np.pi * np.asarray(freq_hz, dtype=np.float64)
    h = np.zeros(w.shape, dtype=np.complex128)
    for m in modes:
        wm = 2 * np.pi * m.frequency_hz
        h += m.gain * wm**2 / (wm**2 - w**2 + 1j * w * wm / m.q)
    return h


def poles_residues(modes: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """Poles p and residues r of H(s) = Σ_i r_i/(s − p_i), two per mode, shape (2M,)."""
    p, r = [], []
    for m in modes:
        wm = 2 * np.pi * m.frequency_hz
        pole = complex(-wm / (2 * m.q), wm * math.sqrt(1 - 1 / (4 * m.q**2)))
        res = m.gain * wm**2 / (pole - pole.conjugate())
        p += [pole, pole.conjugate()]
        r += [res, -res]
    return np.array(p), np.array(r)


def stage_poles_residues(modes: Sequence, lag_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Poles p_j and residues R_j of a stage's G(s) = 1/(1 + sτ) · Σ_i g_i ω_i²/(s² + (ω_i/Q_i)s + ω_i²)
    (module docstring), shape (2M,) without a lag (τ = lag_s = 0: ``poles_residues``, unchanged),
    (2M + 1,) with one, its pole last.

    With τ > 0 a mode's pole p keeps its pole and has the residue R/(1 + pτ); the lag's pole
    a = −1/τ has lim (s − a)G(s) = (1/τ) Σ_i g_i ω_i²/(a² + (ω_i/Q_i)a + ω_i²) =
    Σ_i g_i ω_i² τ/(1 − ω_iτ/Q_i + ω_i²τ²) (the second form, multiplied through by τ², stays finite
    for a small τ; its denominator is (1 − ζω_iτ)² + (1 − ζ²)ω_i²τ² > 0)."""
    p, r = poles_residues(modes)
    if lag_s == 0.0:
        return p, r
    tau = float(lag_s)
    r = r / (1.0 + p * tau)
    r_lag = 0.0
    for m in modes:
        wm = 2 * np.pi * m.frequency_hz
        r_lag += m.gain * wm**2 * tau / (1.0 - wm * tau / m.q + (wm * tau) ** 2)
    return np.append(p, -1.0 / tau + 0j), np.append(r, r_lag + 0j)


def envelope_tau_s(modes: Sequence) -> np.ndarray:
    """Envelope time constants τ = Q/(π f) [s] of the modes."""
    return np.array([m.q / (np.pi * m.frequency_hz) for m in modes])


def carrier_matrices(modes: Sequence, excitation_hz: float, h_s: float):
    """Exact one-sample transition of each mode driven by F cos ωt: ξ⁺ = Φ ξ + F Γ [cos, sin].

    Returns Φ (M, 2, 2), Γ (M, 2, 2), and the carrier rotation (cos ωh, sin ωh).
    """
    w = 2 * np.pi * excitation_hz
    phi = np.empty((len(modes), 2, 2))
    gam = np.empty((len(modes), 2, 2))
    for i, m in enumerate(modes):
        wm = 2 * np.pi * m.frequency_hz
        M = np.zeros((4, 4))
        M[0, 1] = 1.0
        M[1, 0] = -wm**2
        M[1, 1] = -wm / m.q
        M[1, 2] = m.gain * wm**2  # the unit-F forcing on the cos component of the carrier
        M[2, 3] = -w
        M[3, 2] = w
        E = expm(M * h_s)
        phi[i] = E[:2, :2]
        gam[i] = E[:2, 2:]
    return phi, gam, (math.cos(w * h_s), math.sin(w * h_s))


@kernels.loop_kernel
def carrier_advance(xi, phi, gam, rot, cs, lock, ps, ring, noise, t_to):
    """Advance the carrier-level plant to t_to [s] sample by sample, demodulating like a lock-in.

    xi: mode states (M, 2); phi, gam: (M, 2, 2); rot: (cos ωh, sin ωh); cs: carrier (cos, sin)
    at the current sample; lock: complex ring of the last N products 2 d e^{−jωt}, with
    lock[N] holding the running sum. Sensor samples are taken at the first carrier sample at or
    after their time. Returns NEED_NOISE when the noise buffer ran out, else 0.
    """
    fc = ps[FS_CARRIER]
    fs = ps[FS]
    F = ps[F_NM]
    nspc = lock.shape[0] - 1
    n = ps[N_CARRIER]
    while (n + 1.0) / fc <= t_to:
        if ps[NOISE_POS] + 2 > ps[NOISE_END] and ps[NEXT_K] / fs <= (n + 1.0) / fc:
            break
        c, s = cs[0], cs[1]
        d = 0.0
        for m in range(xi.shape[0]):
            q0 = phi[m, 0, 0] * xi[m, 0] + phi[m, 0, 1] * xi[m, 1] + F * (gam[m, 0, 0] * c + gam[m, 0, 1] * s)
            q1 = phi[m, 1, 0] * xi[m, 0] + phi[m, 1, 1] * xi[m, 1] + F * (gam[m, 1, 0] * c + gam[m, 1, 1] * s)
            xi[m, 0] = q0
            xi[m, 1] = q1
            d += q0
        c2 = c * rot[0] - s * rot[1]
        s2 = s * rot[0] + c * rot[1]
        norm = 1.0 / math.sqrt(c2 * c2 + s2 * s2)
        cs[0] = c2 * norm
        cs[1] = s2 * norm
        n += 1.0
        k = int(n) % nspc
        prod = 2.0 * d * complex(cs[0], -cs[1])
        lock[nspc] += prod - lock[k]
        lock[k] = prod
        if k == 0:  # re-sum once per cycle so rounding does not accumulate
            tot = 0j
            for i in range(nspc):
                tot += lock[i]
            lock[nspc] = tot
        tn = n / fc
        if ps[NEXT_K] / fs <= tn:
            env = lock[nspc] / nspc
            meas = complex(ps[UREF_RE], -ps[UREF_IM]) * env * ps[INV_GAIN]
            _record(ps, ring, noise, ps[NEXT_K] / fs, meas.real, meas.imag)
            ps[NEXT_K] += 1.0
    ps[N_CARRIER] = n
    ps[T_PLANT] = max(ps[T_PLANT], t_to)
    _output(ps, ring)
    if ps[NOISE_POS] + 2 > ps[NOISE_END] and ps[NEXT_K] / fs <= (n + 1.0) / fc and (n + 1.0) / fc <= t_to:
        return NEED_NOISE
    return 0
