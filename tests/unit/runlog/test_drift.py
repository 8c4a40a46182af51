"""The model-error watch (piezod.runlog.drift) on lockstep runs of the sim plate: the exact profile
leaves nothing but the sensor's noise on the quasi-static ticks, a drifted twin stands far above,
and the figure does not depend on how the logger cuts the run into batches."""

import dataclasses

import numpy as np
import pytest

from piezod.control import make_controller
from piezod.control.trajectory import from_spec
from piezod.model.params import NormalizedParams
from piezod.model.profile import load_profile, profile_mapping
from piezod.runlog.drift import Watch
from piezod.runtime.lockstep import run_lockstep
from piezod.testing import started
from piezod_sim import SimDriver

RATE = 10_000.0
TWIN = load_profile("sim-twin")


def run_on(truth, noise_nm, seed=0):
    d = started(SimDriver(), {"profile": profile_mapping(truth), "sensor": {"noise_rms_nm": noise_nm, "seed": seed}})
    traj = from_spec({"kind": "trapezoid", "duration_s": 0.3})
    return run_lockstep(d, make_controller("fl", TWIN, 1 / RATE), traj, TWIN, RATE)


def figure(run, cuts=()):
    w = Watch(TWIN, 1 / RATE, 0.02)
    edges = [0, *cuts, run["t_s"].size]
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        w.add(run["t_s"][a:b], run["voltage_v"][a:b], run["z"][a:b], run["position_nm"][a:b],
              run["setpoint_nm"][a:b])
    return w


def kw_moved(pct):
    q = TWIN.params.normalized()
    return dataclasses.replace(TWIN, params=NormalizedParams(q.rho, q.sigma, q.n, q.kappa_x,
                                                             q.kappa_w * (1 + pct / 100)).paper())


def test_the_exact_profile_leaves_the_noise_and_a_drift_stands_out():
    sigma = 1.0 / 3.0
    exact = figure(run_on(TWIN, sigma))
    assert exact.n > 500  # the trapezoid's holds
    assert exact.rms_nm == pytest.approx(sigma, rel=0.15)
    quiet = figure(run_on(TWIN, 0.0))
    assert quiet.rms_nm < 0.1 * sigma  # noise-free: the model explains the quasi-static readings
    drifted = figure(run_on(kw_moved(20.0), sigma))
    assert drifted.rms_nm > 5 * sigma


def test_batches_do_not_change_the_figure():
    run = run_on(kw_moved(10.0), 1.0 / 3.0, seed=4)
    whole = figure(run)
    cut = figure(run, cuts=(1, 17, 1000, 1003, 2500))
    assert cut.n == whole.n and cut.rms_nm == pytest.approx(whole.rms_nm, rel=1e-9)


def test_nothing_counts_before_the_settling_time_nor_without_readings():
    run = run_on(TWIN, 0.0)
    w = Watch(TWIN, 1 / RATE, 10.0)  # nothing of a 0.3 s run is past 10 s
    w.add(run["t_s"], run["voltage_v"], run["z"], run["position_nm"], run["setpoint_nm"])
    assert w.rms_nm is None
    w2 = Watch(TWIN, 1 / RATE, 0.02)
    nan = np.full(run["t_s"].size, np.nan)
    w2.add(run["t_s"], run["voltage_v"], run["z"], nan, run["setpoint_nm"])
    assert w2.rms_nm is None


def test_the_loop_width_the_data_show_against_the_profiles():
    """The widths on the trapezoid's ramps, readings against predictions. With the exact profile
    they differ by the envelope's first-order approximation of the plate on fast ramps (measured:
    22.0 nm against 24.6 nm); κw +20 % moves the readings' width against the prediction's by a fifth."""
    w_data, w_model = figure(run_on(TWIN, 0.0)).widths_nm()
    assert w_data > 5.0 and w_model == pytest.approx(w_data, rel=0.15)
    d_data, d_model = figure(run_on(kw_moved(20.0), 0.0)).widths_nm()
    assert (d_data / d_model) / (w_data / w_model) == pytest.approx(1.2, abs=0.08)


@pytest.mark.parametrize("a", [0.0, 0.3, 0.99, 0.99999])
def test_the_envelope_recursion_is_scipys_lfilter_bit_for_bit(a):
    # the recursion scipy.signal.lfilter([1 − a], [1, −a], F, zi=[a e₀]) computes, which the watch
    # used before; the seed and sizes are arbitrary, the comparison exact
    from scipy.signal import lfilter

    from piezod.runlog.drift import first_order_into

    rng = np.random.default_rng(7)
    F, e0 = 100 * rng.normal(size=5000), float(rng.normal())
    out = np.empty_like(F)
    first_order_into(a, e0, F, out)
    assert np.array_equal(out, lfilter([1.0 - a], [1.0, -a], F, zi=[a * e0])[0])


def test_a_watch_does_not_import_scipy_signal():
    # importing scipy.signal took ~0.5 s of the run logger's start, and a SIGTERM just after READY
    # waited for it (bench_faults: 718 ms to exit idle against 315 ms before the watch was built there)
    import subprocess
    import sys

    code = ("import sys; from piezod.model.profile import load_profile; from piezod.runlog.drift import Watch; "
            "Watch(load_profile('sim-twin'), 1e-4, 0.02); print('scipy.signal' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "False"
