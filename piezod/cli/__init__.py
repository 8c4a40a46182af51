"""Entry points: thin layers that parse, call the core, and print. Exit codes: 0 ok, 1 the
check or verdict failed, 2 bad input.

Importing this package (every CLI does, before numpy) sets two thread defaults for the process and
the processes it starts (the daemon's loop and calibration worker), unless the environment sets
them (docs/identify.md#threads): ``OPENBLAS_NUM_THREADS=1`` — the matrices are small, and a second
BLAS thread only spins for the core the loop or another process holds — and
``OMP_WAIT_POLICY=PASSIVE``, so that numba's parallel kernels (OpenMP threads) sleep between calls
instead of spinning. Together: an identification beside the test suite 69 → 13 s, quiet 13.0 →
10.2 s (the docs' table)."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2

RANGE_FLAGS = ("--range",)


def join_ranges(argv: list[str]) -> list[str]:
    """``--range -10:10`` as ``--range=-10:10``: argparse takes a value that starts with a dash for
    an option of its own ("expected one argument"), and a voltage range usually does."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a in RANGE_FLAGS and i + 1 < len(argv) and argv[i + 1].startswith("-") and ":" in argv[i + 1]:
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out
