"""`rvdata build mcap`: MCAP logs into an rvcache on the shared build machinery.

The planner is rvdata.sources.mcap.plan_mcap (driver: summaries and indexes only, /tf and
annotations decoded, point clouds never); workers read sweeps with read_mcap_sweep. Engines,
resume, failure isolation, progress and the report are pipelines.build.build_cache's.

One config file holds both tables: [build] (BuildConfig, as nuscenes.toml) and [mcap]
(McapSourceConfig: topics, frames, fields). Default: pipelines/configs/mcap-<flavour>.toml,
the flavour detected from the inputs' point cloud schemas unless given.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from pipelines.build import CONFIG_DIR, BuildOptions, build_cache, resolve_config
from pipelines.engines import EngineName
from pipelines.report import BuildReport
from rvdata.errors import ConfigError, InputError
from rvdata.plan import ScenePlan
from rvdata.sources.mcap import (
    Flavour,
    McapSourceConfig,
    detect_flavour,
    mcap_inputs,
    plan_mcap,
    read_mcap_sweep,
)
from rvdata.sources.mcap_config import parse_pose


def _detect(files: list[str]) -> Flavour:
    """The flavour of the first file that tells it (a broken file fails later, alone)."""
    first: InputError | None = None
    for path in files:
        try:
            return detect_flavour(path)
        except InputError as e:
            first = first or e
    raise ConfigError(f"cannot detect the MCAP flavour of any input ({first}); "
                      "pass --flavour or --config")


def build_mcap(
    inputs: Sequence[str | Path],
    *,
    out: str,
    flavour: Flavour | None = None,
    split: str | None = None,
    slice_s: float | None = None,
    lidar_topic: str | None = None,
    lidar_frame: str | None = None,
    map_frame: str | None = None,
    pose_topic: str | None = None,
    static_pose: str | None = None,
    num_sweeps: int | None = None,
    sensor: str | None = None,
    config_path: str | Path | None = None,
    seed: int | None = None,
    augmentations: int | None = None,
    engine: EngineName = "local",
    workers: int | None = None,
    ray_address: str | None = None,
    append: bool = False,
    force: bool = False,
    quiet: bool = False,
    break_lease: bool = False,
) -> BuildReport:
    """Build a cache from MCAP files / directories of them (what `rvdata build mcap` runs).

    The flags override the config file: ``lidar_topic`` / ``lidar_frame`` / ``map_frame`` /
    ``pose_topic`` the [mcap] keys of those names, ``static_pose`` ("identity", or
    "x,y,z,qw,qx,qy,qz", or 16 numbers of a row-major 4x4; rvdata.sources.mcap_config.
    parse_pose) [mcap] static_pose, ``num_sweeps`` / ``sensor`` (a profile name or file)
    [build] num_sweeps / sensor. Each sweep's rings are checked against the sensor's
    elevations as it is read (rvdata.sources.mcap.read_mcap_sweep). The [mcap] table
    (after the flags) is part of the cache's identity (rvcache.json
    ``config.source_config``): a rerun with other topics, fields or slices is refused."""
    options = BuildOptions(out=out, engine=engine, workers=workers, ray_address=ray_address,
                           append=append, force=force, quiet=quiet, break_lease=break_lease)
    files = mcap_inputs(inputs)
    if not files:
        raise ConfigError("--input: no MCAP files given")
    if config_path is None:
        if flavour is None:
            flavour = _detect(files)
        config_path = CONFIG_DIR / f"mcap-{flavour}.toml"
    config = resolve_config(config_path, seed=seed, augmentations=augmentations)
    if num_sweeps is not None:
        config = replace(config, num_sweeps=num_sweeps)
    if sensor is not None:
        config = config.with_sensor(sensor)
    source = McapSourceConfig.from_toml(config_path)
    if slice_s is not None:
        if not slice_s >= 0:
            raise ConfigError(f"--slice-s: expected seconds >= 0, got {slice_s}")
        source = replace(source, slice_s=slice_s)
    flags = {"lidar_topic": lidar_topic, "lidar_frame": lidar_frame, "map_frame": map_frame,
             "pose_topic": pose_topic}
    changes: dict[str, object] = {k: v for k, v in flags.items() if v is not None}
    if static_pose is not None:
        changes["static_pose"] = parse_pose(static_pose)
    if changes:
        source = replace(source, **changes)  # type: ignore[arg-type]
    if flavour is not None and source.flavour != flavour:
        raise ConfigError(f"{config_path}: [mcap] flavour is {source.flavour!r}, --flavour {flavour!r}")

    def planner(failures: list[InputError]) -> list[ScenePlan]:
        return plan_mcap(files, source, split=split, failures=failures, sensor=config.sensor_spec)

    return build_cache(planner, source=source.source, config=config, options=options,
                       read_sweep=read_mcap_sweep, source_config=source.to_dict())
