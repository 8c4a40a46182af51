"""The stage configuration (docs/daemon.md#stages): axes take what they do not set from the top
level; names, counts and the stage/axis name are checked with the file, line and field."""

from __future__ import annotations

import pytest

from piezod.config import ConfigError, DaemonConfig, axis_configs, axis_names, load_config


def test_a_single_axis_config_is_a_stage_of_one():
    cfg = DaemonConfig()
    assert axis_names(cfg) == ["x"] and axis_configs(cfg) == [("x", cfg)]


def test_axes_take_what_they_do_not_set_from_the_top_level():
    cfg = DaemonConfig.model_validate({
        "stage": "xy", "profile": "lab-plate", "driver_config": {"sensor": {"seed": 9}},
        "safety": {"max_error_nm": 5.0},
        "axes": {"x": {}, "y": {"profile": "paper-table1", "driver_config": {"coupling": {"x": 0.02}},
                              "safety": {"max_error_nm": 7.0}, "controller": {"kind": "pi"}}}})
    assert cfg.axis == "xy"  # the stage's name is the daemon's
    (nx, x), (ny, y) = axis_configs(cfg)
    assert (nx, ny) == ("x", "y")
    assert x.profile == "lab-plate" and x.driver_config == {"sensor": {"seed": 9}} and x.safety.max_error_nm == 5.0
    assert x.controller.kind == "fl"
    assert y.profile == "paper-table1" and y.driver_config == {"coupling": {"x": 0.02}}  # replaced, not merged
    assert y.safety.max_error_nm == 7.0 and y.controller.kind == "pi"
    assert x.rate_hz == y.rate_hz == cfg.rate_hz and x.axes is None and y.axes is None


@pytest.mark.parametrize(("text", "needle"), [
    ("axes: {}\n", "1 to 8 axes"),
    ("axes: {" + ", ".join(f"a{i}: {{}}" for i in range(9)) + "}\n", "1 to 8 axes"),
    ("axes:\n  X: {}\n", "axis name 'X'"),
    ("axes:\n  ../y: {}\n", "axis name '../y'"),
    ("axes:\n  x: {rate_hz: 5}\n", "axes.x.rate_hz"),
    ("axes:\n  x: {profile: 3}\n", "axes.x.profile"),
    ("stage: xy\naxis: x\naxes: {x: {}}\n", "name the daemon once"),
    ("stage: XY\n", "stage"),
])
def test_a_bad_stage_config_names_the_field(tmp_path, text, needle):
    path = tmp_path / "stage.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert needle in str(err.value) and str(path) in str(err.value)


def test_the_shipped_xy_stage_loads():
    from pathlib import Path

    cfg = load_config(Path(__file__).resolve().parents[2] / "tools" / "config" / "sim-stage-xy.yaml")
    assert cfg.axis == "xy" and axis_names(cfg) == ["x", "y"]
    assert axis_configs(cfg)[1][1].driver_config["coupling"] == {"x": 0.02}
