"""piezod: the per-axis daemon. ``piezod [--config FILE]``; with no file it runs the embedded
defaults (sim driver, lab-plate profile, 10 kHz, FL, Zenoh on tcp/127.0.0.1:7447, runs in ./runs).
Exit codes: 0 stopped cleanly (SIGTERM/SIGINT), 1 the loop failed, 2 bad configuration or a driver
that cannot run on this host (its availability(): a missing package or runtime)."""

from __future__ import annotations

import argparse
import logging
import sys

from piezod import __version__
from piezod.cli import EXIT_BAD_INPUT, EXIT_FAILED
from piezod.config import ConfigError, axis_configs, load_config
from piezod.errors import PiezodError


def driver_unavailable(cfg) -> str | None:
    """Why a driver of the config cannot run on this host (its ``availability()``), or None. Asked
    before the loop process opens it, so the answer is the driver's one line, exit 2."""
    from piezod.driver import driver_class

    for name, acfg in axis_configs(cfg):
        try:
            why = driver_class(acfg.driver).availability()
        except PiezodError as exc:  # an unknown driver name: the message lists the installed ones
            return str(exc)
        if why is not None:
            field = f"axes.{name}.driver" if cfg.axes else "driver"
            return f"{field}: {acfg.driver}: {why}"
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="piezod", description=__doc__)
    parser.add_argument("--version", action="version", version=f"piezod {__version__}")
    parser.add_argument("--config", metavar="FILE", help="daemon configuration (YAML); see docs/daemon.md")
    parser.add_argument("--axis", help="override the config's axis name")
    parser.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config (routers, TLS, ACL, auth)")
    parser.add_argument("--listen", metavar="ENDPOINT", action="append",
                        help="Zenoh endpoint to listen on (repeatable); default tcp/127.0.0.1:7447")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    parser.add_argument("--list-drivers", action="store_true",
                        help="list the installed drivers and exit (2 when one of them cannot run here)")
    args = parser.parse_args(argv)
    if args.list_drivers:
        from piezod.driver import describe_drivers

        states = describe_drivers()
        for name, state in states.items():
            print(f"{name:<10} {state}")
        # exit 2 when an installed driver cannot run here (the line says why, e.g. no NI-DAQmx runtime)
        return 2 if any(state != "available" for state in states.values()) else 0
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        cfg = load_config(args.config)
        updates = {}
        if args.axis:
            updates["axis"] = args.axis
        if args.zenoh_config or args.listen:
            z = cfg.zenoh.model_copy(update={k: v for k, v in (("config_file", args.zenoh_config),
                                                                ("listen", args.listen)) if v})
            updates["zenoh"] = z
        cfg = type(cfg).model_validate({**cfg.model_dump(), **{k: (v.model_dump() if hasattr(v, "model_dump") else v)
                                                               for k, v in updates.items()}})
    except ConfigError as exc:
        print(f"piezod: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except PiezodError as exc:
        print(f"piezod: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ValueError as exc:  # pydantic on the overrides
        errs = getattr(exc, "errors", None)
        if errs:
            e = errs()[0]
            where = ".".join(str(p) for p in e["loc"])
            print(f"piezod: error: command line: {where}: {e['msg']}", file=sys.stderr)
        else:
            print(f"piezod: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    unavailable = driver_unavailable(cfg)
    if unavailable:
        print(f"piezod: error: {args.config or '<defaults>'}: {unavailable}", file=sys.stderr)
        return EXIT_BAD_INPUT
    from piezod.daemon import Daemon

    try:
        daemon = Daemon(cfg)
    except PiezodError as exc:  # the profile named by the config
        print(f"piezod: error: {args.config or '<defaults>'}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    daemon.install_signals()
    try:
        daemon.start()
    except PiezodError as exc:  # another daemon on the axis, a taken port, an unusable runs_dir
        print(f"piezod: error: {args.config or '<defaults>'}: {exc}", file=sys.stderr)
        daemon.abort()
        return EXIT_BAD_INPUT
    except Exception as exc:  # noqa: BLE001 - report and exit non-zero; systemd restarts
        logging.getLogger("piezod").error("start-up failed: %s", exc)
        daemon.abort()
        return EXIT_FAILED
    return daemon.serve()


if __name__ == "__main__":
    sys.exit(main())
