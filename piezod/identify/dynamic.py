r"""Identification of the dynamic stage model from any uniformly sampled record (``--model dynamic``):
the hysteresis, the sensor's latency, a first-order lag and 1 to 4 mechanical modes, all from the data.

The model (``piezod.model.dynamic``): y_k = κx·𝓛[x]_k + κw·𝓛[w]_k, where w is the normalized
Bouc–Wen state of the drive x [V] (ρ, σ, n) and 𝓛 the exact zero-order-hold response of

.. math::

    G(s) = \frac{e^{-sL}}{1 + s\tau} \sum_{i=1}^{M} \frac{r_i \omega_i^2}{s^2 + 2\zeta_i\omega_i s + \omega_i^2},
    \qquad \sum_i r_i = 1 .

**Variable projection.** For every (ρ, σ, n, L, τ, f_i, ζ_i, r_i) the output is linear in
(κx, κw): they are solved exactly by least squares and never searched.

**The steps** (docs/identify.md#dynamic-identification):

1. *The linear part from the frequency response* (``piezod.identify.linear``): the record's H(f)
   and a modal fit of 1, 2, … modes to it, each whole-sample latency a start (the coarse search
   over the delay). Latency and lag are searched unless fixed (``delay_s``/``lag_s``).
2. *The hysteresis with that linear part held* (``piezod.identify.dynamic_problem``): PSO
   (pyswarms, as ``piezod.identify.pso``) over (ρ, σ, n) in the unit cube, the swarm's
   hysteresis in one batched compiled call and its responses in another.
3. *The polish, everything together* (``piezod.identify.polish``): scipy ``least_squares`` over
   θ = (log ρ, σ, n, L/T, τ/T, log f_i, log ζ_i, r_1 … r_{M−1}) — the latency continuous now —
   with (κx, κw) projected out inside every residual, the forward-difference Jacobian simulated
   in one batched parallel call (a column of the linear part re-filters, only the hysteresis'
   three re-simulate).
4. *The order*: M = 1, 2, … is fitted (steps 1–3) until Schwarz's criterion
   BIC = N ln(SSE/N) + p ln N (p = 7 + 3M − 1 numbers) stops falling; the lowest is kept
   (Schwarz, "Estimating the dimension of a model", Ann. Stat. 6(2), 1978). A spurious mode fits
   only noise: it lowers SSE by about p_extra·σ², far less than the ln N per number it costs.
5. *Several starts*: the chosen order is fitted again from ``starts`` − 1 more swarm seeds; the
   best is kept and the spread of every number across the starts that reach its SSE within 1 %
   is reported (``spread``): a result that depends on the seed shows there.
6. *Bounds*: a number that ends at a bound of its search range (not at a limit of its domain —
   n = 1, σ = ½, L = 0, τ = 0 are physical) is named (``at_bound``) and the polish restarts with
   that range widened, once; a latency still at its bound is refused (``DelayRangeError``).

**Can the data show each mode?** A mode is only identified by data that excites it; after the
fit, each identified mode is checked: the share of the drive's power within an octave of f_i,
[f_i/2, 2 f_i], below ``MIN_BAND_POWER`` (1e-4), or f_i within 1 % of the edge of its search
range, is refused (``ExcitationError``, exit 2) with the excitation that would show it.

**The noise floor** the fit is judged against (``noise_floor``): a fast excitation is not slow,
so the second difference of the record is no longer noise. Two estimates, the smaller kept: the
second difference over the quietest quarter of 512-sample blocks, and the median level of the
residual's spectrum (Welch, 256-line segments: hundreds of averages) — white sensor noise is flat
across the band, what the model cannot explain is concentrated where the excitation and the
modes are, and a median over the band is blind to it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import welch

from piezod.errors import PiezodError
from piezod.identify.dynamic_problem import DynamicFit, DynamicProblem, OrderTrial, Ranges, lin_row, part_of
from piezod.identify.dynamic_problem import _slow as _slow  # re-exported: the problem's names, this module's API
from piezod.identify.dynamic_problem import slow_factor as slow_factor
from piezod.identify.dynamic_problem import warmup_index as warmup_index
from piezod.identify.linear import FrfFitter, frequency_response
from piezod.identify.polish import polish
from piezod.identify.pso import WEAK_REL_SE, noise_floor_nm
from piezod.model.dynamic import MAX_MODES

MIN_BAND_POWER = 1e-4
MIN_PEAK = 0.02  # a mode's resonance |r|/(2ζ) of at least 2 % of the static gain
DEFAULT_STARTS = 3
START_NFEV = 15  # the polish of a further start: enough to tell whether it reaches the best's SSE
SPREAD_SSE = 1.01  # the starts whose SSE lies within 1 % of the best are the spread's
NOISE_BLOCK = 512
MIN_SAMPLES = 2000
NAMES = ("rho", "sigma", "n", "kappa_x", "kappa_w", "delay_s", "lag_s")


class ExcitationError(PiezodError, ValueError):
    """The data cannot show a mode; the message says why and what excitation would."""


class DelayRangeError(PiezodError, ValueError):
    """The latency lies beyond the search range; the message says how to widen or fix it."""


def band_power_fraction(x_v: np.ndarray, dt_s: float, f_lo_hz: float, f_hi_hz: float) -> float:
    """The share of the drive's power (x − mean x) within [f_lo, f_hi] [Hz], from its periodogram."""
    x = np.asarray(x_v, dtype=np.float64)
    spec = np.abs(np.fft.rfft(x - x.mean())) ** 2
    f = np.fft.rfftfreq(x.size, dt_s)
    total = float(spec[1:].sum())
    if total <= 0:
        return 0.0
    sel = (f >= f_lo_hz) & (f <= f_hi_hz)
    return float(spec[sel].sum() / total)


