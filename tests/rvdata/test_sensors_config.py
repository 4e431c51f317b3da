"""Sensor profiles and the build config."""

from __future__ import annotations

import numpy as np
import pytest

from rvdata.config import BuildConfig, ClassMap
from rvdata.errors import ConfigError
from rvdata.sensors import HDL32E, LIDAR64, SensorSpec, sensor_profile


def test_hdl32e_profile_matches_nuscenes() -> None:
    assert HDL32E.shape == (32, 1088)  # >= the ~1,085 firings per turn, divisible by 4
    assert (HDL32E.native_rows, HDL32E.native_collisions) == ("laser", "ordered")
    assert HDL32E.elevations_deg[0] == pytest.approx(10.67)
    assert HDL32E.elevations_deg[-1] == pytest.approx(-30.67, abs=0.01)
    np.testing.assert_allclose(np.diff(HDL32E.elevations_deg), -4.0 / 3.0)
    assert LIDAR64.shape == (64, 2048)
    assert sensor_profile("lidar64") is LIDAR64
    assert SensorSpec.from_dict(HDL32E.to_dict()) == HDL32E


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"elevations_deg": (1.0, 2.0), "width": 8}, "descending"),
        ({"elevations_deg": (), "width": 8}, "at least one"),
        ({"elevations_deg": (1.0,), "width": 0}, "width"),
        ({"elevations_deg": (1.0,), "width": 8, "native_rows": "ring"}, "native_rows"),
        ({"elevations_deg": (1.0,), "width": 8, "native_collisions": "keep"}, "native_collisions"),
    ],
)
def test_bad_sensor_specs(kwargs: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        SensorSpec(name="bad", **kwargs)


def test_a_spec_without_native_rules_is_an_rvcache_1_spec() -> None:
    """rvcache.json of a 1.x cache has no native_rows / native_collisions: its native images
    were built by nearest elevation, dropping cell losers."""
    old = {k: v for k, v in HDL32E.to_dict().items() if not k.startswith("native_")}
    spec = SensorSpec.from_dict({**old, "width": 1024})
    assert (spec.native_rows, spec.native_collisions) == ("elevation", "drop")


def test_unknown_profile_names_known_ones() -> None:
    with pytest.raises(ConfigError, match="hdl32"):
        sensor_profile("velodyne")


def test_default_class_map_excludes_two_wheelers() -> None:
    cm = ClassMap()
    assert cm.class_of("vehicle.car") == 1
    assert cm.class_of("vehicle.bus.rigid") == 1
    assert cm.class_of("vehicle.bicycle") == 0
    assert cm.class_of("vehicle.motorcycle") == 0
    with pytest.raises(ConfigError, match="both"):
        ClassMap(("a", "b"), (("vehicle.car",), ("vehicle.car",)))


def test_build_config_round_trip_and_errors(tmp_path) -> None:
    cfg = BuildConfig(sensor="lidar64", roi_half_size_m=75.0)
    assert BuildConfig.from_dict(cfg.to_dict()) == cfg
    p = tmp_path / "c.toml"
    p.write_text('sensor = "hdl32"\nnum_sweeps = 5\n[class_map]\nvehicle = ["vehicle.car"]\n')
    loaded = BuildConfig.from_toml(p)
    assert loaded.class_map.class_of("vehicle.truck") == 0
    p.write_text("sensr = 'hdl32'\n")
    with pytest.raises(ConfigError, match=r"c\.toml.*sensr"):
        BuildConfig.from_toml(p)
    with pytest.raises(ConfigError, match="not found"):
        BuildConfig.from_toml(tmp_path / "missing.toml")
