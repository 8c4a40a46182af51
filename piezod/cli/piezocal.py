"""piezocal: the calibration tool (docs/piezocal.md, docs/identify.md).

Subcommands: check (the BIBO class of profiles), sweep (find the excitation frequency), collect
(record identification data on a rig), identify (a profile from that data), predict (a profile's
open-loop displacement for a voltage file), simulate (a lockstep tracking run on the simulated rig).
Each parses its arguments, calls the core, and prints; exit 0 ok, 1 the verdict failed, 2 bad input."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
from pathlib import Path

from piezod import __version__
from piezod.cli import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK, join_ranges
from piezod.cli._report import fmt, json_safe, print_check, print_identification
from piezod.driver import Driver, DriverConfigError, DriverNotFoundError, UnsupportedError, create_driver
from piezod.errors import ProfileError
from piezod.model.check import ProfileCheck, check_profile
from piezod.model.profile import load_profile
from piezod.yamlfile import YamlFileError, load_mapping


def cmd_check(args: argparse.Namespace) -> int:
    checks: list[ProfileCheck] = []
    errors: list[str] = []
    for name in args.profiles:
        try:
            checks.append(check_profile(load_profile(name)))
        except ProfileError as exc:
            errors.append(str(exc))
    if args.json:
        doc = {
            "profiles": [c.as_dict() for c in checks],
            "errors": errors,
            "all_stable": not errors and all(c.ok for c in checks),
        }
        print(json.dumps(json_safe(doc), indent=2))
    else:
        for i, c in enumerate(checks):
            if i:
                print()
            print_check(c)
    for e in errors:
        print(f"piezocal check: error: {e}", file=sys.stderr)
    if errors:
        return EXIT_BAD_INPUT
    return EXIT_OK if all(c.ok for c in checks) else EXIT_FAILED


def _fail(command: str, message: str) -> int:
    print(f"piezocal {command}: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _add_driver_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--driver", default="sim", help="installed driver name (default: sim)")
    parser.add_argument("--driver-config", metavar="FILE.yaml", help="the driver's configuration (a YAML mapping)")


def _open_driver(args: argparse.Namespace, capability: str, what: str) -> tuple[Driver, dict]:
    """The driver named by --driver, opened with --driver-config; refuses one without ``capability``.
    Returns (driver, config); the caller closes the driver (``with driver:``). Errors in the file
    name it: ``<file>: <what>``."""
    path = args.driver_config
    config = load_mapping(path) if path else {}
    driver = create_driver(args.driver)
    try:
        caps = driver.open(config)
    except DriverConfigError as exc:
        raise DriverConfigError(f"{path}: {exc}" if path else str(exc)) from None
    if not getattr(caps, capability):
        driver.close()
        raise UnsupportedError(f"driver {args.driver!r} cannot {what}")
    return driver, config


def cmd_sweep(args: argparse.Namespace) -> int:
    import numpy as np

    from piezod.identify.modes import find_modes

    if not (0 < args.f_from < args.f_to) or args.points < 3:
        return _fail("sweep", f"--from {args.f_from:g} --to {args.f_to:g} --points {args.points}: needs "
                     "0 < from < to and at least 3 points")
    freqs = np.linspace(args.f_from, args.f_to, args.points)
    try:
        driver, _ = _open_driver(args, "sweep", "sweep")
        with driver:
            driver.start()
            result = driver.sweep(freqs, args.amplitude)
    except (DriverNotFoundError, DriverConfigError, UnsupportedError, YamlFileError) as exc:
        return _fail("sweep", str(exc))
    analysis = find_modes(result.frequency_hz, result.magnitude_nm)
    if args.out:
        np.savetxt(args.out, np.column_stack([result.frequency_hz, result.magnitude_nm]), delimiter=",",
                   header="frequency_hz,magnitude_nm", comments="", fmt="%.10g")
    if args.plot and analysis.modes:
        from piezod.plotting import plot_sweep

        plot_sweep(args.plot, result.frequency_hz, result.magnitude_nm, analysis,
                   drive_amplitude_v=result.drive_amplitude_v, title=f"piezocal sweep ({args.driver})")
    modes = [{"frequency_hz": m.frequency_hz, "magnitude_nm": m.magnitude_nm, "q_estimate": m.q_estimate}
             for m in analysis.modes]
    if args.json:
        print(json.dumps({
            "driver": args.driver,
            "drive_amplitude_v": result.drive_amplitude_v,
            "from_hz": args.f_from, "to_hz": args.f_to, "points": args.points,
            "base_mode_hz": modes[0]["frequency_hz"] if modes else None,
            "base_mode_magnitude_nm": modes[0]["magnitude_nm"] if modes else None,
            "modes": modes,
            "csv": args.out, "plot": args.plot,
        }, indent=2))
    elif modes:
        b = analysis.base
        print(f"base mode    {b.frequency_hz / 1e3:.2f} kHz   {b.magnitude_nm:.4g} nm at "
              f"{result.drive_amplitude_v:g} V   Q ~ {fmt(b.q_estimate)}")
        for m in analysis.modes[1:]:
            print(f"other mode   {m.frequency_hz / 1e3:.2f} kHz   {m.magnitude_nm:.4g} nm   "
                  f"Q ~ {fmt(m.q_estimate)}")
    if not modes:
        print("piezocal sweep: no mode found in the scanned range", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def cmd_simulate(args: argparse.Namespace) -> int:
    import numpy as np

    from piezod.control import ControllerConfigError, make_controller
    from piezod.control.fl import noise_floor_nm
    from piezod.control.metrics import tracking_metrics
    from piezod.control.trajectory import TrajectoryError, named_or_file, validate
    from piezod.runtime.lockstep import sim_config, simulate, trajectory_limits

    if not (math.isfinite(args.rate) and 0 < args.rate <= 100_000):
        return _fail("simulate", f"--rate {args.rate:g}: needs 0 < rate <= 100000 Hz (the sensor's rate)")
    if not (math.isfinite(args.mismatch) and abs(args.mismatch) < 50):
        return _fail("simulate", f"--mismatch {args.mismatch:g}: needs |mismatch| < 50 %")
    try:
        profile = load_profile(args.profile)
        traj = named_or_file(args.trajectory)
        if args.duration is not None:
            if not (math.isfinite(args.duration) and args.duration > 0):
                raise TrajectoryError("duration_s", f"--duration {args.duration:g} must be > 0")
            traj = dataclasses.replace(traj, duration_s=args.duration)
        # the trajectory against the device's limits first: a refusal costs no compiled kernel (the
        # controller's and the simulator's, seconds on a fresh install) and no simulator
        validate(traj, trajectory_limits(profile, 1.0 / args.rate))
        if args.controller != "fl" and args.lam is not None:
            raise ControllerConfigError("--lambda applies to --controller fl only")
        options = ({"lambda_per_s": args.lam, "allow_lambda_dt_above_1": args.allow_lambda_dt_above_1}
                   if args.controller == "fl" else {})
        controller = make_controller(args.controller, profile, 1.0 / args.rate, **options)
        sim = sim_config(load_profile(args.twin) if args.twin else profile, args.seed, args.noise, args.fidelity,
                         args.stage, mismatch_pct=args.mismatch)
        run = simulate(controller, traj, profile, args.rate, sim)
    except TrajectoryError as exc:  # a limit of the device's: the message names the file it is about too
        return _fail("simulate", str(exc) if exc.source else f"{args.trajectory}: {exc}")
    except (ProfileError, ControllerConfigError, DriverConfigError, DriverNotFoundError) as exc:
        return _fail("simulate", str(exc))
    m = tracking_metrics(run)
    noise, desc = args.noise, controller.describe()
    floor = noise_floor_nm(noise, desc["lambda_dt"]) if args.controller == "fl" else None
    doc = {**m, "noise_floor_nm": floor, "noise_rms_nm": noise, "trajectory": traj.spec(), "controller": desc,
           "rate_hz": args.rate, "mismatch_pct": args.mismatch, "seed": args.seed, "profile": profile.name,
           "fidelity": args.fidelity}
    if args.rrd:
        from piezod.runlog.simulated import record_simulation

        record_simulation(args.rrd, run, profile.name, args.controller, args.rate, args.mismatch, sim, m)
        doc["rrd"] = args.rrd
    if args.plot:
        from piezod.plotting import plot_tracking

        e = run["position_nm"] - traj.position_nm(run["measured_at_s"])
        lam = f", lambda*dt = {desc['lambda_dt']:g}" if "lambda_dt" in desc else ""
        plot_tracking(args.plot, run["t_s"], run["setpoint_nm"], run["position_nm"], e, run["voltage_v"],
                      title=f"{traj.kind} with {args.controller}{lam} at {args.rate:g} Hz, mismatch "
                      f"{args.mismatch:+g} %",
                      subtitle=f"rms error {m['rms_error_nm']:.3g} nm, max {m['max_error_nm']:.3g} nm, "
                      f"noise {noise:.3g} nm rms")
        doc["plot"] = args.plot
    if args.json:
        print(json.dumps(json_safe(doc), indent=2,
                         default=lambda o: o.item() if isinstance(o, np.generic) else str(o)))
    else:
        def nm(v):
            return "-" if v is None else f"{v:.4g} nm"

        st = m["settling_time_s"]
        print(f"{traj.kind} / {args.controller}  at {args.rate:g} Hz, {m['ticks']} ticks, "
              f"mismatch {args.mismatch:+g} %")
        print(f"  rms error          {nm(m['rms_error_nm'])}   (from t = {m['eval_from_s'] * 1e3:g} ms)")
        print(f"  max error          {nm(m['max_error_nm'])}")
        print(f"  steady-state error {nm(m['steady_state_error_nm'])}")
        print(f"  settling time      {'never' if st is None else f'{st * 1e3:.3g} ms'}")
        print(f"  overshoot          {m['overshoot_pct']:.3g} % ({m['overshoot_nm']:.3g} nm)")
        print(f"  peak voltage       {m['peak_voltage_v']:.4g} V")
        if floor is not None:
            print(f"  noise floor        {floor:.3g} nm   (sigma sqrt(lambda T/(2 - lambda T)))")
    return EXIT_OK


def _parse_range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(":"))
    except ValueError:
        raise ValueError(f"--range {text!r}: MIN:MAX in volts, e.g. -10:10") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError(f"--range {text!r}: needs finite MIN < MAX")
    return lo, hi


def cmd_collect(args: argparse.Namespace) -> int:
    from piezod.identify.collect import CollectError, collect

    try:
        range_v = _parse_range(args.range) if args.range else None
        driver, config = _open_driver(args, "acquire", "acquire a block")
        with driver:
            data = collect(driver, range_v=range_v, cycles=args.cycles, points=args.points, rate_hz=args.rate,
                           sweep=not args.no_sweep, chirp_to_hz=args.chirp_to, chirp_s=args.chirp_s,
                           chirp_amplitude_v=args.chirp_amplitude,
                           provenance={"piezocal": "collect", "driver": args.driver, "driver_config": config})
    except (DriverNotFoundError, DriverConfigError, UnsupportedError, YamlFileError, CollectError, ValueError) as exc:
        return _fail("collect", str(exc))
    data.write_csv(args.out)
    lo, hi = data.settings["range_v"]
    doc = {"out": args.out, "samples": int(data.t_s.size), "duration_s": data.duration_s, "range_v": [lo, hi],
           **{k: data.settings[k] for k in ("lag_s", "base_mode_hz", "q", "delay_s", "chirp_from_hz", "chirp_to_hz",
                                            "chirp_s", "chirp_amplitude_v") if k in data.settings}}
    print(json.dumps(doc, indent=2) if args.json else
          f"wrote {args.out}: {doc['samples']} samples over {doc['duration_s']:.3g} s, {lo:g} .. {hi:g} V")
    return EXIT_OK


def cmd_identify(args: argparse.Namespace) -> int:
    import numpy as np

    from piezod.identify.data import DataError, read_csv
    from piezod.model.profile import write_profile

    try:
        if args.from_run is not None:
            from piezod.runlog.fromrun import dataset_from_run

            data = dataset_from_run(args.runs_dir, args.from_run, args.axis)
            args.data = data.path  # the run's .rrd: what the messages and --rrd below name
        else:
            data = read_csv(args.data)  # before the identification's imports: a bad file is refused at once
    except DataError as exc:
        return _fail("identify", str(exc))
    from piezod.identify.calibrate import identified_profile, identify_dataset
    if (args.particles is not None and args.particles < 2) or (args.iters is not None and args.iters < 1):
        return _fail("identify", "--particles must be >= 2 and --iters >= 1")
    dynamic_only = [f for f, v in (("--delay-s", args.delay_s), ("--lag-s", args.lag_s), ("--modes", args.modes),
                                   ("--max-delay-s", args.max_delay_s)) if v is not None]
    if dynamic_only and args.model != "dynamic":
        return _fail("identify", f"{', '.join(dynamic_only)}: only with --model dynamic")
    for flag, v in (("--delay-s", args.delay_s), ("--lag-s", args.lag_s)):
        if v is not None and not (math.isfinite(v) and 0 <= v <= 1.0):
            return _fail("identify", f"{flag} {v}: a time in seconds, 0 <= {flag[2:]} <= 1")
    if args.max_delay_s is not None and not (math.isfinite(args.max_delay_s) and 0 < args.max_delay_s <= 1.0):
        return _fail("identify", f"--max-delay-s {args.max_delay_s}: 0 < max-delay-s <= 1")
    if args.modes is not None and not 1 <= args.modes <= 4:
        return _fail("identify", f"--modes {args.modes}: 1 to 4 modes")
    if args.starts < 1:
        return _fail("identify", f"--starts {args.starts}: at least 1")
    if args.n_fixed is not None and not (math.isfinite(args.n_fixed) and args.n_fixed >= 1):
        return _fail("identify", f"--n-fixed {args.n_fixed}: n >= 1")
    try:
        ident = identify_dataset(data, space=args.space, n_fixed=args.n_fixed, particles=args.particles,
                                 iters=args.iters, seed=args.seed, verbose=not args.json, model=args.model,
                                 delay_s=args.delay_s, lag_s=args.lag_s, modes=args.modes, starts=args.starts,
                                 max_delay_s=args.max_delay_s)
    except ValueError as exc:  # not uniformly sampled, too short, a mode not excited, a latency beyond the range
        return _fail("identify", f"{args.data}: {exc}" if not str(exc).startswith(args.data) else str(exc))
    name = args.name or Path(args.out).stem
    try:
        profile = identified_profile(data, ident, name, args.out)
    except ProfileError as exc:
        return _fail("identify", f"the identified profile does not validate: {exc}")
    write_profile(args.out, profile, header="# written by piezocal identify; see provenance\n")
    x, y = data.voltage_v, data.displacement_nm
    params, q, rmse, noise = ident.params, ident.normalized, ident.rmse_nm, ident.noise_floor_nm
    doc = {"out": args.out, **ident.fit, "wall_s": ident.wall_s, "class": ident.stability.bw_class,
           "bibo_stable": ident.stability.bibo_stable, "hysteresis_ratio": ident.hysteresis_ratio,
           "normalized": q.as_dict(), "paper": params.as_dict(), **ident.report}
    if ident.mode is not None:
        doc["mode"] = ident.mode.as_dict()
    if args.plot or args.rrd:
        from piezod.model.dynamic import predict

        dyn = profile.dynamics
        dynamic = bool(ident.modes)
        fitted = predict(params, x, float(np.median(np.diff(data.t_s))), dyn.lag_s if dynamic else 0.0,
                         delay_s=dyn.delay_s if dynamic else 0.0, modes=ident.modes)
    if args.plot:
        from piezod.plotting import plot_identification

        plot_identification(args.plot, data.t_s, x, y, fitted.y_nm, title=f"piezocal identify: {name}")
        doc["plot"] = args.plot
    if args.rrd:
        from piezod.runlog.recorder import RunRecorder

        nan = np.full(x.size, np.nan)
        rec = RunRecorder(args.rrd, f"identify-{name}", "x", {
            "profile": name, "controller": {"controller": "none (identification data)"},
            "trajectory": {"kind": "collected data", "file": str(args.data), "sha256": data.sha256},
            "driver": data.settings.get("driver", "unknown"), "fit": ident.fit, "normalized": q.as_dict(),
            "source": "piezocal identify: position/measured is the data, position/setpoint the identified model"},
            float(data.t_s[0]))
        rec.write({"t_s": data.t_s, "position_nm": y, "setpoint_nm": fitted.y_nm, "error_nm": y - fitted.y_nm,
                   "voltage_v": x, "z": fitted.z, "lateness_us": nan, "compute_us": nan})
        rec.event(float(data.t_s[-1]), f"identified: RMSE {rmse:.4g} nm, noise floor {noise:.4g} nm")
        rec.close()
        doc["rrd"] = args.rrd
    if args.json:
        print(json.dumps(json_safe({k: v for k, v in doc.items() if k != "history_rmse_nm"} |
                                    {"history_rmse_nm": doc.get("history_rmse_nm")}), indent=2))
    else:
        print_identification(args, ident)
    if not ident.fit_ok:
        print(f"piezocal identify: the model leaves {rmse:.3g} nm rms, twice the data's noise ({noise:.3g} nm): "
              "the fit is poor", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def cmd_predict(args: argparse.Namespace) -> int:
    import numpy as np

    from piezod.errors import FiniteEscapeError
    from piezod.identify.data import DataError, read_voltage_csv
    from piezod.identify.dynamic import sample_period_s
    from piezod.model.dynamic import predict

    try:
        profile = load_profile(args.profile)
        t, v = read_voltage_csv(args.data)
        lo, hi = profile.voltage_range_v
        out = np.flatnonzero((v < lo) | (v > hi))
        if out.size:
            raise DataError(args.data, f"sample {out[0]} (t = {t[out[0]]:g} s): voltage {v[out[0]]:g} V is outside the "
                            f"profile's range [{lo:g}, {hi:g}] V")
        dyn = profile.dynamics
        dynamic = bool(dyn.modes)
        if dynamic and t.size < 2:
            raise DataError(args.data, "one sample: a dynamic profile needs a sample period")
        dt = sample_period_s(t, args.data) if dynamic else 1.0
        pred = predict(profile.params, v, dt, dyn.lag_s if dynamic else 0.0, delay_s=dyn.delay_s if dynamic else 0.0,
                       z_init=0.0, modes=dyn.modes)
    except (ProfileError, DataError, ValueError) as exc:
        return _fail("predict", str(exc))
    except FiniteEscapeError as exc:
        return _fail("predict", f"{args.profile}: the model's state escapes on this path ({exc})")
    body = np.column_stack([t, v, pred.y_nm])
    with open(args.out, "w", encoding="utf-8") as fh:
        fh.write(f"# piezocal predict --profile {args.profile} --data {args.data}: open loop from rest "
                 f"({'dynamic' if dynamic else 'static'} model)\n")
        fh.write("time,voltage,displacement\n")
        np.savetxt(fh, body, delimiter=",", fmt=["%.9f", "%.9g", "%.9g"])
    doc = {"out": args.out, "samples": int(t.size), "model": "dynamic" if dynamic else "static",
           "profile": profile.name, "displacement_nm": [float(pred.y_nm.min()), float(pred.y_nm.max())]}
    if dynamic:
        if len(dyn.modes) == 1:
            doc["mode"] = dyn.modes[0].as_dict()
        doc["modes"] = [{**m.as_dict(), "residue": m.residue} for m in dyn.modes]
        doc["delay_s"], doc["lag_s"] = dyn.delay_s, dyn.lag_s
        doc["sample_period_s"] = dt
    print(json.dumps(doc, indent=2) if args.json else
          f"wrote {args.out}: {t.size} samples, {doc['model']} model, displacement "
          f"{doc['displacement_nm'][0]:.6g} .. {doc['displacement_nm'][1]:.6g} nm")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="piezocal", description=__doc__)
    parser.add_argument("--version", action="version", version=f"piezocal {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    check = sub.add_parser(
        "check",
        help="classify profiles (seed Table 2), their bound, hysteresis ratio and reach",
        description="Exit 0 when every profile is BIBO stable from its z(0) (0 unless the profile "
        "sets z_init), 1 when one is not, 2 on bad input.",
    )
    check.add_argument("profiles", nargs="+", metavar="PROFILE",
                       help="a profile file, or the name of a shipped one (lab-plate)")
    check.add_argument("--json", action="store_true", help="print one JSON document")
    check.set_defaults(func=cmd_check)
    sweep = sub.add_parser(
        "sweep",
        help="scan the excitation frequency and find the plate's base mode (seed Fig. 4)",
        description="Drive a fixed amplitude, step the excitation frequency, and report the modes; "
        "the base mode (largest displacement) is the frequency to excite. Exit 0 when a mode is found, "
        "1 when none is, 2 on bad input.",
    )
    _add_driver_args(sweep)
    sweep.add_argument("--from", dest="f_from", type=float, default=1_000.0, metavar="HZ",
                       help="first frequency [Hz] (default 1000)")
    sweep.add_argument("--to", dest="f_to", type=float, default=500_000.0, metavar="HZ",
                       help="last frequency [Hz] (default 500000)")
    sweep.add_argument("--points", type=int, default=500, metavar="N", help="frequencies (default 500)")
    sweep.add_argument("--amplitude", type=float, default=5.0, metavar="V",
                       help="drive amplitude [V] (default 5, as the seed's Fig. 5)")
    sweep.add_argument("--out", metavar="FILE.csv", help="write frequency_hz,magnitude_nm")
    sweep.add_argument("--plot", metavar="FILE.png", help="plot magnitude against frequency")
    sweep.add_argument("--json", action="store_true", help="print one JSON document")
    sweep.set_defaults(func=cmd_sweep)
    sim = sub.add_parser(
        "simulate",
        help="a lockstep tracking run on the simulated rig: the seed's experiments (Fig. 10-11)",
        description="Runs a trajectory with a controller on the simulated rig through the loop core, tick by "
        "tick as fast as the CPU allows, and prints the tracking figures. The twin's true parameters are the "
        "profile's moved by --mismatch per cent (0: the exact model). Exit 0, or 2 on bad input.",
    )
    sim.add_argument("--trajectory", default="trapezoid",
                     help="square (seed Trajectory 1), trapezoid (Trajectory 2), or a spec/CSV file")
    sim.add_argument("--controller", choices=["fl", "pi", "open"], default="fl")
    sim.add_argument("--lambda", dest="lam", type=float, metavar="L", help="FL error decay rate [1/s] "
                     "(default 0.5 x rate: lambda*dt = 0.5)")
    sim.add_argument("--allow-lambda-dt-above-1", action="store_true",
                     help="let lambda*dt exceed 1 (it overshoots; 2 and above is refused)")
    sim.add_argument("--rate", type=float, default=10_000.0, metavar="HZ", help="loop rate (default 10000)")
    sim.add_argument("--mismatch", type=float, default=0.0, metavar="PCT",
                     help="per cent between the profile and the twin's truth (default 0)")
    sim.add_argument("--seed", type=int, default=0, help="the sensor noise seed")
    sim.add_argument("--noise", type=float, default=1.0 / 3.0, metavar="NM",
                     help="sensor noise rms [nm] (default 1/3: the MSN-400's 1 nm accuracy as 3 sigma)")
    sim.add_argument("--profile", default="lab-plate", help="the controller's profile (default lab-plate)")
    sim.add_argument("--duration", type=float, metavar="S", help="run length [s] (default: the trajectory's)")
    sim.add_argument("--fidelity", choices=["envelope", "carrier"], default="envelope")
    sim.add_argument("--stage", metavar="F_HZ:ZETA", help="the sim's DC-driven stage with one mechanical mode "
                     "(e.g. 2500:0.03; the controller compensates it if --profile has dynamics.mode)")
    sim.add_argument("--plot", metavar="FILE.png", help="y, y_m, e and the voltage against time")
    sim.add_argument("--rrd", metavar="FILE.rrd", help="also record the run for the Rerun viewer")
    sim.add_argument("--twin", metavar="PROFILE", help="the twin's true profile (default: --profile itself, "
                     "moved by --mismatch)")
    sim.add_argument("--json", action="store_true", help="print one JSON document")
    sim.set_defaults(func=cmd_simulate)
    col = sub.add_parser("collect", help="record identification data: the full-range excitation with minor loops")
    _add_driver_args(col)
    col.add_argument("--out", required=True, metavar="FILE.csv")
    col.add_argument("--range", metavar="MIN:MAX", help="voltage range [V] (default: the driver's)")
    col.add_argument("--cycles", type=int, default=2, help="full-range cycles before the minor loops (default 2)")
    col.add_argument("--points", type=int, default=1000, help="samples per full-range sweep (default 1000)")
    col.add_argument("--rate", type=float, default=1000.0, metavar="HZ",
                     help="sample rate (default 1000: each sample settles the plate's 59 us envelope)")
    col.add_argument("--no-sweep", action="store_true", help="do not measure the base mode's lag first")
    col.add_argument("--chirp-to", type=float, metavar="HZ",
                     help="then a logarithmic chirp from HZ/100 to HZ around mid-range, to show a stage's mechanical "
                     "mode (choose >= 2 f_n, with --rate >= 10 f_n; HZ <= 0.45 x rate)")
    col.add_argument("--chirp-s", type=float, default=1.0, metavar="S", help="the chirp's duration (default 1 s)")
    col.add_argument("--chirp-amplitude", type=float, metavar="V",
                     help="the chirp's amplitude (default 2.5 %% of the range)")
    col.add_argument("--json", action="store_true")
    col.set_defaults(func=cmd_collect)
    idf = sub.add_parser("identify", help="identify a profile from collected data (PSO + local polish)")
    src = idf.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", metavar="FILE.csv")
    src.add_argument("--from-run", metavar="RUN_ID", help="a past run's recording instead of --data: its voltage "
                     "and measured position (docs/identify.md#from-a-recorded-run)")
    idf.add_argument("--runs-dir", default="./runs", metavar="DIR", help="the daemon's runs_dir (default ./runs)")
    idf.add_argument("--axis", metavar="AXIS", help="the run's axis (default: any axis under --runs-dir)")
    idf.add_argument("--out", required=True, metavar="PROFILE.yaml")
    idf.add_argument("--name", help="the profile's name (default: the file's stem)")
    idf.add_argument("--n-fixed", type=float, metavar="N", help="fix the Bouc-Wen exponent n")
    idf.add_argument("--particles", type=int, help="the swarm's particles (default 30; dynamic 16)")
    idf.add_argument("--iters", type=int, help="the swarm's iterations (default 40; dynamic 20)")
    idf.add_argument("--seed", type=int, default=0)
    idf.add_argument("--space", choices=["normalized", "paper"], default="normalized",
                     help="search the 5 identifiable numbers (default) or the seed's 7")
    idf.add_argument("--model", choices=["static", "dynamic"], default="static",
                     help="static: seed eq. 1, rate independent (default); dynamic: hysteresis, then the sensor's "
                     "latency, a lag and 1-4 mechanical modes, all from the data, for a uniformly sampled record "
                     "that excites them (docs/identify.md#dynamic-identification)")
    idf.add_argument("--delay-s", type=float, metavar="S", help="dynamic: fix the latency [s] (default: identified; "
                     "a latency the data file states is only a start)")
    idf.add_argument("--lag-s", type=float, metavar="S", help="dynamic: fix the first-order lag [s] (default: "
                     "identified)")
    idf.add_argument("--modes", type=int, metavar="M", help="dynamic: fix the number of modes, 1-4 (default: chosen "
                     "from the data by Schwarz's criterion)")
    idf.add_argument("--max-delay-s", type=float, metavar="S", help="dynamic: the latency's search range (default 8 "
                     "samples, widened once to 16 if the fit ends there)")
    idf.add_argument("--starts", type=int, default=3, help="dynamic: the swarm's starts; the best is kept and their "
                     "spread reported (default 3)")
    idf.add_argument("--plot", metavar="FILE.png", help="measured vs fitted loop and the residual")
    idf.add_argument("--rrd", metavar="FILE.rrd", help="record data, model and residual for the Rerun viewer")
    idf.add_argument("--json", action="store_true")
    idf.set_defaults(func=cmd_identify)
    pre = sub.add_parser(
        "predict",
        help="a profile's open-loop displacement for a voltage file (static or dynamic profile)",
        description="Reads time,voltage (s, V), writes time,voltage,displacement (s, V, nm): the profile's model "
        "from rest (z = 0, the stage still at the first sample's voltage). A dynamic profile needs uniform "
        "sampling (the drive is held between samples). Exit 0, or 2 on bad input.",
    )
    pre.add_argument("--profile", required=True, metavar="PROFILE", help="a profile file or a shipped name")
    pre.add_argument("--data", required=True, metavar="V.csv", help="header time,voltage")
    pre.add_argument("--out", required=True, metavar="Y.csv")
    pre.add_argument("--json", action="store_true")
    pre.set_defaults(func=cmd_predict)
    return parser


def main(argv: list[str] | None = None) -> int:
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `piezocal check … | head` ends quietly
    args = build_parser().parse_args(join_ranges(sys.argv[1:] if argv is None else argv))
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