def sample_period_s(t_s: np.ndarray, where: str = "data") -> float:
    """The sample period [s] of a uniformly sampled record; ValueError when it is not uniform (the
    zero-order-hold model needs one period)."""
    t = np.asarray(t_s, dtype=np.float64)
    dt = (t[-1] - t[0]) / (t.size - 1)
    steps = np.diff(t)
    dev = float(np.max(np.abs(steps - dt)))
    if not (dt > 0 and dev <= 1e-3 * dt):
        i = int(np.argmax(np.abs(steps - dt)))
        raise ValueError(f"{where}: the time column is not uniformly sampled (period {dt:.6g} s; the step after "
                         f"sample {i}, t = {t[i]:.9g} s, is {steps[i]:.6g} s): the dynamic model needs one sample "
                         f"period — resample the record uniformly, or identify with --model static")
    return float(dt)


def quiet_noise_floor_nm(y_nm: np.ndarray) -> float:
    """``noise_floor_nm`` (the second difference) over blocks of 512 samples, the quietest quarter's
    (25th percentile) taken: a record fast in places is slow in others."""
    y = np.asarray(y_nm, dtype=np.float64)
    if y.size < 4 * NOISE_BLOCK:
        return noise_floor_nm(y)
    blocks = [noise_floor_nm(y[i:i + NOISE_BLOCK]) for i in range(0, y.size - NOISE_BLOCK + 1, NOISE_BLOCK)]
    return float(np.percentile(blocks, 25))


def spectral_noise_floor_nm(resid_nm: np.ndarray, dt_s: float) -> float:
    """White noise of σ has the one-sided density 2σ²T: σ̂ = √(median(P)/(2T)) of the residual's
    Welch spectrum (256-sample segments; the median of hundreds of averages is its mean)."""
    r = np.asarray(resid_nm, dtype=np.float64)
    if r.size < 1024:
        return math.inf
    f, p = welch(r, 1.0 / dt_s, nperseg=256)
    return float(math.sqrt(np.median(p[1:]) / (2.0 * dt_s)))


@dataclass
class DynamicResult:
    pso: DynamicFit
    polished: DynamicFit
    history: list[float]
    std_errors: dict[str, float] = field(default_factory=dict)
    weak: list[str] = field(default_factory=list)
    evaluations: int = 0
    band_power: list[float] = field(default_factory=list)
    orders: list[OrderTrial] = field(default_factory=list)
    starts: list[DynamicFit] = field(default_factory=list)
    spread: dict[str, float] = field(default_factory=dict)
    at_bound: list[str] = field(default_factory=list)
    noise_floor_nm: float = math.nan
    noise_estimates_nm: dict[str, float] = field(default_factory=dict)
    lag_dropped: bool = False  # the lag was insignificant (Schwarz's criterion) and is 0
    residual_nm: np.ndarray | None = None



