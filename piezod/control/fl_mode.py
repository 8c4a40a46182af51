r"""Feedback linearization on a stage with a mechanical mode: an internal-model (Smith-predictor)
compensation of the mode, the hysteresis inverted as in ``piezod.control.fl``.

Used by ``FeedbackLinearization`` when the profile has ``dynamics.mode``
(docs/control.md#a-stage-with-a-mechanical-mode). The static law (``fl_step``) puts the reading
inside a one-tick loop; with
a lightly damped mode between the hysteresis output F [nm] and the reading, that loop rings or
diverges. Here the mode is kept out of the feedback loop. Each tick k (period T [s]):

1. **Observer and model.** z follows the *applied* voltage (as ``fl_step``); F_k = κx x + κw w is
   the model's hysteresis output held over the last tick. The identified mode runs on it, exact
   under zero-order hold (``piezod.model.dynamic``): s_k = Φ s_{k−1} + Γ F_k, and the reading it
   predicts for now, ŷ_k = C(Φ_r s_{k−m−1} + Γ_r F_{k−m}) (the sensor's latency L = mT + r).
2. **Mismatch.** d_k = y_k − ŷ_k: everything the model does not explain (hysteresis and mode
   errors, drift, noise). It passes a critically damped second-order low-pass of rate λ [1/s],
   d̈_f = λ²(d − d_f) − 2λ ḋ_f, discretized exactly (d held over the tick); its state gives d_f,
   ḋ_f and d̈_f without differencing the noisy d.
3. **Mode inverse (internal-model control).** The displacement wanted is r = y_m − d_f. The
   hysteresis target is the mode's continuous inverse of r,
   F* = r + (2ζ/ω_n) ṙ + r̈/ω_n², evaluated half a tick after the write (the hold acts as a T/2
   delay): the loop hands over y_m at t − r and t + T − r; the position is interpolated at
   t + T/2, ṙ and r̈ are the first and second differences of the samples, r̈ extrapolated
   linearly from its last two values to t + T/2 (the reference is known one tick ahead only);
   the derivatives of d_f come from the filter's state. No exact discrete inverse of the ZOH mode
   is taken: its sampling zero near −1 would make the drive alternate.
4. **Damping of the internal model.** What the one-tick preview leaves wrong in F* (a corner's
   r̈ is seen up to T/2 + r late) excites the mode, which rings for 1/(ζω_n) (2 ms at 2.5 kHz,
   ζ = 0.03) and, on a scan whose harmonics meet f_n, builds up. The model's own state ŝ_k (at
   t, noise-free: it is the model run on the applied drive) is fed back against the reference's
   state, F* −= K(ŝ_k − [r(t), ṙ(t)/ω_n]), K placing the ZOH model's poles at a mode of the same
   ω_n and damping ratio ζ_c (default 0.7; Ackermann). The plant itself is driven open loop by
   this F: the gain is on the model, so it costs no noise and no robustness.
5. **Inversion.** Newton steps on the model's branch for Δx with F(x + Δx) = F* (as ``fl_step``);
   u = Δx/T.

With an exact model, d is the sensor noise and the drive is feedforward. With a model error the
loop is y − y_m = (1 − 𝓛)·(output error), stable while |𝓛(jω)|·|P/M − 1|(jω) < 1 (the relative
error of the linear part; the IMC bound): λ = ω_n/2 gives |𝓛(jω_n)| = 1/5, where a few per cent
of frequency make the relative error of order one.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from scipy.linalg import expm

from piezod.model import kernels
from piezod.model.dynamic import StageMode, discretize

# constants c[...]
(M_LAMDT, M_M, M_GFLOOR, M_RTOL, M_KY, M_KZ, M_W2INV, M_TWOZW, M_DT, M_LAM, M_POSFRAC, M_LAM2,
 M_ACCFRAC, M_K0, M_K1, M_NOWFRAC, M_W, M_N) = range(18)
# state s[...]
(MS_Z, MS_XOBS, MS_HEAD, MS_D, MS_DF, MS_VF, MS_YMPREV, MS_S0, MS_S1, MS_FLAST, MS_ACCPREV, MS_TLAST,
 MS_N) = range(13)
# matrices mats[...] (6, 2, 2): phi, phi_r, phi_f; vectors vecs[...] (4, 2): gam, gam_r, c, gam_f
X_PHI, X_PHIR, X_PHIF = range(3)
V_GAM, V_GAMR, V_C, V_GAMF = range(4)

NEWTON_STEPS = 4
MAX_CATCHUP_TICKS = 1_000_000  # a stall longer than this (100 s at 10 kHz): the mode has long settled


@nb.njit(cache=True, inline="always")
def periods_since(t_last, t_s, dt):
    """The loop's periods from the last call's tick time t_last to this one's t_s [s]: 1 when
    there was no last call (t_last NaN) or no tick was missed, at most MAX_CATCHUP_TICKS (a float)."""
    if t_last == t_last:
        g = math.floor((t_s - t_last) / dt + 0.5)
        if g > 1.0:
            return min(g, float(MAX_CATCHUP_TICKS))
    return 1.0
DEFAULT_LAMBDA_OVER_OMEGA = 0.5  # λ = ω_n/2: |𝓛(jω_n)| = 1/5 (docs/control.md)
DEFAULT_MODE_DAMPING_RATIO = 0.7  # the internal model's mode, damped about the reference


@nb.njit(cache=True, inline="always")
def invert_hysteresis(p, z, x_applied, f_des, ky, kz, gfloor, rtol):
    """The voltage increment Δx [V] with F(x + Δx) = f_des [nm], F = κx·x + κz·z(x) the model's
    hysteresis output from (x_applied, z): Newton steps on the model's branch, g = ∂F/∂x (seed
    eq. 6's correct g, branch sgn(Δx)) floored at ``gfloor``, each step evaluated with the exact
    model (shared by ``fl_step`` and ``fl_mode_step``)."""
    dx = 0.0
    rem = f_des - (ky * x_applied + kz * z)
    zt = z
    for _ in range(NEWTON_STEPS):
        if abs(rem) <= 1e-9 * (1.0 + abs(f_des)):
            break
        direction = 1.0 if (dx if dx != 0.0 else rem) > 0.0 else -1.0
        g = ky + kz * kernels.slope(p, zt, direction)
        if g < gfloor:
            g = gfloor
        dx += rem / g
        zt = kernels.advance(p, z, dx, rtol)
        if zt != zt:
            zt = z
        rem = f_des - (ky * (x_applied + dx) + kz * zt)
    return dx


def filter_matrices(lam_per_s: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Φ_f (2, 2), Γ_f (2,) of the mismatch filter d̈_f = λ²(d − d_f) − 2λḋ_f, state (d_f, ḋ_f),
    exact for d held over dt_s [s]."""
    lam = lam_per_s
    M = np.zeros((3, 3))
    M[0, 1] = 1.0
    M[1, 0] = -lam * lam
    M[1, 1] = -2.0 * lam
    M[1, 2] = lam * lam
    E = expm(M * dt_s)
    return np.ascontiguousarray(E[:2, :2]), np.ascontiguousarray(E[:2, 2])


