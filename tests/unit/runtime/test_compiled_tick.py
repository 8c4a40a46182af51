"""The compiled tick (piezod/runtime/compiled.py) against the Python loop cores it replaces
(piezod/runtime/loop.py), bit for bit.

Two engines are built from the same configuration over identical drivers — one with
``compiled=False`` (a ``LoopCore`` per axis, the reference), one with the compiled stage — and
driven through the same script, tick by tick: runs (position and voltage playback), holds,
streams, stops, an emergency stop and its reset, the sim's faults injected and cleared (each
forcing the compiled stage from its fused path onto the split one and back), a scripted Python
driver's dropouts, saturation, device faults and refused writes, and the safety checks tripping
(tracking error, stale, jump, out of range, no valid reading). Every ring column but the tick's
compute time, every event, every status field, and every driver's output must agree exactly:
``np.array_equal``, NaN for NaN — not within a tolerance.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import yaml

from piezod.config import DaemonConfig, axis_configs
from piezod.control.base import LAW_FL_MODE
from piezod.driver import OK, Reason, create_driver, error, fault
from piezod.model.dynamic import StageMode
from piezod.model.profile import Dynamics, load_profile, profile_mapping
from piezod.runtime.clock import SteppedClock
from piezod.runtime.compiled import CompiledCore
from piezod.runtime.engine import Engine, build_controller
from piezod.runtime.link import CommandRecord, Link
from piezod.runtime.loop import LoopCore
from piezod.runtime.ring import COLUMNS
from piezod.runtime.states import Command
from piezod.testing import ScriptedDriver

RATE = 10_000.0
DT = 1.0 / RATE
COMPUTE = COLUMNS.index("compute_us")
N_TICKS = 5_000


class Rig:
    """An engine over fresh drivers, stepped; ``compiled`` chooses the tick."""

    def __init__(self, data: dict, compiled: bool | None, scripted: bool = False) -> None:
        cfg = DaemonConfig.model_validate({"rate_hz": RATE, "realtime": {"clock": "stepped"}, **data})
        named = axis_configs(cfg)
        self.link = Link(1 << 14, in_process=True, ref_samples=20_000, n_axes=len(named))
        self.drivers, ctls, profiles = [], [], []
        for i, (_, acfg) in enumerate(named):
            if scripted:
                drv = ScriptedDriver(readings=scripted_plant(self, i))
                drv.open({})
            else:
                drv = create_driver("sim")
                drv.open({"sensor": {"seed": 11 + i}, **acfg.driver_config})
            drv.start()
            profile = load_profile(acfg.profile)
            self.drivers.append(drv)
            profiles.append(profile)
            ctls.append(build_controller(acfg, profile, DT))
        self.engine = Engine(cfg, self.link.loop_side(), self.drivers, ctls, profiles, SteppedClock(DT),
                             notes=lambda text: None, compiled=compiled)
        self.engine.t0_unix = 1.8e9  # the wall clock's t = 0, the same for both engines (events carry it)
        self.d = self.link.daemon
        self.events: list = []
        self.status: list = []
        self.runs = 0

    def tick(self) -> None:
        self.engine.tick_once()
        self.events.extend(e.tolist() for e in self.d.new_events())
        st = self.d.status()
        self.status.append(flat([getattr(st, f) for f in st.__dataclass_fields__ if f != "heartbeat"]))

    def run(self, refs: list[np.ndarray], playback: bool = False) -> None:
        self.runs += 1
        half = 0
        for a, r in enumerate(refs):
            half = self.d.write_reference(r, a)
        self.d.post(CommandRecord(Command.RUN, self.runs, half, refs[0].size, playback=playback))

    def command(self, kind: Command) -> None:
        self.d.post(CommandRecord(kind))

    def ring(self) -> np.ndarray:
        out = self.engine.link.ring.ticks.copy()
        out[:, :, COMPUTE] = 0.0
        return out

    def close(self) -> None:
        self.engine.close()
        self.link.close()


def flat(x) -> list[float]:
    """Every number in a status (its per-axis fields nested), in order, as floats."""
    if isinstance(x, list | tuple):
        return [v for item in x for v in flat(item)]
    if hasattr(x, "__dataclass_fields__"):
        return flat([getattr(x, f) for f in x.__dataclass_fields__])
    return [float(x)]


def scripted_plant(rig: Rig, i: int):
    """A plant of the test's own for the scripted driver: the reading follows the voltage (15 nm/V)
    with a one-tick lag, plus a deterministic ripple."""
    def reading(k: int, t: float, voltage_v: float) -> float:
        return 15.0 * voltage_v + 0.01 * math.sin(0.37 * k + i)
    return reading


def sine(n: int, amp: float, off: float, f_hz: float) -> np.ndarray:
    return off + amp * np.sin(2 * np.pi * f_hz * np.arange(n) * DT)


def drive(rigs: list[Rig], script: dict[int, callable]) -> None:
    for k in range(N_TICKS):
        for rig in rigs:
            if k in script:
                script[k](rig)
            rig.tick()


def assert_same(py: Rig, cc: Rig) -> None:
    assert all(isinstance(c, LoopCore) for c in py.engine.cores)
    assert all(isinstance(c, CompiledCore) for c in cc.engine.cores)
    a, b = py.ring(), cc.ring()
    assert np.array_equal(a, b, equal_nan=True), first_difference(a, b)
    assert py.events == cc.events
    assert np.array_equal(np.array(py.status, dtype=float), np.array(cc.status, dtype=float), equal_nan=True)
    for dp, dc in zip(py.drivers, cc.drivers, strict=True):
        assert (dp.voltage_v, dp.position_nm) == (dc.voltage_v, dc.position_nm) or \
            np.array_equal([dp.voltage_v, dp.position_nm], [dc.voltage_v, dc.position_nm], equal_nan=True)


def first_difference(a: np.ndarray, b: np.ndarray) -> str:
    bad = np.argwhere(~((a == b) | (np.isnan(a) & np.isnan(b))))
    r, ax, col = bad[0]
    return (f"{len(bad)} values differ; first: ring row {r}, axis {ax}, {COLUMNS[col]}: {a[r, ax, col]!r} "
            f"vs {b[r, ax, col]!r}")


def inject(kind: str, axis: int = 0, duration_s: float = 0.01, **fields):
    """The sim's fault ``kind`` on ``axis`` from the tick about to run, for duration_s [s]."""
    def act(rig: Rig) -> None:
        rig.drivers[axis].inject({"kind": kind, "start_s": rig.engine.t, "duration_s": duration_s, **fields})
    return act


