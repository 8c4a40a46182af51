"""The run index: ``<runs_dir>/<axis>/index.jsonl``, one JSON line per start and per end of a run.

A run with a ``started`` line and no ``ended`` line did not end cleanly (the daemon was killed):
it is reported ``incomplete``; its .rrd holds everything up to the last flush. Such a file loads
(Rerun reads the stream) but has no footer; ``recover()``, run by the daemon at start-up, rewrites
it through Rerun's own reader and writer so that it gets one, and notes ``recovered`` in the index.
"""

from __future__ import annotations

import json
import time
from pathlib import Path


class RunIndex:
    def __init__(self, runs_dir: str | Path, axis: str) -> None:
        self.dir = Path(runs_dir) / axis
        self.dir.mkdir(parents=True, exist_ok=True)
        self.path = self.dir / "index.jsonl"

    def rrd_path(self, run_id: str) -> Path:
        return self.dir / f"{run_id}.rrd"

    def _append(self, doc: dict) -> None:
        with self.path.open("a", encoding="utf-8") as fh:
            fh.write(json.dumps(doc, default=str) + "\n")
            fh.flush()

    def started(self, run_id: str, axis: str, trajectory: dict, duration_s: float, properties: dict) -> None:
        self._append({"event": "started", "run_id": run_id, "axis": axis, "trajectory": trajectory,
                      "duration_s": duration_s, "start_unix": time.time(), "file": str(self.rrd_path(run_id)),
                      "properties": properties})

    def ended(self, run_id: str, outcome: str, metrics: dict, ticks: int) -> None:
        self._append({"event": "ended", "run_id": run_id, "outcome": outcome, "metrics": metrics, "ticks": ticks,
                      "end_unix": time.time()})

    def recover(self) -> list[str]:
        """Give the files of incomplete runs their footer (once); returns the recovered run ids."""
        from rerun.chunk import RrdReader

        done = []
        for r in self.runs():
            path = Path(r["file"]) if r.get("file") else None
            if r["outcome"] != "incomplete" or r.get("recovered") or path is None or not path.exists():
                continue
            tmp = path.with_suffix(".recovering.rrd")
            try:
                reader = RrdReader(path)
                store = reader.recordings()[0]
                reader.stream().collect().write_rrd(tmp, application_id=store.application_id,
                                                    recording_id=store.recording_id)
                tmp.replace(path)
            except Exception:  # noqa: BLE001 - a file cut mid-message: leave it for a human
                tmp.unlink(missing_ok=True)
                continue
            self._append({"event": "recovered", "run_id": r["run_id"], "unix": time.time()})
            done.append(r["run_id"])
        return done

    def runs(self) -> list[dict]:
        """Every run in the index, oldest first: started runs merged with their end."""
        if not self.path.exists():
            return []
        runs: dict[str, dict] = {}
        for line in self.path.read_text(encoding="utf-8").splitlines():
            try:
                doc = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a crash
            rid = doc.get("run_id")
            if doc.get("event") == "started":
                runs[rid] = {"run_id": rid, "axis": doc.get("axis"), "trajectory": doc.get("trajectory"),
                             "start_unix": doc.get("start_unix"), "duration_s": doc.get("duration_s"),
                             "file": doc.get("file"), "outcome": "incomplete", "metrics": None, "ticks": None}
            elif doc.get("event") == "ended" and rid in runs:
                runs[rid].update(outcome=doc.get("outcome"), metrics=doc.get("metrics"), ticks=doc.get("ticks"))
            elif doc.get("event") == "recovered" and rid in runs:
                runs[rid]["recovered"] = True
        return list(runs.values())