def damping_gains(phi: np.ndarray, gam: np.ndarray, omega_rad_s: float, zeta_closed: float,
                  dt_s: float) -> tuple[float, float]:
    """K (2,) placing the eigenvalues of Φ − ΓK at exp(s·dt_s), s the poles of a mode of ω_n
    [rad/s] and damping ratio zeta_closed (Ackermann's formula on the ZOH model)."""
    w, zc = omega_rad_s, zeta_closed
    poles = np.roots([1.0, 2.0 * zc * w, w * w]) * dt_s
    zp = np.exp(poles)
    a1 = -float(np.real(zp[0] + zp[1]))
    a2 = float(np.real(zp[0] * zp[1]))
    ctrb = np.column_stack([gam, phi @ gam])
    char = phi @ phi + a1 * phi + a2 * np.eye(2)
    k = np.array([0.0, 1.0]) @ np.linalg.solve(ctrb, np.eye(2)) @ char
    return float(k[0]), float(k[1])


@kernels.loop_kernel
def fl_mode_step(p, c, s, mats, vecs, hist, y, ym, ym_next, x_applied, t_s):
    """One tick of the FL law with the mode compensated; returns Δx [V]. See the module docstring.

    t_s [s]: the tick's time. When the loop missed ticks (t_s − the last call's t_s is k > 1 periods),
    the drive was held over them while the stage went on moving: the internal model is advanced
    over the k − 1 missed ticks with the drive held, and the reference's second difference, whose
    samples are no longer one tick apart, restarts from zero instead of an impulse."""
    ky = c[M_KY]
    kz = c[M_KZ]
    rtol = c[M_RTOL]
    dxa = x_applied - s[MS_XOBS]
    if dxa != 0.0:
        zn = kernels.advance(p, s[MS_Z], dxa, rtol)
        if zn == zn:
            s[MS_Z] = zn
        s[MS_XOBS] = x_applied
    z = s[MS_Z]
    F = ky * x_applied + kz * z
    R = hist.shape[1]
    gap = int(periods_since(s[MS_TLAST], t_s, c[M_DT]))
    s[MS_TLAST] = t_s
    s0 = s[MS_S0]
    s1 = s[MS_S1]
    if gap > 1:
        head = int(s[MS_HEAD])
        for _ in range(gap - 1):  # the missed ticks: F held, the model's mode moving on
            hist[0, head % R] = s0
            hist[1, head % R] = s1
            hist[2, head % R] = F
            a = mats[X_PHI, 0, 0] * s0 + mats[X_PHI, 0, 1] * s1 + vecs[V_GAM, 0] * F
            s1 = mats[X_PHI, 1, 0] * s0 + mats[X_PHI, 1, 1] * s1 + vecs[V_GAM, 1] * F
            s0 = a
            head += 1
        s[MS_HEAD] = head
        s[MS_YMPREV] = ym - (ym_next - ym)  # the reference's curvature restarts at 0 after the gap
        s[MS_ACCPREV] = math.nan
    # the model's mode over the last tick (F held), and the reading it predicts for now
    n0 = mats[X_PHI, 0, 0] * s0 + mats[X_PHI, 0, 1] * s1 + vecs[V_GAM, 0] * F
    n1 = mats[X_PHI, 1, 0] * s0 + mats[X_PHI, 1, 1] * s1 + vecs[V_GAM, 1] * F
    head = int(s[MS_HEAD])
    hist[0, head % R] = s0  # s_{k−1}
    hist[1, head % R] = s1
    hist[2, head % R] = F  # F_k
    m = int(c[M_M])
    j = (head - m) % R
    a0 = hist[0, j]
    a1 = hist[1, j]
    fj = hist[2, j]
    pred = (vecs[V_C, 0] * (mats[X_PHIR, 0, 0] * a0 + mats[X_PHIR, 0, 1] * a1 + vecs[V_GAMR, 0] * fj)
            + vecs[V_C, 1] * (mats[X_PHIR, 1, 0] * a0 + mats[X_PHIR, 1, 1] * a1 + vecs[V_GAMR, 1] * fj))
    s[MS_S0] = n0
    s[MS_S1] = n1
    if y == y:
        d = y - pred
        s[MS_D] = d
    else:
        d = s[MS_D]
    # the mismatch through the critically damped low-pass of rate λ
    df = s[MS_DF]
    vf = s[MS_VF]
    df_new = mats[X_PHIF, 0, 0] * df + mats[X_PHIF, 0, 1] * vf + vecs[V_GAMF, 0] * d
    vf_new = mats[X_PHIF, 1, 0] * df + mats[X_PHIF, 1, 1] * vf + vecs[V_GAMF, 1] * d
    s[MS_DF] = df_new
    s[MS_VF] = vf_new
    af = c[M_LAM2] * (d - df_new) - 2.0 * c[M_LAM] * vf_new
    # the reference half a tick after the write, from the samples at t − r, t + T − r (and t − T − r)
    ym_prev = s[MS_YMPREV]
    if ym_prev != ym_prev:
        ym_prev = ym
    s[MS_YMPREV] = ym
    dt = c[M_DT]
    pos = ym + c[M_POSFRAC] * (ym_next - ym)
    rate = (ym_next - ym) / dt
    acc_k = (ym_next - 2.0 * ym + ym_prev) / (dt * dt)
    acc_prev = s[MS_ACCPREV]
    if acc_prev != acc_prev:
        acc_prev = acc_k
    s[MS_ACCPREV] = acc_k
    acc = acc_k + c[M_ACCFRAC] * (acc_k - acc_prev)
    rate_mid = rate + (c[M_POSFRAC] - 0.5) * dt * acc
    f_des = (pos - df_new) + c[M_TWOZW] * (rate_mid - vf_new) + c[M_W2INV] * (acc - af)
    # damp the model's mode about the reference's state at t (noise-free: the model's own state)
    pos_now = ym + c[M_NOWFRAC] * (ym_next - ym) - df_new
    rate_now = rate + (c[M_NOWFRAC] - 0.5) * dt * acc_k - vf_new
    f_des -= c[M_K0] * (n0 - pos_now) + c[M_K1] * (n1 - rate_now / c[M_W])
    s[MS_FLAST] = f_des
    dx = invert_hysteresis(p, z, x_applied, f_des, ky, kz, c[M_GFLOOR], rtol)
    s[MS_HEAD] = head + 1
    return dx


