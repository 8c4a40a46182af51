"""What the Rerun web viewer draws of a real run (docs/runlog.md "What the viewer shows"): a real
daemon records a run, ``piezoctl replay --web`` serves its .rrd, headless Chromium (tests/browser.py)
opens it, and every view of the run's blueprint must have drawn something inside its rectangle —
the hysteresis loop and the stage's path whole, not the one point at the time cursor that a 2-D
view without a visible time range shows (issue 33). A single axis, a stage and a calibration run.

The views' rectangles come from the blueprint itself (its containers' shares) over the viewer's
viewport; a view has drawn when enough pixels inside it (below its title bar) differ from its
background: coloured ones for plots and 2-D views, any for the event table. With
``PIEZOD_REPLAY_SHOTS=DIR`` the screenshots are saved there (docs/img/ holds the docs' copies)."""

from __future__ import annotations

import contextlib
import io
import os
import re
import signal
import socket
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from piezod.client import Client
from piezod.runlog import recorder
from piezod.runlog.disk import fit_path
from piezod.runlog.index import RunIndex
from piezod.testing import tied_popen

from .conftest import free_port
from .test_stage_axes import stage_config

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the browser helper
import browser  # noqa: E402

PIEZOCTL = Path(sys.executable).parent / "piezoctl"
STARVED_OK = {"safety": {"max_gap_s": 2.0, "max_error_nm": None}, "supervision": {"loop_dead_s": 10.0}}
TOP_BAR_PX, TIME_PANEL_PX, TITLE_PX, MARGIN_PX = 38, 34, 30, 12  # the viewer's chrome, at 1 CSS px per px
# a software-rendered browser and Rerun's viewer take both cores for a minute or two: alone, in the
# serial pass, so that the daemons of the tests beside them are not starved (docs/testing.md)
pytestmark = pytest.mark.serial

DRAW_DEADLINE_S = 240.0  # a loaded 2-core machine, software WebGL: the viewer may take a while
RECORD_DEADLINE_S = 120.0


def view_rects(container, box: tuple[float, float, float, float]) -> list[tuple[str, str, tuple]]:
    """(name, class, (x0, y0, x1, y1)) of every view under a blueprint container laid out in box."""
    if not hasattr(container, "kind"):  # a view
        return [(container.name, container.class_identifier, box)]
    kids = container.contents
    horizontal = str(container.kind).lower().endswith("horizontal")
    shares = (container.column_shares if horizontal else container.row_shares) or [1] * len(kids)
    edges = np.concatenate([[0.0], np.cumsum(shares)]) / float(sum(shares))
    x0, y0, x1, y1 = box
    out = []
    for k, kid in enumerate(kids):
        if horizontal:
            sub = (x0 + edges[k] * (x1 - x0), y0, x0 + edges[k + 1] * (x1 - x0), y1)
        else:
            sub = (x0, y0 + edges[k] * (y1 - y0), x1, y0 + edges[k + 1] * (y1 - y0))
        out += view_rects(kid, sub)
    return out


def drawn(img: np.ndarray, cls: str, box) -> int:
    """How many pixels inside the view (below its title bar) are drawn: far from its background
    (the commonest colour there), and coloured for anything but the event table."""
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    px = img[y0 + TITLE_PX:y1 - MARGIN_PX, x0 + MARGIN_PX:x1 - MARGIN_PX, :3].reshape(-1, 3).astype(np.int32)
    if px.size == 0:
        return 0
    # the commonest colour, counted on one number per pixel (0xRRGGBB: the rows' own order, so the
    # same colour wins a tie as a count over (r, g, b) rows would; 100× cheaper than np.unique's
    # axis=0 on a megapixel, which took the browser's core for seconds each screenshot)
    packed = (px[:, 0] << 16) | (px[:, 1] << 8) | px[:, 2]
    colours, counts = np.unique(packed, return_counts=True)
    top = int(colours[np.argmax(counts)])
    bg = np.array([top >> 16, (top >> 8) & 0xFF, top & 0xFF], dtype=np.int32)
    far = np.abs(px - bg).sum(axis=1) > 90
    if "TextLog" not in cls:
        far &= (px.max(axis=1) - px.min(axis=1)) >= 50
    return int(far.sum())


def needed(cls: str, box) -> int:
    x0, y0, x1, y1 = box
    area = max(0.0, (x1 - x0 - 2 * MARGIN_PX) * (y1 - y0 - TITLE_PX - MARGIN_PX))
    return int(max(150, 0.003 * area)) if "TextLog" not in cls else 100


def wait_recorded(runs_dir: Path, axis: str, run_id: str) -> dict:
    deadline = time.monotonic() + RECORD_DEADLINE_S
    while True:
        entry = next((r for r in RunIndex(runs_dir, axis).runs() if r["run_id"] == run_id), None)
        if entry is not None and entry.get("recording") == "complete" and entry.get("file"):
            return entry
        assert time.monotonic() < deadline, f"run {run_id} not recorded: {entry}"
        time.sleep(0.1)


