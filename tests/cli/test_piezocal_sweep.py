"""`piezocal sweep` on the simulated rig, as the installed console script."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import matplotlib.image as mpimg
import pytest

PIEZOCAL = Path(sys.executable).parent / "piezocal"


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(PIEZOCAL), "sweep", *args], capture_output=True, text=True, timeout=300)


def test_sweep_json_finds_the_215khz_base_mode(tmp_path):
    out, png = tmp_path / "sweep.csv", tmp_path / "sweep.png"
    r = run("--driver", "sim", "--json", "--out", str(out), "--plot", str(png))
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["base_mode_hz"] == pytest.approx(215_000, rel=0.01)  # seed §2.4, Fig. 4
    assert len(doc["modes"]) >= 2
    rows = list(csv.reader(out.open()))
    assert rows[0] == ["frequency_hz", "magnitude_nm"] and len(rows) == 501
    img = mpimg.imread(png)
    assert img.shape[0] >= 400 and img.shape[1] >= 800  # a readable figure, not a thumbnail
    assert img[..., :3].std() > 0.05  # something is drawn


def test_human_output_names_the_base_mode():
    r = run("--from", "150000", "--to", "300000", "--points", "151")
    assert r.returncode == 0, r.stderr
    first = r.stdout.splitlines()[0].split()
    assert first[:2] == ["base", "mode"] and first[3] == "kHz"
    assert float(first[2]) == pytest.approx(215.0, rel=0.01)


def test_unknown_driver_exits_2_and_lists_the_known():
    r = run("--driver", "nope")
    assert r.returncode == 2
    assert "unknown driver 'nope'" in r.stderr and "sim" in r.stderr


def test_bad_range_exits_2():
    r = run("--from", "300000", "--to", "100000")
    assert r.returncode == 2 and "--from" in r.stderr


def test_bad_driver_config_names_the_field(tmp_path):
    cfg = tmp_path / "sim.yaml"
    cfg.write_text("sensor:\n  rate_hz: -5\n")
    r = run("--driver-config", str(cfg))
    assert r.returncode == 2 and "sensor.rate_hz" in r.stderr
