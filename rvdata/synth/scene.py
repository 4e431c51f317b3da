"""Simulate one scene: the world, the sweep timeline, LiDAR scans and keyframe annotations.

The result (SimulatedScene) is everything a writer needs, in memory, independent of the
output format (nuScenes tables here; MCAP writers reuse it).

Notation: S: sweeps, M: annotations of a keyframe, A: actors, P: points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rvdata.geometry import SE3, quat_from_yaw, wrap_angle
from rvdata.geometry.boxes import points_in_boxes
from rvdata.sensors import SensorSpec, resolve_sensor
from rvdata.synth import lidar
from rvdata.synth.config import SynthConfig
from rvdata.synth.world import EGO_CENTER_X_M, EGO_SIZE_LWH_M, Actor, World, build_world

# nuScenes LIDAR_TOP calibrated_sensor (the same on every nuScenes car): 0.94 m ahead of the
# rear axle, 1.84 m up, sensor x to the ego's right and y forward (yaw about -90 deg).
LIDAR_TOP_TRANSLATION_M = (0.943713, 0.0, 1.84023)
LIDAR_TOP_ROTATION_WXYZ = (0.7077955119163518, -0.006492242056004365, 0.010646214713995808,
                           -0.7063073142877817)
BOX_BOTTOM_M = 0.1  # annotation boxes start 10 cm above ground
BODY_MARGIN_M = 0.1  # the ray-cast body is this much inside its annotation box
START_TIMESTAMP_US = 1_533_000_000_000_000
VISIBILITY_BINS = (0.4, 0.6, 0.8)  # -> visibility tokens "1".."4" (v0-40 ... v80-100)


@dataclass(frozen=True)
class SimSweep:
    """One LiDAR sweep. points_sensor is None for dropped sweeps and in metadata-only mode."""

    index: int
    timestamp_us: int
    global_SE3_ego: SE3
    ego_speed_mps: float
    is_keyframe: bool
    dropped: bool
    points_sensor: NDArray[np.float32] | None  # (P, 5) x, y, z, intensity, ring


@dataclass(frozen=True)
class KeyframeAnnotations:
    """Annotations of one keyframe: instance (M,) actor index, category and attribute names,
    center_global_m (M, 3), rotation_wxyz (M, 4), size_lwh_m (M, 3), num_lidar_pts (M,),
    visibility (M,) 1..4."""

    sweep_index: int
    instance: NDArray[np.int64]
    category: tuple[str, ...]
    attribute: tuple[str, ...]
    center_global_m: NDArray[np.float64]
    rotation_wxyz: NDArray[np.float64]
    size_lwh_m: NDArray[np.float64]
    num_lidar_pts: NDArray[np.int64]
    visibility: NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.instance)


@dataclass(frozen=True)
class SimulatedScene:
    scene_index: int
    config: SynthConfig
    sensor: SensorSpec
    profile: str
    ego_SE3_sensor: SE3
    sweeps: tuple[SimSweep, ...]
    keyframes: tuple[KeyframeAnnotations, ...]
    actors: tuple[Actor, ...]

    @property
    def keyframe_sweeps(self) -> tuple[int, ...]:
        return tuple(k.sweep_index for k in self.keyframes)

    @property
    def max_ego_speed_mps(self) -> float:
        return max(s.ego_speed_mps for s in self.sweeps)


def lidar_top_extrinsics() -> SE3:
    """ego_SE3_sensor of nuScenes' LIDAR_TOP."""
    return SE3.from_quaternion(LIDAR_TOP_ROTATION_WXYZ, LIDAR_TOP_TRANSLATION_M)


def beam_origin_shift(points: NDArray[np.float32], offset_m: float) -> NDArray[np.float32]:
    """Returns moved out by the beams' origin offset from the spin axis (Ouster's
    lidar_origin_to_beam_origin): each return's point + offset_m along its azimuth. The
    rays are cast from the axis; 1-3 cm change no hit that matters, the point's position
    relative to the frame origin is what a profile's beam_origin_m describes."""
    out = points.copy()
    rho = np.hypot(out[:, 0], out[:, 1])
    hit = rho > 0  # no-returns stay at their optical centre
    scale = (1.0 + offset_m / rho[hit]).astype(np.float32)
    out[hit, 0] *= scale
    out[hit, 1] *= scale
    return out


def roof_extrinsics() -> SE3:
    """ego_SE3_sensor of a vendor sensor on the roof: at LIDAR_TOP's place, x forward, z up."""
    return SE3(np.eye(3), np.array(LIDAR_TOP_TRANSLATION_M, np.float64))


