"""The sim's noise generator (piezod_sim/noise.py): xoshiro256** bit for bit against the
algorithm written out in plain Python, standard normal samples, the same stream from the same
seed, independent streams from others, and a refill that allocates nothing."""

from __future__ import annotations

import tracemalloc

import numpy as np
from scipy import stats

from piezod_sim.noise import _next_u64, fill_normal, seed_state

MASK = (1 << 64) - 1


def xoshiro256starstar(s: list[int]) -> int:
    """The reference algorithm (Blackman and Vigna 2021, xoshiro256starstar.c) on Python ints."""
    def rotl(x: int, k: int) -> int:
        return ((x << k) | (x >> (64 - k))) & MASK

    result = (rotl((s[1] * 5) & MASK, 7) * 9) & MASK
    t = (s[1] << 17) & MASK
    s[2] ^= s[0]
    s[3] ^= s[1]
    s[1] ^= s[2]
    s[0] ^= s[3]
    s[2] ^= t
    s[3] = rotl(s[3], 45)
    return result


def test_the_bits_are_xoshiro256starstar():
    state = np.array([1, 2, 3, 4], dtype=np.uint64)
    # the first outputs from state {1, 2, 3, 4}: 11520 = rotl(2·5, 7)·9, then 0 (the reference's own values)
    assert [int(_next_u64(state)) for _ in range(2)] == [11520, 0]
    seeded = seed_state(12345)
    ref = [int(w) for w in seeded]
    assert [int(_next_u64(seeded)) for _ in range(1000)] == [xoshiro256starstar(ref) for _ in range(1000)]
    assert [int(w) for w in seeded] == ref  # the state advanced in place, as the reference's


def test_samples_are_standard_normal():
    x = np.empty(200_000)
    fill_normal(seed_state(2026), x)
    assert abs(x.mean()) < 5 * 1.0 / np.sqrt(x.size)  # 5 standard errors
    assert abs(x.std() - 1.0) < 0.01
    assert stats.kstest(x, "norm").pvalue > 0.01
    assert stats.normaltest(x).pvalue > 0.01
    # consecutive samples (the polar method's pairs among them) are uncorrelated
    assert abs(np.corrcoef(x[:-1], x[1:])[0, 1]) < 0.01
    assert abs(np.corrcoef(x[0::2], x[1::2])[0, 1]) < 0.01


def test_same_seed_same_stream_other_seed_other_stream():
    a, b, c = np.empty(4096), np.empty(4096), np.empty(4096)
    sa, sb, sc = seed_state(7), seed_state(7), seed_state(8)
    for _ in range(3):  # block after block
        fill_normal(sa, a)
        fill_normal(sb, b)
        fill_normal(sc, c)
        assert np.array_equal(a, b)
        assert abs(np.corrcoef(a, c)[0, 1]) < 0.1
    # an odd block length wastes the pair's second sample, and the stream goes on from the next pair
    odd = np.empty(5)
    fill_normal(seed_state(7), odd)
    even = np.empty(6)
    fill_normal(seed_state(7), even)
    assert np.array_equal(odd, even[:5])


def test_a_refill_allocates_nothing(traced_allocations):
    s, out = seed_state(1), np.empty(2048)
    for _ in range(10):
        fill_normal(s, out)
    tracemalloc.start()
    try:
        _, nothing = traced_allocations(lambda: None, 500, rounds=3)
        _, refill = traced_allocations(lambda: fill_normal(s, out), 500, rounds=3)
    finally:
        tracemalloc.stop()
    assert refill <= nothing


def test_the_sensor_draws_a_ticks_normals_in_the_tick_and_the_stream_is_one_fill():
    """The block is topped up after every advance: after each tick it holds the next 2 048
    normals of the stream, so no tick draws the whole block (a refill once it ran out was ~16 µs
    in one tick in ~200, most of a 50 kHz period). The normals are the stream a single
    fill_normal from the seed draws, in order — the sim's readings are those of the whole-block
    refill it replaced, bit for bit."""
    from piezod_sim import SimDriver, plate

    d = SimDriver()
    d.open({"sensor": {"seed": 11, "rate_hz": 1e6}})  # 100 samples, 200 normals, a 10 kHz tick
    d.start()
    arrays = d.twin_arrays()
    assert arrays is not None
    ps, block = arrays.ps, arrays.noise
    size = block.size
    drawn = []
    for i in range(300):  # 60 000 normals: the block's size 29 times over
        t = (i + 1) * 1e-4
        end_before = ps[plate.NOISE_END]
        d.read(t, 1e-4)
        d.write(t, 1e-4, 1.0)
        assert ps[plate.NOISE_END] - ps[plate.NOISE_POS] == size  # full after every tick
        drawn.append(ps[plate.NOISE_END] - end_before)
    assert max(drawn) == 200.0 and min(drawn) == 200.0  # a tick draws what it used, no more
    used, end = int(ps[plate.NOISE_POS]), int(ps[plate.NOISE_END])
    stream = np.empty(end)
    fill_normal(seed_state(11), stream)
    held = np.array([block[m % size] for m in range(used, end)])
    np.testing.assert_array_equal(held, stream[used:end])