def bic(fit: DynamicFit, prob: DynamicProblem) -> float:
    """Schwarz's criterion N ln(SSE/N) + p ln N (module docstring, step 4)."""
    n = fit.n_samples
    p = 2 + (3 if prob.n_fixed is None else 2) + (prob.delay_fixed is None) + (prob.lag_fixed is None) + \
        3 * len(fit.modes) - 1
    return n * math.log(max(fit.sse, 1e-300) / n) + p * math.log(n)


def at_bounds(prob: DynamicProblem, fit: DynamicFit, ranges: Ranges) -> list[str]:
    """The numbers of ``fit`` within 0.1 % of a search bound that is not a limit of their domain."""
    out = []

    def near(v, lo_hi, log=False):
        a, b = (math.log(lo_hi[0]), math.log(lo_hi[1])) if log else lo_hi
        x = math.log(v) if log else v
        return abs(x - b) <= 1e-3 * (b - a), abs(x - a) <= 1e-3 * (b - a)

    q = fit.params
    if near(math.log(q.rho), ranges.log_rho)[0] or near(math.log(q.rho), ranges.log_rho)[1]:
        out.append("rho")
    if near(q.sigma, ranges.sigma)[0]:
        out.append("sigma")
    if prob.n_fixed is None and near(q.n, ranges.n)[0]:
        out.append("n")
    if prob.delay_fixed is None and near(fit.delay_s, ranges.delay_s)[0]:
        out.append("delay_s")
    if prob.lag_fixed is None and near(fit.lag_s, ranges.lag_s)[0]:
        out.append("lag_s")
    for i, m in enumerate(fit.modes):
        if near(m.damping_ratio, ranges.zeta, log=True)[0]:
            out.append(f"modes[{i}].damping_ratio")
    return out


def widened(ranges: Ranges, names: list[str]) -> Ranges:
    """The ranges with each bound ``names`` reached widened (ρ 10×, n to 5, σ to 3, latency and lag 2×)."""
    import dataclasses

    kw: dict = {}
    if "rho" in names:
        kw["log_rho"] = (ranges.log_rho[0] - math.log(10), ranges.log_rho[1] + math.log(10))
    if "n" in names:
        kw["n"] = (ranges.n[0], 5.0)
    if "sigma" in names:
        kw["sigma"] = (ranges.sigma[0], 3.0)
    if "delay_s" in names:
        kw["delay_s"] = (0.0, 2 * ranges.delay_s[1])
    if "lag_s" in names:
        kw["lag_s"] = (0.0, 2 * ranges.lag_s[1])
    return dataclasses.replace(ranges, **kw)


def check_excitation(prob: DynamicProblem, fit: DynamicFit) -> list[float]:
    """Each mode's drive power share within an octave; raises ``ExcitationError`` when the data
    cannot show one of them (module docstring)."""
    rate = 1.0 / prob.dt_s
    f_lo, f_hi = prob.ranges.f_hz
    shares = []
    for i, m in enumerate(fit.modes):
        f = m.frequency_hz
        which = "the mode" if len(fit.modes) == 1 else f"mode {i + 1} of {len(fit.modes)}"
        advice = (f"record an excitation that reaches it — a chirp, multisine or noise up to at least {2 * f:.4g} Hz "
                  f"(piezocal collect --chirp-to {2 * f:.4g}) at a rate of at least {10 * f:.4g} Hz")
        if f >= f_hi / 1.01:
            raise ExcitationError(f"{which} fits at f_n = {f:.4g} Hz, the upper end of what {rate:.4g} Hz data can "
                                  f"show ({f_lo:.4g} .. {f_hi:.4g} Hz): the data cannot show the mode, which if it "
                                  f"exists lies higher; record at a rate of at least 10 x the expected f_n with a "
                                  f"chirp up to 2 f_n (piezocal collect --rate R --chirp-to F)")
        if f <= 1.01 * f_lo:
            raise ExcitationError(f"{which} fits at f_n = {f:.4g} Hz, the lower end of what {rate:.4g} Hz data over "
                                  f"{prob.x.size} samples can show ({f_lo:.4g} .. {f_hi:.4g} Hz): the data cannot show "
                                  f"the mode; {advice}")
        share = band_power_fraction(prob.x, prob.dt_s, f / 2, 2 * f)
        if share < MIN_BAND_POWER:
            raise ExcitationError(f"the data cannot show {which}, no excitation near it: {share:.2e} of the drive's "
                                  f"power lies within an octave of f_n = {f:.4g} Hz (needs >= {MIN_BAND_POWER:g}); "
                                  f"{advice}")
        shares.append(share)
    return shares


