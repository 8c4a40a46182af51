"""A full disk never makes the record lie (docs/runlog.md#a-full-disk), with a real daemon on a
real 64 MB tmpfs (root: the test mounts it):

1. a run asked for while the runs directory is full is refused (``unrecordable``), moves nothing
   and leaves no line in the index;
2. a run whose disk fills up mid-run goes on to its end: its recording stops (a warning event
   naming the run), its ``ended`` line still reaches the index (the room reserved at its start)
   with the trajectory's true outcome AND how far the recording got;
3. after a restart, status, events, the index and ``piezod.runs.load`` agree on every run.
"""

from __future__ import annotations

import uuid
from pathlib import Path

import pytest

from piezod import runs as piezod_runs
from piezod.client import Client, ClientError
from piezod.runlog.repair import has_footer

from .conftest import RunningDaemon
from .disk import fill, poll, small_tmpfs

TMPFS_MB = 64  # above RunRecorder's own 16 MB margin: only the test's fill stops the recording
RATE_HZ = 10_000.0  # the default rate
# a busy machine (2 cores, the rest of the suite beside) must not turn this into a stall test
STARVED_OK = {"safety": {"max_gap_s": 2.0}, "supervision": {"loop_dead_s": 10.0}}


@pytest.fixture
def tmpfs(tmp_path):
    with small_tmpfs(tmp_path, TMPFS_MB) as mnt:
        yield mnt


def test_a_run_on_a_full_runs_directory_is_refused_and_the_index_says_nothing(tmpfs):
    axis = "fd" + uuid.uuid4().hex[:6]
    d = RunningDaemon({"axis": axis, "runs_dir": str(tmpfs), "rerun": {"min_free_mb": 1}, **STARVED_OK})
    try:
        filler = fill(tmpfs)
        with Client(axis, connect=[d.endpoint]) as c:
            with pytest.raises(ClientError) as ei:
                c.run({"kind": "trapezoid", "duration_s": 0.1})
            assert ei.value.code == "unrecordable", ei.value
            assert "could not be recorded" in str(ei.value) and "min_free_mb" in str(ei.value)
            assert c.status()["state"] == "idle" and c.status()["run"] is None
            assert c.runs() == []  # nothing in the index, nothing live
            filler.unlink()  # room again: the next run is taken and recorded
            res = c.run_and_wait({"kind": "trapezoid", "duration_s": 0.1})
            assert res.finished
        assert d.terminate(timeout_s=10) == 0
        index = piezod_runs.runs(axis, tmpfs)
        assert [r["run_id"] for r in index] == [res.run["run_id"]]
        assert index[0]["recording"] == "complete" and index[0]["outcome"].startswith("finished")
    finally:
        d.close()


def repaired_text(d: RunningDaemon, run_id: str, timeout_s: float = 30.0) -> str:
    """Why the restart repaired run_id's file: its ``recording_repaired`` event, or — when the
    background repair of a small file finished before this client's subscription reached the
    daemon (events are not kept for late subscribers) — the same text in the daemon's log, which
    it writes just before publishing the event."""

    def found() -> str | None:
        while not d.events.empty():
            e = d.events.get_nowait()
            if e["kind"] == "recording_repaired" and e["run_id"] == run_id:
                return str(e["text"])
        line = next((ln for ln in d.log_text().splitlines() if f"run {run_id}: " in ln and "footer" in ln), None)
        return None if line is None else line.split(f"run {run_id}: ", 1)[1]

    return poll(found, f"recording_repaired for {run_id} (event or log line)", timeout_s)


def test_a_disk_filling_mid_run_then_a_restart_status_events_index_and_load_agree(tmpfs):
    axis = "fd" + uuid.uuid4().hex[:6]
    cfg = {"axis": axis, "runs_dir": str(tmpfs), "rerun": {"min_free_mb": 1, "flush_s": 0.2}, **STARVED_OK}
    d = RunningDaemon(cfg)
    try:
        with Client(axis, connect=[d.endpoint]) as c:
            acc = c.run({"kind": "trapezoid", "duration_s": 3.0})
            run_id = acc["run_id"]
            d.wait_event(lambda e: e["kind"] == "run_started" and e["run_id"] == run_id)
            rrd = Path(acc["file"])
            # samples on disk first (a recording is ~2 MB/s at 10 kHz; flushed every 0.2 s here)
            poll(lambda: rrd.is_file() and rrd.stat().st_size > 200_000, "the run's first flushed samples")
            filler = fill(tmpfs)
            seen: dict[str, dict] = {}  # the recording's stop and the run's end, in whichever order they come

            def both(e: dict) -> bool:
                if e["kind"] == "warning" and e.get("run_id") == run_id and "its recording stopped at" in e["text"]:
                    seen["stopped"] = e
                if e["kind"] in ("run_finished", "run_ended") and e["run_id"] == run_id:
                    seen["end"] = e
                return len(seen) == 2

            try:
                d.wait_event(both)
            except AssertionError as exc:
                raise AssertionError(f"{exc}; seen {sorted(seen)}; log:\n{d.log_text()[-4000:]}") from None
            assert "the run goes on" in seen["stopped"]["text"]
            assert seen["end"]["kind"] == "run_finished"  # it ran to its end
            # its end reached the index on the full disk (the room reserved when it started)
            entry = poll(lambda: next((r for r in c.runs() if r["run_id"] == run_id and r.get("recording")), None),
                         "the run's ended line in the index")
            assert entry["outcome"].startswith("finished"), entry
            assert entry["recording"].startswith("stopped at "), entry
            assert entry["file"] is not None
            # while the disk is full, the next run is refused: it could not be recorded
            with pytest.raises(ClientError) as ei:
                c.run({"kind": "trapezoid", "duration_s": 0.1})
            assert ei.value.code == "unrecordable"
        assert d.terminate(timeout_s=10) == 0
    finally:
        d.close()
    # closed on the full disk, the file may lack its footer (the disk was full to the byte) or have it
    # (the guard stopped the recording with room for the footer left): the restart repairs the first only
    needs_repair = not has_footer(rrd)
    filler.unlink()
    d2 = RunningDaemon(cfg)  # a restart on the same runs directory
    try:
        with Client(axis, connect=[d2.endpoint]) as c:
            assert c.status()["state"] == "idle"
            index = c.runs()
        assert [r["run_id"] for r in index] == [run_id]  # the refused run never was
        entry = index[0]
        assert entry["outcome"].startswith("finished") and entry["recording"].startswith("stopped at ")
        # its file, closed on the full disk without a footer, was repaired at the restart on a 64 MB disk:
        # the repair leaves rerun.min_free_mb (1 MB) free, not a fixed 256 MB
        if needs_repair:
            text = repaired_text(d2, run_id)
            assert "full disk" in text and "crash" not in text, text
        stopped_s = float(entry["recording"].removeprefix("stopped at ").split(" s")[0])
        table = piezod_runs.load(run_id, tmpfs)
        meta = piezod_runs.properties(table)
        assert meta["recording"] == entry["recording"] and meta["incomplete"]
        assert meta["outcome"] == entry["outcome"]
        # the file holds the run up to where the recording stopped, and not past it
        t = table.column("t_s").to_numpy()
        assert 0 < table.num_rows and t[-1] - t[0] <= stopped_s + 0.01
        assert table.num_rows < 3.0 * RATE_HZ
        assert entry["metrics"]["rms_error_nm"] is not None  # the figures cover the whole run (from the ring)
    finally:
        d2.close()
