"""Stages piezod did not make (tests/zoo.py): records of other acquisition systems, identified by
``piezocal identify --model dynamic --data X.csv --out P.yaml`` with no other flag, and scored on
an unseen fast path with ``piezocal predict`` against the noise-free truth.

The zoo spans latency 0–3 samples (fractional, and both sample conventions: a DAQ that reads
before it writes shows one sample more), lag 0–50 µs, 1–3 modes in 0.5–8 kHz with ζ 0.01–0.1,
n 1–2, noise 0.3–1 nm, rates 10–50 kHz and excitations that are not piezocal's chirp (multisine,
band-limited noise, steps, a linear chirp, PRBS). Acceptance (docs/identify.md): the latency within
2 µs, each mode's frequency within 1 %, the number of modes right, the fast path within 1 nm RMS.
"""

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from zoo import BY_NAME, ZOO, fast_path, respond  # noqa: E402

from piezod.model.profile import load_profile  # noqa: E402
from piezod.testing import tied_run

PIEZOCAL = Path(sys.executable).parent / "piezocal"


def piezocal(*args, timeout=900):
    return tied_run([str(PIEZOCAL), *args], capture_output=True, text=True, timeout=timeout)


def write_voltage(path: Path, rate_hz: float, x: np.ndarray) -> None:
    t = np.arange(x.size) / rate_hz
    np.savetxt(path, np.column_stack([t, x]), delimiter=",", header="time,voltage", comments="", fmt="%.12g")


