r"""Feedback linearization (seed eq. 5–8) in discrete time, with an observer and an optional
compensation of the plate's dynamics.

The law (``piezod.control.law``): u = (ẏ_m − λe)/g with the correct g, so that ė = −λe. In
discrete time at period T with the rate taken over the tick, (y_m(t+T) − y_m(t))/T, the error
obeys e_{k+1} = (1 − λT) e_k: deadbeat at λT = 1, no overshoot for λT ≤ 1, unstable for λT ≥ 2.
λT ≤ 1 is enforced unless ``allow_lambda_dt_above_1`` is set (then < 2, with a warning in
``describe()``). Default λT = 0.5: the closed-loop error noise is σ·sqrt(λT/(2 − λT)) = 0.58 σ.

Each tick:

1. **Observer.** z is not measured. The identified model (the profile) is stepped over the
   increment of the *applied* voltage (what the loop actually wrote after clamping), exactly for
   n = 1. The model's displacement is ŷ = αk x + (1−α)Dk z.
2. **Dynamics (optional, ``profile.dynamics``).** A resonantly driven plate shows ŷ through a
   first-order lag τ (the mode's envelope, τ = Q/(π f0)) and the sensor adds a delay
   L = mT + r. The controller runs the same lag on ŷ (env), predicts what the sensor should read
   now (env(t − L)), and takes the difference to the actual reading as the model mismatch d (a
   Smith predictor). It aims at the instants the sensor samples, t − r: the loop takes the
   reference there (``piezod.runtime.lockstep.reference_offset_s``), so a reading is compared
   with the reference of its own time. With τ = L = 0 this is d = y − ŷ: the seed's law, unchanged.
3. **Law.** e = env(t − r) + d − y_m(t − r); the lag is inverted exactly over the force's first
   interval to get F* = (env* − b·env(t))/(1 − b), b = e^(−(T−r)/τ), that brings the displacement
   at t + T − r to env* = y_m(t + T − r) − d + (1 − λT)e.
4. **Inversion.** The voltage increment Δx with ŷ(x + Δx) = F* is found by Newton steps on the
   model's branch, g = ∂ŷ/∂x (the correct g of eq. 6, branch sgn(Δx)), each step evaluated with the
   exact model; g is floored at ½αk where it would approach zero (only possible outside class I).
   u = Δx/T.

Missed ticks (the loop's clock skipped deadlines: G periods since the last call) are run through
with the time that passed: the lag and the delay line over G periods, and the error against the
displacement the last write aimed at (``fl_step``; docs/control.md#when-the-loop-misses-ticks).

A profile with ``dynamics.modes`` (a stage's mechanical modes: one in spec 2, up to four in spec 3)
selects another kernel at construction, ``piezod.control.fl_mode.fl_mode_step``: the linear part
(the lag, if any, and the modes) is compensated by an internal model
(docs/control.md#a-stage-with-a-mechanical-mode). Without a mode this module's ``fl_step`` runs,
unchanged.
"""

from __future__ import annotations

import math

import numpy as np

from piezod.control.base import LAW_FL, LAW_FL_MODE, Controller, LawArrays, LawShape
from piezod.control.fl_mode import (
    DEFAULT_LAMBDA_OVER_OMEGA,
    DEFAULT_MODE_DAMPING_RATIO,
    MS_Z,
    ModeCompensation,
    dominant_mode,
    fl_mode_step,
    invert_hysteresis,
    observe_z,
    periods_since,
)
from piezod.errors import PiezodError
from piezod.model import kernels
from piezod.model.profile import Profile

# constants c[...]
C_LAMDT, C_AT, C_AR, C_M, C_GFLOOR, C_RTOL, C_KY, C_KZ, C_DT, C_MEMO = range(10)
N_C = C_MEMO + kernels.MEMO_LEN  # C_MEMO: the observer's z-scale memo (kernels.advance_memo), kept by the kernel
# state s[...]
S_Z, S_XOBS, S_ENV, S_HEAD, S_D, S_TLAST, S_AIM, N_S = range(8)

DEFAULT_LAMBDA_DT = 0.5


