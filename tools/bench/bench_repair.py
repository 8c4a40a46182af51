"""The repair of a recording a killed daemon left without its footer: time and peak memory.

1. Records ~2 GB the way the daemon does (RunRecorder: the logger's entities, 5 000-sample
   ``send_columns`` batches, a flush per batch) in a child process, which is SIGKILLed after its
   last flush: the file has no footer.
2. Repairs it with ``repair_rrd`` (Rerun's CLI streaming it in a child process), in a fresh
   process each time, on a fresh copy: wall time and peak RSS of Rerun's process (``VmHWM``,
   sampled by repair_rrd) and of the calling Python process.
3. The baseline, measured in the same run on a ~200 MB file: the old recovery,
   ``RrdReader(path).stream().collect().write_rrd(...)`` (the whole recording in memory), and the
   new repair on the same file; and the RSS of an idle Python process with Rerun imported, which
   both callers include.

Medians of ``--repeat`` (3) runs, the page cache synced before each; the files are deleted at the
end. The repair's time includes the ``fsync`` of its output.

    .venv/bin/python tools/bench/bench_repair.py [--gb 2] [--baseline-mb 200] [--repeat 3] [--dir DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

# the children die with this process (SIGKILL). Only this small module of piezod is imported here:
# a child's ru_maxrss starts at this process's size (the kernel keeps the peak across fork and exec)
from piezod.runtime.rt import die_with_parent

BYTES_PER_SAMPLE = 211  # the logger's layout on disk (README "Run recordings")
BATCH = 5_000  # samples per send_columns call: the logger's pass at 10 kHz

MEASURE = """
import json, resource, sys, time
path, method = sys.argv[1], sys.argv[2]
t0 = time.perf_counter()
if method == "idle":  # what a Python process with Rerun's reader imported holds, doing nothing
    from rerun.chunk import RrdReader
    ok, why, child = True, "", None
elif method == "repair":
    from piezod.runlog.repair import repair_rrd
    r = repair_rrd(path)
    ok, why, child = r.ok, r.why, r.peak_rss_bytes
else:  # the recovery piezod had before: Rerun's reader, the whole store collected, written back
    import warnings
    from pathlib import Path
    from rerun.chunk import RrdReader
    warnings.simplefilter("ignore")
    tmp = path + ".recovering.rrd"
    reader = RrdReader(path)
    store = reader.recordings()[0]
    reader.stream().collect().write_rrd(tmp, application_id=store.application_id, recording_id=store.recording_id)
    Path(tmp).replace(path)
    ok, why, child = True, "", None
print(json.dumps({"ok": ok, "why": why, "s": time.perf_counter() - t0, "child_hwm": child,
                  "self": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}))
