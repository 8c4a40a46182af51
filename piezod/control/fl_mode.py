r"""Feedback linearization on a stage with mechanical modes (and a lag): an internal-model
(Smith-predictor) compensation of the linear part, the hysteresis inverted as in ``piezod.control.fl``.

Used by ``FeedbackLinearization`` when the profile has ``dynamics.modes``
(docs/control.md#a-stage-with-a-mechanical-mode). The static law (``fl_step``) puts the reading
inside a one-tick loop; with lightly damped modes between the hysteresis output F [nm] and the
reading, that loop rings or diverges. Here the linear part is kept out of the feedback loop.

**The linear part** (``piezod.model.dynamic``): G(s) = e^{−sL} G₀(s),
G₀(s) = 1/(1 + sτ) · Σᵢ rᵢωᵢ²/(s² + 2ζᵢωᵢs + ωᵢ²), Σ rᵢ = 1 (1–4 modes, the lag τ optional), in
the state form (A, B, C) of ``continuous(lag_s, modes=…)``: n = 2M states, + 1 with a lag (n ≤ 9),
[f] for the lag then [yᵢ, ẏᵢ/ωᵢ] for each mode. Each tick k (period T [s]):

1. **Observer and model.** z follows the *applied* voltage (as ``fl_step``); F_k = κx x + κw w is
   the model's hysteresis output held over the last tick. The linear part runs on it, exact under
   zero-order hold: s_k = Φ s_{k−1} + Γ F_k (n states), and the reading it predicts for now,
   ŷ_k = C(Φ_r s_{k−m−1} + Γ_r F_{k−m}) (the sensor's latency L = mT + r, exact).
2. **Mismatch.** d_k = y_k − ŷ_k: everything the model does not explain (hysteresis and mode
   errors, drift, noise). It passes a critically damped second-order low-pass of rate λ [1/s],
   d̈_f = λ²(d − d_f) − 2λ ḋ_f, discretized exactly (d held over the tick); its state gives d_f,
   ḋ_f and d̈_f without differencing the noisy d.
3. **Inverse of G₀ (internal-model control).** The displacement wanted is r = y_m − d_f. The
   hysteresis target is the second-order Taylor inverse of G₀ (the delay left to the loop, which
   takes the reference at the reading's instant), F* = r + a₁ṙ + a₂r̈, evaluated half a tick after
   the write (the hold acts as a T/2 delay): the loop hands over y_m at t − r and t + T − r; the
   position is interpolated at t + T/2, ṙ and r̈ are the first and second differences of the
   samples, r̈ extrapolated linearly from its last two values to t + T/2 (the reference is known
   one tick ahead only); the derivatives of d_f come from the filter's state. No exact discrete
   inverse is taken: the ZOH model's sampling zero near −1 would make the drive alternate, and
   with several modes G₀ has lightly damped zeros (the anti-resonances between the modes) that an
   exact inverse would turn into poles.

   *The coefficients.* (sI − A)⁻¹ = −Σ_k s^k A^{−(k+1)}, so G₀(s) = C(sI − A)⁻¹B
   = −CA⁻¹B − CA⁻²B s − CA⁻³B s² − … = 1 − c₁s + c₂s² + O(s³) with
   c₁ = CA⁻²B, c₂ = −CA⁻³B (−CA⁻¹B = 1: unit static gain). Then 1/G₀ = 1 + a₁s + a₂s² + O(s³)
   with a₁ = c₁, a₂ = c₁² − c₂ (from (1 − c₁s + c₂s²)(1 + a₁s + a₂s²) = 1 + O(s³)). In closed
   form: mode i is 1/(1 + bᵢs + eᵢs²), bᵢ = 2ζᵢ/ωᵢ, eᵢ = 1/ωᵢ², = 1 − bᵢs + (bᵢ² − eᵢ)s² + …; the
   modal sum is 1 − βs + γs² with β = Σ rᵢbᵢ, γ = Σ rᵢ(bᵢ² − eᵢ); its inverse 1 + βs + (β² − γ)s²;
   the lag multiplies the inverse by (1 + sτ) (its exact inverse), truncated at s²:

       a₁ = τ + Σ rᵢ·2ζᵢ/ωᵢ,
       a₂ = Σ rᵢ/ωᵢ² + (Σ rᵢbᵢ)² − Σ rᵢbᵢ² + τ·Σ rᵢbᵢ

   (``inverse_coefficients``; the moments above are its check). One mode without a lag:
   a₁ = 2ζ/ω, a₂ = 1/ω², the mode's exact inverse. What the truncation leaves is a₃r⃛ + …: with
   a lag, a₃ ≈ τ·a₂ (3·10⁻¹⁴ s³ for 10 µs on the two-mode stage of docs/control.md, 0.3 nm of
   force at the smoothed triangle's 10¹³ nm/s³ of jerk); without one, a₃ = 0 for one mode and
   of order ζ/ω³ for several (−1·10⁻¹⁵ s³ there).
4. **Damping of the internal model.** What the one-tick preview leaves wrong in F* (a corner's
   r̈ is seen up to T/2 + r late) excites the modes, which ring for 1/(ζᵢωᵢ) (2 ms at 2.5 kHz,
   ζ = 0.03) and, on a scan whose harmonics meet a mode, build up. The model's own state ŝ_k
   (at t, noise-free: it is the model run on the applied drive) is fed back against the
   reference's state, F* −= K(ŝ_k − x_ref(t)). The reference's state is the state G₀'s model has
   while its output follows r under the drive F* = r + a₁ṙ + a₂r̈: with x = X0 r + X1 ṙ + X2 r̈ + …
   in ẋ = Ax + BF and the powers of the derivatives matched, X0 = −A⁻¹B (the state at rest),
   X1 = A⁻¹(X0 − a₁B), X2 = A⁻¹(X1 − a₂B) (and CX1 = CX2 = 0 are exactly the conditions that
   define a₁, a₂). One mode: X0 = [1, 0], X1 = [0, 1/ω], X2 = 0 — [r, ṙ/ω], as before; with
   several modes or a lag X2 ≠ 0, and leaving it out would have the feedback oppose the
   feedforward's a₂r̈ at every corner. K places the poles of Φ − ΓK: the *dominant* mode's pair at
   a mode of the same ωᵢ and damping ratio ζ_c (default 0.7), every other pole kept
   (``damping_gains``: Ackermann's formula on the dominant mode's states and, with a lag, the lag
   that drives it — no other state feeds them, so the other modes' poles stay where they are and
   the formula works on at most 3 states, far from the ill-conditioning of a Krylov matrix of 9;
   single input, so K is the unique gain with these poles). The dominant mode is the one with the
   largest |rᵢ|/ζᵢ (``dominant_mode``; ties: the lowest frequency): its resonance peak |rᵢ|/(2ζᵢ)
   is the largest gain from a force error to the position, it rings the most, and the scan's
   harmonics that meet it are amplified most — the lowest-frequency mode is the usual answer, but
   a weak low mode (small residue) would be damped in place of the one that rings. The plant
   itself is driven open loop by this F: the gain is on the model, so it costs no noise and no
   robustness.
5. **Inversion.** Newton steps on the model's branch for Δx with F(x + Δx) = F* (as ``fl_step``);
   u = Δx/T.

With an exact model, d is the sensor noise and the drive is feedforward. With a model error the
loop is y − y_m = (1 − 𝓛)·(output error), stable while |𝓛(jω)|·|P/M − 1|(jω) < 1 (the relative
error of the linear part; the IMC bound): λ = ω/2 of the dominant mode gives |𝓛(jω)| = 1/5 there
and less at every higher mode (𝓛 rolls off as (λ/ω)²), where a few per cent of frequency make the
relative error of order one.

Missed ticks: when the loop missed ticks (t_s − the last call's t_s is k > 1 periods), the drive
was held over them while the stage went on moving: the internal model is advanced over the k − 1
missed ticks with the drive held, and the reference's second difference, whose samples are no
longer one tick apart, restarts from zero instead of an impulse.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numba as nb
import numpy as np
from scipy.linalg import expm

from piezod.model import kernels
from piezod.model.dynamic import StageMode, as_modes, continuous, discretize

# constants c[...]
(M_LAMDT, M_M, M_GFLOOR, M_RTOL, M_KY, M_KZ, M_A2, M_A1, M_DT, M_LAM, M_POSFRAC, M_LAM2,
 M_ACCFRAC, M_NOWFRAC, M_NS, M_MEMO) = range(16)
M_N = M_MEMO + kernels.MEMO_LEN  # M_MEMO: the observer's z-scale memo (kernels.advance_memo), kept by the kernel
# state s[...]: the scalars, then the model's n states from MS_S
(MS_Z, MS_XOBS, MS_HEAD, MS_D, MS_DF, MS_VF, MS_YMPREV, MS_FLAST, MS_ACCPREV, MS_TLAST,
 MS_S) = range(11)
# matrices mats[...] (3, N, N), N = max(n, 2): Φ, Φ_r (n × n), the mismatch filter's Φ_f (2 × 2)
X_PHI, X_PHIR, X_PHIF = range(3)
# vectors vecs[...] (8, N): Γ, Γ_r, C (n), Γ_f (2), the damping gain K and the reference's state X0, X1, X2 (n)
V_GAM, V_GAMR, V_C, V_GAMF, V_K, V_X0, V_X1, V_X2 = range(8)

NEWTON_STEPS = 4
MAX_CATCHUP_TICKS = 1_000_000  # a stall longer than this (100 s at 10 kHz): the modes have long settled
DEFAULT_LAMBDA_OVER_OMEGA = 0.5  # λ = ω/2 of the dominant mode: |𝓛(jω)| = 1/5 (docs/control.md)
DEFAULT_MODE_DAMPING_RATIO = 0.7  # the internal model's dominant mode, damped about the reference
MAX_CTRB_CONDITION = 1e10  # the damping's Ackermann matrix (≤ 3 states): refused above this


@nb.njit(cache=True, inline="always")
def periods_since(t_last, t_s, dt):
    """The loop's periods from the last call's tick time t_last to this one's t_s [s]: 1 when
    there was no last call (t_last NaN) or no tick was missed, at most MAX_CATCHUP_TICKS (a float)."""
    if t_last == t_last:
        g = math.floor((t_s - t_last) / dt + 0.5)
        if g > 1.0:
            return min(g, float(MAX_CATCHUP_TICKS))
    return 1.0


@nb.njit(cache=True, inline="always")
def invert_hysteresis(p, z, x_applied, f_des, ky, kz, gfloor, rtol, memo, at):
    """The voltage increment Δx [V] with F(x + Δx) = f_des [nm], F = κx·x + κz·z(x) the model's
    hysteresis output from (x_applied, z): Newton steps on the model's branch, g = ∂F/∂x (seed
    eq. 6's correct g, branch sgn(Δx)) floored at ``gfloor``, each step evaluated with the exact
    model (shared by ``fl_step`` and ``fl_mode_step``); memo[at:]: the law's z-scale memo
    (``kernels.advance_memo``)."""
    dx = 0.0
    rem = f_des - (ky * x_applied + kz * z)
    zt = z
    for _ in range(NEWTON_STEPS):
        if abs(rem) <= 1e-9 * (1.0 + abs(f_des)):
            break
        direction = 1.0 if (dx if dx != 0.0 else rem) > 0.0 else -1.0
        # |ẑ|^(n−1) once a tick: the first step's slope and every step's advance start from ẑ
        g = ky + kz * (kernels.slope_memo(p, memo, at, zt, direction) if zt == z else kernels.slope(p, zt, direction))
        if g < gfloor:
            g = gfloor
        dx += rem / g
        zt = kernels.advance_memo(p, memo, at, z, dx, rtol)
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


def _modes(modes) -> tuple[StageMode, ...]:
    return as_modes(modes) if isinstance(modes, StageMode) else as_modes(None, tuple(modes))


def inverse_coefficients(lag_s: float, modes: StageMode | Sequence[StageMode]) -> tuple[float, float]:
    """(a₁ [s], a₂ [s²]) of the second-order Taylor inverse 1/G₀(s) ≈ 1 + a₁s + a₂s² of the linear
    part without its delay (module docstring, step 3): a₁ = τ + Σ rᵢbᵢ,
    a₂ = Σ rᵢeᵢ + (Σ rᵢbᵢ)² − Σ rᵢbᵢ² + τ Σ rᵢbᵢ, bᵢ = 2ζᵢ/ωᵢ, eᵢ = 1/ωᵢ² (one mode: 2ζ/ω, 1/ω²)."""
    ms = _modes(modes)
    beta = 0.0
    e_sum = 0.0
    b2_sum = 0.0
    for m in ms:
        w = m.omega_rad_s
        b = 2.0 * m.damping_ratio / w
        beta += m.residue * b
        e_sum += m.residue * (1.0 / (w * w))
        b2_sum += m.residue * (b * b)
    tau = float(lag_s) if lag_s > 0 else 0.0
    return tau + beta, e_sum + (beta * beta - b2_sum) + tau * beta


def dominant_mode(modes: StageMode | Sequence[StageMode]) -> int:
    """The index of the mode the internal model's damping and λ's default are taken from: the
    largest |rᵢ|/ζᵢ (its resonance peak |rᵢ|/(2ζᵢ) above the static gain; the mode that rings
    most), ties to the lowest frequency (module docstring, step 4)."""
    ms = _modes(modes)
    if not ms:
        raise ValueError("no modes")
    return min(range(len(ms)), key=lambda i: (-abs(ms[i].residue) / ms[i].damping_ratio, ms[i].frequency_hz))


def reference_state(A: np.ndarray, B: np.ndarray, a1: float, a2: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """X0, X1, X2 (n,): the state of ẋ = Ax + BF whose output follows r under F = r + a₁ṙ + a₂r̈,
    x ≈ X0 r + X1 ṙ + X2 r̈ (module docstring, step 4): X0 = −A⁻¹B, X1 = A⁻¹(X0 − a₁B),
    X2 = A⁻¹(X1 − a₂B)."""
    x0 = -np.linalg.solve(A, B)
    x1 = np.linalg.solve(A, x0 - a1 * B)
    x2 = np.linalg.solve(A, x1 - a2 * B)
    return x0, x1, x2


def damping_gains(phi: np.ndarray, gam: np.ndarray, omega_rad_s: float, zeta_closed: float,
                  dt_s: float, states: Sequence[int] | None = None) -> np.ndarray:
    """K (n,) placing the eigenvalues of Φ − ΓK: a mode's pair at exp(s·dt_s), s the poles of a
    mode of ω [rad/s] and damping ratio zeta_closed, every other eigenvalue of Φ kept (Ackermann's
    formula on the ZOH model).

    states: the states K acts on (default: all of them, a lone mode's two); the last two are the
    mode's, any before them (a lag's) drive it and keep their poles. No other state may feed them
    (Φ[states, others] = 0 to 1e-12, and the mode none of the ones before it: as ``continuous`` lays out a
    lag that drives the modes, which drive nothing), so that the eigenvalues of Φ − ΓK are those
    of the subsystem's Φ_S − Γ_S K_S and of the rest of Φ, unchanged. ValueError when the
    subsystem is ill-conditioned (its controllability matrix's condition number above
    ``MAX_CTRB_CONDITION``) or the poles are not where they should be."""
    phi = np.asarray(phi, dtype=float)
    gam = np.asarray(gam, dtype=float)
    n = phi.shape[0]
    S = np.arange(n) if states is None else np.asarray(states, dtype=int)
    ns = S.size
    if ns < 2:
        raise ValueError("damping_gains: the mode needs its two states")
    others = np.setdiff1d(np.arange(n), S)
    pre = S[:-2]
    tol = 1e-12 * float(np.max(np.abs(phi)))
    feeds = [phi[np.ix_(S, others)]] if others.size else []
    if pre.size:
        feeds.append(phi[np.ix_(pre, S[-2:])])
    if any(np.any(np.abs(f) > tol) for f in feeds):
        raise ValueError("damping_gains: the mode's states are fed by states the gain does not act on")
    ps = phi[np.ix_(S, S)]
    gs = gam[S]
    w, zc = omega_rad_s, zeta_closed
    zp = np.exp(np.roots([1.0, 2.0 * zc * w, w * w]) * dt_s)
    a1 = -float(np.real(zp[0] + zp[1]))
    a2 = float(np.real(zp[0] * zp[1]))
    char = ps @ ps + a1 * ps + a2 * np.eye(ns)  # the mode's pair, …
    kept = np.linalg.eigvals(phi[np.ix_(pre, pre)]) if pre.size else np.zeros(0)
    for lam_k in kept:  # … and the poles of the states that drive it, kept
        char = char @ (ps - np.real(lam_k) * np.eye(ns))
    cols = [gs]
    for _ in range(ns - 1):
        cols.append(ps @ cols[-1])
    ctrb = np.column_stack(cols)
    cond = float(np.linalg.cond(ctrb))
    if not (math.isfinite(cond) and cond < MAX_CTRB_CONDITION):
        raise ValueError(f"damping_gains: the mode's subsystem is ill-conditioned (condition number {cond:.3g})")
    e_last = np.zeros(ns)
    e_last[-1] = 1.0
    ks = e_last @ np.linalg.solve(ctrb, np.eye(ns)) @ char
    k = np.zeros(n)
    k[S] = ks
    # the check: the subsystem's poles where they were asked for, the others untouched
    want = np.concatenate([zp, kept])
    got = np.linalg.eigvals(ps - np.outer(gs, ks))
    err = max(float(np.min(np.abs(got - z))) for z in want)
    if not err < 1e-6:
        raise ValueError(f"damping_gains: the poles were placed {err:.3g} off")
    return k


@nb.njit(cache=True, inline="always")
def observe_z(p, s, i_z, i_xobs, x_applied, rtol, memo, at):
    """The hysteresis observer, shared by both FL laws: ẑ advanced along the voltage applied since
    the last tick, dz/dx of the Bouc–Wen model (kernels.advance_memo on memo[at:], to rtol), kept where the step
    fails (NaN); s[i_xobs] remembers the voltage it was advanced to [V]. Returns ẑ."""
    dxa = x_applied - s[i_xobs]
    if dxa != 0.0:
        zn = kernels.advance_memo(p, memo, at, s[i_z], dxa, rtol)
        if zn == zn:
            s[i_z] = zn
        s[i_xobs] = x_applied
    return s[i_z]


@nb.njit(cache=True, inline="always")
def _advance_model(mats, vecs, hist, s, n, col, F):
    """hist[:, col] = (s_{k−1}, F_k); s = Φ s_{k−1} + Γ F_k (the model's state from MS_S)."""
    for q in range(n):
        hist[q, col] = s[MS_S + q]
    hist[n, col] = F
    for i in range(n):
        v = 0.0
        for q in range(n):
            v += mats[X_PHI, i, q] * hist[q, col]
        v += vecs[V_GAM, i] * F
        s[MS_S + i] = v


@kernels.loop_kernel
def fl_mode_step(p, c, s, mats, vecs, hist, y, ym, ym_next, x_applied, t_s):
    """One tick of the FL law with the linear part compensated; returns Δx [V]. See the module
    docstring.

    t_s [s]: the tick's time. When the loop missed ticks (t_s − the last call's t_s is k > 1 periods),
    the drive was held over them while the stage went on moving: the internal model is advanced
    over the k − 1 missed ticks with the drive held, and the reference's second difference, whose
    samples are no longer one tick apart, restarts from zero instead of an impulse."""
    ky = c[M_KY]
    kz = c[M_KZ]
    rtol = c[M_RTOL]
    z = observe_z(p, s, MS_Z, MS_XOBS, x_applied, rtol, c, M_MEMO)
    F = ky * x_applied + kz * z
    n = int(c[M_NS])
    R = hist.shape[1]
    gap = int(periods_since(s[MS_TLAST], t_s, c[M_DT]))
    s[MS_TLAST] = t_s
    head = int(s[MS_HEAD])
    if gap > 1:
        for _ in range(gap - 1):  # the missed ticks: F held, the model moving on
            _advance_model(mats, vecs, hist, s, n, head % R, F)
            head += 1
        s[MS_YMPREV] = ym - (ym_next - ym)  # the reference's curvature restarts at 0 after the gap
        s[MS_ACCPREV] = math.nan
    # the model over the last tick (F held), and the reading it predicts for now
    _advance_model(mats, vecs, hist, s, n, head % R, F)
    j = (head - int(c[M_M])) % R
    fj = hist[n, j]
    pred = 0.0
    for i in range(n):
        v = 0.0
        for q in range(n):
            v += mats[X_PHIR, i, q] * hist[q, j]
        v += vecs[V_GAMR, i] * fj
        pred += vecs[V_C, i] * v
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
    f_des = (pos - df_new) + c[M_A1] * (rate_mid - vf_new) + c[M_A2] * (acc - af)
    # damp the model about the reference's state at t (noise-free: the model's own state)
    nowfrac = c[M_NOWFRAC]
    pos_now = ym + nowfrac * (ym_next - ym) - df_new
    rate_now = rate + (nowfrac - 0.5) * dt * acc_k - vf_new
    acc_now = acc_k + nowfrac * (acc_k - acc_prev) - af
    fb = 0.0
    for i in range(n):
        ki = vecs[V_K, i]
        if ki != 0.0:
            fb += ki * (s[MS_S + i] - vecs[V_X0, i] * pos_now - vecs[V_X1, i] * rate_now - vecs[V_X2, i] * acc_now)
    f_des -= fb
    s[MS_FLAST] = f_des
    dx = invert_hysteresis(p, z, x_applied, f_des, ky, kz, c[M_GFLOOR], rtol, c, M_MEMO)
    s[MS_HEAD] = head + 1
    return dx


class ModeCompensation:
    """The constants, state and histories of ``fl_mode_step`` for one profile and loop period.

    modes: the identified modes (one ``StageMode`` or a sequence of 1–4); lag_s [s]: the lag τ
    before them (0: none); delay_s [s]: the sensor latency L; lam_per_s [1/s]: the mismatch
    filter's rate λ; pos_lead_s, acc_lead_s [s]: how far past the sampled reference y_m(t − r)
    the position and r̈ are taken (default T/2 + r: half a tick after the write, as the hold
    delays by T/2); damping_ratio_closed: ζ_c of the internal model's dominant mode, damped.

    After construction: ``n`` states, ``a1``, ``a2`` (the inverse), ``dominant`` (the index of the
    damped mode), ``k`` (the gain, (n,)), ``x0``, ``x1``, ``x2`` (the reference's state).
    """

    def __init__(self, p_arr: np.ndarray, ky: float, kz: float, gfloor: float,
                 modes: StageMode | Sequence[StageMode], delay_s: float, dt_s: float, lam_per_s: float,
                 pos_lead_s: float | None = None, acc_lead_s: float | None = None,
                 damping_ratio_closed: float = DEFAULT_MODE_DAMPING_RATIO, lag_s: float = 0.0) -> None:
        ms = _modes(modes)
        if not ms:
            raise ValueError("ModeCompensation needs at least one mode")
        lag = float(lag_s) if lag_s > 0 else 0.0
        A, B, _ = continuous(lag, modes=ms)
        disc = discretize(dt_s, lag, delay_s=delay_s, modes=ms)
        n = A.shape[0]
        N = max(n, 2)
        r = delay_s - disc.m * dt_s
        if r < 0:
            r = 0.0
        self.sample_offset_s = r
        self.modes = ms
        self.lag_s = lag
        self.n = n
        self.a1, self.a2 = inverse_coefficients(lag, ms)
        self.dominant = dominant_mode(ms)
        off = 1 if lag > 0 else 0
        mode_states = [off + 2 * self.dominant, off + 2 * self.dominant + 1]
        self.k = damping_gains(disc.phi, disc.gam, ms[self.dominant].omega_rad_s, damping_ratio_closed, dt_s,
                               states=([0] if lag > 0 else []) + mode_states)
        self.x0, self.x1, self.x2 = reference_state(A, B, self.a1, self.a2)
        lead = 0.5 * dt_s + r if pos_lead_s is None else pos_lead_s
        self.p = p_arr
        self.c = np.zeros(M_N)
        self.c[M_LAMDT] = lam_per_s * dt_s
        self.c[M_M] = disc.m
        self.c[M_GFLOOR] = gfloor
        self.c[M_RTOL] = kernels.LOOP_RTOL
        self.c[M_KY] = ky
        self.c[M_KZ] = kz
        self.c[M_A2] = self.a2
        self.c[M_A1] = self.a1
        self.c[M_DT] = dt_s
        self.c[M_LAM] = lam_per_s
        self.c[M_LAM2] = lam_per_s * lam_per_s
        self.c[M_POSFRAC] = lead / dt_s
        self.c[M_ACCFRAC] = (lead if acc_lead_s is None else acc_lead_s) / dt_s
        self.c[M_NOWFRAC] = r / dt_s
        self.c[M_NS] = n
        phif, gamf = filter_matrices(lam_per_s, dt_s)
        self.mats = np.zeros((3, N, N))
        self.mats[X_PHI, :n, :n] = disc.phi
        self.mats[X_PHIR, :n, :n] = disc.phi_r
        self.mats[X_PHIF, :2, :2] = phif
        self.vecs = np.zeros((8, N))
        self.vecs[V_GAM, :n] = disc.gam
        self.vecs[V_GAMR, :n] = disc.gam_r
        self.vecs[V_C, :n] = disc.c
        self.vecs[V_GAMF, :2] = gamf
        self.vecs[V_K, :n] = self.k
        self.vecs[V_X0, :n] = self.x0
        self.vecs[V_X1, :n] = self.x1
        self.vecs[V_X2, :n] = self.x2
        self.rest = disc.rest.copy()
        self.s = np.zeros(MS_S + n)
        self.s_floats = self.s.data.cast("B").cast("d")  # read per tick as Python floats
        self.hist = np.zeros((n + 1, disc.m + 2))

    def reset(self, z0: float, x0_v: float, y0_nm: float) -> None:
        f0 = self.c[M_KY] * x0_v + self.c[M_KZ] * z0
        s = self.s
        n = self.n
        s[:] = 0.0
        s[MS_Z] = z0
        s[MS_XOBS] = x0_v
        s[MS_D] = (y0_nm - f0) if math.isfinite(y0_nm) else 0.0
        s[MS_YMPREV] = math.nan
        s[MS_ACCPREV] = math.nan
        s[MS_TLAST] = math.nan
        s[MS_S:MS_S + n] = self.rest * f0
        s[MS_FLAST] = f0
        self.hist[:n, :] = (self.rest * f0)[:, None]
        self.hist[n, :] = f0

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