def serve(runs_dir: Path, axis: str, run_id: str, log: Path):
    """``piezoctl replay --web`` on ports of its own; (process, the viewer's URL it printed) once
    both ports listen."""
    web, data = free_port(), free_port()
    proc = tied_popen([str(PIEZOCTL), "--axis", axis, "--connect", f"tcp/127.0.0.1:{free_port()}", "replay", run_id,
                       "--web", "--runs-dir", str(runs_dir), "--web-port", str(web), "--data-port", str(data)],
                      own_group=True, stdout=open(os.devnull, "w"), stderr=log.open("w"))
    deadline = time.monotonic() + 60.0
    while True:
        assert proc.poll() is None, f"piezoctl replay --web ended: {proc.returncode}: {log.read_text()}"
        printed = re.search(r"the web viewer of \S+ on (http://\S+) \(Ctrl-C ends it\)", log.read_text())
        try:
            socket.create_connection(("127.0.0.1", web), timeout=1.0).close()
            socket.create_connection(("127.0.0.1", data), timeout=1.0).close()
            if printed:
                break
        except OSError:
            pass
        assert time.monotonic() < deadline, f"the web viewer never listened: {log.read_text()}"
        time.sleep(0.1)
    url = printed.group(1)
    assert url.startswith(f"http://127.0.0.1:{web}/?url=http%3A%2F%2F127.0.0.1%3A{data}%2F"), url
    return proc, url


def check_viewer(runs_dir: Path, axis: str, run_id: str, bp, shot_name: str, tmp_path: Path) -> None:
    """Serve the run, open it in Chromium, poll screenshots until every view of ``bp`` has drawn
    (and the picture has stopped changing), else fail naming the views that stayed empty."""
    from PIL import Image
    from selenium.common.exceptions import WebDriverException

    proc, url = serve(runs_dir, axis, run_id, tmp_path / "replay.log")
    try:
        with browser.chromium() as driver:
            deadline = time.monotonic() + DRAW_DEADLINE_S
            driver.set_page_load_timeout(DRAW_DEADLINE_S)
            driver.get(url)
            last, png = None, b""
            while True:
                try:  # a renderer busy drawing (software WebGL, a loaded machine) may miss chromedriver's 10 s
                    png = driver.get_screenshot_as_png()
                except WebDriverException:
                    assert time.monotonic() < deadline, "no screenshot of the viewer before the deadline"
                    continue
                img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
                h, w = img.shape[:2]
                views = view_rects(bp.root_container, (0.0, TOP_BAR_PX, float(w), float(h - TIME_PANEL_PX)))
                got = {name: (drawn(img, cls, box), needed(cls, box)) for name, cls, box in views}
                empty = {n: g for n, g in got.items() if g[0] < g[1]}
                stable = last is not None and np.array_equal(last, img)
                if (not empty and stable) or time.monotonic() > deadline:
                    break
                last = img
                time.sleep(1.0)  # a poll interval, not a wait for something: the deadline bounds it
            out = Path(os.environ.get("PIEZOD_REPLAY_SHOTS") or tmp_path)
            out.mkdir(parents=True, exist_ok=True)
            (out / shot_name).write_bytes(png)
            assert len(views) >= 3
            assert not empty, f"views that drew nothing (drawn, needed pixels): {empty}; screenshot {out / shot_name}"
    finally:  # the group: piezoctl became rerun (execvp), which has children of its own
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)


def test_a_single_axis_run_shows_every_view(daemon_factory, tmp_path):
    d = daemon_factory(STARVED_OK)
    with Client(d.axis, connect=[d.endpoint]) as c:
        res = c.run_and_wait({"kind": "trapezoid", "duration_s": 0.6})
    run_id = res.run["run_id"]
    runs = d.dir / "runs"
    wait_recorded(runs, d.axis, run_id)
    check_viewer(runs, d.axis, run_id, recorder.blueprint(d.axis), "replay-axis.png", tmp_path)


def test_a_stage_run_shows_its_path_whole(daemon_factory, tmp_path):
    d = daemon_factory(stage_config(tmp_path))
    with Client(d.axis, connect=[d.endpoint]) as c:
        res = c.run_and_wait("spiral")
    run_id = res.run["run_id"]
    runs = d.dir / "runs"
    wait_recorded(runs, d.axis, run_id)
    check_viewer(runs, d.axis, run_id, recorder.stage_blueprint(d.axis, ["x", "y"]), "replay-stage.png", tmp_path)


def test_a_calibration_run_shows_its_excitation(daemon_factory, tmp_path):
    d = daemon_factory(STARVED_OK)
    with Client(d.axis, connect=[d.endpoint]) as c:
        run_id = c.calibrate(cycles=1, points=500, rate_hz=2000.0, seed=0)["run_id"]
    runs = d.dir / "runs"
    entry = wait_recorded(runs, d.axis, run_id)
    # identified: the fitted model's companion file, which piezoctl replay hands the viewer too
    done = d.wait_event(lambda e: e.get("run_id") == run_id and e["kind"] in ("calibration_done",
                                                                            "calibration_rejected"), 600)
    assert done.get("fit_file") == str(fit_path(entry["file"])), done
    # the viewer is given both files (piezoctl replay); whether it draws the fit's points is not
    # asserted: given two files it built its own layout in some runs (docs/runlog.md)
    check_viewer(runs, d.axis, run_id, recorder.calibration_blueprint(d.axis), "replay-calibration.png", tmp_path)


@pytest.fixture(autouse=True)
def _browser_or_skip():
    why = browser.missing()
    if why:
        pytest.skip(why)
