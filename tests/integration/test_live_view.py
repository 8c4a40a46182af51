"""The live view (``rerun.live_url``) against a real Rerun gRPC server process: the rerun CLI of the
rerun-sdk wheel run headless as ``rerun --bind 127.0.0.1 --port P --save FILE`` — the very server
a viewer PC runs (``rerun --serve-grpc`` / the GUI listen the same way), which also writes what it
receives to FILE; the test reads that back with Rerun's own reader (piezod/runlog/read.py) and
finds the run's entities. The binary is started itself, not the ``.venv/bin/rerun`` wrapper script
(a Python process that would take the SIGKILL and leave the server running).

A viewer that is down or goes away never disturbs the loop or the file recording: the run
finishes, its telemetry has no gap, the logger kept going (the index has the run's end), the .rrd
has every tick. The loop's missed deadlines with a killed viewer are compared with a run without
one in the same test only against a bound a busy machine cannot break (the loop is a process of
its own; the precise comparison is ``tools/bench/bench_telemetry.py --live``)."""

from __future__ import annotations

import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from piezod.client import Client
from piezod.runlog import recorder
from piezod.runlog.read import read_run
from piezod.runlog.recorder import RunRecorder
from piezod.runlog.repair import repair_rrd, rerun_cli
from piezod.runtime.ring import COLUMNS
from piezod.testing import tied_popen

ENTITIES = ("position/measured", "position/setpoint", "error", "voltage", "hysteresis/z", "loop/lateness_us",
            "loop/compute_us")


def wait_for(pred, what: str, timeout_s: float = 30.0):
    deadline = time.monotonic() + timeout_s
    while True:
        value = pred()
        if value:
            return value
        assert time.monotonic() < deadline, f"{what}: not within {timeout_s} s"
        time.sleep(0.02)


class RerunServer:
    def __init__(self, port: int, save: Path) -> None:
        self.port, self.save = port, save
        self.log = (save.parent / f"rerun-{port}.log").open("w")
        self.proc = tied_popen([str(rerun_cli()), "--bind", "127.0.0.1", "--port", str(port), "--save",
                                str(save)], stdout=self.log, stderr=subprocess.STDOUT)
        wait_for(self._listening, "the rerun server listens")

    def _listening(self) -> bool:
        assert self.proc.poll() is None, f"rerun exited: {self.save.parent / f'rerun-{self.port}.log'}"
        try:
            socket.create_connection(("127.0.0.1", self.port), timeout=0.2).close()
            return True
        except OSError:
            return False

    @property
    def url(self) -> str:
        return f"rerun+http://127.0.0.1:{self.port}/proxy"

    def stop(self) -> None:
        """Ctrl-C: the server closes its file (with its footer). Beside a CPU hog it once ignored
        the Ctrl-C for more than 90 s (nothing in its log): then it is killed — the tests read its
        file as it is (repaired: the complete messages before the kill), after waiting for its
        last tick."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=20)
                repair_rrd(self.save, min_free_after_bytes=0)  # a message cut by the kill: the complete ones
        self.log.close()

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=20)
        self.log.close()


def logged(c: Client, run_id: str) -> dict:
    """The run's index entry once the logger closed its recording (it then has its ticks)."""
    return wait_for(lambda: next((e for e in c.runs() if e["run_id"] == run_id and e.get("ticks") is not None),
                                 None), f"run {run_id} logged")


def assert_complete(path: str, axis: str, ticks: int) -> None:
    """The .rrd holds every tick of the run, once, on every entity."""
    f = read_run(path)
    for entity in ENTITIES:
        np.testing.assert_array_equal(f.scalars[f"{axis}/{entity}"][0], np.arange(ticks), err_msg=entity)