class ControllerConfigError(PiezodError, ValueError):
    """A controller setting out of its domain; names it."""


def noise_floor_nm(sensor_noise_nm: float, lambda_dt: float) -> float:
    """The closed-loop error noise [nm] of the discrete law under white sensor noise of σ [nm] rms.

    e_{k+1} = (1 − λT) e_k − λT·n_k (the law acts on the noisy reading) has the stationary variance
    σ²·λT²/(1 − (1 − λT)²), i.e. σ·sqrt(λT/(2 − λT)): 0.58 σ at the default λT = 0.5 (0.19 nm for
    the MSN-400's 1/3 nm), σ at λT = 1 (docs/science.md#the-control-law-and-its-misprint).
    """
    if not 0 < lambda_dt < 2:
        raise ControllerConfigError(f"lambda*dt = {lambda_dt:g}: the noise floor needs 0 < lambda*dt < 2")
    return sensor_noise_nm * math.sqrt(lambda_dt / (2.0 - lambda_dt))


@kernels.loop_kernel
def fl_step(p, c, s, hist, y, ym, ym_next, x_applied, t_s):
    """One tick of the discrete FL law at time t_s [s]; returns Δx [V]. See the module docstring.

    Missed ticks (t_s − the last call's t_s = G periods, G > 1): the voltage written last was held
    over them, so the lag model runs G periods under it (env = F + (env_prev − F)·a_T^G) and the
    delay line gets an entry for each missed tick, so that "the reading of L ago" still means L
    ago. The reference moved over the missed ticks without the law: the error is taken against
    the displacement the last write aimed at (its y_m(t + T)), not against y_m now, so that the
    law meets the reference's motion as the feed-forward it is on every other tick rather than as
    an error to decay at λ — a missed tick costs its own sample, not the λT-decay after it."""
    ky = c[C_KY]
    kz = c[C_KZ]
    rtol = c[C_RTOL]
    z = observe_z(p, s, S_Z, S_XOBS, x_applied, rtol, c, C_MEMO)
    F = ky * x_applied + kz * z
    env_prev = s[S_ENV]
    R = hist.shape[1]
    head = int(s[S_HEAD])
    a_t = c[C_AT]
    b = c[C_AR]
    gap = periods_since(s[S_TLAST], t_s, c[C_DT])
    s[S_TLAST] = t_s
    if gap > 1.0:
        pushes = int(min(gap - 1.0, float(R)))  # older entries than the delay line holds are overwritten anyway
        skipped = gap - 1.0 - pushes
        if skipped > 0.0:  # the lag over the missed ticks that leave no entry
            env_prev = F + (env_prev - F) * a_t ** skipped
        for _ in range(pushes):  # the missed ticks: F held, the lag moving on
            hist[0, head % R] = F
            hist[1, head % R] = env_prev
            env_prev = F + (env_prev - F) * a_t
            head += 1
    hist[0, head % R] = F
    hist[1, head % R] = env_prev
    j = (head - int(c[C_M])) % R
    pred = hist[0, j] + (hist[1, j] - hist[0, j]) * b  # what the sensor should read now
    now_r = F + (env_prev - F) * b  # the model's displacement at t − r
    env = F + (env_prev - F) * a_t  # … and at t
    if y == y:
        d = y - pred
        s[S_D] = d
    else:
        d = s[S_D]
    aim = s[S_AIM]
    e = now_r + d - (aim if gap > 1.0 and aim == aim else ym)
    env_des = ym_next - d + (1.0 - c[C_LAMDT]) * e
    f_des = (env_des - b * env) / (1.0 - b)
    dx = invert_hysteresis(p, z, x_applied, f_des, ky, kz, c[C_GFLOOR], rtol, c, C_MEMO)
    s[S_ENV] = env
    s[S_HEAD] = head + 1
    s[S_AIM] = ym_next
    return dx


