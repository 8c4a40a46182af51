"""Plans for piezod's devices."""

from __future__ import annotations

from typing import Any

from bluesky import plan_stubs as bps
from bluesky.utils import MsgGenerator

from piezod.bluesky._devices import Flight


def fly(flyer: Any, flight: Flight | Any, md: dict | None = None) -> MsgGenerator[str]:
    """One fly scan of a PiezodAxis or PiezodStage in a run of its own: prepare the flight (a
    ``Flight`` or a trajectory: a spec, a shipped name, a file), kick it off, wait for its end,
    collect every tick (stream ``<name>-flight``) and the run's figures
    (``<name>-flight-metrics``). Returns the Bluesky run's uid."""
    spec = flight.trajectory if isinstance(flight, Flight) else flight
    uid = yield from bps.open_run({"plan_name": "piezod.bluesky.fly", "flight": _plain(spec), **(md or {})})
    yield from bps.prepare(flyer, flight, wait=True)
    yield from bps.kickoff(flyer, wait=True)
    yield from bps.complete(flyer, wait=True)
    yield from bps.collect(flyer)
    yield from bps.close_run()
    return uid


def _plain(spec: Any) -> Any:
    """The flight as start-document metadata (a spec mapping, or its name / file as text)."""
    if isinstance(spec, dict):
        return spec
    return str(spec) if not hasattr(spec, "spec") else spec.spec()
