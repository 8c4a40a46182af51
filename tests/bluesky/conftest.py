"""A real bluesky RunEngine against real piezod daemons on the sim (Zenoh on loopback, one port
each): the daemons come from tests/integration's fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("ophyd_async", reason="the bluesky extra: pip install 'piezod[bluesky]'")

from bluesky import RunEngine  # noqa: E402
from integration import conftest as integration  # noqa: E402
from ophyd_async.core import init_devices  # noqa: E402

from piezod.bluesky import PiezodAxis, PiezodStage  # noqa: E402

RunningDaemon = integration.RunningDaemon
daemon_factory = integration.daemon_factory  # the fixture: real daemons on loopback ports of their own

# a loaded test machine stalls the loop now and then: a stall or a burst of missed ticks must not
# fault these runs (loop_stall, tracking_error) — they are about the devices, not the loop's timing
ROOT = Path(__file__).resolve().parents[2]
STEADY = {"safety": {"max_gap_s": 2.0, "max_error_nm": None}, "supervision": {"loop_dead_s": 10.0}}


@pytest.fixture
def RE():
    re = RunEngine({})
    yield re
    re.loop.call_soon_threadsafe(re.loop.stop)


class Docs:
    """Every document a RunEngine emitted, by name, in order."""

    def __init__(self) -> None:
        self.all: list[tuple[str, dict]] = []

    def __call__(self, name: str, doc: dict) -> None:
        self.all.append((name, doc))

    def of(self, name: str) -> list[dict]:
        return [d for n, d in self.all if n == name]

    def events(self, stream: str = "primary") -> list[dict]:
        """The events of a stream, event pages unpacked."""
        descs = {d["uid"] for d in self.of("descriptor") if d["name"] == stream}
        out = [d for d in self.of("event") if d["descriptor"] in descs]
        for page in self.of("event_page"):
            if page["descriptor"] in descs:
                keys = list(page["data"])
                for i in range(len(page["seq_num"])):
                    out.append({"data": {k: page["data"][k][i] for k in keys},
                                "timestamps": {k: page["timestamps"][k][i] for k in keys},
                                "seq_num": page["seq_num"][i]})
        return out


@pytest.fixture
def docs(RE):
    d = Docs()
    RE.subscribe(d)
    return d


@pytest.fixture
def axis_daemon(daemon_factory) -> RunningDaemon:
    return daemon_factory(STEADY)


@pytest.fixture
def axis(RE, axis_daemon):
    made = []

    def make(**kw) -> PiezodAxis:
        with init_devices():
            x = PiezodAxis(axis=axis_daemon.axis, connect=axis_daemon.endpoint, name="x", **kw)
        made.append(x)
        return x

    yield make
    for x in made:
        x.close()


@pytest.fixture
def stage_daemon(daemon_factory, tmp_path) -> RunningDaemon:
    """tools/config/sim-stage-xy.yaml, on a port and in a directory of its own."""
    import uuid

    import yaml

    cfg = yaml.safe_load((ROOT / "tools" / "config" / "sim-stage-xy.yaml").read_text())
    for a in cfg["axes"]:
        cfg["axes"][a]["driver_config"]["state_file"] = str(tmp_path / f"{a}.bin")
    del cfg["stage"], cfg["zenoh"], cfg["runs_dir"]  # the harness names it, gives its port and directory
    return daemon_factory({**cfg, **STEADY, "axis": "xy" + uuid.uuid4().hex[:8]})


@pytest.fixture
def stage(RE, stage_daemon):
    made = []

    def make(**kw) -> PiezodStage:
        with init_devices():
            xy = PiezodStage(stage=stage_daemon.axis, axes=("x", "y"), connect=stage_daemon.endpoint, name="xy", **kw)
        made.append(xy)
        return xy

    yield make
    for xy in made:
        xy.close()
