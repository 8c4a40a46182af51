"""piezod in Bluesky: ophyd-async devices for a piezod axis and stage (``pip install 'piezod[bluesky]'``;
docs/bluesky.md is the tutorial).

    from bluesky import RunEngine, plans as bp
    from ophyd_async.core import init_devices
    from piezod.bluesky import PiezodAxis

    RE = RunEngine()
    with init_devices():
        x = PiezodAxis(axis="x", connect="tcp/127.0.0.1:7447", name="x")
    RE(bp.scan([x], x, 0, 50, 6))
"""

from piezod.bluesky._devices import DEFAULT_CONNECT, Flight, PiezodAxis, PiezodStage
from piezod.bluesky._link import PiezodDeviceError
from piezod.bluesky.plans import fly

__all__ = ["DEFAULT_CONNECT", "Flight", "PiezodAxis", "PiezodDeviceError", "PiezodStage", "fly"]
