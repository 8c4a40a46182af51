"""The emulated vibrometer's Gaussian noise, drawn in compiled code so that the servo loop that
reads the sim allocates nothing (tests/unit/runtime/test_loop_allocations.py).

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

import numpy as np

from piezod.model.kernels import loop_kernel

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
    n = out.size
    i = 0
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