def _excited(prob: DynamicProblem, fit: DynamicFit) -> bool:
    """Is every mode of ``fit`` a mode the data shows? Excited (``check_excitation``), resonant
    (ζ < 1/√2: a heavier damping has no resonance and is a lag, not a mode), of a resonance peak
    |r_i|/(2ζ_i) of at least ``MIN_PEAK`` of the static gain (a smaller one moves nothing a sensor
    sees: it fits what the rest of the model leaves), and distinct: two modes closer than the sum
    of their half-power bandwidths (ζ_i f_i + ζ_j f_j) are one mode split to fit something else."""
    try:
        check_excitation(prob, fit)
    except ExcitationError:
        return False
    ms = fit.modes
    for m in ms:
        if not (m.damping_ratio < 1 / math.sqrt(2) and abs(m.residue) / (2 * m.damping_ratio) >= MIN_PEAK):
            return False
    for i in range(len(ms)):
        for j in range(i + 1, len(ms)):
            a, b = ms[i], ms[j]
            width = a.damping_ratio * a.frequency_hz + b.damping_ratio * b.frequency_hz
            if abs(a.frequency_hz - b.frequency_hz) < width:
                return False
    return True


def _spread(fits: list[DynamicFit]) -> dict[str, float]:
    """The largest relative difference of each number across ``fits`` (latency and lag: absolute [s])."""
    if len(fits) < 2:
        return {}
    out: dict[str, float] = {}
    ref = fits[0]
    keys = ("rho", "sigma", "n", "kappa_x", "kappa_w")
    for k in keys:
        vals = np.array([getattr(f.params, k) for f in fits])
        out[k] = float(np.ptp(vals) / abs(getattr(ref.params, k)))
    out["delay_s"] = float(np.ptp([f.delay_s for f in fits]))
    out["lag_s"] = float(np.ptp([f.lag_s for f in fits]))
    for i in range(len(ref.modes)):
        for k in ("frequency_hz", "damping_ratio"):
            vals = np.array([getattr(f.modes[i], k) for f in fits])
            out[f"modes[{i}].{k}"] = float(np.ptp(vals) / abs(getattr(ref.modes[i], k)))
    return out


