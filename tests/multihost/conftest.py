"""The multihost harness: a lab of network namespaces (netns.py), the shipped lab deployment
(tools/zenoh/lab: TLS certificates from its make-certs.sh, its router, daemon and client configs
with the lab's paths and the router's address filled in), the router (piezod-router, Zenoh's
router), daemons on their hosts (real piezod processes, ready by systemd's notify protocol) and
client agents on theirs (agent.py: piezod.client driven over stdin/stdout).

Every test here carries the ``multihost`` marker; where namespaces cannot be made (no root, no
iproute2) they skip and say why."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import pytest
import yaml

from piezod.testing import tied_run

sys.path.insert(0, str(Path(__file__).parent))
from netns import Lab  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
LAB_CONFIGS = ROOT / "tools" / "zenoh" / "lab"
BIN = Path(sys.executable).parent
START_TIMEOUT_S = 90.0
ROUTER_HOST = "router"


def pytest_collection_modifyitems(items):
    """Every test here is ``multihost``, and in one xdist group: one lab at a time (each runs a
    router, daemons and agents: two at once on a small machine starve each other's loops)."""
    here = Path(__file__).parent
    for item in items:
        if Path(str(item.fspath)).parent == here:
            item.add_marker(pytest.mark.multihost)
            item.add_marker(pytest.mark.xdist_group("multihost"))


class Router:
    def __init__(self, lab: Lab, config: Path) -> None:
        self.lab, self.config = lab, config
        self.proc = None
        self.starts = 0

    def start(self) -> None:
        self.starts += 1
        self.log = self.config.parent / f"router-{self.starts}.log"
        self.proc = self.lab.popen(ROUTER_HOST, [str(BIN / "piezod-router"), str(self.config)],
                                   stdout=subprocess.PIPE, stderr=self.log.open("w"), text=True)
        line = self.proc.stdout.readline()  # "piezod-router: routing on …" once it listens
        assert "routing on" in line, f"the router did not start: {line!r} {self.log.read_text()[-2000:]}"

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()


class HostDaemon:
    """piezod on a lab host, with the lab's daemon.json5; the test talks to it through agents."""

    def __init__(self, lab: Lab, host: str, zenoh_config: Path, config: dict, base: Path) -> None:
        self.dir = base / f"daemon-{host}"
        self.dir.mkdir()
        self.host = host
        self.axis = config.get("stage") or config.get("axis") or "x"
        cfg = {"runs_dir": str(self.dir / "runs"), **config}
        if cfg.get("driver", "sim") == "sim" and not cfg.get("axes"):
            cfg.setdefault("driver_config", {})["state_file"] = str(self.dir / "sim-output.bin")
        self.config_path = self.dir / "piezod.yaml"
        self.config_path.write_text(yaml.safe_dump(cfg))
        self.notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.notify.bind(str(self.dir / "notify"))  # a path socket: the file system is shared across hosts
        self.notify.settimeout(START_TIMEOUT_S)
        env = {**os.environ, "NOTIFY_SOCKET": str(self.dir / "notify"), "WATCHDOG_USEC": "2000000"}
        self.log_path = self.dir / "piezod.log"
        self.proc = lab.popen(host, [str(BIN / "piezod"), "--config", str(self.config_path),
                                     "--zenoh-config", str(zenoh_config)],
                              env=env, stdout=self.log_path.open("w"), stderr=subprocess.STDOUT)
        deadline = time.monotonic() + START_TIMEOUT_S
        seen = ""
        while "READY=1" not in seen.split("\n"):
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise AssertionError(f"piezod on {host} not ready: {self.log_path.read_text()[-3000:]}")
            try:
                seen = self.notify.recv(4096).decode()
            except TimeoutError:
                continue
        self.notify.close()

    def terminate(self, timeout_s: float = 10.0) -> int:
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=timeout_s)

    def log(self) -> str:
        return self.log_path.read_text()


class AgentError(AssertionError):
    def __init__(self, answer: dict) -> None:
        super().__init__(f"{answer.get('code')}: {answer.get('error')}")
        self.code, self.error = answer.get("code"), answer.get("error")


