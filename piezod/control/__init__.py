"""Tracking control: feedback linearization (the seed's law), PI (Ziegler–Nichols) and open loop
behind one interface, and the reference trajectories."""

from __future__ import annotations

from piezod.control.base import Controller
from piezod.control.baselines import OpenLoop, ZieglerNicholsPI
from piezod.control.fl import ControllerConfigError, FeedbackLinearization
from piezod.model.profile import Profile

CONTROLLERS = {"fl": FeedbackLinearization, "pi": ZieglerNicholsPI, "open": OpenLoop}


def make_controller(name: str, profile: Profile, dt_s: float, **options) -> Controller:
    """Build a controller by name (fl, pi, open); options go to its constructor."""
    if name not in CONTROLLERS:
        raise ControllerConfigError(f"controller: unknown {name!r}; known: {', '.join(CONTROLLERS)}")
    cls = CONTROLLERS[name]
    if name != "fl" and options:
        raise ControllerConfigError(f"controller {name!r} takes no options, got {', '.join(options)}")
    return cls(profile, dt_s, **options)


__all__ = ["CONTROLLERS", "Controller", "ControllerConfigError", "FeedbackLinearization", "OpenLoop",
           "ZieglerNicholsPI", "make_controller"]
