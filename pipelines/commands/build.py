"""`rvdata build SOURCE ...`: convert logs into an rvcache (pipelines/build.py does the work).

    rvdata build nuscenes --dataroot DIR --version v1.0-mini [--split mini_train | --scenes a,b]
        --out CACHE [--config pipelines/configs/nuscenes.toml] [--sensor NAME|FILE]
        [--augmentations N] [--seed S]
        [--workers N] [--engine local|ray] [--ray-address ADDR] [--append] [--force] [--quiet]
    rvdata build mcap --input FILE_OR_DIR... [--flavour foxglove|ros2] [--split NAME]
        [--lidar-topic T] [--lidar-frame F] [--map-frame F] [--num-sweeps K]
        [--pose-topic T | --static-pose [POSE]]
        --out CACHE [--config pipelines/configs/mcap-<flavour>.toml] [...the same options]

Exit codes: 0 every scene converted, 1 some scenes failed (see CACHE/build_report.json) or
the storage refused writes, 2 usage or config error (also: another build holds the cache's
lease), 3 unexpected error. Another source (``mcap``) adds its own sub-parser next to
``_add_nuscenes`` and reuses ``add_build_arguments`` and pipelines.build.build_cache.
"""

from __future__ import annotations

import argparse

from pipelines.commands.args import non_negative_float, non_negative_int, positive_int
from pipelines.engines import default_workers


def _scene_list(text: str) -> list[str]:
    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected a comma-separated list of scene names")
    return names


_positive_int = positive_int
_non_negative_int = non_negative_int


def add_build_arguments(p: argparse.ArgumentParser, *, default_config: str) -> None:
    """The options every source shares (output, config, engine, resume behaviour)."""
    p.add_argument("--out", required=True, help="cache folder or URL (s3://bucket/prefix)")
    p.add_argument("--config", default=None,
                   help=f"build config TOML (default pipelines/configs/{default_config})")
    p.add_argument("--augmentations", type=_non_negative_int, default=None,
                   help="augmented variants per frame besides the identity (default: config)")
    p.add_argument("--seed", type=_non_negative_int, default=None,
                   help="augmentation seed (default: config)")
    p.add_argument("--sensor", default=None, metavar="NAME|FILE",
                   help="sensor profile: a built-in name (`rvdata sensors`), a TOML profile, an Ouster "
                        "metadata .json or a Velodyne calibration .yaml (default: [build] sensor)")
    p.add_argument("--workers", type=_positive_int, default=None,
                   help=f"parallel tasks (default: the core count, {default_workers()} here)")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local process pool (default) or a Ray cluster")
    p.add_argument("--ray-address", default=None,
                   help="address of a running Ray cluster (default: start a local one)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--append", action="store_true",
                      help="add scenes to an existing cache, keeping its other parts")
    mode.add_argument("--force", action="store_true",
                      help="delete an existing cache at --out and rebuild it")
    p.add_argument("--break-lease", action="store_true",
                   help="take the cache's lease even if its holder looks alive (only when "
                        "you know that build is gone)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")


def _add_nuscenes(sources: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sources.add_parser("nuscenes", help="a nuScenes-format dataset (via nuscenes-devkit)")
    p.add_argument("--dataroot", required=True, help="folder holding the version folder")
    p.add_argument("--version", default="v1.0-mini", help="e.g. v1.0-mini, v1.0-trainval")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--split", default=None, help="mini_train, mini_val, train, val, ...")
    which.add_argument("--scenes", type=_scene_list, default=None,
                       help="comma-separated scene names")
    add_build_arguments(p, default_config="nuscenes.toml")
    p.set_defaults(func=_run_nuscenes)


def _run_nuscenes(args: argparse.Namespace) -> int:
    from pipelines.build import build_nuscenes

    report = build_nuscenes(
        args.dataroot, args.version, out=args.out, split=args.split, scenes=args.scenes,
        config_path=args.config, seed=args.seed, augmentations=args.augmentations, sensor=args.sensor,
        engine=args.engine, workers=args.workers, ray_address=args.ray_address,
        append=args.append, force=args.force, quiet=args.quiet, break_lease=args.break_lease,
    )
    return report.exit_code


def _add_mcap(sources: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sources.add_parser("mcap", help="MCAP logs (Foxglove protobuf or ROS 2 CDR), one file per scene")
    p.add_argument("--input", nargs="+", required=True, metavar="FILE_OR_DIR",
                   help="MCAP files and/or folders of *.mcap files")
    p.add_argument("--flavour", choices=("foxglove", "ros2"), default=None,
                   help="schema family (default: detected from the inputs' point cloud schemas)")
    p.add_argument("--split", default=None,
                   help="manifest split of every scene (default: the file's metadata, else [mcap] split)")
    p.add_argument("--slice-s", type=non_negative_float, default=None, metavar="SECONDS",
                   help="cut long logs into scenes of this many seconds (default: [mcap] slice_s)")
    p.add_argument("--lidar-topic", default=None, metavar="TOPIC",
                   help="the point cloud topic (default: [mcap] lidar_topic; `rvdata probe LOG`)")
    p.add_argument("--lidar-frame", default=None, metavar="FRAME",
                   help="the clouds' frame id (default: [mcap] lidar_frame)")
    p.add_argument("--map-frame", default=None, metavar="FRAME",
                   help="the fixed frame poses are in (default: [mcap] map_frame)")
    poses = p.add_mutually_exclusive_group()
    poses.add_argument("--pose-topic", default=None, metavar="TOPIC",
                       help="nav_msgs/msg/Odometry or geometry_msgs/msg/PoseStamped poses "
                            "besides /tf (default: [mcap] pose_topic)")
    poses.add_argument("--static-pose", nargs="?", const="identity", default=None, metavar="POSE",
                       help="a sensor standing still: 'identity' (no value) or x,y,z,qw,qx,qy,qz "
                            "or 16 numbers of a row-major 4x4 map_SE3_lidar")
    p.add_argument("--num-sweeps", type=_positive_int, default=None, metavar="K",
                   help="sweeps per frame (default: [build] num_sweeps)")
    add_build_arguments(p, default_config="mcap-<flavour>.toml")
    p.set_defaults(func=_run_mcap)


def _run_mcap(args: argparse.Namespace) -> int:
    from pipelines.build_mcap import build_mcap

    report = build_mcap(
        args.input, out=args.out, flavour=args.flavour, split=args.split, slice_s=args.slice_s,
        lidar_topic=args.lidar_topic, lidar_frame=args.lidar_frame, map_frame=args.map_frame,
        pose_topic=args.pose_topic, static_pose=args.static_pose, num_sweeps=args.num_sweeps,
        config_path=args.config, seed=args.seed, augmentations=args.augmentations, sensor=args.sensor,
        engine=args.engine, workers=args.workers, ray_address=args.ray_address,
        append=args.append, force=args.force, quiet=args.quiet, break_lease=args.break_lease,
    )
    return report.exit_code


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("build", help="convert LiDAR logs into an rvcache",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sources = p.add_subparsers(dest="source", required=True, metavar="SOURCE")
    _add_nuscenes(sources)
    _add_mcap(sources)
