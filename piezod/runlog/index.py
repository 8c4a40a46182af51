"""The run index: ``<runs_dir>/<axis>/index.jsonl``, one JSON line per event of a run: ``started``,
``ended``, ``recovered`` (its file repaired after a crash), ``recovery_failed`` (nothing could be
read from it), ``deleted`` (its file removed by the retention policy).

A run with a ``started`` line and no ``ended`` line did not end cleanly (the daemon was killed):
it is reported ``incomplete``; its .rrd holds everything up to the last flush but has no footer.
``start_recovery()``, started by the daemon at start-up, repairs such files in a background thread
(piezod/runlog/repair.py: bounded memory, a child process, never delaying READY) and notes
``recovered``; ``recover()`` does the same synchronously. Any file without a footer is repaired —
also that of a run whose recording stopped on a full disk. The runs this process started are never
touched: they may be open.

Writing a line raises :class:`RecordingError` (never a bare OSError) naming the index and the OS
error, and leaves no partial line behind. A ``started`` line first reserves ``END_RESERVE_BYTES``
beyond the index's end (``fallocate`` with ``FALLOC_FL_KEEP_SIZE``): the run's ``ended`` line
then finds its blocks already allocated, on a disk that fills up meanwhile
(docs/runlog.md#a-full-disk). A ``withdrawn`` line takes back a ``started`` one for a run the loop
then refused: it never ran.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import logging
import os
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from piezod.runlog.disk import DEFAULT_MIN_FREE_BYTES, RecordingError
from piezod.runlog.repair import RepairResult, has_footer, remove_stale_temp_files, repair_rrd

__all__ = ["RecordingError", "RecoveryWorker", "RunIndex"]

log = logging.getLogger("piezod.runlog")
RECOVERY_NICE = 10  # the repair's thread and its child process: below the daemon's threads
END_RESERVE_BYTES = 64 * 1024  # room kept allocated past the index's end for the open runs' ended lines
_FALLOC_FL_KEEP_SIZE = 1
_libc = ctypes.CDLL(None, use_errno=True)


def _reserve(fd: int, offset: int, nbytes: int) -> None:
    """Allocate [offset, offset + nbytes) of the file without changing its size (Linux
    fallocate(2) with FALLOC_FL_KEEP_SIZE). Raises OSError (ENOSPC: no room for it); a file
    system without fallocate is left as it is."""
    if _libc.fallocate(fd, _FALLOC_FL_KEEP_SIZE, ctypes.c_int64(offset), ctypes.c_int64(nbytes)) != 0:
        err = ctypes.get_errno()
        if err in (errno.EOPNOTSUPP, errno.ENOSYS):
            return
        raise OSError(err, os.strerror(err))


class RunIndex:
    def __init__(self, runs_dir: str | Path, axis: str) -> None:
        self.dir = Path(runs_dir).absolute() / axis  # the files it names resolve from any working directory
        self.dir.mkdir(parents=True, exist_ok=True)
        self.path = self.dir / "index.jsonl"
        self._lock = threading.Lock()  # one line at a time
        self.files_lock = threading.Lock()  # held while a run's file is claimed for repair or deleted
        self.busy: set[str] = set()  # run ids whose file a repair is rewriting now
        self.started_here: set[str] = set()  # runs started by this process: maybe open, never repaired

    def rrd_path(self, run_id: str) -> Path:
        return self.dir / f"{run_id}.rrd"

    def _append(self, doc: dict, durable: bool = False) -> None:
        """One line; durable: with END_RESERVE_BYTES reserved past it first (refused if there is no room)."""
        line = (json.dumps(doc, default=str) + "\n").encode("utf-8")
        with self._lock:
            size = None
            try:
                with self.path.open("ab") as fh:
                    size = fh.tell()
                    if durable:  # room for the ends first: a run whose end has no room does not start
                        _reserve(fh.fileno(), size, len(line) + END_RESERVE_BYTES)
                    fh.write(line)
                    fh.flush()  # the kernel has it: its blocks are allocated (a full disk fails here, not later)
            except OSError as exc:
                if size is not None:  # no partial line: it would swallow the next one
                    with contextlib.suppress(OSError):
                        os.truncate(self.path, size)
                reasons: dict[int | None, str] = {errno.ENOSPC: "disk full", errno.EDQUOT: "disk quota exceeded",
                                                  errno.EIO: "I/O error", errno.EROFS: "read-only file system"}
                what = reasons.get(exc.errno, exc.strerror or type(exc).__name__)
                raise RecordingError(self.path, f"run index line ({doc.get('event')} of {doc.get('run_id')}) "
                                                f"not written: {what}", exc.errno) from exc

    def started(self, run_id: str, axis: str, trajectory: dict, duration_s: float, properties: dict,
                start_unix: float | None = None) -> None:
        self._append({"event": "started", "run_id": run_id, "axis": axis, "trajectory": trajectory,
                      "duration_s": duration_s, "start_unix": time.time() if start_unix is None else start_unix,
                      "file": str(self.rrd_path(run_id)), "properties": properties}, durable=True)
        self.started_here.add(run_id)

    def withdrawn(self, run_id: str, why: str) -> None:
        """The loop refused the run after its ``started`` line: it never ran (``runs()`` leaves it out)."""
        self._append({"event": "withdrawn", "run_id": run_id, "why": why, "unix": time.time()}, durable=True)

    def ended(self, run_id: str, outcome: str, metrics: dict, ticks: int, recording: str = "complete") -> None:
        """recording: ``complete``, ``stopped at T s: why`` (the file holds the run up to T) or
        ``none: why`` (no file was written)."""
        self._append({"event": "ended", "run_id": run_id, "outcome": outcome, "metrics": metrics, "ticks": ticks,
                      "recording": recording, "end_unix": time.time()}, durable=True)

    def start(self, run_id: str, start: dict) -> None:
        """How the run started: its first tick's unix time, the start_at asked, the skew, the clock."""
        self._append({"event": "start", "run_id": run_id, "start": start})

    def recovered(self, run_id: str, result: RepairResult) -> None:
        self._append({"event": "recovered", "run_id": run_id, "unix": time.time(), "bytes_in": result.bytes_in,
                      "bytes_out": result.bytes_out, "seconds": round(result.seconds, 3)})

    def recovery_failed(self, run_id: str, why: str) -> None:
        self._append({"event": "recovery_failed", "run_id": run_id, "unix": time.time(), "why": why})

    def deleted(self, run_id: str, reason: str, size_bytes: int) -> None:
        self._append({"event": "deleted", "run_id": run_id, "unix": time.time(), "reason": reason,
                      "bytes": size_bytes})

    def runs(self) -> list[dict]:
        """Every run in the index, oldest first: started runs merged with their end. Extras where
        they apply: ``recovered`` (True), ``recovery_failed`` (why), ``deleted`` (True, and ``file``
        is then None)."""
        if not self.path.exists():
            return []
        runs: dict[str, dict] = {}
        for line in self.path.read_text(encoding="utf-8", errors="replace").splitlines():
            try:
                doc = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a crash
            if not isinstance(doc, dict):
                continue
            rid = doc.get("run_id")
            if not isinstance(rid, str):  # no run's line
                continue
            event = doc.get("event")
            if event == "started":
                file = doc.get("file")
                if isinstance(file, str) and not Path(file).is_absolute():  # written by an older piezod
                    file = str(self.rrd_path(rid))  # the recordings live next to their index
                runs[rid] = {"run_id": rid, "axis": doc.get("axis"), "trajectory": doc.get("trajectory"),
                             "start_unix": doc.get("start_unix"), "duration_s": doc.get("duration_s"),
                             "file": file, "outcome": "incomplete", "metrics": None, "ticks": None}
                props = doc.get("properties")
                if not isinstance(props, dict):
                    props = {}
                for k in ("profile", "profile_store_name"):  # the profile the run used
                    runs[rid][k] = props.get(k)
                runs[rid]["recording"] = None  # how complete its file is: from its end line (docs/runlog.md)
            elif rid not in runs:
                continue
            elif event == "ended":
                recording = doc.get("recording")
                if not isinstance(recording, str):
                    recording = "complete"
                runs[rid].update(outcome=doc.get("outcome"), metrics=doc.get("metrics"), ticks=doc.get("ticks"),
                                 recording=recording)
                if recording.startswith("none"):
                    runs[rid]["file"] = None
            elif event == "withdrawn":
                del runs[rid]
            elif event == "start":
                runs[rid]["start"] = doc.get("start")
            elif event == "recovered":
                runs[rid]["recovered"] = True
            elif event == "recovery_failed":
                runs[rid]["recovery_failed"] = doc.get("why") or "unreadable"
            elif event == "deleted":
                runs[rid].update(file=None, deleted=True)
        for r in runs.values():  # no end line (and not this process's: it may be open): what the disk holds
            if r["recording"] is None and r["file"] and not r.get("deleted") and r["run_id"] not in self.started_here:
                if Path(r["file"]).is_file():
                    r["recording"] = "incomplete: the daemon ended before the run's end was written"
                else:
                    r["recording"] = ("none: no recording on disk (the daemon ended before the run's first samples "
                                      "were written, or the file was removed)")
                    r["file"] = None
        return list(runs.values())

    # -- repair of files left without a footer ------------------------------------------------------
    def needs_repair(self, skip: Iterable[str] = ()) -> list[dict]:
        """The runs whose file has no footer and was not repaired (or found unreadable) before,
        except ``skip`` and the runs this process started. Reads 12 bytes of each run's file."""
        skip = set(skip) | self.started_here
        out = []
        for r in self.runs():
            if r["run_id"] in skip or r.get("recovered") or r.get("recovery_failed") or not r.get("file"):
                continue
            path = Path(r["file"])
            if path.is_file() and not has_footer(path):
                out.append(r)
        return out

    def repair_run(self, run: dict, stop: threading.Event | None = None,
                   min_free_bytes: int = DEFAULT_MIN_FREE_BYTES) -> RepairResult | None:
        """Repair one run's file (see ``needs_repair``) and note the outcome in the index: ``recovered``,
        or ``recovery_failed`` when the file itself is unreadable (not when stopped or short of disk:
        the next start tries again). None if the file went away (deleted) before the repair began."""
        rid = run["run_id"]
        with self.files_lock:
            path = Path(run["file"])
            if rid in self.busy or not path.is_file():
                return None
            self.busy.add(rid)
        try:
            res = repair_rrd(path, stop=stop, min_free_after_bytes=min_free_bytes)
        finally:
            with self.files_lock:
                self.busy.discard(rid)
        try:
            if res.ok:
                self.recovered(rid, res)
                log.info("run %s: recording repaired (%d → %d bytes, %.1f s)", rid, res.bytes_in, res.bytes_out,
                         res.seconds)
            elif res.bad_file and not (stop is not None and stop.is_set()):
                self.recovery_failed(rid, res.why)
                log.error("run %s: recording cannot be repaired: %s", rid, res.why)
            else:
                log.warning("run %s: recording not repaired: %s", rid, res.why)
        except RecordingError as exc:
            log.error("run %s: %s", rid, exc)
        return res

    def recover(self, skip: Iterable[str] = ()) -> list[str]:
        """Repair every file that needs it, now, in this thread; returns the recovered run ids."""
        remove_stale_temp_files(self.dir)
        done = []
        for r in self.needs_repair(skip):
            res = self.repair_run(r)
            if res is not None and res.ok:
                done.append(r["run_id"])
        return done

    def start_recovery(self, on_done: Callable[[list[str]], None] | None = None, skip: Iterable[str] = (),
                       nice: int = RECOVERY_NICE, min_free_bytes: int = DEFAULT_MIN_FREE_BYTES) -> RecoveryWorker:
        """Repair in a background thread what ``recover()`` would; returns the started thread at once.
        The list of what to repair is taken now (the runs this process starts later are not on it).
        ``on_done(run_ids)`` is called from that thread with the recovered run ids when it is done —
        also after ``stop()``, with what it finished. Call ``worker.stop()`` at shutdown: it ends the
        repair in progress within ~1 s, leaving that file as it was and no temporary file behind.
        min_free_bytes: what the repair leaves free (the daemon's rerun.min_free_mb)."""
        worker = RecoveryWorker(self, self.needs_repair(skip), on_done, nice, min_free_bytes)
        worker.start()
        return worker


