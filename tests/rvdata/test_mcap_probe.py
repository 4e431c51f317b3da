"""`rvdata probe LOG`: what a log holds and the build command for it, on small logs as the
ouster-ros and velodyne ROS 2 drivers write them (an OS1-32 with poses on /tf, a VLP-16
with no poses, the VLP-16 with nav_msgs/Odometry on /odom or its own PoseStamped on /pose). The printed command builds the
log as it stands.
"""

from __future__ import annotations

import shlex
from dataclasses import replace
from pathlib import Path

import pytest

from pipelines.cli_rvdata import main
from rvdata.errors import InputError
from rvdata.sensors import resolve_sensor
from rvdata.sources.mcap_probe import fit_profiles, format_probe, probe_mcap
from rvdata.synth import SynthConfig, simulate_scene
from rvdata.synth.mcap_writer import write_mcap_scene


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("probe")
    out = {}
    for name, sensor, poses in (("ouster", "os1_32", "tf"), ("velodyne", "vlp16", "none"),
                                ("odometry", "vlp16", "odometry"), ("pose", "vlp16", "pose")):
        cfg = SynthConfig(seconds=0.4, seed=3, sensor=sensor, sweep_hz=10.0, keyframe_every=2,
                          firings_per_sweep=256)
        out[name] = root / f"{name}.mcap"
        write_mcap_scene(simulate_scene(0, config=cfg), out[name], "ros2", scene=name,
                         poses=poses)  # type: ignore[arg-type]
    return out


def test_probe_of_an_ouster_log(logs: dict[str, Path]) -> None:
    report = probe_mcap(str(logs["ouster"]))
    topics = {t: (s, n) for t, s, n in report.topics}
    assert topics["/ouster/points"] == ("sensor_msgs/msg/PointCloud2", 3)
    assert topics["/tf"] == ("tf2_msgs/msg/TFMessage", 3)
    assert topics["/tf_static"] == ("tf2_msgs/msg/TFMessage", 1)
    (cloud,) = report.clouds
    assert cloud.frame_id == "os_sensor"
    assert (cloud.organized, cloud.height, cloud.width) == (True, 32, 256)
    assert cloud.points_per_sweep == 32 * 256
    assert cloud.sweep_hz == pytest.approx(10.0, rel=0.05)
    assert cloud.rings == 32
    assert "ring@26:uint16" in cloud.fields
    spec = resolve_sensor("os1_32")
    assert cloud.ring_elevations_deg[0] == pytest.approx(spec.elevations_deg[0], abs=0.1)  # ring 0 on top
    best = cloud.fits[0]
    assert (best.name, best.ring_order, best.fits) == ("os1_32", "highest_first", True)
    assert not any(f.fits for f in cloud.fits[1:])
    assert report.chains["os_sensor"] == ("os_sensor", "base_link", "map")
    assert ("base_link", "os_sensor", True, 1) in report.tf_edges
    assert report.command.startswith(f"rvdata build mcap --input {logs['ouster']} "
                                     "--lidar-topic /ouster/points --lidar-frame os_sensor "
                                     "--sensor os1_32 --num-sweeps 3")
    text = format_probe(report)
    assert "organized 32 x 1024" not in text
    assert "organized 32 x 256" in text
    assert "os_sensor <- base_link <- map" in text


def test_probe_says_which_pose_option_a_log_needs(logs: dict[str, Path]) -> None:
    bare = probe_mcap(str(logs["velodyne"]))
    (cloud,) = bare.clouds
    assert (cloud.organized, cloud.frame_id, cloud.rings) == (False, "velodyne", 16)
    assert cloud.fits[0].name == "vlp16"
    assert cloud.fits[0].ring_order == "lowest_first"
    assert not bare.tf_edges
    assert "--static-pose" in bare.command
    odom = probe_mcap(str(logs["odometry"]))
    assert odom.pose_topics == (("/odom", "nav_msgs/msg/Odometry", "map", "base_link", 3),)
    assert odom.chains["velodyne"] == ("velodyne", "base_link", "map")
    assert "--pose-topic /odom" in odom.command
    assert "--static-pose" not in odom.command
    stamped = probe_mcap(str(logs["pose"]))  # PoseStamped: the pose of the lidar frame itself
    assert stamped.chains["velodyne"] == ("velodyne", "map")
    assert "--pose-topic /pose" in stamped.command


