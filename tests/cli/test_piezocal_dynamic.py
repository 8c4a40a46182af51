"""piezocal collect --chirp-to → identify --model dynamic → predict → check, end to end on the
simulated stage (driver sim with ``stage``: a DC-driven stage whose first mechanical mode is at
2.5 kHz, ζ = 0.03, read by the MSN-400 emulator with its 20 µs latency). The latency, the lag and
the number of modes are identified (the collect file's latency is only a start)."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from piezod.driver import create_driver
from piezod.model.dynamic import predict
from piezod.model.profile import load_profile, profile_mapping
from piezod.model.simulate import simulate
from piezod.testing import tied_run

PIEZOCAL = Path(sys.executable).parent / "piezocal"
SIGMA = 1.0 / 3.0  # the MSN-400 emulator's default noise: "1 nm accuracy" as 3 sigma
MODE = {"frequency_hz": 2500.0, "damping_ratio": 0.03}
RATE = 20_000.0  # 8 samples per period of the mode
LAB = load_profile("lab-plate")
TRUE = {**LAB.params.normalized().as_dict(), **MODE}


def piezocal(*args, timeout=600, cwd=None):
    return tied_run([str(PIEZOCAL), *args], capture_output=True, text=True, timeout=timeout, cwd=cwd)


def stage_config(tmp_path, seed=3, **sensor):
    path = tmp_path / f"stage-{seed}.yaml"
    path.write_text(yaml.safe_dump({"profile": "lab-plate", "stage": MODE, "sensor": {"seed": seed, **sensor}}))
    return path


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    d = tmp_path_factory.mktemp("dyn")
    cfg = stage_config(d)
    data, prof = d / "data.csv", d / "stage.yaml"
    c = piezocal("collect", "--driver-config", str(cfg), "--out", str(data), "--rate", str(RATE), "--chirp-to", "5000",
                 "--json", cwd=d)
    assert c.returncode == 0, c.stderr
    r = piezocal("identify", "--data", str(data), "--out", str(prof), "--model", "dynamic", "--json", cwd=d)
    assert r.returncode == 0, r.stderr
    return d, cfg, data, prof, json.loads(c.stdout), json.loads(r.stdout)


def test_collect_records_the_chirp_and_the_latency(chain):
    _, _, _, _, col, _ = chain
    assert col["chirp_to_hz"] == 5000.0 and col["chirp_from_hz"] == 50.0
    assert col["chirp_amplitude_v"] == pytest.approx(0.5)  # 2.5 % of the 20 V span
    assert col["delay_s"] == pytest.approx(2e-5)  # 2 samples of the 100 kHz sensor
    assert "lag_s" not in col  # a stage has no resonant drive to sweep


def test_identify_recovers_all_seven_numbers_within_one_percent(chain):
    _, _, _, prof, _, doc = chain
    got = {**doc["normalized"], **doc["mode"]}
    for name, true in TRUE.items():
        assert got[name] == pytest.approx(true, rel=0.01), name
    assert doc["rmse_nm"] <= 1.1 * SIGMA  # the model leaves the sensor's noise and nothing else
    p = load_profile(prof)
    assert p.dynamics.mode.frequency_hz == pytest.approx(2500.0, rel=0.01)
    assert p.dynamics.delay_s == pytest.approx(2e-5, abs=2e-6)  # identified, not taken from the collect settings
    assert yaml.safe_load(prof.read_text())["spec"] == 2


def test_the_identified_profile_predicts_a_fast_path_within_the_sensor_noise(chain, tmp_path):
    d, cfg, _, prof, _, _ = chain
    # a 500 Hz triangle over ±6 V, then a 1.7 kHz burst: fast enough that the mode shows
    t = np.arange(4000) / RATE
    tri = 6.0 * (2 * np.abs(2 * ((500.0 * t + 0.25) % 1.0) - 1) - 1)  # from 0 V, where the sim rests
    x = np.where(t < 0.1, tri, 2.0 * np.sin(2 * np.pi * 1700.0 * t))
    np.savetxt(tmp_path / "v.csv", np.column_stack([t, x]), delimiter=",", header="time,voltage", comments="",
               fmt="%.9f")
    r = piezocal("predict", "--profile", str(prof), "--data", str(tmp_path / "v.csv"), "--out", str(tmp_path / "y.csv"),
                 "--json")
    assert r.returncode == 0, r.stderr
    y_pred = np.loadtxt(tmp_path / "y.csv", delimiter=",", skiprows=2)[:, 2]
    drv = create_driver("sim")
    drv.open(yaml.safe_load(cfg.read_text()) | {"sensor": {"seed": 11}})
    drv.start()
    meas = drv.acquire(x, RATE).position_nm
    drv.close()
    rms = float(np.sqrt(np.mean((meas - y_pred) ** 2)))
    assert rms <= 1.1 * SIGMA
    static = simulate(LAB.params, x).y_nm  # what a static profile predicts: off by the mode's ringing
    assert float(np.sqrt(np.mean((meas - static) ** 2))) > 10 * rms


def test_predict_of_a_dynamic_profile_is_what_the_sim_stage_reads(tmp_path):
    """Noise-free: the documented reading convention of the sim stage and the model's agree."""
    import dataclasses

    from piezod.model.dynamic import StageMode
    from piezod.model.profile import Dynamics

    rng = np.random.default_rng(5)
    x = np.clip(np.cumsum(rng.normal(0, 0.5, 3000)), -10, 10)
    drv = create_driver("sim")
    drv.open({"profile": "lab-plate", "stage": MODE, "sensor": {"noise_rms_nm": 0.0, "resolution_nm": 0.0}})
    drv.start()
    meas = drv.acquire(x, RATE).position_nm
    drv.close()
    staged = dataclasses.replace(LAB, dynamics=Dynamics(0.0, 2e-5, StageMode(**MODE)))
    y = predict(staged.params, x, 1 / RATE, 0.0, staged.dynamics.mode, staged.dynamics.delay_s).y_nm
    # the sim starts at rest at its safe voltage (0 V), the file's first sample is x[0]
    x0 = np.concatenate([[0.0], x])
    y0 = predict(staged.params, x0, 1 / RATE, 0.0, staged.dynamics.mode, staged.dynamics.delay_s).y_nm[1:]
    assert np.max(np.abs(meas - y0)) <= 1e-9 * np.max(np.abs(meas))
    assert np.max(np.abs(meas - y)) > 1e-3  # the rest state matters: the two differ where x[0] ≠ 0


