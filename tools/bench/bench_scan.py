"""make bench: a fast scan on a stage with a mechanical mode, FL with the static and the dynamic profile.

The sim stage (``driver: sim`` with ``stage: {frequency_hz: 2500, damping_ratio: 0.03}``, the
lab-plate hysteresis, the MSN-400 emulator: 1/3 nm rms noise, 2 samples of 10 µs latency) tracks
a ±100 nm, 500 Hz triangle at 20 kHz (docs/control.md#a-stage-with-a-mechanical-mode):

* ``static``: FL with lab-plate and no mode (the mode inside the one-tick loop), at the default
  λT = 0.5 and at λT = 0.005 (the best of 0.005–0.2: a slower loop rings less);
* ``dynamic``: FL with the sim's true mode (``piezod.control.fl_mode``);
* ``f +2 %``, ``zeta +30 %``, ``f -2 %, zeta -30 %``, ``f +5 %``: FL with a mode off the truth;
* ``hysteresis 10 % off``: the true mode, the sim's hysteresis moved by 10 % (``with_mismatch``);
* ``identified``: the whole chain — ``collect`` with a 5 kHz chirp on the same stage (another noise
  seed), ``identify --model dynamic``, and FL with the profile it wrote.

The reference is ``fl_mode.smoothed_triangle`` (corners rounded over 2 × 0.2 ms, jerk-limited),
and the sharp triangle for the dynamic profile. RMS and max of the reading's error [nm] (after the
first 10 % / first period, ``piezod.control.metrics``), median over seeds 0–4 of the sensor noise.
"""

from __future__ import annotations

import dataclasses
import statistics

from piezod.control import make_controller
from piezod.control.fl_mode import smoothed_triangle
from piezod.control.metrics import tracking_metrics
from piezod.control.trajectory import Triangle
from piezod.model.dynamic import StageMode
from piezod.model.profile import Dynamics, load_profile, profile_mapping, with_mismatch
from piezod.runtime.lockstep import run_lockstep
from piezod.testing import started
from piezod_sim import SimDriver

RATE = 20_000.0
F_N, ZETA = 2500.0, 0.03
LATENCY_SAMPLES = 2  # at the sensor's 100 kHz: 20 µs
SEEDS = range(5)
# run_lockstep runs the daemon's engine: its jump check (100 nm a tick) and position limits (the reach
# + 10 %) trip on the static controllers' ringing within 2 ms and end the run, as the daemon would.
# Off here (and the tracking check, as in every lockstep run), to measure how large the ringing gets.
SCAN_SAFETY = {"max_error_nm": None, "max_jump_nm": None, "position_limits_nm": (-1e4, 1e4)}


def stage_profile(mode: StageMode | None):
    lab = load_profile("lab-plate")
    return dataclasses.replace(lab, name="lab-stage", dynamics=Dynamics(0.0, LATENCY_SAMPLES * 1e-5, mode))


def scan(ctrl_profile, traj, seed: int, noise_nm: float = 1.0 / 3.0, hysteresis_pct: float = 0.0,
         **options) -> dict:
    truth = with_mismatch(stage_profile(StageMode(F_N, ZETA)), hysteresis_pct)
    d = started(SimDriver(), {"profile": profile_mapping(truth), "stage": {"frequency_hz": F_N, "damping_ratio": ZETA},
                              "sensor": {"seed": seed, "noise_rms_nm": noise_nm, "latency_samples": LATENCY_SAMPLES}})
    run = run_lockstep(d, make_controller("fl", ctrl_profile, 1.0 / RATE, **options), traj, ctrl_profile, RATE,
                       safety=SCAN_SAFETY)
    return tracking_metrics(run)


def identified_profile():
    """collect (20 kHz, chirp to 5 kHz) on the sim stage, identify --model dynamic, the profile."""
    import tempfile
    from pathlib import Path

    from piezod.identify.calibrate import identified_profile as build
    from piezod.identify.calibrate import identify_dataset
    from piezod.identify.collect import collect
    from piezod.identify.data import read_csv

    d = SimDriver()
    d.open({"profile": "lab-plate", "stage": {"frequency_hz": F_N, "damping_ratio": ZETA}, "sensor": {"seed": 99}})
    c = collect(d, rate_hz=RATE, chirp_to_hz=2 * F_N)
    d.close()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "stage.csv"
        c.write_csv(path)
        data = read_csv(path)
        ident = identify_dataset(data, model="dynamic")
        return build(data, ident, "identified-stage")


def main() -> None:
    smooth = smoothed_triangle(100.0, 500.0, 2e-4, 0.04)
    sharp = Triangle(low_nm=-100.0, high_nm=100.0, period_s_=2e-3, duration_s=0.04)
    cases = [
        ("static (no mode)", stage_profile(None), smooth),
        ("static, lambda*dt = 0.005", stage_profile(None), smooth, {"lambda_per_s": 0.005 * RATE}),
        ("dynamic, true mode", stage_profile(StageMode(F_N, ZETA)), smooth),
        ("dynamic, f +2 %", stage_profile(StageMode(F_N * 1.02, ZETA)), smooth),
        ("dynamic, zeta +30 %", stage_profile(StageMode(F_N, ZETA * 1.3)), smooth),
        ("dynamic, f -2 %, zeta -30 %", stage_profile(StageMode(F_N * 0.98, ZETA * 0.7)), smooth),
        ("dynamic, f +5 %", stage_profile(StageMode(F_N * 1.05, ZETA)), smooth),
        ("dynamic, hysteresis 10 % off", stage_profile(StageMode(F_N, ZETA)), smooth, {}, 10.0),
        ("static, sharp triangle", stage_profile(None), sharp),
        ("dynamic, sharp triangle", stage_profile(StageMode(F_N, ZETA)), sharp),
    ]
    ident = identified_profile()
    m = ident.dynamics.mode
    cases.insert(3, (f"dynamic, identified ({m.frequency_hz:.5g} Hz, {m.damping_ratio:.4g})", ident, smooth))
    print(f"bench_scan: ±100 nm 500 Hz triangle (corners smoothed over 0.2 ms unless sharp) on the sim stage "
          f"f_n = {F_N:g} Hz, zeta = {ZETA:g}, FL at {RATE:g} Hz, 1/3 nm rms noise, median of {len(SEEDS)} seeds")
    print(f"{'controller profile':<44}{'rms nm':>9}{'max nm':>9}")
    for name, prof, traj, *extra in cases:
        opts = extra[0] if extra else {}
        pct = extra[1] if len(extra) > 1 else 0.0
        ms = [scan(prof, traj, s, hysteresis_pct=pct, **opts) for s in SEEDS]
        rms = statistics.median(m["rms_error_nm"] for m in ms)
        mx = statistics.median(m["max_error_nm"] for m in ms)
        print(f"{name:<44}{rms:>9.3g}{mx:>9.3g}")


if __name__ == "__main__":
    main()
