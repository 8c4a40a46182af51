"""Tracking figures from real-time runs: the samples a busy machine did not disturb.

A missed deadline is a reference step the law meets in the ticks after it (docs/control.md), so a
tracking figure is taken over the samples whose n preceding ticks all ran. How many such samples a
run gives is the machine's business: beside other tests' daemons a 0.2 s run may have none. So a
figure is gathered over as many runs as it takes to have `need` of them (at most `tries` runs): a
busy stretch costs another run, not the check.
"""

from __future__ import annotations

import numpy as np


def settled_after_skips(tick: np.ndarray, n: int) -> np.ndarray:
    """True for the samples whose n preceding ticks all ran (no missed deadline among them)."""
    ok = np.zeros(tick.size, dtype=bool)
    run = 0
    for i in range(1, tick.size):
        run = run + 1 if tick[i] - tick[i - 1] == 1 else 0
        ok[i] = run >= n
    return ok


def settled_errors(res, n: int, start_s: float = 0.02) -> np.ndarray:
    """error_nm [nm] of a run's samples n ticks (100 µs) after the last missed one and start_s [s]
    after its start."""
    t, err = res.telemetry["t_s"], res.telemetry["error_nm"]
    ok = settled_after_skips(np.round(t / 1e-4).astype(np.int64), n) & (t >= t[0] + start_s)
    return np.asarray(err[ok], dtype=np.float64)


def settled_rms(run, check, n: int, need: int, tries: int = 5) -> float:
    """RMS [nm] of the settled error over runs made by run() until `need` samples are settled.

    Each run's result goes through check(res) first (its own exactness asserts hold on every try).
    Fails if `tries` runs leave fewer than `need` settled samples.
    """
    errs: list[np.ndarray] = []
    for _ in range(tries):
        res = run()
        check(res)
        errs.append(settled_errors(res, n))
        if sum(e.size for e in errs) >= need:
            break
    e = np.concatenate(errs)
    assert e.size >= need, f"{tries} runs left {e.size} samples {n} ticks after a missed one (need {need})"
    return float(np.sqrt(np.nanmean(e**2)))
