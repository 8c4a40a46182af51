"""Device profiles: versioned YAML files that hold a Bouc–Wen parameter set and its device facts.

Format (``spec: 1``, every field documented in docs/profiles.md)::

    spec: 1
    name: lab-plate
    description: free text
    source: where the parameters came from (paper table, derivation, identification run)
    units: {voltage: V, position: nm}
    voltage_range_v: [-10.0, 10.0]
    z_init: 0.0                      # optional, the hysteretic state at power-up
    bouc_wen: {alpha: 0.7, k: 18.0, D: 1.0, A: 1.0, beta: 0.12, gamma: 0.08, n: 1.0}
    dynamics: {lag_s: 5.9e-5, delay_s: 2.0e-5}   # optional, default 0 and 0

``spec: 2`` (a stage with a mechanical mode, docs/profiles.md#spec-2-a-mechanical-mode) adds one
optional field, and is written only by a profile that has it, so a static profile stays
``spec: 1`` and every spec-1 file loads unchanged::

    dynamics: {lag_s: 0.0, delay_s: 2.0e-5, mode: {frequency_hz: 2500.0, damping_ratio: 0.03}}

``spec: 3`` (several modes, docs/profiles.md#spec-3-several-modes) lets ``dynamics`` hold a list
instead, each mode with its residue (its share of the static gain; the residues sum to 1), and is
written only by a profile with two modes or more::

    dynamics: {lag_s: 1.0e-5, delay_s: 6.5e-5, modes: [{frequency_hz: 2400.0, damping_ratio: 0.02,
               residue: 0.8}, {frequency_hz: 6100.0, damping_ratio: 0.04, residue: 0.2}]}

Errors name the file, the line and the field (``profiles/x.yaml:12: bouc_wen.D: D = -1.0
violates D > 0``). A file with a newer ``spec`` than this version knows is refused, not guessed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, FiniteFloat, ValidationInfo, create_model, field_validator

from piezod import inputs
from piezod.errors import ParameterError, ProfileError
from piezod.model.dynamic import MAX_DAMPING_RATIO, MAX_MODES, MAX_RESIDUE, StageMode, as_modes
from piezod.model.params import PAPER_FIELDS, BoucWenParams
from piezod.yamlfile import line_of, parse_yaml, read_text

SPEC_VERSION = 3
MODE_SPEC = 2  # the first spec with dynamics.mode
MODES_SPEC = 3  # the first spec with dynamics.modes (several modes, each with its residue)
PROFILES_DIR = Path(__file__).resolve().parents[2] / "profiles"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=False)


class _Units(_Strict):
    voltage: Literal["V"]
    position: Literal["nm"]


# The seven numbers of seed eq. (1), as ``BoucWenParams`` names them; their domain (finite, n ≥ 1,
# D > 0, …) is checked there, once, and reported here with the file, line and field.
if TYPE_CHECKING:  # a model built at run time is no type to mypy: it checks its uses as a _Strict's
    _BoucWen = _Strict
else:
    _BoucWen = create_model("_BoucWen", __base__=_Strict, **{name: (float, ...) for name in PAPER_FIELDS})


class _Mode(_Strict):
    frequency_hz: float = Field(gt=0, le=1e7, allow_inf_nan=False)
    damping_ratio: float = Field(gt=0, le=MAX_DAMPING_RATIO, allow_inf_nan=False)


class _ModeOfMany(_Mode):
    residue: float = Field(ge=-MAX_RESIDUE, le=MAX_RESIDUE, allow_inf_nan=False)

    @field_validator("residue")
    @classmethod
    def _nonzero(cls, v: float) -> float:
        if v == 0:
            raise ValueError("a mode's residue must not be 0 (leave the mode out)")
        return v


class _Dynamics(_Strict):
    lag_s: float = Field(default=0.0, ge=0, le=1.0, allow_inf_nan=False)
    delay_s: float = Field(default=0.0, ge=0, le=1.0, allow_inf_nan=False)
    mode: _Mode | None = None
    modes: list[_ModeOfMany] | None = Field(default=None, min_length=1, max_length=MAX_MODES)

    @field_validator("modes")
    @classmethod
    def _unit_gain(cls, v: list[_ModeOfMany] | None) -> list[_ModeOfMany] | None:
        if v is not None:
            total = sum(m.residue for m in v)
            if abs(total - 1.0) > 1e-6:
                raise ValueError(f"the residues sum to {total:.9g}; they must sum to 1 (unit static gain)")
        return v


class _ProfileFile(_Strict):
    spec: int
    name: str = Field(min_length=1)
    description: str = ""
    source: str = Field(min_length=1)
    units: _Units
    voltage_range_v: tuple[FiniteFloat, FiniteFloat]
    z_init: FiniteFloat = 0.0
    bouc_wen: _BoucWen
    dynamics: _Dynamics = Field(default_factory=_Dynamics)
    provenance: dict[str, Any] | None = None  # identification: data file hash, settings, date, fit

    @field_validator("spec")
    @classmethod
    def _known_spec(cls, v: int) -> int:
        if v > SPEC_VERSION:
            raise ValueError(f"spec {v} is newer than this piezod understands (spec {SPEC_VERSION})")
        if v < 1:
            raise ValueError("spec must be >= 1")
        return v

    @field_validator("dynamics")
    @classmethod
    def _mode_needs_spec_2(cls, v: _Dynamics, info: ValidationInfo) -> _Dynamics:
        spec = info.data.get("spec", SPEC_VERSION)
        if v.mode is not None and spec < MODE_SPEC:
            raise ValueError(f"mode needs spec: {MODE_SPEC} (this file says spec: {spec})")
        if v.modes is not None and spec < MODES_SPEC:
            raise ValueError(f"modes needs spec: {MODES_SPEC} (this file says spec: {spec})")
        if v.mode is not None and v.modes is not None:
            raise ValueError("either mode (one) or modes (a list), not both")
        return v

    @field_validator("voltage_range_v")
    @classmethod
    def _range(cls, v: tuple[float, float]) -> tuple[float, float]:
        lo, hi = v
        if not lo < hi:
            raise ValueError(f"needs min < max, got [{lo}, {hi}]")
        if max(abs(lo), abs(hi)) > inputs.MAX_VOLTAGE_V:  # beyond any amplifier: and the model would overflow
            raise ValueError(f"[{lo:g}, {hi:g}] V: |V| is at most {inputs.MAX_VOLTAGE_V:g} V")
        return v


@dataclass(frozen=True)
class Dynamics:
    """What lies between the hysteresis and the sensor reading, for controllers that compensate it.

    lag_s [s]: first-order lag of the displacement behind the Bouc–Wen output (a resonantly driven
    plate's envelope time constant τ = Q/(π f0)); delay_s [s]: the sensor's latency; modes: the
    stage's mechanical modes (spec 2: one, spec 3: several with residues summing to 1;
    ``piezod.model.dynamic``). All absent by default: the seed's static model. The third
    argument may be one ``StageMode`` (or None) as it was in spec 2.
    """

    lag_s: float = 0.0
    delay_s: float = 0.0
    modes: tuple[StageMode, ...] = ()

    def __post_init__(self) -> None:
        m = self.modes
        object.__setattr__(self, "modes", as_modes(m) if isinstance(m, StageMode) else as_modes(None, m or ()))

    @property
    def mode(self) -> StageMode | None:
        """The one mode of a one-mode stage, None without modes; ValueError for several (use ``modes``)."""
        if len(self.modes) > 1:
            raise ValueError(f"the stage has {len(self.modes)} modes: read dynamics.modes")
        return self.modes[0] if self.modes else None


@dataclass(frozen=True)
class Profile:
    """A loaded, validated device profile. voltage_range_v: (min, max) [V]."""

    name: str
    description: str
    source: str
    params: BoucWenParams
    voltage_range_v: tuple[float, float]
    z_init: float
    path: Path | None = None
    dynamics: Dynamics = Dynamics()
    provenance: dict | None = None


def profile_mapping(profile: Profile) -> dict:
    """The profile as the mapping its YAML file holds (``parse_mapping`` reads it back)."""
    dyn = profile.dynamics
    dynamics: dict[str, Any] = {"lag_s": dyn.lag_s, "delay_s": dyn.delay_s}
    spec = 1
    if len(dyn.modes) == 1:
        dynamics["mode"] = dyn.modes[0].as_dict()
        spec = MODE_SPEC
    elif dyn.modes:
        dynamics["modes"] = [{**m.as_dict(), "residue": m.residue} for m in dyn.modes]
        spec = MODES_SPEC
    return {
        "spec": spec, "name": profile.name, "description": profile.description,
        "source": profile.source,
        "units": {"voltage": "V", "position": "nm"}, "voltage_range_v": list(profile.voltage_range_v),
        "z_init": profile.z_init, "bouc_wen": profile.params.as_dict(),
        "dynamics": dynamics,
        **({"provenance": profile.provenance} if profile.provenance else {}),
    }


def write_profile(path: str | Path, profile: Profile, header: str = "") -> Path:
    """Write ``profile`` as its YAML file (``load_profile`` reads it back), after ``header``
    (comment lines, each starting with ``#``)."""
    path = Path(path)
    path.write_text(header + yaml.safe_dump(profile_mapping(profile), sort_keys=False), encoding="utf-8")
    return path


def parse_mapping(data: dict, path: str = "<mapping>") -> Profile:
    """Validate a profile given as a mapping (e.g. inline in a driver config)."""
    return parse_profile(yaml.safe_dump(data, sort_keys=False), path)


def with_mismatch(profile: Profile, pct: float) -> Profile:
    """The profile with its identifiable parameters moved by pct per cent
    (docs/science.md#the-normalized-identifiable-form):
    κx·(1+p), κw·(1−p), ρ·(1+p), p = pct/100 (σ and n kept: the class does not change).
    A twin built from it differs from a controller using ``profile`` by about pct per cent in
    gain and loop shape."""
    import dataclasses

    from piezod.model.params import NormalizedParams

    p = pct / 100.0
    q = profile.params.normalized()
    moved = NormalizedParams(rho=q.rho * (1 + p), sigma=q.sigma, n=q.n, kappa_x=q.kappa_x * (1 + p),
                             kappa_w=q.kappa_w * (1 - p)).paper()
    return dataclasses.replace(profile, name=f"{profile.name}{pct:+g}%", params=moved,
                               source=f"{profile.source}; moved by {pct:+g} % (with_mismatch)", path=None)


def parse_profile(text: str, path: str = "<string>") -> Profile:
    """Parse and validate profile YAML text; ``path`` names it in errors."""
    raw, lines = parse_yaml(text, path, _ProfileFile, ProfileError)
    try:
        params = BoucWenParams(**raw.bouc_wen.model_dump())
    except ParameterError as exc:
        # "beta + gamma" is a constraint on two fields: point at the first of them
        first = exc.parameter.split()[0]
        raise ProfileError(path, str(exc), field=f"bouc_wen.{exc.parameter}",
                           line=line_of(lines, ("bouc_wen", first))) from None
    return Profile(
        name=raw.name, description=raw.description, source=raw.source, params=params,
        voltage_range_v=(float(raw.voltage_range_v[0]), float(raw.voltage_range_v[1])),
        z_init=raw.z_init, path=None if path == "<string>" else Path(path),
        dynamics=_dynamics(raw.dynamics, path, lines),
        provenance=raw.provenance,
    )


def _dynamics(raw: _Dynamics, path: str, lines) -> Dynamics:
    if raw.modes is not None:
        modes = tuple(StageMode(**m.model_dump()) for m in raw.modes)
    else:
        modes = () if raw.mode is None else (StageMode(**raw.mode.model_dump()),)
    try:
        return Dynamics(lag_s=raw.lag_s, delay_s=raw.delay_s, modes=modes)
    except ParameterError as exc:
        raise ProfileError(path, str(exc), field="dynamics.modes", line=line_of(lines, ("dynamics",))) from None


def resolve_profile_path(name_or_path: str | Path) -> Path:
    """A path as given if it exists, else ``profiles/<name>.yaml`` of this installation."""
    p = Path(name_or_path)
    if p.exists() or p.suffix in (".yaml", ".yml") or len(p.parts) > 1:
        return p
    return PROFILES_DIR / f"{p.name}.yaml"


def load_profile(name_or_path: str | Path) -> Profile:
    """Load a profile by path, or by name from the shipped profiles/ folder."""
    path = resolve_profile_path(name_or_path)
    return parse_profile(read_text(path, ProfileError, inputs.PROFILE), str(path))  # bounded: piezod.inputs
