r"""The model's error during a run, from what the loop records (docs/daemon.md#model-drift).

The FL observer steps the profile's hysteresis over the voltage actually applied and records its
state z each tick, so the profile's open-loop prediction of every reading costs nothing on the
loop path. Tick k's reading follows the drive written at tick k − 1 (the loop reads, then writes),
through the profile's dynamics: the lag τ (``dynamics.lag_s``) and the latency L = mT + r
(``dynamics.delay_s``):

.. math::

    F_k = \kappa_x x_{k-1} + \kappa_z z_k, \qquad
    e_k = F_k + (e_{k-1} - F_k)\,a, \qquad
    \hat y_k = F_{k-m} + (e_{k-m-1} - F_{k-m})\,b,

a = e^{−T/τ}, b = e^{−(T−r)/τ} (a = b = 0 without a lag: ŷ_k = F_{k−m}); κx = αk, κz = (1−α)Dk
(seed eq. 1). The model error of a run is the RMS of y_k − ŷ_k after its first 20 ms, over the
**quasi-static ticks**: those whose reference moved less than ``QUIET_NM`` over the last
``QUIET_TICKS`` ticks, none of them late. There the profile's hysteresis alone decides the
reading; on fast stretches the envelope's first-order lag is only an approximation of the plate's
modes, and a missed tick holds the drive for longer than the recursion knows — both would make
an exact profile look drifted (measured on the sim plate's trapezoid: 0.97 nm over all ticks with
the exact profile, against its 0.33 nm noise). A drift of the hysteresis shows on the holds as
much as anywhere. ``Watch`` keeps the recursion's state across the logger's batches (a compiled first-order
recursion, ``first_order_into``), off the loop path. A profile with a mechanical mode
is not watched (its prediction needs the mode's state as well).

**The hysteresis width the data show**, against the profile's: the readings and the predictions
are binned by the applied voltage (``WIDTH_BINS`` over the profile's range) on the rising and on
the falling branch (the sign of the last voltage change); the width is the largest difference of
the two branches' means over the bins both visited, for the readings and for the predictions
alike — a drift of κw shows as a wider or narrower loop than the profile's. These are the ramps'
widths: on the sim plate's trapezoid the exact profile shows 22.0 nm against its prediction's
24.6 nm (the first-order envelope overstates the plate's dynamic widening), and κw +20 % moves
the ratio of the two by a fifth (tests/unit/runlog/test_drift.py): compare a run's ratio with
an earlier run's on the same trajectory rather than with 1.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

QUIET_TICKS = 10
QUIET_NM = 0.5
WIDTH_BINS = 32


@nb.njit(cache=True)
def first_order_into(a: float, e_prev: float, F: np.ndarray, out: np.ndarray) -> None:
    """out[k] = e_k = a e_{k−1} + (1 − a) F_k, from e_{−1} = e_prev (the envelope's lag above).

    Compiled (and cached on disk) rather than scipy.signal.lfilter: importing scipy.signal costs
    the daemon's run logger ~0.5 s of its start, which a SIGTERM just after READY waited for."""
    g = 1.0 - a
    for k in range(F.shape[0]):
        e_prev = g * F[k] + a * e_prev
        out[k] = e_prev


class Watch:
    """The running model error of one run. profile: the run's profile; dt_s: the loop period [s]."""

    def __init__(self, profile, dt_s: float, settle_s: float) -> None:
        p = profile.params
        self.k = p.k  # [nm/V]: the gain (the loop view's scale, piezod.runlog.recorder)
        self.kx = p.alpha * p.k
        self.kz = (1.0 - p.alpha) * p.D * p.k
        lag, delay = profile.dynamics.lag_s, profile.dynamics.delay_s
        m, r = divmod(delay, dt_s)
        if dt_s - r < 1e-9 * dt_s:
            m, r = m + 1, 0.0
        self.m = int(m)
        self.a = math.exp(-dt_s / lag) if lag > 0 else 0.0
        self.b = math.exp(-(dt_s - r) / lag) if lag > 0 else 0.0
        self.settle_s = settle_s
        self.t0: float | None = None
        self.last_v = math.nan
        self.env = math.nan  # e_{k−1}
        self.tail_F = np.empty(0)  # the last m values of F and of e_{k−1}, for the latency
        self.tail_e = np.empty(0)
        self.sq = 0.0
        self.n = 0
        self.dt_s = dt_s
        self.hist_t = np.empty(0)  # the last QUIET_TICKS ticks' times and references
        self.hist_ref = np.empty(0)
        self.v_lo, self.v_hi = profile.voltage_range_v
        self.bins = np.zeros((2, 3, WIDTH_BINS))  # [rising, falling] × [count, Σ reading, Σ prediction]
        self.v_prev2 = math.nan  # x_{k−2} for the first tick of a batch
        first_order_into(self.a, 0.0, np.zeros(1), np.empty(1))  # compiled (or loaded) now, not in a run's pass

    def add(self, t_s: np.ndarray, voltage_v: np.ndarray, z: np.ndarray, position_nm: np.ndarray,
            setpoint_nm: np.ndarray) -> None:
        if t_s.size == 0:
            return
        if self.t0 is None:
            self.t0 = float(t_s[0])
        # quiet: the reference still and no late tick over the last QUIET_TICKS ticks
        tt = np.concatenate([self.hist_t, t_s])
        rr = np.concatenate([self.hist_ref, setpoint_nm])
        self.hist_t, self.hist_ref = tt[-QUIET_TICKS:], rr[-QUIET_TICKS:]
        q = np.zeros(t_s.size, dtype=bool)
        off = tt.size - t_s.size
        if tt.size > QUIET_TICKS:
            w = QUIET_TICKS
            span_t = tt[w:] - tt[:-w]
            lo = np.minimum.reduce([rr[i:rr.size - w + i] for i in range(w + 1)])
            hi = np.maximum.reduce([rr[i:rr.size - w + i] for i in range(w + 1)])
            ok = (np.abs(span_t - w * self.dt_s) <= 0.5 * self.dt_s) & (hi - lo <= QUIET_NM)
            idx = np.arange(w, tt.size) - off
            sel = idx >= 0
            q[idx[sel]] = ok[sel]
        prev_v = np.concatenate([[self.last_v], voltage_v[:-1]])
        F = self.kx * prev_v + self.kz * z
        self.last_v = float(voltage_v[-1])
        if not math.isfinite(self.env):  # the first tick: at rest at its own F
            first = F[np.isfinite(F)]
            self.env = float(first[0]) if first.size else math.nan
            if not math.isfinite(self.env):
                return
        Ff = np.where(np.isfinite(F), F, self.env)
        # e_k = a e_{k−1} + (1 − a) F_k, from e_{k−1} = self.env; e_prev[k] = e_{k−1}
        env = np.empty_like(Ff)
        first_order_into(self.a, self.env, Ff, env)
        e_prev = np.concatenate([[self.env], env[:-1]])
        self.env = float(env[-1])
        allF = np.concatenate([self.tail_F, Ff])
        allE = np.concatenate([self.tail_e, e_prev])
        if self.m:
            Fm, Em = allF[:-self.m], allE[:-self.m]
            self.tail_F, self.tail_e = allF[-self.m:], allE[-self.m:]
        else:
            Fm, Em = allF, allE
        k = min(Fm.size, position_nm.size)
        pred = Fm[-k:] + (Em[-k:] - Fm[-k:]) * self.b
        y = position_nm[-k:]
        keep = (t_s[-k:] - self.t0 >= self.settle_s) & np.isfinite(y) & np.isfinite(pred) & q[-k:]
        err = y[keep] - pred[keep]
        self.sq += float(np.sum(err * err))
        self.n += int(err.size)
        # the loop's branches: binned by x_{k−1}, the direction of x_{k−1} − x_{k−2}
        xv = prev_v[-k:]
        before = np.concatenate([[self.v_prev2], prev_v[:-1]])[-k:]
        self.v_prev2 = float(prev_v[-1])
        step = xv - before
        b = np.floor((xv - self.v_lo) / (self.v_hi - self.v_lo) * WIDTH_BINS)
        use = (t_s[-k:] - self.t0 >= self.settle_s) & np.isfinite(y) & np.isfinite(pred) & (step != 0) \
            & np.isfinite(b) & (b >= 0) & (b < WIDTH_BINS)
        for branch, sel in ((0, use & (step > 0)), (1, use & (step < 0))):
            idx = b[sel].astype(np.int64)
            np.add.at(self.bins[branch, 0], idx, 1.0)
            np.add.at(self.bins[branch, 1], idx, y[sel])
            np.add.at(self.bins[branch, 2], idx, pred[sel])

    @property
    def rms_nm(self) -> float | None:
        return math.sqrt(self.sq / self.n) if self.n else None

    def widths_nm(self) -> tuple[float | None, float | None]:
        """(the readings' loop width, the profile's prediction's) [nm], None without both branches."""
        n_up, n_dn = self.bins[0, 0], self.bins[1, 0]
        both = (n_up >= 3) & (n_dn >= 3)
        if not both.any():
            return None, None
        out = []
        for col in (1, 2):
            up = self.bins[0, col, both] / n_up[both]
            dn = self.bins[1, col, both] / n_dn[both]
            out.append(float(np.max(np.abs(dn - up))))
        return out[0], out[1]
