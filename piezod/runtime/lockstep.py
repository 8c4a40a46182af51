"""Lockstep runs: the daemon's engine under the stepped clock, as fast as the CPU allows.

Used by ``piezocal simulate``, the tests and the benches. A lockstep run is the daemon's own tick
(``piezod.runtime.engine.Engine.tick_once``: the supervisor, the safety checks, the loop core)
on an in-process link: the run is posted through the link's daemon side, as the daemon posts one,
and the engine takes it after its first (idle) tick, so the run starts on the tick after, as in
the daemon. That idle tick reads the sensor (and drives the safe output) once before the run: a
seeded simulator's noise is one sample further along in the run than it was under the bare core
lockstep once ran (figures move in their noise only: noise-free runs are the same to 1e-15).
``simulate`` runs one on the simulator, its config (``sim_config``) and its
lifecycle (open, start, close) included.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from typing import Any

from piezod.config import DaemonConfig
from piezod.control.base import Controller
from piezod.control.record import RunRecord
from piezod.control.trajectory import Trajectory, TrajectoryLimits, validate
from piezod.driver import Driver, DriverConfigError, create_driver
from piezod.model.loops import major_loop
from piezod.model.profile import Profile, profile_mapping, with_mismatch
from piezod.runtime.clock import SteppedClock
from piezod.runtime.engine import Engine
from piezod.runtime.link import CommandRecord, Link
from piezod.runtime.loop import DEFAULT_SLEW_V_PER_S
from piezod.runtime.states import Command, Refusal

# A lockstep run measures the tracking error: the daemon's tracking check (|y − y_m| > max_error_nm)
# would cut the measurement short where it is largest (a step, open loop, a mismatched model).
# Every other check of the daemon's stays on.
LOCKSTEP_SAFETY: Mapping[str, Any] = {"max_error_nm": None}


def trajectory_limits(profile: Profile, dt_s: float, slew_v_per_s: float = DEFAULT_SLEW_V_PER_S,
                      position_limits_nm: tuple[float, float] | None = None) -> TrajectoryLimits:
    """Limits from the profile: its reach (major-loop tips) ∩ the position limits; the smallest
    slope dy/dx = αk (class I) for the rate check; where in each tick the loop takes its
    reference (``reference_offset_s``) and the plate's lag (``dynamics.lag_s``) for the band check."""
    lo_v, hi_v = profile.voltage_range_v
    y_lo, y_hi = major_loop(profile.params, lo_v, hi_v).reach_nm
    if position_limits_nm is not None:
        y_lo, y_hi = max(y_lo, position_limits_nm[0]), min(y_hi, position_limits_nm[1])
    return TrajectoryLimits(position_min_nm=y_lo, position_max_nm=y_hi, slew_v_per_s=slew_v_per_s,
                            gain_min_nm_per_v=profile.params.alpha * profile.params.k, dt_s=dt_s,
                            offset_s=reference_offset_s(profile, dt_s), lag_s=profile.dynamics.lag_s)


def reference_offset_s(profile: Profile, dt_s: float) -> float:
    """Where in each tick the reference is taken: at the instant the sensor sampled the reading
    the loop gets, t − (latency mod dt), from the profile's ``dynamics.delay_s``."""
    m, r = divmod(profile.dynamics.delay_s, dt_s)
    return 0.0 if dt_s - r < 1e-9 * dt_s else -r


class _MissingClock(SteppedClock):
    """The stepped clock, missing the deadlines of the ticks in ``skip`` (set once the run's start
    tick is known) as the real-time clock misses them: the tick skipped and counted."""

    def __init__(self, dt_s: float) -> None:
        super().__init__(dt_s)
        self.skip: frozenset[float] = frozenset()

    def wait(self) -> float:
        while self.tick in self.skip:
            self.tick += 1.0
            self.missed += 1
            self.missed_late_wake += 1
        return super().wait()


