"""The run registry under concurrent use, as the daemon's threads use it (the run thread adds,
the serve thread reports started/finished/ended, the run logger logs, queries read): no
exception, every run's record consistent, a run ends once (the first word stands), and the
number of ended runs kept stays within ``keep``."""

from __future__ import annotations

import itertools
import threading

import numpy as np
import pytest

from piezod.runtime.runs import RunInfo, RunRegistry

STATES = {"accepted", "running", "finished", "ended"}


def info(num: int) -> RunInfo:
    return RunInfo(run_id=f"x-{num:04d}", num=num, spec={"kind": "square"}, duration_s=0.1, ticks=1000)


def consistent(r: RunInfo) -> bool:
    if r.state not in STATES:
        return False
    if r.state in ("accepted", "running"):
        return r.ended is None and r.fault is None
    return r.ended is not None and (r.state == "ended" or r.fault is None)


def test_the_lifecycle_of_one_run():
    reg = RunRegistry()
    reg.add(info(1))
    assert reg.get(1).state == "accepted" and reg.open_runs() == [info(1)]
    assert reg.started(1).state == "running"
    done = reg.finished(1, "trajectory finished")
    assert (done.state, done.ended, done.outcome) == ("finished", "trajectory finished",
                                                      "finished: trajectory finished")
    assert reg.open_runs() == []
    assert reg.ended(1, "command stop").outcome == "finished: trajectory finished"  # the first word stands
    assert reg.logged(1, {"rms_error_nm": 0.4}, 999).logged_ticks == 999
    assert reg.get(1).outcome == "finished: trajectory finished"
    assert reg.started(2) is None and reg.finished(2, "x") is None and reg.ended(2, "x") is None
    assert reg.logged(2, {}, 0) is None and reg.get(2) is None


@pytest.mark.parametrize(("first", "then"), [
    ("ended", "finished"), ("ended", "started"), ("finished", "started"), ("finished", "ended"),
])
def test_a_run_that_has_ended_stays_ended(first, then):
    """A late report (e.g. the serve thread's RUN_FINISHED after the loop-death path ended the
    run) does not reopen the run nor change why it ended."""
    reg = RunRegistry()
    reg.add(info(1))
    reg.started(1)
    calls = {"started": lambda: reg.started(1), "finished": lambda: reg.finished(1, "trajectory finished"),
             "ended": lambda: reg.ended(1, "loop process died", "loop_died")}
    before = calls[first]()
    after = calls[then]()
    assert after == before == reg.get(1)
    assert reg.open_runs() == []


@pytest.mark.parametrize("keep", [0, 1, 3, 16])
def test_the_keep_limit_holds_and_keeps_the_newest_ended_runs(keep):
    reg = RunRegistry(keep=keep)
    for n in range(1, 41):
        reg.add(info(n))
        if n % 4:
            reg.ended(n, "command stop")
    reg.add(info(41))
    ended = sorted(r.num for r in reg.all() if r.ended is not None)
    all_ended = [n for n in range(1, 41) if n % 4]
    assert ended == all_ended[len(all_ended) - keep:]
    assert sorted(r.num for r in reg.open_runs()) == [4, 8, 12, 16, 20, 24, 28, 32, 36, 40, 41]  # open runs stay


def test_callers_get_copies():
    reg = RunRegistry()
    reg.add(info(1))
    got = reg.all()
    got.clear()
    assert reg.get(1) is not None
    with pytest.raises(AttributeError):
        reg.get(1).state = "finished"  # frozen


def test_hammered_from_several_threads():
    keep = 5
    reg = RunRegistry(keep=keep)
    n_threads, ops = 6, 4000
    numbers = itertools.count(1)  # run numbers are never reused, as in the daemon
    added = [0]
    errors: list[BaseException] = []
    won: dict[int, tuple[str, str]] = {}  # the finished/ended call whose word ended the run
    lock = threading.Lock()
    barrier = threading.Barrier(n_threads)

    def worker(seed: int) -> None:
        rng = np.random.default_rng(seed)
        try:
            barrier.wait()
            for _ in range(ops):
                op = int(rng.integers(0, 10))
                if op == 0:
                    num = next(numbers)
                    reg.add(info(num))
                    added[0] = max(added[0], num)
                    continue
                num = int(rng.integers(1, added[0] + 2))  # sometimes one not added yet
                if op == 1:
                    reg.started(num)
                elif op in (2, 3):
                    word = f"cause {seed}-{int(rng.integers(0, 1 << 40))}"
                    r = reg.finished(num, word) if op == 2 else reg.ended(num, word, "estop")
                    if r is not None and r.ended == word:
                        with lock:
                            assert num not in won, (num, won[num], word)  # ended once
                            won[num] = ("finished" if op == 2 else "ended", word)
                elif op == 4:
                    reg.logged(num, {"rms_error_nm": float(rng.random())}, int(rng.integers(0, 1000)))
                elif op == 5:
                    r = reg.get(num)
                    assert r is None or consistent(r), r
                elif op == 6:
                    assert all(r.ended is None and consistent(r) for r in reg.open_runs())
                elif op == 7:
                    assert all(consistent(r) for r in reg.all())
                elif op == 8:
                    assert len(reg.all()) <= added[0]
                else:
                    reg.remove(num) if rng.random() < 0.05 else reg.get(num)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(seed,)) for seed in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors[0]
    runs = reg.all()
    assert runs and all(consistent(r) for r in runs)
    for r in runs:
        assert (r.ended is None) == (r.num not in won), r
        if r.ended is not None:
            assert (r.state, r.ended) == won[r.num], r  # the first word stands, whoever came later
    reg.add(info(next(numbers)))  # the limit is applied on add
    assert sum(r.ended is not None for r in reg.all()) <= keep
    assert len(won) > 3 * keep  # many runs ended (and were forgotten) on the way
