"""Repairing the .rrd a killed writer leaves: real files from a SIGKILLed recording child, read back
with Rerun's own reader; bounded memory measured on a ~400 MB file; the background worker."""

from __future__ import annotations

import hashlib
import json
import os
import sys
import threading
import warnings
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from piezod.runlog.index import RunIndex
from piezod.runlog.read import read_run
from piezod.runlog.repair import has_footer, repair_rrd, temp_path
from piezod.testing import tied_run

from .helpers import copy_to, record_and_close

RSS_LIMIT_BYTES = 300_000_000


def stores(path: Path) -> tuple[list[str], int]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no footer" for the file before its repair
        r = RrdReader(path)
        return [s.recording_id for s in r.recordings()], len(r.blueprints())


def digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def test_a_killed_recording_has_no_footer_and_its_repair_keeps_every_flushed_tick(killed_small, tmp_path):
    path = copy_to(killed_small, tmp_path)
    assert not has_footer(path)
    before = read_run(path)  # Rerun reads a footerless file by scanning it
    res = repair_rrd(path)
    assert res.ok, res.why
    assert res.bytes_in == killed_small.path.stat().st_size and res.bytes_out == path.stat().st_size
    assert has_footer(path) and not temp_path(path).exists()
    after = read_run(path)
    tick = after.scalars["x/position/setpoint"][0]
    np.testing.assert_array_equal(tick, np.arange(killed_small.ticks))
    for entity, (t, _, v) in before.scalars.items():
        np.testing.assert_array_equal(after.scalars[entity][0], t)
        np.testing.assert_array_equal(after.scalars[entity][2], v)
    assert after.recording_id == "x-small" and after.properties["profile"] == "lab-plate"
    assert stores(path) == (["x-small"], 1)  # the blueprint store is kept too
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a footed file: no "legacy format" warning, the manifest loads
        RrdReader(path).store()


