"""A real piezod process on loopback: its own Zenoh port, a NOTIFY_SOCKET the test owns, a
config file written for the test, and a client session subscribed to its events."""

from __future__ import annotations

import contextlib
import json
import os
import queue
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

from piezod.bus.session import open_session
from piezod.testing import free_port, tied_popen

PIEZOD = Path(sys.executable).parent / "piezod"
START_TIMEOUT_S = 90.0
# In the parallel pass (an xdist worker) a test's daemon sleeps to each deadline instead of spinning
# its last 60 µs (realtime.spin_us 0, unless the test sets realtime itself): a spinning loop takes
# a fifth of a core from the tests beside it, for a lateness no test there measures. The serial
# pass, which measures timing, runs in pytest's own process and keeps the shipped spin.
QUIET_LOOP = {"realtime": {"spin_us": 0.0}} if os.environ.get("PYTEST_XDIST_WORKER") else {}


class RunningDaemon:
    def __init__(self, config: dict | None = None, watchdog_usec: int = 100_000, endpoint: str | None = None,
                 client_config: str | None = None, env: dict | None = None) -> None:
        """endpoint/client_config: when the daemon's Zenoh config file sets the endpoint and the
        test's own session needs credentials."""
        self.dir = Path(tempfile.mkdtemp(prefix="pzd-"))
        self.axis = "t" + uuid.uuid4().hex[:8]
        self.endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
        self.state_file = self.dir / "sim-output.bin"  # the sim's output register (piezod_sim.read_state)
        cfg = {"axis": self.axis, "zenoh": {"listen": [self.endpoint]}, "runs_dir": str(self.dir / "runs"),
               **QUIET_LOOP}
        cfg.update(config or {})
        self.axis = cfg["axis"]
        if cfg.get("driver", "sim") == "sim":
            cfg.setdefault("driver_config", {})["state_file"] = str(self.state_file)
        self.config_path = self.dir / "piezod.yaml"
        self.config_path.write_text(yaml.safe_dump(cfg))
        self.notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.notify.bind(str(self.dir / "notify"))
        env = {**os.environ, "NOTIFY_SOCKET": str(self.dir / "notify"), "WATCHDOG_USEC": str(watchdog_usec),
               **(env or {})}
        self.log = (self.dir / "piezod.log").open("w")
        # its own process group, tied to this process: if pytest dies the daemon gets SIGKILL, its
        # loop process sees it gone and goes safe, and the session's reaper ends what is left of the group
        self.proc = tied_popen([str(PIEZOD), "--config", str(self.config_path)], env=env, own_group=True,
                               stdout=self.log, stderr=subprocess.STDOUT)
        self.messages: list[tuple[float, str]] = []
        self.cond = threading.Condition()
        self.reader = threading.Thread(target=self._read_notify, daemon=True)
        self.reader.start()
        try:
            self.wait_notify("READY=1", START_TIMEOUT_S)
            self.session = open_session(connect=[self.endpoint], config_file=client_config)
            self.events: queue.Queue = queue.Queue()
            self.sub = self.session.declare_subscriber(f"piezod/{self.axis}/events",
                                                       lambda s: self.events.put(json.loads(s.payload.to_bytes())))
        except BaseException:
            # no fixture will close a daemon whose start failed: it must not run on beside the next tests
            RunningDaemon.close(self)
            raise

    def _read_notify(self) -> None:
        while True:
            try:
                data = self.notify.recv(4096)
            except OSError:
                return
            if not data:  # shut down by close(): end before the socket (and its number) is released
                return
            msg = data.decode()
            with self.cond:
                self.messages.append((time.monotonic(), msg))
                self.cond.notify_all()

    def wait_notify(self, line: str, timeout_s: float, after: float | None = None) -> float:
        """Wait for a notify datagram holding ``line`` received after ``after`` (monotonic time;
        default: any, from the start). Returns when it arrived."""
        after = -1.0 if after is None else after
        deadline = time.monotonic() + timeout_s

        def found():
            return next((t for t, m in self.messages if t > after and line in m.split("\n")), None)

        with self.cond:
            while (t := found()) is None:
                left = deadline - time.monotonic()
                if left <= 0 or not self.cond.wait(left):
                    if (t := found()) is not None:
                        return t
                    raise AssertionError(
                        f"no {line!r} from piezod within {timeout_s} s; log:\n{self.log_text()[-3000:]}")
            return t

    def output(self) -> dict:
        """What the sim's output register holds now: {voltage_v, time_s, position_nm}."""
        from piezod_sim import read_state

        return read_state(str(self.state_file))

    def log_text(self) -> str:
        self.log.flush()
        return (self.dir / "piezod.log").read_text()

    def get(self, leaf: str, doc: dict | bytes | None = None, timeout_s: float = 5.0) -> dict:
        payload = doc if isinstance(doc, bytes | type(None)) else json.dumps(doc).encode()
        for reply in self.session.get(f"piezod/{self.axis}/{leaf}", payload=payload, timeout=timeout_s):
            sample = reply.ok if reply.ok is not None else reply.err
            return json.loads(sample.payload.to_bytes())
        raise AssertionError(f"no reply on {leaf}")

    def cmd(self, name: str, timeout_s: float = 30.0) -> dict:
        """A command's reply. A reset starts a new loop process and answers once it loops: seconds
        on a busy machine (beside a CPU hog a reset's reply took over 5 s), so a command waits 30 s."""
        return self.get("cmd", {"schema": 1, "command": name}, timeout_s=timeout_s)

    def status(self) -> dict:
        return self.get("status")

    def wait_event(self, pred, timeout_s: float = 20.0) -> dict:
        """The first event (from now on) for which pred(event) holds."""
        while True:
            try:
                ev = self.events.get(timeout=timeout_s)
            except queue.Empty:
                raise AssertionError(f"no matching event within {timeout_s} s; status {self.status()}") from None
            if pred(ev):
                return ev

    def wait_fault(self, code: str, timeout_s: float = 30.0) -> dict:
        """Fault ``code`` now or later; then the output at the safe voltage. Returns the status."""
        st = self.status()
        if st["state"] != "fault":
            self.wait_event(lambda e: e["kind"] == "state" and e.get("to") == "fault", timeout_s)
        if self.status()["voltage_v"] != 0.0:
            self.wait_event(lambda e: e["kind"] == "output_safe", timeout_s)
        st = self.status()
        assert st["state"] == "fault" and st["fault"]["code"] == code, st
        return st

    def terminate(self, timeout_s: float = 15.0) -> int:
        """SIGTERM, then its exit status. 15 s: the systemd unit's TimeoutStopSec; the 2 s goal of
        a quiet machine is measured by bench_faults, not here (a busy machine is slower)."""
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=timeout_s)

    def close(self) -> None:
        try:
            self.sub.undeclare()
            self.session.close()
        except Exception:  # noqa: BLE001
            pass
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        # the reader must be out of recv() before the descriptor is closed: a recv that starts just
        # after close() would read from whatever socket takes the same number next — the next test
        # daemon's notify socket, whose READY=1 it would swallow
        with contextlib.suppress(OSError):
            self.notify.shutdown(socket.SHUT_RDWR)
        self.reader.join(timeout=5)
        self.notify.close()
        self.log.close()
        shutil.rmtree(self.dir, ignore_errors=True)


@pytest.fixture
def free_tcp_port():
    return free_port()


@pytest.fixture
def daemon_factory():
    made: list[RunningDaemon] = []

    def make(config: dict | None = None, **kw) -> RunningDaemon:
        d = RunningDaemon(config, **kw)
        made.append(d)
        return d

    yield make
    for d in made:
        d.close()
