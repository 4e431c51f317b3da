"""The synthetic nuScenes dataset, checked through nuscenes-devkit itself."""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import numpy as np
import pytest
from nuscenes.nuscenes import NuScenes
from nuscenes.utils import splits
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.geometry_utils import points_in_box
from pyquaternion import Quaternion

from rvdata.config import ClassMap
from rvdata.errors import ConfigError, InputError
from rvdata.projection import beam_rows, spherical
from rvdata.sensors import HDL32E
from rvdata.synth import SynthConfig, generate_nuscenes, simulate_scene
from rvdata.synth.names import MINI_SCENES
from rvdata.synth.world import EGO_SIZE_LWH_M, VEHICLE_TYPES


def _lidar_chain(nusc: NuScenes, scene: dict) -> list[dict]:
    """All LIDAR_TOP sample_data records of a scene, oldest first."""
    first = nusc.get("sample", scene["first_sample_token"])
    sd = nusc.get("sample_data", first["data"]["LIDAR_TOP"])
    while sd["prev"]:
        sd = nusc.get("sample_data", sd["prev"])
    out = [sd]
    while sd["next"]:
        sd = nusc.get("sample_data", sd["next"])
        out.append(sd)
    return out


def _files(root: str) -> dict[str, bytes]:
    out = {}
    for dirpath, _, names in os.walk(root):
        for n in names:
            p = Path(dirpath) / n
            out[str(p.relative_to(root))] = p.read_bytes()
    return out


def test_devkit_loads_all_tables(tiny_nuscenes, tiny_nuscenes_devkit) -> None:
    nusc = tiny_nuscenes_devkit
    assert [s["name"] for s in nusc.scene] == list(MINI_SCENES[:2])
    assert len(nusc.sample) == tiny_nuscenes.num_keyframes == 2 * 6
    assert len(nusc.sample_data) == tiny_nuscenes.num_sweeps
    assert len(nusc.sample_annotation) == tiny_nuscenes.num_annotations > 0
    assert len(nusc.instance) == tiny_nuscenes.num_instances
    assert len(nusc.ego_pose) == len(nusc.sample_data)
    assert all(os.path.exists(os.path.join(nusc.dataroot, m["filename"])) for m in nusc.map)
    assert {lg["token"] for lg in nusc.log} == {t for m in nusc.map for t in m["log_tokens"]}
    scenes = splits.create_splits_scenes()
    names = {s["name"] for s in nusc.scene}
    assert "scene-0061" in set(scenes["mini_train"]) & names
    assert "scene-0103" in set(scenes["mini_val"]) & names


def test_lidar_top_extrinsics_match_nuscenes(tiny_nuscenes_devkit) -> None:
    cs = tiny_nuscenes_devkit.calibrated_sensor[0]
    np.testing.assert_allclose(cs["translation"], [0.943713, 0.0, 1.84023], atol=1e-9)
    ego_R_sensor = Quaternion(cs["rotation"]).rotation_matrix
    assert ego_R_sensor[:, 0] @ np.array([0.0, -1.0, 0.0]) > 0.999  # sensor x: the ego's right
    assert ego_R_sensor[:, 1] @ np.array([1.0, 0.0, 0.0]) > 0.999  # sensor y: forward


def test_sweep_timeline_keyframes_and_gaps(tiny_nuscenes_devkit) -> None:
    nusc = tiny_nuscenes_devkit
    gaps_seen = 0
    for scene in nusc.scene:
        chain = _lidar_chain(nusc, scene)
        ts = np.array([sd["timestamp"] for sd in chain])
        dt_ms = np.diff(ts) / 1000.0
        single = (dt_ms > 40) & (dt_ms < 60)
        double = (dt_ms > 90) & (dt_ms < 110)  # one dropped sweep
        assert np.all(single | double), dt_ms
        gaps_seen += int(double.sum())
        keys = [sd for sd in chain if sd["is_key_frame"]]
        assert len(keys) == scene["nbr_samples"]
        assert chain[0]["is_key_frame"]
        assert chain[-1]["is_key_frame"]
        assert np.allclose(np.diff([k["timestamp"] for k in keys]), 500_000)
        samples = {s["token"]: s for s in nusc.sample if s["scene_token"] == scene["token"]}
        for k in keys:
            assert samples[k["sample_token"]]["timestamp"] == k["timestamp"]
            assert k["filename"].startswith("samples/LIDAR_TOP/")
        for sd in chain:
            assert os.path.exists(os.path.join(nusc.dataroot, sd["filename"]))
            if not sd["is_key_frame"]:
                assert sd["filename"].startswith("sweeps/LIDAR_TOP/")
                owner = samples[sd["sample_token"]]
                assert owner["timestamp"] > sd["timestamp"]  # the next keyframe's sample
                assert owner["timestamp"] - sd["timestamp"] < 500_000
    assert gaps_seen >= 1