def identify_dynamic(x_v, y_nm, dt_s: float, *, lag_s: float | None = None, delay_s: float | None = None,
                     modes: int | None = None, n_fixed: float | None = None, particles: int = 16, iters: int = 20,
                     seed: int = 0, starts: int = DEFAULT_STARTS, max_delay_s: float | None = None,
                     verbose: bool = False, polish_fit: bool = True,
                     delay_hint_s: float | None = None) -> DynamicResult:
    """Identify the hysteresis, latency, lag and modes from a uniformly sampled record (module
    docstring). lag_s, delay_s: fix them (None: identified); modes: fix the number of modes (None:
    chosen by BIC, 1 … MAX_MODES); delay_hint_s: a latency [s] to start from as well (a collect
    file's). Raises ``ExcitationError`` when the data cannot show a mode,
    ``DelayRangeError`` when the latency lies beyond the search range, ValueError on unusable data."""
    prob = DynamicProblem(x_v, y_nm, dt_s, delay_s=delay_s, lag_s=lag_s, n_fixed=n_fixed, max_delay_s=max_delay_s)
    if prob.x.size < MIN_SAMPLES:
        raise ValueError(f"{prob.x.size} samples: too short for the dynamic model, whose modes need a frequency "
                         f"response (at least {MIN_SAMPLES} samples; record longer, e.g. piezocal collect --chirp-s)")
    R = prob.ranges
    frf = frequency_response(prob.x, prob.y_all, prob.dt_s)
    fitter = FrfFitter(frf, delay_range_s=R.delay_s, lag_range_s=R.lag_s, f_range_hz=R.f_hz, zeta_range=R.zeta,
                       delay_s=delay_s, lag_s=lag_s, delay_hint_s=delay_hint_s)
    orders = [modes] if modes is not None else list(range(1, MAX_MODES + 1))
    # steps 1-2: the swarm's hysteresis under the frequency response's linear part, from each seed
    try:
        part = fitter.fit(orders[0]).part
    except ValueError as exc:
        raise ExcitationError(f"the data cannot show the mode: {exc}; the record must excite the stage's dynamics "
                              f"— record a chirp, multisine or noise that reaches its modes (piezocal collect "
                              f"--chirp-to F at a rate of at least 10 F)") from None
    swarms = [prob.swarm_hysteresis(part, particles, iters, seed + k, verbose and k == 0)
              for k in range(max(1, starts))]
    pso_fits = [prob.fit_of(rsn_k, part) for rsn_k, _ in swarms]
    first = int(np.argmin([f.sse for f in pso_fits]))
    pso_fit, history = pso_fits[first], swarms[first][1]
    if not polish_fit:
        result = DynamicResult(pso=pso_fit, polished=pso_fit, history=history,
                               orders=[OrderTrial(orders[0], pso_fit, bic(pso_fit, prob))])
        return _finish(prob, result, pso_fit)
    # step 4: the order, tried one mode more at a time with the hysteresis held (only the linear part
    # polished) while the criterion falls and every mode is admissible; the winner polished whole
    # (step 3) and its neighbours tried again against it with the polished hysteresis
    held = np.array([pso_fit.params.rho, pso_fit.params.sigma, pso_fit.params.n])
    trials = _more_orders(prob, fitter, orders, held, R, [])
    best = min(trials, key=lambda t: t.bic)
    kept = polish(prob, best.fit, R)
    polished_orders = {best.order}
    while True:
        q = kept[0].params
        held = np.array([q.rho, q.sigma, q.n])
        M = len(kept[0].modes)
        trials = [t for t in trials if t.order != M] + [OrderTrial(M, kept[0], bic(kept[0], prob))]
        rivals = _neighbours(prob, fitter, orders, M, held, R)
        trials += rivals
        better = [t for t in rivals if t.bic < bic(kept[0], prob) and t.order not in polished_orders]
        if not better:
            break
        challenger = min(better, key=lambda t: t.bic)
        polished_orders.add(challenger.order)
        again = polish(prob, challenger.fit, R)
        if bic(again[0], prob) >= bic(kept[0], prob):
            break
        kept = again
    trials = sorted({t.order: t for t in trials}.values(), key=lambda t: t.order)
    result = DynamicResult(pso=pso_fit, polished=kept[0], history=history, orders=trials)
    fits: list[tuple[DynamicFit, dict]] = [kept]
    # step 5: the other seeds' hysteresis under the chosen linear part, each polished
    held_part = part_of(kept[0])
    for k, (rsn_k, _) in enumerate(swarms):
        if k != first:
            fits.append(polish(prob, prob.fit_of(rsn_k, held_part), R, max_nfev=START_NFEV))
    fits.sort(key=lambda fr: fr[0].sse)
    result.starts = [f for f, _ in fits]
    result.spread = _spread([f for f in result.starts if f.sse <= SPREAD_SSE * fits[0][0].sse])
    final, result.std_errors = fits[0]
    # step 6: a number at a bound of its search range: widen the range and polish again
    reached = at_bounds(prob, final, R)
    result.at_bound = list(reached)
    if reached:
        R2 = widened(R, reached)
        refit, rel2 = polish(prob, final, R2)
        if refit.sse <= final.sse:
            final, result.std_errors = refit, rel2
        if "delay_s" in reached:
            # the coarse search again over the widened range: each whole-sample latency a start
            wide = FrfFitter(frf, delay_range_s=R2.delay_s, lag_range_s=R2.lag_s, f_range_hz=R2.f_hz,
                             zeta_range=R2.zeta, delay_s=delay_s, lag_s=lag_s).fit(len(final.modes)).part
            q = final.params
            refit, rel2 = polish(prob, prob.fit_of(np.array([q.rho, q.sigma, q.n]), wide), R2)
            if refit.sse < final.sse:
                final, result.std_errors = refit, rel2
            if wide.delay_s >= R2.delay_s[1] - 0.5 * prob.dt_s:  # the coarse search ends at its bound too
                raise DelayRangeError(
                    f"the latency fits at {wide.delay_s:.6g} s ({wide.delay_s / prob.dt_s:.3g} samples) in the "
                    f"frequency "
                    f"response, the end of its search range 0 .. {R2.delay_s[1]:.6g} s even widened: the stage's "
                    f"latency lies beyond it; give a larger --max-delay-s, or --delay-s if it is known")
        still = at_bounds(prob, final, R2)
        result.at_bound = sorted(set(reached) | set(still))
        if "delay_s" in still:
            raise DelayRangeError(
                f"the latency fits at {final.delay_s:.6g} s ({final.delay_s / prob.dt_s:.3g} samples), the end of "
                f"its search range 0 .. {R2.delay_s[1]:.6g} s even widened: the stage's latency lies beyond it; "
                f"give a larger --max-delay-s, or --delay-s if it is known")
    if lag_s is None and final.lag_s > 0:
        final, rel_nolag = _without_lag(prob, final, R)
        if rel_nolag is not None:
            result.std_errors = rel_nolag
            result.lag_dropped = True
    result.weak = [k for k, v in result.std_errors.items() if not k.endswith("_s") and v > WEAK_REL_SE]
    return _finish(prob, result, final)


