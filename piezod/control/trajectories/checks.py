"""The spec-value checks every trajectory and stage-path spec uses: strictly typed (``"50"`` and
``true`` are not numbers), each error a ``TrajectoryError`` naming the field and the constraint.
One family for the 1-D kinds (``spec.from_spec``) and the stage kinds (``stage.stage_from_spec``).
"""

from __future__ import annotations

import math
import numbers
import re
import reprlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from piezod import inputs
from piezod.control.trajectories.base import TrajectoryError

# a displacement field: its name ends in _nm (levels_nm[3], points[2].position_nm, center_nm[0])
_DISPLACEMENT = re.compile(r"_nm(\[\d+\])?$")

_repr = reprlib.Repr()
_repr.maxstring = 30
_repr.maxother = 30
_repr.maxlevel = 3


def brief(v: Any) -> str:
    """repr, short and safe for any nesting depth."""
    return _repr.repr(v)


def message(exc: TrajectoryError) -> str:
    """The message of a TrajectoryError without its "source: field: " prefix."""
    text = str(exc)
    prefix = (f"{exc.source}: " if exc.source else "") + f"{exc.field}: "
    return text[len(prefix):] if text.startswith(prefix) else text


def with_source(exc: TrajectoryError, source: str | None) -> TrajectoryError:
    """exc with source named, unless it names one already (or there is none to name)."""
    if source and exc.source is None:
        return TrajectoryError(exc.field, message(exc), source)
    return exc


def number(name: str, v: Any) -> float:
    """A finite real number as float: int or float (numpy's too), never a bool or a string."""
    if isinstance(v, bool | np.bool_) or not isinstance(v, numbers.Real):
        raise TrajectoryError(name, f"a number is needed, got {brief(v)} ({type(v).__name__})")
    try:
        x = float(v)
    except OverflowError:
        try:
            digits = int(abs(int(math.trunc(v))).bit_length() * math.log10(2)) + 1
        except (ArithmeticError, ValueError, TypeError):
            raise TrajectoryError(name, "must be a finite number") from None
        raise TrajectoryError(name, f"must be finite, got an integer of about {digits} digits") from None
    except (ValueError, TypeError):
        raise TrajectoryError(name, "must be a finite number") from None
    if not math.isfinite(x):
        raise TrajectoryError(name, f"must be finite, got {x!r}")
    if abs(x) > inputs.MAX_DISPLACEMENT_NM and _DISPLACEMENT.search(name):
        # a bound of the input's, before any device's: no stage travels a metre, and the refusal
        # needs neither the profile's reach (a compiled model) nor arithmetic near float's range
        raise TrajectoryError(name, f"|{x:.6g}| nm is above the limit {inputs.MAX_DISPLACEMENT_NM:g} nm "
                                    "of any displacement (1 m)")
    return x


def positive(name: str, v: Any) -> float:
    x = number(name, v)
    if x <= 0:
        raise TrajectoryError(name, f"must be > 0, got {x!r}")
    return x


def nonneg(name: str, v: Any) -> float:
    x = number(name, v)
    if x < 0:
        raise TrajectoryError(name, f"must be ≥ 0, got {x!r}")
    return x


def integer(name: str, v: Any, lo: int, hi: int) -> int:
    if isinstance(v, bool | np.bool_) or not isinstance(v, numbers.Integral):
        raise TrajectoryError(name, f"an integer is needed, got {brief(v)} ({type(v).__name__})")
    n = int(v)
    if not lo <= n <= hi:
        raise TrajectoryError(name, f"must be in [{lo}, {hi}], got {brief(n)}")
    return n


def boolean(name: str, v: Any) -> bool:
    if not isinstance(v, bool | np.bool_):
        raise TrajectoryError(name, f"true or false is needed, got {brief(v)} ({type(v).__name__})")
    return bool(v)


def choice(name: str, v: Any, choices: Sequence[str]) -> str:
    if not isinstance(v, str) or v not in choices:
        raise TrajectoryError(name, f"one of {', '.join(repr(c) for c in choices)}, got {brief(v)}")
    return v


def pair(name: str, v: Any, what: str = "[x, y]") -> tuple[float, float]:
    if not isinstance(v, list | tuple) or len(v) != 2:
        n = f"{len(v)} values" if isinstance(v, list | tuple) else brief(v)
        raise TrajectoryError(name, f"a list of two numbers {what} is needed, got {n}")
    return number(f"{name}[0]", v[0]), number(f"{name}[1]", v[1])


def span(name: str, v: Any) -> tuple[float, float]:
    """[lo, hi] with lo < hi."""
    lo, hi = pair(name, v, "[lo, hi]")
    if not lo < hi:
        raise TrajectoryError(name, f"needs lo < hi, got [{lo:g}, {hi:g}]")
    return lo, hi


def check_fields(kind: str, spec: Mapping, allowed: Sequence[str], what: str = "path") -> None:
    """Every key of spec but "kind" one of allowed."""
    for key in spec:
        if key != "kind" and key not in allowed:
            raise TrajectoryError(key if isinstance(key, str) else brief(key),
                                  f"not a field of a {kind} {what}; fields: {', '.join(allowed)}")


def axis(name: str, v: Any, axes: Sequence[str]) -> str:
    if not isinstance(v, str) or v not in axes:
        raise TrajectoryError(name, f"unknown axis {brief(v)}; the stage's axes: {', '.join(axes)}")
    return v


def axis_list(name: str, v: Any, axes: Sequence[str], n: int | None) -> list[str]:
    if not isinstance(v, list | tuple) or not v or (n is not None and len(v) != n):
        want = f"{n} axis names" if n is not None else "a non-empty list of axis names"
        got = f"{len(v)} names" if isinstance(v, list | tuple) else brief(v)
        raise TrajectoryError(name, f"{want} from the stage's ({', '.join(axes)}) is needed, got {got}")
    if len(v) > len(axes):
        raise TrajectoryError(name, f"{len(v)} names, but the stage has {len(axes)} axes ({', '.join(axes)})")
    out = [axis(f"{name}[{i}]", a, axes) for i, a in enumerate(v)]
    for i, a in enumerate(out):
        if a in out[:i]:
            raise TrajectoryError(f"{name}[{i}]", f"axis {a!r} named twice")
    return out


def default_pair_axes(kind: str, axes: Sequence[str]) -> list[str]:
    if len(axes) < 2:
        raise TrajectoryError("axes", f"a {kind} needs two axes; the stage has {len(axes)} ({', '.join(axes)})")
    return [axes[0], axes[1]]


def agree(derived: float, given: float | None, how: str) -> float:
    """duration_s given next to the parameters it derives from must agree with them (1e-9 relative)."""
    if given is not None and not abs(given - derived) <= 1e-9 * derived:
        raise TrajectoryError("duration_s", f"{given:.9g} s disagrees with {how} = {derived:.9g} s; give one of them")
    return derived


def finite_duration(d: float, how: str) -> float:
    if not (math.isfinite(d) and d > 0):
        raise TrajectoryError("duration_s", f"{how} gives {d!r} s: out of range")
    return d
