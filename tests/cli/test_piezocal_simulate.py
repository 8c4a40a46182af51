"""`piezocal simulate`: the seed's two experiments on the rig, from the installed console script."""

import json
import subprocess
import sys
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from piezod.testing import tied_run

PIEZOCAL = Path(sys.executable).parent / "piezocal"


def simulate(*args: str) -> subprocess.CompletedProcess:
    return tied_run([str(PIEZOCAL), "simulate", *args], capture_output=True, text=True, timeout=300)


def figures(*args: str) -> dict:
    r = simulate(*args, "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_trapezoid_fl_beats_pi_tenfold_and_settles_fast():
    fl = figures("--trajectory", "trapezoid", "--controller", "fl")
    assert fl["rms_error_nm"] <= 1.0
    assert fl["settling_time_s"] is not None and fl["settling_time_s"] <= 0.010  # the seed: ~2 s
    pi = figures("--trajectory", "trapezoid", "--controller", "pi")
    assert pi["rms_error_nm"] >= 10 * fl["rms_error_nm"]


def test_the_plot_shows_the_run_it_recorded(tmp_path, capsys, drawn):
    from piezod.cli.piezocal import main
    from piezod.runlog.read import read_run

    png, rrd = tmp_path / "fl.png", tmp_path / "fl.rrd"
    assert main(["simulate", "--duration", "0.03", "--plot", str(png), "--rrd", str(rrd), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    img = mpimg.imread(png)
    assert img.shape[0] >= 600 and img.shape[1] >= 800  # the seed's three panels, readable
    scalars = read_run(rrd).scalars  # entity -> (tick, time_s, value), every tick of the run
    _, t_s, setpoint = scalars["x/position/setpoint"]
    (fig,) = drawn
    reference, measured = fig.axes[0].lines
    error, voltage = fig.axes[1].lines[0], fig.axes[2].lines[0]
    assert len(t_s) == doc["ticks"] == 301
    np.testing.assert_allclose(reference.get_xdata(), 1e3 * t_s, rtol=1e-12, atol=1e-9)  # ms
    np.testing.assert_allclose(reference.get_ydata(), setpoint, rtol=1e-12)
    np.testing.assert_allclose(measured.get_ydata(), scalars["x/position/measured"][2], rtol=1e-12)
    np.testing.assert_allclose(error.get_ydata(), scalars["x/error"][2], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(voltage.get_ydata(), scalars["x/voltage"][2], rtol=1e-12)
    # and it is the run the figures describe
    assert np.max(np.abs(error.get_ydata())) == pytest.approx(doc["transient_max_error_nm"])
    assert np.max(np.abs(voltage.get_ydata())) == pytest.approx(doc["peak_voltage_v"])


def test_open_loop_shows_10_to_15_percent():
    op = figures("--trajectory", "trapezoid", "--controller", "open")
    assert 10.0 <= op["max_error_pct_of_amplitude"] <= 15.0


def test_square_fl_has_no_overshoot_beyond_noise():
    sq = figures("--trajectory", "square", "--controller", "fl", "--noise", "0")
    assert sq["overshoot_nm"] < 0.05


def test_same_seed_same_figures():
    a = figures("--seed", "3", "--duration", "0.03")
    b = figures("--seed", "3", "--duration", "0.03")
    c = figures("--seed", "4", "--duration", "0.03")
    assert a["rms_error_nm"] == b["rms_error_nm"] != c["rms_error_nm"]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--lambda", "15000"], "lambda*dt = 1.5 > 1"),
        (["--trajectory", "nope.yaml"], "nope.yaml: file: not found"),
        (["--controller", "pi", "--lambda", "100"], "--lambda applies to --controller fl only"),
        (["--rate", "0"], "--rate"),
    ],
)
def test_bad_input_exits_2_and_says_why(args, needle):
    r = simulate(*args)
    assert r.returncode == 2 and needle in r.stderr


def test_a_bad_trajectory_file_names_the_field(tmp_path):
    f = tmp_path / "fast.yaml"
    f.write_text("kind: square\nlow_nm: -100\nhigh_nm: 100\n")
    r = simulate("--trajectory", str(f))
    assert r.returncode == 2 and "period_s: too fast" in r.stderr
