"""piezod.client and piezoctl against replies that are not piezod's: Zenoh's own "Timeout", text,
non-JSON errors, nothing at all. A stand-in peer on loopback answers (or not) on an axis's keys."""

import json
import socket
import threading

import pytest
import zenoh

from piezod.bus.session import open_session
from piezod.cli import piezoctl
from piezod.client import Client, ClientError

AXIS = "fake"
TIMEOUT_S = 0.5


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def peer():
    """A Zenoh peer serving piezod/fake/*: status never answers (Zenoh times the query out), runs
    answers text, cmd an error that is not JSON, run a piezod refusal."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    session = open_session([endpoint])
    held = []

    def serve(q, reply):
        for query in q:
            if reply is None:
                held.append(query)  # never answered, never dropped: Zenoh replies "Timeout"
            else:
                with query:
                    reply(query)

    refusal = {"schema": 1, "ok": False, "code": "trajectory", "field": "trajectory.high_nm", "message": "too high"}
    handlers = {
        "status": None,
        "runs": lambda q: q.reply(q.key_expr, b"<html>not json</html>"),
        "cmd": lambda q: q.reply_err(b"queue full"),
        "run": lambda q: q.reply_err(json.dumps(refusal).encode()),
        "alive": lambda q: q.reply(q.key_expr, b"[1, 2]"),  # JSON, not an object
    }
    queryables = []
    for leaf, fn in handlers.items():
        q = session.declare_queryable(f"piezod/{AXIS}/{leaf}")
        queryables.append(q)
        threading.Thread(target=serve, args=(q, fn), daemon=True).start()
    yield endpoint
    session.close()


def test_zenohs_timeout_reply_is_reported_as_no_answer(peer):
    with Client(AXIS, [peer], timeout_s=TIMEOUT_S) as c, pytest.raises(ClientError) as err:
        c.status()
    assert err.value.code == "timeout"
    assert f"no answer from piezod/{AXIS}/status within {TIMEOUT_S:g} s" in str(err.value)
    assert "Expecting value" not in str(err.value)


def test_text_and_non_json_errors_are_shown_as_they_are(peer):
    with Client(AXIS, [peer], timeout_s=TIMEOUT_S) as c:
        with pytest.raises(ClientError) as err:
            c.runs()
        assert err.value.code == "bad_reply" and "<html>not json</html>" in str(err.value)
        with pytest.raises(ClientError) as err:
            c.stop()
        assert err.value.code == "error" and "queue full" in str(err.value)
        with pytest.raises(ClientError) as err:
            c.request("alive")
        assert err.value.code == "bad_reply"
        with pytest.raises(ClientError) as err:  # piezod's own refusals keep their code and field
            c.run({"kind": "square"})
        assert (err.value.code, err.value.field, err.value.message) == ("trajectory", "trajectory.high_nm", "too high")


def test_nothing_serving_a_key_is_no_daemon(peer):
    with Client("nobody", [peer], timeout_s=TIMEOUT_S) as c, pytest.raises(ClientError) as err:
        c.status()
    assert err.value.code == "no_daemon" and "piezod/nobody/status" in str(err.value)


def test_a_non_finite_setpoint_is_refused_by_the_client(peer):
    with Client(AXIS, [peer], timeout_s=TIMEOUT_S) as c:
        for bad in (float("nan"), float("inf"), "50", True):
            with pytest.raises(ClientError) as err:
                c.setpoint(bad)
            assert err.value.field == "position_nm"
        c.setpoint(12)  # a put: nobody listens, nothing to answer


def test_piezoctl_says_no_answer_instead_of_a_json_error(peer, capsys):
    code = piezoctl.main(["--axis", AXIS, "--connect", peer, "--timeout", str(TIMEOUT_S), "status"])
    err = capsys.readouterr().err
    assert code == 1
    assert f"piezoctl: timeout: no answer from piezod/{AXIS}/status within {TIMEOUT_S:g} s" in err
    assert "Expecting value" not in err and "JSON" not in err


def test_piezoctl_shows_a_raw_error_reply(peer, capsys):
    code = piezoctl.main(["--axis", AXIS, "--connect", peer, "--timeout", str(TIMEOUT_S), "stop"])
    err = capsys.readouterr().err
    assert code == 1 and "queue full" in err and "Expecting value" not in err


def test_zenoh_is_what_the_fake_says_it_is():
    """The stand-in's premise, checked on this Zenoh: an unanswered query ends in an error reply
    whose payload is the text "Timeout" (not JSON)."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with open_session([endpoint]) as server, open_session(None, [endpoint]) as client:
        held = []
        q = server.declare_queryable("probe/q")
        threading.Thread(target=lambda: held.extend(q), daemon=True).start()
        import time

        time.sleep(0.3)
        replies = list(client.get("probe/q", timeout=0.3))
        assert len(replies) == 1 and replies[0].err is not None
        assert replies[0].err.payload.to_bytes() == b"Timeout"
        assert isinstance(replies[0].err.payload, zenoh.ZBytes)