class ModeCompensation:
    """The constants, state and histories of ``fl_mode_step`` for one profile and loop period.

    mode: the identified mode; delay_s [s]: the sensor latency L; lam_per_s [1/s]: the mismatch
    filter's rate λ; pos_lead_s, acc_lead_s [s]: how far past the sampled reference y_m(t − r)
    the position and r̈ are taken (default T/2 + r: half a tick after the write, as the hold
    delays by T/2); damping_ratio_closed: ζ_c of the damped internal model.
    """

    def __init__(self, p_arr: np.ndarray, ky: float, kz: float, gfloor: float, mode: StageMode,
                 delay_s: float, dt_s: float, lam_per_s: float, pos_lead_s: float | None = None,
                 acc_lead_s: float | None = None, damping_ratio_closed: float = 0.7) -> None:
        disc = discretize(dt_s, mode=mode, delay_s=delay_s)
        r = delay_s - disc.m * dt_s
        if r < 0:
            r = 0.0
        self.sample_offset_s = r
        lead = 0.5 * dt_s + r if pos_lead_s is None else pos_lead_s
        w = mode.omega_rad_s
        self.p = p_arr
        self.c = np.zeros(M_N)
        self.c[M_LAMDT] = lam_per_s * dt_s
        self.c[M_M] = disc.m
        self.c[M_GFLOOR] = gfloor
        self.c[M_RTOL] = 1e-8
        self.c[M_KY] = ky
        self.c[M_KZ] = kz
        self.c[M_W2INV] = 1.0 / (w * w)
        self.c[M_TWOZW] = 2.0 * mode.damping_ratio / w
        self.c[M_DT] = dt_s
        self.c[M_LAM] = lam_per_s
        self.c[M_LAM2] = lam_per_s * lam_per_s
        self.c[M_POSFRAC] = lead / dt_s
        self.c[M_ACCFRAC] = (lead if acc_lead_s is None else acc_lead_s) / dt_s
        self.c[M_NOWFRAC] = r / dt_s
        self.c[M_W] = w
        self.c[M_K0], self.c[M_K1] = damping_gains(disc.phi, disc.gam, w, damping_ratio_closed, dt_s)
        phif, gamf = filter_matrices(lam_per_s, dt_s)
        self.mats = np.zeros((3, 2, 2))
        self.mats[X_PHI] = disc.phi
        self.mats[X_PHIR] = disc.phi_r
        self.mats[X_PHIF] = phif
        self.vecs = np.zeros((4, 2))
        self.vecs[V_GAM] = disc.gam
        self.vecs[V_GAMR] = disc.gam_r
        self.vecs[V_C] = disc.c
        self.vecs[V_GAMF] = gamf
        self.rest = disc.rest.copy()
        self.s = np.zeros(MS_N)
        self.s_floats = memoryview(self.s).cast("B").cast("d")  # read per tick as Python floats
        self.hist = np.zeros((3, disc.m + 2))

    def reset(self, z0: float, x0_v: float, y0_nm: float) -> None:
        f0 = self.c[M_KY] * x0_v + self.c[M_KZ] * z0
        s = self.s
        s[:] = 0.0
        s[MS_Z] = z0
        s[MS_XOBS] = x0_v
        s[MS_D] = (y0_nm - f0) if math.isfinite(y0_nm) else 0.0
        s[MS_YMPREV] = math.nan
        s[MS_ACCPREV] = math.nan
        s[MS_TLAST] = math.nan
        s[MS_S0] = self.rest[0] * f0
        s[MS_S1] = self.rest[1] * f0
        s[MS_FLAST] = f0
        self.hist[0, :] = s[MS_S0]
        self.hist[1, :] = s[MS_S1]
        self.hist[2, :] = f0

    def step(self, t_s: float, y_nm: float, ym_nm: float, ym_next_nm: float, x_applied_v: float) -> float:
        return fl_mode_step(self.p, self.c, self.s, self.mats, self.vecs, self.hist, y_nm, ym_nm, ym_next_nm,
                            x_applied_v, t_s)


