"""The panel's HTTP side (Starlette): the page, a Server-Sent Events stream of the daemons' state
(2 Hz, decimated telemetry: only the points the page has not had), and the actions.

Every action is a POST with JSON and the header ``X-Piezod-Panel: 1``: a browser sends neither
from another site's page without a CORS preflight, which this app never answers, so a foreign page
cannot command an axis through a panel on loopback. The ``Host`` header must be one the panel
serves (no DNS rebinding). On another interface, HTTP Basic with the panel's own Zenoh user and
password is required on every request (docs/panel.md#securing-it)."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hmac
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.background import BackgroundTask
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Route

from piezod.client import ClientError
from piezod.panel.hub import Hub

STATIC = Path(__file__).parent / "static"
PUSH_S = 0.5  # the page's updates: 2 Hz
KINDS = ("trapezoid", "square", "sine", "triangle")  # the standard trajectories the page offers
COMMANDS = ("estop", "hold", "reset", "stop")
HEADER = "x-piezod-panel"
FORMATS = {"parquet": ("parquet", "application/vnd.apache.parquet"), "csv": ("csv", "text/csv"),
           "hdf5": ("h5", "application/x-hdf5")}


class Viewer:
    """At most one Rerun web viewer, started as ``piezoctl replay RUN --web`` with the panel's own
    endpoints and credential; the previous one ends when another run is opened, and all with the panel."""

    def __init__(self, connect: list[str] | None, config_file: str | None, port: int) -> None:
        self.connect, self.config_file, self.port = connect, config_file, port
        self.proc: subprocess.Popen | None = None

    def argv(self, axis: str, run_id: str) -> list[str]:
        exe = Path(sys.executable).parent / "piezoctl"
        argv = [str(exe) if exe.exists() else "piezoctl", "--axis", axis]
        for e in self.connect or []:
            argv += ["--connect", e]
        if self.config_file:
            argv += ["--zenoh-config", self.config_file]
        return argv + ["replay", run_id, "--web", "--web-port", str(self.port), "--data-port", str(self.port + 1)]

    def open(self, axis: str, run_id: str) -> str:
        from piezod.runtime.rt import die_with_parent

        self.close()
        # a group of its own, ended as one; and it dies with the panel however the panel dies
        # (PR_SET_PDEATHSIG, kept by piezoctl's exec of the rerun binary). Linux counts the thread
        # that forks as the parent: this thread may be a pool's, which ends when idle, so the
        # child is started by a thread of its own that lives as long as it does (it waits for it)
        started = threading.Event()
        box: dict[str, Any] = {}

        def spawn() -> None:
            try:
                proc = subprocess.Popen(self.argv(axis, run_id), stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL, preexec_fn=die_with_parent(), process_group=0)
            except OSError as exc:
                box["error"] = exc
                started.set()
                return
            box["proc"] = proc
            started.set()
            proc.wait()

        threading.Thread(target=spawn, name="rerun-viewer", daemon=True).start()
        started.wait(30)
        if "error" in box:
            raise box["error"]
        self.proc = box.get("proc")
        return f"http://127.0.0.1:{self.port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{self.port + 1}%2Fproxy"

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=3)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self.proc = None


def refusal(exc: ClientError, status: int = 409) -> JSONResponse:
    return JSONResponse({"ok": False, "code": exc.code, "field": exc.field, "message": exc.message}, status)


def make_app(hub: Hub, *, role: str, hosts: list[str], basic: tuple[str, str] | None = None,
             viewer_port: int = 9090) -> Starlette:
    """hosts: the Host header values accepted; basic: (user, password) required on every request."""
    viewer = Viewer(hub.connect, hub.config_file, viewer_port)
    expected = None if basic is None else "Basic " + base64.b64encode(f"{basic[0]}:{basic[1]}".encode()).decode()

    def guard(request: Request, action: bool) -> Response | None:
        if request.headers.get("host", "") not in hosts:
            return JSONResponse({"ok": False, "code": "bad_host", "message": "not a host this panel serves"}, 421)
        if expected is not None and not hmac.compare_digest(request.headers.get("authorization", ""), expected):
            return Response("the panel's user and password are needed", 401,
                            {"WWW-Authenticate": 'Basic realm="piezod-panel"'})
        if action and request.headers.get(HEADER) != "1":
            return JSONResponse({"ok": False, "code": "bad_request",
                                 "message": f"an action needs the {HEADER} header (sent by the panel's page)"}, 403)
        return None

    async def page(request: Request) -> Response:
        if (bad := guard(request, False)) is not None:
            return bad
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    async def asset(request: Request) -> Response:
        if (bad := guard(request, False)) is not None:
            return bad
        name = request.path_params["name"]
        if name not in ("panel.js", "panel.css"):
            return Response(status_code=404)
        return FileResponse(STATIC / name, headers={"Cache-Control": "no-store"})

    async def info(request: Request) -> Response:
        if (bad := guard(request, False)) is not None:
            return bad
        return JSONResponse({"role": role, "axes": sorted(hub.views), "kinds": KINDS, "formats": list(FORMATS),
                             "pid": os.getpid()})

    async def stream(request: Request) -> Response:
        if (bad := guard(request, False)) is not None:
            return bad

        async def gen():
            cursors: dict[str, int] = {}
            yield f"retry: 500\nevent: hello\ndata: {json.dumps({'role': role})}\n\n"
            while not await request.is_disconnected():
                snap = hub.snapshot(cursors)
                for name, ax in snap.items():
                    if ax["points"]:
                        cursors[name] = ax["points"][-1][0] + 1
                yield f"data: {json.dumps({'unix_s': time.time(), 'axes': snap}, default=_jsonable)}\n\n"
                await asyncio.sleep(PUSH_S)

        return StreamingResponse(gen(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

    async def command(request: Request) -> Response:
        if (bad := guard(request, True)) is not None:
            return bad
        axis, name = request.path_params["axis"], request.path_params["command"]
        if name not in COMMANDS:
            return JSONResponse({"ok": False, "code": "unknown_command", "message": f"not one of {COMMANDS}"}, 400)
        try:
            client = hub.client(axis)
            reply = await run_in_threadpool(client.command, name)
        except ClientError as exc:
            return refusal(exc)
        return JSONResponse(reply)

    async def run(request: Request) -> Response:
        if (bad := guard(request, True)) is not None:
            return bad
        axis = request.path_params["axis"]
        try:
            spec = await request.json()
        except ValueError:
            return JSONResponse({"ok": False, "code": "bad_json", "message": "not JSON"}, 400)
        if not isinstance(spec, dict) or spec.get("kind") not in KINDS:
            return JSONResponse({"ok": False, "code": "bad_field", "field": "trajectory.kind",
                                 "message": f"the panel starts one of {', '.join(KINDS)}"}, 400)
        try:  # the values go to the daemon as given: its validation decides, and its words are shown
            client = hub.client(axis)
            reply = await run_in_threadpool(client.run, spec)
        except ClientError as exc:
            return refusal(exc)
        return JSONResponse(reply)

    def _entry(axis: str, run_id: str) -> tuple[Any, dict]:
        client = hub.client(axis)
        index = client.runs()
        entry = next((r for r in index if r.get("run_id") == run_id), None)
        if entry is None:
            raise ClientError("no_such_run", f"{axis} has no run {run_id!r}")
        return index, entry

    async def export(request: Request) -> Response:
        if (bad := guard(request, False)) is not None:
            return bad
        axis, run_id = request.path_params["axis"], request.path_params["run_id"]
        fmt = request.query_params.get("format", "parquet")
        if fmt not in FORMATS:
            return JSONResponse({"ok": False, "code": "bad_field", "field": "format",
                                 "message": f"one of {', '.join(FORMATS)}"}, 400)
        from piezod import runs

        ext, media = FORMATS[fmt]
        tmp = Path(tempfile.mkdtemp(prefix="pzd-panel-"))
        out = tmp / f"{run_id}.{ext}"
        try:
            index, _ = await run_in_threadpool(_entry, axis, run_id)
            await run_in_threadpool(lambda: runs.export(run_id, fmt, out, index=index))
        except ClientError as exc:
            shutil.rmtree(tmp, ignore_errors=True)
            return refusal(exc, 404)
        except runs.RunsError as exc:
            shutil.rmtree(tmp, ignore_errors=True)
            return JSONResponse({"ok": False, "code": "export", "message": str(exc)}, 404)
        return FileResponse(out, media_type=media, filename=out.name,
                            background=BackgroundTask(shutil.rmtree, tmp, ignore_errors=True))

    async def replay(request: Request) -> Response:
        if (bad := guard(request, True)) is not None:
            return bad
        axis, run_id = request.path_params["axis"], request.path_params["run_id"]
        try:
            _, entry = await run_in_threadpool(_entry, axis, run_id)
        except ClientError as exc:
            return refusal(exc, 404)
        if not entry.get("file") or not Path(entry["file"]).is_file():
            return JSONResponse({"ok": False, "code": "no_recording",
                                 "message": f"run {run_id} has no recording on this host ({entry.get('file')})"}, 404)
        url = await run_in_threadpool(viewer.open, axis, run_id)
        return JSONResponse({"ok": True, "url": url, "file": entry["file"],
                             "command": " ".join(viewer.argv(axis, run_id))})

    routes = [Route("/", page), Route("/static/{name}", asset), Route("/api/info", info),
              Route("/api/stream", stream),
              Route("/api/axis/{axis}/cmd/{command}", command, methods=["POST"]),
              Route("/api/axis/{axis}/run", run, methods=["POST"]),
              Route("/api/axis/{axis}/runs/{run_id}/export", export),
              Route("/api/axis/{axis}/runs/{run_id}/replay", replay, methods=["POST"])]
    @contextlib.asynccontextmanager
    async def lifespan(app):
        yield
        viewer.close()

    return Starlette(routes=routes, lifespan=lifespan)


def _jsonable(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return str(v)
