"""piezod-panel --connect ENDPOINT [--connect …] [--zenoh-config FILE] [--axis NAME …] [--port PORT]
[--host ADDR --certfile PEM --keyfile PEM]

Serves the operator panel (docs/panel.md) on http://127.0.0.1:PORT/. It reaches the daemons with
the credential its Zenoh config gives it (or none: a plain loopback session), and the page says
which. Another interface than loopback needs TLS (--certfile/--keyfile) and a Zenoh config with a
user and password: the browser must then give that same user and password, so nobody commands an
axis through the panel who could not already do it with piezoctl. Exit 2 on bad arguments."""

from __future__ import annotations

import argparse
import ipaddress
import json
import sys

from piezod.bus import keys

EXIT_BAD_INPUT = 2
DEFAULT_PORT = 8470


def credential(config_file: str | None) -> tuple[str, tuple[str, str] | None]:
    """(the role as the page shows it, (user, password) when the config has usrpwd)."""
    if not config_file:
        return "no credential: a plain session (what the daemon lets any loopback session do)", None
    import zenoh

    cfg = zenoh.Config.from_file(config_file)

    def get(path: str):
        try:
            return json.loads(cfg.get_json(path))
        except (zenoh.ZError, ValueError):
            return None

    user, password = get("transport/auth/usrpwd/user"), get("transport/auth/usrpwd/password")
    cert = get("transport/link/tls/connect_certificate")
    if user:
        return f"Zenoh user {user!r} ({config_file})", (str(user), str(password or ""))
    if cert:
        return f"TLS client certificate {cert} ({config_file})", None
    return f"no credential in {config_file} (the daemon's access rules for an anonymous session apply)", None


def loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="piezod-panel", description="the operator panel in the browser (docs/panel.md)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"a Zenoh endpoint to reach daemons at (repeatable; default {keys.DEFAULT_ENDPOINT})")
    p.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh client config (router, TLS, user/password)")
    p.add_argument("--axis", action="append", metavar="NAME",
                   help="an axis or stage to show even before it answers (repeatable; others are found by "
                        "their liveliness tokens)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT)
    p.add_argument("--host", default="127.0.0.1", help="the interface to serve on (default 127.0.0.1: this host only)")
    p.add_argument("--certfile", metavar="PEM", help="TLS certificate for --host other than loopback")
    p.add_argument("--keyfile", metavar="PEM", help="its private key")
    p.add_argument("--viewer-port", type=int, default=9090, help="the Rerun web viewer's port (and the next one)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        role, basic = credential(args.zenoh_config)
    except Exception as exc:  # noqa: BLE001  (zenoh's own error for a config that does not load)
        print(f"piezod-panel: cannot read the Zenoh config {args.zenoh_config}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not loopback(args.host):
        if not (args.certfile and args.keyfile):
            print(f"piezod-panel: --host {args.host} serves other hosts: it needs --certfile and --keyfile "
                  "(HTTPS; the password must not cross the network in clear)", file=sys.stderr)
            return EXIT_BAD_INPUT
        if basic is None:
            print(f"piezod-panel: --host {args.host} serves other hosts: it needs a --zenoh-config with a user and "
                  "password (transport/auth/usrpwd); the browser must give the same ones, so the panel never "
                  "lets anyone command an axis who does not hold that credential", file=sys.stderr)
            return EXIT_BAD_INPUT
    import uvicorn

    from piezod.client import ClientError
    from piezod.panel.hub import Hub
    from piezod.panel.server import make_app

    try:
        hub = Hub(args.connect, args.zenoh_config, args.axis)
    except ClientError as exc:
        print(f"piezod-panel: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    hosts = {f"{args.host}:{args.port}"}
    if loopback(args.host):
        hosts |= {f"127.0.0.1:{args.port}", f"localhost:{args.port}", f"[::1]:{args.port}"}
    app = make_app(hub, role=role, hosts=sorted(hosts), basic=None if loopback(args.host) else basic,
                   viewer_port=args.viewer_port)
    scheme = "https" if args.certfile else "http"
    print(f"piezod-panel: {scheme}://{args.host}:{args.port}/ acting as {role}", file=sys.stderr, flush=True)
    try:
        uvicorn.run(app, host=args.host, port=args.port, log_level="warning", access_log=False,
                    ssl_certfile=args.certfile, ssl_keyfile=args.keyfile)
    finally:
        hub.close()
    return 0