class RecoveryWorker(threading.Thread):
    """The background repair (``RunIndex.start_recovery``). ``results``: a RepairResult per file
    tried; ``recovered_ids``: the run ids repaired; ``stop(timeout_s)``: end it and wait for it."""

    def __init__(self, index: RunIndex, todo: list[dict], on_done: Callable[[list[str]], None] | None,
                 nice: int, min_free_bytes: int = DEFAULT_MIN_FREE_BYTES) -> None:
        super().__init__(name=f"rrd-repair-{index.dir.name}", daemon=False)
        self.min_free_bytes = min_free_bytes
        self.index = index
        self.todo = todo
        self.on_done = on_done
        self.nice = nice
        self.stopping = threading.Event()
        self.results: list[RepairResult] = []
        self.recovered_ids: list[str] = []

    def run(self) -> None:
        if self.nice:
            try:  # Linux: the nice value is per thread; the repair's child process inherits it
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self.nice)
            except OSError as exc:
                log.debug("repair thread keeps its priority: %s", exc)
        try:
            remove_stale_temp_files(self.index.dir)
            for run in self.todo:
                if self.stopping.is_set():
                    break
                res = self.index.repair_run(run, stop=self.stopping, min_free_bytes=self.min_free_bytes)
                if res is None:
                    continue
                self.results.append(res)
                if res.ok:
                    self.recovered_ids.append(run["run_id"])
        except Exception:  # noqa: BLE001 - a background thread: log, never take the daemon down
            log.exception("recording repair failed")
        finally:
            if self.on_done is not None:
                try:
                    self.on_done(list(self.recovered_ids))
                except Exception:  # noqa: BLE001
                    log.exception("recording repair: on_done callback failed")

    def stop(self, timeout_s: float = 2.0) -> bool:
        """Stop the repair (the file being repaired stays as it was) and wait up to ``timeout_s`` [s];
        True if the thread has ended."""
        self.stopping.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout_s)
        return not self.is_alive()
