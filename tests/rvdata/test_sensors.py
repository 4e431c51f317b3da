"""Sensor profiles as data: built-ins against the makers' published tables (the vectors are
written here, not read back from the profile files), the vendor calibration readers, TOML
profiles, resolve_sensor's errors, ring orders, and the rings checked against the points."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from rvdata.config import BuildConfig
from rvdata.errors import ConfigError, InputError
from rvdata.rings import check_rings, ring_agreement
from rvdata.sensors import PROFILES, SensorSpec, resolve_sensor

DATA = Path(__file__).resolve().parents[1] / "data" / "sensors"

# VLP-32C user manual, vertical angle and azimuth offset (deg) by laser id 0..31
VLP32C_VERTICAL = [-25, -1, -1.667, -15.639, -11.31, 0, -0.667, -8.843, -7.254, 0.333, -0.333, -6.148,
                   -5.333, 1.333, 0.667, -4, -4.667, 1.667, 1, -3.667, -3.333, 3.333, 2.333, -2.667, -3,
                   7, 4.667, -2.333, -2, 15, 10.333, -1.333]
VLP32C_AZIMUTH = [1.4, -4.2, 1.4, -1.4, 1.4, -1.4, 4.2, -1.4, 1.4, -4.2, 1.4, -1.4, 4.2, -1.4, 4.2, -1.4,
                  1.4, -4.2, 1.4, -4.2, 4.2, -1.4, 1.4, -1.4, 1.4, -1.4, 1.4, -4.2, 4.2, -1.4, 1.4, -1.4]
# VLP-16 user manual: laser id 0..15
VLP16_VERTICAL = [-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15]


def test_hdl32_is_nuscenes_lidar_top() -> None:
    spec = PROFILES["hdl32"]
    assert spec.shape == (32, 1088)
    assert spec.ring_order == "lowest_first"
    np.testing.assert_allclose(spec.elevations_deg, [10.67 - i * 4 / 3 for i in range(32)], atol=1e-12)


def test_vlp16_and_vlp32c_match_their_manuals() -> None:
    vlp16 = PROFILES["vlp16"]
    np.testing.assert_allclose(vlp16.elevations_deg, np.arange(15, -16, -2))
    vlp = PROFILES["vlp32c"]
    order = np.argsort(VLP32C_VERTICAL)[::-1]  # rows: descending elevation
    np.testing.assert_allclose(vlp.elevations_deg, np.asarray(VLP32C_VERTICAL, float)[order])
    np.testing.assert_allclose(vlp.azimuth_offsets_deg, np.asarray(VLP32C_AZIMUTH)[order])
    assert vlp.ring_order == "lowest_first"  # the velodyne driver: rings by elevation, 0 = lowest
    assert vlp.ring_to_row([0, 31]).tolist() == [31, 0]
    assert vlp.elevations_deg[vlp.ring_to_row([0])[0]] == -25.0


def test_hdl64e_extremes_blocks_and_count() -> None:
    spec = PROFILES["hdl64e"]
    assert spec.height == 64
    assert spec.elevations_deg[0] == pytest.approx(2.0)
    assert spec.elevations_deg[-1] == pytest.approx(-24.8)
    np.testing.assert_allclose(np.diff(spec.elevations_deg[:32]), -1 / 3)  # the upper block
    assert np.all(np.abs(np.diff(spec.elevations_deg[32:]) + 0.5) < 0.03)  # the lower block, ~1/2 deg


@pytest.mark.parametrize(("model", "fov_deg", "origin_mm"), [("os0", 90.0, 27.67), ("os1", 45.0, 15.806),
                                                              ("os2", 22.5, 13.762)])
@pytest.mark.parametrize("beams", [32, 64, 128])
def test_ouster_profiles_spread_uniformly(model: str, fov_deg: float, origin_mm: float, beams: int) -> None:
    spec = PROFILES[f"{model}_{beams}"]
    assert spec.shape == (beams, 1024)
    assert spec.ring_order == "highest_first"
    np.testing.assert_allclose(spec.elevations_deg, np.linspace(fov_deg / 2, -fov_deg / 2, beams), atol=1e-9)
    assert spec.beam_origin_m == pytest.approx(origin_mm / 1000)


def test_pandar_xt32_and_lidar64() -> None:
    np.testing.assert_allclose(PROFILES["pandar_xt32"].elevations_deg, np.arange(15, -17, -1))
    assert PROFILES["lidar64"].shape == (64, 2048)


def test_every_builtin_round_trips_and_resolves_by_name() -> None:
    for name, spec in PROFILES.items():
        assert resolve_sensor(name) is spec
        assert SensorSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec


def test_ring_orders() -> None:
    lo = SensorSpec("lo", (2.0, 0.0, -2.0), 8)
    hi = SensorSpec("hi", (2.0, 0.0, -2.0), 8, ring_order="highest_first")
    tb = SensorSpec("tb", (2.0, 0.0, -2.0), 8, ring_order="table", ring_rows=(1, 2, 0))
    rings = [0, 1, 2, 3, np.nan, 1.5, -1]
    assert lo.ring_to_row(rings).tolist() == [2, 1, 0, -1, -1, -1, -1]
    assert hi.ring_to_row(rings).tolist() == [0, 1, 2, -1, -1, -1, -1]
    assert tb.ring_to_row(rings).tolist() == [1, 2, 0, -1, -1, -1, -1]
    assert tb.row_to_ring().tolist() == [2, 0, 1]
    with pytest.raises(ConfigError, match="each row"):
        SensorSpec("bad", (2.0, 0.0, -2.0), 8, ring_order="table", ring_rows=(0, 0, 1))
    with pytest.raises(ConfigError, match="one value per beam"):
        SensorSpec("bad", (2.0, 0.0), 8, azimuth_offsets_deg=(1.0,))


def test_ouster_metadata_nested_and_flat(tmp_path: Path) -> None:
    nested = resolve_sensor(str(DATA / "os1_128_metadata.json"))
    doc = json.loads((DATA / "os1_128_metadata.json").read_text())
    assert nested.shape == (128, 1024)
    assert nested.ring_order == "highest_first"
    np.testing.assert_allclose(nested.elevations_deg, doc["beam_intrinsics"]["beam_altitude_angles"])
    np.testing.assert_allclose(nested.azimuth_offsets_deg, -np.asarray(doc["beam_intrinsics"]["beam_azimuth_angles"]))
    assert nested.beam_origin_m == pytest.approx(0.015806)
    assert nested.beam_origin_z_m == pytest.approx((0.03618,) * 128)
    flat = {  # older firmware: everything at the top level, the columns in lidar_mode
        "lidar_mode": "1024x10", "beam_altitude_angles": doc["beam_intrinsics"]["beam_altitude_angles"],
        "beam_azimuth_angles": doc["beam_intrinsics"]["beam_azimuth_angles"],
        "lidar_origin_to_beam_origin_mm": 15.806,
        "lidar_to_sensor_transform": doc["lidar_intrinsics"]["lidar_to_sensor_transform"],
    }
    path = tmp_path / "legacy.json"
    path.write_text(json.dumps(flat))
    legacy = resolve_sensor(str(path))
    assert {**legacy.to_dict(), "name": ""} == {**nested.to_dict(), "name": ""}


def test_velodyne_yaml_as_the_driver_reads_it(tmp_path: Path) -> None:
    vlp = resolve_sensor(str(DATA / "vlp32c.yaml"))
    builtin = PROFILES["vlp32c"]
    assert vlp.shape == builtin.shape
    assert vlp.ring_order == "lowest_first"
    np.testing.assert_allclose(vlp.elevations_deg, builtin.elevations_deg, atol=1e-9)
    np.testing.assert_allclose(vlp.azimuth_offsets_deg, builtin.azimuth_offsets_deg, atol=1e-9)
    # lasers beyond num_lasers are ignored (the driver's HDL-32E file lists 64); a laser's
    # vert_offset_correction is its beam origin's height
    lines = ["lasers:"]
    for i in range(34):
        v = math.radians(10.67 - (i % 32) * 4 / 3) if i < 32 else 0.0
        lines.append(f"- {{laser_id: {i}, rot_correction: 0.0, vert_correction: {v!r}, vert_offset_correction: 0.02}}")
    path = tmp_path / "32db.yaml"
    path.write_text("\n".join([*lines, "num_lasers: 32", ""]))
    hdl = resolve_sensor(str(path))
    assert hdl.shape == (32, 2176)  # an HDL-32E at 600 rpm
    np.testing.assert_allclose(hdl.elevations_deg, PROFILES["hdl32"].elevations_deg, atol=1e-9)
    assert hdl.beam_origin_z_m[0] == pytest.approx(0.02 * math.cos(math.radians(10.67)))


def test_toml_profiles(tmp_path: Path) -> None:
    lasers = tmp_path / "mine.toml"
    lasers.write_text("[sensor]\nwidth = 64\n" + "".join(
        f"[[sensor.lasers]]\nelevation_deg = {e}\nazimuth_offset_deg = {a}\n" for e, a in [(-1.0, 0.5), (3.0, -0.5), (1.0, 0)]))
    spec = resolve_sensor(str(lasers))
    assert spec.name == "mine"
    assert spec.elevations_deg == (3.0, 1.0, -1.0)
    assert spec.ring_order == "lowest_first"
    assert spec.azimuth_offsets_deg == (-0.5, 0.0, 0.5)
    assert spec.native_collisions == "ordered"
    ringed = tmp_path / "ringed.toml"
    ringed.write_text("[sensor]\nname = 'r'\nwidth = 64\n" + "".join(
        f"[[sensor.lasers]]\nring = {r}\nelevation_deg = {e}\n" for r, e in [(0, 1.0), (1, 3.0), (2, -1.0)]))
    assert resolve_sensor(str(ringed)).ring_to_row([0, 1, 2]).tolist() == [1, 0, 2]
    rows = tmp_path / "rows.toml"
    rows.write_text("[sensor]\nname = 'x'\nwidth = 32\nelevations_deg = [2.0, -2.0]\nring_order = 'highest_first'\n")
    assert resolve_sensor(str(rows)).ring_to_row([0]).tolist() == [0]
    cal = tmp_path / "cal.toml"
    (tmp_path / "VLP-32C.yaml").write_text((DATA / "vlp32c.yaml").read_text())
    cal.write_text("[sensor]\nname = 'slow'\ncalibration = 'VLP-32C.yaml'\nwidth = 912\n")
    slow = resolve_sensor(str(cal))
    assert slow.shape == (32, 912)
    assert slow.elevations_deg == PROFILES["vlp32c"].elevations_deg


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("a.toml", "[sensor]\nwidth = 8\nelevations_deg = [1.0]\nwidht = 3\n", r"a\.toml: unknown sensor keys \['widht'\]"),
        ("b.toml", "[sensor]\nelevations_deg = [1.0]\n", r"b\.toml: missing key 'width'"),
        ("c.toml", "[sensor]\nwidth = 8\nelevations_deg = [1.0, 2.0]\n", r"c\.toml: .*strictly descending"),
        ("d.toml", "[sensor\n", r"d\.toml: invalid TOML"),
        ("e.json", "{\"lidar_mode\": \"1024x10\"}", r"e\.json: no beam_altitude_angles"),
        ("f.json", "[1, 2", r"f\.json: invalid JSON"),
        ("g.yaml", "lasers:\n- {laser_id: 1, vert_correction: 0.1}\nnum_lasers: 2\n", r"g\.yaml: .*laser_id 0 is missing"),
        ("h.yaml", "calibration: 3\n", r"h\.yaml: no 'lasers' list"),
        ("i.yml", "lasers: [\n", r"i\.yml: invalid YAML"),
    ],
)
def test_bad_profile_files_are_one_line_naming_the_file(tmp_path: Path, name: str, text: str, message: str) -> None:
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as e:
        resolve_sensor(str(path))
    assert "\n" not in str(e.value)


def test_unknown_names_and_missing_files() -> None:
    with pytest.raises(ConfigError, match=r"unknown sensor profile 'os9'; known: .*os1_128"):
        resolve_sensor("os9")
    with pytest.raises(ConfigError, match=r"nowhere\.json: sensor file not found"):
        resolve_sensor("nowhere.json")


def test_a_build_config_carries_its_profile_file(tmp_path: Path) -> None:
    """[build] sensor may be a file (beside the config); the spec travels with the config,
    so rvcache.json's config reads back without the file."""
    (tmp_path / "os1.json").write_text((DATA / "os1_128_metadata.json").read_text())
    (tmp_path / "build.toml").write_text('[build]\nsensor = "os1.json"\nnum_sweeps = 2\n')
    cfg = BuildConfig.from_toml(tmp_path / "build.toml")
    assert cfg.sensor_spec.shape == (128, 1024)
    stored = json.loads(json.dumps(cfg.to_dict()))
    (tmp_path / "os1.json").unlink()
    back = BuildConfig.from_dict(stored)
    assert back == cfg
    assert back.sensor_spec == cfg.sensor_spec
    assert cfg.with_sensor("vlp16").sensor_spec is PROFILES["vlp16"]
    with pytest.raises(ConfigError, match="native_min_kept_fraction"):
        BuildConfig(native_min_kept_fraction=1.5)


