"""`piezocal simulate`: the seed's two experiments on the rig, from the installed console script."""

import json
import subprocess
import sys
from pathlib import Path

import matplotlib.image as mpimg
import pytest

PIEZOCAL = Path(sys.executable).parent / "piezocal"


def simulate(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(PIEZOCAL), "simulate", *args], capture_output=True, text=True, timeout=300)


def figures(*args: str) -> dict:
    r = simulate(*args, "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_trapezoid_fl_beats_pi_tenfold_and_settles_fast(tmp_path):
    fl = figures("--trajectory", "trapezoid", "--controller", "fl", "--plot", str(tmp_path / "fl.png"))
    assert fl["rms_error_nm"] <= 1.0
    assert fl["settling_time_s"] is not None and fl["settling_time_s"] <= 0.010  # the seed: ~2 s
    pi = figures("--trajectory", "trapezoid", "--controller", "pi")
    assert pi["rms_error_nm"] >= 10 * fl["rms_error_nm"]
    img = mpimg.imread(tmp_path / "fl.png")
    assert img.shape[0] >= 600 and img[..., :3].std() > 0.05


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
