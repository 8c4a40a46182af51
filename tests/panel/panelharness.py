"""Helpers of tests/panel (and tools/bench/bench_panel.py): a real piezod on the sim
(tests/integration/conftest.py's RunningDaemon, loaded by its path) and a real panel process
(``python -m piezod.panel``, i.e. piezod-panel) on ports of their own, tied to this process
(piezod.testing.tied_popen): a killed pytest leaves neither behind."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

from piezod.testing import tied_popen

if str(Path(__file__).resolve().parent.parent) not in sys.path:  # tests/: the shared loader
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from integration_conftest import load as _integration_conftest  # noqa: E402

_it = _integration_conftest()
RunningDaemon = _it.RunningDaemon
free_port = _it.free_port
daemon_factory = _it.daemon_factory

PANEL_START_S = 60.0
# 1 kHz on a shared 2-core machine with a browser beside it: a stall must not fault these tests
DAEMON_CONFIG = {"rate_hz": 1000.0, "safety": {"max_gap_s": 2.0, "max_error_nm": None},
                 "supervision": {"loop_dead_s": 10.0}}


def wait_for(pred, what: str, timeout_s: float = 30.0, every_s: float = 0.05):
    """pred()'s first truthy value, polled until a deadline (never a fixed sleep)."""
    deadline = time.monotonic() + timeout_s
    last = None
    while True:
        try:
            value = pred()
        except Exception as exc:  # noqa: BLE001  (e.g. a page element not drawn yet)
            value, last = None, exc
        if value:
            return value
        assert time.monotonic() < deadline, f"{what}: not within {timeout_s} s (last error: {last!r})"
        time.sleep(every_s)


class Panel:
    def __init__(self, daemons, log_dir: Path, extra: list[str] | None = None) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}/"
        argv = [sys.executable, "-m", "piezod.panel", "--port", str(self.port), "--viewer-port", str(free_port())]
        for d in daemons:
            argv += ["--connect", d.endpoint, "--axis", d.axis]
        self.log_path = log_dir / f"panel-{self.port}.log"
        self.log = self.log_path.open("w")
        self.proc = tied_popen(argv + list(extra or []), stdout=self.log, stderr=subprocess.STDOUT)
        wait_for(self._up, "the panel answers", PANEL_START_S, 0.1)

    def _up(self) -> bool:
        assert self.proc.poll() is None, f"the panel exited {self.proc.returncode}: {self.log_path.read_text()}"
        return bool(self.info())

    def info(self) -> dict:
        with urllib.request.urlopen(self.url + "api/info", timeout=2) as r:
            return json.loads(r.read())

    def post(self, path: str, doc: dict | None = None, header: bool = True) -> tuple[int, dict]:
        req = urllib.request.Request(self.url + path.lstrip("/"), data=json.dumps(doc or {}).encode(), method="POST",
                                     headers={"Content-Type": "application/json",
                                              **({"X-Piezod-Panel": "1"} if header else {})})
        try:
            with urllib.request.urlopen(req, timeout=10) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as exc:
            return exc.code, json.loads(exc.read() or b"{}")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)

    def close(self) -> None:
        self.kill()
        self.log.close()


