"""make faults: hostile input files, refused — the worst case of each kind, measured.

Every file of tests/faults/hostile.py's catalogue (devices, FIFOs, directories, symlinks to them,
sparse 2 GiB files, long lines, alias bombs, deep nesting, binary garbage, numbers at and beyond
float range; docs/safety.md#bounded-inputs) is refused twice:

1. in process, by the kind's reader (``load_config``, ``load_profile``, ``load_trajectory`` and
   ``validate``, ``read_csv``): the refusal's CPU (getrusage, the median of --repeats) and what it
   allocates (tracemalloc's peak);
2. by the CLI that reads it, a real process each (``piezod --config``, ``piezocal check``, a
   config's ``profile:`` for --daemon-profiles of them, ``piezoctl run``, ``piezocal simulate
   --trajectory`` for the trajectory numbers, ``piezocal identify --data``): its exit code, its CPU
   and peak RSS from wait4 (through a small launcher: a forked child would start with this
   process's peak RSS), against the same CLI refusing a missing file (its start-up).

Printed: per kind, the worst of each figure and the file it was; every exit that was not 2 (or
was more than one line) is listed. Nothing is asserted (tests/faults/test_hostile_files.py does).
"""

from __future__ import annotations

import argparse
import importlib.util
import shutil
import statistics
import sys
import tempfile
import time
import tracemalloc
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _hostile():
    """tests/faults/hostile.py, loaded by path."""
    name = "piezod_faults_hostile"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "tests" / "faults" / "hostile.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


H = _hostile()
DAEMON_PROFILES = ("profile-dev_zero", "profile-fifo", "profile-alias_bomb", "profile-huge_sparse_2GiB",
                   "profile-voltage_range_1e308", "profile-binary_garbage")


def in_process(specs, files, repeats: int) -> dict[str, dict]:
    out = {}
    for s in specs:
        read, error = H.reader(s.kind)
        cpus, message = [], None
        for _ in range(repeats):
            c0 = H.cpu_s()
            try:
                read(files[s.id])
            except error as exc:
                message = str(exc)
            cpus.append(H.cpu_s() - c0)
        tracemalloc.start()
        try:
            read(files[s.id])
        except error:
            pass
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        out[s.id] = {"cpu_s": statistics.median(cpus), "traced_mb": peak, "refused": message is not None,
                     "message": message}
    return out


def via_of(spec) -> str:
    return "simulate" if spec.kind == "trajectory" and spec.name.startswith("amplitude_") else ""


def processes(specs, files, d: Path, workers: int) -> tuple[dict, dict]:
    """(per spec id and route: the Exit; per route: the missing-file baseline's Exit)."""
    jobs = [(s.id, via_of(s), H.command(s.kind, files[s.id], d, via_of(s))) for s in specs]
    jobs += [(i, "daemon", H.command("profile", files[i], d, "daemon")) for i in DAEMON_PROFILES if i in files]
    routes = {(s.kind, via_of(s)) for s in specs} | ({("profile", "daemon")} if any(
        i in files for i in DAEMON_PROFILES) else set())
    base_jobs = [(f"{k}/{v or 'cli'}", v, H.command(k, d / f"missing-{k}{H.EXT[k]}", d, v)) for k, v in sorted(routes)]
    with ThreadPoolExecutor(workers) as pool:
        results = list(pool.map(lambda j: H.run_measured(j[2]), jobs + base_jobs))
    exits = {(j[0], j[1]): r for j, r in zip(jobs, results[:len(jobs)], strict=True)}
    bases = {j[0]: r for j, r in zip(base_jobs, results[len(jobs):], strict=True)}
    return exits, bases


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="in-process refusals per file (the median is kept)")
    ap.add_argument("--workers", type=int, default=2, help="CLI processes at a time (default 2)")
    ap.add_argument("--no-processes", action="store_true", help="in process only")
    args = ap.parse_args()
    t0 = time.monotonic()
    d = Path(tempfile.mkdtemp(prefix="pzd-bench-hostile-"))
    try:
        files = H.make_all(d / "files")
        specs = H.SPECS
        inproc = in_process(specs, files, args.repeats)
        exits, bases = ({}, {}) if args.no_processes else processes(specs, files, d, args.workers)
    finally:
        shutil.rmtree(d, ignore_errors=True)
    rows = [("kind", "files", "worst refusal CPU in process", "most allocated (tracemalloc)",
             "worst CLI CPU (missing file)", "worst CLI peak RSS")]
    problems = [f"{i}: not refused in process" for i, r in inproc.items() if not r["refused"]]
    for kind in H.KINDS:
        ks = [s for s in specs if s.kind == kind]
        cpu = max(ks, key=lambda s: inproc[s.id]["cpu_s"])
        mem = max(ks, key=lambda s: inproc[s.id]["traced_mb"])
        row = [kind, str(len(ks)), f"{1e3 * inproc[cpu.id]['cpu_s']:.1f} ms  {cpu.name}",
               f"{inproc[mem.id]['traced_mb']:.1f} MB  {mem.name}"]
        mine = {k: r for k, r in exits.items() if k[0] in {s.id for s in ks}}
        if mine:
            (cid, cvia), cr = max(mine.items(), key=lambda kv: kv[1].cpu_s)
            (mid, mvia), mr = max(mine.items(), key=lambda kv: kv[1].peak_rss_mb)
            base = bases[f"{kind}/{cvia or 'cli'}"]
            row += [f"{cr.cpu_s:.2f} s ({base.cpu_s:.2f} s)  {cid.split('-', 1)[1]}{' via ' + cvia if cvia else ''}",
                    f"{mr.peak_rss_mb:.0f} MB  {mid.split('-', 1)[1]}{' via ' + mvia if mvia else ''}"]
        else:
            row += ["-", "-"]
        rows.append(tuple(row))
    for (sid, via), r in exits.items():
        if r.code != 2 or len(r.stderr.strip().splitlines()) != 1:
            problems.append(f"{sid}{' via ' + via if via else ''}: exit {r.code}, stderr {r.stderr.strip()[-300:]!r}")
    width = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    print(f"bench_hostile: {len(specs)} hostile files of {len(H.KINDS)} kinds, {args.repeats} in-process refusals "
          f"each, {len(exits)} CLI processes ({args.workers} at a time); {time.monotonic() - t0:.0f} s")
    for r in rows:
        print("  " + "  ".join(c.ljust(w) for c, w in zip(r, width, strict=True)).rstrip())
    print("  (CLI CPU and RSS from wait4 of that process, start-up included; in brackets the same CLI refusing a "
          "missing file)")
    for p in problems:
        print(f"  PROBLEM {p}")
    if not problems:
        print(f"  every file refused; every CLI exited 2 with one line ({len(exits)} of {len(exits)})")


if __name__ == "__main__":
    main()
