"""The build reports the native images' loss per scene and in its summary; inspect shows it."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest

from pipelines.build import build_nuscenes
from pipelines.report import read_report
from rvdata.cache import inspect_cache


@pytest.fixture(scope="module")
def one_scene_build(tiny_nuscenes: Any, tmp_path_factory: pytest.TempPathFactory) -> str:
    out = tmp_path_factory.mktemp("native") / "cache"
    report = build_nuscenes(tiny_nuscenes.dataroot, tiny_nuscenes.version, out=str(out), workers=1,
                            quiet=True, scenes=[tiny_nuscenes.scene_names[0]])
    assert report.exit_code == 0
    return str(out)


def test_build_report_counts_every_point_of_the_native_images(one_scene_build: str) -> None:
    doc = read_report(one_scene_build)
    (scene,) = doc["scenes"]
    per_scene = scene["native_stats"]
    total = doc["summary"]["native_loss"]
    for key in ("points", "kept", "laser_rows", "dropped_collision", "dropped_too_close", "sweeps"):
        assert total[key] == per_scene[key]
    dropped = sum(per_scene[k] for k in ("dropped_nonfinite", "dropped_too_close", "dropped_out_of_fov",
                                         "dropped_collision"))
    assert per_scene["kept"] + dropped == per_scene["points"]
    # every firing written: the no-returns (about a quarter of the points) are "too close"
    assert 0.2 < per_scene["dropped_too_close"] / per_scene["points"] < 0.45
    assert per_scene["sweeps"] > 20
    # issue 29's targets on jittered sweeps that carry rings: >= 99 % kept, >= 99.9 % in their
    # laser's row, the rows checked against the points' own elevations
    assert total["laser_row_fraction"] >= 0.999
    assert total["kept_fraction"] >= 0.99
    assert total["worst_kept_fraction"] >= 0.99
    assert total["rings_measured"] >= 30 * total["sweeps"]  # nearly every ring of every sweep
    assert total["rings_agree"] == total["rings_measured"]
    assert 0 < total["ring_worst_error_deg"] < 1.33  # within a beam gap of the profile's row
    assert total["verified_row_fraction"] >= 0.999


def test_inspect_shows_the_native_rules_and_loss(one_scene_build: str) -> None:
    summary = inspect_cache(one_scene_build)
    text = summary.to_text()
    assert "native images: rows laser, collisions ordered" in text
    assert "rings checked on the points" in text
    assert f"kept {summary.native_loss['kept_fraction']:.2%} of the points >= min range" in text
    assert summary.to_dict()["native_loss"]["points"] == read_report(one_scene_build)["summary"]["native_loss"]["points"]
    Path(one_scene_build, "build_report.json").unlink()  # a cache copied without its report
    bare = inspect_cache(one_scene_build)
    assert bare.native_loss == {}
    assert "native images: rows laser, collisions ordered" in bare.to_text()
    assert "(build_report.json)" not in bare.to_text()


def test_a_build_with_another_sensors_profile_fails_its_scene_in_one_line(tiny_nuscenes: Any, tmp_path: Path) -> None:
    """--sensor vlp32c on HDL-32E sweeps: the rings' measured elevations are not the
    profile's, so the scene fails naming the sensor, a ring and both elevations."""
    scene = tiny_nuscenes.scene_names[0]
    report = build_nuscenes(tiny_nuscenes.dataroot, tiny_nuscenes.version, out=str(tmp_path / "c"), workers=1,
                            quiet=True, scenes=[scene], sensor="vlp32c")
    assert report.exit_code == 1
    (failed,) = read_report(str(tmp_path / "c"))["scenes"]
    assert failed["status"] == "failed"
    assert re.search(rf"scene {scene}: .*ring \d+ does not fit sensor 'vlp32c': its points' median elevation "
                     r"is [-+]\d+\.\d\d deg, the profile's row for it [-+]\d+\.\d\d deg", failed["reason"])
    assert "\n" not in failed["reason"]
