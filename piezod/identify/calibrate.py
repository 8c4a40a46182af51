"""From collected data to a device profile: the search, the verdict, the profile with its provenance.

``identify_dataset`` runs the identification (``piezod.identify.pso``) in the normalized space
(the five identifiable numbers, docs/science.md#the-normalized-identifiable-form) or in the seed's
seven, then classifies the result (seed Table 2) and measures its hysteresis ratio over the data's
voltage range. The fit is *poor* when it leaves more than twice the data's own noise floor:

    RMSE > 2 · σ̂,   σ̂ = 1.4826 · MAD(Δ²y) / √6   (``noise_floor_nm``: white noise of σ has a
                                                  second difference of variance 6σ²)

``identified_profile`` builds the profile (``spec: 1``) that records where it came from: the data
file and its sha256, the collect and identify settings, the date, the fit, the normalized
parameters; it is validated as the daemon and ``piezocal check`` will load it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from piezod.identify.data import Dataset
from piezod.identify.dynamic import identify_dynamic, sample_period_s
from piezod.identify.pso import identify, identify_paper, noise_floor_nm
from piezod.model.dynamic import StageMode
from piezod.model.loops import hysteresis_ratio
from piezod.model.params import BoucWenParams, NormalizedParams
from piezod.model.profile import Dynamics, Profile, parse_mapping, profile_mapping
from piezod.model.stability import StabilityReport, classify

POOR_FIT_RATIO = 2.0  # a fit leaving more than this many times the data's noise floor is poor


@dataclass(frozen=True)
class Identification:
    """An identified parameter set and its figures.

    params: the paper form (in the normalized space the A = D = 1 representative); normalized:
    (ρ, σ, n, κx, κw); rmse_nm [nm] of the model on the data after the warm-up; noise_floor_nm [nm]
    the data's own noise; nrmse = RMSE / the data's range; range_v [V] the voltage range the
    ratio is measured over; settings: how the search ran; report: the search's own figures
    (``pso_rmse_nm``, ``history_rmse_nm``, and in the normalized space the polish's
    ``relative_std_errors``, ``weakly_identified``, ``evaluations``).
    """

    space: str
    params: BoucWenParams
    normalized: NormalizedParams
    rmse_nm: float
    noise_floor_nm: float
    nrmse: float
    samples: int
    range_v: tuple[float, float]
    stability: StabilityReport
    hysteresis_ratio: float | None
    wall_s: float
    settings: dict
    report: dict = field(default_factory=dict)
    mode: StageMode | None = None  # the mechanical mode (--model dynamic)

    @property
    def fit(self) -> dict:
        """The fit figures a profile's provenance keeps."""
        return {"rmse_nm": self.rmse_nm, "nrmse": self.nrmse, "noise_floor_nm": self.noise_floor_nm,
                "samples": self.samples}

    @property
    def fit_ok(self) -> bool:
        """False when the model leaves more than twice the data's noise floor (module docstring)."""
        return self.rmse_nm <= POOR_FIT_RATIO * max(self.noise_floor_nm, 1e-12)

    @property
    def std_errors(self) -> dict[str, float]:
        return self.report.get("relative_std_errors", {})

    @property
    def weak(self) -> list[str]:
        return self.report.get("weakly_identified", [])


NOISE_BLOCK = 512


def quiet_noise_floor_nm(y_nm: np.ndarray) -> float:
    """The sensor noise of a record whose signal is fast in places (a chirp through a mode, whose
    second difference is no longer small): ``noise_floor_nm`` over blocks of 512 samples, the
    quietest quarter's (25th percentile) taken."""
    y = np.asarray(y_nm, dtype=np.float64)
    if y.size < 4 * NOISE_BLOCK:
        return noise_floor_nm(y)
    blocks = [noise_floor_nm(y[i:i + NOISE_BLOCK]) for i in range(0, y.size - NOISE_BLOCK + 1, NOISE_BLOCK)]
    return float(np.percentile(blocks, 25))


