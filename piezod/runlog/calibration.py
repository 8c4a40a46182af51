"""Calibration of a running axis: the identification of a calibration run, in a worker process
(docs/daemon.md#calibration).

The daemon plays the identification excitation (``piezod.identify.data.excitation``: the
full-range cycles and minor loops of ``piezocal collect``) open loop through its own loop, each
sample held for ``hold`` ticks, and records it like any run. Then ``identify_run``, in a process
of its own (never the loop's, never blocking the Zenoh API or the run logger):

1. reads the run's recording (``piezod.runlog.fromrun.dataset_from_run``) and keeps the last
   reading of each held sample — the settled one, as ``piezocal collect`` reads at the end of
   each sample period;
2. writes that data beside the recording as the collect CSV (``<run_id>.csv``);
3. identifies (PSO + polish, ``piezod.identify.calibrate.identify_dataset``), reporting each
   swarm iteration;
4. checks the profile: BIBO stable on its range (``piezocal check``) and a fit within twice the
   data's noise floor. A profile that passes goes into the store under a new name; one that fails
   is kept for inspection in ``<store>/rejected/`` and not offered.

Messages to the daemon over ``conn``: ``("progress", iteration, iters, best_rmse_nm)``, then one
of ``("done", doc)`` or ``("rejected", doc)`` or ``("failed", message)``.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np


def settled(data, hold: int):
    """The last reading of each held sample: indices where the next voltage differs, and the last."""
    x = data.voltage_v
    if hold <= 1 or x.size < 2:
        return data
    keep = np.flatnonzero(np.concatenate([x[1:] != x[:-1], [True]]))
    return dataclasses.replace(data, t_s=data.t_s[keep], voltage_v=x[keep], displacement_nm=data.displacement_nm[keep],
                               settings={**data.settings, "samples": int(keep.size), "hold_ticks": hold})


def _fitted_file(data, profile, run_id: str, axis: str) -> str | None:
    """The fitted model's loop beside the run's recording (``piezod.runlog.recorder.write_fitted``:
    the model's rate-independent output at each held sample's voltage, from z = 0 as the
    identification starts it); None, with the reason logged, when it cannot be written (a full
    disk): the calibration's result does not depend on it."""
    import logging

    from piezod.model.simulate import simulate
    from piezod.runlog.recorder import write_fitted

    try:
        fitted = simulate(profile.params, data.voltage_v).y_nm
        return str(write_fitted(data.path, run_id, axis, data.voltage_v, fitted))
    except Exception as exc:  # noqa: BLE001 - a picture for the replay, never the calibration's failure
        logging.getLogger("piezod.calibration").error("run %s: the fitted model's recording: %s", run_id, exc)
        return None


def identify_run(runs_dir: str, axis: str, run_id: str, hold: int, settings: dict, store_dir: str, conn,
                 avoid_cpu: int | None = None) -> None:
    """The worker process's body (module docstring); sends its result on conn and returns. It runs
    at the lowest CPU priority (nice 19), on one numba thread, and off the loop's CPU when the loop
    is pinned (``avoid_cpu``): on a 2-core lab PC the loop process must keep its core."""
    try:
        os.nice(19)
        if avoid_cpu is not None:
            cpus = os.sched_getaffinity(0) - {avoid_cpu}
            if cpus:
                os.sched_setaffinity(0, cpus)
    except OSError:
        pass
    try:
        import numba

        numba.set_num_threads(1)
        conn.send(_identify(runs_dir, axis, run_id, hold, settings, store_dir, conn))
    except Exception as exc:  # noqa: BLE001 - whatever went wrong is the calibration's answer
        conn.send(("failed", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


def _identify(runs_dir, axis, run_id, hold, settings, store_dir, conn):
    from piezod.identify.calibrate import identified_profile, identify_dataset
    from piezod.model.check import check_profile
    from piezod.model.profile import write_profile
    from piezod.model.store import ProfileStore
    from piezod.runlog.fromrun import dataset_from_run

    data = settled(dataset_from_run(runs_dir, run_id, axis), hold)
    data = dataclasses.replace(data, settings={**data.settings, **settings})
    csv = Path(data.path).with_suffix(".csv")
    from piezod.identify.data import write_csv

    write_csv(csv, data.t_s - data.t_s[0], data.voltage_v, data.displacement_nm, data.settings)
    iters = int(settings.get("iters", 40))
    ident = identify_dataset(data, iters=iters, seed=int(settings.get("seed", 0)),
                             progress=lambda i, best: conn.send(("progress", i, iters, best)))
    profile = identified_profile(data, ident, run_id, str(csv))
    profile = dataclasses.replace(profile, description=f"identified from calibration run {run_id}",
                                  source=f"piezoctl calibrate: run {run_id} ({data.path}, "
                                         f"sha256 {data.sha256[:16]}...)")
    check = check_profile(profile)
    doc = {"run_id": run_id, "csv": str(csv), "fit": ident.fit, "fit_ok": ident.fit_ok,
           "class": ident.stability.bw_class, "bibo_stable": check.ok, "verdict": check.verdict,
           "normalized": ident.normalized.as_dict(), "wall_s": ident.wall_s,
           "fit_file": _fitted_file(data, profile, run_id, axis)}
    store = ProfileStore(store_dir)
    header = f"# identified by piezoctl calibrate from run {run_id}; see provenance\n"
    if check.ok and ident.fit_ok:
        doc["name"] = store.add(profile, "calibrated", header=header)
        return ("done", doc)
    rejected = Path(store_dir) / "rejected"
    rejected.mkdir(parents=True, exist_ok=True)
    path = write_profile(rejected / f"{run_id}.yaml", profile, header=header)
    why = check.verdict if not check.ok else (f"the fit leaves {ident.rmse_nm:.3g} nm rms, more than twice the "
                                               f"data's noise floor ({ident.noise_floor_nm:.3g} nm)")
    doc.update({"kept": str(path), "reason": why})
    return ("rejected", doc)