def run_lockstep(driver: Driver, controller: Controller, trajectory: Trajectory, profile: Profile,
                 rate_hz: float, slew_v_per_s: float = DEFAULT_SLEW_V_PER_S,
                 position_limits_nm: tuple[float, float] | None = None,
                 skip_ticks: Collection[int] = (), safety: Mapping[str, Any] | None = None) -> RunRecord:
    """Validate the trajectory, then run it on a started driver through the daemon's engine: the
    reference is the very array validation checked (sampled where the loop takes it, the profile's
    dynamics known). The engine's safety checks are the daemon's (``piezod.config.SafetyConfig``)
    with this slew limit and these position limits, and ``safety`` over them (default
    ``LOCKSTEP_SAFETY``); a check that trips ends the run there, as in the daemon. The record's
    times are the trajectory's (t = 0 at the run's start tick).

    skip_ticks: ticks of the run not run, as a deadline the daemon's real-time clock missed: the
    clock goes on, the driver and the controller next see the tick after, the voltage held
    meanwhile, and the record has no row for them (what a miss does to tracking, reproducibly)."""
    dt = 1.0 / rate_hz
    limits = trajectory_limits(profile, dt, slew_v_per_s, position_limits_nm)
    ym = validate(trajectory, limits)
    n_ticks = ym.size - 1
    cfg = DaemonConfig.model_validate({
        "rate_hz": rate_hz, "realtime": {"clock": "stepped"},
        "safety": {"slew_v_per_s": slew_v_per_s, "position_limits_nm": position_limits_nm,
                   **(LOCKSTEP_SAFETY if safety is None else safety)}})
    link = Link(n_ticks + 4, in_process=True, ref_samples=ym.size)
    try:
        clock = _MissingClock(dt)
        engine = Engine(cfg, link.loop_side(), driver, controller, profile, clock)
        d = link.daemon
        seq = d.post(CommandRecord(Command.RUN, 1, d.write_reference(ym), ym.size))
        engine.tick_once()  # an idle tick: the loop takes a command after a tick, the run starts on the next
        if d.answered(seq) is not Refusal.OK:
            raise RuntimeError(f"the engine refused the lockstep run: {d.answered(seq)!r}")
        assert engine.armed is not None
        start = int(engine.armed.start_tick)
        clock.skip = frozenset(float(start + k) for k in skip_ticks)
        for _ in range(n_ticks + len(clock.skip)):
            engine.tick_once()
            if engine.run_num == 0:
                break
        cols = link.blocks.ring.columns()
    finally:
        link.close()
    cols = {name: c[cols["run"] == 1] for name, c in cols.items()}
    t_start = start * dt  # the trajectory's t = 0: the run's start tick
    cols["t_s"] = cols["t_s"] - t_start
    cols["measured_at_s"] = cols["measured_at_s"] - t_start
    cols["tick"] = cols["tick"] - start
    return RunRecord(columns=cols, dt_s=dt, trajectory=trajectory, controller=controller.describe())


def sim_config(twin: Profile, seed: int | None = None, noise_rms_nm: float | None = None, fidelity: str | None = None,
               stage: str | None = None, mismatch_pct: float = 0.0) -> dict[str, Any]:
    """The simulator's config for a lockstep run (docs/sim.md): the plate of profile ``twin``, its
    parameters off by ``mismatch_pct`` % (``with_mismatch``), the sensor's seed and noise, the
    fidelity (None: the simulator's defaults), and ``stage`` "F_HZ:ZETA": its DC-driven stage with
    one mode."""
    sensor = {k: v for k, v in (("seed", seed), ("noise_rms_nm", noise_rms_nm)) if v is not None}
    cfg: dict[str, Any] = {"profile": profile_mapping(with_mismatch(twin, mismatch_pct)), "sensor": sensor}
    if fidelity is not None:
        cfg["fidelity"] = fidelity
    if stage:
        try:
            f_hz, zeta = (float(v) for v in stage.split(":"))
        except ValueError:
            raise DriverConfigError(f"--stage {stage!r}: expected F_HZ:ZETA, e.g. 2500:0.03") from None
        cfg["stage"] = {"frequency_hz": f_hz, "damping_ratio": zeta}
    return cfg


def simulate(controller: Controller, trajectory: Trajectory, profile: Profile, rate_hz: float,
             config: Mapping[str, Any]) -> RunRecord:
    """``run_lockstep`` on the simulator (the driver "sim", by name through the registry): opened
    with ``config`` (``sim_config``), started, and closed after the run, whatever happens."""
    driver = create_driver("sim")
    driver.open(config)
    try:
        driver.start()
        return run_lockstep(driver, controller, trajectory, profile, rate_hz)
    finally:
        driver.close()
