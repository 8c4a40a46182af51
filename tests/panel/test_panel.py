"""The operator panel (docs/panel.md) in a real headless Chromium (tests/browser.py) against real
daemons on the sim and a real panel process: the page shows an axis idle, refuses a trajectory in
piezod's words, starts a trapezoid and sees it running and the plot move, estops it (fault, 0 V in
piezod's own status), greys an axis whose daemon is killed mid-view and says so when the panel's
own server dies. Without a browser: the guards (an action needs the page's header, the Host must be
the panel's, another interface needs TLS and a user), the exports and the Rerun viewer link.

No timing is asserted: the deadlines here are generous bounds for a loaded 2-core machine; the
figures (estop latency, missed deadlines) are tools/bench/bench_panel.py's. With
``PIEZOD_PANEL_SHOT=FILE`` the running page's screenshot is saved there (docs/img/panel.png)."""

from __future__ import annotations

import csv
import io
import os
import socket
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from panelharness import DAEMON_CONFIG, wait_for

from piezod import runs
from piezod.client import Client

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the browser helper
import browser  # noqa: E402

PAGE_S = 60.0  # a page on a loaded machine, software rendering


def card_attr(drv, axis: str, attr: str) -> str | None:
    return drv.execute_script(f"const e = document.getElementById('axis-{axis}'); return e && e.dataset.{attr};")


def text(drv, axis: str, sel: str) -> str:
    return drv.execute_script(f"const e = document.querySelector('#axis-{axis} {sel}'); return e ? e.textContent : '';")


def set_param(drv, axis: str, name: str, value: str) -> None:
    drv.execute_script(f"document.querySelector('#axis-{axis} input.param[name={name}]').value = arguments[0];", value)


def click(drv, axis: str, sel: str) -> None:
    drv.find_element("css selector", f"#axis-{axis} {sel}").click()


def positions(drv, axis: str) -> list:
    return drv.execute_script(f"return axes['{axis}'].points.map(p => p[2]).filter(v => v !== null);")


@pytest.mark.serial  # a software-rendered browser: alone (docs/testing.md)
def test_page_runs_estops_and_greys_a_dead_daemon(daemon_factory, panel_factory, tmp_path):
    d = daemon_factory(DAEMON_CONFIG)
    other = daemon_factory(DAEMON_CONFIG)
    panel = panel_factory([d, other])
    with browser.chromium() as drv:
        drv.get(panel.url)
        wait_for(lambda: card_attr(drv, d.axis, "state") == "idle", "the page shows the axis idle", PAGE_S)
        wait_for(lambda: card_attr(drv, other.axis, "state") == "idle", "the page shows the second axis", PAGE_S)
        assert "acting as: no credential" in drv.find_element("id", "role").text
        assert drv.find_element("id", "estop-all").is_displayed()

        # a trajectory the daemon refuses: the page shows piezod's own words
        set_param(drv, d.axis, "high_nm", "5000")
        click(drv, d.axis, "button.start")
        msg = wait_for(lambda: "refused" in text(drv, d.axis, ".message") and text(drv, d.axis, ".message"),
                       "the refusal shown", 20)
        assert "trajectory (trajectory.high_nm): high_nm: reaches 5000 nm" in msg and "above the limit" in msg, msg
        assert d.status()["state"] == "idle"

        # a trapezoid: running, and the plot moves between its levels
        set_param(drv, d.axis, "high_nm", "100")
        set_param(drv, d.axis, "duration_s", "30")
        before = drv.execute_script(f"return axes['{d.axis}'].points.length;")
        click(drv, d.axis, "button.start")
        wait_for(lambda: card_attr(drv, d.axis, "state") == "running", "the page shows it running", 20)
        wait_for(lambda: (p := positions(drv, d.axis)[before:]) and max(p) - min(p) > 100.0,
                 "the plot's position swings between the trapezoid's levels", 20)
        shot1 = drv.execute_script(f"return document.querySelector('#axis-{d.axis} canvas.plot').toDataURL();")
        wait_for(lambda: drv.execute_script(
            f"return document.querySelector('#axis-{d.axis} canvas.plot').toDataURL();") != shot1,
            "the plot redrawn with new points", 10)
        assert "/" in text(drv, d.axis, ".run")  # run id (tick/ticks)
        shot = Path(os.environ.get("PIEZOD_PANEL_SHOT") or tmp_path / "panel.png")
        shot.parent.mkdir(parents=True, exist_ok=True)
        drv.save_screenshot(str(shot))

        # estop: one click, no confirmation; the fault on the page and 0 V in piezod's own status
        click(drv, d.axis, "button.estop")
        st = d.wait_fault("estop")
        assert st["voltage_v"] == 0.0 and st["state"] == "fault"
        wait_for(lambda: card_attr(drv, d.axis, "state") == "fault", "the page shows the fault", 20)
        wait_for(lambda: text(drv, d.axis, ".voltage") == "0.000 V", "the page shows 0 V", 20)
        assert text(drv, d.axis, ".fault").startswith("estop"), text(drv, d.axis, ".fault")
        wait_for(lambda: drv.find_elements("css selector", f"#axis-{d.axis} table.runs tr[data-run]"),
                 "the estopped run listed", 20)

        # a daemon killed mid-view: its card greys, its controls are disabled; the other stays live
        other.proc.kill()
        t0 = time.monotonic()
        wait_for(lambda: card_attr(drv, other.axis, "answering") == "false", "the page greys the dead daemon", 20)
        print(f"page said {other.axis} is not answering {time.monotonic() - t0:.2f} s after its kill")
        assert "not answering" in text(drv, other.axis, ".banner")
        for sel in ("button.start", "button.hold", "button.reset", "select.kind"):
            assert not drv.find_element("css selector", f"#axis-{other.axis} {sel}").is_enabled(), sel
        assert "dead" in drv.find_element("id", f"axis-{other.axis}").get_attribute("class")
        assert card_attr(drv, d.axis, "answering") == "true"
        assert drv.find_element("css selector", f"#axis-{d.axis} button.reset").is_enabled()


