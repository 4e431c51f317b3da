"""Synthetic sensors of any profile, written as their ROS 2 drivers publish them.

H = 16, 32, 64 and 128 beams in both ring orders (ring 0 = lowest laser: velodyne; ring 0 =
top beam: ouster-ros), one sweep of 256 columns each. Checked against the profile's beam
table, not against our own writer: the message layout each driver uses, each ring's
measured elevation, each native-image row's measured elevation, and a log whose rings are
flipped is refused when read.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from rvdata.errors import InputError
from rvdata.range_view import native_image
from rvdata.rings import tolerance_deg
from rvdata.sensors import resolve_sensor
from rvdata.sources.mcap import McapSourceConfig, plan_mcap_file, read_mcap_sweep
from rvdata.sources.mcap_decode import decoder_for
from rvdata.sources.mcap_file import McapIndex, message_at, open_binary, read_chunk
from rvdata.synth import SimulatedScene, SynthConfig, simulate_scene
from rvdata.synth.driver_writer import STYLES, stagger_shifts
from rvdata.synth.mcap_writer import write_mcap_scene

# (profile, beams, ring order): H = 16, 32, 64, 128; both orders at 32 and 64
CASES = [("vlp16", 16, "lowest_first"), ("vlp32c", 32, "lowest_first"),
         ("os1_32", 32, "highest_first"), ("hdl64e", 64, "lowest_first"),
         ("os0_64", 64, "highest_first"), ("os1_128", 128, "highest_first")]
COLUMNS = 256
FAR_M = 5.0


def one_sweep(sensor: str, columns: int = COLUMNS) -> SimulatedScene:
    cfg = SynthConfig(seconds=0.1, seed=1, sensor=sensor, sweep_hz=10.0, keyframe_every=1,
                      firings_per_sweep=columns)
    sim = simulate_scene(0, config=cfg)
    assert len(sim.sweeps) == 1
    return sim


def cloud_message(path: Path, topic: str):  # type: ignore[no-untyped-def]
    """The first message of a topic, decoded by the file's own schema."""
    index = McapIndex(str(path))
    (cid,) = index.channel_ids(topic)
    ch = index.channels[cid]
    schema = index.schemas[ch.schema_id]
    entries = index.entries([cid])
    chunk = index.chunks[int(entries.chunk_indices[0])]
    with open_binary(str(path)) as f:
        data = read_chunk(f, str(path), chunk.start_offset, chunk.length, topic=topic)
    _, _, payload = message_at(data, int(entries.offsets[0]))
    return decoder_for(schema.name, schema.encoding, ch.message_encoding, schema.data)(payload)


def elevation_deg(xyz: np.ndarray) -> np.ndarray:
    return np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))


