"""Cross-coupling between the axes of a stage (docs/sim.md#cross-coupling-between-axes): with
``coupling: {peer: fraction}`` and ``bind_stage``, a fraction of the peer's own displacement enters
this axis's sensor, one read behind or level with it depending on the tick order.

Ticks as the stage loop runs them: read every axis in axis order, then write every axis, on the
same (t, dt). Sensor noise 0 and resolution 0 unless a test says otherwise: checks are exact.
"""

import math
import re

import numpy as np
import pytest
from pydantic import ValidationError

from piezod.config import DaemonConfig
from piezod.driver import Capabilities, Driver, DriverConfigError, LifecycleError
from piezod.testing import NullDriver
from piezod_sim import SimDriver, read_state
from piezod_sim.config import AXIS_NAME_PATTERN, parse_config

FS = 100_000.0  # the sensor rate (the default)
EXACT = {"noise_rms_nm": 0.0, "resolution_nm": 0.0, "rate_hz": FS}


def axis(latency=0, sensor=None, **config) -> SimDriver:
    """A stage axis (one mechanical mode), open and started."""
    d = SimDriver()
    d.open({"stage": {"frequency_hz": 2_000.0, "damping_ratio": 0.3}, "profile": "lab-plate",
            "sensor": {**EXACT, "latency_samples": latency, **(sensor or {})}, **config})
    d.start()
    return d


def bind(axes: dict[str, SimDriver]) -> None:
    for name, d in axes.items():
        d.bind_stage(name, axes)


def tick_all(axes: dict[str, SimDriver], volts: dict[str, np.ndarray], every=1):
    """Lockstep stage ticks at FS / every. Returns per axis the readings, the true (noise-free)
    readings and the own displacements after each read, shape (N,)."""
    n = len(next(iter(volts.values())))
    dt = every / FS
    out = {a: (np.empty(n), np.empty(n), np.empty(n)) for a in axes}
    for i in range(n):
        t = (i + 1) * dt
        for a, d in axes.items():
            assert d.read(t, dt).ok
            y, true, own = out[a]
            y[i], true[i], own[i] = d.position_nm, d.true_position_nm, d.own_position_nm
        for a, d in axes.items():
            assert d.write(t, dt, float(volts[a][i])).ok
    return out


def step(n=300, at=5, v=6.0) -> np.ndarray:
    return np.r_[np.zeros(at), np.full(n - at, v)]


@pytest.mark.parametrize(("latency", "every"), [(0, 1), (2, 1), (2, 4), (3, 2)])
def test_y_reads_the_fraction_of_xs_own_displacement_from_the_same_tick(latency, every):
    """x is read first: the coupled term y's sensor samples over tick k is 0.02 × x's own
    displacement at tick k, and it then goes through y's latency like y's own motion."""
    x, y = axis(latency), axis(latency, coupling={"x": 0.02})
    bind({"x": x, "y": y})
    out = tick_all({"x": x, "y": y}, {"x": step(), "y": np.zeros(300)}, every)
    _, x_true, x_own = out["x"]
    y_read, y_true, y_own = out["y"]
    assert np.all(y_own == 0.0)  # y at 0 V stays at rest: everything it reads is coupled in
    assert np.ptp(x_own) > 50.0  # the step moved x
    # y's output sample at tick k is sensor sample k·every − latency, recorded during tick
    # ⌈(k·every − latency)/every⌉ with the coupled value of that tick (0 before the first read)
    k = np.arange(1, 301)
    src = np.ceil((k * every - latency) / every).astype(int)  # the tick whose read recorded it
    expected = np.where(src >= 1, 0.02 * x_own[np.maximum(src, 1) - 1], 0.0)
    np.testing.assert_array_equal(y_read, expected)
    np.testing.assert_array_equal(y_true, y_read)
    if every == 1:  # on the sensor grid: y reads the fraction of what x reads, tick for tick
        np.testing.assert_allclose(y_read, 0.02 * x_true, rtol=1e-15, atol=0)


def test_x_sees_ys_displacement_from_the_previous_tick():
    """The axis read first couples from the peer's read one tick earlier (a one-tick skew)."""
    x, y = axis(coupling={"y": -0.03}), axis()
    bind({"x": x, "y": y})
    out = tick_all({"x": x, "y": y}, {"x": np.zeros(200), "y": step(200, v=-4.0)})
    x_read, _, x_own = out["x"]
    _, _, y_own = out["y"]
    assert np.all(x_own == 0.0) and np.ptp(y_own) > 30.0
    y_before = np.r_[0.0, y_own[:-1]]  # at the first tick: y's displacement at open (at rest at 0 V: 0)
    np.testing.assert_array_equal(x_read, -0.03 * y_before)