# -- rings against the points ----------------------------------------------------------
def _ringed_points(spec: SensorSpec, rings_of_rows: np.ndarray, *, r_m: float = 12.0, n: int = 60,
                   origin_m: float = 0.0, origin_z_m: float = 0.0) -> np.ndarray:
    """(H n, 5) points of each row's beam at its true elevation, from a beam origin
    origin_m out from the z axis and origin_z_m up; column 4 = the ring given for the row."""
    az = np.linspace(-np.pi, np.pi, n, endpoint=False)
    pts = []
    for row, el in enumerate(spec.elevations_rad):
        d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.full(n, np.sin(el))], axis=1)
        o = np.stack([origin_m * np.cos(az), origin_m * np.sin(az), np.full(n, origin_z_m)], axis=1)
        p = np.zeros((n, 5), np.float32)
        p[:, :3] = o + r_m * d
        p[:, 4] = rings_of_rows[row]
        pts.append(p)
    return np.concatenate(pts)


def test_rings_agree_and_a_flipped_order_fails_naming_both_elevations() -> None:
    spec = PROFILES["os1_64"]
    as_driver = spec.row_to_ring()  # ouster-ros: ring 0 = the top beam
    pts = _ringed_points(spec, as_driver, origin_m=spec.beam_origin_m)
    ok = check_rings(spec, pts, pts[:, 4], scene="s", source="log.mcap")
    assert ok.rings_measured == ok.rings_agree == ok.rings_close == 64
    assert ok.worst_error_deg < 0.01
    flipped = spec.height - 1 - pts[:, 4]  # as a velodyne-style driver would count them
    with pytest.raises(InputError, match=r"scene s: log\.mcap: ring \d+ does not fit sensor 'os1_64': "
                                         r"its points' median elevation is [-+]\d+\.\d\d deg, the profile's row "
                                         r"for it [-+]\d+\.\d\d deg") as e:
        check_rings(spec, pts, flipped, scene="s", source="log.mcap")
    assert "\n" not in str(e.value)


