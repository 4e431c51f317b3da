"""Units of the synthetic world: the ray caster, lane routes and the driver model."""

from __future__ import annotations

import numpy as np
import pytest

from rvdata.geometry import SE3
from rvdata.sensors import HDL32E
from rvdata.synth import lidar, roads
from rvdata.synth.config import SynthConfig
from rvdata.synth.motion import ACCEL_MPS2, BRAKE_MPS2, DriverPlan, drive
from rvdata.synth.scene import ego_self_occlusion, laser_optics, lidar_top_extrinsics

SENSOR_H_M = 1.84


def _boxes(rows: list[tuple[float, ...]]) -> lidar.CastBoxes:
    """rows of (cx, cy, cz, half_l, half_w, half_h, yaw, owner)."""
    a = np.array(rows, dtype=np.float64).reshape(-1, 8)
    return lidar.CastBoxes(a[:, 0:3], a[:, 3:6], a[:, 6], np.full(len(a), 0.5), a[:, 7].astype(np.int64))


def _cast(boxes: lidar.CastBoxes, num_actors: int = 0, occlusion: lidar.SelfOcclusion | None = None,
          seed: int = 0) -> lidar.Scan:
    pose = SE3(np.eye(3), np.array([0.0, 0.0, SENSOR_H_M]))  # level sensor at (0, 0, 1.84)
    return lidar.cast(HDL32E, 1086, pose, boxes, num_actors, np.random.default_rng(seed),
                      self_occlusion=occlusion, max_range_m=80.0, range_noise_m=0.0, dropout_rate=0.0,
                      block_m=100.0)


def test_every_firing_is_written_no_returns_at_the_origin() -> None:
    scan = _cast(_boxes([]))
    p = scan.points_sensor
    assert p.shape == (32 * 1086, 5)  # the ideal sensor: exactly the nominal firings
    np.testing.assert_array_equal(p[:, 4].reshape(1086, 32), np.tile(np.arange(32)[::-1], (1086, 1)))
    miss = ~scan.returned
    assert miss.sum() > 8 * 1086  # the upward beams see nothing
    np.testing.assert_array_equal(p[miss, :4], 0.0)  # ideal optics: the optical centre is the origin
    assert set(np.unique(scan.owner[miss])) == {lidar.NO_HIT}


def test_empty_world_gives_ground_rings_only() -> None:
    scan = _cast(_boxes([]))
    p = scan.points_sensor[scan.returned]
    np.testing.assert_allclose(p[:, 2], -SENSOR_H_M, atol=1e-4)  # every return is ground
    el = HDL32E.elevations_rad
    expect_rings = np.flatnonzero((el < 0) & (SENSOR_H_M / np.sin(-np.minimum(el, -1e-9)) <= 80.0))
    rings = np.unique(p[:, 4].astype(int))
    assert set(rings) == {31 - r for r in expect_rings}  # ring 0 is the lowest beam
    per_ring = np.bincount(p[:, 4].astype(int))
    r = np.linalg.norm(p[:, :3], axis=1)
    ground_range = SENSOR_H_M / np.sin(-HDL32E.elevations_rad[31 - rings])
    near, far = rings[ground_range < 15.0], rings[ground_range > 60.0]
    assert np.all(per_ring[near] >= 1080)  # dark, far returns drop out more often
    assert np.all(per_ring[far] < 0.8 * 1086)
    for ring in rings[:3]:
        e = el[31 - ring]
        np.testing.assert_allclose(r[p[:, 4] == ring], SENSOR_H_M / np.sin(-e), rtol=1e-6)