def test_mutual_coupling_is_not_recursive():
    """x ↔ y: each couples from the other's own displacement, without what that one receives."""
    x, y = axis(coupling={"y": 0.1}), axis(coupling={"x": 0.2})
    bind({"x": x, "y": y})
    out = tick_all({"x": x, "y": y}, {"x": step(), "y": np.zeros(300)})
    x_read, _, x_own = out["x"]
    y_read, _, y_own = out["y"]
    assert np.all(y_own == 0.0) and np.ptp(y_read) > 10.0  # y reads 0.2·x, yet does not move itself
    np.testing.assert_array_equal(x_read, x_own)  # so nothing comes back to x
    np.testing.assert_array_equal(y_read, 0.2 * x_own)


def test_without_coupling_y_reads_nothing_of_x():
    x, y = axis(), axis()
    bind({"x": x, "y": y})
    out = tick_all({"x": x, "y": y}, {"x": step(), "y": np.zeros(300)})
    assert np.ptp(out["x"][2]) > 50.0
    assert np.all(out["y"][0] == 0.0)


def test_x_is_unaffected_by_a_y_coupled_to_it():
    alone = axis()
    ref = tick_all({"x": alone}, {"x": step()})["x"]
    x, y = axis(), axis(coupling={"x": 0.02})
    bind({"x": x, "y": y})
    out = tick_all({"x": x, "y": y}, {"x": step(), "y": step(v=-8.0)})
    for a, b in zip(ref, out["x"], strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.ptp(out["y"][2]) > 50.0  # y moved, and x did not notice


def test_the_coupling_adds_to_ys_own_motion_and_goes_through_its_sensor():
    """Both moving, y read with noise and resolution: y reads its own motion plus the coupled term,
    quantized and noisy as one signal. The same y uncoupled (same seed) reads its own motion alone."""
    sensor = {"noise_rms_nm": 0.2, "resolution_nm": 0.01, "seed": 3}
    x, y = axis(2), axis(2, sensor, coupling={"x": 0.05})
    y_alone = axis(2, sensor)
    bind({"x": x, "y": y})
    vy = np.r_[np.zeros(50), np.full(250, 3.0)]
    out = tick_all({"x": x, "y": y}, {"x": step(), "y": vy})
    ref = tick_all({"y": y_alone}, {"y": vy})["y"]
    np.testing.assert_array_equal(out["y"][2], ref[2])  # the own displacement is y's alone
    x_own = out["x"][2]
    coupled = np.r_[0.0, 0.0, 0.05 * x_own[:-2]]  # latency 2 at the sensor rate
    np.testing.assert_allclose(out["y"][1], ref[1] + coupled, rtol=0, atol=1e-12)
    assert np.all(np.abs(out["y"][0] - out["y"][1]) <= 5 * 0.2 + 0.005)  # the noise is on the sum
    q = out["y"][0] / 0.01
    np.testing.assert_allclose(q, np.round(q), rtol=0, atol=1e-6)  # quantized after the coupling is in
    assert np.max(np.abs(out["y"][0] - ref[0])) > 1.0  # the readings differ by the coupled term


def test_a_carrier_plate_takes_the_coupling_too():
    x = axis(safe_voltage_v=2.0)  # at rest at F(2 V) from open: a constant own displacement
    f_x = float(x.own_position_nm)
    assert f_x > 1.0
    cfg = {"fidelity": "carrier", "sensor": {**EXACT, "latency_samples": 1}}
    y, y_alone = SimDriver(), SimDriver()
    y.open({**cfg, "coupling": {"x": 0.1}})
    y_alone.open(cfg)
    y.start()
    y_alone.start()
    bind({"x": x, "y": y})
    a = tick_all({"x": x, "y": y}, {"x": np.full(40, 2.0), "y": np.full(40, 1.0)})["y"][0]
    b = tick_all({"y": y_alone}, {"y": np.full(40, 1.0)})["y"][0]
    np.testing.assert_allclose(a[5:] - b[5:], 0.1 * f_x, rtol=1e-12)


def test_a_config_without_coupling_is_bit_identical_bound_or_not():
    """Default sensor (noise, resolution, latency) on the resonant plate: binding changes nothing."""
    rng = np.random.default_rng(7)
    v = {"x": rng.uniform(-8, 8, 400), "y": rng.uniform(-8, 8, 400)}
    runs = []
    for bound in (False, True):
        axes = {"x": SimDriver(), "y": SimDriver()}
        axes["x"].open({"sensor": {"seed": 1}})
        axes["y"].open({"sensor": {"seed": 2}, "coupling": {}})
        for d in axes.values():
            d.start()
        if bound:
            bind(axes)
        runs.append(tick_all(axes, v, every=10))
    for a in ("x", "y"):
        for r0, r1 in zip(runs[0][a], runs[1][a], strict=True):
            assert r0.tobytes() == r1.tobytes()


def test_bind_stage_refuses_an_unknown_peer_naming_it_and_listing_the_axes():
    x, y = axis(), axis(coupling={"q": 0.01})
    with pytest.raises(DriverConfigError) as exc:
        bind({"x": x, "y": y})
    msg = str(exc.value)
    assert "coupling.q" in msg and "'q'" in msg and "stage axes: x, y" in msg


def test_bind_stage_refuses_a_self_coupling():
    x, y = axis(), axis(coupling={"y": 0.01})
    with pytest.raises(DriverConfigError, match="cannot couple to itself"):
        bind({"x": x, "y": y})
    z = axis(coupling={"alias": 0.01})  # the same driver under another name
    with pytest.raises(DriverConfigError, match="couple to itself"):
        z.bind_stage("z", {"z": z, "alias": z})


def test_bind_stage_refuses_a_peer_that_is_not_the_sim():
    other = NullDriver()
    other.open({})
    y = axis(coupling={"x": 0.01})
    with pytest.raises(DriverConfigError, match="not the sim"):
        y.bind_stage("y", {"x": other, "y": y})


def test_bind_stage_needs_an_open_driver():
    with pytest.raises(LifecycleError):
        SimDriver().bind_stage("x", {})


@pytest.mark.parametrize(("coupling", "needle"), [
    ({"x": 0.6}, "less than or equal to 0.5"),
    ({"x": -0.51}, "greater than or equal to -0.5"),
    ({"x": math.inf}, "finite"),
    ({"x": math.nan}, "finite"),
    ({"X": 0.1}, "pattern"),
    ({"-x": 0.1}, "pattern"),
])
def test_the_config_refuses_a_bad_coupling_naming_the_field(coupling, needle):
    with pytest.raises(DriverConfigError, match="coupling") as exc:
        SimDriver().open({"coupling": coupling})
    assert needle in str(exc.value)


@pytest.mark.parametrize("name", ["x", "y2", "0", "stage_x-1", "a" * 32, "a" * 33, "X", "-x", "_x", "x y", "x.y", ""])
def test_a_coupling_takes_exactly_the_daemons_axis_names(name):
    try:
        DaemonConfig.model_validate({"axis": name})
        daemon_ok = True
    except ValidationError:
        daemon_ok = False
    try:
        parse_config({"coupling": {name: 0.1}})
        sim_ok = True
    except DriverConfigError:
        sim_ok = False
    assert sim_ok == daemon_ok == bool(re.fullmatch(AXIS_NAME_PATTERN, name))


def test_the_default_bind_stage_is_a_no_op():
    class Bare(Driver):
        name = "bare"

        def _open(self, config):
            return Capabilities(voltage_range_v=(-1.0, 1.0), max_tick_rate_hz=1e3)

        _start = _stop = _close = lambda self, *a: None
        _read = _write = lambda self, *a: None

    d = Bare()
    d.open({})
    before = dict(vars(d))
    assert d.bind_stage("x", {"x": d, "y": object()}) is None  # even peers it could not use
    assert vars(d) == before
    assert Bare.bind_stage is Driver.bind_stage


def test_recovery_per_axis_with_a_coupling_in_the_config(tmp_path):
    """Each axis's state_file is its own; safe_output on a coupled axis's config needs no stage."""
    files = {a: str(tmp_path / f"{a}.state") for a in "xy"}
    x = axis(state_file=files["x"])
    y = axis(state_file=files["y"], coupling={"x": 0.02})
    bind({"x": x, "y": y})
    tick_all({"x": x, "y": y}, {"x": np.full(20, 5.0), "y": np.full(20, -3.0)})
    assert read_state(files["x"])["voltage_v"] == 5.0 and read_state(files["y"])["voltage_v"] == -3.0
    cfg = {"stage": {"frequency_hz": 2_000.0, "damping_ratio": 0.3}, "profile": "lab-plate",
           "state_file": files["y"], "coupling": {"x": 0.02}}
    assert SimDriver.safe_output(cfg) == 0.0
    assert read_state(files["y"])["voltage_v"] == 0.0
    assert read_state(files["x"])["voltage_v"] == 5.0  # the other axis's register is untouched