class FeedbackLinearization(Controller):
    """The seed's feedback-linearization controller (eq. 5–8), discrete, observer-based.

    lambda_per_s [1/s]: the error decay rate λ; default 0.5/dt. compensate_dynamics: use the
    profile's ``dynamics`` (lag, delay, modes) if it has them. With modes, λ is the rate of the
    mismatch filter (default ω/2 of the dominant mode, ``piezod.control.fl_mode.dominant_mode``,
    at most 0.5/dt) and mode_damping_ratio the damping the internal model's dominant mode is given
    about the reference (default 0.7). ``modes``: the modes compensated (() without);
    ``mode``: the dominant one (None without modes).
    """

    name = "fl"

    def __init__(self, profile: Profile, dt_s: float, lambda_per_s: float | None = None,
                 allow_lambda_dt_above_1: bool = False, compensate_dynamics: bool = True,
                 mode_damping_ratio: float = DEFAULT_MODE_DAMPING_RATIO) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ControllerConfigError(f"dt_s = {dt_s!r} must be > 0")
        modes = tuple(profile.dynamics.modes) if compensate_dynamics else ()
        mode = modes[dominant_mode(modes)] if modes else None
        if lambda_per_s is not None:
            lam = float(lambda_per_s)
        elif mode is not None:
            lam = min(DEFAULT_LAMBDA_OVER_OMEGA * mode.omega_rad_s, DEFAULT_LAMBDA_DT / dt_s)
        else:
            lam = DEFAULT_LAMBDA_DT / dt_s
        lam_dt = lam * dt_s
        if not (math.isfinite(lam) and lam > 0):
            raise ControllerConfigError(f"lambda_per_s = {lambda_per_s!r} must be > 0")
        if lam_dt >= 2.0:
            raise ControllerConfigError(f"lambda_per_s = {lam:g}: lambda*dt = {lam_dt:g} >= 2 makes "
                                        "e_(k+1) = (1 - lambda*dt) e_k unstable")
        if lam_dt > 1.0 and not allow_lambda_dt_above_1:
            raise ControllerConfigError(f"lambda_per_s = {lam:g}: lambda*dt = {lam_dt:g} > 1 overshoots "
                                        "(set allow_lambda_dt_above_1 to run it anyway)")
        self.profile = profile
        self.dt_s = float(dt_s)
        self.lambda_per_s = lam
        self.lambda_dt = lam_dt
        p = profile.params
        dyn = profile.dynamics if compensate_dynamics else None
        self.lag_s = dyn.lag_s if dyn else 0.0
        self.delay_s = dyn.delay_s if dyn else 0.0
        m, r = divmod(self.delay_s, dt_s)
        if dt_s - r < 1e-9 * dt_s:  # delay an exact multiple of dt, up to rounding
            m, r = m + 1, 0.0
        self._p = p.as_array()
        self._c = np.zeros(N_C)
        self._c[C_LAMDT] = lam_dt
        self._c[C_AT] = math.exp(-dt_s / self.lag_s) if self.lag_s > 0 else 0.0
        self._c[C_AR] = math.exp(-(dt_s - r) / self.lag_s) if self.lag_s > 0 else 0.0
        self._c[C_M] = m
        self._c[C_GFLOOR] = 0.5 * p.alpha * p.k
        self._c[C_RTOL] = kernels.LOOP_RTOL
        self._c[C_KY] = p.alpha * p.k
        self._c[C_KZ] = (1 - p.alpha) * p.D * p.k
        self._c[C_DT] = dt_s
        self._s = np.zeros(N_S)
        self._sv = self._s.data.cast("B").cast("d")  # z read as a Python float, not a numpy scalar
        self._hist = np.zeros((2, int(m) + 2))
        self.modes = modes
        self.mode = mode
        self._mode = None
        if modes:
            if not (math.isfinite(mode_damping_ratio) and 0 < mode_damping_ratio <= 2):
                raise ControllerConfigError(f"mode_damping_ratio = {mode_damping_ratio!r} must be in (0, 2]")
            self.mode_damping_ratio = float(mode_damping_ratio)
            try:
                self._mode = ModeCompensation(self._p, self._c[C_KY], self._c[C_KZ], self._c[C_GFLOOR], modes,
                                              self.delay_s, dt_s, lam, damping_ratio_closed=mode_damping_ratio,
                                              lag_s=self.lag_s)
            except ValueError as exc:
                raise ControllerConfigError(f"profile {profile.name!r}: {exc}") from None
        self.reset(0.0, math.nan, dt_s)

    def reset(self, x0_v: float, y0_nm: float, dt_s: float) -> None:
        if abs(dt_s - self.dt_s) > 1e-12 * self.dt_s:
            raise ControllerConfigError(f"the controller was built for dt = {self.dt_s} s, the loop runs {dt_s} s")
        z0 = self.profile.z_init
        f0 = self._c[C_KY] * x0_v + self._c[C_KZ] * z0
        self._s[:] = (z0, x0_v, f0, 0.0, (y0_nm - f0) if math.isfinite(y0_nm) else 0.0, math.nan, math.nan)
        self._hist[0, :] = f0
        self._hist[1, :] = f0
        if self._mode is not None:
            self._mode.reset(z0, x0_v, y0_nm)

    def update(self, t_s, dt_s, y_nm, ym_nm, ym_next_nm, x_applied_v) -> float:
        if self._mode is not None:
            m = self._mode
            return fl_mode_step(self._p, m.c, m.s, m.mats, m.vecs, m.hist, y_nm, ym_nm, ym_next_nm,
                                x_applied_v, t_s) / dt_s
        return fl_step(self._p, self._c, self._s, self._hist, y_nm, ym_nm, ym_next_nm, x_applied_v, t_s) / dt_s

    @property
    def z(self) -> float:
        if self._mode is not None:
            return self._mode.s_floats[MS_Z]
        return self._sv[S_Z]

    @property
    def law_kind(self) -> int:
        """LAW_FL, or LAW_FL_MODE with modes (fl_mode_step)."""
        return LAW_FL if self._mode is None else LAW_FL_MODE

    @property
    def law_shape(self) -> LawShape:
        m = self._mode
        if m is None:
            return LawShape(N_C, N_S, 2, int(self._hist.shape[1]))
        return LawShape(m.c.size, m.s.size, m.hist.shape[0], m.hist.shape[1], m.mats.shape[1])

    def adopt_law_arrays(self, arrays: LawArrays, axis: int) -> None:
        sh = self.law_shape
        p = arrays.p[axis]
        p[:] = self._p
        c, s = arrays.c[axis, :sh.c_len], arrays.s[axis, :sh.s_len]
        hist = arrays.hist[axis, :sh.hist_rows * sh.hist_cols].reshape(sh.hist_rows, sh.hist_cols)
        m = self._mode
        if m is None:
            c[:], s[:], hist[:] = self._c, self._s, self._hist
            self._p, self._c, self._s, self._hist = p, c, s, hist
            self._sv = s.data.cast("B").cast("d")
            return
        N = sh.n_model
        mats = arrays.mats[axis, :3 * N * N].reshape(3, N, N)
        vecs = arrays.vecs[axis, :8 * N].reshape(8, N)
        c[:], s[:], hist[:], mats[:], vecs[:] = m.c, m.s, m.hist, m.mats, m.vecs
        self._p = m.p = p
        m.c, m.s, m.hist, m.mats, m.vecs = c, s, hist, mats, vecs
        m.s_floats = s.data.cast("B").cast("d")

    def describe(self) -> dict:
        d = {"controller": self.name, "lambda_per_s": self.lambda_per_s, "lambda_dt": self.lambda_dt,
             "lag_s": self.lag_s, "delay_s": self.delay_s, "profile": self.profile.name}
        if self._mode is not None:
            m = self._mode
            d["modes"] = [{**mode.as_dict(), "residue": mode.residue} for mode in self.modes]
            if len(self.modes) == 1:
                d["mode"] = self.modes[0].as_dict()
            d["dominant_mode"] = m.dominant
            d["mode_damping_ratio"] = self.mode_damping_ratio
            d["inverse_a1_s"] = m.a1
            d["inverse_a2_s2"] = m.a2
            d["compensation"] = "internal model (fl_mode)"
        if self.lambda_dt > 1.0:
            d["warning"] = f"lambda*dt = {self.lambda_dt:g} > 1: the error overshoots"
        return d