@pytest.fixture(scope="module", params=[s.name for s in ZOO])
def identified(request, tmp_path_factory):
    stage = BY_NAME[request.param]
    d = tmp_path_factory.mktemp(stage.name)
    data, prof = d / "record.csv", d / "stage.yaml"
    stage.write_csv(data)
    r = piezocal("identify", "--model", "dynamic", "--data", str(data), "--out", str(prof), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    return stage, d, prof, json.loads(r.stdout)


def test_the_latency_within_2_us(identified):
    stage, _, prof, doc = identified
    got = load_profile(prof).dynamics.delay_s
    assert abs(got - stage.true_delay_s) <= 2e-6, (got, stage.true_delay_s)
    assert doc["delay_s"] == pytest.approx(got)


def test_the_number_of_modes_and_each_frequency_within_1_percent(identified):
    stage, _, prof, doc = identified
    modes = load_profile(prof).dynamics.modes
    assert len(modes) == len(stage.modes), [o for o in doc["orders"]]
    for got, (f_true, _, _) in zip(sorted(modes, key=lambda m: m.frequency_hz), sorted(stage.modes), strict=True):
        assert got.frequency_hz == pytest.approx(f_true, rel=0.01)
    spec = yaml.safe_load(prof.read_text())["spec"]
    assert spec == (2 if len(stage.modes) == 1 else 3)


def test_an_unseen_fast_path_is_predicted_within_1_nm(identified):
    stage, d, prof, _ = identified
    x = fast_path(stage.rate_hz)
    write_voltage(d / "fast.csv", stage.rate_hz, x)
    r = piezocal("predict", "--profile", str(prof), "--data", str(d / "fast.csv"), "--out", str(d / "y.csv"))
    assert r.returncode == 0, r.stderr
    pred = np.loadtxt(d / "y.csv", delimiter=",", skiprows=2)[:, 2]
    truth = respond(stage, x)
    rms = float(np.sqrt(np.mean((pred - truth) ** 2)))
    assert rms <= 1.0, rms
    # the path is fast: a static model of the same hysteresis misses it by far more
    from piezod.model.simulate import simulate

    static = simulate(stage.params, x).y_nm
    assert float(np.sqrt(np.mean((static - truth) ** 2))) > 5.0


def test_the_fit_leaves_the_noise_and_says_so(identified):
    stage, _, _, doc = identified
    assert doc["rmse_nm"] == pytest.approx(stage.noise_nm, rel=0.05)
    assert doc["noise_floor_nm"] == pytest.approx(stage.noise_nm, rel=0.05)  # not fooled by the fast excitation
    assert len(doc["starts"]) == 3 and doc["spread"]["delay_s"] < 2e-6


def test_a_mode_the_excitation_misses_is_refused_with_the_excitation_that_would_show_it(tmp_path):
    """The one-mode stage at 2.4 kHz, its multisine only up to 300 Hz: the data cannot show it."""
    stage = dataclasses.replace(BY_NAME["one-mode-daq-before"], fast_to_hz=300.0)
    stage.write_csv(tmp_path / "low.csv")
    r = piezocal("identify", "--model", "dynamic", "--data", str(tmp_path / "low.csv"), "--out",
                 str(tmp_path / "p.yaml"))
    assert r.returncode == 2, r.stderr
    assert "cannot show" in r.stderr and "chirp" in r.stderr and str(tmp_path / "low.csv") in r.stderr
    assert not (tmp_path / "p.yaml").exists()


def _identify(path: Path, out: Path, *extra):
    return piezocal("identify", "--model", "dynamic", "--data", str(path), "--out", str(out), *extra)


def test_a_latency_beyond_the_search_range_is_refused_with_what_would_fix_it(tmp_path):
    """20 samples of latency: beyond 0 … 8 samples, and beyond the range widened once (16)."""
    base = BY_NAME["one-mode-daq-before"]
    stage = dataclasses.replace(base, convention="after", delay_s=20 * base.dt_s, samples=20_000)
    stage.write_csv(tmp_path / "late.csv")
    r = _identify(tmp_path / "late.csv", tmp_path / "p.yaml")
    assert r.returncode == 2, r.stderr[-2000:]
    assert "latency" in r.stderr and "--max-delay-s" in r.stderr and "late.csv" in r.stderr
    assert not (tmp_path / "p.yaml").exists()


@pytest.mark.parametrize(("edit", "reason"), [
    (lambda t, v, y: (t[:1500], v[:1500], y[:1500]), "too short for the dynamic model"),
    (lambda t, v, y: (np.where(np.arange(t.size) >= 900, t + 0.2 / 20_000, t), v, y), "not uniformly sampled"),
    (lambda t, v, y: (t, v, np.where(np.arange(t.size) == 1234, np.nan, y)), "non-finite"),
])
def test_bad_records_are_refused_with_the_file_the_reason_and_nothing_written(tmp_path, edit, reason):
    stage = dataclasses.replace(BY_NAME["one-mode-daq-before"], samples=4000)
    t, v, y = edit(*stage.record())
    with open(tmp_path / "bad.csv", "w") as fh:
        fh.write("time,voltage,displacement\n")
        np.savetxt(fh, np.column_stack([t, v, y]), delimiter=",", fmt="%.12g")
    r = _identify(tmp_path / "bad.csv", tmp_path / "p.yaml")
    assert r.returncode == 2, r.stderr[-2000:]
    assert reason in r.stderr and "bad.csv" in r.stderr
    assert not (tmp_path / "p.yaml").exists()


@pytest.mark.parametrize("flags", [["--modes", "5"], ["--delay-s", "-1"], ["--lag-s", "nan"], ["--starts", "0"],
                                   ["--max-delay-s", "0"]])
def test_bad_dynamic_flags_exit_2(tmp_path, flags):
    BY_NAME["one-mode-daq-before"].write_csv(tmp_path / "x.csv")
    r = _identify(tmp_path / "x.csv", tmp_path / "p.yaml", *flags)
    assert r.returncode == 2 and flags[0] in r.stderr
    assert not (tmp_path / "p.yaml").exists()


def test_the_dynamic_flags_need_the_dynamic_model(tmp_path):
    BY_NAME["one-mode-daq-before"].write_csv(tmp_path / "x.csv")
    r = piezocal("identify", "--data", str(tmp_path / "x.csv"), "--out", str(tmp_path / "p.yaml"), "--modes", "2")
    assert r.returncode == 2 and "only with --model dynamic" in r.stderr