def _timeline(scene_index: int, cfg: SynthConfig) -> tuple[NDArray[np.int64], NDArray[np.bool_], NDArray[np.bool_]]:
    """(S,) timestamps_us, is_keyframe, dropped."""
    rng = np.random.default_rng([cfg.seed, scene_index, 4])
    n = cfg.num_sweeps
    idx = np.arange(n)
    key = idx % cfg.keyframe_every == 0
    jitter = rng.integers(-cfg.timestamp_jitter_us, cfg.timestamp_jitter_us + 1, size=n)
    start = START_TIMESTAMP_US + scene_index * 3_600_000_000 + int(rng.integers(0, 10**9))
    ts = start + idx * cfg.sweep_period_us + np.where(key, 0, jitter)
    dropped = np.zeros(n, dtype=bool)
    candidates = np.flatnonzero(~key)
    n_drop = round(cfg.dropped_sweep_rate * len(candidates))
    if cfg.dropped_sweep_rate > 0 and len(candidates) >= 10:
        n_drop = max(1, n_drop)
    for c in rng.permutation(candidates):
        if dropped.sum() >= n_drop:
            break
        if not dropped[max(c - 1, 0): c + 2].any():
            dropped[c] = True
    return ts.astype(np.int64), key, dropped


def _interp_rows(t: NDArray[np.float64], grid: NDArray[np.float64], values: NDArray[np.float64]) -> NDArray[np.float64]:
    """values (..., T) on grid (T,) -> (..., len(t))."""
    flat = values.reshape(-1, values.shape[-1])
    out = np.stack([np.interp(t, grid, v) for v in flat]) if len(flat) else np.zeros((0, len(t)))
    return out.reshape((*values.shape[:-1], len(t)))


def _actor_boxes(world: World, xy: NDArray[np.float64], yaw: NDArray[np.float64]) -> NDArray[np.float64]:
    """Annotation boxes (A, 7) x, y, z, l, w, h, yaw of every actor at one time."""
    size = np.array([a.size_lwh_m for a in world.actors]).reshape(-1, 3)
    z = BOX_BOTTOM_M + 0.5 * size[:, 2]
    return np.column_stack([xy, z, size, wrap_angle(yaw)]) if len(size) else np.zeros((0, 7))


def _cast_boxes(world: World, boxes: NDArray[np.float64]) -> lidar.CastBoxes:
    """Ray-cast shapes: structures and actor bodies (cars get a narrower cabin on top)."""
    st = world.structures
    centers = [st.centers_m]
    halves = [st.half_sizes_m]
    yaws = [st.yaw_rad]
    refls = [st.reflectivity]
    owners = [np.full(len(st), lidar.STRUCTURE, dtype=np.int64)]
    m = BODY_MARGIN_M
    for a, actor in enumerate(world.actors):
        x, y, _, length, width, height, yaw = boxes[a]
        bottom = BOX_BOTTOM_M + (0.25 if actor.category.startswith("vehicle.") and "cycle" not in actor.category else 0.05)
        top = BOX_BOTTOM_M + height - m
        if actor.category in ("vehicle.car", "vehicle.emergency.police"):
            split = bottom + 0.55 * (top - bottom)
            parts = [
                (0.0, length - 2 * m, width - 2 * m, bottom, split),
                (-0.05 * length, 0.5 * length, width - 2 * m - 0.3, split, top),
            ]
        else:
            parts = [(0.0, length - 2 * m, width - 2 * m, bottom, top)]
        for dx, pl, pw, z0, z1 in parts:
            centers.append(np.array([[x + dx * np.cos(yaw), y + dx * np.sin(yaw), 0.5 * (z0 + z1)]]))
            halves.append(np.array([[0.5 * pl, 0.5 * pw, 0.5 * (z1 - z0)]]))
            yaws.append(np.array([yaw]))
            refls.append(np.array([actor.reflectivity]))
            owners.append(np.array([a], dtype=np.int64))
    return lidar.CastBoxes(np.concatenate(centers), np.concatenate(halves), np.concatenate(yaws),
                           np.concatenate(refls), np.concatenate(owners))


def laser_optics(cfg: SynthConfig, spec: SensorSpec) -> lidar.LaserOptics:
    """The simulated sensor's optical centres, firing count spread and azimuth jitter.

    nuScenes profiles: a calibration spread around the nominal beams (LaserOptics.spread).
    A vendor profile is the sensor's own calibration: its beams are exact, each starting at
    its beam_origin_z_m; an Ouster turns exactly ``width`` columns (no firing spread).
    """
    if cfg.driver_name == "nuscenes":
        return lidar.LaserOptics.spread(spec.height, cfg.optical_offset_m, cfg.elevation_error_deg,
                                        firing_spread=cfg.firing_spread,
                                        azimuth_jitter_steps=cfg.azimuth_jitter_steps)
    z = np.asarray(spec.beam_origin_z_m, np.float64) if spec.beam_origin_z_m else np.zeros(spec.height)
    return lidar.LaserOptics(
        optical_z_m=z, elevation_offset_rad=np.zeros(spec.height),
        firing_spread=0 if cfg.driver_name == "ouster" else cfg.firing_spread,
        azimuth_jitter_steps=cfg.azimuth_jitter_steps)


