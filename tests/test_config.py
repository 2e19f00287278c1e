"""The appliance config: TOML -> frozen dataclasses; unknown keys, bad types and ranges rejected."""

from __future__ import annotations

import dataclasses
import re

import pytest

from seetree_appliance.config import (
    SECTIONS,
    ImuConfig,
    config_from_dict,
    default_config,
    key_spec,
    load_config,
    loads_config,
    schema_keys,
    to_toml,
    with_values,
)
from seetree_appliance.errors import ConfigError


def error_of(text: str) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        loads_config(text, "site.toml")
    return info.value


def test_empty_file_gives_the_defaults():
    assert loads_config("") == default_config()


def test_defaults_are_the_papers_platform():
    cfg = default_config()
    assert cfg.camera.lever_arm_x_m == pytest.approx(0.80)
    assert cfg.camera.lever_arm_y_m == pytest.approx(-0.55)  # 0.55 m right of centre
    assert cfg.camera.yaw_deg == -90.0  # facing right, perpendicular to travel
    assert cfg.camera.max_depth_m == 2.0
    assert cfg.imu.i2c_bus == 7 and cfg.imu.i2c_address == 0x4A
    assert cfg.imu.uart_device == "/dev/ttyTHS0"


def test_config_is_frozen():
    cfg = default_config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.camera.yaw_deg = 0.0  # type: ignore[misc]


def test_values_are_read_with_their_types(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[camera]\nlever_arm_x_m = 1\nyaw_deg = -88.5\n[imu]\ni2c_address = 0x4B\n"
                    "[vehicle]\nname = \"tractor 3\"\n")
    cfg = load_config(path)
    assert cfg.camera.lever_arm_x_m == 1.0 and isinstance(cfg.camera.lever_arm_x_m, float)
    assert cfg.camera.yaw_deg == -88.5
    assert cfg.imu.i2c_address == 0x4B
    assert cfg.vehicle.name == "tractor 3"
    assert cfg.gnss == default_config().gnss


def test_unknown_key_names_section_and_key_and_suggests():
    err = error_of("[camera]\nyaw_dg = 3\n")
    assert (err.section, err.key) == ("camera", "yaw_dg")
    assert "section [camera]" in str(err) and "'yaw_dg'" in str(err)
    assert "did you mean 'yaw_deg'" in str(err)
    assert str(err).startswith("config file site.toml")


def test_unknown_section_is_named():
    err = error_of("[camra]\nyaw_deg = 3\n")
    assert err.section == "camra" and err.key is None
    assert "did you mean 'camera'" in str(err)


def test_key_outside_a_section_is_named():
    err = error_of("yaw_offset_deg = 3\n")
    assert err.key == "yaw_offset_deg" and "outside any [section]" in str(err)


def test_out_of_range_names_section_key_range_and_value():
    err = error_of("[imu]\nyaw_offset_deg = 200\n")
    assert (err.section, err.key) == ("imu", "yaw_offset_deg")
    assert "between -180 and 180 deg" in str(err) and "200" in str(err)


@pytest.mark.parametrize("text, section, key", [
    ('[camera]\nlever_arm_z_m = "high"\n', "camera", "lever_arm_z_m"),
    ("[camera]\nfps = 15.0\n", "camera", "fps"),
    ("[camera]\nfps = 25\n", "camera", "fps"),
    ("[gnss]\nantenna_z_m = true\n", "gnss", "antenna_z_m"),
    ("[gnss]\ndevice = 3\n", "gnss", "device"),
    ("[imu]\ni2c_address = 0x41\n", "imu", "i2c_address"),
    ("[imu]\nmagnetic_declination_deg = nan\n", "imu", "magnetic_declination_deg"),
    ("[power]\nlow_voltage_shutdown_v = 12.5\n", "power", "low_voltage_shutdown_v"),
    ("[power]\ni2c_address = 0x4A\n[imu]\ni2c_address = 0x4A\n", "power", "i2c_address"),
    ("[camera]\nyaw_deg = [1, 2]\n", "camera", "yaw_deg"),
])
def test_bad_values_are_errors_naming_section_and_key(text, section, key):
    err = error_of(text)
    assert (err.section, err.key) == (section, key)
    assert f"section [{section}], key '{key}'" in str(err)


