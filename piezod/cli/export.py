"""piezoctl export RUN_ID --format parquet|csv|hdf5|npz --out FILE [--runs-dir DIR].

(skeleton: filled in by piezod.runs; see docs/analysis.md)"""

from __future__ import annotations

import argparse

from piezod.cli import EXIT_BAD_INPUT

FORMATS = ("parquet", "csv", "hdf5", "npz")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_id", help="the run (piezoctl runs lists them)")
    p.add_argument("--format", choices=FORMATS, required=True)
    p.add_argument("--out", required=True, metavar="FILE")
    p.add_argument("--runs-dir", metavar="DIR", help="read the run index here instead of asking the daemon")


def run(args, client) -> int:
    """client: a piezod.client.Client to ask for the run index, or None with --runs-dir."""
    raise NotImplementedError
    return EXIT_BAD_INPUT
