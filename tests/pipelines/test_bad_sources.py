"""Bad nuScenes tables fail loudly and alone: on a copy of a synthetic dataset with one scene
each broken in a way that used to convert "successfully" (a zero calibration quaternion,
keyframe timestamps swapped, an ego pose 100 m off, an annotation of a missing instance),
each of those scenes fails with an InputError naming its table file, scene and record, the
good scene converts, nothing broken is committed, and a rerun after the fix converts it.
Whole-table damage (invalid or empty JSON, an empty ego_pose.json) names the file."""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any

import pytest

from pipelines.cli_rvdata import main
from pipelines.report import read_report
from rvdata.cache import list_committed_parts, open_cache
from rvdata.errors import InputError
from rvdata.sources.nuscenes import MAX_EGO_SPEED_MPS, plan_nuscenes
from rvdata.synth import generate_nuscenes

VERSION = "v1.0-mini"
KINDS = ("quat", "swapped", "fast", "instance", "good")


def _table(root: Path, name: str) -> list[dict[str, Any]]:
    return json.loads((root / VERSION / f"{name}.json").read_text())


def _write(root: Path, name: str, rows: Any) -> None:
    (root / VERSION / f"{name}.json").write_text(json.dumps(rows))


def _copy_tables(src: Path, dst: Path) -> Path:
    """A new dataroot with copies of the tables and links to the sweep files."""
    (dst / VERSION).mkdir(parents=True)
    for f in (src / VERSION).iterdir():
        shutil.copy(f, dst / VERSION / f.name)
    for d in ("samples", "sweeps", "maps"):
        if (src / d).exists():
            os.symlink(src / d, dst / d)
    return dst


