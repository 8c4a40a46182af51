"""`piezocal check` as a lab engineer runs it: the installed console script, real files."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from piezod.model.profile import PROFILES_DIR
from piezod.testing import tied_run

PIEZOCAL = Path(sys.executable).parent / "piezocal"


def run(*args: str) -> subprocess.CompletedProcess:
    return tied_run([str(PIEZOCAL), *args], capture_output=True, text=True, timeout=120)


def prof(name: str) -> str:
    return str(PROFILES_DIR / f"{name}.yaml")


def test_example1_exits_1_and_says_why():
    r = run("check", prof("paper-example1"))
    assert r.returncode == 1, r.stderr
    assert "NOT BIBO stable" in r.stdout
    assert "beta + gamma = -1" in r.stdout
    assert "z escapes at x = 1.57" in r.stdout


def test_example2_and_lab_plate_exit_0():
    r = run("check", prof("paper-example2"), prof("lab-plate"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("verdict     BIBO stable") == 2
    assert "class       I" in r.stdout


def test_json_output_for_machines():
    r = run("check", "--json", prof("lab-plate"), prof("paper-example1"))
    assert r.returncode == 1
    doc = json.loads(r.stdout)
    lab, ex1 = doc["profiles"]
    assert lab["class"] == "I" and lab["ok"] and lab["bound"] == pytest.approx(5.0)
    assert 0.10 <= lab["hysteresis_ratio"] <= 0.15
    assert lab["omega"] == ["-inf", "inf"]
    assert ex1["class"] is None and not ex1["ok"] and ex1["hysteresis_ratio"] is None
    assert doc["all_stable"] is False


def test_missing_file_exits_2_and_names_it(tmp_path):
    missing = tmp_path / "absent.yaml"
    r = run("check", str(missing))
    assert r.returncode == 2
    assert str(missing) in r.stderr and "file not found" in r.stderr


def test_out_of_domain_d_exits_2_and_names_d(tmp_path):
    bad = tmp_path / "lab-plate-bad.yaml"
    bad.write_text((PROFILES_DIR / "lab-plate.yaml").read_text().replace("  D: 1.0", "  D: -1"))
    r = run("check", str(bad), prof("lab-plate"))
    assert r.returncode == 2
    assert f"{bad}:" in r.stderr and "bouc_wen.D" in r.stderr and "D > 0" in r.stderr


def test_no_profile_is_a_usage_error():
    assert run("check").returncode == 2
