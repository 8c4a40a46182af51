"""Zenoh sessions as piezod opens them: peer mode on loopback, multicast scouting off — unless a
Zenoh config file says otherwise (routers, other hosts, TLS, ACL, user/password)."""

from __future__ import annotations

import json
import socket
import ssl
import time
from dataclasses import dataclass
from typing import Any

import zenoh


def make_config(listen: list[str] | None = None, connect: list[str] | None = None,
                config_file: str | None = None, max_message_bytes: int | None = None) -> zenoh.Config:
    """A Zenoh config: from config_file when given (listen/connect then only fill gaps), else
    peer mode, multicast and gossip scouting off, the given endpoints. max_message_bytes: the
    largest message the transport takes in (Zenoh's default is 1 GiB), unless the file sets it."""
    if config_file:
        cfg = zenoh.Config.from_file(config_file)
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps("peer"))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("scouting/gossip/enabled", "false")
        if listen:
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if max_message_bytes is not None:
        current = json.loads(cfg.get_json("transport/link/rx/max_message_size"))
        if not config_file or current == ZENOH_DEFAULT_MAX_MESSAGE:
            cfg.insert_json5("transport/link/rx/max_message_size", str(int(max_message_bytes)))
    return cfg


ZENOH_DEFAULT_MAX_MESSAGE = 1 << 30


def open_session(listen=None, connect=None, config_file=None, max_message_bytes=None) -> zenoh.Session:
    return zenoh.open(make_config(listen, connect, config_file, max_message_bytes))


# -- why a session reaches nothing -------------------------------------------------------------
# Zenoh (1.x) does not say why a session failed to connect: an unknown user, a wrong password or
# no credentials at all end the handshake with a Close from the listener, which Zenoh only logs;
# the API then reports what it reports when nothing listens — zenoh.open raises "Unable to connect
# to any of [...]" in client mode, and a peer session opens and simply reaches no one. So the
# reason is found by asking again, below Zenoh: is something listening, does TLS go through?

@dataclass(frozen=True)
class Reach:
    """Where a session config connects and who it says it is, read before the config is opened
    (opening takes it over): enough to find out, when the session reaches nothing, why."""

    config: dict[str, Any]  # the whole config as JSON (zenoh.Config's own dump)
    mode: str
    endpoints: tuple[str, ...]
    user: str | None

    @classmethod
    def of(cls, cfg: zenoh.Config) -> Reach:
        doc = json.loads(str(cfg))
        mode = doc.get("mode") or "peer"
        eps = (doc.get("connect") or {}).get("endpoints") or []
        if isinstance(eps, dict):  # one list per mode
            eps = eps.get(mode) or []
        user = (((doc.get("transport") or {}).get("auth") or {}).get("usrpwd") or {}).get("user")
        return cls(doc, str(mode), tuple(str(e) for e in eps), user if isinstance(user, str) else None)

    def tls(self, name: str) -> Any:
        return (((self.config.get("transport") or {}).get("link") or {}).get("tls") or {}).get(name)


def why_unreachable(reach: Reach, timeout_s: float = 2.0) -> tuple[str, str] | None:
    """(code, message) when a listener at one of the config's endpoints is there and refuses a
    session of this config: ``auth_failed`` — the Zenoh handshake (user/password) or TLS (the
    client's certificate) refused it; ``connect`` — this client does not trust the listener's TLS
    certificate, or a ``tcp/`` endpoint is a TLS listener. None when nothing listens (nothing
    could tell) or when a session of this config connects now (the first one was only early)."""
    listening = [ep for ep in reach.endpoints if _listens(ep, min(timeout_s, 1.0))]
    if not listening or _probe_session(reach, listening, timeout_s) != "refused":
        return None  # nothing listens; or it connects now (the first session was early); or no answer at all
    verdicts = [v for v in (_probe_endpoint(ep, reach, timeout_s) for ep in listening) if v is not None]
    for code in ("auth_failed", "connect"):
        for v in verdicts:
            if v[0] == code:
                return v
    return None


def _host_port(endpoint: str) -> tuple[str, str, int] | None:
    """(protocol, host, port) of a tcp/ or tls/ endpoint; None for any other (udp, quic, unix
    sockets …: not probed)."""
    proto, _, rest = endpoint.partition("/")
    addr = rest.split("#")[0].split("?")[0]
    host, _, port = addr.rpartition(":")
    host = host.strip("[]")
    if proto not in ("tcp", "tls") or not host or not port.isdigit():
        return None
    return proto, host, int(port)


def _listens(endpoint: str, timeout_s: float) -> bool:
    """Whether something accepts a TCP connection at this endpoint now."""
    hp = _host_port(endpoint)
    if hp is None:
        return False
    try:
        socket.create_connection(hp[1:], timeout=timeout_s).close()
    except OSError:
        return False
    return True