def test_a_file_cut_mid_message_keeps_everything_before_the_cut(killed_small, tmp_path):
    path = copy_to(killed_small, tmp_path)
    size = path.stat().st_size
    cut = int(np.random.default_rng(7).integers(size // 2, size - 1000))
    os.truncate(path, cut)
    with pytest.raises(RuntimeError, match="exceeds file size"):
        stores(path)  # Rerun's reader refuses the cut file
    res = repair_rrd(path)
    assert res.ok, res.why
    full, cut_file = read_run(killed_small.path), read_run(path)
    whole = {**full.scalars, **full.points}
    after = {**cut_file.scalars, **cut_file.points}
    kept = {entity: after[entity][0].size if entity in after else 0 for entity in whole}
    assert 0 < sum(kept.values()) < sum(v[0].size for v in whole.values()), kept
    for entity, n in kept.items():  # per entity, a prefix of what was recorded: no gap
        np.testing.assert_array_equal(after[entity][0], whole[entity][0][:n])
    assert cut - 300_000 <= res.bytes_out  # lost: at most the message cut (chunks are ~40 kB here)


@pytest.mark.parametrize("content", [b"", b"RRF2", bytes(np.random.default_rng(3).integers(0, 256, 100_000,
                                                                                              dtype=np.uint8))])
def test_a_file_with_nothing_readable_is_left_untouched_and_reported(tmp_path, content):
    path = tmp_path / "x-bad.rrd"
    path.write_bytes(content)
    res = repair_rrd(path)
    assert not res.ok and res.bad_file and "no complete recording message" in res.why and str(path) in res.why
    assert path.read_bytes() == content and not temp_path(path).exists()


def test_a_missing_file_or_too_little_disk_is_reported_not_raised(killed_small, tmp_path):
    res = repair_rrd(tmp_path / "nope.rrd")
    assert not res.ok and "cannot be read" in res.why and not res.bad_file
    path = copy_to(killed_small, tmp_path)
    res = repair_rrd(path, min_free_after_bytes=10**18)
    assert not res.ok and "needs" in res.why and not res.bad_file and not has_footer(path)


def test_the_repair_streams_in_bounded_memory(killed_large, scratch):
    """The repair's peak RSS, measured in a fresh process (RUSAGE_CHILDREN there covers Rerun's
    child), stays under a bound that is a fraction of the file size: the file is never in memory."""
    path = copy_to(killed_large, scratch)
    size = path.stat().st_size
    assert size > 350_000_000
    code = ("import json, resource, sys\n"
            "from piezod.runlog.repair import repair_rrd\n"
            "r = repair_rrd(sys.argv[1])\n"
            "print(json.dumps({'ok': r.ok, 'why': r.why, 'child_rss': r.peak_rss_bytes,\n"
            "  'children': resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024,\n"
            "  'self': next(int(x.split()[1]) * 1024 for x in open('/proc/self/status')\n"
            "               if x.startswith('VmHWM:'))}))\n")
    out = tied_run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    m = json.loads(out.stdout)
    assert m["ok"], m["why"]
    assert m["children"] < min(RSS_LIMIT_BYTES, 0.5 * size), m  # Rerun's process: it streams
    # the caller (the daemon's side) holds no data either: its own peak, VmHWM (reset at exec; not
    # ru_maxrss, which keeps the peak of the pytest process this child was forked from)
    assert m["self"] < RSS_LIMIT_BYTES, m
    assert m["child_rss"] == pytest.approx(m["children"], rel=0.05)  # VmHWM sampled vs the kernel's figure
    rows = sum(ch.num_rows for ch in RrdReader(path).stream().filter(content="/x/position/setpoint",
                                                                           is_static=False))
    assert rows == killed_large.ticks


def test_stop_ends_a_repair_and_leaves_the_file_as_it_was(killed_large, scratch):
    path = copy_to(killed_large, scratch)
    before = (path.stat().st_size, path.stat().st_mtime_ns, digest(path))
    stop = threading.Event()
    box = {}
    t = threading.Thread(target=lambda: box.setdefault("res", repair_rrd(path, stop=stop)))
    t.start()
    tmp = temp_path(path)
    while not tmp.exists() and t.is_alive():  # the repair has begun writing
        stop.wait(0.005)
    stop.set()
    t.join(timeout=30)
    assert not t.is_alive()
    res = box["res"]
    assert not res.ok and "stopped" in res.why and not res.bad_file
    assert not tmp.exists()
    assert (path.stat().st_size, path.stat().st_mtime_ns, digest(path)) == before


def write_run(index: RunIndex, run_id: str, killed, *, ended: bool) -> Path:
    path = copy_to(killed, index.dir, run_id)
    index.started(run_id, "x", {"kind": "sine"}, 10.0, {})
    if ended:
        index.ended(run_id, "finished: trajectory finished", {}, killed.ticks)
    return path


def test_start_recovery_repairs_in_the_background_and_notes_recovered(killed_small, tmp_path):
    writer = RunIndex(tmp_path, "x")  # the process that was killed
    a = write_run(writer, "x-a", killed_small, ended=False)
    b = write_run(writer, "x-b", killed_small, ended=False)
    write_run(writer, "x-c", killed_small, ended=False)
    record_ok = tmp_path / "x" / "x-d.rrd"
    record_and_close(record_ok, 1_000)
    writer.started("x-d", "x", {"kind": "sine"}, 1.0, {})
    writer.ended("x-d", "finished: trajectory finished", {}, 1_000)
    (tmp_path / "x" / "x-c.rrd").write_bytes(b"garbage")  # nothing readable
    stale = temp_path(a)
    stale.write_bytes(b"half a repair")  # left by a daemon killed during a repair
    d_before = digest(record_ok)

    index = RunIndex(tmp_path, "x")  # the next start
    done = []
    ran = threading.Event()
    worker = index.start_recovery(on_done=lambda ids: (done.extend(ids), ran.set()))
    assert isinstance(worker, threading.Thread)
    worker.join(timeout=120)
    assert not worker.is_alive() and ran.is_set()
    assert sorted(done) == ["x-a", "x-b"] == sorted(worker.recovered_ids)
    assert not stale.exists()
    assert has_footer(a) and has_footer(b) and digest(record_ok) == d_before  # a footed file is not rewritten
    runs = {r["run_id"]: r for r in index.runs()}
    assert runs["x-a"]["recovered"] is True and runs["x-a"]["outcome"] == "incomplete"
    assert "no complete recording message" in runs["x-c"]["recovery_failed"]
    assert "recovered" not in runs["x-d"] and "recovery_failed" not in runs["x-d"]
    # once noted, never again: a second start has nothing to do
    again = RunIndex(tmp_path, "x").start_recovery()
    again.join(timeout=60)
    assert again.results == []


def test_the_runs_this_process_started_are_never_repaired(killed_small, tmp_path):
    index = RunIndex(tmp_path, "x")
    path = write_run(index, "x-open", killed_small, ended=False)  # open: its recorder is writing
    assert index.needs_repair() == [] and index.recover() == []
    assert not has_footer(path)
    assert [r["run_id"] for r in RunIndex(tmp_path, "x").needs_repair()] == ["x-open"]  # for the next start


def test_recover_synchronously(killed_small, tmp_path):
    writer = RunIndex(tmp_path, "x")
    write_run(writer, "x-a", killed_small, ended=False)
    index = RunIndex(tmp_path, "x")
    assert index.recover() == ["x-a"]
    assert index.runs()[0]["recovered"] is True and index.recover() == []


def test_a_worker_stopped_mid_repair_notes_nothing_and_tries_again_next_start(killed_large, scratch):
    writer = RunIndex(scratch, "x")
    path = write_run(writer, "x-big", killed_large, ended=False)
    size = path.stat().st_size
    index = RunIndex(scratch, "x")
    done = []
    worker = index.start_recovery(on_done=done.append)
    tmp = temp_path(path)
    while not tmp.exists() and worker.is_alive():
        worker.stopping.wait(0.005)
    assert worker.stop(timeout_s=5.0)  # the daemon's shutdown: the thread ends, at once
    assert done == [[]] and not tmp.exists() and path.stat().st_size == size and not has_footer(path)
    assert "recovered" not in index.runs()[0] and "recovery_failed" not in index.runs()[0]
    assert [r["run_id"] for r in RunIndex(scratch, "x").needs_repair()] == ["x-big"]
