"""Test factories: hand-made sweeps, boxes and Frames with a known world behind them.

A tiny ray caster stands in for a LiDAR: H beams (the spec's elevations) x F firings from
the sensor pose, hitting the ground (z = 0), oriented boxes (vehicles, labelled) and two
long buildings along the road (not labelled). The ego drives along +x; sweeps are 0.1 s
apart and sweep index i is the i-th sweep of the scene, so consecutive frames share sweeps.

Notation: K: sweeps of a frame, M: boxes, F: firings, N: points, T = 6 future steps.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from rvdata.frames import Frame, Labels
from rvdata.geometry import SE3
from rvdata.geometry.rotation import wrap_angle
from rvdata.sensors import HDL32E, SensorSpec

SWEEP_DT_S = 0.1
SENSOR_HEIGHT_M = 1.8
CAR_LWH_M = (4.5, 1.9, 1.6)
BUILDINGS = np.array(  # (2, 7) world boxes: long walls 16 m left and right of the road
    [[0.0, 16.0, 5.0, 400.0, 2.0, 10.0, 0.0], [0.0, -16.0, 5.0, 400.0, 2.0, 10.0, 0.0]]
)


def make_boxes(n: int = 3, *, seed: int = 0, max_dist_m: float = 30.0) -> NDArray[np.float64]:
    """(n, 7) car-sized boxes standing on the ground, 5..max_dist_m from the origin."""
    rng = np.random.default_rng(seed)
    d = rng.uniform(5.0, max_dist_m, n)
    a = rng.uniform(-np.pi, np.pi, n)
    length, width, height = CAR_LWH_M
    return np.stack(
        [d * np.cos(a), np.clip(d * np.sin(a), -12, 12), np.full(n, height / 2), np.full(n, length),
         np.full(n, width), np.full(n, height), rng.uniform(-np.pi, np.pi, n)],
        axis=-1,
    )


def pose(x_m: float, y_m: float = 0.0, yaw_rad: float = 0.0, z_m: float = SENSOR_HEIGHT_M) -> NDArray[np.float64]:
    """(4, 4) world_SE3_sensor."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    m = np.eye(4)
    m[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    m[:3, 3] = [x_m, y_m, z_m]
    return m


def _ray_box_t(origin: NDArray, dirs: NDArray, box: NDArray) -> NDArray[np.float64]:
    """(3,), (R, 3), (7,) -> (R,) entry distance along each ray, inf on a miss."""
    c, s = np.cos(box[6]), np.sin(box[6])
    rot_T = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    o = rot_T @ (origin - box[:3])
    d = dirs @ rot_T.T
    half = box[3:6] / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o) / d
        t2 = (half - o) / d
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (t_near <= t_far) & (t_far > 0) & (t_near > 0)
    return np.where(hit, t_near, np.inf)


def cast_sweep(
    world_SE3_sensor: NDArray[np.float64],
    boxes_world: NDArray[np.float64],
    *,
    spec: SensorSpec = HDL32E,
    firings: int = 1086,
    max_range_m: float = 80.0,
    range_noise_m: float = 0.01,
    nonfinite_rows: int = 0,
    seed: int = 0,
) -> NDArray[np.float32]:
    """(N, 5) float32 (x, y, z, intensity, ring) in the sensor frame; ring 0 = lowest beam."""
    rng = np.random.default_rng(seed)
    el = spec.elevations_rad + rng.normal(0, 0.0005, spec.height)  # (H,) with calibration noise
    az = rng.uniform(-np.pi, np.pi) + 2 * np.pi * np.arange(firings) / firings  # (F,)
    dirs = np.stack(
        np.broadcast_arrays(np.cos(el)[:, None] * np.cos(az), np.cos(el)[:, None] * np.sin(az),
                            np.sin(el)[:, None]),
        axis=-1,
    ).reshape(-1, 3)  # (H*F, 3) sensor frame
    ring = np.repeat(np.arange(spec.height)[::-1], firings)
    rot, origin = world_SE3_sensor[:3, :3], world_SE3_sensor[:3, 3]
    dirs_w = dirs @ rot.T
    with np.errstate(divide="ignore"):
        t = np.where(dirs_w[:, 2] < -1e-9, -origin[2] / dirs_w[:, 2], np.inf)
    for box in np.concatenate([np.asarray(boxes_world).reshape(-1, 7), BUILDINGS]):
        t = np.minimum(t, _ray_box_t(origin, dirs_w, box))
    hit = t <= max_range_m
    r = t[hit] + rng.normal(0, range_noise_m, int(hit.sum()))
    pts = np.zeros((int(hit.sum()), 5), np.float32)
    pts[:, :3] = dirs[hit] * r[:, None]
    pts[:, 3] = rng.uniform(0, 100, len(r)).round()
    pts[:, 4] = ring[hit]
    if nonfinite_rows:
        rows = rng.choice(len(pts), nonfinite_rows, replace=False)
        pts[rows, rng.integers(0, 3, nonfinite_rows)] = rng.choice([np.nan, np.inf, -np.inf], nonfinite_rows)
    return pts


def boxes_at(boxes_world: NDArray, velocities_mps: NDArray, t_s: float) -> NDArray[np.float64]:
    """(M, 7) world boxes moved at constant velocity (M, 2) for t_s."""
    b = np.array(boxes_world, dtype=np.float64, copy=True).reshape(-1, 7)
    b[:, :2] += np.asarray(velocities_mps).reshape(-1, 2) * t_s
    return b


