"""The nuScenes planner on the synthetic nuScenes-format dataset, checked against the devkit."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.geometry_utils import transform_matrix
from nuscenes.utils.splits import create_splits_scenes
from pyquaternion import Quaternion

from rvdata.config import BuildConfig
from rvdata.errors import ConfigError, InputError
from rvdata.frames import FrameStats, assemble_frames
from rvdata.sources.nuscenes import plan_nuscenes


@pytest.fixture(scope="module")
def nusc(tiny_nuscenes_devkit):
    return tiny_nuscenes_devkit  # shared, read-only use


@pytest.fixture(scope="module")
def plans(tiny_nuscenes):
    return plan_nuscenes(tiny_nuscenes.dataroot, tiny_nuscenes.version)


def edited_copy(summary, dst: Path, edit: Callable[[dict[str, list[dict]]], None]) -> Path:
    """A copy of the dataset's JSON tables (sweep files and maps linked) after ``edit``."""
    src = Path(summary.dataroot)
    for entry in src.iterdir():
        if entry.name != summary.version:
            os.symlink(entry, dst / entry.name)
    tables = {p.stem: json.loads(p.read_text()) for p in (src / summary.version).glob("*.json")}
    edit(tables)
    (dst / summary.version).mkdir()
    for name, rows in tables.items():
        (dst / summary.version / f"{name}.json").write_text(json.dumps(rows))
    return dst


def lidar_sds_of_scene(nusc, scene_name: str) -> list[dict]:
    scene = next(s for s in nusc.scene if s["name"] == scene_name)
    samples = {s["token"] for s in nusc.sample if s["scene_token"] == scene["token"]}
    sds = [sd for sd in nusc.sample_data if sd["channel"] == "LIDAR_TOP" and sd["sample_token"] in samples]
    return sorted(sds, key=lambda sd: sd["timestamp"])


def test_one_plan_per_scene_with_the_devkit_sweeps_and_poses(tiny_nuscenes, nusc, plans):
    assert [p.scene for p in plans] == [s["name"] for s in nusc.scene]
    assert len(plans) == len(tiny_nuscenes.scene_names)
    for plan in plans:
        sds = lidar_sds_of_scene(nusc, plan.scene)
        assert plan.sweep_tokens == tuple(sd["token"] for sd in sds)
        np.testing.assert_array_equal(plan.timestamps_us, [sd["timestamp"] for sd in sds])
        assert np.all(np.diff(plan.timestamps_us) > 0)
        np.testing.assert_array_equal(plan.is_keyframe, [sd["is_key_frame"] for sd in sds])
        assert plan.is_keyframe.sum() == sum(1 for s in nusc.sample if s["token"] in
                                             {sd["sample_token"] for sd in sds})
        for i, sd in enumerate(sds):
            assert plan.sweep_paths[i] == os.path.join(os.path.abspath(tiny_nuscenes.dataroot), sd["filename"])
            ep = nusc.get("ego_pose", sd["ego_pose_token"])
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            want = transform_matrix(ep["translation"], Quaternion(ep["rotation"])) @ transform_matrix(
                cs["translation"], Quaternion(cs["rotation"]))
            np.testing.assert_allclose(plan.global_SE3_sensor[i], want, atol=1e-9)
        assert os.path.isfile(plan.sweep_paths[0])
        assert plan.bad_sweeps == {}
        assert plan.source == "nuscenes"
        assert plan.log == nusc.get("log", next(s for s in nusc.scene if s["name"] == plan.scene)["log_token"])["logfile"]


def test_tracks_hold_every_annotation_with_sizes_converted_to_lwh(nusc, plans):
    tracks = {t.track_id: t for p in plans for t in p.tracks}
    assert len(tracks) == len(nusc.instance)
    for ann in nusc.sample_annotation:
        tr = tracks[ann["instance_token"]]
        t = nusc.get("sample", ann["sample_token"])["timestamp"]
        (i,) = np.flatnonzero(tr.times_us == t)
        np.testing.assert_allclose(tr.centers_global_m[i], ann["translation"])
        np.testing.assert_allclose(tr.rotations_global_wxyz[i], ann["rotation"])
        width, length, height = ann["size"]
        np.testing.assert_allclose(tr.sizes_lwh_m[i], [length, width, height])  # nuScenes w, l, h -> l, w, h
        assert tr.num_lidar_pts[i] == ann["num_lidar_pts"]
        assert tr.category == ann["category_name"]
    for tr in tracks.values():
        assert np.all(np.diff(tr.times_us) > 0)


def test_plans_pickle_small_and_round_trip(plans):
    for plan in plans:
        blob = pickle.dumps(plan, protocol=pickle.HIGHEST_PROTOCOL)
        assert len(blob) < 2 * 2**20
        back = pickle.loads(blob)
        assert back.sweep_tokens == plan.sweep_tokens
        np.testing.assert_array_equal(back.global_SE3_sensor, plan.global_SE3_sensor)
        assert [t.track_id for t in back.tracks] == [t.track_id for t in plan.tracks]


