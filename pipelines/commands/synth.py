"""`rvdata synth OUT`: generate a synthetic dataset (see rvdata.synth): nuScenes tables, or
MCAP logs as nuscenes2mcap / rosbag2 write them, or (``--sensor`` a vendor profile) as that
sensor's ROS 2 driver publishes them."""

from __future__ import annotations

import argparse
import logging

from pipelines.commands.args import non_negative_int, positive_float, positive_int
from pipelines.progress import Progress
from rvdata.errors import ConfigError
from rvdata.synth import SynthConfig, generate_nuscenes

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("synth", help="generate a synthetic nuScenes-format dataset")
    p.add_argument("out", help="dataroot to create (must not hold a dataset of this version)")
    p.add_argument("--scenes", type=positive_int, default=3, help="number of scenes (default 3)")
    p.add_argument("--seconds", type=positive_float, default=10.0, help="annotated seconds per scene (default 10)")
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--sensor", default="hdl32", metavar="NAME|FILE",
                   help="sensor profile (`rvdata sensors` lists them) or a profile / vendor "
                        "calibration file; a vendor profile's MCAP logs are written as its ROS 2 "
                        "driver publishes them (ouster-ros, velodyne); default hdl32")
    p.add_argument("--sweep-hz", type=positive_float, default=20.0,
                   help="sweeps per second (default 20, as nuScenes; vendor drivers: 10)")
    p.add_argument("--columns", type=positive_int, default=None,
                   help="firings per turn (default: 1085 for hdl32, else the profile's width)")
    p.add_argument("--poses", choices=("tf", "odometry", "pose", "none"), default=None,
                   help="a vendor driver's log: poses on /tf, as nav_msgs/Odometry on /odom, as "
                        "the sensor's geometry_msgs/PoseStamped on /pose, or "
                        "none (default: tf; none for velodyne, whose driver records none)")
    p.add_argument("--version", choices=("v1.0-mini", "v1.0-trainval"), default="v1.0-mini")
    p.add_argument("--format", choices=("nuscenes", "mcap-foxglove", "mcap-ros2"), default="nuscenes",
                   dest="fmt", help="nuScenes tables, or one MCAP file per scene (Foxglove protobuf / ROS 2 CDR)")
    p.add_argument("--metadata-only", action="store_true",
                   help="write only the JSON tables (no ray casting, num_lidar_pts estimated)")
    p.set_defaults(func=_run)


def _config(args: argparse.Namespace) -> SynthConfig:
    return SynthConfig(seconds=args.seconds, seed=args.seed, sensor=args.sensor,
                       sweep_hz=args.sweep_hz, keyframe_every=max(1, round(args.sweep_hz / 2)),
                       firings_per_sweep=args.columns)


def _run(args: argparse.Namespace) -> int:
    if args.fmt.startswith("mcap-"):
        return _run_mcap(args)
    cfg = _config(args)
    if cfg.driver_name != "nuscenes":
        raise ConfigError(f"--sensor {args.sensor}: a vendor sensor's logs are MCAP as its driver "
                          "writes them (--format mcap-ros2); nuScenes tables take hdl32 or lidar64")
    if args.poses is not None:
        raise ConfigError("--poses applies to a vendor sensor's MCAP logs only")
    with Progress(args.scenes, unit="scene", desc="synth") as bar:
        summary = generate_nuscenes(
            args.out, scenes=args.scenes, version=args.version, config=cfg,
            write_points=not args.metadata_only, progress=lambda done, total: bar.set(done),
        )
    log.info(
        "wrote %s (%s): %d scenes, %d sweeps, %d keyframes, %d annotations, %d instances; max ego speed %s m/s",
        summary.dataroot, summary.version, len(summary.scene_names), summary.num_sweeps,
        summary.num_keyframes, summary.num_annotations, summary.num_instances,
        ", ".join(f"{v:.1f}" for v in summary.max_ego_speed_mps),
    )
    return 0


def _run_mcap(args: argparse.Namespace) -> int:
    from rvdata.synth.mcap_writer import generate_mcap

    if args.metadata_only:
        raise ConfigError("--metadata-only applies to --format nuscenes only")
    summary = generate_mcap(
        args.out, args.fmt.removeprefix("mcap-"), scenes=args.scenes, version=args.version,
        config=_config(args), poses=args.poses,
    )
    log.info("wrote %d %s MCAP files to %s: %d sweeps, %d boxes", len(summary.files),
             summary.flavour, summary.out_dir, summary.num_sweeps, summary.num_boxes)
    return 0
