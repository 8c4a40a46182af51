"""SimDriver: the digital twin of the seed's rig, registered as driver ``sim``.

A 215 kHz-excited piezo plate (Bouc–Wen hysteresis from drive amplitude to displacement, a modal
response over 0–500 kHz, envelope dynamics) measured by an emulated MSN-400 vibrometer (noise,
resolution, sample rate, latency, range), with faults on demand. It advances only on the (t, dt)
it is given — never on the wall clock — so a lockstep loop runs it as fast as the CPU allows.
With ``stage`` set it is instead a DC-driven stage: the hysteresis output drives the stage's linear
part directly — an optional first-order lag, then 1 to 4 mechanical modes of unit static gain in all,
read through a sensor latency of any length (no carrier, no sweep). On a multi-axis stage,
``coupling`` adds a fraction of the other axes' displacement to this one's (``bind_stage``,
docs/sim.md#cross-coupling-between-axes). See plate.py for the physics and config.py for every setting.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from pydantic import ValidationError

from piezod.driver import (
    OK,
    Acquisition,
    Capabilities,
    Driver,
    DriverConfigError,
    LifecycleError,
    Reason,
    State,
    SweepResult,
    TickResult,
    TwinArrays,
    UnsupportedError,
    error,
)
from piezod.errors import ParameterError, ProfileError
from piezod.model import kernels, twin
from piezod.model.params import NormalizedParams
from piezod.model.profile import Profile, load_profile, parse_mapping
from piezod_sim import noise, plate
from piezod_sim.config import RING_SAMPLES, FaultConfig, SimConfig, parse_config
from piezod_sim.plate import (
    COUPLED_NM,
    LATENCY,
    NEED_NOISE,
    OUT_OWN,
    OUT_T,
    OUT_TRUE,
    OUT_X,
    T_PLANT,
)

REG_VOLTAGE_V, REG_TIME_S, REG_POSITION_NM, REG_SIZE = 0, 1, 2, 4
_SATURATED = error(Reason.SENSOR_SATURATED)
NOISE_BLOCK = 1 << 11  # the sensor's next 1 024 samples' normals, topped up after each advance (twin.top_up)
SWEEP_SETTLE_TAU = 10.0
SWEEP_AVERAGE_SAMPLES = 32


def _ps_field(index: int, doc: str) -> property:
    """A float attribute stored in the driver's ps[index] (read as a Python float)."""

    def get(self: SimDriver) -> float:
        return self._psv[index]

    def put(self: SimDriver, value: float) -> None:
        self._psv[index] = value

    return property(get, put, doc=doc)


