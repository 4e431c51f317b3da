"""`rvdata synth --format mcap-*` and `rvdata build mcap` end to end, on the build machinery.

The MCAP cache of tiny_nuscenes' first scene equals the nuScenes cache of that scene
(sample for sample, box ids mapped); a truncated log in the same input folder fails alone
with an error naming the file, the topic and the time.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipelines.build import build_nuscenes
from pipelines.build_mcap import build_mcap
from pipelines.cli_rvdata import main
from pipelines.report import read_report
from rvdata.cache import open_cache
from rvdata.contract import check_sample
from rvdata.sources.mcap import McapSourceConfig, plan_mcap_file
from rvdata.sources.mcap_file import McapIndex
from rvdata.synth import SimulatedScene, SynthConfig, simulate_scene
from rvdata.synth.mcap_writer import entity_id, write_mcap_scene
from tests.fixtures.synth import TINY

SCENE = "scene-0061"
BOX_KEYS = ("boxes", "box_valid", "box_class", "box_id", "box_num_points", "cell_instance")


@pytest.fixture(scope="module")
def sim() -> SimulatedScene:
    """tiny_nuscenes' first scene, simulated."""
    cfg = SynthConfig(seconds=TINY["seconds"], seed=TINY["seed"], sensor=TINY["sensor"])  # type: ignore[arg-type]
    return simulate_scene(0, config=cfg)


