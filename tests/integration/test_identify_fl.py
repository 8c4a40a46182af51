"""collect → identify_dynamic → profile → FL on a two-mode sim stage: the identified profile tracks
as well as the true one (tools/bench/bench_identify_fl.py at a smaller size, one seed).

The stage (``driver: sim``, docs/sim.md#a-stage-with-a-mechanical-mode): the lab-plate hysteresis,
a 10 µs lag, two modes (2.4 kHz ζ 0.02 r 0.75, 6.5 kHz ζ 0.04 r 0.25), the MSN-400 emulator's
1/3 nm noise, a latency of 1.37 samples at 20 kHz. The record: ``collect`` at 20 kHz, the loops at
300 points a sweep, a 0.3 s chirp to 9 kHz (0.45·rate, the most ``collect`` allows): 8 907 samples.
The identification fixes nothing (latency, lag and the number of modes from the data); its profile
goes through its YAML file. FL tracks the ±100 nm 500 Hz smoothed triangle at 20 kHz in lockstep on
a fresh driver of the same stage (another noise seed) with the true and the identified profile.
Seeded throughout; no wall clock.
"""

import dataclasses

import pytest

from piezod.control import make_controller
from piezod.control.fl_mode import smoothed_triangle
from piezod.control.metrics import tracking_metrics
from piezod.identify.collect import CHIRP_MAX_OF_RATE, collect
from piezod.identify.dynamic import identify_dynamic
from piezod.model.dynamic import StageMode
from piezod.model.profile import Dynamics, load_profile, write_profile
from piezod.runtime.lockstep import run_lockstep
from piezod.testing import started
from piezod_sim import SimDriver

RATE = 20_000.0
LAG_S = 1.0e-5
LATENCY_S = 1.37 / RATE  # 68.5 µs
MODES = (StageMode(2400.0, 0.02, 0.75), StageMode(6500.0, 0.04, 0.25))
STAGE = {"modes": [{**m.as_dict(), "residue": m.residue} for m in MODES], "lag_s": LAG_S, "latency_s": LATENCY_S}
LAB = load_profile("lab-plate")
TRUE = dataclasses.replace(LAB, name="true-stage", dynamics=Dynamics(LAG_S, LATENCY_S, MODES))


def stage_config(seed: int) -> dict:
    return {"profile": "lab-plate", "stage": STAGE, "sensor": {"seed": seed}}


def track(profile, seed: int) -> dict:
    d = started(SimDriver(), stage_config(seed))
    try:
        run = run_lockstep(d, make_controller("fl", profile, 1.0 / RATE), smoothed_triangle(100.0, 500.0, 2e-4, 0.04),
                           profile, RATE)
    finally:
        d.close()
    return tracking_metrics(run)


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    d = SimDriver()
    d.open(stage_config(5))
    try:
        c = collect(d, rate_hz=RATE, chirp_to_hz=CHIRP_MAX_OF_RATE * RATE, chirp_s=0.3, points=300)
    finally:
        d.close()
    result = identify_dynamic(c.voltage_v, c.displacement_nm, 1.0 / RATE)
    fit = result.polished
    prof = dataclasses.replace(LAB, name="identified-stage", params=fit.params.paper(),
                               dynamics=Dynamics(fit.lag_s, fit.delay_s, fit.modes))
    path = write_profile(tmp_path_factory.mktemp("ident") / "stage.yaml", prof)
    return result, load_profile(path)


def test_the_identification_finds_both_modes(identified):
    result, prof = identified
    assert len(result.polished.modes) == 2, result.polished.modes
    assert len(prof.dynamics.modes) == 2


def test_fl_with_the_identified_profile_tracks_as_with_the_true_one(identified):
    _, prof = identified
    true = track(TRUE, seed=0)
    ident = track(prof, seed=0)
    assert true["rms_error_nm"] < 2.0  # the baseline itself tracks (docs/control.md: 1.05 nm rms)
    assert ident["rms_error_nm"] <= 1.5 * true["rms_error_nm"], (ident["rms_error_nm"], true["rms_error_nm"])
