"""piezod: the per-axis daemon. Not in this release: the fixed-rate loop, Zenoh API and Rerun
recording land with their issues (see README.md, "Status")."""

from __future__ import annotations

import argparse
import sys

from piezod import __version__
from piezod.cli import EXIT_FAILED


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="piezod", description=__doc__)
    parser.add_argument("--version", action="version", version=f"piezod {__version__}")
    parser.add_argument("--config", help="daemon configuration file (YAML)")
    parser.parse_args(argv)
    print("piezod: the daemon is not built yet; this release ships the model core and "
          "`piezocal check`.", file=sys.stderr)
    return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
