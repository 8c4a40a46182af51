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
    modes: tuple[StageMode, ...] = ()  # the mechanical modes (--model dynamic)
    delay_s: float | None = None  # the identified latency [s] (--model dynamic)
    lag_s: float | None = None  # the identified lag [s] (--model dynamic)

    @property
    def mode(self) -> StageMode | None:
        """The one mode of a one-mode fit (None for a static one or several modes)."""
        return self.modes[0] if len(self.modes) == 1 else None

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


DYNAMIC_PROVENANCE = ("orders", "spread", "at_bound", "lag_dropped", "noise_estimates_nm", "relative_std_errors",
                      "weakly_identified", "file_hints")  # what a dynamic profile keeps of its report
DYNAMIC_PARTICLES, DYNAMIC_ITERS = 16, 20  # the dynamic swarm's defaults: 3 numbers, held linear part, 3 starts


def identify_dataset(data: Dataset, *, space: str = "normalized", n_fixed: float | None = None,
                     particles: int | None = None, iters: int | None = None, seed: int = 0, verbose: bool = False,
                     model: str = "static", progress=None, delay_s: float | None = None, lag_s: float | None = None,
                     modes: int | None = None, starts: int = 3, max_delay_s: float | None = None) -> Identification:
    """Identify a Bouc–Wen parameter set from ``data`` (x: voltage_v [V], y: displacement_nm [nm]).

    model: "static" (seed eq. 1, rate independent) or "dynamic" (hysteresis, latency, lag and 1–4
    mechanical modes, ``piezod.identify.dynamic``; needs uniformly sampled data that excites the
    modes, else ValueError / ``ExcitationError`` / ``DelayRangeError``). space (static only):
    "normalized" (the default: PSO over (ρ, σ, n) with (κx, κw) solved exactly, then the polish) or
    "paper" (PSO over the seed's seven numbers); n_fixed: fix the exponent n. Dynamic only:
    delay_s, lag_s, modes fix the latency [s], the lag [s], the number of modes (None: identified;
    a latency or lag the data file states is only a start), starts the swarm's starts,
    max_delay_s the latency's search range.
    """
    x, y = data.voltage_v, data.displacement_nm
    noise = noise_floor_nm(y)
    t0 = time.perf_counter()
    found: dict = {}
    if model == "dynamic":
        if space != "normalized":
            raise ValueError("--model dynamic searches the normalized space only")
        dt = sample_period_s(data.t_s, data.path)
        particles, iters = particles or DYNAMIC_PARTICLES, iters or DYNAMIC_ITERS
        hints = {k: float(v) for k in ("delay_s", "lag_s") if isinstance(v := data.settings.get(k), int | float)}
        res = identify_dynamic(x, y, dt, lag_s=lag_s, delay_s=delay_s, modes=modes, n_fixed=n_fixed,
                               particles=particles, iters=iters, seed=seed, verbose=verbose, starts=starts,
                               max_delay_s=max_delay_s, delay_hint_s=hints.get("delay_s"))
        fit = res.polished
        q = fit.params
        found = {"modes": fit.modes, "delay_s": fit.delay_s, "lag_s": fit.lag_s}
        params = q.paper()
        rmse = fit.rmse_nm
        noise = res.noise_floor_nm
        report = {"space": "normalized", "model": "dynamic", "pso_rmse_nm": res.pso.rmse_nm, "pso": res.pso.as_dict(),
                  "polished_rmse_nm": rmse, "delay_s": fit.delay_s, "lag_s": fit.lag_s,
                  "modes": [{**m.as_dict(), "residue": m.residue} for m in fit.modes],
                  "relative_std_errors": res.std_errors, "weakly_identified": res.weak,
                  "evaluations": res.evaluations, "history_rmse_nm": res.history, "sample_period_s": dt,
                  "fixed": {"delay_s": delay_s, "lag_s": lag_s, "modes": modes}, "file_hints": hints,
                  "orders": [{"modes": t.order, "rmse_nm": t.fit.rmse_nm, "bic": t.bic} for t in res.orders],
                  "starts": [{"rmse_nm": f.rmse_nm, **f.as_dict()} for f in res.starts], "spread": res.spread,
                  "at_bound": res.at_bound, "lag_dropped": res.lag_dropped,
                  "noise_estimates_nm": res.noise_estimates_nm, "band_power_near_modes": res.band_power}
    elif model != "static":
        raise ValueError(f"model = {model!r}: needs 'static' or 'dynamic'")
    elif space == "paper":
        particles, iters = particles or 30, iters or 40
        params, rmse, hist = identify_paper(x, y, particles, iters, seed, verbose=verbose)
        q = params.normalized()
        report = {"space": "paper", "pso_rmse_nm": rmse, "history_rmse_nm": hist}
    elif space == "normalized":
        particles, iters = particles or 30, iters or 40
        static = identify(x, y, n_fixed, particles, iters, seed, verbose=verbose, progress=progress)
        q = static.polished.params
        params = q.paper()
        rmse = static.polished.rmse_nm
        report = {"space": "normalized", "pso_rmse_nm": static.pso.rmse_nm, "pso": static.pso.params.as_dict(),
                  "polished_rmse_nm": rmse, "relative_std_errors": static.std_errors,
                  "weakly_identified": static.weak, "evaluations": static.evaluations,
                  "history_rmse_nm": static.history}
    else:
        raise ValueError(f"space = {space!r}: needs 'normalized' or 'paper'")
    wall = time.perf_counter() - t0
    lo, hi = data.settings.get("range_v", [float(x.min()), float(x.max())])
    return Identification(
        space=space, params=params, normalized=q, rmse_nm=rmse, noise_floor_nm=noise,
        nrmse=rmse / float(np.ptp(y)), samples=int(x.size), range_v=(float(lo), float(hi)),
        stability=classify(params), hysteresis_ratio=hysteresis_ratio(params, lo, hi), wall_s=wall,
        settings={"model": model, "space": space, "particles": particles, "iters": iters, "seed": seed,
                  **({"starts": starts, "delay_s": delay_s, "lag_s": lag_s, "modes": modes, "max_delay_s": max_delay_s}
                     if model == "dynamic" else {}),
                  "n_fixed": n_fixed},
        report=report, **found)


