"""`piezocal sweep` on the simulated rig, as the installed console script."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from piezod.cli.piezocal import main as piezocal_main
from piezod.testing import tied_run

PIEZOCAL = Path(sys.executable).parent / "piezocal"


def run(*args: str) -> subprocess.CompletedProcess:
    return tied_run([str(PIEZOCAL), "sweep", *args], capture_output=True, text=True, timeout=300)


def test_sweep_json_finds_the_215khz_base_mode_and_plots_what_it_measured(tmp_path, capsys, drawn):
    out, png = tmp_path / "sweep.csv", tmp_path / "sweep.png"
    assert piezocal_main(["sweep", "--driver", "sim", "--json", "--out", str(out), "--plot", str(png)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["base_mode_hz"] == pytest.approx(215_000, rel=0.01)  # seed §2.4, Fig. 4
    assert len(doc["modes"]) >= 2
    rows = list(csv.reader(out.open()))
    assert rows[0] == ["frequency_hz", "magnitude_nm"] and len(rows) == 501
    freq_hz, mag_nm = np.array(rows[1:], dtype=float).T
    img = mpimg.imread(png)
    assert img.shape[0] >= 400 and img.shape[1] >= 800  # a readable figure, not a thumbnail
    (fig,) = drawn
    ax = fig.axes[0]
    measured, *mode_lines = ax.lines
    # the curve is the sweep written to the CSV, in kHz and nm
    np.testing.assert_allclose(measured.get_xdata(), freq_hz / 1e3, rtol=1e-9)
    np.testing.assert_allclose(measured.get_ydata(), mag_nm, rtol=1e-9)
    # one vertical line per mode, the base mode first and red, at the reported frequency
    assert len(mode_lines) == len(doc["modes"])
    assert mode_lines[0].get_xdata()[0] == pytest.approx(doc["base_mode_hz"] / 1e3)
    assert mode_lines[0].get_color() == "tab:red"
    assert [ln.get_xdata()[0] for ln in mode_lines[1:]] == pytest.approx([m["frequency_hz"] / 1e3
                                                                          for m in doc["modes"][1:]])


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


def test_bad_driver_config_names_the_file_and_the_field(tmp_path):
    cfg = tmp_path / "sim.yaml"
    cfg.write_text("sensor:\n  rate_hz: -5\n")
    r = run("--driver-config", str(cfg))
    assert r.returncode == 2 and f"piezocal sweep: error: {cfg}: sim driver config: sensor.rate_hz:" in r.stderr


@pytest.mark.parametrize("command", ["sweep", "collect"])
@pytest.mark.parametrize(("content", "what"), [
    (None, "is a directory, not a file"),  # --driver-config DIR
    (False, "file not found"),
    (b"sensor: [1\n", "not valid YAML"),
    (b"- 1\n- 2\n", "a YAML mapping is needed, got list"),
    (b"profile: caf\xe9\n", "cannot be read"),  # latin-1, not UTF-8
])
def test_an_unusable_driver_config_file_is_named_without_a_traceback(tmp_path, command, content, what):
    cfg = tmp_path if content is None else tmp_path / "sim.yaml"
    if content:
        cfg.write_bytes(content)
    args = ["--out", str(tmp_path / "data.csv")] if command == "collect" else []
    r = tied_run([str(PIEZOCAL), command, "--driver-config", str(cfg), *args], capture_output=True, text=True,
                 timeout=300)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith(f"piezocal {command}: error: {cfg}") and what in r.stderr
    assert "Traceback" not in r.stderr and r.stdout == ""