class Agent:
    """A client process on a lab host (agent.py); ``call(op, **kw)`` returns its result or raises
    AgentError with the client's error code."""

    def __init__(self, lab: Lab, host: str) -> None:
        self.host = host
        self.proc = lab.popen(host, [sys.executable, str(Path(__file__).parent / "agent.py")],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        self.lock = threading.Lock()
        assert json.loads(self.proc.stdout.readline())["result"] == "ready"

    def try_call(self, op: str, **kw) -> dict:
        with self.lock:
            self.proc.stdin.write(json.dumps({"op": op, **kw}) + "\n")
            self.proc.stdin.flush()
            line = self.proc.stdout.readline()
        if not line:
            raise AssertionError(f"the agent on {self.host} died (exit {self.proc.poll()})")
        return json.loads(line)

    def call(self, op: str, **kw):
        answer = self.try_call(op, **kw)
        if not answer["ok"]:
            raise AgentError(answer)
        return answer["result"]


class Deployment:
    """The lab deployment of tools/zenoh/lab on a Lab: certificates, configs, router, daemons, agents."""

    def __init__(self, lab: Lab, base: Path) -> None:
        self.lab, self.base = lab, base
        self.router_ip = lab.add_host(ROUTER_HOST)
        self.zdir = base / "zenoh"
        r = tied_run(["sh", str(LAB_CONFIGS / "make-certs.sh"), str(self.zdir), "router.lab.example",
                            self.router_ip], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        shutil.copy(LAB_CONFIGS / "credentials.txt", self.zdir / "credentials.txt")
        for name in ("router", "daemon", "operator", "viewer"):
            self.render(name)
        self.router = Router(lab, self.zdir / "router.json5")
        self.daemons: list[HostDaemon] = []
        self.agents: list[Agent] = []

    def render(self, name: str, text: str | None = None, out: str | None = None) -> Path:
        """A shipped config with the lab's paths and the router's address (or ``text`` instead)."""
        text = (LAB_CONFIGS / f"{name}.json5").read_text() if text is None else text
        text = text.replace("/etc/piezod/zenoh/", f"{self.zdir}/").replace("router.lab.example", self.router_ip)
        path = self.zdir / f"{out or name}.json5"
        path.write_text(text)
        return path

    def config(self, name: str) -> Path:
        return self.zdir / f"{name}.json5"

    def host(self, name: str) -> str:
        return self.lab.hosts.get(name) or self.lab.add_host(name)

    def daemon(self, host: str, config: dict) -> HostDaemon:
        self.host(host)
        d = HostDaemon(self.lab, host, self.config("daemon"), config, self.base)
        self.daemons.append(d)
        return d

    def agent(self, host: str, **sessions: str) -> Agent:
        """An agent on host with sessions opened: name=role (operator, viewer or a rendered config)."""
        self.host(host)
        a = Agent(self.lab, host)
        self.agents.append(a)
        for session, role in sessions.items():
            a.call("open", session=session, config=str(self.config(role)))
        return a


@pytest.fixture
def deployment():
    why = Lab.unavailable()
    if why is not None:
        pytest.skip(f"no network namespaces here: {why}")
    base = Path(tempfile.mkdtemp(prefix="pzmh-"))
    lab = Lab()
    try:
        yield Deployment(lab, base)
    finally:
        lab.close()
        shutil.rmtree(base, ignore_errors=True)


def daemon_config(axis: str, **extra) -> dict:
    """A simulated axis as the multihost tests run it: several daemons, a router and agents share 2
    cores, so the loop's timing limits are loose (the tests are about the network, not timing)."""
    cfg = {"axis": axis, "safety": {"max_gap_s": 2.0, "max_error_nm": None},
           "supervision": {"loop_dead_s": 10.0}}
    cfg.update(extra)
    return cfg


def wait_for(pred, timeout_s: float, what: str, poll_s: float = 0.05):
    """Poll pred() until it returns something true; that value. (Waiting on a condition of another
    host's process: there is nothing to block on across the namespaces but the condition itself.)"""
    deadline = time.monotonic() + timeout_s
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout_s} s")
        time.sleep(poll_s)


def unique(prefix: str) -> str:
    return prefix + uuid.uuid4().hex[:6]
