"""Where an MCAP log's poses come from, and the `rvdata build mcap` flags that say it.

Small VLP-16 logs as the velodyne ROS 2 driver writes them (rvdata.synth.driver_writer):
with /tf, with nav_msgs/msg/Odometry on /odom, with the sensor's geometry_msgs/msg/
PoseStamped on /pose, or with no poses at all (the driver alone). Poses from /odom and
/pose equal those from /tf; a log without poses needs --static-pose or
--pose-topic and says so in one line; a build whose every scene failed blocks no rebuild
with another config; a log too short for K says "needs K sweeps, has N".
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pipelines.build_mcap import build_mcap
from pipelines.cli_rvdata import main
from pipelines.report import read_report
from rvdata.cache import open_cache
from rvdata.errors import ConfigError, InputError
from rvdata.sources.mcap import McapSourceConfig, plan_mcap_file
from rvdata.sources.mcap_config import parse_pose, static_pose_matrix
from rvdata.synth import SynthConfig, simulate_scene
from rvdata.synth.mcap_writer import write_mcap_scene

ROS2 = McapSourceConfig.defaults("ros2")
VLP = {"lidar_topic": "/velodyne_points", "lidar_frame": "velodyne"}
FLAGS = ["--lidar-topic", "/velodyne_points", "--lidar-frame", "velodyne", "--sensor", "vlp16"]


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One simulated VLP-16 scene (3 sweeps at 10 Hz, 360 firings) written four ways."""
    cfg = SynthConfig(seconds=0.4, seed=0, sensor="vlp16", sweep_hz=10.0, keyframe_every=2,
                      firings_per_sweep=360)
    sim = simulate_scene(0, config=cfg)
    root = tmp_path_factory.mktemp("mcap_poses")
    out = {}
    for poses in ("tf", "odometry", "pose", "none"):
        out[poses] = root / poses / "drive.mcap"
        out[poses].parent.mkdir()
        write_mcap_scene(sim, out[poses], "ros2", scene="drive", poses=poses)  # type: ignore[arg-type]
    return out


def test_odometry_and_pose_stamped_poses_equal_tf_poses(logs: dict[str, Path]) -> None:
    by_tf = plan_mcap_file(str(logs["tf"]), replace(ROS2, **VLP))
    odom = McapSourceConfig.from_dict({**ROS2.to_dict(), **VLP, "pose_topic": "/odom"})  # as TOML
    by_odom = plan_mcap_file(str(logs["odometry"]), odom)
    assert by_tf.num_sweeps == by_odom.num_sweeps == 3
    assert np.isfinite(by_tf.global_SE3_sensor).all()
    np.testing.assert_allclose(by_odom.global_SE3_sensor, by_tf.global_SE3_sensor, atol=1e-9)
    stamped = plan_mcap_file(str(logs["pose"]), replace(ROS2, **VLP, pose_topic="/pose"))
    np.testing.assert_allclose(stamped.global_SE3_sensor, by_tf.global_SE3_sensor, atol=1e-9)
    moved = by_tf.global_SE3_sensor[-1, :3, 3] - by_tf.global_SE3_sensor[0, :3, 3]
    assert np.linalg.norm(moved) > 1e-3  # the poses change over the log


def test_no_poses_fails_in_one_line_naming_the_options(logs: dict[str, Path]) -> None:
    with pytest.raises(InputError) as e:
        plan_mcap_file(str(logs["none"]), replace(ROS2, **VLP))
    msg = str(e.value)
    assert "\n" not in msg
    assert str(logs["none"]) in msg
    assert "no poses" in msg
    assert "--static-pose" in msg
    assert "--pose-topic" in msg
    with pytest.raises(InputError, match=r"pose topic /odom is not in the log"):
        plan_mcap_file(str(logs["none"]), replace(ROS2, **VLP, pose_topic="/odom"))


def test_static_pose_gives_every_sweep_that_pose(logs: dict[str, Path]) -> None:
    pose = parse_pose("1.5,-2,0.25,0.9238795,0,0,0.3826834")  # 45 deg about z
    plan = plan_mcap_file(str(logs["none"]), replace(ROS2, **VLP, static_pose=pose))
    want = static_pose_matrix(pose)
    assert want[0, 3] == 1.5
    np.testing.assert_allclose(want[:3, :3] @ [1, 0, 0], [np.sqrt(0.5), np.sqrt(0.5), 0], atol=1e-6)
    for m in plan.global_SE3_sensor:
        np.testing.assert_allclose(m, want, atol=1e-12)
    assert parse_pose("identity") == (0, 0, 0, 1, 0, 0, 0)
    row_major = ",".join(str(v) for v in want.ravel())
    np.testing.assert_allclose(static_pose_matrix(parse_pose(row_major)), want, atol=1e-12)


@pytest.mark.parametrize(("text", "problem"), [
    ("1,2,3", "expected 7 numbers"),
    ("0,0,0,0,0,0,0", "quaternion"),
    (",".join(["1"] * 16), "not a rigid motion"),
    ("a,b", "expected 'identity'"),
])
def test_bad_static_poses_are_config_errors(text: str, problem: str) -> None:
    with pytest.raises(ConfigError, match=problem):
        parse_pose(text)


def test_build_flags_static_pose_and_rebuild_after_every_scene_failed(
        logs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "cache"
    base = ["build", "mcap", "--input", str(logs["none"]), "--out", str(out), "--workers", "1",
            "--quiet", *FLAGS]
    assert main([*base, "--num-sweeps", "2"]) == 1  # no poses: the scene fails
    (failed,) = read_report(str(out))["failed"]
    assert "--static-pose" in failed["reason"]
    assert main([*base, "--num-sweeps", "5", "--static-pose"]) == 1  # 3 sweeps, K = 5
    (failed,) = read_report(str(out))["failed"]
    assert "needs 5 sweeps over 0.4 s, has 3 usable sweeps" in failed["reason"]
    # nothing was committed, so another config (K = 2) needs no --force
    assert main([*base, "--num-sweeps", "2", "--static-pose"]) == 0
    cache = open_cache(str(out))
    assert len(cache) == 2
    assert cache.spec["config"]["num_sweeps"] == 2
    assert cache.spec["config"]["source_config"]["lidar_topic"] == "/velodyne_points"
    assert cache.spec["config"]["source_config"]["static_pose"] == [0, 0, 0, 1, 0, 0, 0]
    np.testing.assert_array_equal(cache[0]["current_SE3_sensor"], np.tile(np.eye(4), (2, 1, 1)))
    # committed now: another config is refused as before
    assert main([*base, "--num-sweeps", "3", "--static-pose"]) == 2


def test_pose_topic_flag_reaches_the_planner(logs: dict[str, Path], tmp_path: Path) -> None:
    report = build_mcap([logs["odometry"]], out=str(tmp_path / "c"), pose_topic="/nope",
                        num_sweeps=2, workers=1, quiet=True, **VLP)
    (failed,) = report.failed
    assert "pose topic /nope is not in the log; pose topics: ['/odom']" in failed.reason