def test_a_wall_returns_its_face_and_hides_what_is_behind() -> None:
    # wall face at x = 10 (half depth 0.5 around x = 10.5); an actor box behind it at x = 20
    scan = _cast(_boxes([(10.5, 0.0, 2.0, 0.5, 3.0, 2.0, 0.0, lidar.STRUCTURE),
                         (20.5, 0.0, 1.0, 0.5, 1.0, 1.0, 0.0, 0)]), num_actors=1)
    p = scan.points_sensor
    on_wall = scan.owner == lidar.STRUCTURE
    assert np.all(scan.returned[on_wall])
    assert on_wall.sum() > 100
    np.testing.assert_allclose(p[on_wall, 0], 10.0, atol=1e-6)
    assert np.all(np.abs(p[on_wall, 1]) <= 3.0 + 1e-6)
    assert scan.actor_returns[0] == 0  # fully behind the wall
    assert scan.actor_rays[0] > 0  # but rays reach its volume if the wall were not there


def test_partly_hidden_actor_counts_rays_and_returns() -> None:
    scan = _cast(_boxes([(10.5, 1.5, 1.0, 0.5, 1.5, 1.0, 0.0, lidar.STRUCTURE),
                         (20.5, 0.0, 1.0, 0.5, 2.0, 1.0, 0.0, 0)]), num_actors=1)
    assert 0 < scan.actor_returns[0] < scan.actor_rays[0]
    assert scan.actor_returns[0] == int((scan.owner == 0).sum())  # no dropouts here


@pytest.mark.parametrize("yaw", [0.0, 0.3, np.pi / 2, -2.5])
def test_rotated_box_points_lie_on_its_surface(yaw: float) -> None:
    half = np.array([2.0, 1.0, 0.8])
    scan = _cast(_boxes([(8.0, -6.0, 0.9, *half, yaw, 0)]), num_actors=1)
    p = scan.points_sensor[scan.owner == 0, :3].astype(np.float64) + np.array([0.0, 0.0, SENSOR_H_M])
    assert len(p) > 20
    d = p - np.array([8.0, -6.0, 0.9])
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=-1)
    assert np.all(np.abs(local) <= half + 1e-4)
    on_face = np.min(np.abs(np.abs(local) - half), axis=1)
    assert on_face.max() < 1e-4


def test_self_occlusion_blocks_the_low_beams_and_never_leaves_ego_points() -> None:
    occ = ego_self_occlusion(HDL32E, lidar_top_extrinsics(), laser_optics(SynthConfig(), HDL32E))
    open_fraction = 1.0 - occ.blocked.mean(axis=1)
    assert np.all((open_fraction[-4:] > 0.2) & (open_fraction[-4:] < 0.5))  # the roof hides most
    assert np.all((open_fraction[-9:-4] > 0.4) & (open_fraction[-9:-4] < 0.65))  # ... then the cabin
    assert not occ.blocked[:21].any()  # upward and middle beams clear the body
    pose = SE3(np.eye(3), np.zeros(3)).compose(lidar_top_extrinsics())
    scan = lidar.cast(HDL32E, 1086, pose, _boxes([]), 0, np.random.default_rng(0), self_occlusion=occ,
                      max_range_m=80.0, range_noise_m=0.02, dropout_rate=0.02, block_m=100.0)
    xyz_ego = lidar_top_extrinsics().transform_points(scan.points_sensor[scan.returned, :3])
    assert np.all(np.hypot(xyz_ego[:, 0] - 1.1, xyz_ego[:, 1]) > 2.5)
    assert set(np.unique(scan.owner[~scan.returned])) == {lidar.NO_HIT, lidar.EGO}


def test_cast_is_deterministic_for_a_seed() -> None:
    b = _boxes([(10.5, 0.0, 2.0, 0.5, 3.0, 2.0, 0.0, lidar.STRUCTURE)])
    pose = SE3(np.eye(3), np.array([0.0, 0.0, SENSOR_H_M]))
    a1, a2, a3 = (lidar.cast(HDL32E, 1086, pose, b, 0, np.random.default_rng(s), self_occlusion=None,
                             max_range_m=80.0, range_noise_m=0.02, dropout_rate=0.02, block_m=100.0)
                  for s in (1, 1, 2))
    assert a1.points_sensor.tobytes() == a2.points_sensor.tobytes()
    assert a1.points_sensor.tobytes() != a3.points_sensor.tobytes()