def _without_lag(prob: DynamicProblem, fit: DynamicFit, R: Ranges) -> tuple[DynamicFit, dict | None]:
    """Is the lag needed? At a few µs a lag and a latency look alike (e^{−sτ} ≈ 1/(1 + sτ) far below
    1/τ): the fit with τ = 0 (one number fewer) is kept when Schwarz's criterion prefers it, so that
    an insignificant lag does not take its share of the latency. Returns (fit, its standard errors)
    or (the fit as given, None)."""
    import copy

    held = copy.copy(prob)
    held.lag_fixed = 0.0
    start = DynamicFit(params=fit.params, sse=fit.sse, n_samples=fit.n_samples, modes=fit.modes,
                       delay_s=fit.delay_s + fit.lag_s, lag_s=0.0)
    nolag = polish(held, start, R, hysteresis=False)[0]
    if bic(nolag, held) < bic(fit, prob):
        return polish(held, nolag, R, max_nfev=10)
    return fit, None


def _held_trial(prob: DynamicProblem, fitter: FrfFitter, M: int, rsn: np.ndarray, R: Ranges) -> OrderTrial | None:
    """Order M from the frequency response's fit, the hysteresis held at rsn (only the linear part
    polished), its criterion inf if a mode is not admissible; None when the response cannot hold M."""
    try:
        part = fitter.fit(M).part
    except ValueError:
        return None
    fit = polish(prob, prob.fit_of(rsn, part), R, hysteresis=False)[0]
    return OrderTrial(M, fit, bic(fit, prob) if _excited(prob, fit) else math.inf)


def _more_orders(prob: DynamicProblem, fitter: FrfFitter, orders: list[int], rsn: np.ndarray, R: Ranges,
                 trials: list[OrderTrial]) -> list[OrderTrial]:
    """Step 4: each order in turn (``_held_trial``) until the criterion stops falling."""
    trials = list(trials)
    for M in orders:
        trial = _held_trial(prob, fitter, M, rsn, R)
        if trial is None:
            break
        trials.append(trial)
        if len(trials) > 1 and trials[-1].bic >= min(t.bic for t in trials[:-1]):
            break
    return trials


def _neighbours(prob: DynamicProblem, fitter: FrfFitter, orders: list[int], M: int, rsn: np.ndarray, R: Ranges,
                ) -> list[OrderTrial]:
    """Orders M − 1 and M + 1 (those allowed), the hysteresis held (``_held_trial``)."""
    trials = (_held_trial(prob, fitter, K, rsn, R) for K in (M - 1, M + 1) if K in orders)
    return [t for t in trials if t is not None]


def _finish(prob: DynamicProblem, result: DynamicResult, final: DynamicFit) -> DynamicResult:
    """The checks and figures of the final fit: each mode's excitation, the residual, the noise floor."""
    result.polished = final
    result.band_power = check_excitation(prob, final)
    resid = prob.y - _model_of(prob, final)
    result.residual_nm = resid
    est = {"second_difference": quiet_noise_floor_nm(prob.y_all),
           "residual_spectrum": spectral_noise_floor_nm(resid, prob.dt_s)}
    result.noise_estimates_nm = est
    result.noise_floor_nm = min(est.values())
    result.evaluations = prob.evaluations
    return result


def _model_of(prob: DynamicProblem, fit: DynamicFit) -> np.ndarray:
    """The fit's reading from the warm-up index on [nm]."""
    q = fit.params
    w = prob.w_rows(np.array([[q.rho, q.sigma, q.n]]))
    row = lin_row(part_of(fit))[None, :]
    out = prob.filtered(np.repeat(row, 2, axis=0), len(fit.modes), np.vstack([prob.x, w[0]]), np.array([0, 1]))
    return q.kappa_x * out[0] + q.kappa_w * out[1]
