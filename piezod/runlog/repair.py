"""Repair an .rrd a killed writer left without its footer, in bounded memory.

``repair_rrd(path)`` runs Rerun's own ``rerun rrd filter --continue-on-error`` (the CLI shipped in
the rerun-sdk wheel) with nothing filtered out: it decodes the file message by message and writes
every complete message, then a footer (the manifest the viewer and ``RrdReader.store()`` need), to
a temporary file next to the original (``<name>.rrd.repairing``). The temporary file is checked
(the footer is there and Rerun's reader finds the recording), synced and renamed over the original,
which is never modified in place. Its chunks, the recording's and the blueprint's stores and the
blueprint activation are kept as they were.

Measured (tools/bench/bench_repair.py, figures in docs/runlog.md): the CLI streams — its peak RSS
stays near 120 MB whatever the size of the file — where ``RrdReader(path).stream().collect()``
holds the whole recording (about 4× the file size in RSS). In-process ``stream().write_rrd()`` also
streams, but it keeps only the first recording store (the blueprint is lost) and Rerun's reader
refuses a file cut mid-message, which the CLI reads up to the cut. A child process also keeps the
daemon's own memory flat and can be stopped at once (``stop``).

A file cut mid-message keeps everything before the cut; corrupt messages in the middle are skipped
(``--continue-on-error``); a file from which nothing can be read is left untouched and reported.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import subprocess
import tempfile
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

from piezod.runlog.disk import DEFAULT_MIN_FREE_BYTES, disk_free_bytes
from piezod.runtime.rt import die_with_parent

TEMP_SUFFIX = ".repairing"  # <run_id>.rrd.repairing, next to the file it replaces
FOOTER_MAGIC = b"RRF2FOOT"  # an .rrd with its footer ends with this and a 4-byte footer version
POLL_S = 0.05  # how often the wait for the child looks at the stop event
KILL_GRACE_S = 0.5  # SIGTERM, then SIGKILL after this
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


@dataclass(frozen=True)
class RepairResult:
    """What ``repair_rrd`` did. ``ok``: the file was replaced by its repaired copy; else ``why`` says
    why not and the file is as it was. ``peak_rss_bytes``: the peak resident memory of Rerun's
    process (the repair's work), sampled every ``POLL_S``; ``None`` if it did not run. ``bad_file``:
    nothing could be read from the file — trying again will not help (a stop, a full disk or a
    missing CLI are not that)."""

    path: Path
    ok: bool
    why: str
    bytes_in: int
    bytes_out: int
    seconds: float
    peak_rss_bytes: int | None = None
    bad_file: bool = False


def has_footer(path: str | Path) -> bool:
    """Whether the file ends with an RRD footer (a cleanly closed recording). Reads 12 bytes."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            if fh.tell() < 12:
                return False
            fh.seek(-12, os.SEEK_END)
            return fh.read(8) == FOOTER_MAGIC
    except OSError:
        return False


def temp_path(path: str | Path) -> Path:
    p = Path(path)
    return p.with_name(p.name + TEMP_SUFFIX)


def remove_stale_temp_files(directory: str | Path) -> list[Path]:
    """Delete the temporary files of repairs that did not finish (a daemon killed mid-repair)."""
    gone = []
    for p in Path(directory).glob(f"*.rrd{TEMP_SUFFIX}"):
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
            gone.append(p)
    return gone


def rerun_cli() -> Path:
    """The ``rerun`` binary: ``$RERUN_CLI_PATH`` if set, else the one in the rerun-sdk wheel (called
    directly, not through its Python wrapper, so that stopping it stops the repair)."""
    if os.environ.get("RERUN_CLI_PATH"):
        return Path(os.environ["RERUN_CLI_PATH"])
    import rerun_cli as _cli

    return Path(_cli.__file__).with_name("rerun")


def _tail(fh, limit: int = 2000) -> str:
    fh.seek(0, os.SEEK_END)
    fh.seek(max(0, fh.tell() - limit))
    text = _ANSI.sub("", fh.read().decode("utf-8", "replace"))
    return " | ".join(ln.strip() for ln in text.splitlines() if ln.strip())[-limit:]


def _recording_in(path: Path) -> str | None:
    """The recording id Rerun's reader finds in a footed file, or None."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            recs = RrdReader(path).recordings()
        except Exception:  # noqa: BLE001 - Rerun raises RuntimeError/ValueError for unreadable files
            return None
    return recs[0].recording_id if recs else None


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def repair_rrd(path: str | Path, *, stop: threading.Event | None = None,
               min_free_after_bytes: int = DEFAULT_MIN_FREE_BYTES) -> RepairResult:
    """Give ``path`` its footer by rewriting it through Rerun's CLI in a child process (bounded
    memory; see the module docstring); replace it atomically. Setting ``stop`` ends the child within
    ~``POLL_S + KILL_GRACE_S`` and leaves the original untouched. The repair needs the file's size
    in free space plus ``min_free_after_bytes`` (so that it cannot eat the room recording needs).
    Never raises for a bad file: the result says what happened."""
    path = Path(path)
    t0 = time.perf_counter()
    tmp = temp_path(path)

    def result(ok: bool, why: str = "", bytes_in: int = 0, bytes_out: int = 0, rss: int | None = None,
               bad_file: bool = False) -> RepairResult:
        return RepairResult(path, ok, why, bytes_in, bytes_out, time.perf_counter() - t0, rss, bad_file)

    try:
        st = path.stat()
    except OSError as exc:
        return result(False, f"{path}: cannot be read ({exc.strerror})")
    need = st.st_size + min_free_after_bytes
    free = disk_free_bytes(path.parent)
    if free < need:
        return result(False, f"{path}: repair needs {need / 1e6:.0f} MB free (the file's {st.st_size / 1e6:.0f} MB "
                             f"+ {min_free_after_bytes / 1e6:.0f} MB), {free / 1e6:.0f} MB free; left as it was",
                      st.st_size)
    exe = rerun_cli()
    if not exe.exists():
        return result(False, f"{path}: Rerun's CLI not found at {exe}; left as it was", st.st_size)
    env = {**os.environ, "RERUN_ANALYTICS": "0", "RUST_LOG": "warn", "NO_COLOR": "1"}
    stop = stop or threading.Event()
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    with tempfile.TemporaryFile() as err:
        try:
            # SIGKILL if this process dies (a daemon killed mid-repair): the file stays as it was, and the
            # temporary copy is removed at the next repair (remove_stale_temp_files)
            proc = subprocess.Popen([str(exe), "rrd", "filter", "--continue-on-error", "-o", str(tmp), str(path)],
                                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err, env=env,
                                    preexec_fn=die_with_parent())
        except OSError as exc:
            return result(False, f"{path}: cannot run {exe} ({exc.strerror}); left as it was", st.st_size)
        status, rss = _wait(proc, stop)
        try:
            if status is None:
                return result(False, f"{path}: repair stopped before its end; left as it was", st.st_size, 0, rss)
            if status != 0:
                return result(False, f"{path}: rerun rrd filter exited {status}: {_tail(err)}; left as it was",
                              st.st_size, 0, rss)
            if not has_footer(tmp) or _recording_in(tmp) is None:
                return result(False, f"{path}: no complete recording message could be read "
                                     f"({st.st_size} bytes); left as it was", st.st_size, 0, rss, bad_file=True)
            out = tmp.stat().st_size
            os.chmod(tmp, st.st_mode & 0o7777)
            os.utime(tmp, ns=(st.st_atime_ns, st.st_mtime_ns))  # the recording's time, not the repair's
            _fsync(tmp)
            if stop.is_set():
                return result(False, f"{path}: repair stopped before its end; left as it was", st.st_size, 0, rss)
            os.replace(tmp, path)
            _fsync(path.parent)
            return result(True, "", st.st_size, out, rss)
        except OSError as exc:
            why = "disk full" if exc.errno in (errno.ENOSPC, errno.EDQUOT) else exc.strerror
            return result(False, f"{path}: repair failed ({why}); left as it was", st.st_size, 0, rss)
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()


def _vm_hwm_bytes(pid: int) -> int | None:
    """The process's own peak RSS so far (Linux ``VmHWM``). Not ``ru_maxrss``: that also counts the
    parent's memory at the fork, so it would report the daemon's size, not the repair's."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _wait(proc: subprocess.Popen, stop: threading.Event) -> tuple[int | None, int | None]:
    """Wait for the child, polling ``stop`` and its peak RSS every ``POLL_S``: (exit code, or None if
    stopped; its peak RSS in bytes as last sampled)."""
    deadline = None
    rss = None
    while True:
        hwm = _vm_hwm_bytes(proc.pid)
        rss = max(rss or 0, hwm) if hwm is not None else rss
        code = proc.poll()
        if code is not None:
            return (None if deadline is not None else code), rss
        if deadline is None and stop.is_set():
            proc.terminate()
            deadline = time.monotonic() + KILL_GRACE_S
        elif deadline is not None and time.monotonic() > deadline:
            proc.kill()
        if deadline is None:
            stop.wait(POLL_S)
        else:
            time.sleep(0.01)