def test_annotation_chains_are_consistent(tiny_nuscenes_devkit) -> None:
    nusc = tiny_nuscenes_devkit
    partial_spans = 0
    for inst in nusc.instance:
        anns = []
        tok = inst["first_annotation_token"]
        prev = ""
        while tok:
            ann = nusc.get("sample_annotation", tok)
            assert ann["prev"] == prev
            assert ann["instance_token"] == inst["token"]
            anns.append(ann)
            prev, tok = tok, ann["next"]
        assert len(anns) == inst["nbr_annotations"]
        assert anns[-1]["token"] == inst["last_annotation_token"]
        samples = [nusc.get("sample", a["sample_token"]) for a in anns]
        for s0, s1 in itertools.pairwise(samples):
            assert s0["next"] == s1["token"]  # contiguous: no keyframe skipped
        scene = nusc.get("scene", samples[0]["scene_token"])
        if samples[0]["prev"] or samples[-1]["next"]:
            partial_spans += 1
        assert samples[0]["scene_token"] == scene["token"] == samples[-1]["scene_token"]
    assert partial_spans >= 1  # objects enter or leave the annotated span


def test_num_lidar_pts_counts_points_in_the_box(tiny_nuscenes_devkit) -> None:
    nusc = tiny_nuscenes_devkit
    checked = 0
    for sample in nusc.sample:
        sd_token = sample["data"]["LIDAR_TOP"]
        path, boxes, _ = nusc.get_sample_data(sd_token)
        pc = LidarPointCloud.from_file(path)
        for box in boxes:
            ann = nusc.get("sample_annotation", box.token)
            assert int(points_in_box(box, pc.points[:3]).sum()) == ann["num_lidar_pts"], ann["token"]
            checked += 1
    counts = np.array([a["num_lidar_pts"] for a in nusc.sample_annotation])
    assert checked == len(nusc.sample_annotation)
    assert counts.max() > 100
    assert (counts > 0).mean() > 0.7


def test_boxes_sit_on_the_ground_where_points_are(tiny_nuscenes_devkit) -> None:
    nusc = tiny_nuscenes_devkit
    sample = nusc.sample[2]
    _, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"], use_flat_vehicle_coordinates=True)
    assert boxes
    for box in boxes:
        bottom = box.center[2] - 0.5 * box.wlh[2]
        assert abs(bottom - 0.1) < 1e-6  # flat world: boxes start 10 cm above the ground
        assert box.wlh[1] >= box.wlh[0]  # nuScenes size order is (w, l, h)


def test_multisweep_aggregates_registered_sweeps(tiny_nuscenes_devkit) -> None:
    nusc = tiny_nuscenes_devkit
    scene = next(s for s in nusc.scene if s["description"].endswith("profile cruise"))  # the fast scene
    sample = nusc.get("sample", scene["last_sample_token"])
    pc, times = LidarPointCloud.from_file_multisweep(nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=5)
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    expected, clouds = 0, []
    for _ in range(5):
        one = LidarPointCloud.from_file(os.path.join(nusc.dataroot, sd["filename"]))
        one.remove_close(1.0)
        expected += one.nbr_points()
        clouds.append(one.nbr_points())
        sd = nusc.get("sample_data", sd["prev"])
    assert pc.nbr_points() == expected == times.shape[1]
    # the static world registers: the oldest sweep's points on parked cars fall in their keyframe
    # boxes once moved by the poses, and mostly miss them without (the ego moved ~3.8 m)
    n_old = clouds[-1]
    old = pc.points[:3, -n_old:]
    sd_old = nusc.get("sample_data", sd["next"])
    raw_old = LidarPointCloud.from_file(os.path.join(nusc.dataroot, sd_old["filename"]))
    raw_old.remove_close(1.0)
    _, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
    parked = [b for b in boxes if nusc.get("attribute", nusc.get("sample_annotation", b.token)["attribute_tokens"][0])["name"] == "vehicle.parked"]
    in_key = sum(nusc.get("sample_annotation", b.token)["num_lidar_pts"] for b in parked)
    registered = sum(int(points_in_box(b, old).sum()) for b in parked)
    unregistered = sum(int(points_in_box(b, raw_old.points[:3]).sum()) for b in parked)
    assert in_key > 50
    assert registered > 0.6 * in_key
    assert unregistered < 0.5 * registered
    assert np.unique(times).size == 5
    assert times.max() > 0.15


