"""piezocal: the calibration tool. Subcommands: check (this release); sweep, collect, identify
and simulate arrive with the driver and identification issues."""

from __future__ import annotations

import argparse
import json
import math
import sys

from piezod import __version__
from piezod.cli import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK
from piezod.errors import ProfileError
from piezod.model.check import ProfileCheck, check_profile
from piezod.model.profile import load_profile


def _fmt(v: float | None, unit: str = "") -> str:
    if v is None:
        return "-"
    return f"{v:.6g}{(' ' + unit) if unit else ''}"


def _print_check(c: ProfileCheck) -> None:
    s, p = c.stability, c.profile
    lo, hi = p.voltage_range_v
    print(f"{p.path} ({p.name})")
    print(f"  class       {s.bw_class or 'none'}")
    print(f"  z0, z1      {_fmt(s.z0)}, {_fmt(s.z1)}")
    print(f"  Omega       {s.omega_text}")
    print(f"  bound |z|   {_fmt(s.bound)}   from z(0) = {s.z_init:g}")
    if c.loop is not None:
        lp = c.loop
        y_lo, y_hi = lp.reach_nm
        print(f"  hysteresis  {100 * lp.ratio:.3g} % (loop width {lp.width_nm:.6g} nm over a "
              f"{lp.range_nm:.6g} nm range)")
        print(f"  reach       {y_lo:.6g} .. {y_hi:.6g} nm over {lo:g} .. {hi:g} V")
    else:
        print(f"  hysteresis  - (z escapes at x = {_fmt(c.escape_voltage_v, 'V')})")
    print(f"  verdict     {c.verdict}")


def _json_safe(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return "inf" if obj > 0 else "-inf"
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    return obj


def cmd_check(args: argparse.Namespace) -> int:
    checks: list[ProfileCheck] = []
    errors: list[str] = []
    for name in args.profiles:
        try:
            checks.append(check_profile(load_profile(name)))
        except ProfileError as exc:
            errors.append(str(exc))
    if args.json:
        doc = {
            "profiles": [c.as_dict() for c in checks],
            "errors": errors,
            "all_stable": not errors and all(c.ok for c in checks),
        }
        print(json.dumps(_json_safe(doc), indent=2))
    else:
        for i, c in enumerate(checks):
            if i:
                print()
            _print_check(c)
    for e in errors:
        print(f"piezocal check: error: {e}", file=sys.stderr)
    if errors:
        return EXIT_BAD_INPUT
    return EXIT_OK if all(c.ok for c in checks) else EXIT_FAILED


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="piezocal", description=__doc__)
    parser.add_argument("--version", action="version", version=f"piezocal {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    check = sub.add_parser(
        "check",
        help="classify profiles (seed Table 2), their bound, hysteresis ratio and reach",
        description="Exit 0 when every profile is BIBO stable from its z(0) (0 unless the profile "
        "sets z_init), 1 when one is not, 2 on bad input.",
    )
    check.add_argument("profiles", nargs="+", metavar="PROFILE",
                       help="a profile file, or the name of a shipped one (lab-plate)")
    check.add_argument("--json", action="store_true", help="print one JSON document")
    check.set_defaults(func=cmd_check)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
