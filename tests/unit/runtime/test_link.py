"""The daemon ↔ loop link, in-process: the seqlock never hands out a torn status, the claim
token lets exactly one of cancel and take win, the platform check, the reference arena, the
event ring's overflow, setpoint coalescing and the one-writer rule."""

from __future__ import annotations

import sys
import threading

import numpy as np
import pytest

from piezod.runtime.link import (
    EVENT_CAPACITY,
    EVENT_FIELDS,
    INDEX,
    STATUS_FIELDS,
    CommandRecord,
    Link,
    LinkError,
    check_platform,
)
from piezod.runtime.states import Command, Refusal


@pytest.fixture
def link():
    lk = Link(64, in_process=True, ref_samples=1000)
    yield lk
    lk.close()


@pytest.fixture
def fine_switching():
    """Thread switches every microsecond: interleavings inside a publish become likely."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    yield
    sys.setswitchinterval(old)


def publish_all(loop, c: float) -> None:
    loop.publish(c, c, c, c, c, c, c, c, c, c, c, c, c, c, fault_axis=c)


def test_the_seqlock_never_gives_a_torn_status(link, fine_switching):
    loop, d = link.loop_side(), link.daemon
    n_writes = 100_000
    done = threading.Event()
    torn, reads = [], [0]

    def writer():
        for c in range(1, n_writes + 1):
            publish_all(loop, float(c))
        done.set()

    def reader():
        while not done.is_set() or reads[0] < 1000:
            st = d.status()
            vals = {getattr(st, f) for f in STATUS_FIELDS}
            if len(vals) != 1:
                torn.append(vals)
            reads[0] += 1

    threads = [threading.Thread(target=writer), threading.Thread(target=reader)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not torn, f"{len(torn)} torn reads of {reads[0]}, e.g. {sorted(torn[0])}"
    assert d.status().heartbeat == n_writes and d.get("status_seq") == 2 * n_writes


class Interleaved:
    """The header with the loop's stores interleaved between the daemon's loads: before each load,
    a seeded number of the loop's pending stores land (every interleaving point is reached)."""

    def __init__(self, real, seed: int) -> None:
        self.real = real
        self.pending: list[tuple[int, float]] = []
        self.rng = np.random.default_rng(seed)
        self.recording = False

    def __setitem__(self, i, v) -> None:
        if self.recording:
            self.pending.append((i, v))
        else:
            self.real[i] = v

    def __getitem__(self, i):
        if self.recording:
            # publish reads status_seq to bump it: the value it will have when its store lands
            for j, v in reversed(self.pending):
                if j == i:
                    return v
            return self.real[i]
        for _ in range(min(int(self.rng.integers(0, 4)), len(self.pending))):
            j, v = self.pending.pop(0)
            self.real[j] = v
        return self.real[i]


def test_the_seqlock_retries_at_every_interleaving_point(link):
    loop, d = link.loop_side(), link.daemon
    h = Interleaved(link.blocks.h, seed=3)
    loop.h = d.h = h
    statuses = []
    for c in range(1, 400):
        h.recording = True
        publish_all(loop, float(c))  # queued: it lands store by store during the reads below
        h.recording = False
        statuses.append(d.status())
        while h.pending:
            h[0]
    mixed = [st for st in statuses if len({getattr(st, f) for f in STATUS_FIELDS}) != 1]
    assert not mixed
    assert len({st.heartbeat for st in statuses}) > 100  # reads saw many different publishes


def test_a_status_read_while_the_loop_is_mid_write_waits_for_the_write(link):
    loop, d = link.loop_side(), link.daemon
    publish_all(loop, 1.0)
    h = link.blocks.h
    h[INDEX["status_seq"]] += 1  # the loop is writing (odd) …
    h[INDEX["state"]] = 9.0  # … and has written only the first field
    st = d.status()  # the loop never finishes (it died mid-write): the best there is, after retrying
    assert st.state == 9 and st.fault == 1


def spin(n: int) -> None:
    for _ in range(n):
        pass