def ego_self_occlusion(spec: SensorSpec, ego_SE3_sensor: SE3,
                       optics: lidar.LaserOptics | None = None) -> lidar.SelfOcclusion:
    """The ego's body (ego frame, origin at the rear axle) as seen by the LiDAR: the lower body,
    then a cabin that narrows towards a rounded roof (three stacked boxes), so that the
    lowest beams see the ground in some directions as on nuScenes (18-55 % returns there)."""
    length, width, height = EGO_SIZE_LWH_M
    parts = (  # (centre x, half length, half width, z from, z to)
        (EGO_CENTER_X_M, 0.5 * length, 0.5 * width, 0.0, 1.0),
        (0.75, 2.0, 0.75, 1.0, 1.2),
        (0.75, 1.2, 0.68, 1.2, 1.45),
        (0.75, 0.6, 0.15, 1.45, height),
    )
    centers = np.array([[x, 0.0, 0.5 * (z0 + z1)] for x, _, _, z0, z1 in parts])
    halves = np.array([[hl, hw, 0.5 * (z1 - z0)] for _, hl, hw, z0, z1 in parts])
    return lidar.SelfOcclusion.of_body(spec, ego_SE3_sensor, centers, halves, optics=optics)


def _estimate_points(boxes: NDArray[np.float64], sensor_xyz: NDArray[np.float64], spec: SensorSpec,
                     firings: int) -> NDArray[np.int64]:
    """Cheap num_lidar_pts without ray casting: the box's angular footprint in beams x firings."""
    d = boxes[:, :2] - sensor_xyz[None, :2]
    dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1.0)
    bearing = np.arctan2(d[:, 1], d[:, 0])
    rel = boxes[:, 6] - bearing
    width = np.abs(boxes[:, 3] * np.sin(rel)) + np.abs(boxes[:, 4] * np.cos(rel))
    el = spec.elevations_rad
    top = np.arctan2(boxes[:, 2] + 0.5 * boxes[:, 5] - sensor_xyz[2], dist)
    bot = np.arctan2(boxes[:, 2] - 0.5 * boxes[:, 5] - sensor_xyz[2], dist)
    spacing = (el[0] - el[-1]) / max(len(el) - 1, 1)
    beams = np.clip(np.minimum(top, el[0]) - np.maximum(bot, el[-1]), 0.0, None) / spacing
    cols = (width / dist) / (2 * np.pi / firings)
    return np.round(0.7 * beams * cols).astype(np.int64)


def _visibility(fraction: NDArray[np.float64]) -> NDArray[np.int64]:
    return (np.searchsorted(np.array(VISIBILITY_BINS), fraction, side="right") + 1).astype(np.int64)


def _attribute(actor: Actor, speed_mps: float) -> str:
    if actor.category.startswith("human."):
        return "pedestrian.moving" if speed_mps > 0.2 else "pedestrian.standing"
    if "cycle" in actor.category:
        return "cycle.without_rider" if actor.behaviour == "parked" else "cycle.with_rider"
    if actor.behaviour == "parked":
        return "vehicle.parked"
    return "vehicle.moving" if speed_mps > 0.5 else "vehicle.stopped"