def test_a_ring_beyond_h_and_another_sensors_profile_fail() -> None:
    os1 = PROFILES["os1_128"]
    pts = _ringed_points(os1, os1.row_to_ring())
    agreement = ring_agreement(PROFILES["os1_64"], pts, pts[:, 4])
    assert not agreement.ok
    assert agreement.beyond[0] == 64
    assert "ring 64 is not a laser of sensor 'os1_64' (rings 0..63" in agreement.describe()
    vlp = PROFILES["vlp32c"]
    pts = _ringed_points(vlp, vlp.row_to_ring())
    wrong = ring_agreement(PROFILES["hdl32"], pts, pts[:, 4])
    assert not wrong.ok
    assert wrong.bad_ring >= 0
    assert ring_agreement(vlp, pts, pts[:, 4]).ok


def test_the_beam_origin_is_where_elevations_are_measured_from() -> None:
    """Ouster beams start 15.8 mm out from the axis and (in os_sensor) 36 mm up: at 5 m that
    shifts the elevation by ~0.4 deg, more than an OS1-128's beam gap."""
    spec = resolve_sensor(str(DATA / "os1_128_metadata.json"))
    pts = _ringed_points(spec, spec.row_to_ring(), r_m=5.5, origin_m=0.015806, origin_z_m=0.03618)
    assert ring_agreement(spec, pts, pts[:, 4]).worst_error_deg < 0.01
    bare = SensorSpec("bare", spec.elevations_deg, spec.width, ring_order="highest_first")
    assert ring_agreement(bare, pts, pts[:, 4]).worst_error_deg > 0.3


def test_rvdata_sensors_lists_the_builtins(capsys: pytest.CaptureFixture[str]) -> None:
    from pipelines.cli_rvdata import main

    assert main(["sensors"]) == 0
    out = capsys.readouterr().out
    assert "os1_128" in out
    assert "128 x 1024" in out
    assert "+22.50 to -22.50 deg" in out
    assert main(["sensors", str(DATA / "vlp32c.yaml")]) == 0
    assert "32 x 1824" in capsys.readouterr().out
