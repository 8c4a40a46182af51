"""A run's recording in Rerun's web viewer, served by piezod itself (``piezoctl replay --web``).

Rerun's own ``rerun --serve-web FILE.rrd`` loads the file into its gRPC server and serves it to
the viewer from there; in rerun-sdk 0.41 that server's loop yields instead of waiting once the
file is read, so the process spins a whole core for as long as it runs (measured here: 95–100 %
of a core with no viewer connected, forever; the upstream report is rerun-io/rerun pull request
#10944, "Prevent 100% CPU Usage when running gRPC server"). On a lab PC that core is taken from the
daemon's loop, for as long as someone leaves a replay open.

So the files are served over plain HTTP by ``RecordingServer`` (127.0.0.1 only, exactly the run's
files, nothing else) and ``rerun --serve-web`` is given their ``http://`` URLs: with URLs it hosts
only the viewer's page and starts no gRPC server (idle: under 1 % of a core). The viewer fetches
the recording from the data port; the browser allows that cross-port read because the server
answers pages served from this machine (origin host 127.0.0.1, localhost or [::1], any port) with
``Access-Control-Allow-Origin`` — a page from anywhere else gets no such header and cannot read it.
"""

from __future__ import annotations

import contextlib
import http.server
import os
import shutil
import signal
import subprocess
import threading
import urllib.parse
from collections.abc import Sequence
from pathlib import Path

from piezod.runtime.rt import die_with_parent

CHUNK_BYTES = 1 << 20


def local_origin(origin: str | None) -> bool:
    """Whether a request's Origin is a page served from this machine (http://HOST[:PORT])."""
    if not origin:
        return False
    try:
        u = urllib.parse.urlsplit(origin)
        host = u.hostname
        u.port  # noqa: B018 - raises ValueError on a port that is not a number
    except ValueError:
        return False
    if u.scheme not in ("http", "https") or u.path or u.query or host is None:
        return False
    return host in ("127.0.0.1", "localhost", "::1")


class _Handler(http.server.BaseHTTPRequestHandler):
    server: RecordingServer
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args) -> None:  # noqa: A002 - the base class's name
        pass  # the replay prints its own lines; a request log would bury them

    def _cors(self) -> None:
        origin = self.headers.get("Origin")
        if local_origin(origin):
            self.send_header("Access-Control-Allow-Origin", str(origin))
            self.send_header("Vary", "Origin")

    def _refuse(self, code: int) -> None:
        self.send_response(code)
        self._cors()
        self.send_header("Content-Length", "0")
        self.end_headers()

    def _file(self) -> Path | None:
        return self.server.files.get(urllib.parse.urlsplit(self.path).path)

    def do_OPTIONS(self) -> None:  # noqa: N802 - http.server's naming
        self.send_response(204)
        self._cors()
        self.send_header("Access-Control-Allow-Methods", "GET, HEAD")
        self.send_header("Access-Control-Allow-Headers", "*")
        self.send_header("Content-Length", "0")
        self.end_headers()

    def do_HEAD(self) -> None:  # noqa: N802
        self._serve(body=False)

    def do_GET(self) -> None:  # noqa: N802
        self._serve(body=True)

    def _serve(self, body: bool) -> None:
        path = self._file()
        if path is None:
            return self._refuse(404)
        try:
            fh = path.open("rb")
        except OSError:
            return self._refuse(404)  # retention deleted it since
        with fh:
            size = os.fstat(fh.fileno()).st_size  # the file opened, not a name retention may move
            self.send_response(200)
            self._cors()
            self.send_header("Content-Type", "application/octet-stream")
            self.send_header("Content-Length", str(size))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            if body:
                with contextlib.suppress(ConnectionError):  # the browser went away mid-file
                    shutil.copyfileobj(fh, self.wfile, CHUNK_BYTES)


class RecordingServer(http.server.ThreadingHTTPServer):
    """HTTP on 127.0.0.1:``port`` serving exactly ``files`` (each at /<its name>), GET and HEAD;
    every other path is a 404. ``port`` 0: a free one (``self.port``)."""

    daemon_threads = True

    def __init__(self, files: Sequence[Path], port: int = 0) -> None:
        self.files = {"/" + urllib.parse.quote(Path(f).name): Path(f) for f in files}
        super().__init__(("127.0.0.1", port), _Handler)
        self.port = int(self.server_address[1])

    def urls(self) -> list[str]:
        return [f"http://127.0.0.1:{self.port}{name}" for name in self.files]


def viewer_url(web_port: int, data_urls: Sequence[str]) -> str:
    """The viewer's page with the recording's files to open: http://127.0.0.1:P/?url=…&url=…"""
    return f"http://127.0.0.1:{web_port}/?" + "&".join("url=" + urllib.parse.quote(u, safe="") for u in data_urls)


def serve(rerun_exe: str, files: Sequence[Path], web_port: int, data_port: int, announce=print) -> int:
    """Serve ``files`` on ``data_port`` and Rerun's web viewer on ``web_port`` until the viewer's
    process ends or this process is asked to stop (SIGINT, SIGTERM, SIGHUP: the viewer is stopped
    too). The viewer is a child that dies with this process. 0 after a stop; the viewer's exit
    status if it ended by itself. OSError if a port is taken."""
    server = RecordingServer(files, data_port)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.5}, name="recording-http",
                              daemon=True)
    thread.start()
    stopping = threading.Event()
    try:
        viewer = subprocess.Popen([rerun_exe, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port",
                                   str(web_port), *server.urls()], preexec_fn=die_with_parent())
        announce(viewer_url(web_port, server.urls()))

        def stop(signum, _frame) -> None:
            stopping.set()
            with contextlib.suppress(ProcessLookupError):
                viewer.send_signal(signal.SIGTERM)

        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, stop)
        rc = viewer.wait()
    finally:
        server.shutdown()
        server.server_close()
    return 0 if stopping.is_set() else rc