def test_predict_of_a_static_profile_is_the_open_loop_model(tmp_path):
    """A static profile's prediction is seed eq. (1) from z = 0: the model piezocal simulate's
    controller runs as its observer (piezod.model.simulate), to the last bit."""
    t = np.linspace(0, 1, 2001)
    x = 9.0 * np.sin(2 * np.pi * 3 * t) * np.exp(-t)
    np.savetxt(tmp_path / "v.csv", np.column_stack([t, x]), delimiter=",", header="time,voltage", comments="",
               fmt="%.17g")
    r = piezocal("predict", "--profile", "lab-plate", "--data", str(tmp_path / "v.csv"), "--out",
                 str(tmp_path / "y.csv"))
    assert r.returncode == 0, r.stderr
    out = np.loadtxt(tmp_path / "y.csv", delimiter=",", skiprows=2)
    assert np.array_equal(out[:, 1], np.float64(out[:, 1]))
    model = simulate(LAB.params, np.loadtxt(tmp_path / "v.csv", delimiter=",", skiprows=1)[:, 1]).y_nm
    assert np.allclose(out[:, 2], model, rtol=1e-8, atol=1e-6)  # %.9g in the file


def test_check_reports_the_mode(chain):
    _, _, _, prof, _, _ = chain
    r = piezocal("check", str(prof))
    assert r.returncode == 0, r.stderr
    import re

    line = re.search(r"mode        f_n = (\S+) Hz, zeta = (\S+) ", r.stdout)
    assert float(line[1]) == pytest.approx(2500.0, rel=0.01) and float(line[2]) == pytest.approx(0.03, rel=0.01)
    doc = json.loads(piezocal("check", "--json", str(prof)).stdout)["profiles"][0]
    assert doc["dynamics"]["mode"]["frequency_hz"] == pytest.approx(2500.0, rel=0.01)
    static = json.loads(piezocal("check", "--json", "lab-plate").stdout)["profiles"][0]
    assert static["dynamics"]["mode"] is None


