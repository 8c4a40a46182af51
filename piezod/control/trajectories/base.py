"""The reference every kind implements — ``Trajectory``: y_m(t) [nm] and ẏ_m(t) [nm/s] for arrays of
t [s] — its error ``TrajectoryError``, and the bounds every spec is held to.

At a discontinuity (the square's edges) ẏ_m is a Dirac impulse; ``rate_nm_per_s`` returns 0
there. The loop uses the discrete-time rate (y_m(t + dt) − y_m(t))/dt, which is exact for steps.
"""

from __future__ import annotations

import abc
import json
from dataclasses import asdict, dataclass, field
from typing import ClassVar

import numpy as np

from piezod.errors import PiezodError

MAX_DURATION_S = 3600.0
MAX_TABLE_POINTS = 100_000
MAX_SAMPLES = 50_000_000
CHUNK = 1 << 20  # samples evaluated at once: bounds the temporaries of an hour-long run's reference


class TrajectoryError(PiezodError, ValueError):
    """A trajectory spec or table that cannot be run; names the field and the constraint."""

    def __init__(self, field: str, message: str, source: str | None = None) -> None:
        self.field = field
        self.source = source
        prefix = f"{source}: " if source else ""
        super().__init__(f"{prefix}{field}: {message}")


@dataclass(frozen=True)
class Trajectory(abc.ABC):
    """A reference: ``position_nm(t)`` and ``rate_nm_per_s(t)`` for t [s] arrays of any shape."""

    kind: ClassVar[str]
    duration_s: float

    @property
    def period_s(self) -> float | None:
        """The period for periodic kinds, else None."""
        return None

    @abc.abstractmethod
    def position_nm(self, t) -> np.ndarray: ...

    def jumps_s(self) -> np.ndarray:
        """Times [s] in [0, duration] where y_m jumps (ẏ_m is an impulse there); none by default."""
        return np.empty(0)

    def fundamental(self) -> tuple[str, float, str] | None:
        """A periodic kind's (spec field, fundamental frequency [Hz], how the spec gives it); None
        for the others. ``limits.check_content`` holds it against the loop's Nyquist frequency and
        the plate's band."""
        return None

    def segments(self) -> list[tuple[str, float, str]]:
        """(spec field, duration [s], what) of each piece of the shape the loop must resolve: at
        least one tick each (``limits.check_content``)."""
        return []

    @abc.abstractmethod
    def rate_nm_per_s(self, t) -> np.ndarray: ...

    def spec(self) -> dict:
        d = {"kind": self.kind}
        for k, v in asdict(self).items():
            d[k] = v.tolist() if isinstance(v, np.ndarray) else v
        return d

    # which spec field to blame when validation fails
    def _range_field(self, upper: bool) -> str:
        return "high_nm" if upper else "low_nm"

    def _rate_field(self) -> str:
        return "period_s"


def phase(t, period_s):
    """t [s] modulo the period, as float array."""
    return np.mod(np.asarray(t, dtype=np.float64), period_s)


def chunked(fn, t) -> np.ndarray:
    """fn over t [s] (any shape), CHUNK samples at a time."""
    t = np.asarray(t, dtype=np.float64)
    if t.size <= CHUNK:
        return np.asarray(fn(t), dtype=np.float64).reshape(t.shape)
    flat = t.ravel()
    out = np.empty(flat.size)
    for i in range(0, flat.size, CHUNK):
        out[i:i + CHUNK] = fn(flat[i:i + CHUNK])
    return out.reshape(t.shape)


def clip_t(t, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """t as float array clipped to [0, duration]; and where it was inside (rate ≠ 0 only there)."""
    t = np.asarray(t, dtype=np.float64)
    return np.clip(t, 0.0, duration_s), (t >= 0.0) & (t <= duration_s)


@dataclass(frozen=True)
class Chunked(Trajectory):
    """position_nm and rate_nm_per_s evaluated CHUNK samples at a time by _position and _rate (the
    stage kinds, whose runs can be long and whose formulas make many temporaries)."""

    def position_nm(self, t):
        return chunked(self._position, t)

    def rate_nm_per_s(self, t):
        return chunked(self._rate, t)

    def _position(self, t: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _rate(self, t: np.ndarray) -> np.ndarray:
        raise NotImplementedError


@dataclass(frozen=True)
class StagePath:
    """The references of the axes a path names (axis → 1-D Trajectory); the run lasts duration_s,
    the longest of them. ``spec()`` is the normalised spec (all defaults resolved); for raster,
    spiral, lissajous and per-axis parametric specs ``stage_from_spec(path.spec(), axes)`` rebuilds
    an equal path."""

    kind: str
    axes: dict[str, Trajectory]
    duration_s: float
    params: dict = field(default_factory=dict, compare=False, repr=False)

    def spec(self) -> dict:
        if self.params:
            return json.loads(json.dumps(self.params))  # a deep copy, JSON-able by construction
        return {"kind": "axes", "axes": {a: t.spec() for a, t in self.axes.items()}}
