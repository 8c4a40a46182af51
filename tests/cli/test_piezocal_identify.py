"""piezocal collect → identify → check → simulate: the calibration chain on the simulated rig."""

import json
import sys
from pathlib import Path

import pytest
import yaml

from piezod.model.profile import load_profile
from piezod.testing import tied_run

PIEZOCAL = Path(sys.executable).parent / "piezocal"
SIGMA = 1.0 / 3.0  # the MSN-400 emulator's default noise: "1 nm accuracy" as 3 sigma


def piezocal(*args, timeout=300, cwd=None):
    return tied_run([str(PIEZOCAL), *args], capture_output=True, text=True, timeout=timeout, cwd=cwd)


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    d = tmp_path_factory.mktemp("cal")
    data, prof = d / "data.csv", d / "identified.yaml"
    c = piezocal("collect", "--out", str(data), "--json", cwd=d)
    assert c.returncode == 0, c.stderr
    r = piezocal("identify", "--data", str(data), "--out", str(prof), "--json", "--seed", "3", cwd=d)
    assert r.returncode == 0, r.stderr
    return d, data, prof, json.loads(c.stdout), json.loads(r.stdout)


def test_collect_and_identify_write_only_what_they_are_asked_to(chain):
    # pyswarms' default logging config would add ./report.log (and a handler on the root logger)
    d, data, prof, _, _ = chain
    assert sorted(p.name for p in d.iterdir()) == sorted([data.name, prof.name])


def test_identify_leaves_the_processs_logging_alone(tmp_path, monkeypatch):
    import logging

    import numpy as np

    from piezod.identify.data import excitation
    from piezod.identify.pso import identify
    from piezod.model.simulate import simulate

    monkeypatch.chdir(tmp_path)
    x = excitation(-10.0, 10.0, 2, 200)
    y = simulate(load_profile("sim-twin").params, x).y_nm + np.random.default_rng(0).normal(0.0, SIGMA, x.size)
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    identify(x, y, particles=6, iters=2, seed=0)
    assert list(tmp_path.iterdir()) == []
    assert root.handlers == handlers and root.level == level


def test_identification_recovers_the_twins_parameters(chain):
    _, data, prof, collected, report = chain
    truth = load_profile("sim-twin").params.normalized().as_dict()
    found = report["normalized"]
    weak = set(report["weakly_identified"])
    for name, value in truth.items():
        if name not in weak:
            assert found[name] == pytest.approx(value, rel=0.01), name
    assert report["rmse_nm"] == pytest.approx(SIGMA, rel=0.10)  # the residual is the sensor noise
    assert report["noise_floor_nm"] == pytest.approx(SIGMA, rel=0.10)
    assert report["class"] == "I" and report["bibo_stable"]
    assert collected["samples"] >= 9000 and collected["lag_s"] == pytest.approx(5.92e-5, rel=0.05)


def test_the_profile_records_its_provenance_and_passes_check(chain):
    _, data, prof, _, report = chain
    doc = yaml.safe_load(prof.read_text())
    pv = doc["provenance"]
    assert pv["data_file"] == str(data) and len(pv["data_sha256"]) == 64
    assert pv["identify"]["seed"] == 3 and pv["fit"]["rmse_nm"] == pytest.approx(report["rmse_nm"])
    assert doc["dynamics"]["lag_s"] > 0 and doc["dynamics"]["delay_s"] == pytest.approx(2e-5)
    assert piezocal("check", str(prof)).returncode == 0


def test_the_identified_profile_tracks_as_well_as_the_truth(chain, tmp_path):
    d, _, prof, collected, _ = chain
    truth = tmp_path / "truth.yaml"
    t = yaml.safe_load((Path(load_profile("sim-twin").path)).read_text())
    t["dynamics"] = {"lag_s": 40.0 / (3.141592653589793 * 215e3), "delay_s": 2e-5}
    truth.write_text(yaml.safe_dump(t))
    runs = {}
    for name, p in (("identified", prof), ("truth", truth)):
        r = piezocal("simulate", "--trajectory", "trapezoid", "--profile", str(p), "--twin", "sim-twin", "--json")
        assert r.returncode == 0, r.stderr
        runs[name] = json.loads(r.stdout)["rms_error_nm"]
    assert runs["identified"] <= 1.1 * runs["truth"]