# Real nuScenes LIDAR_TOP sweeps (v1.0-mini scene-0061 first keyframe, 34,688 points, and
# scene-0103 non-keyframe, 34,752 points), measured for issue 15:
REAL_FIRINGS = (1084, 1086)  # points per ring (every firing written, 32 points per firing)
REAL_NO_RETURN_FRACTION = (0.23, 0.40)  # points within 1 m of the origin
REAL_TOP_ROWS_RETURNS = (0.14, 0.73)  # per-row fraction of rays with a return >= 1 m
REAL_MIDDLE_ROWS_RETURNS = (0.85, 1.00)
REAL_LOWEST_ROWS_RETURNS = (0.18, 0.55)  # the ego body blocks part of them
REAL_MISPLACED = (0.126, 0.180)  # points >= 1 m whose nearest-elevation row is not their laser's
REAL_MISPLACED_NEAR = (0.39, 0.46)  # ... of those closer than 5 m
REAL_MISPLACED_MID = (0.08, 0.13)  # ... at 5-20 m (none beyond 20 m)
REAL_NEAR_PARALLAX_DEG = 1.7  # near points off their laser's nominal elevation by up to +-1.7 deg


def _within(value: float, bounds: tuple[float, float], slack: float) -> bool:
    return bounds[0] - slack <= value <= bounds[1] + slack


def _sweep_files(nusc) -> list[np.ndarray]:  # type: ignore[no-untyped-def]
    return [np.fromfile(os.path.join(nusc.dataroot, sd["filename"]), dtype=np.float32).reshape(-1, 5)
            for sd in nusc.sample_data[::3]]


def test_points_look_like_an_hdl32e(tiny_nuscenes_devkit) -> None:
    nusc = tiny_nuscenes_devkit
    ego_half = 0.5 * np.array(EGO_SIZE_LWH_M)
    for sd in nusc.sample_data[::7]:
        path = os.path.join(nusc.dataroot, sd["filename"])
        assert os.path.getsize(path) % 20 == 0
        raw = np.fromfile(path, dtype=np.float32).reshape(-1, 5)
        n_fire = len(raw) // 32
        assert len(raw) == 32 * n_fire  # every firing, no-returns included
        assert REAL_FIRINGS[0] <= n_fire <= REAL_FIRINGS[1]
        ring = raw[:, 4]
        assert np.all(ring == np.round(ring))
        # firing order: each firing's 32 points hold each ring once (ring 0 = the lowest laser)
        np.testing.assert_array_equal(np.sort(ring.reshape(n_fire, 32), axis=1), np.tile(np.arange(32), (n_fire, 1)))
        assert np.all(raw[:, 3] == np.round(raw[:, 3]))  # integer intensities 0..255
        assert raw[:, 3].min() >= 0
        assert raw[:, 3].max() <= 255
        assert raw[:, 3].std() > 5
        r = np.linalg.norm(raw[:, :3], axis=1)
        returned = r >= 1.0
        assert np.all(raw[~returned, 3] == 0)  # no-returns carry no intensity
        assert r.max() <= 80.5
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        xyz_ego = raw[returned, :3] @ Quaternion(cs["rotation"]).rotation_matrix.T + np.array(cs["translation"])
        in_ego = np.all(np.abs(xyz_ego - [1.10, 0.0, ego_half[2]]) <= ego_half, axis=1)
        assert not in_ego.any()  # no returns from the ego vehicle
        assert np.median(xyz_ego[xyz_ego[:, 2] < 0.3, 2]) == pytest.approx(0.0, abs=0.05)  # ground at z = 0


