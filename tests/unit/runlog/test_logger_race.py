"""The run logger and a loop that exits while a pass is under way: the rows the loop published
after the pass read its end are added to the same recording by the next pass — the file is not
closed and reopened (which would start it again and lose what was written)."""

from __future__ import annotations

import numpy as np

from piezod.config import DaemonConfig
from piezod.runlog.index import RunIndex
from piezod.runlog.logger import RunLogger
from piezod.runlog.read import read_run
from piezod.runtime.ring import COLUMNS
from piezod.runtime.runs import RunInfo, RunRegistry

DT = 1e-4


class FakeSource:
    """A sample source whose loop has exited; ``seq()`` answers ``lag_first`` on its first call
    in a pass (the pass read its end before the loop's last ticks were published)."""

    def __init__(self, n: int, axes=("x",)) -> None:
        self.axes = tuple(axes)
        self.dt, self.t0_unix, self.capacity, self.generation = DT, 0.0, 10_000, 1
        self.block = np.zeros((n, len(axes), len(COLUMNS)))
        self.block[:, :, COLUMNS.index("tick")] = np.arange(n)[:, None]
        self.block[:, :, COLUMNS.index("t_s")] = (np.arange(n) * DT)[:, None]
        self.block[:, :, COLUMNS.index("run")] = 1
        self.n = n
        self.answers: list[int] = []
        self.done = False

    def seq(self) -> int:
        return self.answers.pop(0) if self.answers else self.n

    def ticks(self, start, end):
        return self.block[start:end].copy()

    def rows(self, start, end, axis=0):
        return self.block[start:end, axis].copy()

    def finished(self) -> bool:
        return self.done


def test_rows_published_after_a_pass_read_its_end_go_to_the_same_file(tmp_path):
    cfg = DaemonConfig(axis="x", runs_dir=str(tmp_path), rerun={"min_free_mb": 0})
    index = RunIndex(tmp_path, "x")
    runs = RunRegistry()
    runs.add(RunInfo(run_id="x-1", num=1, spec={"kind": "sine"}, duration_s=0.015, ticks=149))
    index.started("x-1", "x", {"kind": "sine"}, 0.015, {})
    src = FakeSource(150)
    logger = RunLogger(cfg, index, src, runs, lambda: {}, lambda doc: None)
    logger.cursor, logger.capacity, logger.generation = 0, src.capacity, src.generation
    # the run has ended and the loop has exited, but this pass read the ring's end at 100
    runs.finished(1, "trajectory finished")
    src.done = True
    src.answers = [100]
    logger._pass()
    assert 1 in logger.open  # not closed: the loop wrote rows this pass did not read
    logger._pass()  # reads 100..150 into the same recording, then closes it
    assert 1 not in logger.open
    rec = next(r for r in index.runs() if r["run_id"] == "x-1")
    assert rec["ticks"] == 150
    tick, _, _ = read_run(rec["file"]).scalars["x/position/setpoint"]
    assert np.array_equal(tick, np.arange(150))


def test_the_logger_reads_from_when_it_is_made_not_from_when_its_thread_runs(tmp_path):
    """The daemon makes and starts the logger before the API takes a run; a run accepted before the
    logger's thread first ran would otherwise start before the logger's cursor and never be recorded."""
    cfg = DaemonConfig(axis="x", runs_dir=str(tmp_path), rerun={"min_free_mb": 0})
    src = FakeSource(150)
    src.answers = [40]  # the ring's end when the logger is made
    logger = RunLogger(cfg, RunIndex(tmp_path, "x"), src, RunRegistry(), lambda: {}, lambda doc: None)
    assert logger.cursor == 40 and not logger.is_alive()
