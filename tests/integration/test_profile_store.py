"""The axis's profile store through a real daemon: piezoctl profile list / show / use; use is
refused while a run holds the axis and for what the store cannot vouch for; the choice survives a
restart; every run names the profile it used (status, index, recording)."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import pytest
import yaml

from piezod.client import Client, ClientError
from piezod.model.profile import load_profile, with_mismatch, write_profile
from piezod.runlog.read import read_run
from piezod.testing import tied_run

from .conftest import RunningDaemon

PIEZOCTL = Path(sys.executable).parent / "piezoctl"


def stock(store: Path) -> dict[str, str]:
    """Two usable profiles, one corrupted, one not BIBO stable, as files in the store."""
    store.mkdir(parents=True, exist_ok=True)
    twin = load_profile("sim-twin")
    write_profile(store / "001-twin.yaml", twin)
    write_profile(store / "002-twin-plus5.yaml", dataclasses.replace(with_mismatch(twin, 5.0), name="twin+5%"))
    (store / "003-broken.yaml").write_text((store / "001-twin.yaml").read_text().replace("D: 1.0", "D: -1.0"))
    (store / "004-example1.yaml").write_text(Path(load_profile("paper-example1").path).read_text())
    return {"twin": "001-twin", "plus5": "002-twin-plus5", "broken": "003-broken", "unstable": "004-example1"}


def piezoctl(d, *args):
    return tied_run([str(PIEZOCTL), "--axis", d.axis, "--connect", d.endpoint, *args], capture_output=True,
                    text=True, timeout=60)


@pytest.fixture
def store_dir(tmp_path):
    return tmp_path / "store"


def test_use_swaps_the_profile_and_a_restart_keeps_it(daemon_factory, store_dir):
    names = stock(store_dir)
    cfg = {"profiles_dir": str(store_dir)}
    d = daemon_factory(cfg)
    assert d.status()["profile"] == "lab-plate" and d.status()["profile_store"]["active"] is None
    listed = json.loads(piezoctl(d, "--json", "profile", "list").stdout)
    by_name = {p["name"]: p for p in listed["profiles"]}
    assert set(by_name) == set(names.values())
    assert by_name[names["twin"]]["ok"] and not by_name[names["broken"]]["ok"]
    assert "D = -1.0 violates D > 0" in by_name[names["broken"]]["error"]
    shown = json.loads(piezoctl(d, "profile", "show", names["plus5"]).stdout)
    assert shown["profile"]["bouc_wen"] == yaml.safe_load((store_dir / "002-twin-plus5.yaml").read_text())["bouc_wen"]
    r = piezoctl(d, "--json", "profile", "use", names["plus5"])
    assert r.returncode == 0, r.stderr
    st = d.status()
    assert st["profile"] == "twin+5%" and st["profile_store"]["active"] == names["plus5"] and st["state"] == "idle"
    ev = d.wait_event(lambda e: e["kind"] == "profile")
    assert ev["to"] == "twin+5%" and ev["from"] == "lab-plate"
    with Client(d.axis, connect=[d.endpoint]) as c:
        res = c.run_and_wait({"kind": "trapezoid", "duration_s": 0.1})
        assert res.finished
        entry = next(e for e in c.runs() if e["run_id"] == res.run["run_id"])
    assert entry["profile"] == "twin+5%" and entry["profile_store_name"] == names["plus5"]
    assert d.terminate(timeout_s=10.0) == 0  # closes the recording
    run_file = read_run(res.run["file"])
    assert run_file.properties["profile"] == "twin+5%"
    assert run_file.properties["profile_store_name"] == names["plus5"]
    d2 = RunningDaemon({**cfg, "axis": d.axis, "runs_dir": str(d.dir / "runs")})
    try:
        st2 = d2.get("status")
        assert st2["profile"] == "twin+5%" and st2["profile_store"]["active"] == names["plus5"]
    finally:
        d2.close()


def test_use_is_refused_while_running_and_for_what_the_store_cannot_vouch_for(daemon_factory, store_dir):
    names = stock(store_dir)
    d = daemon_factory({"profiles_dir": str(store_dir)})
    with Client(d.axis, connect=[d.endpoint]) as c:
        cases = [(names["broken"], "bad_profile", "D = -1.0 violates D > 0"),
                 (names["unstable"], "bad_profile", "NOT BIBO stable"),
                 ("nope", "no_such_profile", "001-twin"),
                 ("../etc/passwd", "bad_field", "store name")]
        for name, code, needle in cases:
            with pytest.raises(ClientError) as exc:
                c.profile_use(name)
            assert exc.value.code == code and needle in str(exc.value), (name, exc.value)
        c.run({"kind": "trapezoid", "duration_s": 3.0})
        d.wait_event(lambda e: e["kind"] == "state" and e["to"] == "running")
        with pytest.raises(ClientError) as exc:
            c.profile_use(names["twin"])
        assert exc.value.code == "busy" and "profile use refused" in str(exc.value)
        assert d.status()["state"] == "running"  # the run goes on
        c.stop()
    assert d.status()["profile"] == "lab-plate"
    r = piezoctl(d, "profile", "use", "nope")
    assert r.returncode == 2 and "no profile 'nope'" in r.stderr
    assert d.terminate(timeout_s=10.0) == 0
    assert d.output()["voltage_v"] == 0.0
