"""Configuration of the simulated rig (``driver: sim``), validated with pydantic.

Every field has a default, so ``SimDriver().open({})`` is the seed's rig: the twin profile
``sim-twin``, excitation at the 215 kHz base mode, three plate modes, and an MSN-400 emulator with
1 nm accuracy. ``stage: {frequency_hz, damping_ratio}`` swaps the resonant plate for a DC-driven
stage with one mechanical mode, ``stage: {modes: [{frequency_hz, damping_ratio, residue}, …], lag_s,
latency_s}`` for one with 1–4 modes, a first-order lag and a sensor latency of any length
(docs/sim.md#a-stage-with-a-mechanical-mode). ``coupling: {peer: fraction}``
adds a fraction of other axes' displacement to this one's (docs/sim.md#cross-coupling-between-axes).
Errors name the field and the constraint.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from piezod.driver import config_error
from piezod.model.dynamic import MAX_MODES, MAX_RESIDUE, RESIDUE_SUM_TOL

RING_SAMPLES = 512
AXIS_NAME_PATTERN = r"^[a-z0-9][a-z0-9_-]{0,31}$"  # the daemon's axis names (piezod.config.NAME_PATTERN)
MAX_COUPLING = 0.5  # |fraction| of a peer's displacement: a parasitic coupling, not a second drive
MAX_STAGE_LAG_S = 1e-3  # a stage's first-order lag τ [s]: an amplifier's or a plate's envelope, not a second
SAMPLE_SLACK = 1e-6  # of a sensor period: two times that differ by less are one (plate.envelope_advance's slack)

AxisName = Annotated[str, StringConstraints(pattern=AXIS_NAME_PATTERN)]
CouplingFraction = Annotated[float, Field(ge=-MAX_COUPLING, le=MAX_COUPLING, allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ModeConfig(_Strict):
    """One plate mode: resonance frequency [Hz], quality factor, static gain (relative)."""

    frequency_hz: float = Field(gt=0, le=5e6)
    q: float = Field(gt=0.5, le=1e5)
    gain: float = Field(gt=0)


class SensorConfig(_Strict):
    """The MSN-400 emulator. accuracy 1 nm is read as the 3-sigma bound: noise 1/3 nm RMS."""

    noise_rms_nm: float = Field(default=1.0 / 3.0, ge=0)
    resolution_nm: float = Field(default=0.01, ge=0)
    rate_hz: float = Field(default=100_000.0, gt=0, le=10e6)
    latency_samples: int = Field(default=2, ge=0, lt=RING_SAMPLES // 2)
    range_nm: float = Field(default=1000.0, gt=0)
    seed: int = 0


class FaultConfig(_Strict):
    """A fault injected over [start_s, start_s + duration_s) of simulated time.

    dropout: read() gives NaN and ERROR/SENSOR_DROPOUT. stuck: read() repeats the value taken
    when the fault began (OK: only the loop's staleness check can see it). saturation: readings
    clip at ±level_nm, with ERROR/SENSOR_SATURATED while clipped. latency_spike: readings are
    extra_samples older (OK). drift: the plant's gain changes by gain_per_s [1/s] and its
    position by offset_nm_per_s [nm/s] from start_s on (OK).

    parameter_step (a drifting rig, as from a temperature rise): the twin's true Bouc–Wen
    parameters, in the normalized form (ρ [1/V], σ, n, κx [nm/V], κw [nm]), become
    (rho_factor·ρ, sigma_factor·σ, n, kappa_x_factor·κx, kappa_w_factor·κw) at start_s — over
    ramp_s [s] linearly if ramp_s > 0, else as a step — and return over ramp_s (or at once) at
    start_s + duration_s. The normalized hysteresis state w = z/z0 stays continuous across the
    change (docs/sim.md#a-drifting-rig). read() shows nothing else (OK).
    """

    kind: Literal["dropout", "stuck", "saturation", "latency_spike", "drift", "parameter_step"]
    start_s: float = Field(ge=0)
    duration_s: float = Field(default=math.inf, gt=0)
    level_nm: float = Field(default=50.0, gt=0)
    extra_samples: int = Field(default=20, ge=1, lt=RING_SAMPLES // 2)
    gain_per_s: float = 0.0
    offset_nm_per_s: float = 0.0
    rho_factor: float = Field(default=1.0, gt=0, allow_inf_nan=False)
    sigma_factor: float = Field(default=1.0, gt=0, allow_inf_nan=False)
    kappa_x_factor: float = Field(default=1.0, gt=0, allow_inf_nan=False)
    kappa_w_factor: float = Field(default=1.0, gt=0, allow_inf_nan=False)
    ramp_s: float = Field(default=0.0, ge=0, allow_inf_nan=False)

    @property
    def factors(self) -> tuple[float, float, float, float]:
        """(rho, sigma, kappa_x, kappa_w) factors of a parameter_step."""
        return self.rho_factor, self.sigma_factor, self.kappa_x_factor, self.kappa_w_factor

    def fraction(self, t_s: float) -> float:
        """How far a parameter_step has moved at t_s [s]: 0 (the profile) … 1 (the moved set)."""
        start = self.start_s
        if t_s < start:
            return 0.0
        ramp = self.ramp_s
        end = start + self.duration_s
        if t_s < end:
            return 1.0 if ramp == 0.0 or t_s - start >= ramp else (t_s - start) / ramp
        if ramp == 0.0:
            return 0.0
        reached = 1.0 if end - start >= ramp else (end - start) / ramp
        back = reached - (t_s - end) / ramp
        return back if back > 0.0 else 0.0

    def ramping(self, t_s: float) -> bool:
        """Whether a parameter_step's ramp (out or back) is under way at t_s [s]."""
        if self.ramp_s == 0.0:
            return False
        reached = min(self.ramp_s, self.duration_s)
        end = self.start_s + self.duration_s
        return self.start_s <= t_s < self.start_s + reached or end <= t_s < end + reached

    def change_points_s(self) -> tuple[float, ...]:
        """Where a parameter_step's parameters jump or a ramp starts or stops [s] (the plant is split there)."""
        end = self.start_s + self.duration_s
        if self.ramp_s == 0.0:
            return (self.start_s, end)
        reached = min(self.ramp_s, self.duration_s)
        return (self.start_s, self.start_s + reached, end, end + reached)


def _underdamped(zeta: float) -> float:
    """ζ of a stage's mode, checked: 0 < ζ < 1 (underdamped)."""
    if not (math.isfinite(zeta) and 0.0 < zeta < 1.0):
        raise ValueError(f"{zeta!r} must be in (0, 1): the stage's mode is underdamped "
                         "(0 < damping_ratio < 1)")
    return zeta


class StageModeConfig(_Strict):
    """One mechanical mode of a stage: r·ω_n²/(s² + 2ζω_n s + ω_n²), ω_n = 2π f_n.

    frequency_hz is f_n [Hz] (at most sensor.rate_hz / 4, checked by SimConfig); damping_ratio is
    ζ, in (0, 1): the mode is underdamped; residue is r [-], the mode's share of the static gain:
    nonzero, |r| ≤ 10 (piezod.model.dynamic.MAX_RESIDUE), the residues of a stage summing to 1.
    """

    frequency_hz: float = Field(gt=0, allow_inf_nan=False)
    damping_ratio: float
    residue: float = Field(default=1.0, allow_inf_nan=False)

    @field_validator("damping_ratio")
    @classmethod
    def _mode_underdamped(cls, zeta: float) -> float:
        return _underdamped(zeta)

    @field_validator("residue")
    @classmethod
    def _share(cls, r: float) -> float:
        if not (r != 0.0 and abs(r) <= MAX_RESIDUE):
            raise ValueError(f"{r!r} must be nonzero with |residue| <= {MAX_RESIDUE:g} (the mode's share of the "
                             "static gain; the residues sum to 1)")
        return r


class StageConfig(_Strict):
    r"""A DC-driven stage: the hysteresis output F [nm] through the linear part

    .. math::

        G(s) = \frac{e^{-sL}}{1 + s\tau} \sum_i \frac{r_i \omega_i^2}{s^2 + 2\zeta_i\omega_i s + \omega_i^2},
        \qquad \sum_i r_i = 1

    (piezod.model.dynamic's model; docs/sim.md#a-stage-with-a-mechanical-mode). Either one mode,
    ``frequency_hz`` f_n [Hz] and ``damping_ratio`` ζ (residue 1: ÿ + 2ζω_n ẏ + ω_n² y = ω_n² F), or
    ``modes``: 1 to 4 ``{frequency_hz, damping_ratio, residue}`` whose residues sum to 1 (to 1e-6).
    ``lag_s`` τ [s] (0 … 1 ms, default 0: none) is a first-order lag in series before the modes;
    ``latency_s`` L [s] (≥ 0, any real number; default None: ``sensor.latency_samples`` sensor
    samples) is the sensor's latency for the stage, replacing ``sensor.latency_samples``.
    """

    # modes first: the one-mode fields' validators see whether it was given
    modes: list[StageModeConfig] | None = Field(default=None, min_length=1, max_length=MAX_MODES)
    frequency_hz: float | None = Field(default=None, gt=0, validate_default=True)
    damping_ratio: float | None = Field(default=None, validate_default=True)
    lag_s: float = Field(default=0.0, ge=0, le=MAX_STAGE_LAG_S, allow_inf_nan=False)
    latency_s: float | None = Field(default=None, ge=0, allow_inf_nan=False)

    @field_validator("modes")
    @classmethod
    def _unit_static_gain(cls, modes: list[StageModeConfig] | None) -> list[StageModeConfig] | None:
        if modes is not None:
            total = math.fsum(m.residue for m in modes)
            if not abs(total - 1.0) <= RESIDUE_SUM_TOL:
                raise ValueError(f"the residues (modes[].residue) must sum to 1 (unit static gain, to "
                                 f"{RESIDUE_SUM_TOL:g}); they sum to {total:.9g}")
        return modes

    @field_validator("frequency_hz", "damping_ratio")
    @classmethod
    def _one_mode(cls, v: float | None, info: ValidationInfo) -> float | None:
        if v is None:
            if "modes" in info.data and info.data["modes"] is None:
                raise PydanticCustomError("missing", "Field required (or give modes)")
            return None
        return _underdamped(v) if info.field_name == "damping_ratio" else v

    @model_validator(mode="after")
    def _one_form(self) -> StageConfig:
        if self.modes is not None and (self.frequency_hz is not None or self.damping_ratio is not None):
            raise ValueError("modes: give either modes or frequency_hz and damping_ratio (one mode), not both")
        return self

    def stage_modes(self) -> list[StageModeConfig]:
        """The modes: ``modes``, or the one mode of frequency_hz and damping_ratio with residue 1."""
        if self.modes is not None:
            return list(self.modes)
        return [StageModeConfig.model_construct(frequency_hz=self.frequency_hz, damping_ratio=self.damping_ratio,
                                                residue=1.0)]

    def plate_modes(self) -> list[ModeConfig]:
        """The modes as plate modes: Q = 1/(2ζ), gain = the residue (no range checks: modes the kernels
        take as is, evaluated at excitation frequency 0)."""
        return [ModeConfig.model_construct(frequency_hz=m.frequency_hz, q=0.5 / m.damping_ratio, gain=m.residue)
                for m in self.stage_modes()]


def split_latency(latency_s: float, rate_hz: float) -> tuple[int, float]:
    """L = m/f_s + r, 0 ≤ r < 1/f_s: (m whole sensor samples, r [s]). A remainder within 1e-6 of a
    sensor period of the next whole sample (the sensor's slack for times equal on paper) is that
    sample: (m + 1, 0)."""
    h = 1.0 / rate_hz
    m_f, r = divmod(latency_s, h)
    m = int(m_f)
    if r >= h * (1.0 - SAMPLE_SLACK):
        m, r = m + 1, 0.0
    return m, r


DEFAULT_MODES = (
    ModeConfig(frequency_hz=215_000.0, q=40.0, gain=1.0),
    ModeConfig(frequency_hz=88_000.0, q=30.0, gain=0.15),
    ModeConfig(frequency_hz=372_000.0, q=60.0, gain=0.3),
)


class SimConfig(_Strict):
    """The rig. modes[0] is the base mode: the profile's gain holds there (the seed calibrated
    its identification at that excitation).

    ``stage`` (default None: the resonant plate): a DC-driven stage instead, its linear part (1 to 4
    mechanical modes of unit static gain in all, after an optional first-order lag; StageConfig)
    driven directly by the hysteresis output F [nm], held between writes; the sensor reads its
    displacement, ``stage.latency_s`` late when given (else ``sensor.latency_samples`` samples). No
    carrier: excitation_hz is None, no sweep, and ``modes``, ``excitation_hz`` and ``fidelity`` must
    keep their defaults (envelope). Every mode's frequency is at most sensor.rate_hz / 4.

    ``coupling`` (default empty): ``{peer_axis: fraction}``, the parasitic cross-coupling of a
    multi-axis stage: fraction × the peer's own noise-free displacement [nm] appears in this axis's
    displacement, through this axis's sensor. Resolved against the stage's axes by
    ``SimDriver.bind_stage``; a driver never bound (one axis alone, ``safe_output``) ignores it.
    Fractions finite, |fraction| ≤ 0.5; names are axis names (docs/sim.md#cross-coupling-between-axes).
    """

    profile: str | dict = "sim-twin"  # a name, a path, or an inline profile mapping
    excitation_hz: float = Field(default=215_000.0, gt=0, le=5e6)
    fidelity: Literal["envelope", "carrier"] = "envelope"
    carrier_samples_per_cycle: int = Field(default=16, ge=8, le=256)
    modes: list[ModeConfig] = Field(default_factory=lambda: list(DEFAULT_MODES), min_length=1)
    sensor: SensorConfig = Field(default_factory=SensorConfig)
    faults: list[FaultConfig] = Field(default_factory=list)
    safe_voltage_v: float = 0.0
    max_tick_rate_hz: float | None = Field(default=None, gt=0)
    state_file: str | None = None  # the output register, mapped: see driver.open_register (tests, demos)
    stage: StageConfig | None = None  # a DC-driven stage (1–4 modes, a lag, a latency) instead of the plate
    coupling: dict[AxisName, CouplingFraction] = Field(default_factory=dict)  # {peer axis: fraction}: cross-coupling

    @model_validator(mode="after")
    def _stage_alone(self) -> SimConfig:
        if self.stage is None:
            return self
        if self.modes != list(DEFAULT_MODES):
            raise ValueError("modes: must be left at the default with stage (the stage has its own modes: "
                             "stage.modes)")
        if self.excitation_hz != SimConfig.model_fields["excitation_hz"].default:
            raise ValueError("excitation_hz: must be left at the default with stage (a stage has no carrier)")
        if self.fidelity != "envelope":
            raise ValueError("fidelity: must be envelope with stage (a stage has no carrier)")
        top = self.sensor.rate_hz / 4
        if self.stage.modes is None:  # one mode: frequency_hz is given (StageConfig._one_mode)
            if self.stage.frequency_hz is not None and self.stage.frequency_hz > top:
                raise ValueError(f"stage.frequency_hz = {self.stage.frequency_hz:g} must be <= sensor.rate_hz / 4 "
                                 f"= {top:g}")
        else:
            for i, m in enumerate(self.stage.modes):
                if m.frequency_hz > top:
                    raise ValueError(f"stage.modes.{i}.frequency_hz = {m.frequency_hz:g} must be <= sensor.rate_hz "
                                     f"/ 4 = {top:g}")
        if self.stage.latency_s is not None and self.sensor_latency()[0] >= RING_SAMPLES // 2:
            raise ValueError(f"stage.latency_s = {self.stage.latency_s:g} must be < {RING_SAMPLES // 2} sensor "
                             f"samples = {RING_SAMPLES // 2 / self.sensor.rate_hz:g} s at sensor.rate_hz = "
                             f"{self.sensor.rate_hz:g}")
        return self

    @model_validator(mode="after")
    def _faults_fit_ring(self) -> SimConfig:
        whole = self.sensor_latency()[0]
        what = "stage.latency_s" if self.stage is not None and self.stage.latency_s is not None else \
            "sensor.latency_samples"
        for i, f in enumerate(self.faults):
            if f.kind == "latency_spike" and whole + f.extra_samples >= RING_SAMPLES:
                raise ValueError(f"faults[{i}].extra_samples + {what} (in sensor samples) must be < {RING_SAMPLES}")
        return self

    def sensor_latency(self) -> tuple[int, float]:
        """The sensor's latency as (m whole sensor samples, r [s], 0 ≤ r < 1/sensor.rate_hz): a
        stage's ``latency_s`` split by ``split_latency``, else (sensor.latency_samples, 0)."""
        if self.stage is not None and self.stage.latency_s is not None:
            return split_latency(self.stage.latency_s, self.sensor.rate_hz)
        return self.sensor.latency_samples, 0.0


def parse_config(config: dict) -> SimConfig:
    """Validate a raw mapping; errors name the field (``sensor.rate_hz: ...``)."""
    try:
        return SimConfig.model_validate(config)
    except ValidationError as exc:
        raise config_error("sim", exc) from None