def both(data: dict, scripted: bool = False) -> tuple[Rig, Rig]:
    return Rig(data, compiled=False, scripted=scripted), Rig(data, compiled=True, scripted=scripted)


@pytest.mark.parametrize("controller", ["fl", "pi", "open"])
def test_one_axis_through_runs_holds_streams_faults_and_an_estop(controller):
    py, cc = both({"controller": {"kind": controller}, "safety": {"max_error_nm": 400.0, "max_bad_readings": 30}})
    ref = sine(900, 30.0, 20.0, 40.0)
    volts = np.linspace(0.0, 3.0, 300)

    def clear(rig):
        rig.drivers[0].clear_faults()

    def stream_to(v):
        return lambda rig: rig.d.put_setpoint(v)

    script = {
        5: lambda r: r.run([ref]),
        300: inject("dropout", duration_s=0.002),  # 20 ticks without a reading: the split path, no trip
        500: inject("latency_spike", duration_s=0.01, extra_samples=3),
        1000: lambda r: r.command(Command.HOLD),
        1100: lambda r: r.command(Command.STOP),
        1300: lambda r: r.run([volts], playback=True),
        1700: lambda r: r.command(Command.STREAM),
        1710: stream_to(25.0), 1750: stream_to(-10.0), 1800: stream_to(5.0),
        1900: lambda r: r.command(Command.STOP),
        2100: lambda r: r.run([ref]),
        2300: inject("saturation", duration_s=0.001, level_nm=1.0),  # SENSOR_SATURATED: a trip
        2600: lambda r: r.command(Command.RESET),
        2700: clear,
        2800: lambda r: r.run([ref]),
        3000: lambda r: r.command(Command.ESTOP),
        3200: lambda r: r.command(Command.RESET),
        3300: lambda r: r.run([ref]),
        3500: inject("stuck", duration_s=0.02),  # the same reading, ticks on end: stale (off) — held
        3800: inject("dropout", duration_s=0.01),  # 100 ticks: more than max_bad_readings, a trip
        4200: lambda r: r.command(Command.RESET),
        4300: clear,
        4400: lambda r: r.run([sine(400, 30.0, 20.0, 80.0)]),
    }
    fused_after_reset = []
    script[4500] = lambda r: fused_after_reset.append(r.engine.stage.ticks_by_path if r.engine.stage else None)
    try:
        drive([py, cc], script)
        assert_same(py, cc)
        # both ways through the compiled tick ran: fused, and split while a fault was injected; and
        # fused again after a reset (recover() must leave the twin started)
        (fused_4500, split_4500), = [f for f in fused_after_reset if f is not None]
        fused, split = cc.engine.stage.ticks_by_path
        assert split > 100 and fused - fused_4500 == N_TICKS - 4500 and split == split_4500
        kinds = {e[2] for e in py.events}
        assert len(py.events) > 20 and len(kinds) >= 4  # the script went through runs, faults and resets
        assert any(s[1] != 0 for s in py.status)  # some tick was in fault
    finally:
        py.close()
        cc.close()


