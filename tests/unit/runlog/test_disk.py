"""A full disk: the free-space guard, the run index's RecordingError, and Rerun's file sink meeting
ENOSPC on a real 8 MB tmpfs (root only), in a child process."""

from __future__ import annotations

import errno
import json
import subprocess
import sys
import textwrap
import threading

import numpy as np
import pytest
from rerun.chunk import RrdReader

from piezod.errors import PiezodError
from piezod.runlog.disk import DiskGuard, RecordingError, disk_free_bytes
from piezod.runlog.index import RunIndex
from piezod.runlog.read import read_run
from piezod.runlog.recorder import RunRecorder
from piezod.runlog.repair import has_footer, repair_rrd
from piezod.testing import tied_run

from .helpers import fill, record_and_close


def test_recording_error_is_a_piezod_error_and_an_os_error_naming_the_file(tmp_path):
    e = RecordingError(tmp_path / "a.rrd", "recording stopped: disk full", errno.ENOSPC)
    assert isinstance(e, PiezodError) and isinstance(e, OSError)
    assert e.errno == errno.ENOSPC and e.filename == str(tmp_path / "a.rrd")
    assert str(e) == f"{tmp_path / 'a.rrd'}: recording stopped: disk full [ENOSPC]"


def test_the_guard_refuses_below_its_minimum(tmp_path):
    free = disk_free_bytes(tmp_path)
    assert free > 0 and disk_free_bytes(tmp_path / "not" / "yet") == pytest.approx(free, rel=0.01)
    assert DiskGuard(tmp_path, 0).ok() and DiskGuard(tmp_path, free // 2).ok()
    guard = DiskGuard(tmp_path, free * 2)
    assert not guard.ok() and guard.last_free_bytes > 0
    with pytest.raises(RecordingError, match="below the minimum") as info:
        guard.check()
    assert info.value.errno == errno.ENOSPC
    with pytest.raises(ValueError, match="min_free_bytes"):
        DiskGuard(tmp_path, -1)


def test_a_recorder_refuses_to_start_or_go_on_below_its_minimum(tmp_path):
    with pytest.raises(RecordingError, match="recording refused") as info:
        RunRecorder(tmp_path / "r.rrd", "r", "x", {}, 0.0, min_free_bytes=10**18)
    assert info.value.filename == str(tmp_path / "r.rrd") and not (tmp_path / "r.rrd").exists()
    rec = RunRecorder(tmp_path / "r.rrd", "r", "x", {}, 0.0)
    cols = {k: np.zeros(10) for k in ("position_nm", "setpoint_nm", "error_nm", "voltage_v", "z", "lateness_us",
                                      "compute_us")}
    cols["t_s"] = np.arange(10) * 1e-4
    rec.write(cols)
    rec.flush()
    assert rec.bytes_flushed == rec.bytes_on_disk > 0 and rec.failed is None
    rec.guard.min_free_bytes = 10**18  # the disk "fills"
    with pytest.raises(RecordingError, match="recording stopped"):
        rec.write(cols)
    assert "below the minimum" in rec.failed
    with pytest.raises(RecordingError, match="stopped earlier"):
        rec.flush()
    rec.event(0.1, "dropped")
    rec.close()  # releases, does not raise
    assert has_footer(tmp_path / "r.rrd")  # stopped by the guard: the file writer was fine, it closed cleanly
    assert read_run(tmp_path / "r.rrd").scalars["x/voltage"][0].size == 10


def test_a_closed_recording_has_its_footer(tmp_path):
    assert record_and_close(tmp_path / "c.rrd", 12_000) == 12_000
    assert has_footer(tmp_path / "c.rrd")


def test_the_index_raises_recording_error_on_a_full_disk_and_leaves_no_partial_line(small_tmpfs):
    index = RunIndex(small_tmpfs, "x")
    index.started("x-1", "x", {"kind": "sine"}, 1.0, {})
    before = index.path.read_bytes()
    filler = fill(small_tmpfs)
    big = {"kind": "sine", "note": "n" * 20_000}  # more than the index file's last page can take
    with pytest.raises(RecordingError) as info:
        index.started("x-2", "x", big, 1.0, {})
    e = info.value
    assert e.errno == errno.ENOSPC and e.filename == str(index.path)
    assert "started of x-2" in str(e) and "disk full" in str(e)
    assert index.path.read_bytes() == before  # no partial line to swallow the next one
    filler.unlink()
    index.ended("x-1", "finished: trajectory finished", {}, 10)
    assert [(r["run_id"], r["outcome"]) for r in index.runs()] == [("x-1", "finished: trajectory finished")]


CHILD = textwrap.dedent("""
    import json, sys
    import numpy as np
    from piezod.runlog.disk import RecordingError
    from piezod.runlog.recorder import RunRecorder

    path = sys.argv[1]
    rng = np.random.default_rng(0)
    rec = RunRecorder(path, "x-full", "x", {}, 0.0, min_free_bytes=0, flush_timeout_s=2.0)
    names = ("position_nm", "setpoint_nm", "error_nm", "voltage_v", "z", "lateness_us", "compute_us")
    base = {k: rng.standard_normal(5000) for k in names}
    out = {"flushed_ticks": 0}
    for i in range(1000):  # 1 MB a batch: the 8 MB disk is full long before the end
        cols = dict(base, t_s=(i * 5000 + np.arange(5000)) * 1e-4)
        try:
            rec.write(cols)
            rec.flush()
        except RecordingError as exc:
            out.update(error=str(exc), errno=exc.errno, failed=rec.failed, wedged=rec.wedged)
            break
        out["flushed_ticks"] = rec.ticks
    try:
        rec.write(cols)
    except RecordingError as exc:
        out["after"] = str(exc)
    rec.event(1.0, "dropped")
    rec.close()
    out.update(bytes_flushed=rec.bytes_flushed, bytes_on_disk=rec.bytes_on_disk)
    print(json.dumps(out), flush=True)
""")


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_rerun_file_sink_on_a_full_disk(small_tmpfs):
    """What Rerun's native file writer does when the disk fills, as RunRecorder reports it: the
    failure shows at a flush (an error, or a flush that times out: the pipeline is wedged), the
    process survives and exits, the file ends mid-message (Rerun's reader refuses it) and the
    repair, once there is room, recovers every complete message before the cut."""
    path = small_tmpfs / "x-full.rrd"
    r = tied_run([sys.executable, "-c", CHILD, str(path)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr  # the process survives the failure and exits (no hang at exit)
    out = json.loads(r.stdout)
    assert out["errno"] == errno.ENOSPC and "disk full" in out["error"] and str(path) in out["error"]
    assert "stopped earlier" in out["after"]
    assert "No space left on device" in r.stderr  # Rerun's own log line names the OS error
    assert out["flushed_ticks"] > 0 and 0 < out["bytes_flushed"] <= out["bytes_on_disk"]
    assert disk_free_bytes(small_tmpfs) < 64 * 1024  # the writer filled the disk
    with pytest.raises(RuntimeError, match="exceeds file size"):
        RrdReader(path).recordings()  # cut mid-message: not readable as it is
    assert not repair_rrd(path, min_free_after_bytes=0).ok  # no room for the repaired copy
    subprocess.run(["mount", "-o", "remount,size=64m", str(small_tmpfs)], check=True)
    res = repair_rrd(path, min_free_after_bytes=0)
    assert res.ok, res.why
    tick = read_run(path).scalars["x/position/setpoint"][0]
    np.testing.assert_array_equal(tick, np.arange(tick.size))
    assert tick.size >= out["flushed_ticks"]  # all that was flushed, and any complete message after


def test_a_close_whose_sink_never_returns_gives_up_and_abandons_the_stream(tmp_path):
    """The run logger's thread must never hang in a recording's close: on a disk that filled since
    the last flush Rerun's file sink can block in its last write for ever (the daemon's logger hung
    there, and no later run was indexed). Here the sink's disconnect blocks until the test ends."""
    from piezod.runlog.recorder import _ABANDONED

    rec = RunRecorder(tmp_path / "x-stuck.rrd", "x-stuck", "x", {}, 0.0, min_free_bytes=0, flush_timeout_s=0.2)
    rec.write({k: np.zeros(10) for k in ("position_nm", "setpoint_nm", "error_nm", "voltage_v", "z",
                                         "lateness_us", "compute_us")} | {"t_s": np.arange(10) * 1e-4})
    release, entered = threading.Event(), threading.Event()

    def stuck() -> None:  # a sink that never finishes (until the test lets it)
        entered.set()
        release.wait()

    rec.rec.disconnect = stuck
    try:
        with pytest.raises(RecordingError, match="did not close the file in 0.2 s") as exc:
            rec.close()
        assert entered.is_set() and rec.closed and rec.wedged
        assert exc.value.errno == errno.EIO  # tmp_path's disk is not full
        assert any(s is rec.rec for s in _ABANDONED)  # never flushed again, not even at exit
        rec.close()  # a second close does nothing
    finally:
        release.set()
