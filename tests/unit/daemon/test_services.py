"""Each of the daemon's services, in-process (tests/unit/daemon/conftest.py: a real link and engine
ticked by a thread, piezod.testing's recording driver): the run service's one decision, the
refusal of a run that cannot be recorded, the profile service's snapshot, the calibration's end
event, the status document, the events' fan-out."""

from __future__ import annotations

import multiprocessing
import os
import threading

import pytest

from piezod.bus.codec import RequestError
from piezod.daemon.events import Events
from piezod.daemon.profiles import AxisSetup
from piezod.runtime.states import Refusal, State
from piezod.runtime.supervisor import Ev, Situation, step

TRAPEZOID = {"kind": "trapezoid", "duration_s": 0.05}


# -- runs: one decision ------------------------------------------------------------------------------
def test_busy_reason_is_the_supervisors_own_decision_in_each_state(services):
    s = services()
    st = State(s.loop.d.status().state)
    assert st is State.IDLE and s.runs.busy_reason() is None
    acc = s.runs.submit({"kind": "trapezoid", "duration_s": 5.0})
    s.wait_event(lambda e: e["kind"] == "run_started" and e["run_id"] == acc["run_id"])
    busy = s.runs.busy_reason()
    expected = step(Situation(State.RUNNING), Ev.RUN).refusal
    assert expected is Refusal.BUSY and busy is not None and busy.code == "busy"
    assert "the daemon is running" in busy.message
    with pytest.raises(RequestError) as exc:  # the submit path asks the same question first
        s.runs.submit(TRAPEZOID)
    assert exc.value.code == "busy"
    s.loop.estop()
    s.wait_event(lambda e: e["kind"] == "state" and e["to"] == "fault")
    assert step(Situation(State.FAULT), Ev.RUN).refusal is Refusal.IN_FAULT
    assert s.runs.busy_reason().code == "in_fault"
    assert [r.run_id for r in s.registry.all()] == [acc["run_id"]]  # the refused ones were never registered


def test_a_run_that_cannot_be_recorded_is_refused_before_the_loop_hears_of_it(services, tmp_path):
    from piezod.runlog.index import RunIndex

    s = services({"rerun": {"enabled": True, "min_free_mb": 1e12}})  # more free space than any disk has
    s.runs.index = RunIndex(tmp_path / "runs", "u")
    with pytest.raises(RequestError) as exc:
        s.runs.submit(TRAPEZOID)
    assert exc.value.code == "unrecordable" and "min_free_mb" in exc.value.message
    assert s.registry.all() == [] and s.runs.index.runs() == []  # nothing registered, nothing in the index
    assert s.loop.d.status().armed == 0 and State(s.loop.d.status().state) is State.IDLE


def test_a_run_refused_by_the_loop_is_withdrawn_from_the_index(services, tmp_path):
    from piezod.runlog.index import RunIndex

    s = services({"rerun": {"enabled": True, "min_free_mb": 0}})
    s.runs.index = RunIndex(tmp_path / "runs", "u")
    acc = s.runs.submit({"kind": "trapezoid", "duration_s": 5.0})
    s.wait_event(lambda e: e["kind"] == "run_started" and e["run_id"] == acc["run_id"])
    # the daemon's pre-check passes on a stale status: the loop's own decision refuses, the line is taken back
    real = s.runs.busy_reason
    s.runs.busy_reason = lambda what="run": None  # as if the status read were a tick old
    try:
        with pytest.raises(RequestError) as exc:
            s.runs.submit(TRAPEZOID)
    finally:
        s.runs.busy_reason = real
    assert exc.value.code == "busy"
    assert [r["run_id"] for r in s.runs.index.runs()] == [acc["run_id"]]  # the refused run never was


# -- profiles: one snapshot ----------------------------------------------------------------------------
def test_the_setup_is_one_frozen_snapshot_replaced_whole(services):
    s = services()
    setup = s.profiles.setup
    assert isinstance(setup, AxisSetup)
    with pytest.raises(AttributeError):
        setup.profiles = {}  # frozen: a reader's snapshot never changes under it
    other = AxisSetup.build(setup.cfg.model_copy(update={"profile": "sim-twin"}))
    seen: set[tuple[str, float]] = set()
    stop = threading.Event()

    def reader():
        while not stop.is_set():
            snap = s.profiles.setup
            seen.add((snap.profile.name, snap.primary_limits.position_max_nm))

    th = threading.Thread(target=reader)
    th.start()
    for _ in range(200):
        s.profiles.setup = other if s.profiles.setup is setup else setup
    stop.set()
    th.join()
    pairs = {(setup.profile.name, setup.primary_limits.position_max_nm),
             (other.profile.name, other.primary_limits.position_max_nm)}
    assert seen <= pairs and setup.profile.name != other.profile.name  # never one profile's limits with another


def test_profile_use_of_a_missing_profile_restarts_nothing_and_keeps_the_setup(services):
    s = services()
    out = s.profiles.request("list", None, s.runs.idle, lambda new, old: None)
    assert out["running"] == "lab-plate" and out["profiles"] == []
    before = s.profiles.setup
    restarts: list = []
    with pytest.raises(RequestError) as exc:
        s.profiles.request("use", "nope", s.runs.idle, lambda new, old: restarts.append(new))
    assert exc.value.code == "no_such_profile" and "'nope'" in exc.value.message
    assert restarts == [] and s.profiles.setup is before


