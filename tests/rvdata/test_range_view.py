"""rvdata.range_view: samples from frames.

Hand-built sweeps with a known answer (a wall seen from two viewpoints), then properties on
frames of the synthetic nuScenes dataset (real devkit planning, real .pcd.bin files) and of
the ray-cast factories: canonical points equal raw points, warps equal projecting moved
points, shared work changes nothing, labels equal brute force.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rvdata.augment import augment_frame, augmentation_matrix
from rvdata.config import BuildConfig
from rvdata.contract import check_sample
from rvdata.derive import STORED_KEYS, derive_sample, spherical_to_xyz, split_sample
from rvdata.errors import InputError
from rvdata.geometry.boxes import points_in_boxes, points_in_boxes_mask
from rvdata.projection import project, project_winners
from rvdata.range_view import SampleBuilder, count_points_in_boxes, laser_rows
from rvdata.sensors import HDL32E
from rvdata.warp_stats import sample_warp_loss
from tests.factories import frame_from_points, make_boxes, make_frames

# Hand-built sweeps below use a 1024-column spec whose cell losers are dropped (their answers
# are worked out for that rule); the synthetic frames use the hdl32 profile itself.
HAND = dataclasses.replace(HDL32E, width=1024, native_collisions="drop")
H, W = HAND.shape
STEP = 2 * np.pi / W


def _translation(x: float) -> np.ndarray:
    m = np.eye(4)
    m[0, 3] = x
    return m


def _wall_points(distance_m: float, offsets: range) -> np.ndarray:
    """Points on the wall x = distance_m (sensor frame), z = 0, one at the centre direction of
    each column 512 + m of beam row 8 (elevation +0.0033 deg, the nearest beam to 0)."""
    theta = (np.array(list(offsets)) + 0.5) * STEP
    return np.stack([np.full(len(theta), distance_m), distance_m * np.tan(theta), np.zeros(len(theta))], 1)


def _two_sweep_builder() -> SampleBuilder:
    return SampleBuilder(BuildConfig(num_sweeps=2), spec=HAND)


def _cells(sample, key, k=0):
    a = sample[key][k]
    rows, cols = np.nonzero(a >= 0)
    return {(int(r), int(c)): int(a[r, c]) for r, c in zip(rows, cols, strict=True)}


def test_wall_moving_away_collides_in_pairs():
    """Sweep 0 is 5 m from the wall, current 10 m: angles halve, so the points of columns
    512+2j and 512+2j+1 land in column 512+j of current; the one nearer the wall's foot
    (smaller |y|, so smaller range) wins; the other is lost to the collision."""
    offsets = range(-10, 10)
    wall0 = _wall_points(5.0, offsets)
    poses = np.stack([_translation(5.0), np.eye(4)])  # sweep 0's sensor sits 5 m closer to the wall
    frame = frame_from_points([wall0, _wall_points(10.0, range(-3, 3))], poses)
    s = _two_sweep_builder().build(frame)
    check_sample(s, K=2, H=H, W=W)
    assert _cells(s, "point_index", 0) == {(8, 512 + m): i for i, m in enumerate(offsets)}
    expected = {}
    for j in range(-5, 5):
        m = 2 * j if j >= 0 else 2 * j + 1  # the member of the pair with the smaller |theta|
        expected[(8, 512 + j)] = 8 * W + 512 + m
    assert _cells(s, "warp_index") == expected
    np.testing.assert_array_equal(s["current_index"], s["warp_index"])  # K = 2: next sweep is current
    loss = sample_warp_loss(s, HDL32E)
    assert loss.incremental_lost[0] == 10  # half of the 20 points
    assert loss.incremental_lost_fov[0] == 0


def test_wall_moving_closer_spreads_without_loss():
    """Sweep 0 is 10 m from the wall, current 4 m: angles grow 2.5x, so the point of column
    512 + m lands in column 512 + floor(2.5 (m + 0.5)): every point survives and the columns
    between stay empty (the gaps of the paper's Fig. 2)."""
    offsets = range(-6, 6)
    poses = np.stack([_translation(-6.0), np.eye(4)])
    frame = frame_from_points([_wall_points(10.0, offsets), np.zeros((0, 3))], poses)
    s = _two_sweep_builder().build(frame)
    expected = {(8, 512 + int(np.floor(2.5 * (m + 0.5)))): 8 * W + 512 + m for m in offsets}
    assert _cells(s, "warp_index") == expected
    assert not s["valid"][1].any()  # empty current sweep
    assert np.all(s["warp_offset"] == 0)  # no point of current to compare with
    assert sample_warp_loss(s, HDL32E).incremental_lost[0] == 0


def test_occlusion_and_range_limits():
    """A pole in front of the wall hides a wall point in sweep 0's own image. After moving
    1 m forward, a point 1.5 m ahead is 0.5 m away: closer than min_range_m, it is lost; the
    pole (now 4 m away) swings out by 5/4 and takes the cell of the wall point of column 515."""
    wall0 = _wall_points(10.0, range(0, 4))  # indices 0..3: columns 512..515 at 10 m
    pole = wall0[2] * 0.5  # index 4: 5 m along the direction of column 514
    extra = np.array([[1.5, 0.0, 0.0], [0.6, 0.03, 0.0]])  # 5: column 512 at 1.5 m; 6: 0.6 m, dropped
    points = np.concatenate([wall0, pole[None], extra])
    frame = frame_from_points([points, np.zeros((0, 3))], np.stack([np.eye(4), np.eye(4)]))
    s = _two_sweep_builder().build(frame)
    native = _cells(s, "point_index", 0)
    assert native == {(8, 512): 5, (8, 513): 1, (8, 514): 4, (8, 515): 3}
    # identity move: each cell maps onto itself
    assert _cells(s, "warp_index") == {cell: cell[0] * W + cell[1] for cell in native}

    shifted = dataclasses.replace(frame, current_SE3_sensor=np.stack([_translation(-1.0), np.eye(4)]))
    moved = _cells(_two_sweep_builder().build(shifted), "warp_index")
    assert moved == {(8, 513): 8 * W + 513, (8, 515): 8 * W + 514}
    loss = sample_warp_loss(_two_sweep_builder().build(shifted), HDL32E)
    assert (loss.incremental_lost[0], loss.incremental_lost_fov[0]) == (2, 1)  # 1 collision, 1 range


# --- properties on realistic frames ---------------------------------------------------------


@pytest.fixture(scope="module")
def synthetic_frames(tiny_nuscenes):
    """The first 7 frames of the first synthetic scene (5 sweeps each, sharing sweeps)."""
    from rvdata.frames import assemble_frames
    from rvdata.sources.nuscenes import plan_nuscenes

    plan = plan_nuscenes(tiny_nuscenes.dataroot, tiny_nuscenes.version)[0]
    frames = []
    for f in assemble_frames(plan, BuildConfig()):
        frames.append(f)
        if len(frames) == 7:
            break
    assert len(frames) == 7
    return frames


@pytest.fixture(scope="module")
def synthetic_samples(synthetic_frames):
    builder = SampleBuilder(BuildConfig())
    samples = [builder.build(f) for f in synthetic_frames]
    return builder, samples


@pytest.fixture(scope="module")
def factory_frames():
    return make_frames(3, num_boxes=5, nonfinite_rows=20, speed_mps=12.0, yaw_rate_rps=0.3, seed=4)


def _canonical_xyz(sample) -> np.ndarray:
    f = sample["features"]
    return spherical_to_xyz(f[:, 0], f[:, 1], f[:, 5]).reshape(len(f), -1, 3)  # (K, P, 3)


def test_samples_follow_the_contract(synthetic_samples, synthetic_frames):
    _, samples = synthetic_samples
    for s, f in zip(samples, synthetic_frames, strict=True):
        check_sample(s, K=5, H=HDL32E.height, W=HDL32E.width)
        np.testing.assert_array_equal(s["current_SE3_sensor"], f.current_SE3_sensor)
        np.testing.assert_array_equal(s["sweep_timestamps_us"], f.sweep_timestamps_us)
        assert s["valid"].reshape(5, -1).sum(axis=1).min() > 10_000
        assert np.all(s["augmentation"] == 0)


def test_sample_is_a_function_of_its_stored_arrays(synthetic_samples):
    """What the cache stores, run through derive_sample, gives back the same sample."""
    _, samples = synthetic_samples
    s = samples[-1]
    stored = {k: np.array(v, copy=True) for k, v in split_sample(s).items()}
    assert set(stored) == set(STORED_KEYS)
    again = derive_sample(stored)
    for key, value in s.items():
        np.testing.assert_array_equal(again[key], value, err_msg=key)


@pytest.mark.parametrize("source", ["synthetic", "factory"])
def test_cell_points_are_raw_points(source, synthetic_frames, synthetic_samples, factory_frames):
    """Each valid cell's canonical point is the raw point it names (within 1 mm), its range
    is |p| in float32, and no non-finite row ever wins."""
    if source == "synthetic":
        frame, s = synthetic_frames[-1], synthetic_samples[1][-1]
    else:
        frame = factory_frames[-1]
        s = SampleBuilder(BuildConfig()).build(frame)
    xyz = _canonical_xyz(s)
    for k in range(5):
        pi = s["point_index"][k].ravel()
        v = pi >= 0
        raw = np.asarray(frame.points_sensor[k], np.float64)[pi[v]]
        assert np.all(np.isfinite(raw))
        err = np.linalg.norm(xyz[k][v] - raw[:, :3], axis=1)
        assert err.max() < 1e-3
        np.testing.assert_array_equal(
            s["features"][k, 0].ravel()[v], np.linalg.norm(raw[:, :3], axis=1).astype(np.float32)
        )
        np.testing.assert_array_equal(s["features"][k, 2].ravel()[v], raw[:, 3].astype(np.float32))
        # every cell holds the nearest of the raw points that project there (laser rows,
        # losers in the nearest free column of their row)
        wins = project_winners(frame.points_sensor[k], HDL32E, rows=laser_rows(frame.points_sensor[k], HDL32E),
                               ordered=True)
        np.testing.assert_array_equal(wins.paint(wins.winners, np.int32, -1), pi)


def _moved_index(sample, k: int, dst: int) -> np.ndarray:
    """Independent statement of the warp rule: move sweep k's canonical points into dst's
    frame (float32, derive's order), project, name the source cells."""
    xyz = _canonical_xyz(sample)
    poses = sample["current_SE3_sensor"]
    inv = np.linalg.inv(poses)
    m = (inv[dst] @ poses[k]).astype(np.float32)
    cells = np.flatnonzero(sample["valid"][k].ravel())
    p = xyz[k][cells]
    moved = np.stack([m[c, 0] * p[:, 0] + m[c, 1] * p[:, 1] + m[c, 2] * p[:, 2] + m[c, 3] for c in range(3)], 1)
    img = project(moved, HDL32E)
    return np.where(img.point_index >= 0, cells[np.maximum(img.point_index, 0)], -1)


def test_warp_index_equals_projecting_moved_points(synthetic_samples, factory_frames):
    _, samples = synthetic_samples
    factory = SampleBuilder(BuildConfig()).build(factory_frames[-1])
    for s in (samples[0], samples[-1], factory):
        for k in range(4):
            np.testing.assert_array_equal(s["warp_index"][k], _moved_index(s, k, k + 1), err_msg=f"warp {k}")
            np.testing.assert_array_equal(s["current_index"][k], _moved_index(s, k, 4), err_msg=f"current {k}")
        # offsets agree with the indices: the moved point minus the cell's point, rotated
        xyz = _canonical_xyz(s)
        idx = s["warp_index"][3].ravel()
        cells = np.flatnonzero((idx >= 0) & s["valid"][4].ravel())
        m = (np.linalg.inv(s["current_SE3_sensor"][4]) @ s["current_SE3_sensor"][3])
        d = xyz[3][idx[cells]] @ m[:3, :3].T + m[:3, 3] - xyz[4][cells]
        th = s["features"][4, 1].ravel()[cells]
        radial = np.cos(th) * d[:, 0] + np.sin(th) * d[:, 1]
        np.testing.assert_allclose(s["warp_offset"][3, 0].ravel()[cells], radial, atol=1e-4)


def test_shared_work_changes_nothing(synthetic_frames, synthetic_samples):
    builder, samples = synthetic_samples
    st = builder.stats
    # 7 frames whose sweeps overlap: 5 + 6 new native images would suffice, the rest reused
    assert st.native_computed + st.native_reused == 35
    assert st.native_reused >= 20
    assert st.warp_reused >= 15
    assert len(builder._shared.images) <= 2 * 5  # bounded
    alone = SampleBuilder(BuildConfig(), share_work=False)
    for f, s in zip(synthetic_frames[4:], samples[4:], strict=True):
        t = alone.build(f)
        for key in s:
            np.testing.assert_array_equal(s[key], t[key], err_msg=key)
    assert alone.stats.native_reused == 0


def test_changed_relative_pose_is_not_served_from_the_cache(factory_frames):
    builder = SampleBuilder(BuildConfig())
    f = factory_frames[0]
    builder.build(f)
    poses = f.current_SE3_sensor.copy()
    poses[0, 0, 3] += 0.3  # same sweep indices, different relative pose of sweep 0
    g = dataclasses.replace(f, current_SE3_sensor=poses)
    s = builder.build(g)
    assert builder.stats.warp_pose_mismatch == 1
    t = SampleBuilder(BuildConfig(), share_work=False).build(g)
    np.testing.assert_array_equal(s["warp_index"], t["warp_index"])


def test_cell_labels_and_box_points_equal_brute_force(synthetic_frames, synthetic_samples, factory_frames):
    _, samples = synthetic_samples
    pairs = [(synthetic_frames[i], samples[i]) for i in (0, 6)]
    # overlapping boxes: cells go to the first box, points count for both
    f = factory_frames[0]
    b = f.labels.boxes.copy()
    b[1] = b[0]
    b[1, :, 3] *= 0.5
    g = dataclasses.replace(f, labels=dataclasses.replace(f.labels, boxes=b))
    pairs.append((g, SampleBuilder(BuildConfig()).build(g)))
    total_labelled = 0
    for frame, s in pairs:
        boxes0 = frame.labels.boxes[:, 0].astype(np.float64)
        v = s["valid"][4].ravel()
        expect = np.full(HDL32E.height * HDL32E.width, -1)
        expect[v] = points_in_boxes(_canonical_xyz(s)[4][v], boxes0)
        np.testing.assert_array_equal(s["cell_instance"].ravel(), expect)
        cls = np.where(expect >= 0, frame.labels.box_class[np.maximum(expect, 0)], 0)
        np.testing.assert_array_equal(s["cell_class"].ravel(), cls)
        raw = np.asarray(frame.points_sensor[4], np.float64)
        finite = raw[np.isfinite(raw[:, :3]).all(axis=1), :3]
        np.testing.assert_array_equal(s["box_num_points"], points_in_boxes_mask(finite, boxes0).sum(axis=0))
        total_labelled += int((expect >= 0).sum())
    assert pairs[-1][1]["box_num_points"][1] > 0
    assert not np.any(pairs[-1][1]["cell_instance"] == 1)  # box 1 lies inside box 0
    assert total_labelled > 100


def test_count_points_in_boxes_edges_of_the_grid():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-80, 80, (30_000, 3)).astype(np.float32)
    pts[:, 2] /= 8
    pts[:5] = np.nan
    pts[5, 2] = np.inf
    boxes = np.concatenate([make_boxes(6, seed=1), [
        [-10.0, 0.8, 0.0, 4.0, 3.0, 4.0, 0.3],  # behind the sensor, across the azimuth seam
        [0.0, 0.0, 0.0, 3.0, 3.0, 60.0, 0.0],  # around the origin
        [63.0, -20.0, 0.0, 8.0, 6.0, 10.0, 0.7],  # reaching off the 2 m grid (|x| >= 64 m)
        [2.0, 2.0, 0.0, 4.0, 4.0, 4.0, 0.0],  # corners on grid bucket boundaries
    ]])
    pts[6:10] = [[0.0, 0.0, 0.0], [4.0, 4.0, 2.0], [4.0, 0.0, -2.0], [66.0, -20.0, 0.0]]  # exactly on faces
    expect = points_in_boxes_mask(pts[6:].astype(np.float64), boxes).sum(axis=0)
    np.testing.assert_array_equal(count_points_in_boxes(pts, boxes), expect)
    assert np.all(expect[-4:] > 0)