@pytest.mark.parametrize("turn", ["left", "right", "straight"])
@pytest.mark.parametrize("offset", roads.LANE_OFFSETS_M)
def test_routes_follow_lane_centres_through_turns(turn: str, offset: float) -> None:
    start = roads.lane_point(np.array([30.0, 0.0]), 0, offset)  # heading +x on the road y = 0
    route = roads.build_route(start, 0, offset, 150.0, 100.0, np.random.default_rng(0),
                              p_left=0.0, p_right=0.0, first_turn=turn)
    step = np.diff(route.s_m)
    assert step.max() < 0.6
    assert np.abs(np.diff(route.heading_rad)).max() < 0.1  # smooth heading
    end_xy, end_h = route.pose_at(np.array([route.length_m]))
    turned = {"left": np.pi / 2, "right": -np.pi / 2, "straight": 0.0}[turn]
    assert end_h[0] == pytest.approx(turned, abs=1e-6)
    # after the turn the car is on a lane centre `offset` right of the new road's centre line
    d = roads.direction(round(turned / (np.pi / 2)) % 4)
    lateral = (end_xy[0] @ roads.left_of(d) + 50.0) % 100.0 - 50.0
    assert lateral == pytest.approx(-offset, abs=1e-6)
    assert route.curvature_per_m.max() == (0.0 if turn == "straight" else pytest.approx(
        1.0 / roads.turn_radius(offset, turn == "right")))


def test_driver_respects_limits_holds_and_stops() -> None:
    route = roads.build_route(np.array([0.0, -1.75]), 0, 1.75, 400.0, 100.0, np.random.default_rng(0),
                              p_left=0.0, p_right=0.0)
    times = np.arange(0.0, 20.0, 0.05)
    plans = [DriverPlan(15.0, 0.0, hold_until_s=2.0), DriverPlan(12.0, 12.0, stop_from_s=5.0, stop_to_s=12.0)]
    s, v = drive([route, route], plans, times)
    assert np.all(v[0, times < 2.0] == 0.0)
    assert v[0].max() == pytest.approx(15.0)
    accel = np.diff(v, axis=1) / 0.05
    assert accel.max() <= ACCEL_MPS2 + 1e-9
    assert accel.min() >= -BRAKE_MPS2 - 1e-9
    assert np.all(np.diff(s, axis=1) >= 0)
    assert np.any(v[1, (times > 5.0) & (times < 12.0)] == 0.0)  # came to a halt in the window
    assert v[1, -1] == pytest.approx(12.0)


def test_traffic_never_overlaps_itself_or_the_ego() -> None:
    from shapely.geometry import Polygon

    from rvdata.geometry import boxes_bev_polygons
    from rvdata.synth import simulate_scene
    from rvdata.synth.world import EGO_CENTER_X_M, EGO_SIZE_LWH_M

    for scene in range(3):
        sim = simulate_scene(scene, seconds=8.0, seed=1, cast_points=False)
        for kf in sim.keyframes:
            pose = sim.sweeps[kf.sweep_index].global_SE3_ego
            ego_c = pose.transform_points(np.array([[EGO_CENTER_X_M, 0.0, 0.0]]))[0]
            ego_yaw = np.arctan2(pose.rotation[1, 0], pose.rotation[0, 0])
            yaw = 2.0 * np.arctan2(kf.rotation_wxyz[:, 3], kf.rotation_wxyz[:, 0])
            bev = np.column_stack([kf.center_global_m[:, :2], kf.size_lwh_m[:, :2], yaw])
            bev = np.vstack([bev, [ego_c[0], ego_c[1], EGO_SIZE_LWH_M[0], EGO_SIZE_LWH_M[1], ego_yaw]])
            polys = [Polygon(p) for p in boxes_bev_polygons(bev)]
            for i in range(len(polys)):
                for j in range(i + 1, len(polys)):
                    assert polys[i].intersection(polys[j]).area < 1e-6, (scene, kf.sweep_index, i, j)