# -- calibration: an event whatever ends it --------------------------------------------------------
class Req:
    range_v = None
    cycles = 1
    points = 50
    rate_hz = 1000.0
    seed = 0


def test_a_shutdown_during_the_collection_ends_the_calibration_with_its_event(services, tmp_path):
    from piezod.runlog.index import RunIndex

    s = services({"rerun": {"enabled": True, "min_free_mb": 0}})
    s.runs.index = RunIndex(tmp_path / "runs", "u")
    acc = s.calibration.start(Req())
    assert s.status.document()["calibration"]["phase"] == "collecting"
    snap = s.calibration.snapshot()
    snap["phase"] = "tampered"
    assert s.calibration.snapshot()["phase"] == "collecting"  # a copy: status cannot change it
    s.calibration.stop("the daemon is shutting down (SIGTERM or SIGINT)")  # returns once the event is out
    ends = [e for e in s.published if e["kind"].startswith("calibration_") and e["run_id"] == acc["run_id"]]
    assert [e["kind"] for e in ends] == ["calibration_cancelled"]
    assert "shutting down" in ends[0]["text"]
    assert s.calibration.snapshot() is None
    with pytest.raises(RequestError) as exc:  # none starts while the daemon stops
        s.calibration.start(Req())
    assert exc.value.code == "busy"


def test_a_calibration_whose_recording_stopped_fails_and_says_so(services, tmp_path):
    from piezod.runlog.index import RunIndex

    s = services({"rerun": {"enabled": True, "min_free_mb": 0}})
    s.runs.index = RunIndex(tmp_path / "runs", "u")
    acc = s.calibration.start(Req())
    s.wait_event(lambda e: e["kind"] == "run_finished" and e["run_id"] == acc["run_id"])
    s.calibration.on_logged(acc["run_id"], "stopped at 0.010 s: 0 MB free")  # what the logger reports
    end = s.wait_event(lambda e: e["kind"].startswith("calibration_") and e["run_id"] == acc["run_id"])
    assert end["kind"] == "calibration_failed" and "recording is not complete" in end["text"]
    assert "stopped at 0.010 s" in end["text"]


# -- status and events -------------------------------------------------------------------------------
def test_the_status_document_reads_one_snapshot_of_each_service(services):
    s = services()
    doc = s.status.document()
    assert doc["state"] == "idle" and doc["fault"] is None and doc["calibration"] is None
    assert doc["profile"] == s.profiles.setup.profile.name and doc["loop"]["alive"]
    assert doc["limits"]["position_nm"] == [s.profiles.setup.primary_limits.position_min_nm,
                                            s.profiles.setup.primary_limits.position_max_nm]
    s.loop.dead, s.loop.dead_status = True, {"why": "test", "recovery": "output brought to 0 V", "voltage_v": 0.0,
                                             "recovery_s": 0.0}
    doc = s.status.document()
    assert doc["state"] == "fault" and doc["fault"]["code"] == "loop_died" and doc["fault"]["why"] == "test"
    assert s.status.line().startswith("fault: test")
    s.loop.dead = False


def test_a_failing_listener_does_not_stop_the_others_and_warnings_are_rate_limited():
    ev = Events(period_s=60.0)
    got: list[dict] = []

    def broken(doc):
        raise RuntimeError("a broken listener")

    ev.listen(broken)
    ev.listen(got.append)
    ev.publish({"kind": "x"})
    assert got == [{"kind": "x"}]
    for _ in range(5):
        ev.warn("disk", "low")
    assert [d["kind"] for d in got[1:]] == ["warning"]  # one a period; the rest counted
    assert ev.warnings.admit("disk") is None


def test_a_pipe_closed_under_its_reader_still_lets_the_recovery_drive_the_output_safe(services):
    """The serve thread and an estop's recovery both drain the loop's pipe; when both met its end
    at once its descriptor was closed twice, and the second close's EBADF ended the recovery before
    the output was driven safe (a fresh-clone run's estop of a stopped loop answered ``internal:
    OSError: [Errno 9] Bad file descriptor``). Here the descriptor is closed under the reader, as
    the other thread's close left it."""
    s = services()
    reader, writer = multiprocessing.Pipe(duplex=False)
    writer.close()
    os.close(reader.fileno())  # the other thread's close
    s.loop.conn = reader
    driven: list[bool] = []
    s.loop.safe_outputs = lambda: driven.append(True) or [0.0]
    s.loop.on_death("the loop did not acknowledge estop within 0.25 s; it was killed")
    assert driven == [True]
    assert s.loop.dead and s.loop.dead_status["voltage_v"] == 0.0
    assert any(e["kind"] == "output_safe" and e["voltage_v"] == 0.0 for e in s.published), s.published
    assert any(e["kind"] == "state" and e.get("to") == "fault" for e in s.published)
    assert reader.closed
    s.loop.drain_messages()  # and again, from the serve thread: nothing left to read, no error