@pytest.fixture(scope="module")
def bad_dataset(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    root = tmp_path_factory.mktemp("bad_tables")
    summary = generate_nuscenes(root, scenes=len(KINDS), seconds=1.5, seed=5, version=VERSION)
    names = dict(zip(KINDS, summary.scene_names, strict=True))
    scenes = {s["name"]: s for s in _table(root, "scene")}
    samples = _table(root, "sample")
    scene_of_sample = {s["token"]: s["scene_token"] for s in samples}
    token_of = {k: scenes[n]["token"] for k, n in names.items()}
    sd = _table(root, "sample_data")

    def lidar_of(kind: str) -> list[dict[str, Any]]:
        rows = [r for r in sd if scene_of_sample[r["sample_token"]] == token_of[kind]]
        return sorted(rows, key=lambda r: r["timestamp"])

    original_cs = (root / VERSION / "calibrated_sensor.json").read_text()
    cs = _table(root, "calibrated_sensor")
    quat_cs = lidar_of("quat")[0]["calibrated_sensor_token"]
    for r in cs:
        if r["token"] == quat_cs:
            r["rotation"] = [0.0, 0.0, 0.0, 0.0]
    _write(root, "calibrated_sensor", cs)

    keys = [r for r in lidar_of("swapped") if r["is_key_frame"]]
    a, b = keys[0]["token"], keys[1]["token"]
    ts = {r["token"]: r["timestamp"] for r in sd}
    for r in sd:
        if r["token"] in (a, b):
            r["timestamp"] = ts[b] if r["token"] == a else ts[a]
    _write(root, "sample_data", sd)

    fast_pose = lidar_of("fast")[5]["ego_pose_token"]
    poses = _table(root, "ego_pose")
    for r in poses:
        if r["token"] == fast_pose:
            r["translation"][0] += 100.0
    _write(root, "ego_pose", poses)

    anns = _table(root, "sample_annotation")
    victim = next(r for r in anns if scene_of_sample[r["sample_token"]] == token_of["instance"])
    victim["instance_token"] = "f" * 32
    _write(root, "sample_annotation", anns)
    return {"root": root, "names": names, "original_cs": original_cs, "quat_cs": quat_cs,
            "fast_pose": fast_pose, "victim": victim["token"]}


@pytest.fixture(scope="module")
def bad_build(bad_dataset: dict[str, Any], tmp_path_factory: pytest.TempPathFactory
              ) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("bad_build") / "cache"
    code = main(["build", "nuscenes", "--dataroot", str(bad_dataset["root"]), "--version",
                 VERSION, "--out", str(out), "--workers", "1", "--quiet"])
    return {"code": code, "out": str(out), "report": read_report(str(out))}


def test_each_bad_table_fails_its_scene_naming_file_scene_and_record(
    bad_build: dict[str, Any], bad_dataset: dict[str, Any]
) -> None:
    names = bad_dataset["names"]
    assert bad_build["code"] == 1
    failed = {f["scene"]: f for f in bad_build["report"]["failed"]}
    assert set(failed) == {names[k] for k in ("quat", "swapped", "fast", "instance")}
    expect = {
        "quat": ("calibrated_sensor.json", bad_dataset["quat_cs"], "unit quaternion"),
        "swapped": ("sample_data.json", "sample_data ", "timestamps do not increase"),
        "fast": ("ego_pose.json", bad_dataset["fast_pose"], "m/s"),
        "instance": ("sample_annotation.json", bad_dataset["victim"], "not in instance.json"),
    }
    for kind, (table, record, problem) in expect.items():
        f = failed[names[kind]]
        assert f["stage"] == "plan", kind
        assert f["error_type"] == "InputError", kind
        assert f["path"].endswith(f"{VERSION}/{table}"), (kind, f["path"])
        assert names[kind] in f["reason"], (kind, f["reason"])
        assert record in f["reason"], (kind, f["reason"])
        assert problem in f["reason"], (kind, f["reason"])


def test_only_the_good_scene_is_committed_with_plausible_speeds(
    bad_build: dict[str, Any], bad_dataset: dict[str, Any]
) -> None:
    good = bad_dataset["names"]["good"]
    assert set(list_committed_parts(bad_build["out"])) == {good}
    cache = open_cache(bad_build["out"])
    assert set(cache.manifest.column("scene").to_pylist()) == {good}
    assert max(cache.manifest.column("ego_speed_mps").to_pylist()) < MAX_EGO_SPEED_MPS


def test_rerun_after_the_fix_converts_the_scene(
    bad_build: dict[str, Any], bad_dataset: dict[str, Any]
) -> None:
    root = bad_dataset["root"]
    (root / VERSION / "calibrated_sensor.json").write_text(bad_dataset["original_cs"])
    code = main(["build", "nuscenes", "--dataroot", str(root), "--version", VERSION,
                 "--out", bad_build["out"], "--workers", "1", "--quiet"])
    report = read_report(bad_build["out"])
    status = {s["scene"]: s["status"] for s in report["scenes"]}
    names = bad_dataset["names"]
    assert code == 1  # the other three are still broken
    assert status[names["quat"]] == "converted"
    assert status[names["good"]] == "skipped"
    assert report["summary"]["samples_converted"] > 0


@pytest.fixture
def copy_of(bad_dataset: dict[str, Any], tmp_path: Path) -> Path:
    return _copy_tables(bad_dataset["root"], tmp_path / "copy")


def test_empty_ego_pose_table_fails_every_scene_naming_the_table(copy_of: Path) -> None:
    _write(copy_of, "ego_pose", [])
    failures: list[InputError] = []
    assert plan_nuscenes(copy_of, VERSION, failures=failures) == []
    assert len(failures) == len(KINDS)
    ego = [e for e in failures if "usable ego pose" in str(e)]
    assert len(ego) >= 3  # the others fail on their own breakage first
    assert all(str(e.path).endswith("ego_pose.json") and e.scene for e in ego)


@pytest.mark.parametrize("content", ["", "[{\"token\": "])
def test_invalid_json_table_is_named_by_file(copy_of: Path, content: str) -> None:
    (copy_of / VERSION / "category.json").write_text(content)
    with pytest.raises(InputError, match=r"category\.json: table (is empty|is not valid JSON)"):
        plan_nuscenes(copy_of, VERSION, failures=[])


def test_empty_annotation_table_warns(copy_of: Path, caplog: pytest.LogCaptureFixture) -> None:
    _write(copy_of, "sample_annotation", [])
    with caplog.at_level(logging.WARNING, logger="rvdata.sources.nuscenes"):
        plan_nuscenes(copy_of, VERSION, failures=[])
    assert any("sample_annotation.json" in r.getMessage() and "no annotation" in r.getMessage()
               for r in caplog.records)


def test_scene_without_any_frame_fails_and_commits_nothing(
    bad_dataset: dict[str, Any], tmp_path: Path
) -> None:
    import dataclasses

    from pipelines.tasks import PartTask, convert_part, part_id_for
    from rvdata.config import BuildConfig

    good = bad_dataset["names"]["good"]
    [plan] = plan_nuscenes(bad_dataset["root"], VERSION, scenes=[good])
    bad = {i: "made unusable by the test" for i in range(3, plan.num_sweeps)}
    plan = dataclasses.replace(plan, bad_sweeps=bad)  # 3 sweeps: no 0.4 s history anywhere
    config = BuildConfig()
    out = str(tmp_path / "cache")
    result = convert_part(PartTask(part_id=part_id_for(good), plan=plan, config=config,
                                   cache_url=out, sensor=config.sensor_spec.to_dict()))
    assert result.status == "failed"
    assert result.error_type == "InputError"
    assert result.error is not None
    assert good in result.error
    assert "no frame of this scene could be built" in result.error
    assert "made unusable by the test" in result.error
    assert list_committed_parts(out) == {}
