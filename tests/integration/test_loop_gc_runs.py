"""A real loop process (``piezod.runtime.engine.loop_main``, spawned as the daemon spawns it)
counts the garbage collections it makes in the link's ``gc_runs`` (status ``loop.gc_runs``).

The loop process disables the collector, so nothing collects there by itself: the test's loop
opens, instead of the sim, a sim whose read calls ``gc.collect()`` at two given reads. The
process's target is a module the test writes into its tmp dir (the spawned process imports it
from the parent's sys.path) that puts that driver in the registry's place, then runs
``loop_main`` unchanged. tests/unit/runtime/test_gc_runs.py checks the same in-process."""

from __future__ import annotations

import importlib
import multiprocessing as mp
import time

from piezod.config import DaemonConfig
from piezod.runtime.link import CommandRecord, Link
from piezod.runtime.states import Command

RATE = 1_000.0
COLLECT_AT = (200, 400)  # the reads that collect
START_TIMEOUT_S = 90.0  # a cold start imports numpy, numba, scipy and loads the compiled kernels

TARGET = f'''
import gc

from piezod.runtime import engine
from piezod_sim import SimDriver


class CollectingSim(SimDriver):
    name = "collecting-sim"

    def __init__(self):
        super().__init__()
        self.n_reads = 0

    def _read(self, t, dt):
        self.n_reads += 1
        if self.n_reads in {COLLECT_AT!r}:
            gc.collect()
        return super()._read(t, dt)


def main(cfg_data, names, token, conn):
    engine.create_driver = lambda name: CollectingSim()
    engine.loop_main(cfg_data, names, token, conn)
'''


def wait_for(pred, timeout_s: float, what: str, proc) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert proc.is_alive(), f"the loop process died (exit code {proc.exitcode}) before {what}"
        assert time.monotonic() < deadline, f"not within {timeout_s} s: {what}"
        time.sleep(0.01)


def test_the_loop_process_counts_the_collections_it_makes(tmp_path, monkeypatch):
    (tmp_path / "collecting_loop.py").write_text(TARGET)
    monkeypatch.syspath_prepend(str(tmp_path))
    target = importlib.import_module("collecting_loop")
    cfg = DaemonConfig(rate_hz=RATE, realtime={"spin_us": 0.0})  # sleeps to each deadline: no busy wait
    ctx = mp.get_context("spawn")
    link = Link(int(RATE), ctx=ctx)
    conn, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=target.main, args=(cfg.model_dump(), link.names, link.token, child), daemon=True)
    proc.start()
    child.close()
    d = link.daemon
    try:
        wait_for(lambda: d.get("ready") != 0.0, START_TIMEOUT_S, "the loop started", proc)
        assert d.get("ready") == 1.0, conn.recv() if conn.poll() else "no error sent"
        wait_for(lambda: d.get("heartbeat") >= COLLECT_AT[0] - 50, 30.0, "the ticks before the first collection",
                 proc)
        gc_runs, ticks = d.get("gc_runs"), d.get("heartbeat")
        if ticks <= COLLECT_AT[0] - 10:  # read before the first collecting tick began
            assert gc_runs == 0.0  # nothing collected by itself
        wait_for(lambda: d.get("heartbeat") >= COLLECT_AT[1] + 50, 30.0, "the ticks past the second collection",
                 proc)
        assert d.get("gc_runs") == len(COLLECT_AT)
    finally:
        if proc.is_alive():
            d.wait_answer(d.post(CommandRecord(Command.SHUTDOWN)), 5.0, proc.is_alive)
            proc.join(timeout=10.0)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=5.0)
        conn.close()
        link.close()
    assert proc.exitcode == 0
