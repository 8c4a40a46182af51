"""The daemon's configuration: YAML (``piezod --config FILE``), validated, with embedded defaults.

``piezod`` with no file runs the sim driver with the lab-plate profile at 10 kHz under the FL
controller, Zenoh in peer mode on tcp/127.0.0.1:7447 with multicast scouting off, runs in
./runs. Every field is documented in docs/daemon.md; errors name the file, the line and the field.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from piezod import inputs
from piezod.errors import PiezodError
from piezod.yamlfile import parse_yaml


class ConfigError(PiezodError, ValueError):
    """A daemon configuration that cannot be used; names the file, the line and the field."""

    def __init__(self, path: str, message: str, *, field: str | None = None, line: int | None = None) -> None:
        self.path, self.field, self.line = path, field, line
        where = path if line is None else f"{path}:{line}"
        super().__init__(f"{where}: {message if field is None else f'{field}: {message}'}")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ControllerConfig(_Strict):
    kind: Literal["fl", "pi", "open"] = "fl"
    lambda_per_s: float | None = Field(default=None, gt=0)  # FL: default 0.5 × rate_hz
    allow_lambda_dt_above_1: bool = False


class SafetyConfig(_Strict):
    slew_v_per_s: float = Field(default=20_000.0, gt=0)
    safe_voltage_v: float | None = None  # default: the driver's declared safe voltage
    position_limits_nm: tuple[float, float] | None = None  # default: the profile's reach
    max_error_nm: float | None = Field(default=20.0, gt=0)
    max_error_s: float = Field(default=0.002, ge=0)
    grace_s: float = Field(default=0.01, ge=0)  # after a run/hold/stream starts
    max_bad_readings: int | None = Field(default=5, ge=0)
    stale_ticks: int | None = Field(default=200, ge=0)  # 0 or null: off
    max_jump_nm: float | None = Field(default=100.0, gt=0)
    stream_timeout_s: float = Field(default=0.1, gt=0)
    max_gap_s: float = Field(default=0.1, gt=0, le=10.0)  # a loop with no tick for longer: fault (idle: a warning)

    @field_validator("position_limits_nm")
    @classmethod
    def _ordered(cls, v):
        if v is not None and not (math.isfinite(v[0]) and math.isfinite(v[1]) and v[0] < v[1]):
            raise ValueError(f"needs finite min < max, got {list(v)}")
        return v


class RealtimeConfig(_Strict):
    clock: Literal["realtime", "stepped", "driver"] = "realtime"
    priority: int = Field(default=0, ge=0, le=99)  # 1–99: SCHED_FIFO at that priority
    cpu: int | None = Field(default=None, ge=0)  # pin the loop process to this CPU
    lock_memory: bool = False  # mlockall(MCL_CURRENT | MCL_FUTURE)
    spin_us: float = Field(default=60.0, ge=0, le=10_000)  # sleep until deadline − spin_us, then spin
    stepped_speed: float | None = Field(default=None, gt=0)  # stepped clock: ticks per wall second cap
    compiled_tick: bool = True  # every axis's tick in one compiled call where the controllers allow it


class SupervisionConfig(_Strict):
    loop_dead_s: float = Field(default=1.0, gt=0, le=60.0)  # a loop with no tick this long is killed, output safe
    on_loop_death: Literal["stay", "exit"] = "stay"  # stay up in fault (reset starts a new loop), or exit 1


class ZenohConfig(_Strict):
    config_file: str | None = None  # a Zenoh JSON5 config: routers, other hosts, TLS, ACL, auth

    @field_validator("config_file")
    @classmethod
    def _readable(cls, v):
        if v is not None:  # zenoh reads it whole: a regular file of at most 1 MiB (piezod/inputs.py)
            def refuse(path: str, message: str, **_: Any) -> ValueError:
                return ValueError(f"{path}: {message}")

            inputs.open_regular(v, inputs.ZENOH_CONFIG, refuse).close()
        return v
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: list[str] = Field(default_factory=list)


class RerunConfig(_Strict):
    enabled: bool = True  # one .rrd per run under runs_dir/<axis>/
    live_url: str | None = None  # also stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy
    flush_s: float = Field(default=0.5, gt=0, le=1.0)  # the file is flushed at least this often
    min_free_mb: float = Field(default=256.0, ge=0)  # recording stops (with an event) below this much free disk
    max_total_gb: float | None = Field(default=20.0, gt=0)  # retention: oldest recordings deleted above this
    max_age_days: float | None = Field(default=90.0, gt=0)  # retention: recordings older than this deleted


class DriftConfig(_Strict):
    """Model drift, watched per run (docs/daemon.md#model-drift): a run whose model error exceeds
    ``factor`` times the profile's own fit RMSE raises a ``model_drift`` event."""

    factor: float = Field(default=2.0, gt=1.0, le=1000.0)


NAME_PATTERN = r"^[a-z0-9][a-z0-9_-]{0,31}$"
MAX_AXES = 8


class AxisConfig(_Strict):
    """One axis of a stage (docs/daemon.md#stages): what it does not set, it takes from the top
    level of the daemon's configuration."""

    driver: str | None = None
    driver_config: dict[str, Any] | None = None
    profile: str | None = None
    controller: ControllerConfig | None = None
    safety: SafetyConfig | None = None


class DaemonConfig(_Strict):
    axis: str = Field(default="x", pattern=NAME_PATTERN)  # the daemon's name: its keys, runs and lock
    stage: str | None = Field(default=None, pattern=NAME_PATTERN)  # a stage's name (sets axis)
    axes: dict[str, AxisConfig] | None = None  # a stage of several axes, ticked together (None: one axis)
    driver: str = "sim"
    driver_config: dict[str, Any] = Field(default_factory=dict)
    profile: str = "lab-plate"
    rate_hz: float = Field(default=10_000.0, gt=0, le=100_000)
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    realtime: RealtimeConfig = Field(default_factory=RealtimeConfig)
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    runs_dir: str = "./runs"
    profiles_dir: str | None = None  # the axis's profile store; default <runs_dir>/<axis>/profiles
    rerun: RerunConfig = Field(default_factory=RerunConfig)
    ring_seconds: float = Field(default=10.0, ge=2.0, le=600)  # ≥ 4 run-logger passes: no sample lost to a pass
    watchdog_s: float | None = Field(default=None, gt=0)  # heartbeat period without systemd's
    supervision: SupervisionConfig = Field(default_factory=SupervisionConfig)
    drift: DriftConfig = Field(default_factory=DriftConfig)

    @field_validator("runs_dir", "profiles_dir")
    @classmethod
    def _a_directory(cls, v):
        """A directory, or a path one can be created at: not a file, a device or under a file
        (docs/safety.md#bounded-inputs)."""
        if v is not None:
            why = inputs.directory_problem(v)
            if why is not None:
                raise ValueError(f"{why} (a directory is needed: one that exists or can be created)")
        return v

    @field_validator("axes")
    @classmethod
    def _axes(cls, v):
        if v is None:
            return v
        if not 1 <= len(v) <= MAX_AXES:
            raise ValueError(f"a stage has 1 to {MAX_AXES} axes, got {len(v)}")
        for name in v:
            if not isinstance(name, str) or re.fullmatch(NAME_PATTERN, name) is None:
                raise ValueError(f"axis name {name!r} must match {NAME_PATTERN} (lower case, digits, - and _)")
        return v

    @model_validator(mode="after")
    def _stage_name(self):
        if self.stage is not None:
            if "axis" in self.model_fields_set and self.axis != self.stage:
                raise ValueError(f"stage {self.stage!r} and axis {self.axis!r}: name the daemon once (stage: for "
                                 "a stage, axis: for a single axis)")
            self.axis = self.stage
        return self


def stage_name(cfg: DaemonConfig) -> str:
    """The name the daemon answers to (keys piezod/<name>/…, runs_dir/<name>/, run ids)."""
    return cfg.axis


def axis_names(cfg: DaemonConfig) -> list[str]:
    """The stage's axes in order; a single-axis configuration is a stage of one named ``axis``."""
    return list(cfg.axes) if cfg.axes else [cfg.axis]


def axis_configs(cfg: DaemonConfig) -> list[tuple[str, DaemonConfig]]:
    """(name, the axis's effective configuration) for every axis of the stage, in order: the
    top-level driver, driver_config, profile, controller and safety where the axis sets none."""
    if not cfg.axes:
        return [(cfg.axis, cfg)]
    out = []
    for name, a in cfg.axes.items():
        update = {"axes": None, "stage": None}
        for f in ("driver", "driver_config", "profile", "controller", "safety"):
            v = getattr(a, f)
            if v is not None:
                update[f] = v
        out.append((name, cfg.model_copy(update=update)))
    return out


def profiles_dir(cfg: DaemonConfig) -> Path:
    """The axis's profile store (docs/daemon.md#the-profile-store)."""
    return Path(cfg.profiles_dir) if cfg.profiles_dir else Path(cfg.runs_dir) / cfg.axis / "profiles"


def load_config(path: str | Path | None) -> DaemonConfig:
    """The file's configuration, or the embedded defaults for None."""
    if path is None:
        return DaemonConfig()
    src = str(path)
    text = inputs.read_text(src, inputs.CONFIG, ConfigError)  # a regular file, 1 MiB at most, UTF-8
    cfg, _ = parse_yaml(text, src, DaemonConfig, ConfigError, empty_ok=True)
    return cfg