def test_fl_with_a_mechanical_mode(tmp_path):
    """FL's mode kernel (fl_mode_step) on a sim stage with a 2.5 kHz mode and the profile that knows it."""
    prof = dataclasses.replace(load_profile("lab-plate"), dynamics=Dynamics(0.0, 2e-5, StageMode(2500.0, 0.03)))
    path = tmp_path / "mode.yaml"
    path.write_text(yaml.safe_dump(profile_mapping(prof)))
    data = {"profile": str(path), "safety": {"max_error_nm": 400.0},
            "driver_config": {"profile": profile_mapping(prof), "sensor": {"latency_samples": 2},
                              "stage": {"frequency_hz": 2500.0, "damping_ratio": 0.03}}}
    py, cc = both(data)
    assert cc.engine.controllers[0].law_kind == LAW_FL_MODE
    script = {
        5: lambda r: r.run([sine(1500, 40.0, 0.0, 200.0)]),
        700: inject("dropout", duration_s=0.001),
        1600: lambda r: r.command(Command.HOLD),
        1700: lambda r: r.command(Command.STOP),
        1900: lambda r: r.run([sine(800, 20.0, 0.0, 400.0)]),
        2300: lambda r: r.command(Command.ESTOP),
        2400: lambda r: r.command(Command.RESET),
        2500: lambda r: r.drivers[0].clear_faults(),
        2600: lambda r: r.run([sine(1500, 40.0, 0.0, 200.0)]),
    }
    try:
        drive([py, cc], script)
        assert_same(py, cc)
    finally:
        py.close()
        cc.close()


def test_a_three_axis_stage_with_a_fault_on_one_axis():
    axes = {a: {"driver": "sim"} for a in ("x", "y", "z")}
    py, cc = both({"stage": "xyz", "axes": axes, "safety": {"max_error_nm": 400.0, "max_bad_readings": 5}})
    refs = [sine(1500, 30.0, 10.0 * a, 30.0 + 10 * a) for a in range(3)]
    script = {
        5: lambda r: r.run(refs),
        800: inject("dropout", axis=1, duration_s=0.003),  # y: 30 ticks without a reading, a trip
        1200: lambda r: r.command(Command.RESET),
        1300: lambda r: [d.clear_faults() for d in r.drivers],
        1400: lambda r: r.run(refs),
        2000: lambda r: r.command(Command.STREAM),
        2010: lambda r: r.d.put_setpoint([5.0, None, -5.0]),
        2300: lambda r: r.command(Command.STOP),
        2600: lambda r: r.run(refs),
    }
    try:
        drive([py, cc], script)
        assert_same(py, cc)
        assert any(e[7] != 0 and e[10] == 2 for e in py.events)  # a fault on y (axis index + 1), in the events
    finally:
        py.close()
        cc.close()