class SimDriver(Driver):
    """The simulated rig. After open(): ``profile`` is the twin's truth, ``voltage_v`` the drive
    amplitude being applied, ``true_position_nm`` the noise-free measurement of the last read (what
    a perfect sensor with this one's latency would read: the axis's displacement including what it
    receives through ``coupling``), ``own_position_nm`` this axis's own noise-free displacement at
    its newest sensor sample as of the last read (no latency, without the coupled-in part): what
    the other axes of a stage couple from."""

    name = "sim"

    def __init__(self) -> None:
        self._new_store()  # before the base's attributes: they live in it (the properties below)
        super().__init__()
        self.config: SimConfig | None = None
        self.profile: Profile | None = None
        self.voltage_v = 0.0
        self.true_position_nm = math.nan
        self.own_position_nm = math.nan
        self._faults: list[FaultConfig] = []
        self._steps: list[FaultConfig] = []
        self._carrier = False
        self._coupling: tuple[tuple[SimDriver, float], ...] = ()  # (peer, fraction), resolved by bind_stage
        self._excitation_hz = math.nan
        self._register: np.ndarray | None = None

    @property
    def _cfg(self) -> SimConfig:
        """The config ``open`` parsed (the hooks run only on an opened driver)."""
        if self.config is None:
            raise LifecycleError(f"{self.name}: the driver was never opened")
        return self.config

    # -- the scalar state, in ps (piezod_sim.plate: Z .. STARTED) ------------------------------
    def _new_store(self) -> None:
        old = getattr(self, "_psv", None)
        if old is not None:
            old[plate.SIMPLE] = 0.0  # a compiled tick that adopted the old store (fastio) leaves it alone
        self._ps = np.zeros(plate.N_PS)
        # the tick reads the plate's scalars through this view: Python floats, where indexing the
        # array makes a numpy scalar object each time (the loop allocates nothing per tick)
        self._psv = self._ps.data.cast("B").cast("d")
        self._psv[plate.POS_NM] = self._psv[plate.READ_T] = math.nan

    position_nm = _ps_field(plate.POS_NM, "the last reading [nm] (NaN when there is none)")
    measured_at_s = _ps_field(plate.READ_T, "when the last reading was taken [s]")
    voltage_v = _ps_field(plate.X_V, "the drive amplitude being applied [V]")
    true_position_nm = _ps_field(plate.READ_TRUE, "the noise-free measurement of the last read [nm]")
    own_position_nm = _ps_field(plate.READ_OWN, "this axis's own displacement as of the last read [nm]")
    _x_v = _ps_field(plate.X_V, "the drive [V]")
    _z = _ps_field(plate.Z, "the twin's Bouc–Wen state")
    _ky = _ps_field(plate.KY, "αk [nm/V]")
    _kz = _ps_field(plate.KZ, "(1−α)Dk [nm]")
    _range_nm = _ps_field(plate.RANGE_NM, "the sensor's range [nm]")

    def _refresh_simple(self) -> None:
        """ps[SIMPLE]: 1 when the read and write are fastio's (no fault, parameter step, coupling
        or carrier); called wherever one of those changes."""
        self._psv[plate.SIMPLE] = 0.0 if (self._faults or self._steps or self._coupling or self._carrier) else 1.0

    def twin_arrays(self) -> TwinArrays | None:
        """The tick's arrays (piezod.model.twin's layout): the loop's compiled tick runs this driver's
        read and write itself while ps[SIMPLE] (docs/sim.md). None before open, and for a subclass
        that overrides the per-tick hooks (a test's logging rig): the compiled tick would skip them."""
        cls = type(self)
        if self.config is None or cls._read is not SimDriver._read or cls._write is not SimDriver._write:
            return None
        return TwinArrays(self._ps, self._C, self._ring, self._noise, self._noise_state, self._p)

    def adopt_twin_arrays(self, arrays: TwinArrays) -> None:
        """Move the tick's arrays into the given ones (rows of a stage's stacked arrays, which the
        compiled tick passes in one call): their contents copied, every method of this driver uses
        them from now on."""
        own = self.twin_arrays()
        if own is None:
            raise LifecycleError(f"{self.name}: adopt_twin_arrays() needs an open driver")
        for name in ("ps", "C", "ring", "noise", "nstate", "p"):
            new, old = getattr(arrays, name), getattr(own, name)
            if new.shape != old.shape or new.dtype != old.dtype:
                raise ValueError(f"adopt_twin_arrays: {name} {new.dtype}{new.shape} for {old.dtype}{old.shape}")
            new[...] = old
        self._ps, self._C, self._ring, self._noise = arrays.ps, arrays.C, arrays.ring, arrays.noise
        self._noise_state, self._p = arrays.nstate, arrays.p
        self._psv = arrays.ps.data.cast("B").cast("d")

    def twin_mirror(self) -> Callable[[], None] | None:
        """The output register (``state_file``) follows the drive: called after a compiled tick."""
        return self._mirror if self._register is not None else None

    def _mirror(self) -> None:
        reg = self._register
        if reg is not None:
            reg[REG_VOLTAGE_V] = self._psv[plate.X_V]

    @property
    def excitation_hz(self) -> float | None:
        """The excitation frequency [Hz] (the plate's base mode by default); None for a stage."""
        if self.config is not None and self.config.stage is not None:
            return None
        return self._excitation_hz

    # -- lifecycle hooks ---------------------------------------------------------------------
    def _open(self, config: dict[str, Any]) -> Capabilities:
        cfg = parse_config(config)
        try:
            if isinstance(cfg.profile, dict):
                prof = parse_mapping(cfg.profile, "sim driver config: profile")
            else:
                prof = load_profile(cfg.profile)
        except ProfileError as exc:
            raise DriverConfigError(f"sim driver config: profile: {exc}") from None
        lo, hi = prof.voltage_range_v
        if not lo <= cfg.safe_voltage_v <= hi:
            raise DriverConfigError(f"sim driver config: safe_voltage_v = {cfg.safe_voltage_v} outside the "
                                    f"profile's voltage range [{lo}, {hi}]")
        self.config, self.profile = cfg, prof
        self._new_store()
        self._coupling = ()  # a fresh open is not bound to a stage (ps[COUPLED_NM] starts at 0)
        self._p = prof.params.as_array()  # the twin's true parameters now: rewritten in place by parameter_step
        self._p_profile = self._p.copy()
        self._ky = prof.params.alpha * prof.params.k
        self._kz = (1.0 - prof.params.alpha) * prof.params.D * prof.params.k
        self._z0_profile = self._z0 = prof.params.z0 or 1.0  # z0 of the parameters now (w = z / z0)
        self._factors = (1.0, 1.0, 1.0, 1.0)  # (rho, sigma, kappa_x, kappa_w) factors applied now
        self._steps = []  # the parameter_step faults
        self._change_s = math.inf  # the next instant a parameter_step changes the parameters [s]
        self._ramping = False  # a parameter_step ramp in progress: the parameters change on every call
        self._q_profile: NormalizedParams | None = None
        self._noise_state = noise.seed_state(cfg.sensor.seed)  # drawn in compiled code: piezod_sim/noise.py
        self._noise = np.empty(NOISE_BLOCK)
        noise.fill_normal(self._noise_state, self._noise)
        self._ps[plate.NOISE_END] = NOISE_BLOCK  # normals 0 … NOISE_BLOCK − 1 of the stream drawn
        self._ring = np.zeros((4, RING_SAMPLES))
        self._ps[plate.FS] = cfg.sensor.rate_hz
        self._ps[plate.NOISE_RMS] = cfg.sensor.noise_rms_nm
        self._ps[plate.RESOLUTION] = cfg.sensor.resolution_nm
        st = cfg.stage
        stage = st is not None
        if st is not None:  # its modes (and lag) seen at DC: excitation frequency 0, the residues as given, scale 1
            self._modes = st.plate_modes()
            self._ps[plate.INV_GAIN] = 1.0
            self._poles, residues = plate.stage_poles_residues(self._modes, st.lag_s)
        else:
            self._modes = list(cfg.modes)
            self._ps[plate.INV_GAIN] = 1.0 / abs(plate.response(cfg.modes[0].frequency_hz, self._modes))
            self._poles, residues = plate.poles_residues(self._modes)
        self._C = np.zeros((5, self._poles.size), dtype=np.complex128)
        self._C[plate.C_RES] = residues
        self._carrier = cfg.fidelity == "carrier"
        self._xi = np.zeros((len(self._modes), 2))
        self._cs = np.array([1.0, 0.0])
        self._lock = np.zeros(cfg.carrier_samples_per_cycle + 1, dtype=np.complex128)
        self._x_v = 0.0
        self._z = prof.z_init
        self._faults = []
        for i, f in enumerate(cfg.faults):
            self._add_fault(f, f"faults[{i}]")
        self._stuck_value = math.nan
        # the latency L = m/f_s + r: m whole sensor samples, and (a stage's latency_s) the remainder r [s]
        # as the sensor's sampling phase, the samples at k/f_s − r: a read at t = K/f_s returns the
        # one taken at exactly t − L (plate._output)
        self._latency, self._ps[plate.PHASE_S] = cfg.sensor_latency()
        self._ps[plate.LATENCY] = self._latency
        self._range_nm = cfg.sensor.range_nm
        self._refresh_simple()
        if cfg.state_file:
            self._register = open_register(cfg.state_file)
        if stage:
            self._set_carrier(0.0)
        else:
            self.set_excitation(cfg.excitation_hz)
        self._apply_drive(cfg.safe_voltage_v, 0.0)
        if stage:  # at rest at the safe voltage's static displacement: Ȧ = pA + rF = 0
            self._C[plate.C_A] = -self._C[plate.C_RES] * self._ps[plate.F_NM] / self._C[plate.C_SLOPE]
        self._take_first_sample()
        self.own_position_nm = self._psv[OUT_OWN]  # what the peers see before this axis's first read
        return Capabilities(
            voltage_range_v=(lo, hi),
            max_tick_rate_hz=cfg.max_tick_rate_hz or cfg.sensor.rate_hz,
            safe_voltage_v=cfg.safe_voltage_v,
            hardware_clock=False,
            sweep=not stage,
            acquire=True,
            sensor_delay_s=(st.latency_s if st is not None and st.latency_s is not None
                            else cfg.sensor.latency_samples / cfg.sensor.rate_hz),
        )

    def _start(self) -> None:
        self._psv[plate.V_LO], self._psv[plate.V_HI] = self._v_lo, self._v_hi
        self._psv[plate.STARTED] = 1.0

    def _stop(self, safe_voltage_v: float) -> None:
        self._apply_drive(safe_voltage_v, self._ps[plate.T_PLANT])

    def stop(self) -> None:
        super().stop()
        self._psv[plate.STARTED] = 0.0  # here, not in _stop: recover() drives the safe output through it too

    def _close(self) -> None:
        self._psv[plate.STARTED] = 0.0
        if self._register is not None:
            self._register[REG_TIME_S] = self.time_s
            self._register[REG_POSITION_NM] = self.true_position_nm
            self._register = None  # the mapping goes with the array

    def _recover(self, safe_voltage_v: float) -> None:
        """Clear the injected faults and drive the safe output."""
        self.clear_faults()
        self._stop(safe_voltage_v)

    # -- a multi-axis stage: cross-coupling ----------------------------------------------------------
    def bind_stage(self, axis: str, peers: Mapping[str, Driver]) -> None:
        """Resolve ``coupling`` against the stage: this driver is axis ``axis``, ``peers`` every axis
        by name (itself included). Each peer named in ``coupling`` must be in ``peers``, be another
        open SimDriver, and not be this axis; otherwise ``DriverConfigError`` (the message names the
        peer and lists the stage's axes). Binding again replaces the binding; ``open`` forgets it.

        From then on every read adds Σ fraction · peer.own_position_nm — each peer's own displacement
        as of its most recent read — to the displacement this axis's sensor samples
        (docs/sim.md#cross-coupling-between-axes). Without ``coupling`` this does nothing."""
        if self.state is State.CLOSED:
            raise LifecycleError(f"{self.name}: bind_stage() needs an open driver, driver is closed")
        axes = ", ".join(peers) or "none"
        resolved = []
        for name, fraction in self._cfg.coupling.items():
            where = f"sim driver config: coupling.{name}"
            if name == axis:
                raise DriverConfigError(f"{where}: axis {axis!r} cannot couple to itself (stage axes: {axes})")
            if name not in peers:
                raise DriverConfigError(f"{where}: axis {axis!r} couples to {name!r}, which is not an axis of the "
                                        f"stage (stage axes: {axes})")
            peer = peers[name]
            if peer is self:
                raise DriverConfigError(f"{where}: {name!r} is this driver (axis {axis!r}): an axis cannot couple "
                                        f"to itself (stage axes: {axes})")
            if not isinstance(peer, SimDriver):
                raise DriverConfigError(f"{where}: axis {name!r} is driven by {type(peer).__name__} (driver "
                                        f"{peer.name!r}), not the sim: only a sim axis has a true displacement to "
                                        f"couple from (stage axes: {axes})")
            if peer.state is State.CLOSED:
                raise LifecycleError(f"{self.name}: bind_stage(): peer axis {name!r} is closed")
            resolved.append((peer, float(fraction)))
        self._coupling = tuple(resolved)
        if not resolved:
            self._ps[COUPLED_NM] = 0.0
        self._refresh_simple()

    @property
    def coupled_nm(self) -> float:
        """The coupled-in displacement [nm] this axis's sensor samples now: Σ fraction · peer's own
        displacement, as set at the last read (0 when not coupled)."""
        return float(self._ps[COUPLED_NM])

    # -- the plant -----------------------------------------------------------------------------
    def set_excitation(self, frequency_hz: float) -> None:
        """Excite at frequency_hz [Hz]; the lock-in phase follows (calibrated at that frequency)."""
        if self.config is not None and self.config.stage is not None:
            raise UnsupportedError("sim driver with stage: no excitation frequency to set (a DC-driven stage)")
        if not (math.isfinite(frequency_hz) and frequency_hz > 0):
            raise DriverConfigError(f"excitation_hz = {frequency_hz!r} must be a positive frequency")
        self._excitation_hz = float(frequency_hz)
        self._set_carrier(float(frequency_hz))

    def _set_carrier(self, frequency_hz: float) -> None:
        """The envelope slopes, one-sample steps, lock-in phase and carrier matrices at frequency_hz
        [Hz]; at 0 (a stage) the envelopes are the mode's own state and there is no carrier."""
        cfg = self._cfg
        w = 2 * math.pi * frequency_hz
        h = complex(plate.response(frequency_hz, self._modes))
        u = h / abs(h)
        self._ps[plate.UREF_RE], self._ps[plate.UREF_IM] = u.real, u.imag
        C = self._C
        C[plate.C_SLOPE] = self._poles - 1j * w
        hs = 1.0 / cfg.sensor.rate_hz
        C[plate.C_E] = np.exp(C[plate.C_SLOPE] * hs)
        C[plate.C_G] = (C[plate.C_E] - 1.0) / C[plate.C_SLOPE] * C[plate.C_RES]
        if frequency_hz == 0.0:
            return
        fc = cfg.carrier_samples_per_cycle * frequency_hz
        self._ps[plate.FS_CARRIER] = fc
        self._ps[plate.N_CARRIER] = math.floor(self._ps[plate.T_PLANT] * fc)
        self._phi, self._gam, rot = plate.carrier_matrices(self._modes, frequency_hz, 1.0 / fc)
        self._rot = np.array(rot)

    def _drift(self, t: float) -> tuple[float, float]:
        gain, offset = 1.0, 0.0
        for f in self._faults:
            if f.kind == "drift" and t >= f.start_s:
                span = min(t, f.start_s + f.duration_s) - f.start_s
                gain += f.gain_per_s * span
                offset += f.offset_nm_per_s * span
        return gain, offset

    def _apply_drive(self, voltage_v: float, t: float) -> None:
        """Hysteresis: the Bouc–Wen state follows the drive amplitude step (rate independent)."""
        if self._steps:
            self._retune(t)
        z = kernels.advance(self._p, self._z, voltage_v - self._x_v, kernels.LOOP_RTOL)  # as the twin's sim_drive
        if z - z == 0.0:  # finite
            self._z = z
        self._x_v = voltage_v
        self.voltage_v = voltage_v
        if self._register is not None:  # the amplifier's input, outside this process (a memory store)
            self._register[REG_VOLTAGE_V] = voltage_v
        if self._faults:
            self._update_force(t)
        else:
            self._psv[plate.F_NM] = self._ky * voltage_v + self._kz * self._z

    def _update_force(self, t: float) -> None:
        gain, offset = self._drift(t) if self._faults else (1.0, 0.0)
        self._psv[plate.F_NM] = gain * (self._ky * self._x_v + self._kz * self._z)
        self._psv[plate.OFFSET_NM] = offset

    def _advance(self, t: float) -> None:
        """Run the plant to t [s] (no-op if already there) and refresh the output sample."""
        ps = self._ps
        if self._steps:
            if self._psv[T_PLANT] < self._change_s < t:  # the parameters change inside: run the plant there first
                self._advance(self._change_s)
            self._retune(t)
        if self._faults:
            self._update_force(t)
        while True:
            if self._carrier:
                status = plate.carrier_advance(self._xi, self._phi, self._gam, self._rot, self._cs,
                                               self._lock, ps, self._ring, self._noise, t)
            else:
                status = plate.envelope_advance(self._C, ps, self._ring, self._noise, t)
            twin.top_up(self._noise_state, self._noise, self._ps)
            if status != NEED_NOISE:
                return

    def _take_first_sample(self) -> None:
        self._advance(1e-300)
        if self._ps[plate.HEAD] == 0:  # carrier mode samples on its own grid: force the t = 0 one
            plate._record(self._ps, self._ring, self._noise, 0.0, 0.0, 0.0)
            self._ps[plate.NEXT_K] = 1.0
            self._advance(1e-300)

    # -- per tick ------------------------------------------------------------------------------
    def _read(self, t: float, dt: float) -> TickResult:
        ps = self._psv
        if ps[plate.SIMPLE] == 1.0:
            if twin.sim_read(self._C, self._ps, self._ring, self._noise, self._noise_state, t) == 0:
                return OK
            return _SATURATED
        faults = self._faults
        if faults:
            latency = self._latency
            for f in faults:
                if f.start_s <= t < f.start_s + f.duration_s and f.kind == "latency_spike":
                    latency += f.extra_samples
            ps[LATENCY] = latency
        coupling = self._coupling
        if coupling:  # the peers' own displacement as of their most recent read, held until the next read
            c = 0.0
            j, n = 0, len(coupling)
            while j < n:  # small ints, no iterator object: a tick allocates nothing
                peer, fraction = coupling[j]
                c += fraction * peer.own_position_nm
                j += 1
            ps[COUPLED_NM] = c
        self._advance(t)
        result = OK
        y = ps[OUT_X]
        self.true_position_nm = ps[OUT_TRUE]
        self.own_position_nm = ps[OUT_OWN]
        self.measured_at_s = ps[OUT_T]
        rng = self._range_nm
        if faults:
            for f in faults:
                if not f.start_s <= t < f.start_s + f.duration_s:
                    if f.kind == "stuck":
                        self._stuck_value = math.nan
                    continue
                if f.kind == "dropout":
                    self.position_nm = math.nan
                    return error(Reason.SENSOR_DROPOUT)
                if f.kind == "stuck":
                    if math.isnan(self._stuck_value):
                        self._stuck_value = self.position_nm if math.isfinite(self.position_nm) else y
                    y = self._stuck_value
                elif f.kind == "saturation":
                    rng = min(rng, f.level_nm)
        if y > rng or y < -rng:
            y = rng if y > 0 else -rng
            result = error(Reason.SENSOR_SATURATED)
        self.position_nm = y
        return result

    def _write(self, t: float, dt: float, voltage_v: float) -> TickResult:
        if self._psv[plate.SIMPLE] == 1.0:
            twin.sim_write(self._C, self._ps, self._ring, self._noise, self._noise_state, self._p, t, voltage_v)
            if self._register is not None:  # the amplifier's input, outside this process (a memory store)
                self._register[REG_VOLTAGE_V] = voltage_v
            return OK
        if t > self._psv[T_PLANT]:
            self._advance(t)
        self._apply_drive(voltage_v, t)
        return OK

    # -- a drifting rig: parameter_step ------------------------------------------------------------
    def _retune(self, t: float) -> None:
        """The twin's true parameters at t [s] under the parameter_step faults; when they change, the
        hysteresis state is carried over with w = z/z0 continuous (docs/sim.md#a-drifting-rig). Steady
        state (no change): a few float operations, nothing kept."""
        if t < self._change_s and not self._ramping:
            return
        fr = fs = fx = fw = 1.0
        nxt = math.inf
        ramping = False
        for f in self._steps:
            s = f.fraction(t)
            if s == 1.0:
                fr, fs, fx, fw = fr * f.rho_factor, fs * f.sigma_factor, fx * f.kappa_x_factor, fw * f.kappa_w_factor
            elif s > 0.0:
                fr *= 1.0 + (f.rho_factor - 1.0) * s
                fs *= 1.0 + (f.sigma_factor - 1.0) * s
                fx *= 1.0 + (f.kappa_x_factor - 1.0) * s
                fw *= 1.0 + (f.kappa_w_factor - 1.0) * s
            if f.ramp_s > 0.0 and f.ramping(t):
                ramping = True
            for c in f.change_points_s():
                if t < c < nxt:
                    nxt = c
        self._change_s, self._ramping = nxt, ramping
        cur = self._factors
        if fr == cur[0] and fs == cur[1] and fx == cur[2] and fw == cur[3]:
            return
        self._factors = (fr, fs, fx, fw)
        p = self._p
        if fr == 1.0 and fs == 1.0 and fx == 1.0 and fw == 1.0:
            p[:] = self._p_profile
            z0 = self._z0_profile
        else:
            q = self._q_profile
            if q is None:  # factors other than 1 come from a parameter_step, whose _add_fault set it
                raise RuntimeError("sim driver: a parameter_step without the profile's normalized parameters")
            z0 = _paper_into(p, q.rho * fr, q.sigma * fs, q.n, q.kappa_x * fx, q.kappa_w * fw)
        self._ky = p[0] * p[1]
        self._kz = (1.0 - p[0]) * p[2] * p[1]
        self._z = self._z * (z0 / self._z0)
        self._z0 = z0

    @property
    def params(self):
        """The twin's true Bouc–Wen parameters now (paper form; after a parameter_step the A = D = 1
        representative of the moved set). ``profile.params`` stays the undrifted truth."""
        from piezod.model.params import BoucWenParams

        return BoucWenParams(*self._p.tolist())

    @property
    def hysteresis_nm(self) -> float:
        """The Bouc–Wen output F = αk x + (1−α)Dk z [nm] of the drive now (noise-free, before the
        plate's dynamics and any drift fault)."""
        return self._ky * self._x_v + self._kz * self._z

    @property
    def hysteresis_z(self) -> float:
        """The twin's Bouc–Wen state z now (in the paper form of ``params``)."""
        return float(self._z)

    # -- faults on demand ----------------------------------------------------------------------
    def _add_fault(self, fault: FaultConfig, where: str) -> None:
        if fault.kind == "parameter_step":
            if self._q_profile is None:
                if self.profile is None:
                    raise LifecycleError(f"{self.name}: a fault needs an opened driver")
                try:
                    self._q_profile = self.profile.params.normalized()
                except ParameterError as exc:
                    raise DriverConfigError(f"sim driver config: {where}.kind: parameter_step needs a profile with "
                                            f"the normalized form: {exc}") from None
            q = self._q_profile
            try:
                NormalizedParams(rho=q.rho * fault.rho_factor, sigma=q.sigma * fault.sigma_factor, n=q.n,
                                 kappa_x=q.kappa_x * fault.kappa_x_factor,
                                 kappa_w=q.kappa_w * fault.kappa_w_factor).paper()
            except ParameterError as exc:
                raise DriverConfigError(f"sim driver config: {where}: the moved parameters are not valid: "
                                        f"{exc}") from None
            self._steps.append(fault)
            self._change_s = min(self._change_s, *fault.change_points_s())
        self._faults.append(fault)
        self._refresh_simple()

    def inject(self, fault: FaultConfig | dict) -> None:
        """Add a fault (same fields as ``faults:`` in the config) while running. A parameter_step whose
        start_s has passed takes effect at the next read or write."""
        if not isinstance(fault, FaultConfig):
            try:
                fault = FaultConfig.model_validate(fault)
            except ValidationError as exc:
                err = exc.errors()[0]
                loc = ".".join(str(p) for p in err["loc"]) or "fault"
                raise DriverConfigError(f"sim driver: inject: fault.{loc}: {err['msg']}") from None
        self._add_fault(fault, "inject: fault")

    def clear_faults(self) -> None:
        """Clear every fault; a parameter_step's twin returns to its profile's parameters at once
        (w continuous)."""
        self._faults.clear()
        self._steps.clear()
        self._refresh_simple()
        self._stuck_value = math.nan
        self._change_s, self._ramping = math.inf, False
        if self._factors != (1.0, 1.0, 1.0, 1.0):
            self._factors = (1.0, 1.0, 1.0, 1.0)
            self._p[:] = self._p_profile
            self._ky = self._p[0] * self._p[1]
            self._kz = (1.0 - self._p[0]) * self._p[2] * self._p[1]
            self._z = self._z * (self._z0_profile / self._z0)
            self._z0 = self._z0_profile
        self._update_force(self._ps[plate.T_PLANT])

    # -- calibration ---------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """The plant's own time [s]: how far the simulation has been advanced."""
        return float(self._ps[plate.T_PLANT])

    def sweep(self, frequencies_hz: ArrayLike, drive_amplitude_v: float = 5.0) -> SweepResult:
        """Scan the excitation frequency at a fixed drive amplitude (seed Fig. 4, 5 V as Fig. 5).

        At each frequency the plate settles for 10 envelope time constants of its slowest mode,
        then the vibrometer's magnitude |X + jY| is averaged over 32 samples. Simulated time
        advances; the excitation frequency and the drive are restored afterwards.
        """
        if self.config is not None and self.config.stage is not None:
            raise UnsupportedError("sim driver with stage: cannot sweep the excitation frequency (a DC-driven "
                                   "stage has no carrier)")
        self._require_started("sweep")
        freqs = np.asarray(frequencies_hz, dtype=np.float64)
        if freqs.ndim != 1 or freqs.size == 0 or not np.all(np.isfinite(freqs)) or np.any(freqs <= 0):
            raise DriverConfigError("sweep: frequencies_hz must be a non-empty list of positive frequencies")
        lo, hi = self.capabilities.voltage_range_v
        if not lo <= drive_amplitude_v <= hi:
            raise DriverConfigError(f"sweep: drive_amplitude_v = {drive_amplitude_v} outside [{lo}, {hi}] V")
        f_before, v_before = self._excitation_hz, self.voltage_v  # not a stage: it has an excitation frequency
        settle = SWEEP_SETTLE_TAU * float(plate.envelope_tau_s(self._modes).max())
        period = 1.0 / self._cfg.sensor.rate_hz
        mags = np.empty(freqs.size)
        t = self.time_s
        self._apply_drive(drive_amplitude_v, t)
        for i, f in enumerate(freqs):
            self.set_excitation(f)
            t += settle
            self._advance(t)
            first = int(self._ps[plate.HEAD])
            t += SWEEP_AVERAGE_SAMPLES * period
            self._advance(t)
            last = int(self._ps[plate.HEAD])
            idx = np.arange(max(first, last - RING_SAMPLES + 1), last) % RING_SAMPLES
            mags[i] = float(np.mean(np.hypot(self._ring[plate.R_X, idx], self._ring[plate.R_Y, idx])))
        self.set_excitation(f_before)
        self._apply_drive(v_before, t)
        return SweepResult(frequency_hz=freqs, magnitude_nm=mags, drive_amplitude_v=float(drive_amplitude_v))

    def acquire(self, waveform_v, rate_hz: float) -> Acquisition:
        """Drive waveform_v [V] sample by sample at rate_hz and measure after each sample period.

        Sample i holds waveform_v[i] during (t_i − 1/rate, t_i] and reads the position at t_i, as a
        DAQ whose output updates and input samples on one sample clock would. Goes through the
        same write/read path as the loop. The drive stays at the last sample. The reading is the
        sensor's: the newest sensor sample at or before t_i, ``latency_samples`` sensor samples
        back; on a stage with ``latency_s`` L the sensor samples at k/f_s − (L mod 1/f_s) and the
        reading is the newest sample taken at or before t_i − L: the displacement at exactly t_i − L
        when t_i lies on the sensor grid k/f_s (docs/sim.md#a-stage-with-a-mechanical-mode).
        """
        self._require_started("acquire")
        v = np.asarray(waveform_v, dtype=np.float64)
        if v.ndim != 1 or v.size == 0:
            raise DriverConfigError("acquire: waveform_v must be a non-empty 1-D array of volts")
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= self.capabilities.max_tick_rate_hz):
            raise DriverConfigError(f"acquire: rate_hz = {rate_hz} must be in (0, "
                                    f"{self.capabilities.max_tick_rate_hz:g}] Hz")
        lo, hi = self.capabilities.voltage_range_v
        bad = np.flatnonzero(~np.isfinite(v) | (v < lo) | (v > hi))
        if bad.size:
            raise DriverConfigError(f"acquire: waveform_v[{bad[0]}] = {v[bad[0]]} outside [{lo}, {hi}] V")
        dt = 1.0 / rate_hz
        t0 = self.time_s
        t = t0 + dt * np.arange(1, v.size + 1)
        y = np.empty(v.size)
        for i in range(v.size):
            self.write(t[i] - dt, dt, float(v[i]))
            self.read(float(t[i]), dt)
            y[i] = self.position_nm
        return Acquisition(t_s=t, voltage_v=v.copy(), position_nm=y)


