"""The retention policy on real files: by total size and by age (start times set explicitly),
never the newest N, the kept (open) runs or files waiting for their repair."""

from __future__ import annotations

import numpy as np
import pytest

from piezod.runlog.disk import fit_path
from piezod.runlog.index import RunIndex
from piezod.runlog.repair import FOOTER_MAGIC, has_footer
from piezod.runlog.retention import DEFAULT_MAX_AGE_S, DEFAULT_MAX_TOTAL_BYTES, RetentionPolicy, apply_retention

from .helpers import copy_to

DAY_S = 86_400.0
NOW = 1_800_000_000.0  # the "now" of every test [unix s]
MB = 1_000_000


def make_runs(tmp_path, sizes_mb, ages_days, ended=True) -> RunIndex:
    """Runs x-0 (oldest) … x-n with files of the given sizes, started the given days before NOW,
    written by an earlier process (a fresh RunIndex reads them)."""
    writer = RunIndex(tmp_path, "x")
    rng = np.random.default_rng(11)
    for i, (mb, age) in enumerate(zip(sizes_mb, ages_days, strict=True)):
        rid = f"x-{i}"
        # retention reads no recording, only sizes and the footer's last 12 bytes: a stand-in will do
        writer.rrd_path(rid).write_bytes(rng.bytes(int(mb * MB) - 12) + FOOTER_MAGIC + b"\x01\0\0\0")
        writer.started(rid, "x", {"kind": "sine"}, 1.0, {}, start_unix=NOW - age * DAY_S)
        if ended:
            writer.ended(rid, "finished: trajectory finished", {}, 10)
    return RunIndex(tmp_path, "x")


def test_the_stand_in_files_look_closed(tmp_path):
    index = make_runs(tmp_path, [0.01], [1])
    assert has_footer(index.rrd_path("x-0"))


def on_disk(index: RunIndex) -> list[str]:
    return sorted(p.stem for p in index.dir.glob("*.rrd"))


def test_the_defaults():
    assert DEFAULT_MAX_TOTAL_BYTES == 20 * 10**9 and DEFAULT_MAX_AGE_S == 90 * DAY_S
    p = RetentionPolicy.from_config(20.0, 90.0)
    assert (p.max_total_bytes, p.max_age_s, p.keep_newest) == (20 * 10**9, 90 * DAY_S, 5)
    assert RetentionPolicy.from_config(None, None).max_total_bytes is None


def test_by_total_size_the_oldest_go_first_and_the_newest_stay(tmp_path):
    index = make_runs(tmp_path, [1] * 8, [8, 7, 6, 5, 4, 3, 2, 1])
    gone = apply_retention(index, 3.5 * MB, None, keep=set(), keep_newest=2, now_unix=NOW)
    assert gone == ["x-0", "x-1", "x-2", "x-3", "x-4"]  # 3 MB left ≤ 3.5 MB
    assert on_disk(index) == ["x-5", "x-6", "x-7"]
    runs = {r["run_id"]: r for r in index.runs()}
    assert runs["x-0"]["deleted"] is True and runs["x-0"]["file"] is None
    assert runs["x-0"]["outcome"] == "finished: trajectory finished"  # still listed, with its outcome
    assert "deleted" not in runs["x-5"] and runs["x-5"]["file"] == str(index.rrd_path("x-5"))
    assert apply_retention(index, 3.5 * MB, None, keep_newest=2, now_unix=NOW) == []  # nothing more to do
    assert sum(1 for ln in index.path.read_text().splitlines() if '"deleted"' in ln) == 5


def test_by_size_the_newest_n_and_the_kept_runs_are_never_deleted(tmp_path):
    index = make_runs(tmp_path, [1] * 6, [6, 5, 4, 3, 2, 1])
    gone = apply_retention(index, 0, None, keep={"x-0"}, keep_newest=3, now_unix=NOW)
    assert gone == ["x-1", "x-2"] and on_disk(index) == ["x-0", "x-3", "x-4", "x-5"]


def test_by_age(tmp_path):
    index = make_runs(tmp_path, [0.1] * 6, [200, 120, 91, 89, 10, 0])
    gone = apply_retention(index, None, 90 * DAY_S, keep_newest=1, now_unix=NOW)
    assert gone == ["x-0", "x-1", "x-2"] and on_disk(index) == ["x-3", "x-4", "x-5"]
    reasons = [ln for ln in index.path.read_text().splitlines() if '"deleted"' in ln]
    assert "older than max_age_s" in reasons[0]


def test_by_age_the_newest_n_stay_however_old(tmp_path):
    index = make_runs(tmp_path, [0.1] * 4, [400, 300, 200, 100])
    assert apply_retention(index, None, 90 * DAY_S, keep_newest=2, now_unix=NOW) == ["x-0", "x-1"]


def test_open_runs_and_files_waiting_for_repair_are_kept(tmp_path, killed_small):
    writer = RunIndex(tmp_path, "x")
    for i, age in enumerate([9, 8, 7, 6]):
        rid = f"x-{i}"
        copy_to(killed_small, writer.dir, rid)  # a killed recording: no footer
        writer.started(rid, "x", {"kind": "sine"}, 1.0, {}, start_unix=NOW - age * DAY_S)
    writer.ended("x-1", "ended: recording failed: disk full", {}, 10)  # ended, but its file has no footer
    index = RunIndex(tmp_path, "x")
    assert index.recover(skip={"x-2", "x-3"}) == ["x-0", "x-1"]
    index.started("x-9", "x", {"kind": "sine"}, 1.0, {}, start_unix=NOW)  # open in this process
    copy_to(killed_small, index.dir, "x-9")
    writer.ended("x-3", "ended: recording failed: disk full", {}, 10)
    # x-2 and x-3 (ended on a full disk): no footer, not repaired yet; x-9: open here — kept, whatever the limits
    gone = apply_retention(index, 0, 0.0, keep_newest=0, now_unix=NOW)
    assert sorted(gone) == ["x-0", "x-1"] and on_disk(index) == ["x-2", "x-3", "x-9"]
    assert index.recover() == ["x-2", "x-3"]  # once repaired (x-9 is this process's: never), they may go
    assert sorted(apply_retention(index, 0, 0.0, keep_newest=0, now_unix=NOW)) == ["x-2", "x-3"]


def test_a_file_being_repaired_is_kept(tmp_path):
    index = make_runs(tmp_path, [1, 1], [5, 4])
    index.busy.add("x-0")
    assert apply_retention(index, 0, None, keep_newest=0, now_unix=NOW) == ["x-1"]


def test_files_already_gone_and_bad_limits(tmp_path):
    index = make_runs(tmp_path, [1, 1, 1], [3, 2, 1])
    index.rrd_path("x-0").unlink()
    assert apply_retention(index, 1 * MB, None, keep_newest=0, now_unix=NOW) == ["x-1"]
    with pytest.raises(ValueError, match="max_total_bytes"):
        apply_retention(index, -1, None)
    with pytest.raises(ValueError, match="max_age_s"):
        apply_retention(index, None, -1.0)


def test_a_calibrations_fitted_model_goes_with_its_recording(tmp_path):
    index = make_runs(tmp_path, [1] * 4, [4, 3, 2, 1])
    for rid in ("x-0", "x-3"):  # two calibration runs: their fitted models beside them
        fit_path(index.rrd_path(rid)).write_bytes(b"fit")
    gone = apply_retention(index, 2.5 * MB, None, keep=set(), keep_newest=1, now_unix=NOW)
    assert gone == ["x-0", "x-1"]
    assert not fit_path(index.rrd_path("x-0")).exists() and fit_path(index.rrd_path("x-3")).exists()