def test_cancel_and_take_exactly_one_wins(link, fine_switching):
    loop, d = link.loop_side(), link.daemon
    tries = 2000
    barrier = threading.Barrier(2)
    took, cancelled = [None] * tries, [None] * tries
    # seeded jitter (busy work, not sleeping) so that each side comes first in some tries
    jitter = np.random.default_rng(11).integers(0, 200, size=(2, tries))

    def loop_thread():
        for i in range(tries):
            barrier.wait()
            spin(jitter[0, i])
            took[i] = loop.take_command() if loop.command_posted() else None
            barrier.wait()

    def daemon_thread():
        for i in range(tries):
            d.post(CommandRecord(Command.STOP))
            barrier.wait()
            spin(jitter[1, i])
            cancelled[i] = d.cancel()
            barrier.wait()

    threads = [threading.Thread(target=loop_thread), threading.Thread(target=daemon_thread)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wins = [(t is not None) + c for t, c in zip(took, cancelled, strict=True)]
    assert wins == [1] * tries  # whoever came first, exactly one side won each race
    assert not link.token.acquire(False)  # no token left over


def test_each_side_wins_when_it_comes_first(link):
    """Both orders, made deterministic: the race above may fall one way only on a busy machine."""
    loop, d = link.loop_side(), link.daemon
    d.post(CommandRecord(Command.STOP))
    assert loop.command_posted() and loop.take_command() is not None  # the loop first
    assert not d.cancel()  # the daemon's cancel then fails: the loop has it
    d.post(CommandRecord(Command.HOLD))
    assert d.cancel()  # the daemon first
    assert loop.command_posted() and loop.take_command() is None  # the loop then gets nothing
    assert not link.token.acquire(False)


def test_a_cancelled_command_is_never_taken_and_the_next_one_is(link):
    loop, d = link.loop_side(), link.daemon
    seq = d.post(CommandRecord(Command.HOLD))
    assert d.cancel()
    assert loop.command_posted()
    assert loop.take_command() is None
    assert not loop.command_posted()  # seen: not retried on every tick
    assert d.answered(seq) is None
    seq2 = d.post(CommandRecord(Command.RUN, run=7, ref_half=1, ref_n=5, start_at=12.5))
    rec = loop.take_command()
    assert rec == CommandRecord(Command.RUN, 7, 1, 5, 12.5)
    assert not d.cancel()  # the loop has it: too late to cancel
    loop.ack_command(Refusal.BUSY)
    assert d.answered(seq2) is Refusal.BUSY


@pytest.mark.parametrize("machine", ["aarch64", "arm64", "ppc64le"])
def test_check_platform_refuses_a_weakly_ordered_cpu(machine):
    with pytest.raises(LinkError) as err:
        check_platform(machine)
    text = str(err.value)
    assert repr(machine) in text and "x86-64" in text and "refuses to start" in text


@pytest.mark.parametrize("machine", ["x86_64", "AMD64"])
def test_check_platform_accepts_x86_64(machine):
    assert check_platform(machine) is None


def test_a_reference_written_into_the_arena_is_what_the_loop_follows(link):
    loop, d = link.loop_side(), link.daemon
    rng = np.random.default_rng(7)
    first = rng.normal(size=300)
    half = d.write_reference(first)
    d.post(CommandRecord(Command.RUN, 1, half, first.size))
    rec = loop.take_command()
    np.testing.assert_array_equal(loop.reference(rec.ref_half, rec.ref_n), first)
    # the next run goes into the other half: the one in progress is not overwritten
    second = rng.normal(size=1000)
    half2 = d.write_reference(second)
    assert half2 == 1 - half
    np.testing.assert_array_equal(loop.reference(half2, second.size), second)
    np.testing.assert_array_equal(loop.reference(half, first.size), first)
    with pytest.raises(LinkError, match="exceeds the arena"):
        d.write_reference(np.zeros(1001))


def test_new_events_after_a_burst_beyond_the_ring_keeps_the_newest(link):
    loop, d = link.loop_side(), link.daemon
    extra = 123
    total = EVENT_CAPACITY + extra
    for i in range(total):
        loop.emit(0.001 * i, 5, arg=float(i))
    rows = d.new_events()
    assert len(rows) == EVENT_CAPACITY and rows[0].shape == (EVENT_FIELDS,)
    assert [int(r[0]) for r in rows] == list(range(extra + 1, total + 1))  # seq, oldest first
    assert [r[9] for r in rows] == [float(i) for i in range(extra, total)]
    assert d.new_events() == []
    loop.emit(9.0, 7, arg=-1.0)
    (last,) = d.new_events()
    assert int(last[0]) == total + 1 and last[2] == 7 and last[9] == -1.0


def test_setpoints_coalesce_to_the_newest(link):
    loop, d = link.loop_side(), link.daemon
    d.put_setpoint(10.0)
    d.put_setpoint(20.0)
    assert loop.new_setpoint() == 20.0
    assert loop.new_setpoint() is None
    d.put_setpoint(30.0)
    loop.skip_setpoints()
    assert loop.new_setpoint() is None


def test_estop_has_its_own_counter(link):
    loop, d = link.loop_side(), link.daemon
    assert not loop.estop_requested()
    n = d.estop()
    assert loop.estop_requested() and not d.estop_acked(n)
    loop.ack_estop()
    assert d.estop_acked(n) and not loop.estop_requested()


def test_each_field_has_one_writer(link):
    with pytest.raises(LinkError, match="written by the daemon"):
        link.loop_side().set("cmd_seq", 1.0)
