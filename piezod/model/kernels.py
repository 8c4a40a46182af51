r"""Compiled (numba) kernels for the Bouc–Wen model of seed eq. (1), stepped over voltage.

Rate independence (docs/science.md#rate-independence): dividing eq. (1) by ẋ = u with s = sgn(u),

.. math::

    \frac{dz}{dx} = f_s(z) = D^{-1}\,\bigl(A - (\beta s\,\mathrm{sgn}(z) + \gamma)\,|z|^n\bigr),

so z is a function of the voltage *path*, not of its speed. Every kernel advances z over a
voltage increment h = x[i] − x[i−1] (V); time never enters.

* n = 1: on a monotone segment f_s is linear in z between sign changes of z, and the step is
  the exact solution z(x+h) = z·e^{a} + A (h/D) φ1(a), a = −c h/D, c = βs + γ sgn(z),
  φ1(a) = (e^a − 1)/a, with the zero crossing of z located in closed form. Exact for any D > 0:
  Table 1's D = 1.7339e-6 gives e^{a} → 0, i.e. z → A/c, with no step-size limit.
* n > 1: exponential Rosenbrock–Euler sub-steps z⁺ = z + η φ1(ηJ) f_s(z), J = ∂f_s/∂z
  (exact for n = 1, L-stable for stiff D), with step doubling for the local error estimate,
  Richardson extrapolation, and a step-size controller that keeps the local error below
  ``rtol · z_char`` per sub-step (z_char: the largest of z0, z1, |z(0)|, 1).

A state with |z| > ESCAPE_FACTOR · z_char, or a non-finite one, is a finite escape: the kernel
stops there and reports the sample index; it never writes inf or NaN.

Parameter layout of every kernel: float64 array [alpha, k, D, A, beta, gamma, n].
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

ESCAPE_FACTOR = 1e6
MAX_SUBSTEPS_PER_SAMPLE = 200_000
# The servo loop's Bouc–Wen steps (n > 1): the FL observer and its Newton steps, and the sim's
# twin. Local error ≤ LOOP_RTOL · z_char per sub-step. Measured against DOP853 at rtol 1e-13 on
# the sim's plate (n = 1.1) at 10 kHz, sines of 2.7 V / 50 Hz, 20 V / 50 Hz and 60 V / 5 Hz over
# three periods: max |z − z_ref| 1.4e-6 … 1.6e-6, i.e. ≤ 1e-5 nm of position (κz = 5.95 nm);
# FL's observer on the paper's trapezoid (voltage steps up to 2 V a tick): 2.4e-5, 1.4e-4 nm.
# Both are far under the MSN-400 emulator's 0.01 nm resolution and 1/3 nm RMS noise. rtol 1e-8
# (an offline simulation's default, simulate.DEFAULT_RTOL) gives 2e-8 in 2–3 sub-steps a step
# (up to 55) where 1e-6 takes ~1.1 (up to 17): the sim's tick 1.39 -> 1.11 µs
# (docs/model.md#the-loops-tolerance).
LOOP_RTOL = 1e-6

# The decorator of a kernel the servo loop calls from Python every tick. Numba's runtime (NRT)
# wraps each array argument of a call in a 48-byte "meminfo" it mallocs and frees again, every
# call; a kernel that allocates no array itself can be compiled without the runtime
# (``_nrt=False``, numba's own flag for code that needs none), and then a call allocates nothing
# (tests/unit/runtime/test_loop_allocations.py). Such a kernel cannot create arrays.
# numba takes its private options as **options at run time; its stubs list only the public ones
loop_kernel = nb.njit(cache=True, _nrt=False)  # type: ignore[call-overload]


@nb.njit(cache=True, inline="always")
def _phi1(a):
    """φ1(a) = (e^a − 1)/a, continuous at a = 0."""
    if abs(a) < 1e-10:
        return 1.0 + 0.5 * a
    return math.expm1(a) / a


@nb.njit(cache=True)
def z_scale(p, z_init):
    """z_char = max(z0, z1, |z(0)|, 1): the size against which tolerances and escape are measured."""
    A, beta, gamma, n = p[3], p[4], p[5], p[6]
    zc = max(1.0, abs(z_init))
    r0 = A / (beta + gamma)
    if r0 > 0.0:
        zc = max(zc, r0 if n == 1.0 else r0 ** (1.0 / n))  # x**1 is x, exactly: no pow on the loop's path
    if gamma != beta:
        r1 = A / (gamma - beta)
        if r1 > 0.0:
            zc = max(zc, r1 if n == 1.0 else r1 ** (1.0 / n))
    return zc


@nb.njit(cache=True)
def advance_linear(z, h, A, beta, gamma, D):
    """Exact z after a voltage increment h [V] for n = 1 (closed form, any D > 0)."""
    if h == 0.0:
        return z
    s = 1.0 if h > 0.0 else -1.0
    r = h
    for _ in range(3):  # a monotone segment crosses z = 0 at most once
        if z > 0.0:
            sz = 1.0
        elif z < 0.0:
            sz = -1.0
        elif A == 0.0:
            return 0.0
        else:
            sz = s if A > 0.0 else -s  # at z = 0, dz/dx = A/D decides the side
        c = beta * s + gamma * sz
        a = -c * r / D
        if a > 0.0:
            # z moves away from the fixed point A/c: the fixed-point form keeps z = A/c exact
            # and lets an escape become ±inf (never NaN), caught by the caller
            d = z - A / c
            if d == 0.0:
                return z
            z_new = A / c + d * math.exp(a)
        else:
            em1 = math.expm1(a)  # one transcendental: e^a = 1 + em1, φ1(a) = em1/a
            phi = em1 / a if a != 0.0 else 1.0
            z_new = z * (1.0 + em1) + A * (r / D) * phi
        if z_new * sz >= 0.0:
            return z_new
        # z reaches 0 inside the step: solve 0 = z e^{a0} + A (r0/D) φ1(a0) for r0
        if c == 0.0:
            r0 = -z * D / A
        else:
            r0 = (D / c) * math.log1p(-c * z / A)
        r -= r0
        z = 0.0
        if r * s <= 0.0:
            return 0.0
    return z


@nb.njit(cache=True, inline="always")
def _rhs(z, s, A, beta, gamma, D, n):
    """f_s(z) = dz/dx and J = ∂f_s/∂z for n > 1."""
    return _rhs_p(z, s, A, beta, gamma, D, n, abs(z) ** (n - 1.0) if z != 0.0 else 0.0)


@nb.njit(cache=True, inline="always")
def _rhs_p(z, s, A, beta, gamma, D, n, p):
    """``_rhs`` with p = |z|^(n−1) given (any value when z = 0)."""
    az = abs(z)
    if az == 0.0:
        return A / D, 0.0
    sz = 1.0 if z > 0.0 else -1.0
    c = beta * s * sz + gamma
    f = (A - c * p * az) / D
    J = -n * p * sz * c / D
    return f, J


@nb.njit(cache=True)
def advance_general(z, h, A, beta, gamma, D, n, tol, eta, z_limit, need_eta=True, pz=-1.0):
    """z after a voltage increment h [V] for any n ≥ 1 by adaptive exponential sub-steps.

    ``eta`` is the sub-step hint [V] carried between samples. Returns (z, eta, status) with
    status 0 ok, 1 escaped (|z| > z_limit or non-finite). need_eta False (a caller that drops the
    hint, as ``advance``): the last sub-step's controller factor, a pow, is not computed and the
    eta returned is the last sub-step's; z is the same bit for bit. pz ≥ 0: |z|^(n−1) of the z
    given, known to the caller (``advance_memo``); a sub-step retried from the same z reuses its
    pow too.
    """
    if h == 0.0:
        return z, eta, 0
    s = 1.0 if h > 0.0 else -1.0
    remaining = abs(h)
    if not eta > 0.0:
        eta = remaining
    zp = z  # the z whose |z|^(n−1) pz is (when pz ≥ 0)
    for _ in range(MAX_SUBSTEPS_PER_SAMPLE):
        last = eta >= remaining
        if last:
            eta = remaining
        hs = s * eta
        if pz < 0.0 or z != zp:  # |z|^(n−1) of this z, once
            zp = z
            pz = abs(z) ** (n - 1.0) if z != 0.0 else 0.0
        f0, J0 = _rhs_p(z, s, A, beta, gamma, D, n, pz)
        z_full = z + hs * _phi1(hs * J0) * f0
        z_half = z + 0.5 * hs * _phi1(0.5 * hs * J0) * f0
        f1, J1 = _rhs(z_half, s, A, beta, gamma, D, n)
        z_two = z_half + 0.5 * hs * _phi1(0.5 * hs * J1) * f1
        err = abs(z_two - z_full)
        if not math.isfinite(err):
            if abs(z) > 0.5 * z_limit:
                return z, eta, 1
            eta *= 0.2
            continue
        if last and not need_eta and err <= tol:  # the accepted last sub-step, as below, without its factor
            z = z_two + (z_two - z_full) / 3.0
            return (z, eta, 0) if abs(z) <= z_limit else (z, eta, 1)
        factor = 4.0 if err == 0.0 else min(4.0, max(0.2, 0.9 * (tol / err) ** (1.0 / 3.0)))
        if err <= tol:
            z = z_two + (z_two - z_full) / 3.0  # Richardson: the scheme is order 2
            if not abs(z) <= z_limit:
                return z, eta, 1
            if last:
                return z, max(eta * factor, 1e-300), 0
            remaining -= eta
        eta *= factor
    return z, eta, 1


@nb.njit(cache=True)
def simulate_into(p, x, z_init, rtol, y_out, z_out):
    """Simulate one parameter set over the voltage path x [V], shape (N,), into y_out [nm], z_out.

    Returns −1, or the first sample index at which z escaped; from there on the outputs hold
    the last bounded sample.
    """
    alpha, k, D, A, beta, gamma, n = p[0], p[1], p[2], p[3], p[4], p[5], p[6]
    ky = alpha * k
    kz = (1.0 - alpha) * D * k
    zc = z_scale(p, z_init)
    z_limit = ESCAPE_FACTOR * zc
    tol = rtol * zc
    z = z_init
    z_out[0] = z
    y_out[0] = ky * x[0] + kz * z
    eta = 0.0
    linear = n == 1.0
    for i in range(1, x.shape[0]):
        h = x[i] - x[i - 1]
        if linear:
            z = advance_linear(z, h, A, beta, gamma, D)
            status = 0 if abs(z) <= z_limit else 1
        else:
            z, eta, status = advance_general(z, h, A, beta, gamma, D, n, tol, eta, z_limit)
        if status != 0:
            for j in range(i, x.shape[0]):
                z_out[j] = z_out[i - 1]
                y_out[j] = y_out[i - 1]
            return i
        z_out[i] = z
        y_out[i] = ky * x[i] + kz * z
    return -1


@nb.njit(cache=True, parallel=True)
def simulate_batch_into(P, x, z_init, rtol, y_out, z_out, escape_out):
    """Many parameter sets P, shape (M, 7), over one path x, shape (N,); parallel over M."""
    for j in nb.prange(P.shape[0]):
        escape_out[j] = simulate_into(P[j], x, z_init[j], rtol, y_out[j], z_out[j])


@nb.njit(cache=True, inline="always")
def _advance_scaled(p, zc, z, h, rtol, pz):
    D, A, beta, gamma, n = p[2], p[3], p[4], p[5], p[6]
    if n == 1.0:
        z = advance_linear(z, h, A, beta, gamma, D)
        status = 0 if abs(z) <= ESCAPE_FACTOR * zc else 1
    else:
        z, _, status = advance_general(z, h, A, beta, gamma, D, n, rtol * zc, 0.0, ESCAPE_FACTOR * zc, False, pz)
    return z if status == 0 else np.nan


@loop_kernel
def advance(p, z, h, rtol):
    """One observer step: z after a voltage increment h [V]; NaN if z escapes."""
    return _advance_scaled(p, z_scale(p, z), z, h, rtol, -1.0)


# advance_memo's memo: the 7 parameters it is of, z_scale(p, 0), then a z magnitude |z| and
# |z|^(n−1) (NaN: none)
MEMO_LEN = 10
_M_ZFLOOR, _M_AZ, _M_POW = 7, 8, 9


@nb.njit(cache=True, inline="always")
def z_floor(p, memo, at):
    """z_scale(p, 0) — max(1, z0, z1), z0 = (A/(β+γ))^(1/n), z1 = (A/(γ−β))^(1/n), two pows
    for n ≠ 1 — remembered in memo[at : at + MEMO_LEN] with the parameters it is of, and
    computed again whenever p differs from them (a new profile, a sim's parameter step): a memo
    cannot go stale. z_scale(p, z) = max(z_floor, |z|) exactly (both are the largest of the
    same numbers)."""
    same = True
    for i in range(7):
        if memo[at + i] != p[i]:  # a zeroed memo never matches a parameter set (k > 0)
            same = False
    if not same:
        for i in range(7):
            memo[at + i] = p[i]
        memo[at + _M_ZFLOOR] = z_scale(p, 0.0)
        memo[at + _M_AZ] = np.nan  # the pow below was of the old n
    return memo[at + _M_ZFLOOR]


@nb.njit(cache=True, inline="always")
def z_pow(p, memo, at, z):
    """|z|^(n−1) (n = p[6], 0 at z = 0), remembered in the memo for the last |z| asked (call
    ``z_floor`` first: it keeps the memo to p)."""
    az = abs(z)
    if az == 0.0:
        return 0.0
    if memo[at + _M_AZ] != az:
        memo[at + _M_AZ] = az
        memo[at + _M_POW] = az ** (p[6] - 1.0)
    return memo[at + _M_POW]


@nb.njit(cache=True, inline="always")
def advance_memo(p, memo, at, z, h, rtol):
    """``advance`` bit for bit, with memo[at : at + MEMO_LEN] (``z_floor``, ``z_pow``): the
    servo loop's observer and twin steps. For n ≠ 1, z_scale's two pows, the step controller's
    last one and |z|^(n−1) of a z already seen (the FL's Newton steps all start from one ẑ, which
    the next tick's observer step starts from again) were most of a step's cost."""
    zf = z_floor(p, memo, at)
    pz = z_pow(p, memo, at, z) if p[6] != 1.0 and h != 0.0 else -1.0
    return _advance_scaled(p, max(zf, abs(z)), z, h, rtol, pz)


@nb.njit(cache=True, inline="always")
def slope_memo(p, memo, at, z, s):
    """``slope`` bit for bit, |z|^(n−1) through the memo (``z_pow``)."""
    z_floor(p, memo, at)
    return _slope_p(p, z, s, z_pow(p, memo, at, z))


@nb.njit(cache=True)
def slope(p, z, s):
    """dz/dx along the direction s = ±1 of the voltage (seed eq. 1 divided by u):
    (A − β s |z|^(n−1) z − γ |z|^n)/D."""
    return _slope_p(p, z, s, abs(z) ** (p[6] - 1.0) if z != 0.0 else 0.0)


@nb.njit(cache=True, inline="always")
def _slope_p(p, z, s, zn1):
    """``slope`` with zn1 = |z|^(n−1) given (any value at z = 0: there |z|^(n−1) is 1 for n = 1,
    else 0)."""
    az = abs(z)
    if az == 0.0:
        zn1 = 1.0 if p[6] == 1.0 else 0.0
    return (p[3] - p[4] * s * zn1 * z - p[5] * zn1 * az) / p[2]