@pytest.mark.serial  # a software-rendered browser: alone (docs/testing.md)
def test_page_says_when_the_panel_server_dies(daemon_factory, panel_factory):
    d = daemon_factory(DAEMON_CONFIG)
    panel = panel_factory([d])
    with browser.chromium() as drv:
        drv.get(panel.url)
        wait_for(lambda: card_attr(drv, d.axis, "state") == "idle", "the page shows the axis idle", PAGE_S)
        assert drv.find_element("id", "conn").text == "live"
        panel.kill()
        wait_for(lambda: "panel server not answering" in drv.find_element("id", "conn").text,
                 "the page says its server is not answering", 20)
        card = drv.find_element("id", f"axis-{d.axis}")
        assert "stale" in card.get_attribute("class")
        assert "not live" in text(drv, d.axis, ".banner")
        assert not drv.find_element("css selector", f"#axis-{d.axis} button.start").is_enabled()


def test_actions_are_guarded(daemon_factory, panel_factory):
    d = daemon_factory(DAEMON_CONFIG)
    panel = panel_factory([d])
    code, doc = panel.post(f"api/axis/{d.axis}/cmd/estop", header=False)  # what a foreign page could send
    assert code == 403 and doc["code"] == "bad_request"
    assert d.status()["state"] == "idle"
    req = urllib.request.Request(panel.url + "api/info", headers={"Host": f"evil.example:{panel.port}"})
    try:
        urllib.request.urlopen(req, timeout=5)
        raise AssertionError("a foreign Host was served")
    except urllib.error.HTTPError as exc:
        assert exc.code == 421
    code, doc = panel.post(f"api/axis/{d.axis}/run", {"kind": "table", "points": [[0, 0]]})
    assert code == 400 and doc["field"] == "trajectory.kind"
    code, doc = panel.post("api/axis/nosuch/cmd/hold")
    assert code == 409 and doc["code"] == "no_daemon"


def test_another_interface_needs_tls_and_a_user(tmp_path):
    from piezod.panel.cli import main

    assert main(["--host", "0.0.0.0", "--port", "1"]) == 2
    assert main(["--host", "0.0.0.0", "--port", "1", "--certfile", "c.pem", "--keyfile", "k.pem"]) == 2


def test_runs_export_and_viewer_link(daemon_factory, panel_factory):
    d = daemon_factory(DAEMON_CONFIG)
    panel = panel_factory([d])
    with Client(d.axis, connect=[d.endpoint]) as c:
        run_id = c.run_and_wait({"kind": "trapezoid", "duration_s": 0.2}).run["run_id"]
        wait_for(lambda: any(r["run_id"] == run_id and r.get("recording") == "complete" for r in c.runs()),
                 "the run's recording closed", 30, 0.1)
        expected = runs.load(run_id, index=c.runs())  # what piezoctl export writes
    with urllib.request.urlopen(f"{panel.url}api/axis/{d.axis}/runs/{run_id}/export?format=csv", timeout=30) as r:
        assert r.headers["content-disposition"].endswith(f'{run_id}.csv"')
        rows = list(csv.DictReader(io.StringIO(r.read().decode())))
    assert len(rows) == expected.num_rows > 0 and list(rows[0]) == expected.column_names
    with urllib.request.urlopen(f"{panel.url}api/axis/{d.axis}/runs/{run_id}/export?format=parquet", timeout=30) as r:
        assert r.read(4) == b"PAR1"
    code, doc = panel.post(f"api/axis/{d.axis}/runs/{run_id}/replay")
    assert code == 200 and doc["ok"], doc
    assert "replay" in doc["command"] and "--web" in doc["command"]
    port = int(doc["url"].split(":")[2].split("/")[0])

    def listens() -> bool:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return True
        except OSError:
            return False

    wait_for(listens, "the Rerun web viewer listens", 60, 0.2)