def test_the_live_view_receives_the_run_and_the_file_is_complete(daemon_factory, tmp_path, free_tcp_port):
    server = RerunServer(free_tcp_port, tmp_path / "live.rrd")
    d = None
    try:
        d = daemon_factory({"rerun": {"live_url": server.url}})
        with Client(d.axis, connect=[d.endpoint]) as c:
            res = c.run_and_wait({"kind": "sine", "amplitude_nm": 50, "frequency_hz": 20, "duration_s": 0.3})
            entry = logged(c, res.run["run_id"])
        assert res.finished and entry["ticks"] == res.seq.size
        assert_complete(entry["file"], d.axis, res.seq.size)
        # the server saves as it receives: wait until the run's last tick is there, then close it
        tick = f"{d.axis}/position/setpoint"
        wait_for(lambda: server.save.exists() and _ticks(server.save, tick) == res.seq.size, "the live run arrived")
        log_text = d.log_text()
    finally:
        # the daemon first: its live stream still open, the server's Ctrl-C waited for it (> 20 s once,
        # on a busy machine)
        if d is not None:
            d.close()
        server.stop()
    live = read_run(server.save)
    assert live.recording_id == res.run["run_id"] and live.application_id == "piezod"
    for entity in ENTITIES:  # the run's entities, every tick, as the file has them
        np.testing.assert_array_equal(live.scalars[f"{d.axis}/{entity}"][0], np.arange(res.seq.size), err_msg=entity)
    np.testing.assert_array_equal(live.scalars[f"{d.axis}/position/setpoint"][2], res.telemetry["setpoint_nm"])
    assert f"{d.axis}/hysteresis/loop" in live.points and live.properties["trajectory"]["kind"] == "sine"
    assert any("started" in t for t in live.texts) and any("finished" in t for t in live.texts)
    assert "live view" not in log_text  # nothing to report


def _ticks(path: Path, entity: str) -> int:
    try:  # a file still being written: read what is complete (the reader scans a file without footer)
        return read_run(path).scalars[entity][0].size
    except (RuntimeError, KeyError, IndexError, OSError):
        return 0


def missed_during(c: Client, spec: dict, during=None):
    """Run spec; returns (result, missed deadlines during it). during(): run on a thread of its own
    once the telemetry shows the run under way (never in Zenoh's callback)."""
    before = c.status()["loop"]["missed"]
    if during is None:
        res = c.run_and_wait(spec)
    else:
        threads: list[threading.Thread] = []

        def progress(b):
            if not threads and b.n and b["state"][-1] == 1:  # the run is under way
                threads.append(threading.Thread(target=during, daemon=True))
                threads[0].start()

        res = c.run_and_wait(spec, on_progress=progress)
        assert threads
        threads[0].join(timeout=60)
    return res, c.status()["loop"]["missed"] - before


@pytest.mark.serial  # compares missed deadlines with and without a viewer
def test_a_viewer_killed_mid_run_leaves_the_loop_and_the_recording_alone(daemon_factory, tmp_path, free_tcp_port):
    spec = {"kind": "sine", "amplitude_nm": 50, "frequency_hz": 20, "duration_s": 3.0}
    # first the trajectory without a live viewer (that daemon stopped before the next one starts:
    # each run's loop has the machine to itself, as in the bench), then with one killed mid-run
    plain = daemon_factory()
    with Client(plain.axis, connect=[plain.endpoint], timeout_s=10) as c:
        res_plain, missed_plain = missed_during(c, spec)
        entry_plain = logged(c, res_plain.run["run_id"])
    assert plain.terminate(timeout_s=10) == 0
    server = RerunServer(free_tcp_port, tmp_path / "live.rrd")
    viewed = daemon_factory({"rerun": {"live_url": server.url}})
    tick = f"{viewed.axis}/position/setpoint"

    def kill_once_data_arrived():
        wait_for(lambda: server.save.exists() and _ticks(server.save, tick) > 0, "the live view got data")
        server.kill()

    with Client(viewed.axis, connect=[viewed.endpoint], timeout_s=10) as c:
        res_killed, missed_killed = missed_during(c, spec, during=kill_once_data_arrived)
        entry = logged(c, res_killed.run["run_id"])
        status = c.status()
    assert server.proc.returncode == -signal.SIGKILL and 0 < _ticks(server.save, tick) < res_killed.seq.size
    wait_for(lambda: f"live view {server.url} lost" in viewed.log_text(), "the daemon's log says the viewer went")
    # the run finished; run_and_wait's telemetry has no gap (concat raises TelemetryGap on one)
    assert res_killed.finished and np.array_equal(np.diff(res_killed.seq), np.ones(res_killed.seq.size - 1))
    # the logger kept going: the run's end is in the index and the .rrd has every tick
    assert entry["outcome"].startswith("finished") and entry["ticks"] == res_killed.seq.size
    assert_complete(entry["file"], viewed.axis, res_killed.seq.size)
    assert_complete(entry_plain["file"], plain.axis, res_plain.seq.size)
    assert status["state"] == "holding" and status["fault"] is None  # holding the run's last setpoint
    # missed deadlines: the loop is a process of its own, a dead viewer could only take CPU from it,
    # and a stall longer than safety.max_gap_s would have faulted the run (no fault, above). On two
    # noisy cores a run misses from 0 to a third of its ticks whatever the viewer does, so the bound
    # here only catches a loop starved for half the run; the precise comparison, interleaved in one
    # daemon, is the bench's (tools/bench/bench_telemetry.py --live)
    ticks = res_killed.run["ticks"]
    print(f"missed deadlines: without a viewer {missed_plain}, with one killed mid-run {missed_killed}, of {ticks}")
    assert missed_killed <= missed_plain + 0.5 * ticks, (missed_killed, missed_plain, ticks)


