"""make bench: FL on a two-mode stage with the IDENTIFIED profile against FL with the TRUE profile.

The stage (``driver: sim``, docs/sim.md#a-stage-with-a-mechanical-mode): the lab-plate hysteresis,
then a 10 µs lag and two modes, 2.4 kHz ζ 0.02 r 0.75 and 6.5 kHz ζ 0.04 r 0.25, read by the
MSN-400 emulator (1/3 nm rms noise) with a latency of 1.37 samples at 20 kHz (68.5 µs).

1. **Data.** ``piezod.identify.collect.collect`` at 20 kHz on that stage (noise seed 99): the
   full-range loops, then a 1 s chirp to 9 kHz — the most ``collect`` allows at 20 kHz (0.45·rate);
   the identification guide's 2× the top mode would be 13 kHz, so the 6.5 kHz mode is chirped
   through only to 1.38× its frequency.
2. **Identification.** ``identify_dynamic(x, y, dt)`` with nothing fixed: the latency, the lag and
   the number of modes come from the data. Its numbers are printed against the truth.
3. **Tracking.** FL (``make_controller("fl", …)``, the default λ) at 20 kHz in lockstep
   (``piezod.runtime.lockstep.run_lockstep``, as ``piezocal simulate`` and bench_scan.py) on a
   fresh driver of the same stage, the ±100 nm 500 Hz triangle smoothed over 2 × 0.2 ms
   (``fl_mode.smoothed_triangle``, 40 ms), with the controller's profile:

   * ``true``: lab-plate with the stage's true lag, latency and two modes (the baseline);
   * ``identified``: the identification's hysteresis, latency, lag and modes;
   * ``one mode``: lab-plate, the true lag and latency, the dominant mode alone (residue 1);
   * ``identified, one mode``: the identification's one-mode trial (its order 1, before BIC chose);
   * ``static``: lab-plate with no modes and no lag (the latency known), the default λT = 0.5.

   RMS and max of the reading's error [nm] after the first period (``piezod.control.metrics``),
   median over sensor noise seeds 0, 1, 2; the ratio identified / true (acceptance: ≤ 1.5×).

No assertion on wall-clock time; the identification's wall time is printed for information.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import time

from piezod.control import make_controller
from piezod.control.fl_mode import smoothed_triangle
from piezod.control.metrics import tracking_metrics
from piezod.identify.collect import CHIRP_MAX_OF_RATE, collect
from piezod.identify.dynamic import DynamicFit, identify_dynamic
from piezod.model.dynamic import StageMode
from piezod.model.profile import Dynamics, Profile, load_profile
from piezod.runtime.lockstep import run_lockstep
from piezod.testing import started
from piezod_sim import SimDriver

RATE = 20_000.0
LAG_S = 1.0e-5
LATENCY_S = 1.37 / RATE  # 68.5 µs: 6.85 periods of the 100 kHz sensor
MODES = (StageMode(2400.0, 0.02, 0.75), StageMode(6500.0, 0.04, 0.25))
STAGE = {"modes": [{**m.as_dict(), "residue": m.residue} for m in MODES], "lag_s": LAG_S, "latency_s": LATENCY_S}
CHIRP_TO_HZ = CHIRP_MAX_OF_RATE * RATE  # 9 kHz: collect refuses more at 20 kHz
COLLECT_SEED = 99
SEEDS = (0, 1, 2)
ACCEPT_RATIO = 1.5


def stage_config(seed: int) -> dict:
    return {"profile": "lab-plate", "stage": STAGE, "sensor": {"seed": seed}}


def collect_stage(seed: int = COLLECT_SEED, chirp_s: float = 1.0, points: int = 1000):
    d = SimDriver()
    d.open(stage_config(seed))
    try:
        return collect(d, rate_hz=RATE, chirp_to_hz=CHIRP_TO_HZ, chirp_s=chirp_s, points=points)
    finally:
        d.close()


def with_dynamics(name: str, dynamics: Dynamics, params=None) -> Profile:
    lab = load_profile("lab-plate")
    return dataclasses.replace(lab, name=name, params=lab.params if params is None else params, dynamics=dynamics)


def profile_of(fit: DynamicFit, name: str = "identified-stage") -> Profile:
    return with_dynamics(name, Dynamics(fit.lag_s, fit.delay_s, fit.modes), fit.params.paper())


def true_profile() -> Profile:
    return with_dynamics("true-stage", Dynamics(LAG_S, LATENCY_S, MODES))


def one_mode_profile() -> Profile:
    m = MODES[0]  # the dominant one: the largest |r|/ζ (fl_mode.dominant_mode)
    return with_dynamics("one-mode-stage", Dynamics(LAG_S, LATENCY_S, (StageMode(m.frequency_hz, m.damping_ratio),)))


def static_profile() -> Profile:
    return with_dynamics("static-stage", Dynamics(0.0, LATENCY_S, ()))


def scan(ctrl_profile: Profile, traj, seed: int) -> dict:
    """FL with ctrl_profile on a fresh sim stage (noise seed ``seed``), lockstep at RATE."""
    d = started(SimDriver(), stage_config(seed))
    try:
        run = run_lockstep(d, make_controller("fl", ctrl_profile, 1.0 / RATE), traj, ctrl_profile, RATE)
    finally:
        d.close()
    return tracking_metrics(run)


def print_identified(fit: DynamicFit) -> None:
    """The identification's numbers against the truth."""
    q = load_profile("lab-plate").params.normalized().as_dict()
    got = fit.params.as_dict()
    print(f"  {'':<22}{'identified':>14}{'true':>14}{'error':>12}")

    def row(name, a, b, absolute=""):
        err = f"{a - b:+.3f} {absolute}" if absolute else f"{100 * (a / b - 1):+.3f} %"
        print(f"  {name:<22}{a:>14.6g}{b:>14.6g}{err:>12}")

    for k in ("rho", "sigma", "n", "kappa_x", "kappa_w"):
        row(k, got[k], q[k])
    row("latency [us]", 1e6 * fit.delay_s, 1e6 * LATENCY_S, "us")
    row("lag [us]", 1e6 * fit.lag_s, 1e6 * LAG_S, "us")
    # each true mode against the identified one nearest in frequency; the others are extra
    left = list(fit.modes)
    for i, t in enumerate(MODES):
        if not left:
            print(f"  mode {i + 1} ({t.frequency_hz:g} Hz): NOT IDENTIFIED")
            continue
        m = min(left, key=lambda m: abs(math.log(m.frequency_hz / t.frequency_hz)))
        left.remove(m)
        for k in ("frequency_hz", "damping_ratio", "residue"):
            row(f"mode {i + 1} {k}", getattr(m, k), getattr(t, k))
    for m in left:
        print(f"  extra mode: {m.frequency_hz:.6g} Hz, zeta {m.damping_ratio:.4g}, residue {m.residue:.4g}")
    if len(fit.modes) != len(MODES):
        print(f"  WRONG NUMBER OF MODES: {len(fit.modes)} identified, the stage has {len(MODES)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chirp-s", type=float, default=1.0, help="the collect's chirp length [s] (default 1)")
    args = ap.parse_args()
    print(f"bench_identify_fl: FL at {RATE:g} Hz on the two-mode sim stage "
          f"({', '.join(f'{m.frequency_hz:g} Hz zeta {m.damping_ratio:g} r {m.residue:g}' for m in MODES)}, "
          f"lag {1e6 * LAG_S:g} us, latency {1e6 * LATENCY_S:g} us, 1/3 nm rms noise), identified profile against true")
    c = collect_stage(chirp_s=args.chirp_s)
    x, y = c.voltage_v, c.displacement_nm
    print(f"  data: collect at {RATE:g} Hz, chirp {c.settings['chirp_from_hz']:g} -> {c.settings['chirp_to_hz']:g} Hz "
          f"over {c.settings['chirp_s']:g} s (the most collect allows: 0.45 x rate; 2.2 x the top mode would be "
          f"{2.2 * MODES[-1].frequency_hz:g} Hz), {x.size} samples, noise seed {COLLECT_SEED}")
    t0 = time.perf_counter()
    r = identify_dynamic(x, y, 1.0 / RATE)
    wall = time.perf_counter() - t0
    fit = r.polished
    print(f"  identify_dynamic (nothing fixed): {wall:.1f} s, {r.evaluations} evaluations, {len(fit.modes)} modes, "
          f"rmse {fit.rmse_nm:.4f} nm (noise floor {r.noise_floor_nm:.4f} nm); orders tried: "
          + ", ".join(f"{o.order} (BIC {o.bic:.0f}, rmse {o.fit.rmse_nm:.4f} nm)" for o in r.orders))
    if r.at_bound:
        print(f"  at a bound of the search range: {', '.join(r.at_bound)}")
    print_identified(fit)

    traj = smoothed_triangle(100.0, 500.0, 2e-4, 0.04)
    cases = [("true (lab-plate + the true dynamics)", true_profile()),
             (f"identified ({len(fit.modes)} modes)", profile_of(fit)),
             ("one mode (the dominant, r = 1, true lag)", one_mode_profile())]
    one = next((o.fit for o in r.orders if o.order == 1), None)
    if one is not None and fit.modes and len(fit.modes) != 1:
        cases.append((f"identified, one mode ({one.modes[0].frequency_hz:.5g} Hz, lag {1e6 * one.lag_s:.3g} us, "
                      f"latency {1e6 * one.delay_s:.3g} us)", profile_of(one, "identified-one-mode")))
    cases.append(("static (no modes, no lag)", static_profile()))
    print(f"  tracking: ±100 nm 500 Hz triangle (corners smoothed over 2 x 0.2 ms), 40 ms, median of noise seeds "
          f"{', '.join(map(str, SEEDS))}")
    print(f"  {'controller profile':<64}{'rms nm':>9}{'max nm':>9}   per seed rms")
    res = {}
    for name, prof in cases:
        ms = [scan(prof, traj, s) for s in SEEDS]
        rms = statistics.median(m["rms_error_nm"] for m in ms)
        mx = statistics.median(m["max_error_nm"] for m in ms)
        res[name] = (rms, mx)
        per_seed = [m["rms_error_nm"] for m in ms]
        print(f"  {name:<64}{rms:>9.3f}{mx:>9.3f}   {', '.join(f'{v:.3f}' for v in per_seed)}")
    (t_rms, t_max), (i_rms, i_max) = res[cases[0][0]], res[cases[1][0]]
    ratio = i_rms / t_rms
    print(f"  ratio identified / true: rms {ratio:.3f}x, max {i_max / t_max:.3f}x "
          f"(acceptance rms <= {ACCEPT_RATIO:g}x: {'met' if ratio <= ACCEPT_RATIO else 'NOT MET'})")


if __name__ == "__main__":
    main()