@pytest.fixture(scope="module")
def inputs(sim: SimulatedScene, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder: scene-0061.mcap (Foxglove) and broken.mcap (the same log, cut in half)."""
    root = tmp_path_factory.mktemp("mcap_build") / "logs"
    root.mkdir()
    good = root / f"{SCENE}.mcap"
    write_mcap_scene(sim, good, "foxglove", scene=SCENE, version=TINY["version"])  # type: ignore[arg-type]
    raw = good.read_bytes()
    (root / "broken.mcap").write_bytes(raw[: McapIndex(str(good)).chunks[5].start_offset + 1000])
    return root


def _rows_by_time(url: str) -> dict[int, int]:
    rows = open_cache(url).manifest.to_pylist()
    return {int(r["timestamp_us"]): i for i, r in enumerate(rows) if r["variant"] == 0}


@pytest.fixture(scope="module")
def pool_build(inputs: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """`rvdata build mcap --input FOLDER` on the local pool: (cache, exit code)."""
    out = tmp_path_factory.mktemp("mcap_cache") / "cache"
    rc = main(["build", "mcap", "--input", str(inputs), "--out", str(out), "--workers", "1",
               "--quiet"])
    return out, rc


def test_build_mcap_cli_equals_nuscenes_cache(
    inputs: Path, pool_build: tuple[Path, int], tiny_nuscenes: Any, tmp_path: Path
) -> None:
    mcap_out, rc = pool_build
    nus_out = tmp_path / "nus_cache"
    assert rc == 1  # one file failed
    report = read_report(str(mcap_out))
    assert report["source"] == "mcap-foxglove"
    status = {s["scene"]: s for s in report["scenes"]}
    assert {k: v["status"] for k, v in status.items()} == {SCENE: "converted", "broken": "failed"}
    reason = status["broken"]["reason"]
    assert str(inputs / "broken.mcap") in reason
    assert "/lidar_top" in reason
    assert "truncated" in reason
    assert "log time" in reason

    ref = build_nuscenes(tiny_nuscenes.dataroot, tiny_nuscenes.version, out=str(nus_out),
                         scenes=[SCENE], workers=1, quiet=True)
    assert ref.exit_code == 0
    a, b = open_cache(str(nus_out)), open_cache(str(mcap_out))
    assert b.spec["source"] == "mcap-foxglove"
    ra, rb = _rows_by_time(str(nus_out)), _rows_by_time(str(mcap_out))
    assert sorted(ra) == sorted(rb)
    assert len(ra) > 5
    mrow = b.manifest.to_pylist()[rb[min(rb)]]
    assert mrow["source"] == "mcap-foxglove"
    assert mrow["source_frame_id"] == str(min(rb) * 1000)
    for t in sorted(ra):
        sa, sb = a[ra[t]], b[rb[t]]
        check_sample(sb, K=5, H=32, W=1088)
        for key in sa:
            if key in BOX_KEYS:
                continue
            if sa[key].dtype.kind == "f":
                np.testing.assert_allclose(sa[key], sb[key], rtol=1e-6, atol=1e-5, err_msg=key)
            else:
                np.testing.assert_array_equal(sa[key], sb[key], err_msg=key)
        mapped = np.array([entity_id(str(i)) for i in sa["box_id"]], dtype=object)
        ia = np.argsort(mapped.astype(str), kind="stable")
        ib = np.argsort(sb["box_id"].astype(str), kind="stable")
        assert list(mapped[ia]) == list(sb["box_id"][ib])
        np.testing.assert_allclose(sa["boxes"][ia], sb["boxes"][ib], rtol=0, atol=1e-5)
        for key in ("box_valid", "box_class", "box_num_points"):
            np.testing.assert_array_equal(sa[key][ia], sb[key][ib], err_msg=key)


def test_rerun_skips_and_ray_gives_the_same_part(
    inputs: Path, pool_build: tuple[Path, int], ray_cluster: str, tmp_path: Path
) -> None:
    mcap_out, _ = pool_build
    before = read_report(str(mcap_out))
    hash_of = {s["scene"]: s["content_hash"] for s in before["scenes"]}
    again = build_mcap([inputs], out=str(mcap_out), workers=1, quiet=True)
    assert {s.scene: s.status for s in again.scenes} == {SCENE: "skipped", "broken": "failed"}
    ray = build_mcap([inputs / f"{SCENE}.mcap"], out=str(tmp_path / "ray"), engine="ray",
                     quiet=True)
    assert ray.exit_code == 0
    assert ray.engine == "ray"
    assert ray.part_hashes == {SCENE: hash_of[SCENE]}


def test_unlabelled_ros2_log_builds_a_cache_with_empty_labels(sim: SimulatedScene, tmp_path: Path) -> None:
    log = tmp_path / f"{SCENE}.mcap"
    write_mcap_scene(sim, log, "ros2", scene=SCENE, annotations=False)
    report = build_mcap([log], out=str(tmp_path / "cache"), workers=1, quiet=True)
    assert report.exit_code == 0
    cache = open_cache(str(tmp_path / "cache"))
    assert cache.spec["source"] == "mcap-ros2"
    assert len(cache) == report.samples_in_manifest > 5
    assert set(cache.manifest.column("num_objects").to_pylist()) == {0}
    for i in (0, len(cache) - 1):
        sample = cache[i]
        check_sample(sample, K=5, H=32, W=1088)
        assert sample["boxes"].shape == (0, 7, 7)
        assert (sample["cell_instance"] == -1).all()
        assert sample["valid"].any()


def test_synth_cli_writes_ros2_logs(tmp_path: Path) -> None:
    out = tmp_path / "ros2"
    assert main(["synth", str(out), "--scenes", "1", "--seconds", "1", "--format", "mcap-ros2"]) == 0
    (path,) = sorted(out.glob("*.mcap"))
    assert path.name == f"{SCENE}.mcap"
    assert not list(out.glob(".*partial"))
    plan = plan_mcap_file(str(path), McapSourceConfig.defaults("ros2"))
    assert plan.source == "mcap-ros2"
    assert plan.num_sweeps == 11  # keyframes 0.5 s apart: 10 sweeps at 20 Hz + 1
    assert plan.tracks
    assert plan.is_keyframe.sum() == 2
    again = tmp_path / "again"
    assert main(["synth", str(again), "--scenes", "1", "--seconds", "1", "--format", "mcap-ros2"]) == 0
    assert (again / path.name).read_bytes() == path.read_bytes()  # deterministic for a seed