def test_a_viewer_that_is_not_there_from_the_start_is_reported_and_changes_nothing(daemon_factory, free_tcp_port):
    url = f"rerun+http://127.0.0.1:{free_tcp_port}/proxy"  # nothing listens there
    d = daemon_factory({"rerun": {"live_url": url}})
    with Client(d.axis, connect=[d.endpoint], timeout_s=10) as c:
        res = c.run_and_wait({"kind": "sine", "amplitude_nm": 50, "frequency_hz": 20, "duration_s": 1.0})
        t_end = time.monotonic()
        entry = logged(c, res.run["run_id"])
        logged_after_s = time.monotonic() - t_end
        status = c.status()
    assert res.finished and np.array_equal(np.diff(res.seq), np.ones(res.seq.size - 1))
    assert entry["outcome"].startswith("finished") and entry["ticks"] == res.seq.size
    assert_complete(entry["file"], d.axis, res.seq.size)
    assert status["state"] == "holding" and status["fault"] is None  # holding the run's last setpoint
    assert logged_after_s < 10  # no wait on the viewer: the recording closes as without one
    # it says so: in the daemon's log and in the run's own event log
    text = f"live view {url}: nothing listens"
    wait_for(lambda: text in d.log_text(), "the daemon's log names the viewer that is down")
    assert any(text in t for t in read_run(entry["file"]).texts)
    assert d.terminate(timeout_s=10) == 0  # and it stops as ever


def test_a_viewer_that_stops_reading_is_given_up_and_the_file_never_waits(tmp_path, free_tcp_port, monkeypatch):
    """SIGSTOP: the server's socket stays open but nothing reads it, so the live stream's flush
    would wait for ever; the live view gives it up after LIVE_FLUSH_TIMEOUT_S, on its own thread."""
    monkeypatch.setattr(recorder, "LIVE_FLUSH_TIMEOUT_S", 1.5)
    server = RerunServer(free_tcp_port, tmp_path / "live.rrd")
    rec = RunRecorder(tmp_path / "run.rrd", "stopped-viewer", "x", {}, 0.0, live_url=server.url)
    n, i = 5000, 0
    rng = np.random.default_rng(0)

    def write() -> None:
        nonlocal i
        cols = {c: rng.standard_normal(n) for c in COLUMNS}  # incompressible: the socket's buffers fill up
        cols["t_s"] = np.arange(i * n, (i + 1) * n) * 1e-4
        cols["error_nm"] = cols["position_nm"] - cols["setpoint_nm"]
        rec.write(cols)
        rec.flush()  # the file's flush: never held up by the live view (it would raise RecordingError)
        i += 1

    try:
        write()
        wait_for(lambda: server.save.exists() and _ticks(server.save, "x/error") > 0, "the live view got data")
        server.proc.send_signal(signal.SIGSTOP)
        deadline = time.monotonic() + 120
        while rec.live.down is None:  # the recorder goes on writing and flushing its file meanwhile,
            assert time.monotonic() < deadline, "the live view did not give up a viewer that stopped reading"
            write()  # a logger pass at most every 0.1 s (polling for the give-up between them)
            step = time.monotonic() + 0.1
            while rec.live.down is None and time.monotonic() < step:
                time.sleep(0.01)
        write()
        rec.close()
    finally:
        server.proc.send_signal(signal.SIGCONT)
        server.kill()
    assert "lost" in rec.live.down and rec.failed is None
    np.testing.assert_array_equal(read_run(tmp_path / "run.rrd").scalars["x/error"][0], np.arange(i * n))
    assert any("live view" in t and "lost" in t for t in read_run(tmp_path / "run.rrd").texts)
