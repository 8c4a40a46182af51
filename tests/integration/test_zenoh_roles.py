"""Every shipped Zenoh config (tools/zenoh/), role by role, on loopback: one real daemon per config
(and, for the lab deployment, a real router), a session of each role with that role's shipped
client config, and every key of an axis. What each role may do is the table in docs/deployment.md
("Who may do what"): these tests read it from there and check every cell against what happens.

- a query (status, runs, run, cmd, calibrate, profile) is *allowed* when the daemon answers it —
  with the answer or one of its own refusals (a probe that changes nothing: an unknown trajectory
  kind, an unknown command, a calibration with 0 cycles, a profile listing);
- a setpoint (a put) is allowed when the daemon receives it: each role's probe carries a field of
  its own name, and the daemon's warning event about that field is the receipt;
- events, telemetry, telemetry/arrow are allowed when the role's subscriber receives what the
  daemon publishes (the setpoint probes' warnings; the telemetry batches); alive when the role's
  liveliness query and liveliness subscriber see the daemon's token;
- *refused* means nothing of it arrives while an allowed role in the same test receives it, twice
  over (two fences: the operator's own probes, answered after every other role's).

And an authentication failure is named as one: ``auth_failed`` from piezod.client and piezoctl
for a wrong password, an unknown user, no credentials, a client certificate the daemon refuses —
never ``no_daemon``."""

from __future__ import annotations

import json
import os
import queue
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from piezod.bus import keys
from piezod.bus.session import make_config
from piezod.client import Client, ClientError
from piezod.testing import free_port, tied_popen

ROOT = Path(__file__).resolve().parents[2]
ZDIR = ROOT / "tools" / "zenoh"
LAB = ZDIR / "lab"
DOC = ROOT / "docs" / "deployment.md"
BIN = Path(sys.executable).parent
SECTION = "## Who may do what"
ROWS = ("operator", "viewer", "unauthenticated / wrong password", "daemon")
UNAUTH = ROWS[2]
ALLOWED, REFUSED = "allowed", "refused"
WAIT_S = 30.0  # for what must come (a busy 2-core machine); what is refused is judged by the fences

# a request each that the daemon answers without changing anything: a listing, or one of its refusals
PROBES = {
    keys.STATUS: None,
    keys.RUNS: None,
    keys.RUN: {"schema": 1, "trajectory": {"kind": "no-such-kind"}},
    keys.CMD: {"schema": 1, "command": "no-such-command"},
    keys.CALIBRATE: {"schema": 1, "cycles": 0},
    keys.PROFILE: {"schema": 1, "op": "list"},
}
STREAMS = (keys.EVENTS, keys.TELEMETRY, keys.TELEMETRY_ARROW)


def axis_keys() -> set[str]:
    """Every key leaf piezod/bus/keys.py names (what the table must cover, no more, no less)."""
    return {v for k, v in vars(keys).items() if k.isupper() and isinstance(v, str)
            and v not in (keys.DEFAULT_ENDPOINT, keys.ARROW_MEDIA_TYPE)}


def doc_table() -> dict[str, dict[str, dict[str, bool]]]:
    """docs/deployment.md's role × key table: {config: {role: {key: allowed?}}}."""
    text = DOC.read_text()
    assert SECTION in text, f"{DOC} has no section {SECTION!r}"
    section = text.split(SECTION, 1)[1].split("\n## ", 1)[0]
    lines = section.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    table = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        table.append([c.strip().strip("`").strip() for c in line.strip().strip("|").split("|")])
    header, rule, rows = table[0], table[1], table[2:]
    assert header[:2] == ["config", "role"] and set("".join(rule)) <= set("-: "), header
    assert sorted(header[2:]) == sorted(axis_keys()), f"the table's keys {header[2:]} are not keys.py's"
    out: dict[str, dict[str, dict[str, bool]]] = {}
    for row in rows:
        assert len(row) == len(header), row
        config, role, cells = row[0], row[1], row[2:]
        assert role in ROWS, f"unknown role {role!r} in {DOC}"
        assert set(cells) <= {ALLOWED, REFUSED}, row
        assert role not in out.get(config, {}), f"{config} {role}: twice in the table"
        out.setdefault(config, {})[role] = {k: c == ALLOWED for k, c in zip(header[2:], cells, strict=True)}
    for config, roles in out.items():
        assert set(roles) == set(ROWS), f"{config}: the table has rows {sorted(roles)}, not every role"
    return out