def test_the_same_seed_gives_the_same_profile(chain, tmp_path):
    _, data, prof, _, _ = chain
    again = tmp_path / "again.yaml"
    assert piezocal("identify", "--data", str(data), "--out", str(again), "--json", "--seed", "3").returncode == 0
    assert yaml.safe_load(again.read_text())["bouc_wen"] == yaml.safe_load(prof.read_text())["bouc_wen"]


GOOD = "# piezocal: test\ntime,voltage,displacement\n" + "".join(f"{i * 1e-3},{(i % 100) * 0.1},{i % 100}\n"
                                                                  for i in range(400))


@pytest.mark.parametrize(("text", "needle"), [
    ("t,v,y\n" + "0,0,0\n" * 300, "missing column"),
    (GOOD.replace("0.001,0.1,1\n", "0.001,nan,1\n"), "non-finite"),
    (GOOD.replace("0.002,0.2,2\n", "0.0005,0.2,2\n"), "time does not increase"),
    ("time,voltage,displacement\n" + "".join(f"{i},{i},{i}\n" for i in range(50)), "too few"),
    ("time,voltage,displacement\n" + "".join(f"{i * 1e-3},1.5,{i % 7}\n" for i in range(400)), "flat"),
    ("time,voltage,displacement\n" + "".join(f"{i * 1e-3},{i},x\n" for i in range(400)), "not 3 numbers"),
])
def test_bad_data_exits_2_and_says_why(tmp_path, text, needle):
    f = tmp_path / "bad.csv"
    f.write_text(text)
    r = piezocal("identify", "--data", str(f), "--out", str(tmp_path / "p.yaml"))
    assert r.returncode == 2 and needle in r.stderr and str(f) in r.stderr


def test_missing_data_file_exits_2(tmp_path):
    r = piezocal("identify", "--data", str(tmp_path / "none.csv"), "--out", str(tmp_path / "p.yaml"))
    assert r.returncode == 2 and "file not found" in r.stderr


def test_the_paper_space_runs_and_writes_a_valid_profile(chain, tmp_path):
    _, data, _, _, normalized = chain
    out = tmp_path / "paper.yaml"
    r = piezocal("identify", "--data", str(data), "--out", str(out), "--json", "--space", "paper", "--seed", "3")
    # the 7-D swarm wanders along the valley of exact equivalents: on the same budget it stops far
    # short of the noise floor (1.65 nm against 0.34 nm with this seed; make bench: 0.69-1.22 nm
    # across seeds), so piezocal says the fit is poor — and still writes the profile it found
    assert r.returncode == 1, r.stderr
    doc = json.loads(r.stdout)
    assert "the fit is poor" in r.stderr and doc["rmse_nm"] > 2 * doc["noise_floor_nm"]
    assert doc["space"] == "paper" and doc["rmse_nm"] > 2 * normalized["rmse_nm"]
    assert load_profile(out).params.as_dict() == pytest.approx(doc["paper"])


def test_identify_can_record_its_fit_for_rerun(chain, tmp_path):
    from piezod.runlog.read import read_run

    _, data, _, _, _ = chain
    out = tmp_path / "fit.rrd"
    r = piezocal("identify", "--data", str(data), "--out", str(tmp_path / "p.yaml"), "--json", "--rrd", str(out))
    assert r.returncode == 0, r.stderr
    f = read_run(out)
    measured = f.scalars["x/position/measured"][2]
    model = f.scalars["x/position/setpoint"][2]
    assert measured.size == model.size == sum(1 for ln in data.read_text().splitlines() if ln[:1].isdigit())
    from piezod.identify.pso import warmup_index

    k0 = warmup_index(f.scalars["x/voltage"][2])  # before it the plate's unknown initial state shows
    assert abs((measured - model)[k0:].std() - SIGMA) < 0.1 * SIGMA  # the residual is the sensor noise
