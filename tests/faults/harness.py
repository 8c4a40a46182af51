"""The fault tests' harness. ``RunningDaemon`` (tests/integration/conftest.py, loaded by its path
next to this file, whatever the rootdir or import mode) extended with what the fault tests need:
every event kept with its arrival time, raw queries that report every reply (or none), bounded
polls of the sim's output register, of status and of notify lines, and loop processes stopped
with SIGSTOP always continued at teardown."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import yaml

if str(Path(__file__).resolve().parent.parent) not in sys.path:  # tests/: the shared loader
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from integration_conftest import load as _integration_conftest  # noqa: E402

_it = _integration_conftest()
RunningDaemon = _it.RunningDaemon
free_port = _it.free_port
PIEZOD = _it.PIEZOD


class Reply:
    """One Zenoh reply: ok (an ordinary reply) or not (reply_err); doc: its JSON, or None if not JSON."""

    def __init__(self, reply) -> None:
        self.ok = reply.ok is not None
        self.raw = (reply.ok if self.ok else reply.err).payload.to_bytes()
        try:
            self.doc = json.loads(self.raw)
        except ValueError:
            self.doc = None

    def __repr__(self) -> str:
        return f"Reply(ok={self.ok}, {self.doc if self.doc is not None else self.raw[:200]!r})"


class FaultDaemon(RunningDaemon):
    def __init__(self, config: dict | None = None, **kw) -> None:
        self.all_events: list[tuple[float, dict]] = []  # (monotonic arrival time, event), every one
        self._ev_lock = threading.Condition()
        self.stopped_pids: set[int] = set()
        super().__init__(config, **kw)
        try:
            self.sub_all = self.session.declare_subscriber(f"piezod/{self.axis}/events", self._record)
        except BaseException:
            self.close()  # a daemon whose start failed must not run on beside the next tests
            raise

    def _record(self, sample) -> None:
        doc = json.loads(sample.payload.to_bytes())
        with self._ev_lock:
            self.all_events.append((time.monotonic(), doc))
            self._ev_lock.notify_all()

    def wait_notify(self, line: str, timeout_s: float, after: float | None = None) -> float:
        """RunningDaemon.wait_notify, which also gives up as soon as the daemon has exited (a start
        that fails is reported at once, not after the 90 s start timeout)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return super().wait_notify(line, max(0.0, min(0.5, deadline - time.monotonic())), after)
            except AssertionError:
                if time.monotonic() >= deadline:
                    raise AssertionError(f"no {line!r} from piezod within {timeout_s} s; log:\n"
                                         f"{self.log_text()[-3000:]}") from None
                if self.proc.poll() is not None:
                    raise AssertionError(f"piezod exited with {self.proc.returncode} before {line!r}; log:\n"
                                         f"{self.log_text()[-3000:]}") from None

    def key(self, leaf: str) -> str:
        return f"piezod/{self.axis}/{leaf}"

    # -- queries ---------------------------------------------------------------------------
    def query(self, leaf: str, payload: bytes | str | dict | None = None, timeout_s: float = 10.0,
              session=None) -> list[Reply]:
        """Every reply to one query (none when the daemon did not answer within timeout_s)."""
        if isinstance(payload, dict):
            payload = json.dumps(payload).encode()
        elif isinstance(payload, str):
            payload = payload.encode()
        s = session or self.session
        return [Reply(r) for r in s.get(self.key(leaf), payload=payload, timeout=timeout_s)]

    def ask(self, leaf: str, payload=None, timeout_s: float = 10.0) -> Reply:
        """The one reply to a query; fails when there is none or more than one."""
        replies = self.query(leaf, payload, timeout_s)
        assert len(replies) == 1, f"{leaf}: {replies}; log:\n{self.log_text()[-2000:]}"
        return replies[0]

    def refused(self, leaf: str, payload, timeout_s: float = 10.0) -> dict:
        """A refusal: an error reply carrying piezod's JSON with ok false."""
        r = self.ask(leaf, payload, timeout_s)
        assert not r.ok and r.doc is not None and r.doc["ok"] is False, r
        return r.doc

    def run(self, trajectory: dict, start_at: float | None = None) -> dict:
        doc = {"schema": 1, "trajectory": trajectory}
        if start_at is not None:
            doc["start_at"] = start_at
        r = self.ask("run", doc, timeout_s=30.0)
        assert r.ok and r.doc["ok"], r
        return r.doc

    def put_setpoint(self, payload: bytes | str | dict) -> None:
        self.session.put(self.key("setpoint"), json.dumps(payload) if isinstance(payload, dict) else payload)

    # -- waiting ---------------------------------------------------------------------------
    def events_of(self, pred, after: float = -1.0) -> list[dict]:
        with self._ev_lock:
            return [e for t, e in self.all_events if t > after and pred(e)]

    def wait_for_event(self, pred, timeout_s: float = 20.0, after: float = -1.0) -> tuple[float, dict]:
        """The first event received after ``after`` (monotonic) for which pred holds: (arrival, event)."""
        deadline = time.monotonic() + timeout_s
        with self._ev_lock:
            while True:
                hit = next(((t, e) for t, e in self.all_events if t > after and pred(e)), None)
                if hit is not None:
                    return hit
                left = deadline - time.monotonic()
                if left <= 0:
                    kinds = [e["kind"] for _, e in self.all_events[-20:]]
                    raise AssertionError(f"no matching event within {timeout_s} s; last events {kinds}; "
                                         f"log:\n{self.log_text()[-3000:]}")
                self._ev_lock.wait(left)

    def poll(self, fn, timeout_s: float = 10.0, period_s: float = 0.002, what: str = "condition"):
        """fn() until it returns something true, at most timeout_s: returns (value, monotonic time)."""
        deadline = time.monotonic() + timeout_s
        while True:
            v = fn()
            if v:
                return v, time.monotonic()
            if time.monotonic() > deadline:
                raise AssertionError(f"{what} not reached within {timeout_s} s (last {v!r}); "
                                     f"log:\n{self.log_text()[-3000:]}")
            time.sleep(period_s)

    def wait_output(self, voltage_v: float, timeout_s: float = 10.0) -> float:
        """Poll the sim's output register until it holds voltage_v; returns when (monotonic)."""
        return self.poll(lambda: self.output()["voltage_v"] == voltage_v, timeout_s, 0.0005,
                         f"output register at {voltage_v} V")[1]

    def wait_output_live(self, timeout_s: float = 10.0) -> float:
        """Poll until the register holds a non-zero voltage (a run is driving the plate)."""
        return self.poll(lambda: self.output()["voltage_v"] != 0.0 and self.output()["voltage_v"], timeout_s,
                         0.001, "a non-zero output")[0]

    def status_lines(self, after: float = -1.0) -> list[str]:
        with self.cond:
            return [line for t, m in self.messages if t > after for line in m.split("\n")
                    if line.startswith("STATUS=")]

    def wait_status_line(self, prefix: str, timeout_s: float = 10.0, after: float = -1.0) -> str:
        return self.poll(lambda: next((s for s in self.status_lines(after) if s.startswith(prefix)), None),
                         timeout_s, 0.005, f"a notify line {prefix!r}")[0]

    # -- the loop process ------------------------------------------------------------------
    def loop_pid(self) -> int:
        return int(self.status()["loop"]["pid"])

    def stop_loop(self) -> tuple[int, float]:
        pid = self.loop_pid()
        self.stopped_pids.add(pid)
        os.kill(pid, signal.SIGSTOP)
        return pid, time.monotonic()

    def cont_loop(self, pid: int) -> float:
        t = time.monotonic()
        os.kill(pid, signal.SIGCONT)
        self.stopped_pids.discard(pid)
        return t

    def close(self) -> None:
        for pid in self.stopped_pids:  # a stopped loop would outlive its daemon: let it see the parent gone
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
        try:
            self.sub_all.undeclare()
        except Exception:  # noqa: BLE001
            pass
        super().close()


def vm_hwm_kb(pid: int) -> int:
    """Peak resident set size [kB] of a process (VmHWM)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmHWM for pid {pid}")


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def write_config(path: Path, cfg: dict) -> Path:
    path.write_text(yaml.safe_dump(cfg))
    return path
