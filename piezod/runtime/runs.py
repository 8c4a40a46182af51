"""The run registry: what the daemon knows of this process's runs, behind one lock.

Written from several threads — the Zenoh ``run`` thread (a run accepted), the serve thread
(the loop's events: started, finished, ended), the run logger (metrics, ticks logged) — and read
by the status and ``runs`` queries. Every access goes through a method that holds the lock;
callers get copies, never the live records.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, replace


@dataclass(frozen=True)
class RunInfo:
    run_id: str
    num: int
    spec: dict
    duration_s: float
    ticks: int
    state: str = "accepted"  # accepted → running → finished | ended
    ended: str | None = None  # why it ended (the cause), once it has
    fault: str | None = None  # the fault code when a fault ended it
    metrics: dict | None = None
    logged_ticks: int | None = None
    start_at: float | None = None  # the common start time asked for [unix s], or None
    start: dict | None = None  # how the start went: started_unix, start_at, skew_s, clock (docs/daemon.md#across-hosts)

    @property
    def outcome(self) -> str:
        return self.state if self.ended is None else f"{self.state}: {self.ended}"


class RunRegistry:
    """Runs by number. ``keep``: how many ended runs to remember (the index on disk has them all)."""

    def __init__(self, keep: int = 16) -> None:
        self._lock = threading.Lock()
        self._runs: dict[int, RunInfo] = {}
        self._keep = keep

    def add(self, info: RunInfo) -> None:
        with self._lock:
            self._runs[info.num] = info
            ended = [n for n in sorted(self._runs) if self._runs[n].ended is not None]
            for n in ended[:max(len(ended) - self._keep, 0)]:
                del self._runs[n]

    def remove(self, num: int) -> None:
        with self._lock:
            self._runs.pop(num, None)

    def get(self, num: int) -> RunInfo | None:
        with self._lock:
            return self._runs.get(num)

    def started(self, num: int) -> RunInfo | None:
        return self._update(num, open_only=True, state="running")

    def finished(self, num: int, cause: str) -> RunInfo | None:
        return self._update(num, open_only=True, state="finished", ended=cause)

    def ended(self, num: int, cause: str, fault: str | None = None) -> RunInfo | None:
        with self._lock:
            info = self._runs.get(num)
            if info is None or info.ended is not None:  # ended once: the first word stands
                return info
            info = replace(info, state="ended", ended=cause, fault=fault)
            self._runs[num] = info
            return info

    def set_start(self, num: int, start: dict) -> RunInfo | None:
        return self._update(num, start=start)

    def logged(self, num: int, metrics: dict, ticks: int) -> RunInfo | None:
        return self._update(num, metrics=metrics, logged_ticks=ticks)

    def _update(self, num: int, open_only: bool = False, **changes) -> RunInfo | None:
        with self._lock:
            info = self._runs.get(num)
            if info is None or (open_only and info.ended is not None):  # an ended run stays as it ended
                return info
            info = replace(info, **changes)
            self._runs[num] = info
            return info

    def open_runs(self) -> list[RunInfo]:
        """Runs not ended yet (accepted or running)."""
        with self._lock:
            return [r for r in self._runs.values() if r.ended is None]

    def all(self) -> list[RunInfo]:
        with self._lock:
            return list(self._runs.values())