def test_sweeps_hold_the_real_per_row_return_profile(tiny_nuscenes_devkit) -> None:
    sweeps = _sweep_files(tiny_nuscenes_devkit)
    no_return, per_row = [], []
    for raw in sweeps:
        returned = np.linalg.norm(raw[:, :3], axis=1) >= 1.0
        no_return.append(1.0 - returned.mean())
        ring = raw[:, 4].astype(int)
        per_row.append((np.bincount(ring[returned], minlength=32) / np.bincount(ring, minlength=32))[::-1])
    assert _within(float(np.mean(no_return)), REAL_NO_RETURN_FRACTION, 0.0)
    assert all(_within(f, REAL_NO_RETURN_FRACTION, 0.05) for f in no_return)
    rows = np.mean(per_row, axis=0)  # row 0 = the highest laser
    assert all(_within(f, REAL_TOP_ROWS_RETURNS, 0.0) for f in rows[:4])
    assert all(_within(f, REAL_MIDDLE_ROWS_RETURNS, 0.0) for f in rows[10:21])
    assert all(_within(f, REAL_LOWEST_ROWS_RETURNS, 0.0) for f in rows[-4:])


def test_near_points_have_the_real_parallax(tiny_nuscenes_devkit) -> None:
    """Nearest-elevation rows misplace near points as on real sweeps: the lasers' optical
    centres are not the frame origin."""
    el = HDL32E.elevations_rad
    wrong = np.zeros(3)
    total = np.zeros(3)
    worst_deg = 0.0
    for raw in _sweep_files(tiny_nuscenes_devkit):
        r, _, phi = spherical(raw[:, :3].astype(np.float64))
        keep = r >= 1.0
        laser_row = 31 - raw[:, 4].astype(int)
        misplaced = (beam_rows(phi, HDL32E) != laser_row) & keep
        for b, (lo, hi) in enumerate([(1.0, 5.0), (5.0, 20.0), (20.0, np.inf)]):
            in_bin = keep & (r >= lo) & (r < hi)
            wrong[b] += misplaced[in_bin].sum()
            total[b] += in_bin.sum()
        near = keep & (r < 5.0)
        worst_deg = max(worst_deg, float(np.rad2deg(np.abs(phi - el[laser_row])[near]).max()))
    assert _within(wrong.sum() / total.sum(), REAL_MISPLACED, 0.04)
    assert _within(wrong[0] / total[0], REAL_MISPLACED_NEAR, 0.04)
    assert _within(wrong[1] / total[1], REAL_MISPLACED_MID, 0.03)
    assert wrong[2] == 0
    assert 0.6 * REAL_NEAR_PARALLAX_DEG <= worst_deg <= 1.2 * REAL_NEAR_PARALLAX_DEG


def test_same_seed_same_bytes_other_seed_differs(tmp_path: Path) -> None:
    a = generate_nuscenes(tmp_path / "a", scenes=1, seconds=1.0, seed=3)
    b = generate_nuscenes(tmp_path / "b", scenes=1, seconds=1.0, seed=3)
    c = generate_nuscenes(tmp_path / "c", scenes=1, seconds=1.0, seed=4)
    fa, fb, fc = _files(a.dataroot), _files(b.dataroot), _files(c.dataroot)
    assert fa == fb
    assert len(fa) > 10
    ka = {k for k in fa if k.endswith(".pcd.bin")}
    kc = {k for k in fc if k.endswith(".pcd.bin")}
    assert ka
    assert kc
    assert (ka != kc or all(fa[k] != fc[k] for k in ka))
    assert fa["v1.0-mini/sample_annotation.json"] != fc["v1.0-mini/sample_annotation.json"]


def test_default_dataset_has_a_fast_scene_and_cycles(tmp_path: Path) -> None:
    summary = generate_nuscenes(tmp_path, write_points=False)  # defaults: 3 scenes x 10 s
    assert len(summary.scene_names) == 3
    assert max(summary.max_ego_speed_mps) > 15.0
    assert not any((tmp_path / "samples" / "LIDAR_TOP").iterdir())  # metadata only
    nusc = NuScenes(summary.version, summary.dataroot, verbose=False)
    cats = {a["category_name"] for a in nusc.sample_annotation}
    cycles = cats & {"vehicle.bicycle", "vehicle.motorcycle"}
    assert cycles
    assert all(ClassMap().class_of(c) == 0 for c in cycles)
    assert {"vehicle.car", "vehicle.truck"} <= cats
    assert "human.pedestrian.adult" in cats
    assert ClassMap().class_of("human.pedestrian.adult") == 0
    attrs = {nusc.get("attribute", t)["name"] for a in nusc.sample_annotation for t in a["attribute_tokens"]}
    assert {"vehicle.moving", "vehicle.parked"} <= attrs