def test_section_that_is_not_a_table():
    err = error_of('camera = "yes"\n')
    assert err.section == "camera" and "table" in str(err)


def test_invalid_toml_and_missing_file(tmp_path):
    assert "not valid TOML" in str(error_of("[gnss\n"))
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")


def test_schema_keys_are_section_dot_key_and_unique():
    keys = schema_keys()
    assert len(keys) == len(set(keys)) >= 30
    assert all(re.fullmatch(r"[a-z][a-z_]*\.[a-z0-9_]+", k) for k in keys)
    assert {"camera.lever_arm_x_m", "camera.lever_arm_y_m", "camera.lever_arm_z_m", "camera.yaw_deg",
            "gnss.antenna_x_m", "gnss.antenna_y_m", "gnss.antenna_z_m", "imu.yaw_offset_deg",
            "imu.magnetic_declination_deg"} <= set(keys)
    assert {k.split(".")[0] for k in keys} == set(SECTIONS)


def test_every_key_has_a_doc_and_a_range_or_choices_and_a_valid_default():
    for name in schema_keys():
        spec = key_spec(name)
        assert spec.doc, name
        if spec.type in ("int", "float") and spec.choices is None:
            assert spec.lo is not None and spec.lo <= spec.default <= spec.hi, name
        if spec.choices is not None:
            assert spec.default in spec.choices, name
        if name.endswith("_m"):
            assert spec.unit == "m", name
        if name.endswith("_deg"):
            assert spec.unit == "deg", name
    with pytest.raises(KeyError):
        key_spec("camera.nope")


def test_to_toml_round_trips():
    cfg = with_values(default_config(), camera={"yaw_deg": -87.25}, imu={"i2c_address": 0x4B})
    assert loads_config(to_toml(cfg)) == cfg


def test_with_values_checks_like_a_file():
    with pytest.raises(ConfigError) as info:
        with_values(default_config(), gnss={"antenna_z_m": -1.0})
    assert (info.value.section, info.value.key) == ("gnss", "antenna_z_m")
    assert config_from_dict({"gnss": {"antenna_z_m": 2.0}}).gnss.antenna_z_m == 2.0


def test_imu_heading_in_map_applies_declination_convergence_and_offset():
    imu = ImuConfig(yaw_offset_deg=2.0, magnetic_declination_deg=15.0)
    # pointing at magnetic north (yaw 90) with declination 15 E: true bearing 15 deg,
    # i.e. 75 deg CCW from true east; grid convergence -1.5 deg; mounting offset +2 deg.
    assert imu.heading_in_map_deg(90.0, grid_convergence_deg=-1.5) == pytest.approx(75.5)


def test_every_shipped_config_loads_and_the_soak_differs_from_the_laptop_config_only_in_its_drive_and_paths():
    from pathlib import Path

    configs = Path(__file__).resolve().parents[1] / "seetree_appliance/data/configs"
    loaded = {p.name: load_config(str(p)) for p in sorted(configs.glob("*.toml"))}
    assert {"jetson.toml", "laptop-sim.toml", "laptop-soak.toml"} <= set(loaded)
    sim, soak = loaded["laptop-sim.toml"], loaded["laptop-soak.toml"]
    assert soak.simulation.drive == "serpentine" and soak.simulation.serpentine_rows >= 5
    assert soak.localization == sim.localization and soak.perception == sim.perception
    assert soak.camera == sim.camera and soak.recording.frame_stride == sim.recording.frame_stride
    assert soak.recording.directory != sim.recording.directory and soak.http_output.port != sim.http_output.port