def _labels(boxes_world: NDArray, velocities: NDArray, t0_s: float, world_SE3_current: NDArray) -> Labels:
    current_SE3_world = SE3.from_matrix(world_SE3_current).inverse()
    yaw_off = float(np.arctan2(current_SE3_world.rotation[1, 0], current_SE3_world.rotation[0, 0]))
    m = len(boxes_world)
    out = np.zeros((m, 7, 7), np.float32)
    for j in range(7):
        b = boxes_at(boxes_world, velocities, t0_s + 0.5 * j)
        b[:, :3] = current_SE3_world.transform_points(b[:, :3])
        b[:, 6] = wrap_angle(b[:, 6] + yaw_off)
        out[:, j] = b
    return Labels(
        boxes=out,
        box_valid=np.ones((m, 7), bool),
        box_class=np.ones(m, np.uint8),
        box_id=np.array([f"obj-{i}" for i in range(m)], dtype=object),
    )


def make_frames(
    num_frames: int = 1,
    *,
    num_sweeps: int = 5,
    speed_mps: float = 10.0,
    yaw_rate_rps: float = 0.0,
    boxes_world: NDArray | None = None,
    num_boxes: int = 3,
    box_speed_mps: float = 5.0,
    spec: SensorSpec = HDL32E,
    firings: int = 1086,
    num_points: int | None = None,
    nonfinite_rows: int = 0,
    scene: str = "scene-test",
    seed: int = 0,
) -> list[Frame]:
    """Consecutive frames of one scene; frame f uses sweeps f .. f + num_sweeps - 1.

    ``num_points`` (about: rays that hit nothing give no point) overrides ``firings``.
    """
    rng = np.random.default_rng(seed)
    if num_points is not None:
        firings = max(1, -(-num_points // spec.height))
    boxes = make_boxes(num_boxes, seed=seed) if boxes_world is None else np.asarray(boxes_world, float).reshape(-1, 7)
    vel = rng.normal(0, 1, (len(boxes), 2))
    vel *= box_speed_mps / np.maximum(np.linalg.norm(vel, axis=1, keepdims=True), 1e-9)
    num_total = num_frames + num_sweeps - 1
    times = SWEEP_DT_S * np.arange(num_total)
    yaws = yaw_rate_rps * times
    if yaw_rate_rps == 0:
        xs, ys = speed_mps * times, np.zeros(num_total)
    else:
        radius = speed_mps / yaw_rate_rps
        xs, ys = radius * np.sin(yaws), radius * (1 - np.cos(yaws))
    world_SE3_sensor = np.stack([pose(x, y, a) for x, y, a in zip(xs, ys, yaws, strict=True)])
    sweeps = []
    for i in range(num_total):
        pts = cast_sweep(world_SE3_sensor[i], boxes_at(boxes, vel, times[i]), spec=spec, firings=firings,
                         nonfinite_rows=nonfinite_rows, seed=seed * 1000 + i)
        pts.setflags(write=False)
        sweeps.append(pts)
    frames = []
    for f in range(num_frames):
        idx = tuple(range(f, f + num_sweeps))
        c = idx[-1]
        current_SE3_world = np.linalg.inv(world_SE3_sensor[c])
        poses = current_SE3_world[None] @ world_SE3_sensor[list(idx)]
        poses[-1] = np.eye(4)
        frames.append(
            Frame(
                scene=scene,
                log="log-test",
                split="train",
                source="nuscenes",
                source_frame_id=f"token-{c}",
                timestamp_us=round(float(times[c]) * 1e6),
                is_keyframe=c % 5 == 0,
                sweep_indices=idx,
                points_sensor=tuple(sweeps[i] for i in idx),
                sweep_timestamps_us=np.round(times[list(idx)] * 1e6).astype(np.int64),
                current_SE3_sensor=poses,
                labels=_labels(boxes, vel, times[c], world_SE3_sensor[c]),
                ego_speed_mps=float(speed_mps),
                augmentation=np.zeros(4),
            )
        )
    return frames


def make_frame(**kwargs: object) -> Frame:
    """One frame (see make_frames for the keyword arguments)."""
    return make_frames(1, **kwargs)[0]  # type: ignore[arg-type]


def frame_from_points(
    points_sensor: list[NDArray] | tuple[NDArray, ...],
    current_SE3_sensor: NDArray,
    *,
    boxes: NDArray | None = None,
    scene: str = "scene-hand",
    sweep_indices: tuple[int, ...] | None = None,
) -> Frame:
    """A frame from hand-made sweeps: K arrays of (N_k, 3 or 5) points and (K, 4, 4) poses.
    (N_k, 3) points get intensity 0 and ring NaN (no laser recorded: nearest-elevation rows)."""
    k = len(points_sensor)
    pts = []
    for p in points_sensor:
        p = np.asarray(p, np.float32)
        if p.shape[1] == 3:
            p = np.concatenate([p, np.zeros((len(p), 1), np.float32), np.full((len(p), 1), np.nan, np.float32)],
                               axis=1)
        pts.append(p)
    b = np.zeros((0, 7)) if boxes is None else np.asarray(boxes, float).reshape(-1, 7)
    m = len(b)
    return Frame(
        scene=scene, log="log-hand", split="train", source="nuscenes", source_frame_id="hand",
        timestamp_us=100_000 * (k - 1), is_keyframe=True,
        sweep_indices=tuple(range(k)) if sweep_indices is None else sweep_indices,
        points_sensor=tuple(pts),
        sweep_timestamps_us=100_000 * np.arange(k, dtype=np.int64),
        current_SE3_sensor=np.asarray(current_SE3_sensor, np.float64),
        labels=Labels(
            boxes=np.repeat(b[:, None, :], 7, axis=1).astype(np.float32),
            box_valid=np.ones((m, 7), bool),
            box_class=np.ones(m, np.uint8),
            box_id=np.array([f"hand-{i}" for i in range(m)], dtype=object),
        ),
        ego_speed_mps=0.0,
        augmentation=np.zeros(4),
    )
