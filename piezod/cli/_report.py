"""piezocal's printed reports: a profile's check and an identification, as a lab engineer reads them.

Kept apart from the subcommands (piezod/cli/piezocal.py) so each stays short; the text is what
docs/piezocal.md and docs/identify.md show."""

from __future__ import annotations

import argparse
import math

from piezod.model.check import ProfileCheck


def fmt(v: float | None, unit: str = "") -> str:
    if v is None:
        return "-"
    return f"{v:.6g}{(' ' + unit) if unit else ''}"


def print_check(c: ProfileCheck) -> None:
    s, p = c.stability, c.profile
    lo, hi = p.voltage_range_v
    print(f"{p.path} ({p.name})")
    print(f"  class       {s.bw_class or 'none'}")
    print(f"  z0, z1      {fmt(s.z0)}, {fmt(s.z1)}")
    print(f"  Omega       {s.omega_text}")
    print(f"  bound |z|   {fmt(s.bound)}   from z(0) = {s.z_init:g}")
    if c.loop is not None:
        lp = c.loop
        y_lo, y_hi = lp.reach_nm
        print(f"  hysteresis  {100 * lp.ratio:.3g} % (loop width {lp.width_nm:.6g} nm over a "
              f"{lp.range_nm:.6g} nm range)")
        print(f"  reach       {y_lo:.6g} .. {y_hi:.6g} nm over {lo:g} .. {hi:g} V")
    else:
        print(f"  hysteresis  - (z escapes at x = {fmt(c.escape_voltage_v, 'V')})")
    dyn = c.dynamics
    for i, mode in enumerate(dyn["modes"]):
        share = "" if len(dyn["modes"]) == 1 else f", residue {mode['residue']:.4g}"
        label = "mode       " if len(dyn["modes"]) == 1 else f"mode {i + 1}     "
        print(f"  {label} f_n = {mode['frequency_hz']:.6g} Hz, zeta = {mode['damping_ratio']:.4g}{share} "
              f"(resonance x{mode['peak_gain']:.3g} at {mode['peak_hz']:.6g} Hz)")
    if not dyn["modes"]:
        print("  mode        none (static model)")
    if dyn["modes"] or dyn["lag_s"] or dyn["delay_s"]:
        print(f"  latency     {1e6 * dyn['delay_s']:.4g} us, lag {1e6 * dyn['lag_s']:.4g} us")
    print(f"  verdict     {c.verdict}")


def json_safe(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return "inf" if obj > 0 else "-inf"
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def print_identification(args: argparse.Namespace, ident) -> None:
    q, rmse, ratio = ident.normalized, ident.rmse_nm, ident.hysteresis_ratio
    st = ident.settings
    print(f"\nidentified {args.out} in {ident.wall_s:.2f} s ({args.model} model, {args.space} space, "
          f"{st['particles']} particles x {st['iters']})")
    print(f"  fit          RMSE {rmse:.4g} nm, NRMSE {ident.nrmse:.3g}; noise floor in the data "
          f"{ident.noise_floor_nm:.4g} nm")
    if args.space != "paper":
        print(f"  swarm        RMSE {ident.report['pso_rmse_nm']:.4g} nm; polished {rmse:.4g} nm")
        print("  normalized   " + ", ".join(f"{k} = {v:.6g} (+-{100 * ident.std_errors.get(k, 0):.2g} %)"
                                           for k, v in q.as_dict().items() if k in ident.std_errors or k == "n"))
        if ident.weak:
            print(f"  weakly identified by this excitation: {', '.join(ident.weak)}")
    if ident.modes:
        se, rep = ident.std_errors, ident.report
        orders = ", ".join(f"{o['modes']}: {o['rmse_nm']:.4g} nm (BIC {o['bic']:.6g})" for o in rep["orders"])
        print(f"  modes        {len(ident.modes)}, chosen by Schwarz's criterion over {orders}")
        for i, m in enumerate(ident.modes):
            print(f"  mode {i + 1}       f_n = {m.frequency_hz:.6g} Hz (+-{100 * se.get(f'f{i}', 0):.2g} %), "
                  f"zeta = {m.damping_ratio:.6g} (+-{100 * se.get(f'zeta{i}', 0):.2g} %), residue {m.residue:.4g}; "
                  f"{100 * rep['band_power_near_modes'][i]:.3g} % of the drive's power within an octave")
        lag_note = " (insignificant, set to 0)" if rep["lag_dropped"] else ""
        print(f"  latency      {1e6 * ident.delay_s:.4g} us (+-{1e6 * se.get('delay_s', 0):.2g}), "
              f"lag {1e6 * (ident.lag_s or 0.0):.4g} us (+-{1e6 * se.get('lag_s', 0):.2g}){lag_note}")
        print(f"  noise        {ident.noise_floor_nm:.4g} nm (second difference "
              f"{rep['noise_estimates_nm']['second_difference']:.4g}, residual spectrum "
              f"{rep['noise_estimates_nm']['residual_spectrum']:.4g})")
        if rep["at_bound"]:
            print(f"  at a search bound (range widened once): {', '.join(rep['at_bound'])}")
        if len(rep["starts"]) > 1:
            worst = max(((k, v) for k, v in rep["spread"].items() if not k.endswith("_s")), key=lambda kv: kv[1],
                        default=("-", 0.0))
            rmses = ", ".join(f"{s['rmse_nm']:.5g}" for s in rep["starts"])
            print(f"  starts       {len(rep['starts'])}: RMSE {rmses} nm; largest spread {worst[0]} "
                  f"{100 * worst[1]:.2g} %, latency {1e6 * rep['spread'].get('delay_s', 0):.2g} us")
    print("  paper form   " + ", ".join(f"{k} = {v:.6g}" for k, v in ident.params.as_dict().items()))
    bw_class = ident.stability.bw_class
    print(f"  class        {bw_class}; hysteresis ratio {100 * ratio:.3g} %" if ratio else f"  class        {bw_class}")