def _paper_into(p: np.ndarray, rho: float, sigma: float, n: float, kappa_x: float, kappa_w: float) -> float:
    """Write the A = D = 1 paper form of the normalized set into p (the kernel layout, in place) with
    exactly NormalizedParams.paper()'s arithmetic; returns its z0 = (A/(β+γ))^(1/n)."""
    z0 = 1.0 / (1.0 * rho)
    bpg = 1.0 / z0**n
    k = kappa_x + kappa_w / (1.0 * z0)
    beta, gamma = sigma * bpg, (1.0 - sigma) * bpg
    p[0], p[1], p[2], p[3], p[4], p[5], p[6] = kappa_x / k, k, 1.0, 1.0, beta, gamma, n
    return (1.0 / (beta + gamma)) ** (1.0 / n)


def open_register(path: str) -> np.ndarray:
    """The sim's output register: ``state_file`` mapped as float64 [voltage_v, time_s, position_nm,
    spare]. Written on every drive, it outlives the process like a real amplifier's input: a
    killed loop leaves its last voltage there until something drives the safe output."""
    import mmap
    import os

    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        if os.fstat(fd).st_size < REG_SIZE * 8:
            os.ftruncate(fd, 0)
            os.write(fd, np.full(REG_SIZE, np.nan).tobytes())  # real blocks: no SIGBUS on a full disk
        mm = mmap.mmap(fd, REG_SIZE * 8)
    finally:
        os.close(fd)
    return np.ndarray((REG_SIZE,), dtype=np.float64, buffer=mm)


def read_state(path: str) -> dict:
    """What the sim's output register holds: {voltage_v, time_s, position_nm} (tests, demos)."""
    raw = np.frombuffer(open(path, "rb").read(REG_SIZE * 8), dtype=np.float64)
    return {"voltage_v": float(raw[REG_VOLTAGE_V]), "time_s": float(raw[REG_TIME_S]),
            "position_nm": float(raw[REG_POSITION_NM])}