def test_splits_and_scene_lists(tiny_nuscenes):
    root, version = tiny_nuscenes.dataroot, tiny_nuscenes.version
    names = list(tiny_nuscenes.scene_names)
    mini_train = set(create_splits_scenes()["mini_train"])
    in_train = [n for n in names if n in mini_train]
    assert in_train, "the synthetic mini dataset should use mini_train scene names"
    train = plan_nuscenes(root, version, split="mini_train")
    assert [p.scene for p in train] == in_train
    assert {p.split for p in train} == {"mini_train"}
    one = plan_nuscenes(root, version, scenes=[names[-1]])
    assert [p.scene for p in one] == [names[-1]]
    assert one[0].split in {"mini_train", "mini_val"}
    with pytest.raises(ConfigError, match=r"unknown nuScenes split 'mini_tran'.*mini_train"):
        plan_nuscenes(root, version, split="mini_tran")
    with pytest.raises(ConfigError, match=r"scene-9999"):
        plan_nuscenes(root, version, scenes=["scene-9999", names[0]])
    with pytest.raises(ConfigError, match=r"split 'test' has no scene"):
        plan_nuscenes(root, version, split="test")  # mini scenes come from train/val
    other = "mini_val" if names[0] in mini_train else "mini_train"
    with pytest.raises(ConfigError, match=rf"scenes not in split '{other}'.*{names[0]}"):
        plan_nuscenes(root, version, split=other, scenes=[names[0]])


def test_missing_tables_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match=r"no nuScenes tables for version 'v1.0-mini'"):
        plan_nuscenes(tmp_path, "v1.0-mini")


def test_missing_ego_pose_becomes_a_bad_sweep_and_frames_skip_it(tiny_nuscenes, nusc, plans, tmp_path):
    before = FrameStats()
    original = list(assemble_frames(plans[0], BuildConfig(), stats=before))
    victim = original[len(original) // 2].sweep_indices[-1]  # the current sweep of a frame
    victim_sd = nusc.get("sample_data", plans[0].sweep_tokens[victim])

    def drop_pose(tables):
        tables["ego_pose"] = [e for e in tables["ego_pose"] if e["token"] != victim_sd["ego_pose_token"]]

    root = edited_copy(tiny_nuscenes, tmp_path, drop_pose)
    edited = plan_nuscenes(root, tiny_nuscenes.version)
    assert [p.scene for p in edited] == [p.scene for p in plans]
    assert set(edited[0].bad_sweeps) == {victim}
    assert "ego pose" in edited[0].bad_sweeps[victim]
    assert np.isnan(edited[0].global_SE3_sensor[victim]).all()
    assert all(p.bad_sweeps == {} for p in edited[1:])
    stats = FrameStats()
    frames = list(assemble_frames(edited[0], BuildConfig(), stats=stats))
    users = [f for f in original if victim in f.sweep_indices]
    assert [f.source_frame_id for f in frames] == [
        f.source_frame_id for f in original if victim not in f.sweep_indices]
    assert stats.grid_points_without_sweep == before.grid_points_without_sweep + 1  # its own
    assert stats.skipped_bad_sweep >= len(users) - 1  # later frames that need it as history


def test_broken_annotation_chain_fails_only_its_scene(tiny_nuscenes, nusc, plans, tmp_path):
    scene_token = next(s["token"] for s in nusc.scene if s["name"] == plans[0].scene)
    samples = {s["token"] for s in nusc.sample if s["scene_token"] == scene_token}
    ann = next(a for a in nusc.sample_annotation if a["sample_token"] in samples and a["next"])

    def break_chain(tables):
        for a in tables["sample_annotation"]:
            if a["token"] == ann["token"]:
                a["next"] = "f" * 32

    root = edited_copy(tiny_nuscenes, tmp_path, break_chain)
    failures: list[InputError] = []
    good = plan_nuscenes(root, tiny_nuscenes.version, failures=failures)
    assert [p.scene for p in good] == [p.scene for p in plans[1:]]
    assert len(failures) == 1
    err = failures[0]
    assert err.scene == plans[0].scene
    assert err.path is not None
    assert err.path.endswith("sample_annotation.json")
    assert ann["instance_token"] in str(err)
    assert "broken annotation chain" in str(err)
    with pytest.raises(InputError, match=rf"(?s)1 of {len(plans)} scenes cannot be planned.*{plans[0].scene}"):
        plan_nuscenes(root, tiny_nuscenes.version)


def test_workers_never_import_the_devkit(plans, tmp_path):
    blob = tmp_path / "plan.pkl"
    blob.write_bytes(pickle.dumps(plans[0]))
    code = (
        "import pickle, sys\n"
        "from rvdata.config import BuildConfig\n"
        "from rvdata.frames import assemble_frames\n"
        f"plan = pickle.loads(open({str(blob)!r}, 'rb').read())\n"
        "n = sum(1 for _ in assemble_frames(plan, BuildConfig()))\n"
        "assert n > 0, n\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('nuscenes', 'torch', 'pyquaternion'))\n"
        "print(n, bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[2])
    assert out.returncode == 0, out.stdout + out.stderr


def test_plan_nuscenes_releases_the_devkit_and_restores_gc(tiny_nuscenes):
    import gc

    def devkits() -> int:
        return sum(isinstance(o, NuScenes) for o in gc.get_objects())

    assert gc.isenabled()
    gc.collect()
    before = devkits()  # e.g. the test run's tiny_nuscenes_devkit
    gc.disable()  # nothing may be left for the collector to find
    try:
        plans = plan_nuscenes(tiny_nuscenes.dataroot, tiny_nuscenes.version)
        assert devkits() == before
    finally:
        gc.enable()
    assert plans
    plan_nuscenes(tiny_nuscenes.dataroot, tiny_nuscenes.version)
    assert gc.isenabled()
