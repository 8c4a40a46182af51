"""Configuration of the NI-DAQmx driver (``driver: nidaqmx``); see docs/nidaqmx.md for the wiring."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from piezod.driver import config_error

PETS_PER_TIMEOUT = 4  # the loop pets the hardware watchdog every timeout_s / 4 of tick time


class WatchdogConfig(BaseModel):
    """The DAQ's own watchdog timer: when nobody pets it for ``timeout_s`` the device drives the AO
    pin to the safe voltage by itself (a stalled host, a dead process)."""

    model_config = ConfigDict(extra="forbid")

    # auto: arm it where the device can set the AO on expiry, run without it (and say so) elsewhere;
    # true: the device must support it (DriverConfigError otherwise); false: never arm it
    enabled: Literal["auto", True, False] = "auto"
    timeout_s: float = Field(default=0.1, gt=0)  # no pet for this long [s] → the DAQ goes safe


class NidaqmxConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    # the device (for a cDAQ: the chassis, which owns the sample clocks and the watchdog timer)
    device: str = "Dev1"
    # channels on ``device``, or full physical channel names (cDAQ1Mod1/ao0) for a cDAQ's modules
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
    watchdog: WatchdogConfig = Field(default_factory=WatchdogConfig)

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
        wd = self.watchdog
        if wd.enabled is not False and wd.timeout_s * self.rate_hz < 2:
            raise ValueError(f"watchdog.timeout_s = {wd.timeout_s} s is under two ticks at rate_hz = {self.rate_hz}: "
                             f"the loop could not pet it in time")
        return self

    @property
    def ao_physical_channel(self) -> str:
        return self.ao_channel if "/" in self.ao_channel else f"{self.device}/{self.ao_channel}"

    @property
    def ai_physical_channel(self) -> str:
        return self.ai_channel if "/" in self.ai_channel else f"{self.device}/{self.ai_channel}"

    def to_pin_v(self, voltage_v: float) -> float:
        """The AO pin volts [V] for a command voltage_v [V]."""
        return self.ao_scale * voltage_v + self.ao_offset_v


def parse(config: dict) -> NidaqmxConfig:
    try:
        return NidaqmxConfig.model_validate(config)
    except ValidationError as exc:
        raise config_error("nidaqmx", exc) from None
