"""The digital twin's per-tick kernels, compiled (numba): the envelope plant, the emulated MSN-400
vibrometer and its Gaussian noise, and the twin's read and write.

They live in the model, not in the sim driver (``piezod_sim``), because two callers run them: the
sim driver's Python ``read``/``write`` and the loop's compiled tick
(``piezod.runtime.compiled``), which runs every axis of a stage in one call — reading, the law,
the write — and may not import a driver package. A driver whose plant is this twin hands its
arrays to the tick (``piezod.driver.Driver.twin_arrays``); both paths then run the same
arithmetic on the same arrays, so a reading is the same bit for bit whichever took it. The
physics is the sim's (docs/sim.md): ``piezod_sim.plate`` has the model, the carrier-level kernel
and the set-up; this module the part a tick runs.

ps: the scalar state (float64, indices below); ring: the sensor's samples (rows R_X, R_Y, R_T,
R_TRUE); C: the envelope kernel's complex rows (C_A … C_G), shape (5, 2M); noise: a block of
standard normals and nstate its generator's state.

The noise (``piezod_sim.noise`` re-exports it) is drawn in compiled code so that the servo loop
that reads the sim allocates nothing (tests/unit/runtime/test_loop_allocations.py).

numpy's ``Generator.standard_normal(out=…)`` fills a block without a new array, but each call
still makes small Python objects (its argument and shape checks); numba's support for a
``Generator`` argument unboxes it into ~3 kB per call. The sim refills its noise block every
2 048 sensor samples, inside a tick, so it draws its own normals instead:

* **xoshiro256\\*\\*** (Blackman and Vigna, "Scrambled linear pseudorandom number generators",
  ACM TOMS 47(4), 2021): 256 bits of state in four uint64 words, period 2^256 − 1, seeded from
  the config's ``sensor.seed`` through numpy's ``SeedSequence`` (so nearby seeds give unrelated
  streams); a double in [0, 1) is the top 53 bits times 2^-53;
* **Marsaglia's polar method** (Marsaglia and Bray, SIAM Review 6(3), 1964): u, v uniform on
  (−1, 1), s = u² + v², kept when 0 < s < 1; u·f and v·f with f = sqrt(−2 ln s / s) are two
  independent standard normals.

The same seed gives the same noise, block after block (docs/sim.md: the sensor's seed).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from piezod.model import kernels
from piezod.model.kernels import loop_kernel

# ps: the scalar state shared by both kernels (float64 array)
T_PLANT, NEXT_K, FS, HEAD, NOISE_POS, NOISE_RMS, RESOLUTION, INV_GAIN, UREF_RE, UREF_IM, OFFSET_NM, \
    F_NM, N_CARRIER, FS_CARRIER, LATENCY, OUT_X, OUT_TRUE, OUT_T, COUPLED_NM, OUT_OWN, PHASE_S, \
    Z, X_V, POS_NM, READ_T, READ_TRUE, READ_OWN, KY, KZ, RANGE_NM, V_LO, V_HI, SIMPLE, STARTED, NOISE_END, \
    MEMO = range(36)
N_PS = MEMO + kernels.MEMO_LEN
# Z .. STARTED: the driver's own scalars, kept here so that a compiled tick (piezod_sim.fastio,
# piezod.runtime.compiled) and the Python methods share one store: Z the Bouc–Wen state, X_V the
# drive [V], POS_NM / READ_T / READ_TRUE / READ_OWN what the last read left (position_nm,
# measured_at_s, true_position_nm, own_position_nm), KY = αk, KZ = (1−α)Dk, RANGE_NM the sensor's
# range, V_LO / V_HI the voltage range, SIMPLE 1 when no fault, parameter step, coupling or carrier
# is in play (the path fastio compiles), STARTED 1 while started.
# NOISE_POS, NOISE_END: how many normals of the stream were used and drawn (the block holds
# NOISE_POS … NOISE_END − 1, normal m in slot m mod its size; ``top_up``).
# MEMO: sim_drive's memo of the Bouc–Wen z scale (kernels.advance_memo; refreshed by itself).
# ring rows
R_X, R_Y, R_T, R_TRUE = range(4)

NEED_NOISE = 1

# rows of the envelope kernel's complex array C, shape (5, 2M)
C_A, C_SLOPE, C_RES, C_E, C_G = range(5)

N_STATE = 4  # uint64 words of xoshiro256** state

_U53 = 1.0 / 9007199254740992.0  # 2^-53


def seed_state(seed: int | None) -> np.ndarray:
    """A generator state for ``fill_normal`` from an integer seed (None: fresh entropy)."""
    s = np.random.SeedSequence(seed).generate_state(N_STATE, np.uint64)
    if not s.any():  # the one state xoshiro cannot leave; SeedSequence gives it with probability 2^-256
        s[0] = 1
    return s


@loop_kernel
def _next_u64(s):
    """xoshiro256**: the next 64-bit output; advances the state s (uint64[4]) in place."""
    s0, s1, s2, s3 = s[0], s[1], s[2], s[3]
    x = s1 * np.uint64(5)
    result = ((x << np.uint64(7)) | (x >> np.uint64(57))) * np.uint64(9)
    t = s1 << np.uint64(17)
    s2 ^= s0
    s3 ^= s1
    s1 ^= s2
    s0 ^= s3
    s2 ^= t
    s3 = (s3 << np.uint64(45)) | (s3 >> np.uint64(19))
    s[0], s[1], s[2], s[3] = s0, s1, s2, s3
    return result


@loop_kernel
def fill_normal(s, out):
    """Fill out (float64) with standard normal samples from the generator state s (uint64[4])."""
    _fill_normal_range(s, out, 0, out.size)


@nb.njit(cache=True, inline="always")
def _fill_normal_range(s, out, i, n):
    """out[i:n] as ``fill_normal`` fills it (pairs: an even count draws what a whole block would)."""
    while i < n:
        u = 2.0 * (_next_u64(s) >> np.uint64(11)) * _U53 - 1.0
        v = 2.0 * (_next_u64(s) >> np.uint64(11)) * _U53 - 1.0
        q = u * u + v * v
        if q >= 1.0 or q == 0.0:
            continue
        f = math.sqrt(-2.0 * math.log(q) / q)
        out[i] = u * f
        if i + 1 < n:
            out[i + 1] = v * f
        i += 2


@loop_kernel
def top_up(s, noise, ps):
    """``_top_up`` for a Python caller (the sim driver's own advance): compiled without numba's
    runtime, so a call allocates nothing."""
    _top_up(s, noise, ps)


@nb.njit(cache=True, inline="always")
def _top_up(s, noise, ps):
    """Draw the normals the sensor used since the last call into their slots of the noise block,
    so that it again holds the next ``noise.size`` of the stream (NOISE_POS … NOISE_END; the
    block's size and both counts are even: a sample takes a pair). Called after every advance,
    it draws a tick's normals in the tick, ~20 at 10 kHz, where refilling the whole block once it
    ran out took 2 048 draws (~16 µs) in one tick in ~200: most of a 50 kHz period. The stream is
    the same normals in the same order (a pair's two draws never straddle two calls)."""
    size = noise.shape[0]
    end = ps[NOISE_END]
    want = ps[NOISE_POS] + size
    while end < want:
        i0 = int(end) % size
        n = min(int(want - end), size - i0)
        _fill_normal_range(s, noise, i0, i0 + n)
        end += n
    ps[NOISE_END] = end


@nb.njit(cache=True, inline="always")
def _record(ps, ring, noise, t_s, meas_re, meas_im):
    """Store one MSN-400 sample (noisy, quantized) taken at t_s into the ring."""
    head = int(ps[HEAD])
    j = head % ring.shape[1]
    pos = int(ps[NOISE_POS]) % noise.shape[0]
    x = meas_re + ps[OFFSET_NM]
    ps[OUT_OWN] = x
    coupled = ps[COUPLED_NM]
    if coupled != 0.0:  # skipped, not added as 0.0: without coupling the samples are bit for bit as before
        x = x + coupled
    xn = x + ps[NOISE_RMS] * noise[pos]
    yn = meas_im + ps[NOISE_RMS] * noise[pos + 1]
    res = ps[RESOLUTION]
    if res > 0.0:
        xn = res * math.floor(xn / res + 0.5)
        yn = res * math.floor(yn / res + 0.5)
    ring[R_X, j] = xn
    ring[R_Y, j] = yn
    ring[R_T, j] = t_s
    ring[R_TRUE, j] = x
    ps[NOISE_POS] += 2.0
    ps[HEAD] = head + 1



@nb.njit(cache=True, inline="always")
def _output(ps, ring):
    """Leave the sample ``LATENCY`` samples before the newest arrived one in OUT_X, OUT_TRUE, OUT_T.

    With a sampling phase r = ps[PHASE_S] > 0 (a stage's fractional latency L = m/f_s + r), sample k
    is taken at k/f_s − r and arrives at (k + m)/f_s, L later: the newest sample taken may not have
    arrived yet (a read off the sensor grid), and then the reading is one sample older. So a
    reading is always the newest sample taken at or before t − L (in (t − L − 1/f_s, t − L],
    exactly t − L on the grid)."""
    R = ring.shape[1]
    head = int(ps[HEAD]) - 1
    lat = int(ps[LATENCY])
    if ps[PHASE_S] > 0.0 and (ps[NEXT_K] - 1.0) / ps[FS] > ps[T_PLANT] + 1e-6 / ps[FS]:
        lat += 1
    j = max(head - lat, head - R + 1, 0) % R
    ps[OUT_X] = ring[R_X, j]
    ps[OUT_TRUE] = ring[R_TRUE, j]
    ps[OUT_T] = ring[R_T, j]


@nb.njit(cache=True, inline="always")
def _slack_s(ps):
    """A tick time and a sample time this close [s] are equal on paper: 1e-6 of a sensor period."""
    return 1e-6 * (1.0 / ps[FS])


@nb.njit(cache=True)
def _env_step(C, h, h_std, F):
    if abs(h - h_std) <= 1e-9 * h_std:
        for i in range(C.shape[1]):
            C[C_A, i] = C[C_E, i] * C[C_A, i] + C[C_G, i] * F
    else:
        for i in range(C.shape[1]):
            a = C[C_SLOPE, i]
            e = np.exp(a * h)
            C[C_A, i] = e * C[C_A, i] + (e - 1.0) / a * C[C_RES, i] * F


@kernels.loop_kernel
def envelope_advance(C, ps, ring, noise, t_to):
    """Advance the envelope plant to t_to [s], recording every sensor sample due on the way.

    C rows: A the pole envelopes (updated), a = p − jω, r the residues, and the exact
    one-sensor-sample step E = e^{ah}, G = (e^{ah} − 1)/a · r. Sensor sample k is taken at
    k/f_s − ps[PHASE_S] (0 but for a stage's fractional latency). Returns NEED_NOISE if the noise
    block ran out (``top_up`` and call again), else 0. The hot loop keeps the ring head and noise
    cursor in locals and writes them back once (same samples as ``_record``, fewer stores).
    """
    fs = ps[FS]
    h_std = 1.0 / fs
    phase = ps[PHASE_S]
    F = ps[F_NM]
    t = ps[T_PLANT]
    npoles = C.shape[1]
    rot = complex(ps[UREF_RE], -ps[UREF_IM]) * ps[INV_GAIN]
    slack = _slack_s(ps)
    k = ps[NEXT_K]
    head = int(ps[HEAD])
    pos = int(ps[NOISE_POS])  # the stream's count; its slot q in the block
    n_noise = noise.shape[0]
    q = pos % n_noise
    avail = int(ps[NOISE_END])
    R = ring.shape[1]
    j = head % R  # the ring slot of sample `head`, wrapped by hand below (an integer division a sample was ~15 ns)
    sigma = ps[NOISE_RMS]
    res = ps[RESOLUTION]
    offset = ps[OFFSET_NM]
    coupled = ps[COUPLED_NM]
    own = ps[OUT_OWN]
    status = 0
    while True:
        ts = k * h_std - phase
        if ts > t_to + slack:
            break
        if pos + 2 > avail:
            status = NEED_NOISE
            break
        acc = 0j
        if ts > t:
            # one sensor period exactly: the plant sits on sample k − 1's time (the same float it
            # was stepped to), or the two times are one period apart up to rounding. The first
            # test keeps long runs on this path: at 300 s, ts − t is off h_std by more than
            # 1e-9·h_std (ulp(300 s) ≈ 6e-14 s) and every sample took the exact step below
            # instead, six complex exponentials (a tick 2.6× the cost)
            if t == (k - 1.0) * h_std - phase or abs(ts - t - h_std) <= 1e-9 * h_std:
                for i in range(npoles):
                    v = C[C_E, i] * C[C_A, i] + C[C_G, i] * F
                    C[C_A, i] = v
                    acc += v
            else:
                _env_step(C, ts - t, h_std, F)
                for i in range(npoles):
                    acc += C[C_A, i]
            t = ts
        else:
            if ts >= t - slack:  # due with the plant's time on paper: taken then
                ts = t
            # else the rest sample s_0 = −phase < 0 before the first write: its own time
            for i in range(npoles):
                acc += C[C_A, i]
        m = rot * acc
        x = m.real + offset
        own = x
        if coupled != 0.0:
            x = x + coupled
        xn = x + sigma * noise[q]
        yn = m.imag + sigma * noise[q + 1]
        if res > 0.0:
            xn = res * math.floor(xn / res + 0.5)
            yn = res * math.floor(yn / res + 0.5)
        ring[R_X, j] = xn
        ring[R_Y, j] = yn
        ring[R_T, j] = ts
        ring[R_TRUE, j] = x
        pos += 2
        q += 2
        if q == n_noise:
            q = 0
        head += 1
        j += 1
        if j == R:
            j = 0
        k += 1.0
    ps[NEXT_K] = k
    ps[HEAD] = head
    ps[NOISE_POS] = pos
    ps[OUT_OWN] = own
    if status == 0 and t_to > t + slack:  # within the slack the times are equal on paper: the plant
        _env_step(C, t_to - t, h_std, F)  # stays on the sample's time (and the next step exact)
        t = t_to
    ps[T_PLANT] = t
    _output(ps, ring)
    return status


# -- the twin's read and write: one call each (the SIMPLE path: no fault, step, coupling or carrier) --

READ_SATURATED = 1  # sim_read's return: the reading was clipped at the sensor's range


@loop_kernel
def advance_to(C, ps, ring, noise, nstate, t_s):
    """The envelope plant to t_s [s], the noise block topped up after (``top_up``) and whenever
    it runs out on the way."""
    while True:
        status = envelope_advance(C, ps, ring, noise, t_s)
        _top_up(nstate, noise, ps)
        if status != NEED_NOISE:
            return


@loop_kernel
def sim_read(C, ps, ring, noise, nstate, t_s):
    """A read at t_s [s]: the plant advanced, the sensor's sample ``LATENCY`` samples back in
    ps[POS_NM] (clipped at ±ps[RANGE_NM]), its time, noise-free value and the axis's own
    displacement in READ_T, READ_TRUE, READ_OWN. Returns 0, or READ_SATURATED when clipped."""
    advance_to(C, ps, ring, noise, nstate, t_s)
    y = ps[OUT_X]
    ps[READ_TRUE] = ps[OUT_TRUE]
    ps[READ_OWN] = ps[OUT_OWN]
    ps[READ_T] = ps[OUT_T]
    rng = ps[RANGE_NM]
    code = 0
    if y > rng or y < -rng:
        y = rng if y > 0 else -rng
        code = READ_SATURATED
    ps[POS_NM] = y
    return code


@loop_kernel
def sim_drive(p, ps, voltage_v):
    """Hysteresis: the Bouc–Wen state follows the drive step (rate independent); the force
    F = αk x + (1−α)Dk z [nm] the plate sees from now on."""
    z = kernels.advance_memo(p, ps, MEMO, ps[Z], voltage_v - ps[X_V], kernels.LOOP_RTOL)  # as SimDriver._apply_drive
    if z - z == 0.0:  # finite
        ps[Z] = z
    ps[X_V] = voltage_v
    ps[F_NM] = ps[KY] * voltage_v + ps[KZ] * ps[Z]


@loop_kernel
def sim_write(C, ps, ring, noise, nstate, p, t_s, voltage_v):
    """A write of voltage_v [V] at t_s [s] (checked by the caller): the plant run to t_s under the
    old drive, then the new one applied."""
    if t_s > ps[T_PLANT] + _slack_s(ps):  # within envelope_advance's slack it would do nothing
        advance_to(C, ps, ring, noise, nstate, t_s)
    sim_drive(p, ps, voltage_v)