@pytest.mark.parametrize("source", ["synthetic", "factory"])
def test_augmented_variant(source, synthetic_frames, factory_frames):
    frame = synthetic_frames[-1] if source == "synthetic" else factory_frames[-1]
    a = np.array([0.7, -0.4, 0.1, np.deg2rad(30)])
    builder = SampleBuilder(BuildConfig())
    s0 = builder.build(frame)
    same = builder.build(augment_frame(frame, np.zeros(4)))
    for key in s0:
        np.testing.assert_array_equal(s0[key], same[key], err_msg=key)
    before = builder.stats.native_computed
    sa = builder.build(augment_frame(frame, a))
    assert builder.stats.native_computed == before + 5  # augmented sweeps are not shared
    check_sample(sa, K=5, H=HDL32E.height, W=HDL32E.width)
    np.testing.assert_array_equal(sa["augmentation"], a)
    np.testing.assert_array_equal(sa["current_SE3_sensor"], s0["current_SE3_sensor"])
    # boxes are A applied to variant 0's boxes
    A = augmentation_matrix(a)
    ok = s0["box_valid"]
    assert ok[:, 0].all()
    b0, ba = s0["boxes"][ok].astype(np.float64), sa["boxes"][ok]
    np.testing.assert_allclose(ba[:, :3], b0[:, :3] @ A[:3, :3].T + A[:3, 3], atol=1e-4)
    dyaw = (ba[:, 6] - b0[:, 6] - a[3] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(dyaw, 0, atol=1e-5)
    assert np.all(sa["boxes"][~ok] == 0)
    # cells hold the moved raw points: A . current_SE3_sensor_k . p in current
    xyz = _canonical_xyz(sa)
    for k in range(5):
        pi = sa["point_index"][k].ravel()
        v = pi >= 0
        raw = np.asarray(frame.points_sensor[k], np.float64)[pi[v], :3]
        b_k = np.linalg.inv(frame.current_SE3_sensor[k]) @ A @ frame.current_SE3_sensor[k]
        np.testing.assert_allclose(xyz[k][v], raw @ b_k[:3, :3].T + b_k[:3, 3], atol=1e-3)
    # labels were re-derived on the moved image (a real re-projection, not copied)
    assert (sa["cell_instance"] >= 0).sum() > 0
    np.testing.assert_array_equal(sa["box_num_points"], s0["box_num_points"])  # same points, same boxes


def test_loss_grows_with_ego_speed():
    fractions = []
    for speed in (0.0, 8.0, 20.0):
        s = SampleBuilder(BuildConfig()).build(make_frames(1, speed_mps=speed, seed=2)[0])
        loss = sample_warp_loss(s, HDL32E)
        fractions.append((loss.incremental_fraction, loss.current_fraction))
    inc, cur = np.array(fractions).T
    assert inc[0] < 0.01
    assert cur[0] < 0.01
    assert inc[0] < inc[1] < inc[2]
    assert cur[0] < cur[1] < cur[2]
    assert np.all(cur[1:] > inc[1:])  # warping straight into current loses more


def test_degenerate_frames():
    empty = frame_from_points([np.zeros((0, 3))] * 5, np.stack([np.eye(4)] * 5))
    s = SampleBuilder(BuildConfig(), spec=HAND).build(empty)
    check_sample(s, K=5, H=H, W=W)
    assert not s["valid"].any()
    assert np.all(s["warp_index"] == -1)
    assert len(s["boxes"]) == 0
    one = frame_from_points([np.array([[5.0, 0.0, 0.0]])] * 5, np.stack([np.eye(4)] * 5),
                            boxes=[[5.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    s = SampleBuilder(BuildConfig(), spec=HAND).build(one)
    assert s["valid"].sum() == 5
    assert s["box_num_points"].tolist() == [1]
    assert s["cell_instance"][8, 512] == 0
    assert s["cell_class"][8, 512] == 1
    assert s["warp_index"][0, 8, 512] == 8 * W + 512


def test_bad_frames_raise_input_error(factory_frames):
    f = factory_frames[0]
    builder = SampleBuilder(BuildConfig())
    with pytest.raises(InputError, match="expected 5 sweeps") as e:
        builder.build(dataclasses.replace(f, points_sensor=f.points_sensor[:4], sweep_indices=f.sweep_indices[:4]))
    assert e.value.scene == f.scene
    assert f.scene in str(e.value)
    bad = list(f.points_sensor)
    bad[2] = bad[2][:, :3]
    with pytest.raises(InputError, match=r"sweep 2 must be \(N, 5\) float32"):
        builder.build(dataclasses.replace(f, points_sensor=tuple(bad)))
    poses = f.current_SE3_sensor.copy()
    poses[1, 0, 0] = np.nan
    with pytest.raises(InputError, match="current_SE3_sensor"):
        builder.build(dataclasses.replace(f, current_SE3_sensor=poses))
    poses = f.current_SE3_sensor.copy()
    poses[2, :3, :3] *= 0.0  # singular
    with pytest.raises(InputError, match=r"current_SE3_sensor\[2\] is not a rigid transform"):
        builder.build(dataclasses.replace(f, current_SE3_sensor=poses))


def test_loss_by_speed_pools_and_prints():
    from rvdata.warp_stats import WarpLoss, loss_by_speed, markdown_table

    def loss(speed, src, inc, cur):
        a = np.array
        return WarpLoss(speed, a([src, src]), a([inc, inc]), a([0, 1]), a([cur, cur]), a([1, 1]))

    rows = loss_by_speed([loss(1.0, 100, 5, 10), loss(4.9, 100, 15, 30), loss(12.0, 50, 10, 25), loss(np.nan, 9, 9, 9)])
    assert [r.label for r in rows] == ["0-5", "5-10", "10-15", "15+"]
    assert [r.samples for r in rows] == [2, 0, 1, 0]
    assert rows[0].fraction(rows[0].incremental_lost) == pytest.approx(40 / 400)
    assert rows[0].fraction(rows[0].current_lost) == pytest.approx(80 / 400)
    assert rows[2].incremental_lost_fov == 1
    table = markdown_table(rows)
    assert "| 0-5 | 2 | 200 | 10.00% | 9.50% / 0.50% | 20.00% | 19.00% / 1.00% | 2.00x |" in table
    assert "| 5-10 | 0 |" in table
    with pytest.raises(ValueError, match="increasing"):
        loss_by_speed([], [0.0, 0.0])


def test_shared_work_is_bounded_and_follows_the_scene():
    a = make_frames(4, num_boxes=1, firings=300, scene="scene-a", seed=1)
    b = make_frames(2, num_boxes=1, firings=300, scene="scene-b", seed=2)
    builder = SampleBuilder(BuildConfig())
    for f in a:
        builder.build(f)
    assert builder.stats.native_computed == 5 + 3  # one new sweep per frame after the first
    assert {key[1] for key in builder._shared.images} == set(a[-1].sweep_indices)  # older sweeps evicted
    builder.build(b[0])
    assert {key[0] for key in builder._shared.images} == {"scene-b"}  # a new scene drops the old one
    assert {key[0] for key in builder._shared.warps} == {"scene-b"}
    builder.build(a[0])  # going back is correct, just not shared
    assert builder.stats.native_computed == 8 + 5 + 5


# ---------------------------------------------------------------- native rows and native loss


def _ringed(points_xyz: np.ndarray, rings: list[int]) -> np.ndarray:
    """(N, 3) -> (N, 5) with intensity 7 and the given rings."""
    p = np.zeros((len(points_xyz), 5), np.float32)
    p[:, :3] = points_xyz
    p[:, 3] = 7
    p[:, 4] = rings
    return p


def _toward(row_el_deg: float, col: int, r: float) -> np.ndarray:
    theta = (col + 0.5) * 2 * np.pi / W - np.pi
    phi = np.deg2rad(row_el_deg)
    return r * np.array([np.cos(phi) * np.cos(theta), np.cos(phi) * np.sin(theta), np.sin(phi)])


def test_native_rows_come_from_the_laser_moved_points_from_the_elevation():
    """A near point of laser ring 21 (row 10) seen at row 9's elevation (parallax) sits in row 10
    of its own image; augmented (moved) sweeps and warps use nearest elevation."""
    el = HDL32E.elevations_deg
    near = _toward(el[9] - 0.2, 600, 3.0)  # nearest elevation: row 9
    far = _toward(el[20], 300, 30.0)  # on its laser's nominal elevation
    sweep = _ringed(np.stack([near, far]), [31 - 10, 31 - 20])
    frame = frame_from_points([sweep, sweep], np.stack([np.eye(4), np.eye(4)]))
    builder = _two_sweep_builder()
    s = builder.build(frame)
    assert _cells(s, "point_index", 1) == {(10, 600): 0, (20, 300): 1}
    assert _cells(s, "warp_index") == {(9, 600): 10 * W + 600, (20, 300): 20 * W + 300}  # moved: elevation
    assert builder.stats.native_laser_rows == 4  # sweeps 0 and 1 (the same points)
    assert builder.stats.native_sweeps == 2
    moved = builder.build(augment_frame(frame, np.array([0.0, 0.0, 0.0, 1e-9])))
    assert _cells(moved, "point_index", 1) == {(9, 600): 0, (20, 300): 1}
    assert builder.stats.native_sweeps == 2  # augmented sweeps are not the sensor's images
    # without a recorded laser (ring NaN) the point takes the nearest elevation as well
    sweep[:, 4] = np.nan
    s = _two_sweep_builder().build(frame_from_points([sweep, sweep], np.stack([np.eye(4), np.eye(4)])))
    assert _cells(s, "point_index", 1) == {(9, 600): 0, (20, 300): 1}


@pytest.mark.parametrize("ring", [32.0, -1.0, 2.5, np.inf])
def test_a_bad_ring_is_an_input_error_naming_the_scene(ring):
    sweep = _ringed(np.stack([_toward(0.0, 10, 10.0), _toward(0.0, 20, 10.0)]), [23, 23])
    sweep[1, 4] = ring
    frame = frame_from_points([sweep, sweep], np.stack([np.eye(4), np.eye(4)]), scene="scene-ring")
    with pytest.raises(InputError, match=r"scene scene-ring: .*ring .* is not a laser of sensor 'hdl32' \(rings 0\.\.31"):
        _two_sweep_builder().build(frame)


def test_native_loss_accounts_for_every_point(synthetic_frames):
    """Every point of every distinct sweep is kept or dropped for one named reason; the synthetic
    sweeps (every firing written, each shot's timing jittered, laser rows, 1088 ordered
    columns) keep >= 99 % of their returns, >= 99.9 % in their laser's row as the points'
    own elevations confirm (each ring measured at its row's elevation)."""
    builder = SampleBuilder(BuildConfig())
    samples = [builder.build(f) for f in synthetic_frames]
    st = builder.stats
    distinct = {(f.scene, i) for f in synthetic_frames for i in f.sweep_indices}
    assert st.native_sweeps == len(distinct)
    dropped = st.native_dropped_nonfinite + st.native_dropped_too_close + st.native_dropped_out_of_fov
    assert st.native_kept + dropped + st.native_dropped_collision == st.native_points
    assert st.native_dropped_out_of_fov == 0  # every point has its laser
    assert st.native_laser_rows == st.native_kept
    assert st.native_moved_to_neighbour > 0
    assert st.native_worst_kept_fraction >= 0.99
    returns = st.native_points - st.native_dropped_nonfinite - st.native_dropped_too_close
    assert st.native_kept / returns >= 0.99
    assert st.native_laser_rows_verified >= 0.999 * st.native_kept
    assert st.native_rings_agree == st.native_rings_measured >= 30 * st.native_sweeps
    # the same sweeps with the ring order flipped fail, naming the ring and both elevations
    flipped = dataclasses.replace(HDL32E, ring_order="highest_first")
    with pytest.raises(InputError, match=r"ring \d+ does not fit sensor 'hdl32': its points' median elevation "
                                         r"is [-+]\d+\.\d\d deg, the profile's row for it [-+]\d+\.\d\d deg"):
        SampleBuilder(BuildConfig(), spec=flipped).build(synthetic_frames[0])
    s = samples[-1]
    for k in range(s["valid"].shape[0]):  # kept points sit in their laser's row
        pi = s["point_index"][k]
        rows = np.nonzero(pi >= 0)[0]
        ring = synthetic_frames[-1].points_sensor[k][pi[pi >= 0], 4]
        np.testing.assert_array_equal(rows, 31 - ring.astype(int))


def test_a_sweep_below_the_native_floor_fails_naming_the_figure_and_the_profile(synthetic_frames):
    """256 columns for a 1,085-firing sensor: the native image keeps about a quarter of each
    sweep, below the 95 % floor; a lower floor lets it through."""
    narrow = dataclasses.replace(HDL32E, width=256, native_collisions="drop")
    with pytest.raises(InputError, match=r"native image keeps \d+\.\d\d% of the points >= 1 m, below the floor "
                                         r"95% \(sensor 'hdl32', 32 x 256, native_collisions 'drop'\)"):
        SampleBuilder(BuildConfig(), spec=narrow).build(synthetic_frames[0])
    lenient = BuildConfig(native_min_kept_fraction=0.1)
    assert SampleBuilder(lenient, spec=narrow).build(synthetic_frames[0])["valid"].any()


def test_synthetic_sweeps_collide_as_real_ones_do(synthetic_frames):
    """Each shot's timing jitters (rvdata.synth.lidar): on these sweeps the neighbour rule
    keeps about what it keeps on real nuScenes sweeps (97.8 %), the ordered rule every point."""
    kept = {}
    for rule in ("drop", "neighbour", "ordered"):
        spec = dataclasses.replace(HDL32E, native_collisions=rule)
        builder = SampleBuilder(BuildConfig(native_min_kept_fraction=0.0), spec=spec)
        builder.build(synthetic_frames[0])
        st = builder.stats
        kept[rule] = st.native_kept / (st.native_points - st.native_dropped_nonfinite - st.native_dropped_too_close)
    assert kept["drop"] < 0.95
    assert 0.96 < kept["neighbour"] < 0.99
    assert kept["ordered"] == 1.0
