"""piezoctl: the command-line client of a running piezod. Not in this release: it needs the
daemon and its Zenoh API (see README.md, "Status")."""

from __future__ import annotations

import argparse
import sys

from piezod import __version__
from piezod.cli import EXIT_FAILED


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="piezoctl", description=__doc__)
    parser.add_argument("--version", action="version", version=f"piezoctl {__version__}")
    parser.parse_args(argv)
    print("piezoctl: there is no daemon to talk to yet; see README.md, Status.", file=sys.stderr)
    return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
