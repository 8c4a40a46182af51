"""piezod-router: Zenoh's own router, opened from a Zenoh JSON5 config (``mode: "router"``), for a
lab of several hosts (docs/deployment.md). ``piezod-router CONFIG``. It is a Zenoh session in
router mode — Zenoh's routing, TLS, user/password authentication and access control, nothing of
piezod's — for sites that do not install ``zenohd``; ``zenohd -c CONFIG`` takes the same file.
Ready when it prints ``routing on …`` (and, under systemd, sends READY=1). SIGTERM/SIGINT close it.
Exit codes: 0 closed by a signal, 2 a config that cannot be read or is not a router's, 1 the router
could not open (an endpoint it cannot listen on, a certificate it cannot read)."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from piezod.cli import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="piezod-router", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("config", metavar="CONFIG", help="a Zenoh JSON5 config with mode: \"router\"")
    args = parser.parse_args(argv)
    import zenoh

    zenoh.init_log_from_env_or("error")
    try:
        cfg = zenoh.Config.from_file(args.config)
    except (zenoh.ZError, OSError, ValueError) as exc:
        print(f"piezod-router: {args.config}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    mode = json.loads(cfg.get_json("mode"))
    if mode != "router":
        print(f"piezod-router: {args.config}: mode is {mode!r}, not \"router\"", file=sys.stderr)
        return EXIT_BAD_INPUT
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as exc:
        print(f"piezod-router: {args.config}: cannot open the router: {exc}", file=sys.stderr)
        return EXIT_FAILED
    from piezod.runtime.notify import Notifier

    listen = json.loads(cfg.get_json("listen/endpoints"))
    print(f"piezod-router: routing on {', '.join(map(str, listen))} (zid {session.info.zid()})", flush=True)
    notifier = Notifier()
    notifier.send("READY=1", f"STATUS=routing on {', '.join(map(str, listen))}")
    while not stop.wait(0.5):
        pass
    notifier.send("STOPPING=1")
    session.close()
    notifier.close()
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
