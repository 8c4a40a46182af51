"""The tests' ports (piezod.testing.free_port): below the kernel's ephemeral range, free for TCP
and UDP, once each, and in blocks the xdist workers do not share (docs/testing.md#ports)."""

from __future__ import annotations

import itertools
import os
import socket
import sys
import threading
import time

from piezod import testing
from piezod.testing import TEST_PORTS_LOW, free_port, port_block, tied_run


def ephemeral_range() -> tuple[int, int]:
    with open("/proc/sys/net/ipv4/ip_local_port_range") as fh:
        lo, hi = fh.read().split()
    return int(lo), int(hi)


def test_ports_are_below_the_ephemeral_range_and_never_handed_out_twice():
    lo, _ = ephemeral_range()
    ports = [free_port() for _ in range(300)]
    assert len(set(ports)) == 300
    assert all(TEST_PORTS_LOW <= p < lo for p in ports)


def test_a_port_held_for_udp_alone_is_passed_over():
    """An EPICS client's UDP search socket on the next port: a TCP-only check would hand it out,
    and an IOC given it as its CA port cannot bind its UDP name server."""
    pid = os.getpid()
    nxt = testing._walk.get(pid) or free_port() + 1
    testing._walk.clear()
    testing._walk[pid] = nxt
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as held:
        held.bind(("127.0.0.1", nxt))
        got = free_port()
    assert got != nxt and got == nxt + 1


def test_a_port_held_for_tcp_on_any_address_is_passed_over():
    pid = os.getpid()
    nxt = testing._walk.get(pid) or free_port() + 1
    testing._walk.clear()
    testing._walk[pid] = nxt
    with socket.socket() as held:
        held.bind(("0.0.0.0", nxt))
        held.listen()
        assert free_port() == nxt + 1


def test_each_worker_has_a_block_of_its_own_and_the_blocks_cover_the_range():
    lo, hi = 20000, 32768
    blocks = [port_block(f"gw{k}", 3, 4242, lo, hi) for k in range(3)]
    assert all(s <= first < e for s, e, first in blocks)
    assert all(a[1] == b[0] for a, b in itertools.pairwise(blocks))
    assert blocks[0][0] == lo and hi - blocks[-1][1] < 3
    # no worker id (plain pytest, a tool): the whole range
    assert port_block(None, 1, 4242, lo, hi)[:2] == (lo, hi)


def test_consecutive_pids_start_far_apart_in_a_block():
    """Two sessions side by side (their gw0 workers' pids a few apart), or a worker and a child
    it started a moment later: their walks must not start on the same ports."""
    firsts = [port_block("gw0", 2, pid, 20000, 32768)[2] for pid in range(5000, 5008)]
    gaps = sorted(abs(a - b) for i, a in enumerate(firsts) for b in firsts[i + 1:])
    assert gaps[0] > 50


def test_a_child_process_walks_elsewhere_than_its_parent():
    mine = [free_port() for _ in range(20)]
    code = "from piezod.testing import free_port; print(*[free_port() for _ in range(20)])"
    out = tied_run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env=os.environ.copy()).stdout
    theirs = [int(p) for p in out.split()]
    assert len(theirs) == 20 and not set(mine) & set(theirs)


class _YieldingWalk(dict):
    """The walk, but a reader hands the interpreter to another thread between reading the next
    port and stepping past it: where an unguarded walk gives two threads the same port."""

    def get(self, key, default=None):
        value = super().get(key, default)
        time.sleep(0)  # releases the GIL: another thread runs here
        return value


def test_threads_side_by_side_never_get_the_same_port(monkeypatch):
    monkeypatch.setattr(testing, "_walk", _YieldingWalk(testing._walk))
    got: list[int] = []
    lock = threading.Lock()

    def take() -> None:
        mine = [free_port() for _ in range(25)]
        with lock:
            got.extend(mine)

    threads = [threading.Thread(target=take) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(got) == 100 and len(set(got)) == 100
