"""The retention policy for ``runs/<axis>/``: delete the oldest finished runs' .rrd files when the
recordings take more than ``max_total_bytes`` or are older than ``max_age_s``.

Defaults (the daemon's ``rerun.max_total_gb`` and ``rerun.max_age_days``): 20 GB (20·10⁹ bytes,
about 2.6 hours of 10 kHz recording at ~211 bytes per sample) and 90 days; the newest
``DEFAULT_KEEP_NEWEST`` runs are always kept. Never deleted either: the runs in ``keep`` (e.g. the
open ones), the runs this process started that have not ended (maybe open), a file being repaired,
and a file still waiting for its repair (no footer yet). A deleted run stays in the index —
``runs()`` lists it with ``file: null`` and ``deleted: true`` — through a ``deleted`` line naming
why.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from piezod.runlog.disk import RecordingError, fit_path
from piezod.runlog.index import RunIndex
from piezod.runlog.repair import has_footer

log = logging.getLogger("piezod.runlog")

DEFAULT_MAX_TOTAL_BYTES = 20 * 10**9
DEFAULT_MAX_AGE_S = 90 * 86_400.0
DEFAULT_KEEP_NEWEST = 5


@dataclass(frozen=True)
class RetentionPolicy:
    """``max_total_bytes`` [bytes] and ``max_age_s`` [s]: None for no limit. ``keep_newest``: that
    many of the newest runs are never deleted."""

    max_total_bytes: int | None = DEFAULT_MAX_TOTAL_BYTES
    max_age_s: float | None = DEFAULT_MAX_AGE_S
    keep_newest: int = DEFAULT_KEEP_NEWEST

    @classmethod
    def from_config(cls, max_total_gb: float | None, max_age_days: float | None,
                    keep_newest: int = DEFAULT_KEEP_NEWEST) -> RetentionPolicy:
        """From the daemon's ``rerun.max_total_gb`` [GB, 10⁹ bytes] and ``rerun.max_age_days`` [days]."""
        return cls(None if max_total_gb is None else int(max_total_gb * 1e9),
                   None if max_age_days is None else max_age_days * 86_400.0, keep_newest)

    def apply(self, index: RunIndex, keep: Iterable[str] = (), now_unix: float | None = None) -> list[str]:
        return apply_retention(index, self.max_total_bytes, self.max_age_s, keep, keep_newest=self.keep_newest,
                               now_unix=now_unix)


def _size(path: Path) -> int | None:
    try:
        return path.stat().st_size
    except OSError:
        return None


def apply_retention(index: RunIndex, max_total_bytes: int | None = DEFAULT_MAX_TOTAL_BYTES,
                    max_age_s: float | None = DEFAULT_MAX_AGE_S, keep: Iterable[str] = (), *,
                    keep_newest: int = DEFAULT_KEEP_NEWEST, now_unix: float | None = None) -> list[str]:
    """Delete runs' files, oldest first: every deletable run started more than ``max_age_s`` [s]
    before ``now_unix`` (default: now), then more until the run files of the axis take at most
    ``max_total_bytes`` [bytes] (counting the files that are kept). Notes a ``deleted`` line for
    each; returns the deleted run ids. A limit that cannot be met with what may be deleted is met as
    far as it can be (and logged)."""
    if max_total_bytes is not None and max_total_bytes < 0:
        raise ValueError(f"max_total_bytes = {max_total_bytes} must be ≥ 0 (or None: no limit)")
    if max_age_s is not None and max_age_s < 0:
        raise ValueError(f"max_age_s = {max_age_s} must be ≥ 0 (or None: no limit)")
    now = time.time() if now_unix is None else now_unix
    runs = [r for r in index.runs() if r.get("file") and not r.get("deleted")]
    files = {r["run_id"]: Path(r["file"]) for r in runs}
    sizes: dict[str, int] = {}
    for rid, path in files.items():
        size = _size(path)
        if size is not None:
            sizes[rid] = size
    runs = [r for r in runs if r["run_id"] in sizes]  # files already gone count for nothing

    def started(r: dict) -> float:
        if r.get("start_unix") is not None:
            return float(r["start_unix"])
        try:
            return files[r["run_id"]].stat().st_mtime
        except OSError:
            return now

    runs.sort(key=started)
    protected = set(keep) | set(index.busy)
    if keep_newest > 0:
        newest = sorted(index.runs(), key=lambda r: r.get("start_unix") or 0.0)[-keep_newest:]
        protected |= {r["run_id"] for r in newest}
    for r in runs:
        rid = r["run_id"]
        if r["outcome"] == "incomplete" and rid in index.started_here:
            protected.add(rid)  # maybe open: its recorder may be writing
        elif not (r.get("recovered") or r.get("recovery_failed")) and not has_footer(files[rid]):
            protected.add(rid)  # waiting for its repair (a killed writer's, or a full disk's)
    deletable = [r for r in runs if r["run_id"] not in protected]
    total = sum(sizes[r["run_id"]] for r in runs)
    deleted: list[str] = []

    def delete(r: dict, reason: str) -> None:
        nonlocal total
        rid = r["run_id"]
        with index.files_lock:
            if rid in index.busy:
                return
            try:
                os.unlink(files[rid])
            except FileNotFoundError:
                pass
            except OSError as exc:
                log.error("retention: %s not deleted: %s", files[rid], exc.strerror)
                return
            with contextlib.suppress(OSError):  # a calibration's fitted model goes with its recording
                os.unlink(fit_path(files[rid]))
        total -= sizes[rid]
        deleted.append(rid)
        try:
            index.deleted(rid, reason, sizes[rid])
        except RecordingError as exc:
            log.error("retention: %s deleted but not noted: %s", files[rid], exc)
        log.info("retention: run %s deleted (%s, %d bytes)", rid, reason, sizes[rid])

    if max_age_s is not None:
        for r in list(deletable):
            age_s = now - started(r)
            if age_s > max_age_s:
                delete(r, f"older than max_age_s = {max_age_s:g} s ({age_s / 86_400:.1f} days)")
                deletable.remove(r)
    if max_total_bytes is not None:
        for r in list(deletable):
            if total <= max_total_bytes:
                break
            delete(r, f"run files above max_total_bytes = {max_total_bytes} ({total} bytes)")
        if total > max_total_bytes:
            log.warning("retention: the run files of %s take %d bytes, above max_total_bytes = %d; the rest "
                        "is kept (the newest %d runs, open runs, files waiting for repair)", index.dir, total,
                        max_total_bytes, keep_newest)
    return deleted