# each config of the table, and the shipped client configs its test opens the roles' sessions with
SHIPPED = {
    "daemon-acl.json5": ("client-operator.json5", "client-viewer.json5"),
    "tls-peer.json5": ("tls-client.json5",),
    "lab/router.json5": ("lab/daemon.json5", "lab/operator.json5", "lab/viewer.json5"),
}


def test_the_table_covers_every_shipped_config_and_key():
    """The table has every config, every role, every key of keys.py; and every Zenoh config
    shipped in tools/zenoh is tested below (a new one needs its rows and its test)."""
    table = doc_table()
    assert set(table) == set(SHIPPED)
    shipped = {str(p.relative_to(ZDIR)) for p in ZDIR.rglob("*.json5")}
    assert shipped == set(SHIPPED) | {c for clients in SHIPPED.values() for c in clients}, shipped


# -- sessions of each role -------------------------------------------------------------------------
class Inbox:
    """What a subscription delivered, to wait on (a condition, not a poll)."""

    def __init__(self) -> None:
        self.items: list = []
        self.cond = threading.Condition()

    def put(self, item) -> None:
        with self.cond:
            self.items.append(item)
            self.cond.notify_all()

    def wait(self, pred, timeout_s: float = WAIT_S) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: any(pred(x) for x in self.items), timeout_s)

    def wait_count(self, n: int, timeout_s: float = WAIT_S) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: len(self.items) >= n, timeout_s)

    def __len__(self) -> int:
        with self.cond:
            return len(self.items)


def _json(data: bytes):
    try:
        return json.loads(data)
    except ValueError:
        return None


class Role:
    """A session opened from a role's client config: its subscriptions (events, telemetry,
    telemetry/arrow, a liveliness subscriber with history on alive) are declared at once."""

    def __init__(self, row: str, tag: str, config: Path, axis: str) -> None:
        assert row in ROWS
        self.row, self.tag, self.config, self.axis = row, tag, config, axis
        self.inbox = {leaf: Inbox() for leaf in (*STREAMS, keys.ALIVE)}
        self.session: zenoh.Session | None = None
        self.open_error: str | None = None
        self.subs: list = []
        try:
            self.session = zenoh.open(make_config(config_file=str(config)))
        except zenoh.ZError as exc:  # a client-mode config its router refuses: no session at all
            self.open_error = str(exc).split(" at ")[0]
            return
        for leaf in STREAMS:
            box = self.inbox[leaf]
            self.subs.append(self.session.declare_subscriber(
                keys.key(axis, leaf), lambda s, box=box: box.put(s.payload.to_bytes())))
        alive = self.inbox[keys.ALIVE]
        self.subs.append(self.session.liveliness().declare_subscriber(
            keys.key(axis, keys.ALIVE), lambda s: alive.put(str(s.key_expr)), history=True))

    def __repr__(self) -> str:
        return f"{self.tag} ({self.row}, {self.config.name})"

    def ask(self, leaf: str, timeout_s: float = 10.0) -> bool:
        """Whether the daemon answers this role's probe on leaf (its answer or its refusal: JSON)."""
        if self.session is None:
            return False
        doc = PROBES[leaf]
        payload = None if doc is None else json.dumps(doc).encode()
        for reply in self.session.get(keys.key(self.axis, leaf), payload=payload, timeout=timeout_s):
            sample = reply.ok if reply.ok is not None else reply.err
            if sample is not None and isinstance(_json(sample.payload.to_bytes()), dict):
                return True
        return False

    def alive_query(self, timeout_s: float = 5.0) -> bool:
        if self.session is None:
            return False
        key = keys.key(self.axis, keys.ALIVE)
        return any(r.ok is not None and str(r.ok.key_expr) == key
                   for r in self.session.liveliness().get(key, timeout=timeout_s))

    def put_probe(self, name: str) -> None:
        """A setpoint the daemon cannot take, with a field of this name: its warning names it."""
        if self.session is not None:
            self.session.put(keys.key(self.axis, keys.SETPOINT),
                             json.dumps({"schema": 1, "position_nm": 0.0, f"probe_{name}": 1}))

    def close(self) -> None:
        if self.session is not None:
            for s in self.subs:
                try:
                    s.undeclare()
                except Exception:  # noqa: BLE001
                    pass
            self.session.close()


