"""piezoctl export RUN_ID --format parquet|csv|hdf5|npz --out FILE [--runs-dir DIR].

A run's recording as a file for analysis (piezod.runs, docs/analysis.md): one row per tick, the
run's properties with it (parquet: the schema metadata; csv: ``FILE.json`` beside it; hdf5: the
group's attributes; npz: a ``properties`` array). Prints one line saying what was written (or a
JSON document with ``--json``). A bad run id, a run without a recording, an output path that cannot
be written, a missing optional library (h5py for hdf5: ``pip install 'piezod[analysis]'``): a
message naming the problem, exit 2."""

from __future__ import annotations

import argparse
import json
import sys

from piezod.cli import EXIT_BAD_INPUT, EXIT_OK

FORMATS = ("parquet", "csv", "hdf5", "npz")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_id", help="the run (piezoctl runs lists them)")
    p.add_argument("--format", choices=FORMATS, required=True)
    p.add_argument("--out", required=True, metavar="FILE")
    p.add_argument("--runs-dir", metavar="DIR", help="read the run index here instead of asking the daemon")


def run(args, client) -> int:
    """client: a piezod.client.Client to ask for the run index, or None with --runs-dir."""
    from piezod import runs

    try:
        index = client.runs() if client is not None and not args.runs_dir else None
        doc = runs.export(args.run_id, args.format, args.out, runs_dir=args.runs_dir, index=index)
    except runs.RunsError as exc:
        print(f"piezoctl export: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if getattr(args, "json", False):
        print(json.dumps(doc))
    else:
        extra = f" (and its properties in {doc['sidecar']})" if doc.get("sidecar") else ""
        flag = f"; incomplete: {doc['incomplete_why']}" if doc["incomplete"] else ""
        print(f"wrote {doc['file']}{extra}: run {doc['run_id']}, {doc['rows']} rows, {len(doc['columns'])} columns "
              f"({doc['format']}){flag}")
    return EXIT_OK