def test_data_without_excitation_near_the_mode_is_refused(tmp_path):
    cfg = stage_config(tmp_path)
    for name, extra, reason in (("none.csv", [], "the data cannot show the mode"),
                                ("low.csv", ["--chirp-to", "500"], "no excitation near it")):
        c = piezocal("collect", "--driver-config", str(cfg), "--out", str(tmp_path / name), "--rate", str(RATE),
                     "--points", "400", *extra)
        assert c.returncode == 0, c.stderr
        r = piezocal("identify", "--data", str(tmp_path / name), "--out", str(tmp_path / "p.yaml"), "--model",
                     "dynamic", "--iters", "15")
        assert r.returncode == 2, (name, r.stderr)
        assert reason in r.stderr and "--chirp-to" in r.stderr and name in r.stderr
        assert not (tmp_path / "p.yaml").exists()


def _data_file(path, t, v, y):
    rows = zip(t.tolist(), v.tolist(), y.tolist(), strict=True)
    path.write_text("time,voltage,displacement\n" + "".join(f"{a!r},{b!r},{c!r}\n" for a, b, c in rows))
    return path


@pytest.mark.parametrize(("edit", "reason"), [
    (lambda t, v, y: (t, v, np.where(np.arange(t.size) == 300, np.nan, y)), "non-finite"),
    (lambda t, v, y: (t[:150], v[:150], y[:150]), "too few"),
    (lambda t, v, y: (np.where(np.arange(t.size) >= 500, t + 0.3e-4, t), v, y), "not uniformly sampled"),
])
def test_bad_data_is_refused_with_a_reason(tmp_path, edit, reason):
    rng = np.random.default_rng(2)
    t = np.arange(2000) / RATE
    v = 8 * np.sin(2 * np.pi * 40 * t)
    y = simulate(LAB.params, v).y_nm + rng.normal(0, SIGMA, t.size)
    path = _data_file(tmp_path / "bad.csv", *edit(t, v, y))
    r = piezocal("identify", "--data", str(path), "--out", str(tmp_path / "p.yaml"), "--model", "dynamic")
    assert r.returncode == 2
    assert reason in r.stderr and "bad.csv" in r.stderr


@pytest.mark.parametrize(("text", "reason"), [
    ("time,volts\n0,1\n", "missing column(s) voltage"),
    ("time,voltage\n0,1\n0.1,nan\n", "line 3: a non-finite value"),
    ("time,voltage\n0,1\n0.1,x\n", "line 3: '0.1,x' is not numbers"),
    ("time,voltage\n0,1\n0,2\n", "line 3: time does not increase"),
    ("time,voltage\n0,1\n0.1,11\n", "voltage 11 V is outside the profile's range"),
    ("time,voltage\n", "no samples"),
    ("", "no header"),
    ("\x00\xff\xfe,,\n", "binary data (a NUL byte at offset 0)"),  # refused before it is parsed
])
def test_predict_refuses_a_bad_voltage_file(tmp_path, text, reason):
    (tmp_path / "v.csv").write_text(text, errors="surrogateescape") if text.isascii() else \
        (tmp_path / "v.csv").write_bytes(text.encode("latin-1"))
    r = piezocal("predict", "--profile", "lab-plate", "--data", str(tmp_path / "v.csv"), "--out",
                 str(tmp_path / "y.csv"))
    assert r.returncode == 2, r.stdout
    assert reason in r.stderr and "v.csv" in r.stderr
    assert not (tmp_path / "y.csv").exists()


def test_predict_of_a_dynamic_profile_needs_uniform_sampling(tmp_path, chain):
    _, _, _, prof, _, _ = chain
    (tmp_path / "v.csv").write_text("time,voltage\n0,0\n0.00005,1\n0.0002,2\n")
    r = piezocal("predict", "--profile", str(prof), "--data", str(tmp_path / "v.csv"), "--out", str(tmp_path / "y.csv"))
    assert r.returncode == 2 and "not uniformly sampled" in r.stderr


def test_collect_refuses_a_chirp_above_nyquist(tmp_path):
    cfg = stage_config(tmp_path)
    r = piezocal("collect", "--driver-config", str(cfg), "--out", str(tmp_path / "x.csv"), "--rate", "1000",
                 "--chirp-to", "600")
    assert r.returncode == 2 and "chirp_to = 600 Hz" in r.stderr and "Nyquist" in r.stderr
    assert profile_mapping(LAB)["spec"] == 1