def identify_dataset(data: Dataset, *, space: str = "normalized", n_fixed: float | None = None,
                     particles: int = 30, iters: int = 40, seed: int = 0, verbose: bool = False,
                     model: str = "static", progress=None) -> Identification:
    """Identify a Bouc–Wen parameter set from ``data`` (x: voltage_v [V], y: displacement_nm [nm]).

    model: "static" (seed eq. 1, rate independent) or "dynamic" (hysteresis then one mechanical
    mode, ``piezod.identify.dynamic``; needs uniformly sampled data that excites the mode, else
    ValueError / ``ExcitationError``). space (static only): "normalized" (the default: PSO over
    (ρ, σ, n) with (κx, κw) solved exactly, then the polish) or "paper" (PSO over the seed's seven
    numbers); n_fixed: fix the exponent n.
    """
    x, y = data.voltage_v, data.displacement_nm
    noise = noise_floor_nm(y)
    t0 = time.perf_counter()
    mode = None
    if model == "dynamic":
        noise = quiet_noise_floor_nm(y)
        if space != "normalized":
            raise ValueError("--model dynamic searches the normalized space only")
        dt = sample_period_s(data.t_s, data.path)
        lag, delay = float(data.settings.get("lag_s", 0.0)), float(data.settings.get("delay_s", 0.0))
        res = identify_dynamic(x, y, dt, lag_s=lag, delay_s=delay, n_fixed=n_fixed, particles=particles,
                               iters=iters, seed=seed, verbose=verbose)
        q, mode = res.polished.params, res.polished.mode
        params = q.paper()
        rmse = res.polished.rmse_nm
        report = {"space": "normalized", "model": "dynamic", "pso_rmse_nm": res.pso.rmse_nm,
                  "pso": {**res.pso.params.as_dict(), **res.pso.mode.as_dict()}, "polished_rmse_nm": rmse,
                  "relative_std_errors": res.std_errors, "weakly_identified": res.weak,
                  "evaluations": res.evaluations, "history_rmse_nm": res.history, "sample_period_s": dt,
                  "known_lag_s": lag, "known_delay_s": delay, "band_power_near_mode": res.band_power}
    elif model != "static":
        raise ValueError(f"model = {model!r}: needs 'static' or 'dynamic'")
    elif space == "paper":
        params, rmse, hist = identify_paper(x, y, particles, iters, seed, verbose=verbose)
        q = params.normalized()
        report = {"space": "paper", "pso_rmse_nm": rmse, "history_rmse_nm": hist}
    elif space == "normalized":
        res = identify(x, y, n_fixed, particles, iters, seed, verbose=verbose, progress=progress)
        q = res.polished.params
        params = q.paper()
        rmse = res.polished.rmse_nm
        report = {"space": "normalized", "pso_rmse_nm": res.pso.rmse_nm, "pso": res.pso.params.as_dict(),
                  "polished_rmse_nm": rmse, "relative_std_errors": res.std_errors, "weakly_identified": res.weak,
                  "evaluations": res.evaluations, "history_rmse_nm": res.history}
    else:
        raise ValueError(f"space = {space!r}: needs 'normalized' or 'paper'")
    wall = time.perf_counter() - t0
    lo, hi = data.settings.get("range_v", [float(x.min()), float(x.max())])
    return Identification(
        space=space, params=params, normalized=q, rmse_nm=rmse, noise_floor_nm=noise,
        nrmse=rmse / float(np.ptp(y)), samples=int(x.size), range_v=(float(lo), float(hi)),
        stability=classify(params), hysteresis_ratio=hysteresis_ratio(params, lo, hi), wall_s=wall,
        settings={"model": model, "space": space, "particles": particles, "iters": iters, "seed": seed,
                  "n_fixed": n_fixed},
        report=report, mode=mode)


def identified_profile(data: Dataset, ident: Identification, name: str, where: str = "<identified>") -> Profile:
    """The profile of ``ident``, with its provenance, validated by the profile loader (errors
    name ``where``). Its dynamics come from the collect settings: ``lag_s`` (the base mode's
    envelope) and ``delay_s`` (the sensor's latency), 0 where the data does not say."""
    profile = Profile(
        name=name,
        description=f"identified by piezocal identify from {Path(data.path).name}",
        source=f"piezocal identify --data {data.path} (sha256 {data.sha256[:16]}...), {time.strftime('%Y-%m-%d')}",
        params=ident.params,
        voltage_range_v=ident.range_v,
        z_init=0.0,
        dynamics=Dynamics(lag_s=float(data.settings.get("lag_s", 0.0)),
                          delay_s=float(data.settings.get("delay_s", 0.0)), mode=ident.mode),
        provenance={"data_file": data.path, "data_sha256": data.sha256, "collect": data.settings,
                    "identify": ident.settings, "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "fit": ident.fit,
                    "normalized": ident.normalized.as_dict()},
    )
    parse_mapping(profile_mapping(profile), where)  # as the daemon and piezocal check will load it
    return profile
