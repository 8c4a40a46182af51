"""make bench: reading a run's recording back (piezod.runs.load) and exporting it, for a 60 s run at
10 kHz (600 000 ticks).

1. Records the run the way the daemon does — piezod.runlog.recorder.RunRecorder, the logger's
   5 000-tick ``send_columns`` batches, a flush per batch — with synthetic, seeded signals (a 10 Hz
   trapezoid-like sine, noise, 1 % of the readings missing), in a temporary directory.
2. Times ``load`` (Rerun's reader through piezod.runlog.read.read_run, then one row per tick) and
   ``export`` to each format from the loaded table, and reading each file back with its own library
   (pyarrow.parquet, pyarrow.csv, h5py, numpy.load). Median of ``--repeat`` (3) runs each; µs per
   tick and seconds; the file sizes. The files are deleted at the end.

    .venv/bin/python tools/bench/bench_export.py [--seconds 60] [--repeat 3] [--dir DIR]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from piezod import runs
from piezod.runlog.recorder import RunRecorder

RATE_HZ = 10_000
BATCH = 5_000  # the run logger's pass at 10 kHz (every 0.5 s)
T0_S = 1000.0


def record(path: Path, n: int, seed: int = 0) -> float:
    rng = np.random.default_rng(seed)
    rec = RunRecorder(path, path.stem, "x", {"controller": {"controller": "fl"}, "rate_hz": RATE_HZ, "axes": ["x"],
                                             "trajectory": {"kind": "sine", "frequency_hz": 10.0}}, T0_S)
    t0 = time.perf_counter()
    for i in range(0, n, BATCH):
        k = min(BATCH, n - i)
        t = T0_S + (i + np.arange(k)) / RATE_HZ
        sp = 100.0 * np.sin(2 * np.pi * 10.0 * (t - T0_S))
        pos = sp + rng.normal(0.0, 0.33, k)
        pos[rng.random(k) < 0.01] = np.nan
        rec.write({"t_s": t, "setpoint_nm": sp, "position_nm": pos, "error_nm": pos - sp, "voltage_v": sp / 15.0,
                   "z": np.tanh(sp / 60.0), "lateness_us": rng.exponential(4.0, k).astype(np.float32),
                   "compute_us": rng.normal(8.0, 0.6, k).astype(np.float32)})
        rec.flush()
    rec.close()
    return time.perf_counter() - t0


def median_s(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def read_back(fmt: str, out: Path):
    if fmt == "parquet":
        import pyarrow.parquet as pq

        return pq.read_table(out)
    if fmt == "csv":
        import pyarrow.csv as pacsv

        return pacsv.read_csv(out)
    if fmt == "hdf5":
        import h5py

        with h5py.File(out, "r") as h5:
            return {k: v[()] for k, v in h5["run"].items()}
    with np.load(out) as z:
        return {k: z[k] for k in z.files}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=60.0, help="the run's length [s] at 10 kHz (default 60)")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--dir", type=Path, help="where the files go (default: a temporary directory)")
    p.add_argument("--json", action="store_true", help="also print the figures as one JSON line")
    args = p.parse_args(argv)
    n = int(round(args.seconds * RATE_HZ))
    with tempfile.TemporaryDirectory(prefix="bench-export-", dir=args.dir) as tmp:
        d = Path(tmp)
        rrd = d / "x-20250101T000000-0001.rrd"
        rec_s = record(rrd, n)
        rrd_bytes = rrd.stat().st_size
        print(f"bench_export: a {args.seconds:g} s run at {RATE_HZ} Hz ({n} ticks) recorded with RunRecorder in "
              f"{rec_s:.1f} s, {rrd_bytes / 1e6:.1f} MB .rrd; median of {args.repeat}")
        table = runs.load(rrd)  # once untimed: imports, the page cache
        assert table.num_rows == n, table.num_rows
        load_s = median_s(lambda: runs.load(rrd), args.repeat)
        figures = {"ticks": n, "rrd_mb": rrd_bytes / 1e6, "load_s": load_s, "formats": {}}
        print(f"  {'load':<10}{load_s:8.2f} s {load_s / n * 1e6:8.2f} us/tick   (table in memory: "
              f"{table.nbytes / 1e6:.1f} MB, {table.num_columns} columns)")
        print(f"  {'export':<10}{'write':>10}{'':>14}{'read back':>12}{'':>14}{'size':>10}")
        for fmt in runs.FORMATS:
            out = d / f"run.{fmt}"
            write_s = median_s(lambda fmt=fmt, out=out: runs.export(table, fmt, out), args.repeat)
            read_s = median_s(lambda fmt=fmt, out=out: read_back(fmt, out), args.repeat)
            size = out.stat().st_size + (Path(str(out) + ".json").stat().st_size if fmt == "csv" else 0)
            figures["formats"][fmt] = {"write_s": write_s, "read_s": read_s, "mb": size / 1e6}
            print(f"  {fmt:<10}{write_s:8.2f} s {write_s / n * 1e6:8.2f} us/tick {read_s:8.2f} s "
                  f"{read_s / n * 1e6:8.2f} us/tick {size / 1e6:8.1f} MB")
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3
        figures["peak_rss_mb"] = peak_mb
        print(f"  peak RSS of this process: {peak_mb:.0f} MB (load's: Rerun's reader holds the whole recording)")
        if args.json:
            print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