def test_a_flipped_ring_order_is_named_and_no_built_in_is_proposed(tmp_path: Path) -> None:
    sim = simulate_scene(0, config=SynthConfig(seconds=0.1, seed=3, sensor="vlp16", sweep_hz=10.0,
                                               keyframe_every=1, firings_per_sweep=256))
    pts = sim.sweeps[0].points_sensor.copy()
    fits = fit_profiles(pts)
    assert (fits[0].name, fits[0].ring_order, fits[0].fits) == ("vlp16", "lowest_first", True)
    pts[:, 4] = 15 - pts[:, 4]  # rings counted from the top
    fits = fit_profiles(pts)
    assert fits[0].name == "vlp16"
    assert fits[0].ring_order == "highest_first"  # what fits the points ...
    assert fits[0].profile_ring_order == "lowest_first"  # ... is not what the profile says
    log = tmp_path / "flipped.mcap"
    write_mcap_scene(sim, log, "ros2", scene="f", flip_rings=True)
    report = probe_mcap(str(log))
    assert "--sensor <profile or calibration file>" in report.command
    assert "but with ring_order highest_first" in format_probe(report)


def test_probe_cli_and_its_command_builds_the_log(logs: dict[str, Path], tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["probe", str(logs["velodyne"])]) == 0
    out = capsys.readouterr().out
    assert "point cloud /velodyne_points" in out
    command = out.strip().splitlines()[-1].strip()
    argv = shlex.split(command.replace("--out CACHE", f"--out {tmp_path / 'cache'}"))
    assert argv[:3] == ["rvdata", "build", "mcap"]
    assert main([*argv[1:], "--workers", "1", "--quiet"]) == 0
    with pytest.raises(InputError, match="no point cloud topic"):
        probe_mcap(str(_tf_only(logs["ouster"], tmp_path)))


def _tf_only(src: Path, tmp_path: Path) -> Path:
    """A copy of a log without its point cloud topic (the mcap library's own reader/writer)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    out = tmp_path / "tf_only.mcap"
    with src.open("rb") as f, out.open("wb") as g:
        reader = make_reader(f)
        w = Writer(g)
        w.start()
        ids: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(topics=["/tf", "/tf_static"]):
            if channel.id not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid)
            w.add_message(ids[channel.id], message.log_time, message.data, message.publish_time)
        w.finish()
    return out


def test_the_units_own_metadata_in_the_log_is_found_fitted_and_saved(tmp_path: Path) -> None:
    """ouster-ros latches the unit's metadata JSON on /ouster/metadata: the probe fits it like
    the built-ins (it fits better than the nominal os1_128 table and comes first), saves it, and
    the build command names the saved file."""
    cal = Path(__file__).resolve().parents[1] / "data" / "sensors" / "os1_128_metadata.json"
    sim = simulate_scene(0, config=SynthConfig(seconds=0.1, seed=3, sensor=str(cal), sweep_hz=10.0,
                                               keyframe_every=1, firings_per_sweep=256))
    log = tmp_path / "os1.mcap"
    write_mcap_scene(sim, log, "ros2", scene="o")
    saved = tmp_path / "meta.json"
    report = probe_mcap(str(log), save_metadata=str(saved))
    ((topic, name, h, w, where),) = report.sensor_metadata
    assert (topic, h, w, where) == ("/ouster/metadata", 128, 1024, str(saved))
    assert replace(resolve_sensor(str(saved)), name="x") == replace(resolve_sensor(str(cal)), name="x")
    fits = {f.name: f for f in report.clouds[0].fits}
    assert fits[name].fits
    assert fits[name].mean_abs_error_deg < 0.01
    # The nominal table is within the ring check's tolerance (max(beam gap, 1 deg)) of this
    # unit, but the unit's own file fits it better and is proposed first.
    assert fits[name].mean_abs_error_deg < fits["os1_128"].mean_abs_error_deg
    assert report.clouds[0].fits[0].name == name
    assert f"--sensor {saved}" in report.command