def warned(events: Inbox, name: str) -> bool:
    """Whether a warning event about the probe field ``probe_<name>`` is among these events."""
    needle = f'"probe_{name}"'
    with events.cond:
        return any(_mentions(raw, needle) for raw in events.items)


def _mentions(raw: bytes, needle: str) -> bool:
    ev = _json(raw)
    return isinstance(ev, dict) and ev.get("kind") == "warning" and needle in str(ev.get("text"))


def observe(roles: list[Role], expected: dict[str, dict[str, bool]]) -> dict[str, dict[str, bool]]:
    """What each role gets on each key: {role tag: {key: allowed?}}. The allowed cells are waited
    for (bounded); the refused ones are judged after the allowed roles have got the same thing —
    twice, so that something merely slower would have arrived."""
    got: dict[str, dict[str, bool]] = {r.tag: {} for r in roles}
    observer = next(r for r in roles if r.row == "operator" and r.session is not None)
    assert expected[observer.row][keys.SETPOINT] and expected[observer.row][keys.EVENTS]
    wants = {r.tag: expected[r.row] for r in roles}

    # telemetry and telemetry/arrow: the daemon publishes batches all the time (Arrow while subscribed)
    for leaf in (keys.TELEMETRY, keys.TELEMETRY_ARROW):
        for r in roles:
            if wants[r.tag][leaf]:
                r.inbox[leaf].wait_count(1)
        for r in roles:  # the fence: three more batches to every allowed role
            if wants[r.tag][leaf] and len(r.inbox[leaf]):
                r.inbox[leaf].wait_count(len(r.inbox[leaf]) + 3)
        for r in roles:
            got[r.tag][leaf] = len(r.inbox[leaf]) > 0

    # alive: a liveliness query, and the liveliness subscriber's history
    for r in roles:
        if wants[r.tag][keys.ALIVE]:
            r.inbox[keys.ALIVE].wait_count(1)
    for r in roles:
        # an allowed role asks again until it is answered or 10 s have passed: beside a CPU hog a
        # query came back empty through the router although the token was there (its subscriber
        # had it) — once in ten or so, and once three times in a row within 0.3 s: slow, not
        # refused; a refused role asks once, and any answer at all breaks the refusal
        if wants[r.tag][keys.ALIVE]:
            deadline = time.monotonic() + 10.0
            while not (asked := r.alive_query()) and time.monotonic() < deadline:
                pass
        else:
            asked = r.alive_query()
        subscribed = len(r.inbox[keys.ALIVE]) > 0
        # allowed: both see the token; refused: neither (either one seeing it breaks the refusal)
        got[r.tag][keys.ALIVE] = (asked and subscribed) if wants[r.tag][keys.ALIVE] else (asked or subscribed)

    # setpoint and events: each allowed role's probe waited for in turn (the daemon keeps only the
    # newest setpoint it has not yet read: two at once may be one), then the others' probes, a round
    # trip, and the operator's two fences, each waited for
    events = observer.inbox[keys.EVENTS]
    for r in roles:
        if wants[r.tag][keys.SETPOINT]:
            r.put_probe(r.tag)
            events.wait(lambda raw, r=r: _mentions(raw, f'"probe_{r.tag}"'))
    for r in roles:
        if not wants[r.tag][keys.SETPOINT]:
            r.put_probe(r.tag)
    assert observer.ask(keys.STATUS)
    for fence in ("fence1", "fence2"):
        observer.put_probe(fence)
        assert events.wait(lambda raw, f=fence: _mentions(raw, f'"probe_{f}"')), \
            f"the operator's own setpoint probe {fence} got no warning event: the test cannot judge"
    for r in roles:
        got[r.tag][keys.SETPOINT] = warned(events, r.tag)
        if wants[r.tag][keys.EVENTS]:
            r.inbox[keys.EVENTS].wait(lambda raw: _mentions(raw, '"probe_fence2"'))
            got[r.tag][keys.EVENTS] = warned(r.inbox[keys.EVENTS], "fence2")
        else:
            got[r.tag][keys.EVENTS] = len(r.inbox[keys.EVENTS]) > 0

    # the queries: after all that, every role's session has met the daemon (or never will)
    for r in roles:
        for leaf in PROBES:
            got[r.tag][leaf] = r.ask(leaf)
    # and what was refused stayed refused to the end
    for r in roles:
        for leaf in STREAMS:
            if not wants[r.tag][leaf] and len(r.inbox[leaf]):
                got[r.tag][leaf] = True
        if not wants[r.tag][keys.SETPOINT] and warned(events, r.tag):
            got[r.tag][keys.SETPOINT] = True
    return got


