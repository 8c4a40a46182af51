"""Configuration of the NI-DAQmx driver (``driver: nidaqmx``); see docs/nidaqmx.md for the wiring."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from piezod.driver import DriverConfigError


class NidaqmxConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    device: str = "Dev1"
    ao_channel: str = "ao0"  # → the amplitude (modulation) input of the piezo amplifier / generator
    ai_channel: str = "ai0"  # ← the vibrometer controller's displacement output
    ai_terminal: Literal["diff", "rse", "nrse", "default"] = "diff"
    # the command x [V] of eq. 1 reaches the AO pin as ao_v = ao_scale · x + ao_offset_v
    ao_scale: float = Field(default=1.0, gt=0)
    ao_offset_v: float = 0.0
    ao_limits_v: tuple[float, float] = (-10.0, 10.0)  # set in the task: the hardware refuses beyond
    ai_limits_v: tuple[float, float] = (-10.0, 10.0)
    nm_per_v: float = Field(default=100.0, gt=0)  # the vibrometer output's scale (MSN-400 decoder range)
    ai_offset_nm: float = 0.0
    voltage_range_v: tuple[float, float] = (-10.0, 10.0)  # the command range the loop may use
    safe_voltage_v: float = 0.0
    rate_hz: float = Field(default=10_000.0, gt=0, le=1e6)
    timing: Literal["hw_single_point", "on_demand"] = "hw_single_point"
    timeout_s: float = Field(default=1.0, gt=0)
    sensor_delay_s: float = Field(default=0.0, ge=0)

    @model_validator(mode="after")
    def _ranges(self) -> NidaqmxConfig:
        for name in ("ao_limits_v", "ai_limits_v", "voltage_range_v"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"{name}: needs min < max, got [{lo}, {hi}]")
        lo, hi = self.voltage_range_v
        ao = sorted((self.ao_scale * lo + self.ao_offset_v, self.ao_scale * hi + self.ao_offset_v))
        if ao[0] < self.ao_limits_v[0] - 1e-12 or ao[1] > self.ao_limits_v[1] + 1e-12:
            raise ValueError(f"voltage_range_v {list(self.voltage_range_v)} maps to {ao} V at the AO pin, outside "
                             f"ao_limits_v {list(self.ao_limits_v)}")
        if not lo <= self.safe_voltage_v <= hi:
            raise ValueError(f"safe_voltage_v = {self.safe_voltage_v} outside voltage_range_v")
        return self


def parse(config: dict) -> NidaqmxConfig:
    try:
        return NidaqmxConfig.model_validate(config)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err["loc"]) or "config"
        raise DriverConfigError(f"nidaqmx driver config: {loc}: {err['msg']}") from None