def test_traffic_counts_and_speed_ranges() -> None:
    vehicle_cats = {t[0] for t in VEHICLE_TYPES}
    ego_speeds, actor_speeds = [], []
    for i in range(4):
        sim = simulate_scene(i, seconds=10.0, seed=0, cast_points=False)
        n_vehicles = sum(a.category in vehicle_cats for a in sim.actors)
        assert 10 <= n_vehicles <= 40
        assert any(a.behaviour == "parked" for a in sim.actors)
        ego_speeds += [s.ego_speed_mps for s in sim.sweeps]
        keys = [sim.sweeps[k.sweep_index] for k in sim.keyframes]
        assert all(k.is_keyframe and not k.dropped for k in keys)
        # actor speed from consecutive keyframe annotations
        for k0, k1 in zip(sim.keyframes, sim.keyframes[1:], strict=False):
            _common, i0, i1 = np.intersect1d(k0.instance, k1.instance, return_indices=True)
            d = np.linalg.norm(k1.center_global_m[i1, :2] - k0.center_global_m[i0, :2], axis=1)
            actor_speeds += list(d / 0.5)
    assert min(ego_speeds) == 0.0
    assert max(ego_speeds) > 19.0
    actor_speeds_a = np.array(actor_speeds)
    assert (actor_speeds_a < 0.1).mean() > 0.1
    assert actor_speeds_a.max() > 12.0


def test_lidar64_profile() -> None:
    cfg = SynthConfig(seconds=0.5, seed=0, sensor="lidar64")
    sim = simulate_scene(0, config=cfg)
    pts = sim.sweeps[0].points_sensor
    assert pts is not None
    assert pts.dtype == np.float32
    assert pts.shape[1] == 5
    assert int(pts[:, 4].max()) == 63
    assert 64 * 2047 <= len(pts) <= 64 * 2049  # every firing
    assert len(pts) % 64 == 0


def test_trainval_uses_official_split_names(tmp_path: Path) -> None:
    summary = generate_nuscenes(tmp_path, scenes=12, seconds=1.0, version="v1.0-trainval", write_points=False)
    names = set(summary.scene_names)
    assert len(names) == 12
    assert names <= set(splits.train) | set(splits.val)
    assert names & set(splits.val)
    assert names & set(splits.train)
    nusc = NuScenes("v1.0-trainval", summary.dataroot, verbose=False)
    assert len(nusc.scene) == 12


def test_bad_arguments_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"v1\.0-mini has 10 scenes"):
        generate_nuscenes(tmp_path / "x", scenes=11, seconds=1.0)
    with pytest.raises(ConfigError, match="version"):
        generate_nuscenes(tmp_path / "x", scenes=1, seconds=1.0, version="v2.0")
    with pytest.raises(ConfigError, match="sensor"):
        generate_nuscenes(tmp_path / "x", scenes=1, seconds=1.0, sensor="hdl64")
    with pytest.raises(ConfigError, match="seed"):
        generate_nuscenes(tmp_path / "x", scenes=1, seconds=1.0, seed=-1)
    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(InputError, match="file"):
        generate_nuscenes(tmp_path / "file", scenes=1, seconds=0.5)
    generate_nuscenes(tmp_path / "y", scenes=1, seconds=0.5, write_points=False)
    with pytest.raises(InputError, match="already exists"):
        generate_nuscenes(tmp_path / "y", scenes=1, seconds=0.5, write_points=False)


def test_trainval_names_read_from_devkit_source_match_its_lists() -> None:
    from rvdata.synth.names import scene_names

    names = scene_names("v1.0-trainval", 850)
    assert names == sorted(splits.train + splits.val)


def test_mini_val_scenes_drive_profiles_that_mini_train_holds() -> None:
    from rvdata.synth.names import MINI_SCENES, MINI_VAL_SCENES, _devkit_split
    from rvdata.synth.world import EGO_PROFILES, ego_profile

    assert set(_devkit_split("mini_val")) == set(MINI_VAL_SCENES)
    for count in (5, 8, 10):
        names = MINI_SCENES[:count]
        train = {ego_profile(i) for i, n in enumerate(names) if n not in MINI_VAL_SCENES}
        val = {ego_profile(i) for i, n in enumerate(names) if n in MINI_VAL_SCENES}
        assert val, count
        assert val <= train, (count, val, train)
    assert {ego_profile(i) for i in range(5)} == set(EGO_PROFILES)  # 5 scenes hold every profile
