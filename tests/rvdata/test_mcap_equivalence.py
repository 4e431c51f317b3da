"""One synthetic scene, three formats: nuScenes (devkit), Foxglove MCAP, ROS 2 MCAP.

The MCAP logs are written from the same ``simulate_scene`` result as the tiny_nuscenes
fixture's first scene, so plans, frames and samples must agree: poses and points exactly,
labels exactly (box ids mapped from instance tokens to the short MCAP entity ids), and a
log written without annotations gives the same frames and features with empty labels.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rvdata.config import BuildConfig
from rvdata.frames import Frame, assemble_frames
from rvdata.plan import ScenePlan
from rvdata.range_view import SampleBuilder
from rvdata.sources.mcap import McapSourceConfig, plan_mcap_file, read_mcap_sweep
from rvdata.sources.nuscenes import plan_nuscenes
from rvdata.synth import SynthConfig, simulate_scene
from rvdata.synth.mcap_writer import entity_id, write_mcap_scene
from tests.fixtures.synth import TINY

CONFIG = BuildConfig()
SCENE = "scene-0061"  # scene index 0 of tiny_nuscenes
FLAVOURS = ("foxglove", "ros2")
BOX_KEYS = ("boxes", "box_valid", "box_class", "box_id", "box_num_points")


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """scene 0 of tiny_nuscenes as <flavour>.mcap and <flavour>-unlabelled.mcap."""
    root = tmp_path_factory.mktemp("mcap_equiv")
    cfg = SynthConfig(seconds=TINY["seconds"], seed=TINY["seed"], sensor=TINY["sensor"])  # type: ignore[arg-type]
    sim = simulate_scene(0, config=cfg)
    out = {}
    for flavour in FLAVOURS:
        for labelled in (True, False):
            name = flavour if labelled else f"{flavour}-unlabelled"
            out[name] = root / f"{name}.mcap"
            write_mcap_scene(sim, out[name], flavour, scene=SCENE, version=TINY["version"],  # type: ignore[arg-type]
                             annotations=labelled)
    return out


@pytest.fixture(scope="module")
def nuscenes_plan(tiny_nuscenes: Any) -> ScenePlan:
    return plan_nuscenes(tiny_nuscenes.dataroot, tiny_nuscenes.version, scenes=[SCENE])[0]


@pytest.fixture(scope="module")
def nuscenes_frames(nuscenes_plan: ScenePlan) -> list[Frame]:
    return list(assemble_frames(nuscenes_plan, CONFIG))


def _mcap_plan(logs: dict[str, Path], name: str) -> ScenePlan:
    flavour = name.split("-")[0]
    return plan_mcap_file(str(logs[name]), McapSourceConfig.defaults(flavour))  # type: ignore[arg-type]


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_plans_agree(logs: dict[str, Path], nuscenes_plan: ScenePlan, flavour: str) -> None:
    plan = _mcap_plan(logs, flavour)
    assert plan.scene == nuscenes_plan.scene
    assert plan.split == nuscenes_plan.split == "mini_train"
    np.testing.assert_array_equal(plan.timestamps_us, nuscenes_plan.timestamps_us)
    np.testing.assert_array_equal(plan.is_keyframe, nuscenes_plan.is_keyframe)
    np.testing.assert_allclose(plan.global_SE3_sensor, nuscenes_plan.global_SE3_sensor, rtol=0, atol=1e-9)
    assert not plan.bad_sweeps
    mine = {t.track_id: t for t in plan.tracks}
    assert sorted(mine) == sorted(entity_id(t.track_id) for t in nuscenes_plan.tracks)
    for ref in nuscenes_plan.tracks:
        t = mine[entity_id(ref.track_id)]
        assert t.category == ref.category
        np.testing.assert_array_equal(t.times_us, ref.times_us)
        np.testing.assert_allclose(t.centers_global_m, ref.centers_global_m, rtol=0, atol=1e-9)
        np.testing.assert_allclose(t.sizes_lwh_m, ref.sizes_lwh_m, rtol=0, atol=1e-9)
        dots = np.abs(np.sum(t.rotations_global_wxyz * ref.rotations_global_wxyz, axis=1))
        np.testing.assert_allclose(dots, 1.0, atol=1e-12)
        if flavour == "foxglove":  # SceneUpdate metadata carries it; MarkerArray cannot
            np.testing.assert_array_equal(t.num_lidar_pts, ref.num_lidar_pts)


def _by_id(ids: np.ndarray) -> np.ndarray:
    """The order that sorts boxes by id (the two sources list tracks in different orders)."""
    return np.argsort(np.asarray([str(i) for i in ids]), kind="stable")


def _assert_same_frame(a: Frame, b: Frame, *, labelled: bool) -> None:
    assert (a.timestamp_us, a.sweep_indices) == (b.timestamp_us, b.sweep_indices)
    assert a.is_keyframe == b.is_keyframe or not labelled
    np.testing.assert_array_equal(a.sweep_timestamps_us, b.sweep_timestamps_us)
    np.testing.assert_allclose(a.current_SE3_sensor, b.current_SE3_sensor, rtol=0, atol=1e-9)
    for pa, pb in zip(a.points_sensor, b.points_sensor, strict=True):
        np.testing.assert_array_equal(pa, pb)
    assert a.ego_speed_mps == pytest.approx(b.ego_speed_mps, abs=1e-9)
    if not labelled:
        assert b.labels.num_objects == 0
        return
    mapped = np.array([entity_id(str(i)) for i in a.labels.box_id], dtype=object)
    ia, ib = _by_id(mapped), _by_id(b.labels.box_id)
    assert list(mapped[ia]) == list(b.labels.box_id[ib])
    np.testing.assert_allclose(a.labels.boxes[ia], b.labels.boxes[ib], rtol=0, atol=1e-5)
    np.testing.assert_array_equal(a.labels.box_valid[ia], b.labels.box_valid[ib])
    np.testing.assert_array_equal(a.labels.box_class[ia], b.labels.box_class[ib])


@pytest.mark.parametrize("name", [*FLAVOURS, *(f"{f}-unlabelled" for f in FLAVOURS)])
def test_frames_agree(logs: dict[str, Path], nuscenes_frames: list[Frame], name: str) -> None:
    plan = _mcap_plan(logs, name)
    labelled = "unlabelled" not in name
    assert bool(plan.tracks) == labelled
    frames = list(assemble_frames(plan, CONFIG, read_sweep=read_mcap_sweep))
    assert len(frames) == len(nuscenes_frames) > 5
    assert sum(f.labels.num_objects for f in nuscenes_frames) > 0
    for a, b in zip(nuscenes_frames, frames, strict=True):
        assert b.source == f"mcap-{name.split('-')[0]}"
        assert b.source_frame_id == str(a.timestamp_us * 1000)
        _assert_same_frame(a, b, labelled=labelled)


@pytest.mark.parametrize("name", ["foxglove", "ros2-unlabelled"])
def test_samples_agree(logs: dict[str, Path], nuscenes_frames: list[Frame], name: str) -> None:
    """SampleBuilder output: identical features and maps (float32 up to rounding), labels."""
    labelled = "unlabelled" not in name
    frames = list(assemble_frames(_mcap_plan(logs, name), CONFIG, read_sweep=read_mcap_sweep))
    ref_builder, builder = SampleBuilder(CONFIG), SampleBuilder(CONFIG)
    for fa, fb in zip(nuscenes_frames, frames, strict=True):
        a, b = ref_builder.build(fa), builder.build(fb)
        assert a.keys() == b.keys()
        for key in a:
            if key in BOX_KEYS:
                continue
            if a[key].dtype.kind == "f":
                np.testing.assert_allclose(a[key], b[key], rtol=1e-6, atol=1e-5, err_msg=key)
            elif key == "cell_instance" or (key == "cell_class" and not labelled):
                continue  # object indices follow the box order; compared below
            else:
                np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        if not labelled:
            assert len(b["box_id"]) == 0
            assert not b["cell_class"].any()
            assert (b["cell_instance"] == -1).all()
            continue
        mapped = np.array([entity_id(str(i)) for i in a["box_id"]], dtype=object)
        ia, ib = _by_id(mapped), _by_id(b["box_id"])
        assert list(mapped[ia]) == list(b["box_id"][ib])
        for key in ("box_valid", "box_class", "box_num_points"):
            np.testing.assert_array_equal(a[key][ia], b[key][ib], err_msg=key)
        np.testing.assert_allclose(a["boxes"][ia], b["boxes"][ib], rtol=0, atol=1e-5)
        # the same cells belong to the same objects
        inv_a = np.full(len(ia) + 1, -1)
        inv_a[ia] = np.arange(len(ia))
        inv_b = np.full(len(ib) + 1, -1)
        inv_b[ib] = np.arange(len(ib))
        np.testing.assert_array_equal(inv_a[a["cell_instance"]], inv_b[b["cell_instance"]])


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_clouds_carry_the_laser_as_a_uint16_ring(logs: dict[str, Path], flavour: str) -> None:
    """As Velodyne / Ouster ROS 2 drivers write it: read back as the raw file's ring column."""
    from rvdata.sources.mcap_decode import decoder_for

    plan = _mcap_plan(logs, flavour)
    loc = plan.sweep_locator
    with open(logs[flavour], "rb") as f:
        from mcap.reader import make_reader

        reader = make_reader(f)
        schema, _, message = next(reader.iter_messages(topics=["/lidar_top"]))
    msg = decoder_for(schema.name, schema.encoding, "protobuf" if flavour == "foxglove" else "cdr",
                      schema.data)(message.data)
    ring = {f.name: f for f in msg.fields}["ring"]
    assert (ring.type if flavour == "foxglove" else ring.datatype) == (3 if flavour == "foxglove" else 4)  # UINT16
    points = read_mcap_sweep(plan, 0)
    assert loc["fields"]["ring"] == "ring"
    assert set(np.unique(points[:, 4])) == set(range(32))
