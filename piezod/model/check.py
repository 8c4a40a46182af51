"""The profile check behind ``piezocal check``: class, bound, hysteresis ratio, reach, verdict."""

from __future__ import annotations

import math
from dataclasses import dataclass

from piezod.errors import FiniteEscapeError
from piezod.model.loops import MajorLoop, major_loop
from piezod.model.profile import Profile
from piezod.model.stability import StabilityReport, classify


@dataclass(frozen=True)
class ProfileCheck:
    """What ``piezocal check`` says of one profile.

    loop: the major loop over the profile's voltage range, or None when z escapes on it
    (then escape_voltage_v says where).
    """

    profile: Profile
    stability: StabilityReport
    loop: MajorLoop | None
    escape_voltage_v: float | None

    @property
    def ok(self) -> bool:
        """BIBO stable from the profile's z(0) and bounded on the full-range cycle."""
        return self.stability.bibo_stable and self.loop is not None

    @property
    def dynamics(self) -> dict:
        """The profile's linear dynamics: lag_s, delay_s, and its mechanical modes (each f_n [Hz], ζ,
        residue r, and the resonance's peak gain |r|/(2ζ√(1−ζ²)) at f_n√(1−2ζ²) for ζ < 1/√2);
        ``mode``: the one mode of a one-mode stage (None otherwise)."""
        d = self.profile.dynamics
        modes = []
        for m in d.modes:
            z = m.damping_ratio
            under = z < 1 / math.sqrt(2)
            modes.append({**m.as_dict(), "residue": m.residue,
                          "peak_gain": abs(m.residue) / (2 * z * math.sqrt(1 - z * z)) if under else abs(m.residue),
                          "peak_hz": m.frequency_hz * math.sqrt(1 - 2 * z * z) if under else 0.0})
        return {"lag_s": d.lag_s, "delay_s": d.delay_s, "mode": modes[0] if len(modes) == 1 else None,
                "modes": modes}

    @property
    def verdict(self) -> str:
        if self.ok:
            return "BIBO stable"
        parts = [self.stability.reason]
        if self.escape_voltage_v is not None:
            parts.append(f"simulated: z escapes at x = {self.escape_voltage_v:.6g} V on the full-range cycle")
        return "NOT BIBO stable: " + "; ".join(parts).removeprefix("not BIBO stable: ")

    def as_dict(self) -> dict:
        loop = self.loop
        return {
            "path": None if self.profile.path is None else str(self.profile.path),
            "name": self.profile.name,
            "voltage_range_v": list(self.profile.voltage_range_v),
            **self.stability.as_dict(),
            "hysteresis_ratio": None if loop is None else loop.ratio,
            "loop_width_nm": None if loop is None else loop.width_nm,
            "output_range_nm": None if loop is None else loop.range_nm,
            "reach_nm": None if loop is None else list(loop.reach_nm),
            "escape_voltage_v": self.escape_voltage_v,
            "dynamics": self.dynamics,
            "ok": self.ok,
            "verdict": self.verdict,
        }


def check_profile(profile: Profile) -> ProfileCheck:
    """Classify the profile (seed Table 2) and cycle it over its voltage range."""
    stability = classify(profile.params, profile.z_init)
    lo, hi = profile.voltage_range_v
    try:
        loop, escape = major_loop(profile.params, lo, hi), None
    except FiniteEscapeError as exc:
        loop, escape = None, exc.voltage_v
    return ProfileCheck(profile=profile, stability=stability, loop=loop, escape_voltage_v=escape)