"""


def record_child(path: str, n: int) -> None:
    """The child: record n samples, flushing each batch, report, then wait to be killed."""
    from piezod.runlog.recorder import RunRecorder

    rng = np.random.default_rng(0)
    base = {k: rng.standard_normal(BATCH) for k in ("position_nm", "setpoint_nm", "voltage_v", "z", "lateness_us",
                                                     "compute_us")}
    base["position_nm"][::997] = np.nan  # missing readings, as a sensor gives them
    base["error_nm"] = base["position_nm"] - base["setpoint_nm"]
    rec = RunRecorder(path, "bench-repair", "x", {"profile": "lab-plate"}, 0.0, min_free_bytes=0)
    rec.event(0.0, "run bench-repair started")
    for a in range(0, n, BATCH):
        rec.write(dict(base, t_s=(a + np.arange(BATCH)) * 1e-4))
        rec.flush()
    print(f"done {rec.ticks} {rec.bytes_flushed}", flush=True)
    sys.stdin.read()


def make_incomplete(path: Path, nbytes: float) -> tuple[int, float]:
    """Record ~nbytes in a child and SIGKILL it after its last flush: (ticks, seconds)."""
    n = int(nbytes / BYTES_PER_SAMPLE) // BATCH * BATCH
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, __file__, "--record", str(path), str(n)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, preexec_fn=die_with_parent())
    try:
        line = proc.stdout.readline()
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    if not line.startswith("done"):
        raise SystemExit(f"bench_repair: the recording child failed before its last flush ({path})")
    return int(line.split()[1]), time.perf_counter() - t0


def measure(src: Path, work: Path, method: str) -> dict:
    shutil.copyfile(src, work)  # every run repairs the same footerless file (the copy is not timed)
    os.sync()  # on disk, as a crash long ago leaves it: the copy's write-back does not compete with the repair
    out = subprocess.run([sys.executable, "-c", MEASURE, str(work), method], capture_output=True, text=True,
                         preexec_fn=die_with_parent())
    if out.returncode != 0:
        raise SystemExit(f"bench_repair: {method} of {work} failed:\n{out.stderr}")
    m = json.loads(out.stdout)
    if not m["ok"]:
        raise SystemExit(f"bench_repair: {method} of {work} failed: {m['why']}")
    return m


def rows(path: Path) -> int:
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        stream = RrdReader(path).stream().filter(content="/x/position/setpoint", is_static=False)
        return sum(ch.num_rows for ch in stream)


def mb(x: float | None) -> str:
    return "-" if x is None else f"{x / 1e6:,.0f} MB"


def report(name: str, size: int, runs: list[dict]) -> None:
    s = statistics.median(r["s"] for r in runs)
    child = [r["child_hwm"] for r in runs if r["child_hwm"]]
    own = statistics.median(r["self"] for r in runs)
    print(f"  {name:<31} {size / 1e9:5.2f} GB {s:6.1f} s {size / 1e6 / s:5.0f} MB/s   "
          f"Rerun's process {mb(statistics.median(child)) if child else '-':>7}   Python process {mb(own):>8}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gb", type=float, default=2.0, help="size of the large recording [GB, 1e9 bytes]")
    ap.add_argument("--baseline-mb", type=float, default=200.0, help="size of the baseline's recording [MB]")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--dir", default=None, help="where the files go (needs ~3.5x --gb free)")
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-repair-", dir=args.dir))
    try:
        big, small, work = root / "big.rrd", root / "small.rrd", root / "work.rrd"
        ticks_big, t_big = make_incomplete(big, args.gb * 1e9)
        ticks_small, _ = make_incomplete(small, args.baseline_mb * 1e6)
        size_big, size_small = big.stat().st_size, small.stat().st_size
        print(f"bench_repair: footerless recordings from a SIGKILLed recorder ({BATCH}-sample batches, the logger's "
              f"layout): {size_big / 1e9:.2f} GB ({ticks_big:,} ticks, written in {t_big:.0f} s) and "
              f"{size_small / 1e6:.0f} MB; median of {args.repeat}, each in a fresh process on a fresh copy")
        new_big = [measure(big, work, "repair") for _ in range(args.repeat)]
        assert rows(work) == ticks_big, "the repaired file lost ticks"
        new_small = [measure(small, work, "repair") for _ in range(args.repeat)]
        old_small = [measure(small, work, "collect") for _ in range(args.repeat)]
        assert rows(work) == ticks_small, "the baseline's file lost ticks"
        idle = statistics.median(measure(small, work, "idle")["self"] for _ in range(args.repeat))
        print(f"  {'':<31} {'file':>8} {'time':>8} {'rate':>10}   peak RSS (an idle Python process with "
              f"rerun imported: {mb(idle)})")
        report("repair_rrd (rerun rrd filter)", size_big, new_big)
        report("repair_rrd (rerun rrd filter)", size_small, new_small)
        report("baseline: stream().collect()", size_small, old_small)
        ratio = (statistics.median(r["self"] for r in old_small) - idle) / size_small
        peak_new = max(max(r["child_hwm"] or 0, r["self"]) for r in new_big)
        print(f"  baseline: {ratio:.1f} bytes of RSS above the idle process per byte of file, "
              f"~{(idle + ratio * size_big) / 1e9:.1f} GB for the {size_big / 1e9:.1f} GB file; repair_rrd's peak "
              f"(either process) {mb(peak_new)}: goal < 300 MB whatever the size "
              f"{'met' if peak_new < 300e6 else 'NOT met'}")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--record":
        record_child(sys.argv[2], int(sys.argv[3]))
    else:
        main()
