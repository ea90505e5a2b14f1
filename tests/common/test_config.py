"""The config loader: defaults, overrides, and clear errors."""

import pytest

from common.config import Config, build_config, describe, load_config
from common.errors import ConfigError


def test_defaults_are_the_cpm_lab_values():
    cfg = Config()
    assert cfg.vehicle.length_m == 0.22 and cfg.vehicle.width_m == 0.107 and cfg.vehicle.wheelbase_m == 0.15
    # steering: the µCar's tightest turn is 0.557 rad; the controllers plan within 0.5 (docs/plant.md)
    assert cfg.vehicle.max_speed_mps == 0.8 and cfg.vehicle.max_steering_rad == 0.5
    assert cfg.controller.dt_s == 0.2 and cfg.scenario.turning_radius_m == 0.5


def test_file_and_overrides(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[controller]\nhorizon_steps = 12\n[scenario]\narea_m = [4.5, 4.0]\n")
    cfg = load_config(f, ["controller.dt_s=0.25", "sim.stop_at_formation=false"])
    assert cfg.controller.horizon_steps == 12 and cfg.controller.dt_s == 0.25
    assert cfg.scenario.area_m == (4.5, 4.0) and cfg.sim.stop_at_formation is False


@pytest.mark.parametrize("data,overrides,match", [
    ({"nope": {}}, [], "unknown config section"),
    ({"controller": {"horizon": 3}}, [], "unknown setting controller.horizon"),
    ({"controller": {"horizon_steps": 1.5}}, [], "expected an integer"),
    ({"controller": {"dt_s": -1}}, [], "expected a value >= 0.01"),
    ({"controller": {"solver": "cplex"}}, [], "expected one of auto, fatrop, ipopt"),
    ({}, ["controller.dt_s"], "expected section.field=value"),
    ({}, ["vehicle.max_speed_mps=abc"], "expected a number"),
    ({"scenario": {"reference_speed_mps": 0.9}}, [], "must not exceed vehicle.max_speed_mps"),
])
def test_errors_say_what_was_expected(data, overrides, match):
    with pytest.raises(ConfigError, match=match):
        build_config(data, overrides)


def test_unreadable_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_describe_documents_every_field_and_is_valid_toml():
    import tomllib

    text = describe()
    data = tomllib.loads(text)
    assert build_config(data) == Config()
    for section_name, section in Config().to_dict().items():
        for name in section:
            assert f"\n{name} = " in text or (section_name, name) == ("network", "links")
    assert "[network.links]" in text


def test_a_command_timeout_shorter_than_the_committed_plans_is_refused():
    with pytest.raises(ConfigError, match="command_timeout_s"):
        build_config({}, ["sim.command_timeout_s=1.0"])
    build_config({}, ["sim.command_timeout_s=1.0", "controller.variant=paper"])  # its plans need not end at rest
    build_config({}, ["controller.horizon_steps=10", "sim.command_timeout_s=2.0"])