def smoothed_triangle(peak_nm: float = 100.0, frequency_hz: float = 500.0, blend_s: float = 2e-4,
                      duration_s: float = 0.04, step_s: float = 1e-6):
    """A jerk-limited triangle scan, as a ``table`` trajectory sampled every step_s [s]: the
    triangle between ±peak_nm [nm] at frequency_hz [Hz], smoothed twice by a moving average of
    blend_s [s] (each corner's acceleration a triangle 2·blend_s long: continuous, bounded jerk),
    rescaled so that its turning points are ±peak_nm. It starts at rest at 0 nm (the triangle
    held at 0 before t = 0, then rising): a stage at rest at 0 nm follows it from the first tick.
    A sharp triangle asks for an impulsive force at every corner, which no slew-limited drive
    gives (docs/control.md#a-stage-with-a-mechanical-mode)."""
    from piezod.control.trajectory import make_table

    n = max(1, int(round(blend_s / step_s)))
    total = int(round(duration_s / step_s)) + 1
    t = (np.arange(total + 2 * n) - 2 * n) * step_s + 0.25 / frequency_hz  # phase 1/4: 0, rising
    ph = np.mod(t * frequency_hz, 1.0)
    tri = np.where(ph < 0.5, -1.0 + 4.0 * ph, 3.0 - 4.0 * ph)
    tri[: 2 * n] = 0.0  # at rest before t = 0
    for _ in range(2):  # causal moving averages: the motion starts at t = 0
        c = np.concatenate([np.zeros(1), np.cumsum(tri)])
        idx = np.arange(tri.size)
        tri = (c[idx + 1] - c[np.maximum(idx + 1 - n, 0)]) / n
    y = tri[2 * n:]
    y = y * (peak_nm / np.max(np.abs(y)))
    return make_table(np.arange(y.size) * step_s, y, duration_s=duration_s)