def check(config: str, roles: list[Role]) -> None:
    """Every cell of config's rows in the table against what the roles got."""
    expected = doc_table()[config]
    assert {r.row for r in roles} == set(ROWS), f"{config}: not every role of the table is tried"
    t0 = time.monotonic()
    got = observe(roles, expected)
    wrong = [f"  {r!r} on {leaf}: the table says {'allowed' if want else 'refused'}, it was "
             f"{'allowed' if got[r.tag][leaf] else 'refused'}"
             + (f" (no session: {r.open_error})" if r.open_error and want else "")
             for r in roles for leaf, want in expected[r.row].items() if got[r.tag][leaf] != want]
    assert not wrong, (f"{config}: {len(wrong)} cells of docs/deployment.md's table do not hold "
                       f"({time.monotonic() - t0:.1f} s):\n" + "\n".join(wrong))


# -- rendering shipped configs for a test ------------------------------------------------------------
def render(src: Path, out: Path, replace: dict[str, str]) -> Path:
    """A shipped config with its endpoints and paths replaced (each replacement must apply)."""
    text = src.read_text()
    for old, new in replace.items():
        assert old in text, f"{src}: {old!r} is not in it any more"
        text = text.replace(old, new)
    out.write_text(text)
    return out


def variant(src: Path, out: Path, edit) -> Path:
    """A config as Zenoh reads src, edited (edit(doc) changes the JSON in place), written as JSON."""
    doc = json.loads(str(zenoh.Config.from_file(str(src))))
    edit(doc)
    out.write_text(json.dumps(doc))
    return out


def no_usrpwd(doc) -> None:
    doc["transport"]["auth"]["usrpwd"] = {"user": None, "password": None, "dictionary_file": None}


def make_certs(out: Path, clients: str = "", server: str = "router") -> Path:
    env = {**os.environ, "CLIENTS": clients, "SERVER": server}
    r = subprocess.run(["sh", str(LAB / "make-certs.sh"), str(out), "localhost", "127.0.0.1"], env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return out


def piezoctl(config: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "piezoctl"), "--zenoh-config", str(config), "--timeout", "3", *args],
                          capture_output=True, text=True, timeout=120)


def assert_auth_failed(config: Path, axis: str, who: str) -> None:
    """piezod.client and piezoctl say authentication failed, naming who, for this config."""
    with pytest.raises(ClientError) as err:
        with Client(axis, config_file=str(config), timeout_s=3.0) as c:
            c.status()
    assert err.value.code == "auth_failed" and "authentication failed" in str(err.value), (config, err.value)
    assert who in str(err.value), (who, str(err.value))


@pytest.fixture
def roles_made():
    made: list[Role] = []
    yield made
    for r in made:
        r.close()


