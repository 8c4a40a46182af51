"""piezod-ioc: an EPICS IOC serving piezod axes as process variables (docs/epics.md).

    piezod-ioc --connect tcp/127.0.0.1:7447 --prefix 'PIEZO:{axis}:'
    piezod-ioc --zenoh-config ~/.config/piezod/operator.json5 --axis x --axis z=LAB:PZ3:

Thin: parse, set the network defaults (loopback unless the environment says otherwise), build
the records, iocInit, serve until SIGTERM or SIGINT."""

from __future__ import annotations

import argparse
import ctypes
import logging
import os
import re
import signal
import sys
import threading
from collections.abc import Sequence
from typing import NoReturn

from piezod.epics import net

DEFAULT_PREFIX = "PIEZO:{axis}:"
PV_PREFIX = re.compile(r"^[A-Za-z0-9_:.\-{}]{1,48}$")


EXIT_USAGE = 2  # a bad flag, axis, prefix or file: piezod's CLIs' exit code for bad input


def _refuse(text: str) -> NoReturn:
    """A bad invocation: one line on stderr, exit 2 (as piezoctl and piezocal)."""
    print(f"piezod-ioc: {text}", file=sys.stderr)
    raise SystemExit(EXIT_USAGE)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="piezod-ioc", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="a daemon's (or router's) Zenoh endpoint; repeat for several (default tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="a Zenoh client config (router, TLS, user: docs/deployment.md)")
    p.add_argument("--axis", action="append", metavar="NAME[=PREFIX]",
                   help="an axis to serve, optionally with its own PV prefix; repeat for several "
                        "(default: every axis whose daemon is up)")
    p.add_argument("--prefix", default=DEFAULT_PREFIX,
                   help="PV prefix; {axis} is the axis's name (default %(default)s)")
    p.add_argument("--rbv-rate-hz", type=float, default=10.0, help="RBV, VOLT, STATE updates per second (10)")
    p.add_argument("--tolerance-nm", type=float, default=1.0, help="RDBD's start: DMOV's tolerance [nm] (1)")
    p.add_argument("--velocity-nm-per-s", type=float, default=2000.0, help="VELO's start: move speed [nm/s] (2000)")
    p.add_argument("--settle-s", type=float, default=0.5,
                   help="after a move's run, how long RBV may take to come within RDBD [s] (0.5)")
    p.add_argument("--comm-timeout-s", type=float, default=1.0,
                   help="no telemetry for this long: every PV INVALID/COMM [s] (1)")
    p.add_argument("--timeout-s", type=float, default=2.0, help="a request to the daemon waits this long [s] (2)")
    p.add_argument("--trajectory-dir", metavar="DIR", help="RUN also takes the names of the trajectory files here")
    p.add_argument("--access-security", metavar="FILE.acf",
                   help="an EPICS access security file: who may put (docs/epics.md#access-security)")
    p.add_argument("--no-pva", action="store_true", help="serve Channel Access only (no pvAccess)")
    return p


def _axes(args: argparse.Namespace) -> list[tuple[str, str]]:
    """(axis, prefix) for each axis to serve."""
    from piezod.client import Client, ClientError

    named = list(args.axis or [])
    if not named:
        try:
            with Client("x", connect=args.connect, config_file=args.zenoh_config, timeout_s=args.timeout_s) as c:
                named = sorted(c.alive())
        except ClientError as exc:
            _refuse(f"{exc}")
        if not named:
            _refuse("no piezod daemon is up there; name the axes with --axis to serve them "
                             "before their daemons start")
    out = []
    for item in named:
        axis, _, prefix = item.partition("=")
        prefix = prefix or args.prefix
        if len(named) > 1 and "{axis}" not in prefix and "=" not in item:
            _refuse(f"several axes need {{axis}} in --prefix (got {prefix!r})")
        if not PV_PREFIX.match(prefix):
            _refuse(f"{prefix!r} is not a PV prefix (letters, digits, _ : . - only)")
        out.append((axis, prefix.replace("{axis}", axis)))
    if len({p for _, p in out}) != len(out):
        _refuse("two axes have the same PV prefix")
    return out


def _access_security(path: str) -> None:
    """Load an access security file at iocInit (EPICS base's asSetFilename)."""
    from softioc import imports

    fn = imports.dbCore.asSetFilename
    fn.argtypes = [ctypes.c_char_p]
    fn(os.fsencode(os.path.abspath(path)))


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    for name in ("rbv_rate_hz", "tolerance_nm", "velocity_nm_per_s", "settle_s", "comm_timeout_s", "timeout_s"):
        if not getattr(args, name) > 0:
            _refuse(f"--{name.replace('_', '-')} must be positive")
    logging.basicConfig(level=logging.INFO, format="piezod-ioc: %(message)s", stream=sys.stderr)
    added = net.loopback_defaults(os.environ)  # before EPICS reads them (iocInit)
    axes = _axes(args)
    if args.access_security and not os.path.isfile(args.access_security):
        _refuse(f"{args.access_security}: no such access security file")

    from softioc import asyncio_dispatcher, builder, softioc

    from piezod.epics.ioc import AxisOptions, Ioc
    from piezod.epics.link import AxisLink

    if args.access_security:
        _access_security(args.access_security)
    ioc = Ioc(rbv_rate_hz=args.rbv_rate_hz)
    for axis, prefix in axes:
        link = AxisLink(axis, args.connect, args.zenoh_config, timeout_s=args.timeout_s,
                        comm_timeout_s=args.comm_timeout_s)
        ioc.add(link, AxisOptions(prefix=prefix, tolerance_nm=args.tolerance_nm,
                                  velocity_nm_per_s=args.velocity_nm_per_s, settle_s=args.settle_s,
                                  trajectory_dir=args.trajectory_dir))
    builder.LoadDatabase()
    dispatcher = asyncio_dispatcher.AsyncioDispatcher()
    softioc.iocInit(dispatcher, enable_pva=not args.no_pva)
    ioc.start()

    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    where = ", ".join(f"{k}={os.environ[k]}" for k in ("EPICS_CAS_INTF_ADDR_LIST", "EPICS_CA_SERVER_PORT",
                                                       "EPICS_PVA_SERVER_PORT") if k in os.environ)
    for axis, prefix in axes:
        print(f"piezod-ioc: axis {axis} as {prefix}VAL, {prefix}RBV, …", flush=True)
    print(f"piezod-ioc: ready ({'CA' if args.no_pva else 'CA and PVA'}; {where or 'EPICS defaults'}"
          f"{'; loopback by default' if added else ''})", flush=True)
    done.wait()
    ioc.close()
    softioc.safeEpicsExit(0)
    return 0  # not reached: epicsExit ends the process


if __name__ == "__main__":
    sys.exit(main())