def _probe_session(reach: Reach, endpoints: list[str], timeout_s: float) -> str:
    """A session of this config, in client mode with a single attempt of at most timeout_s and
    listening nowhere: "connected", "refused" (the attempt failed before half its time: a listener
    ended the handshake) or "silent" (it ran out of time: a listener that does not answer — a
    daemon stopped or still starting — refuses nothing)."""
    doc = json.loads(json.dumps(reach.config))
    doc["id"] = None
    doc["mode"] = "client"
    doc["connect"] = {**(doc.get("connect") or {}), "endpoints": endpoints, "timeout_ms": 0,
                      "exit_on_failure": True}
    doc["listen"] = {**(doc.get("listen") or {}), "endpoints": []}
    doc.setdefault("scouting", {}).setdefault("multicast", {})["enabled"] = False
    doc.setdefault("transport", {}).setdefault("unicast", {})["open_timeout"] = max(1, int(timeout_s * 1000))
    t0 = time.monotonic()
    try:
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(doc)))
    except zenoh.ZError:
        return "refused" if time.monotonic() - t0 < timeout_s / 2 else "silent"
    session.close()
    return "connected"


_CERT_ALERTS = ("CERTIFICATE", "UNKNOWN_CA", "ACCESS_DENIED", "DECRYPT_ERROR")


def _probe_endpoint(endpoint: str, reach: Reach, timeout_s: float) -> tuple[str, str] | None:
    """Why a listener at endpoint refuses a session of this config; None when it went away."""
    hp = _host_port(endpoint)
    if hp is None:
        return None
    proto, host, port = hp
    try:
        raw = socket.create_connection((host, port), timeout=timeout_s)
    except OSError:
        return None
    with raw:
        if proto == "tcp":
            if _speaks_tls(raw, min(timeout_s, 1.0)):
                return ("connect", f"{endpoint} is a TLS listener: connect with tls/{endpoint[4:]} and the CA "
                                   "that signed its certificate (transport.link.tls.root_ca_certificate)")
        else:
            tls = _tls_refusal(raw, host, endpoint, reach, timeout_s)
            if tls is not _TLS_OK:
                return tls
    # the link was there (and TLS went through): the Zenoh handshake itself refused this session
    if reach.user is None:
        return ("auth_failed", f"authentication failed: the router or daemon at {endpoint} refused this session, "
                               "which gives no user and password — that listener requires them "
                               "(transport.auth.usrpwd in the Zenoh config; docs/deployment.md)")
    return ("auth_failed", f"authentication failed: the router or daemon at {endpoint} refused the credentials "
                           f"of user {reach.user!r} — a wrong password, or a user its credentials file does not "
                           "hold (docs/deployment.md)")


def _speaks_tls(raw: socket.socket, timeout_s: float) -> bool:
    """Whether a TLS server answers a ClientHello on this connection (a Zenoh TCP listener does not)."""
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.check_hostname = False
    ctx.verify_mode = ssl.CERT_NONE
    raw.settimeout(timeout_s)
    try:
        ctx.wrap_socket(raw).close()
    except (ssl.SSLError, OSError):
        return False
    return True


_TLS_OK = ("", "")


def _tls_refusal(raw: socket.socket, host: str, endpoint: str, reach: Reach,
                 timeout_s: float) -> tuple[str, str] | None:
    """What TLS says to this config's trust and certificate: _TLS_OK when it goes through, None
    when the handshake does not finish (no answer: nothing to tell)."""
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ca, cert, key = (reach.tls(n) for n in ("root_ca_certificate", "connect_certificate", "connect_private_key"))
    if reach.tls("enable_mtls") is not True:  # as Zenoh: a client certificate is sent with mTLS on only
        cert = key = None
    try:
        ctx.load_default_certs()
        if ca:
            ctx.load_verify_locations(cafile=ca)
        if cert and key:
            ctx.load_cert_chain(cert, key)
    except (OSError, ssl.SSLError) as exc:
        return ("connect", f"{endpoint}: this config's TLS files cannot be read: {exc}")
    ctx.check_hostname = reach.tls("verify_name_on_connect") is not False
    raw.settimeout(timeout_s)
    try:
        tls = ctx.wrap_socket(raw, server_hostname=host)
    except ssl.SSLCertVerificationError as exc:
        return ("connect", f"{endpoint}: TLS: this client does not trust the listener's certificate "
                           f"({exc.verify_message}) — check transport.link.tls.root_ca_certificate and that the "
                           "endpoint names the host or address the certificate is for")
    except ssl.SSLError as exc:
        return _cert_refused(endpoint, exc, cert)
    except OSError:  # no answer in time, or the connection dropped
        return None
    with tls:
        tls.settimeout(min(timeout_s, 0.5))  # TLS 1.3: the server judges the client's certificate after this
        try:
            tls.recv(1)
        except ssl.SSLError as exc:
            return _cert_refused(endpoint, exc, cert)
        except OSError:  # a timeout: the server waits for the Zenoh handshake — TLS went through
            pass
    return _TLS_OK


def _cert_refused(endpoint: str, exc: ssl.SSLError, cert: Any) -> tuple[str, str]:
    reason = str(exc.reason or exc)
    if "ALERT" in reason and any(w in reason for w in _CERT_ALERTS):
        given = f"its certificate {cert}" if cert else "no certificate (transport.link.tls.connect_certificate)"
        return ("auth_failed", f"authentication failed: the router or daemon at {endpoint} refused this client's "
                               f"TLS certificate ({reason.lower()}): this config gives {given} — the listener wants "
                               "a client certificate signed by the CA it trusts (docs/deployment.md)")
    return ("connect", f"{endpoint}: the TLS handshake failed ({reason.lower()})")