# -- the configs -----------------------------------------------------------------------------------
def test_daemon_acl_json5_role_by_role(daemon_factory, tmp_path, roles_made):
    """tools/zenoh/daemon-acl.json5: the daemon's own peer session, user/password and ACL; clients
    client-operator.json5 and client-viewer.json5."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    paths = {"tcp/127.0.0.1:7447": ep, "tools/zenoh/credentials.txt": str(ZDIR / "credentials.txt")}

    def client(name: str, out: str, **more: str) -> Path:
        return render(ZDIR / name, tmp_path / out, {**paths, **more})

    operator = client("client-operator.json5", "operator.json5")
    d = daemon_factory({"zenoh": {"config_file": str(render(ZDIR / "daemon-acl.json5", tmp_path / "daemon.json5",
                                                            paths))}}, endpoint=ep, client_config=str(operator))
    creds = 'user: "operator", password: "operator-secret"'
    wrong = client("client-operator.json5", "wrong-password.json5", **{creds: 'user: "operator", password: "guessed"'})
    unknown = client("client-operator.json5", "unknown-user.json5", **{creds: 'user: "mallory", password: "x"'})
    as_daemon = client("client-operator.json5", "daemon-user.json5",
                       **{creds: 'user: "piezod", password: "daemon-secret"'})
    nobody = variant(operator, tmp_path / "no-credentials.json5", no_usrpwd)
    for row, tag, cfg in (("operator", "operator", operator),
                          ("viewer", "viewer", client("client-viewer.json5", "viewer.json5")),
                          (UNAUTH, "wrong_password", wrong), (UNAUTH, "unknown_user", unknown),
                          (UNAUTH, "no_credentials", nobody), ("daemon", "daemon_user", as_daemon)):
        roles_made.append(Role(row, tag, cfg, d.axis))
    check("daemon-acl.json5", roles_made)

    # the refusals named: an ACL's is "refused", a handshake's is "auth_failed", never "no_daemon"
    with Client(d.axis, config_file=str(roles_made[1].config), timeout_s=3.0) as viewer:
        with pytest.raises(ClientError) as err:
            viewer.calibrate()
        assert err.value.code == "refused", err.value
    assert_auth_failed(wrong, d.axis, "user 'operator'")
    assert_auth_failed(unknown, d.axis, "user 'mallory'")
    assert_auth_failed(nobody, d.axis, "gives no user and password")
    r = piezoctl(wrong, "--axis", d.axis, "status")
    assert r.returncode == 1 and "auth_failed: authentication failed" in r.stderr and "'operator'" in r.stderr, r
    r = piezoctl(wrong, "alive")  # asking which daemons are up: the same answer, not an empty list
    assert r.returncode == 1 and "auth_failed" in r.stderr, r
    assert d.status()["state"] == "idle" and d.status()["run"] is None  # no probe moved anything


def test_tls_peer_json5_role_by_role(daemon_factory, tmp_path, roles_made):
    """tools/zenoh/tls-peer.json5: the daemon listening on mutual TLS, who is who by the client
    certificate's common name; clients tls-client.json5 with the certificates of make-certs.sh."""
    certs = make_certs(tmp_path / "tls", clients="operator viewer", server="daemon")
    foreign = make_certs(tmp_path / "foreign", clients="operator", server="daemon")  # another CA
    ep = f"tls/127.0.0.1:{free_port()}"
    listen = render(ZDIR / "tls-peer.json5", tmp_path / "daemon.json5",
                    {"tls/0.0.0.0:7448": ep, "/etc/piezod/tls/": f"{certs}/"})

    def client(out: str, cert: Path, ca: Path = certs) -> Path:
        return render(ZDIR / "tls-client.json5", tmp_path / out,
                      {"tls/daemon.lab.example:7448": ep, "/etc/piezod/tls/": f"{ca}/",
                       "/home/me/.config/piezod/tls/operator": str(cert)})

    operator = client("operator.json5", certs / "operator")
    d = daemon_factory({"zenoh": {"config_file": str(listen)}}, endpoint=ep, client_config=str(operator))
    no_cert = variant(operator, tmp_path / "no-certificate.json5",
                      lambda doc: doc["transport"]["link"]["tls"].update(enable_mtls=False))
    foreign_cert = client("foreign-ca.json5", foreign / "operator")
    daemon_cert = client("daemon-certificate.json5", certs / "daemon")
    for row, tag, cfg in (("operator", "operator", operator), ("viewer", "viewer", client("viewer.json5",
                                                                                          certs / "viewer")),
                          (UNAUTH, "no_certificate", no_cert), (UNAUTH, "foreign_ca", foreign_cert),
                          ("daemon", "daemon_certificate", daemon_cert)):
        roles_made.append(Role(row, tag, cfg, d.axis))
    check("tls-peer.json5", roles_made)

    assert_auth_failed(no_cert, d.axis, "gives no certificate")
    assert_auth_failed(foreign_cert, d.axis, "TLS certificate")
    assert_auth_failed(daemon_cert, d.axis, "TLS certificate")
    # a client that does not trust the daemon's certificate: its own refusal, not the daemon's
    with pytest.raises(ClientError) as err:
        with Client(d.axis, config_file=str(client("untrusting.json5", certs / "operator", ca=foreign)),
                    timeout_s=3.0) as c:
            c.status()
    assert err.value.code == "connect" and "does not trust" in str(err.value), err.value


class Router:
    """piezod-router on a rendered router.json5; ends with the test."""

    def __init__(self, config: Path) -> None:
        self.log = config.with_suffix(".log")
        self.proc = tied_popen([str(BIN / "piezod-router"), str(config)], stdout=subprocess.PIPE,
                               stderr=self.log.open("w"), text=True)
        lines: queue.Queue = queue.Queue()
        threading.Thread(target=lambda: lines.put(self.proc.stdout.readline()), daemon=True).start()
        try:
            line = lines.get(timeout=60)
        except queue.Empty:
            line = ""
        assert "routing on" in line, f"the router did not start: {line!r} {self.log.read_text()[-2000:]}"

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc.stdout.close()