@pytest.mark.parametrize(("sensor", "beams", "order"), CASES)
def test_driver_layout_rings_and_rows_follow_the_beam_table(
        sensor: str, beams: int, order: str, tmp_path: Path) -> None:
    spec = resolve_sensor(sensor)
    assert (spec.height, spec.ring_order) == (beams, order)
    sim = one_sweep(sensor)
    driver = "ouster" if order == "highest_first" else "velodyne"
    assert sim.config.driver_name == driver
    style = STYLES[driver]
    log = tmp_path / "log.mcap"
    write_mcap_scene(sim, log, "ros2", scene="s")
    msg = cloud_message(log, style.topic)
    assert msg.header.frame_id == style.frame
    if driver == "ouster":  # organized beams x columns, every ray kept (no-returns as zeros)
        assert (msg.height, msg.width) == (beams, COLUMNS)
    else:  # unorganized returns
        assert msg.height == 1
        assert 0 < msg.width < beams * COLUMNS

    config = replace(McapSourceConfig.defaults("ros2"), lidar_topic=style.topic,
                     lidar_frame=style.frame, static_pose=(0, 0, 0, 1, 0, 0, 0))
    points = read_mcap_sweep(plan_mcap_file(str(log), config, sensor=spec), 0)  # rings checked
    # each ring's far points sit at the elevation the driver's ring order gives it
    far = np.linalg.norm(points[:, :3], axis=1) >= FAR_M
    table = np.asarray(spec.elevations_deg)
    tol = tolerance_deg(spec)
    measured = 0
    for ring in range(beams):
        sel = far & (points[:, 4] == ring)
        if sel.sum() < 10:
            continue
        row = ring if order == "highest_first" else beams - 1 - ring
        assert abs(np.median(elevation_deg(points[sel, :3])) - table[row]) < tol[row] / 2, ring
        measured += 1
    assert measured >= beams // 2
    # the native image is upright: each row's far cells lie at that row's beam elevation
    img = native_image(points, spec)
    rows = np.arange(beams * spec.width) // spec.width
    cell_far = (img.point_index >= 0) & (img.range_m >= FAR_M)
    rows_checked = 0
    for row in range(beams):
        sel = cell_far & (rows == row)
        if sel.sum() < 10:
            continue
        assert abs(np.degrees(np.median(img.elevation_rad[sel])) - table[row]) < tol[row] / 2, row
        rows_checked += 1
    assert rows_checked >= beams // 2
    returns = np.linalg.norm(points[:, :3], axis=1) >= spec.min_range_m
    assert img.loss.kept >= 0.99 * returns.sum()

    flipped = tmp_path / "flipped.mcap"
    write_mcap_scene(sim, flipped, "ros2", scene="s", flip_rings=True)
    with pytest.raises(InputError, match=rf"ring \d+ does not fit sensor '{sensor}'") as e:
        read_mcap_sweep(plan_mcap_file(str(flipped), config, sensor=spec), 0)
    assert "\n" not in str(e.value)


def test_ouster_columns_are_staggered_by_the_beam_azimuths() -> None:
    """ouster-ros' raster is staggered: in one column, each beam points its azimuth offset
    away from the column's encoder angle; columns run clockwise."""
    spec = resolve_sensor("tests/data/sensors/os1_128_metadata.json")
    assert spec.azimuth_offsets_deg  # the unit's metadata has them
    from rvdata.synth.driver_writer import organized_cloud

    sim = one_sweep("tests/data/sensors/os1_128_metadata.json", columns=512)
    raster = organized_cloud(sim.sweeps[0].points_sensor, spec, 0.1)  # (H, W) records
    assert raster.shape == (128, 512)
    az = np.degrees(np.arctan2(raster["y"], raster["x"]))
    hit = raster["range"] > 1000
    shifts = stagger_shifts(spec, 512)
    step = 360.0 / 512
    for row in (0, 40, 127):
        cols = np.flatnonzero(hit[row, :-1] & hit[row, 1:])
        turn = ((az[row, cols + 1] - az[row, cols] + 180) % 360) - 180
        assert np.median(turn) == pytest.approx(-step, abs=0.05 * step)  # clockwise
    # beam b of column c points shift_b columns from beam 0's encoder angle
    both = hit[0] & hit[66]
    d = ((az[66, both] - az[0, both] + 180) % 360) - 180
    assert np.median(d) == pytest.approx((shifts[66] - shifts[0]) * step, abs=0.3 * step)
    assert shifts[66] != shifts[0]


def test_synth_cli_writes_a_vendor_sensor_as_its_driver(tmp_path: Path) -> None:
    from pipelines.cli_rvdata import main

    out = tmp_path / "vlp"
    assert main(["synth", str(out), "--sensor", "vlp16", "--format", "mcap-ros2", "--scenes", "1",
                 "--seconds", "0.4", "--sweep-hz", "10", "--columns", "128", "--poses", "odometry"]) == 0
    (log,) = sorted(out.glob("*.mcap"))
    topics = McapIndex(str(log)).topics()
    assert topics["/velodyne_points"] == "sensor_msgs/msg/PointCloud2"
    assert topics["/odom"] == "nav_msgs/msg/Odometry"
    assert "/tf" not in topics
    assert main(["synth", str(tmp_path / "nu"), "--sensor", "vlp16", "--scenes", "1"]) == 2
    assert main(["synth", str(tmp_path / "x"), "--sensor", "nope", "--format", "mcap-ros2"]) == 2
