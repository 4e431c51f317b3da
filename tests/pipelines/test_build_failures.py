"""Failure isolation: on a copy of a synthetic dataset with one scene each broken in a
different way (a truncated .pcd.bin, a sweep of NaNs, a deleted ego pose, a broken
annotation chain), the other scenes are converted and committed, each failure names its
scene, file and problem in CACHE/build_report.json, and the build exits 1."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipelines.cli_rvdata import main
from pipelines.report import read_report
from pipelines.tasks import part_id_for
from rvdata.cache import list_committed_parts, open_cache
from rvdata.config import BuildConfig
from rvdata.frames import frame_schedule
from rvdata.sources.nuscenes import plan_nuscenes
from rvdata.synth import generate_nuscenes

VERSION = "v1.0-mini"


def _edit_table(root: Path, table: str, edit: Any) -> None:
    path = root / VERSION / f"{table}.json"
    path.write_text(json.dumps(edit(json.loads(path.read_text()))))


@pytest.fixture(scope="module")
def broken_dataset(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """5 scenes x 2 s: truncated, nan, no_pose, chain (broken), good (untouched)."""
    root = tmp_path_factory.mktemp("broken_nuscenes")
    summary = generate_nuscenes(root, scenes=5, seconds=2.0, seed=3, version=VERSION)
    plans = {p.scene: p for p in plan_nuscenes(root, VERSION)}
    names = dict(zip(("truncated", "nan", "no_pose", "chain", "good"), summary.scene_names,
                     strict=True))

    def used_sweep(scene: str) -> int:  # the current sweep of the scene's first frame
        return int(frame_schedule(plans[scene], BuildConfig()).sweep_indices[0, -1])

    truncated = plans[names["truncated"]].sweep_paths[used_sweep(names["truncated"])]
    with open(truncated, "r+b") as f:
        f.truncate(Path(truncated).stat().st_size - 7)
    nan_file = plans[names["nan"]].sweep_paths[used_sweep(names["nan"])]
    n = Path(nan_file).stat().st_size // 4
    np.full(n, np.nan, "<f4").tofile(nan_file)

    no_pose_token = plans[names["no_pose"]].sweep_tokens[used_sweep(names["no_pose"])]
    sd_table = json.loads((root / VERSION / "sample_data.json").read_text())
    pose_token = next(sd["ego_pose_token"] for sd in sd_table if sd["token"] == no_pose_token)
    _edit_table(root, "ego_pose", lambda rows: [r for r in rows if r["token"] != pose_token])

    samples = json.loads((root / VERSION / "sample.json").read_text())
    scene_tokens = {s["token"]: s["name"] for s in json.loads(
        (root / VERSION / "scene.json").read_text())}
    chain_samples = {s["token"] for s in samples if scene_tokens[s["scene_token"]] == names["chain"]}

    def break_chain(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
        victim = next(r for r in rows if r["sample_token"] in chain_samples and r["next"])
        victim["next"] = "0" * 32  # points to no annotation
        return rows

    _edit_table(root, "sample_annotation", break_chain)
    return {"root": str(root), "names": names, "truncated": truncated, "nan": nan_file}


@pytest.fixture(scope="module")
def broken_build(broken_dataset: dict[str, Any], tmp_path_factory: pytest.TempPathFactory
                 ) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("broken_build") / "cache"
    code = main(["build", "nuscenes", "--dataroot", broken_dataset["root"], "--version",
                 VERSION, "--out", str(out), "--workers", "2", "--quiet"])
    return {"code": code, "out": str(out), "report": read_report(str(out))}


def test_some_scenes_failed_exit_1(broken_build: dict[str, Any]) -> None:
    assert broken_build["code"] == 1
    assert broken_build["report"]["exit_code"] == 1


def test_each_failure_names_scene_file_and_problem(
    broken_build: dict[str, Any], broken_dataset: dict[str, Any]
) -> None:
    names = broken_dataset["names"]
    failed = {f["scene"]: f for f in broken_build["report"]["failed"]}
    assert set(failed) == {names["truncated"], names["nan"], names["chain"]}

    t = failed[names["truncated"]]
    assert t["stage"] == "convert"
    assert t["error_type"] == "InputError"
    assert t["path"] == broken_dataset["truncated"]
    assert names["truncated"] in t["reason"]
    assert broken_dataset["truncated"] in t["reason"]
    assert "multiple of 20" in t["reason"]

    n = failed[names["nan"]]
    assert n["path"] == broken_dataset["nan"]
    assert names["nan"] in n["reason"]
    assert "non-finite" in n["reason"]

    c = failed[names["chain"]]
    assert c["stage"] == "plan"
    assert c["path"].endswith("sample_annotation.json")
    assert names["chain"] in c["reason"]
    assert "chain" in c["reason"]


def test_missing_ego_pose_skips_and_counts_its_frames(
    broken_build: dict[str, Any], broken_dataset: dict[str, Any]
) -> None:
    names = broken_dataset["names"]
    scenes = {s["scene"]: s for s in broken_build["report"]["scenes"]}
    s = scenes[names["no_pose"]]
    assert s["status"] == "converted"
    assert s["frame_stats"]["skipped_bad_sweep"] >= 1
    assert any("ego pose" in reason for reason in s["bad_sweeps"].values())
    counters = broken_build["report"]["summary"]["frame_counters"]
    assert counters["skipped_bad_sweep"] == s["frame_stats"]["skipped_bad_sweep"]
    assert broken_build["report"]["summary"]["sweeps_unusable"] == len(s["bad_sweeps"])


def test_good_scenes_are_committed_and_readable(
    broken_build: dict[str, Any], broken_dataset: dict[str, Any]
) -> None:
    names = broken_dataset["names"]
    ok = {names["no_pose"], names["good"]}
    assert set(list_committed_parts(broken_build["out"])) == {part_id_for(s) for s in ok}
    cache = open_cache(broken_build["out"])
    assert set(cache.manifest.column("scene").to_pylist()) == ok
    assert len(cache) == broken_build["report"]["samples_in_manifest"] > 0
    assert cache[0]["features"].shape[0] == 5


def test_rerun_retries_only_the_failed_scenes(
    broken_build: dict[str, Any], broken_dataset: dict[str, Any],
    capsys: pytest.CaptureFixture[str],
) -> None:
    code = main(["build", "nuscenes", "--dataroot", broken_dataset["root"], "--version",
                 VERSION, "--out", broken_build["out"], "--workers", "2", "--quiet"])
    report = read_report(broken_build["out"])
    err = capsys.readouterr().err
    assert "frame/s" not in err  # --quiet: no progress bar ...
    assert "scenes converted" not in err  # ... and no summary
    assert code == 1
    assert report["summary"]["scenes_skipped"] == 2
    assert report["summary"]["scenes_failed"] == 3
    assert report["content_hash"] == broken_build["report"]["content_hash"]
