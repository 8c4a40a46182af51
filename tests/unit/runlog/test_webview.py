"""The HTTP server that hands a run's files to Rerun's web viewer (piezod.runlog.webview): a real
server on 127.0.0.1 and real requests. It serves exactly the run's files and nothing else on the
disk, whatever path a careless or hostile peer asks for, and lets only pages served from this
machine read them across ports (CORS)."""

from __future__ import annotations

import http.client
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from piezod.runlog.webview import RecordingServer, local_origin, viewer_url


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    d = tmp_path_factory.mktemp("runs")
    rrd = d / "x-20261224T080000-0001.rrd"
    rrd.write_bytes(b"RRF2" + bytes(range(256)) * 40)
    fit = d / "x-20261224T080000-0001.fit.rrd"
    fit.write_bytes(b"fit")
    (d / "secret.txt").write_text("not part of the run")
    server = RecordingServer([rrd, fit])
    import threading

    t = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    t.start()
    yield server, rrd, fit
    server.shutdown()
    server.server_close()


def request(server: RecordingServer, method: str, path: str, headers: dict | None = None):
    c = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    try:
        c.request(method, path, headers=headers or {})
        r = c.getresponse()
        return r.status, dict(r.getheaders()), r.read()
    finally:
        c.close()


def test_the_runs_files_are_served_whole_at_their_names(served):
    server, rrd, fit = served
    assert server.urls() == [f"http://127.0.0.1:{server.port}/{rrd.name}", f"http://127.0.0.1:{server.port}/{fit.name}"]
    status, headers, body = request(server, "GET", "/" + rrd.name)
    assert status == 200 and body == rrd.read_bytes() and headers["Content-Length"] == str(rrd.stat().st_size)
    status, headers, body = request(server, "HEAD", "/" + fit.name)
    assert status == 200 and body == b"" and headers["Content-Length"] == "3"
    # a query string (a cache-buster a browser may add) still names the file
    assert request(server, "GET", f"/{fit.name}?t=1")[2] == b"fit"


@pytest.mark.parametrize("path", ["/", "/secret.txt", "/../secret.txt", "/%2e%2e/secret.txt", "//etc/passwd",
                                  "/x-20261224T080000-0001.rrd/", "/X-20261224T080000-0001.RRD", "/runs/",
                                  "/x-20261224T080000-0001.rrd%00", "*"])
def test_anything_else_is_a_404(served, path):
    server, _, _ = served
    status, _, body = request(server, "GET", path)
    assert status == 404 and b"not part of the run" not in body


def test_a_method_other_than_get_or_head_is_refused(served):
    server, rrd, _ = served
    for method in ("POST", "PUT", "DELETE"):
        status, _, _ = request(server, method, "/" + rrd.name)
        assert status == 501, method
    assert rrd.read_bytes().startswith(b"RRF2")


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(path=st.text(alphabet=st.characters(min_codepoint=0x21, max_codepoint=0x7e), max_size=80))
def test_no_requested_path_but_the_files_own_reads_a_byte(served, path):
    server, rrd, fit = served
    status, _, body = request(server, "GET", "/" + path)
    if status == 200:
        assert ("/" + path).split("?")[0] in ("/" + rrd.name, "/" + fit.name), path
    else:
        assert status in (400, 404) and b"not part of the run" not in body


@pytest.mark.parametrize(("origin", "allowed"), [
    ("http://127.0.0.1:9090", True), ("http://localhost:9090", True), ("http://localhost:8080", True),
    ("http://[::1]:9090", True), ("https://localhost", True),
    ("http://evil.example", False), ("http://127.0.0.1.evil.example:9090", False), ("null", False),
    ("http://localhost:9090/path", False), ("file://", False), ("http://localhost:notaport", False), ("", False),
])
def test_only_pages_served_from_this_machine_may_read_the_files_across_ports(served, origin, allowed):
    server, rrd, _ = served
    assert local_origin(origin) is allowed
    status, headers, _ = request(server, "GET", "/" + rrd.name, {"Origin": origin} if origin else {})
    assert status == 200
    assert headers.get("Access-Control-Allow-Origin") == (origin if allowed else None)


def test_the_viewers_url_names_every_file():
    url = viewer_url(9090, ["http://127.0.0.1:9876/a.rrd", "http://127.0.0.1:9876/a.fit.rrd"])
    assert url == ("http://127.0.0.1:9090/?url=http%3A%2F%2F127.0.0.1%3A9876%2Fa.rrd"
                   "&url=http%3A%2F%2F127.0.0.1%3A9876%2Fa.fit.rrd")


def test_a_file_retention_deleted_since_is_a_404(tmp_path):
    gone = tmp_path / "gone.rrd"
    gone.write_bytes(b"x")
    server = RecordingServer([gone])
    import threading

    threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    try:
        Path(gone).unlink()
        assert request(server, "GET", "/gone.rrd")[0] == 404
    finally:
        server.shutdown()
        server.server_close()