def simulate_scene(
    scene_index: int,
    seconds: float = 20.0,
    seed: int = 0,
    sensor: str = "hdl32",
    *,
    config: SynthConfig | None = None,
    cast_points: bool = True,
) -> SimulatedScene:
    """Simulate scene `scene_index` of the dataset made with `seed`.

    config overrides seconds / seed / sensor when given. cast_points=False skips the
    ray casting (points_sensor None, num_lidar_pts and visibility estimated).
    """
    cfg = config if config is not None else SynthConfig(seconds=seconds, seed=seed, sensor=sensor)  # type: ignore[arg-type]
    spec = resolve_sensor(cfg.sensor)
    firings = cfg.firings
    world = build_world(scene_index, cfg, with_structures=cast_points)
    ego_SE3_sensor = lidar_top_extrinsics() if cfg.driver_name == "nuscenes" else roof_extrinsics()
    ts, key, dropped = _timeline(scene_index, cfg)
    t_s = (ts - ts[0]) * 1e-6
    ego_x = np.interp(t_s, world.times_s, world.ego_xy_m[:, 0])
    ego_y = np.interp(t_s, world.times_s, world.ego_xy_m[:, 1])
    ego_yaw = np.interp(t_s, world.times_s, world.ego_yaw_rad)
    ego_v = np.interp(t_s, world.times_s, world.ego_speed_mps)
    a_x = _interp_rows(t_s, world.times_s, world.actor_xy_m[..., 0])
    a_y = _interp_rows(t_s, world.times_s, world.actor_xy_m[..., 1])
    a_yaw = _interp_rows(t_s, world.times_s, world.actor_yaw_rad)
    a_v = _interp_rows(t_s, world.times_s, world.actor_speed_mps)
    n_act = len(world.actors)
    optics = laser_optics(cfg, spec)
    body = ego_self_occlusion(spec, ego_SE3_sensor, optics) if cast_points else None

    sweeps: list[SimSweep] = []
    keyframe_data: list[tuple[int, NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]] = []
    for i in range(len(ts)):
        yaw = float(ego_yaw[i])
        g_ego = SE3(np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0, 0, 1.0]]),
                    np.array([ego_x[i], ego_y[i], 0.0]))
        points = None
        cast = cast_points and not dropped[i]
        if not (cast or key[i]):
            sweeps.append(SimSweep(i, int(ts[i]), g_ego, float(ego_v[i]), False, bool(dropped[i]), None))
            continue
        boxes = _actor_boxes(world, np.stack([a_x[:, i], a_y[:, i]], axis=-1), a_yaw[:, i])
        g_sensor = g_ego.compose(ego_SE3_sensor)
        if cast:
            rng = np.random.default_rng([cfg.seed, scene_index, 3, i])
            scan = lidar.cast(spec, firings, g_sensor, _cast_boxes(world, boxes), n_act, rng,
                              self_occlusion=body, max_range_m=cfg.max_range_m, range_noise_m=cfg.range_noise_m,
                              dropout_rate=cfg.dropout_rate, block_m=cfg.block_size_m, optics=optics)
            points = scan.points_sensor
            if spec.beam_origin_m and cfg.driver_name != "nuscenes":
                points = beam_origin_shift(points, spec.beam_origin_m)
        if key[i]:
            if points is not None:
                xyz_g = g_sensor.transform_points(points[:, :3].astype(np.float64))
                inside = points_in_boxes(xyz_g, boxes) if n_act else np.zeros(0, dtype=np.int64)
                npts = np.bincount(inside[inside >= 0], minlength=n_act)[:n_act].astype(np.int64)
                frac = scan.actor_returns / np.maximum(scan.actor_rays, 1)
            else:
                npts = _estimate_points(boxes, g_sensor.translation, spec, firings) if n_act else np.zeros(0, np.int64)
                dist = np.hypot(boxes[:, 0] - ego_x[i], boxes[:, 1] - ego_y[i])
                frac = np.clip(1.0 - dist / 100.0, 0.0, 1.0)
            keyframe_data.append((i, boxes, npts, frac))
        sweeps.append(SimSweep(i, int(ts[i]), g_ego, float(ego_v[i]), bool(key[i]), bool(dropped[i]), points))

    # which actors are annotated at which keyframe: a contiguous span per actor
    n_key = len(keyframe_data)
    seen = np.zeros((n_act, n_key), dtype=bool)
    for k, (i, boxes, npts, _) in enumerate(keyframe_data):
        dist = np.hypot(boxes[:, 0] - ego_x[i], boxes[:, 1] - ego_y[i])
        seen[:, k] = (dist <= cfg.annotation_range_m) & ((npts > 0) | (dist <= 30.0))
    span = np.zeros_like(seen)
    for a in range(n_act):
        ks = np.flatnonzero(seen[a])
        if ks.size:
            span[a, ks[0]: ks[-1] + 1] = True
    keyframes = []
    for k, (i, boxes, npts, frac) in enumerate(keyframe_data):
        sel = np.flatnonzero(span[:, k])
        b = boxes[sel]
        keyframes.append(KeyframeAnnotations(
            sweep_index=i,
            instance=sel.astype(np.int64),
            category=tuple(world.actors[a].category for a in sel),
            attribute=tuple(_attribute(world.actors[a], float(a_v[a, i])) for a in sel),
            center_global_m=b[:, 0:3].copy(),
            rotation_wxyz=quat_from_yaw(b[:, 6]).reshape(-1, 4),
            size_lwh_m=b[:, 3:6].copy(),
            num_lidar_pts=npts[sel],
            visibility=_visibility(frac[sel]),
        ))
    return SimulatedScene(scene_index, cfg, spec, world.profile, ego_SE3_sensor, tuple(sweeps),
                          tuple(keyframes), world.actors)