@pytest.fixture
def routers():
    made: list[Router] = []
    yield made
    for r in made:
        r.close()


def test_lab_router_json5_role_by_role(daemon_factory, tmp_path, roles_made, routers):
    """tools/zenoh/lab/: the router (TLS, user/password, the ACL) run by piezod-router on
    loopback, the daemon a client of it (daemon.json5), operator.json5 and viewer.json5."""
    zdir = make_certs(tmp_path / "zenoh")
    shutil.copy(LAB / "credentials.txt", zdir / "credentials.txt")
    ep = f"tls/127.0.0.1:{free_port()}"
    paths = {"/etc/piezod/zenoh/": f"{zdir}/"}

    def lab(name: str, out: str | None = None, **more: str) -> Path:
        return render(LAB / f"{name}.json5", zdir / f"{out or name}.json5", {**paths, **more})

    routers.append(Router(lab("router", **{"tls/0.0.0.0:7447": ep})))
    at_router = {"tls/router.lab.example:7447": ep}
    operator = lab("operator", **at_router)
    d = daemon_factory({"zenoh": {"config_file": str(lab("daemon", **at_router))}}, endpoint=ep,
                       client_config=str(operator))
    creds = 'user: "operator", password: "CHANGE-ME-operator"'
    wrong = lab("operator", "wrong-password", **at_router, **{creds: 'user: "operator", password: "guessed"'})
    unknown = lab("operator", "unknown-user", **at_router, **{creds: 'user: "mallory", password: "x"'})
    nobody = variant(operator, zdir / "no-credentials.json5", no_usrpwd)
    no_tls = lab("operator", "no-tls", **{"tls/router.lab.example:7447": ep.replace("tls/", "tcp/")})
    for row, tag, cfg in (("operator", "operator", operator), ("viewer", "viewer", lab("viewer", **at_router)),
                          (UNAUTH, "wrong_password", wrong), (UNAUTH, "unknown_user", unknown),
                          (UNAUTH, "no_credentials", nobody), (UNAUTH, "no_tls", no_tls),
                          ("daemon", "daemon_config", zdir / "daemon.json5")):
        roles_made.append(Role(row, tag, cfg, d.axis))
    check("lab/router.json5", roles_made)

    for cfg, who in ((wrong, "user 'operator'"), (unknown, "user 'mallory'"), (nobody, "gives no user and password")):
        with pytest.raises(ClientError) as err:
            Client(d.axis, config_file=str(cfg), timeout_s=3.0)  # client mode: the session does not open
        assert err.value.code == "auth_failed" and who in str(err.value) and ep in str(err.value), err.value
    with pytest.raises(ClientError) as err:
        Client(d.axis, config_file=str(no_tls), timeout_s=3.0)
    assert err.value.code == "connect" and "TLS listener" in str(err.value), err.value
    r = piezoctl(wrong, "--axis", d.axis, "status")
    assert r.returncode == 1 and "auth_failed: authentication failed" in r.stderr, r
    # nothing listening at all is still that, not an authentication failure
    with pytest.raises(ClientError) as err:
        Client(d.axis, config_file=str(lab("operator", "nowhere", **{
            "tls/router.lab.example:7447": f"tls/127.0.0.1:{free_port()}"})), timeout_s=3.0)
    assert err.value.code == "connect" and "Unable to connect" in str(err.value), err.value


def test_a_listener_that_does_not_answer_is_not_an_authentication_failure(tmp_path):
    """A port that takes TCP connections and never answers (a daemon stopped, or still starting)
    refuses nothing: no_daemon, not auth_failed — the handshake ran out of time, nobody ended it."""
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen(8)
        cfg = tmp_path / "client.json5"
        cfg.write_text(json.dumps({"mode": "peer", "connect": {"endpoints": [
            f"tcp/127.0.0.1:{silent.getsockname()[1]}"]}, "scouting": {"multicast": {"enabled": False}},
            "transport": {"auth": {"usrpwd": {"user": "operator", "password": "operator-secret"}},
                          "unicast": {"open_timeout": 1000}}}))  # Zenoh's own wait for the handshake: 1 s
        with Client("x", config_file=str(cfg), timeout_s=2.0) as c, pytest.raises(ClientError) as err:
            c.status()
    assert err.value.code == "no_daemon", err.value
