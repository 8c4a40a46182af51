"""A child process that records a run the way the daemon's logger does (RunRecorder, 5 000-sample
batches, a flush per batch), for tests and tools/bench/bench_repair.py.

    python record_child.py PATH N_SAMPLES [SEED] [BATCH]

After each flush it prints ``flushed <ticks> <bytes>``; when N_SAMPLES are recorded and flushed it
prints ``done <ticks> <bytes>`` and waits on stdin without closing the recording, so that its
parent can SIGKILL it after a flush (the state a killed daemon leaves). With ``--close`` it closes
the recording (footer written) and exits instead.
"""

from __future__ import annotations

import os
import sys

import numpy as np

from piezod.runlog.recorder import RunRecorder

COLUMNS = ("position_nm", "setpoint_nm", "voltage_v", "z", "lateness_us", "compute_us")


def main(argv: list[str]) -> int:
    close = "--close" in argv
    args = [a for a in argv if a != "--close"]
    path, n = args[0], int(float(args[1]))
    seed = int(args[2]) if len(args) > 2 else 0
    batch = int(args[3]) if len(args) > 3 else 5_000
    rng = np.random.default_rng(seed)
    base = {k: rng.standard_normal(batch) for k in COLUMNS}
    base["position_nm"][::997] = np.nan  # missing readings, as a sensor gives them
    base["error_nm"] = base["position_nm"] - base["setpoint_nm"]
    run_id = os.path.basename(path).removesuffix(".rrd")
    rec = RunRecorder(path, run_id, "x", {"profile": "lab-plate", "trajectory": {"kind": "sine"}}, 0.0,
                      min_free_bytes=0)
    rec.event(0.0, f"run {run_id} started")
    done = 0
    while done < n:
        m = min(batch, n - done)
        cols = {k: v[:m] for k, v in base.items()}
        cols["t_s"] = (done + np.arange(m)) * 1e-4
        rec.write(cols)
        rec.flush()
        done += m
        print(f"flushed {rec.ticks} {rec.bytes_flushed}", flush=True)
    if close:
        rec.close()
        print(f"closed {rec.ticks} {os.path.getsize(path)}", flush=True)
        return 0
    print(f"done {rec.ticks} {rec.bytes_flushed}", flush=True)
    sys.stdin.read()  # until the parent kills us
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