def test_a_python_driver_through_the_split_path():
    """The scripted driver (no compiled twin): dropouts, saturation, a device fault, every check."""
    data = {"controller": {"kind": "pi"}, "profile": "lab-plate",
            "safety": {"max_error_nm": 50.0, "max_error_s": 0.002, "max_bad_readings": 3, "stale_ticks": 40,
                       "max_jump_nm": 80.0, "position_limits_nm": (-200.0, 200.0)}}
    py, cc = both(data, scripted=True)
    ref = sine(600, 20.0, 10.0, 30.0)

    def results(script):
        def act(rig):
            rig.drivers[0].results = script
        return act

    def readings(script):
        def act(rig):
            rig.drivers[0].readings = script
        return act

    plant = scripted_plant(py, 0)
    script = {
        5: lambda r: r.run([ref]),
        100: results([error(Reason.SENSOR_DROPOUT)] * 2),  # two bad reads: held
        200: results([error(Reason.SENSOR_SATURATED)]),  # a trip
        300: lambda r: r.command(Command.RESET),
        320: results(None),
        400: lambda r: r.run([ref]),
        500: readings([math.nan] * 5),  # five NaN: more than max_bad_readings
        520: readings(plant),
        600: lambda r: r.command(Command.RESET),
        700: lambda r: r.run([ref]),
        800: readings([3.0]),  # the same value ticks on end: stale
        900: readings(plant),
        950: lambda r: r.command(Command.RESET),
        1000: lambda r: r.run([ref]),
        1100: readings([500.0]),  # out of range, and a jump
        1101: readings(plant),
        1200: lambda r: r.command(Command.RESET),
        1300: lambda r: r.run([ref + 300.0]),  # far from the plant's reach: a tracking error
        1700: lambda r: r.command(Command.RESET),
        1800: results(lambda j, t: fault(Reason.DEVICE_FAULT) if j == 3 else OK),  # a device fault
        1900: lambda r: r.command(Command.RESET),
        2000: lambda r: r.run([ref]),
    }
    try:
        drive([py, cc], script)
        assert_same(py, cc)
        faults = {s[1] for s in py.status}
        assert len(faults) >= 6  # none, and at least five of the checks tripped
    finally:
        py.close()
        cc.close()


def test_the_compiled_tick_is_the_default_where_every_law_is_compiled():
    rig = Rig({}, compiled=None)
    try:
        assert rig.engine.stage is not None and rig.engine.stage._twin  # the sim: the fused path
    finally:
        rig.close()
    off = Rig({"realtime": {"clock": "stepped", "compiled_tick": False}}, compiled=None)
    try:
        assert off.engine.stage is None
    finally:
        off.close()


def test_a_sim_subclass_with_its_own_read_is_not_fused_and_a_foreign_reference_is_refused():
    """The fused path would skip an overridden read or write (a test's logging rig): such a driver
    offers no twin arrays, and the stage runs the split path, calling its read. A compiled core
    follows references in the link's arena only: any other array is refused, not copied."""
    from piezod_sim import SimDriver

    class Logging(SimDriver):
        def _read(self, t, dt):
            self.reads = getattr(self, "reads", 0) + 1
            return super()._read(t, dt)

    d = Logging()
    d.open({})
    assert d.twin_arrays() is None
    rig = Rig({}, compiled=True)
    try:
        assert rig.engine.stage is not None and rig.engine.stage._twin
        with pytest.raises(ValueError, match="arena"):
            rig.engine.cores[0].track(np.zeros(10))
    finally:
        rig.close()
        d.close()