def identified_profile(data: Dataset, ident: Identification, name: str, where: str = "<identified>") -> Profile:
    """The profile of ``ident``, with its provenance, validated by the profile loader (errors
    name ``where``). A dynamic identification's dynamics are what it found (latency, lag, modes);
    a static one's come from the collect settings: ``lag_s`` (the base mode's envelope) and
    ``delay_s`` (the sensor's latency), 0 where the data does not say."""
    if ident.delay_s is not None:
        dynamics = Dynamics(lag_s=float(ident.lag_s or 0.0), delay_s=ident.delay_s, modes=ident.modes)
    else:
        dynamics = Dynamics(lag_s=_setting(data, "lag_s"), delay_s=_setting(data, "delay_s"))
    profile = Profile(
        name=name,
        description=f"identified by piezocal identify from {Path(data.path).name}",
        source=f"piezocal identify --data {data.path} (sha256 {data.sha256[:16]}...), {time.strftime('%Y-%m-%d')}",
        params=ident.params,
        voltage_range_v=ident.range_v,
        z_init=0.0,
        dynamics=dynamics,
        provenance={"data_file": data.path, "data_sha256": data.sha256, "collect": data.settings,
                    "identify": ident.settings, "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "fit": ident.fit,
                    "normalized": ident.normalized.as_dict(),
                    **({"dynamic": {k: ident.report[k] for k in DYNAMIC_PROVENANCE}} if ident.modes else {})},
    )
    parse_mapping(profile_mapping(profile), where)  # as the daemon and piezocal check will load it
    return profile


def _setting(data: Dataset, key: str) -> float:
    v = data.settings.get(key, 0.0)
    return float(v) if isinstance(v, int | float) else 0.0
