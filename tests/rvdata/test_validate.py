"""validate_cache: clean caches pass; each kind of inconsistency is reported by name."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq

from rvdata.cache import validate_cache
from rvdata.cache.manifest import write_manifest
from tests.rvdata.test_cache import _parts, _write


def _cache(tmp_path: Path) -> Path:
    url = tmp_path / "c"
    _write(str(url), _parts())
    return url


def test_clean_caches_pass(tiny_cache, tmp_path):
    rep = validate_cache(tiny_cache.url, deep=True)
    assert rep.ok, rep.to_text()
    assert rep.checked["samples decoded"] == len(tiny_cache.samples)
    assert rep.checked["chunks"] > 0
    assert validate_cache(str(_cache(tmp_path))).ok


def test_missing_group_is_reported(tmp_path):
    url = _cache(tmp_path)
    shutil.rmtree(next(url.glob("parts/scene-b.*.zarr")))
    rep = validate_cache(str(url))
    assert any("scene-b" in p and "missing" in p for p in rep.problems), rep.problems


def test_wrong_shape_and_dtype_are_reported(tmp_path):
    url = _cache(tmp_path)
    meta_path = next(url.glob("parts/scene-a.*.zarr")) / "frames" / "cell_class" / "zarr.json"
    meta = json.loads(meta_path.read_text())
    meta["data_type"] = "int16"
    meta_path.write_text(json.dumps(meta))
    meta_path = next(url.glob("parts/scene-a.*.zarr")) / "sweeps" / "point_index" / "zarr.json"
    meta = json.loads(meta_path.read_text())
    meta["shape"][0] = 7
    meta_path.write_text(json.dumps(meta))
    problems = validate_cache(str(url)).problems
    assert any("cell_class" in p and "int16" in p for p in problems), problems
    assert any("point_index" in p and "shape" in p for p in problems), problems


def test_schema_violation_of_rvcache_json_is_reported(tmp_path):
    url = _cache(tmp_path)
    doc = json.loads((url / "rvcache.json").read_text())
    del doc["sensor"]
    doc["shape"]["T"] = 5
    (url / "rvcache.json").write_text(json.dumps(doc))
    problems = validate_cache(str(url)).problems
    assert any("sensor" in p for p in problems), problems
    assert any("shape/T" in p for p in problems), problems


def test_manifest_not_matching_the_parts_is_reported(tmp_path):
    url = _cache(tmp_path)
    rows = pq.read_table(url / "manifest.parquet").to_pylist()
    write_manifest(str(url), [r for r in rows if r["row"] != 1])  # a hole in part scene-a
    problems = validate_cache(str(url)).problems
    assert any("scene-a" in p and "manifest rows" in p for p in problems), problems
    assert any("scene-a" in p and "commit marker" in p for p in problems), problems


def test_uncommitted_part_in_manifest_is_reported(tmp_path):
    url = _cache(tmp_path)
    (url / "parts" / "scene-a.commit.json").unlink()
    rep = validate_cache(str(url))
    assert not rep.ok
    assert any("scene-a" in p and "never committed" in p for p in rep.problems)
    assert "problem" in rep.to_text()


def test_stored_derived_array_differing_from_its_derivation_is_reported(tmp_path):
    from rvdata.cache import PartWriter, write_cache_metadata
    from tests.rvdata.cache_factories import TINY_SENSOR, make_row, make_sample

    url = str(tmp_path / "c")
    write_cache_metadata(url, config={"num_sweeps": 3}, sensor=TINY_SENSOR, source="nuscenes", build_id="t")
    s = make_sample(1)
    w = PartWriter(url, "p", sensor=TINY_SENSOR, verify=False,  # a writer that skips the check
                   store=("warp_offset", "current_offset"))
    w.append(dict(s, current_offset=s["current_offset"] + 1), make_row(1))
    write_manifest(url, [w.commit()])
    assert validate_cache(url).ok  # structure is fine
    problems = validate_cache(url, deep=True).problems
    assert any("current_offset differs from its derivation" in p for p in problems), problems


def test_deep_validation_allows_another_cpus_ulp_in_derived_floats_but_not_a_changed_value() -> None:
    """A cache written on one CPU family is validated on another: float32 arctan2 may differ
    there by an ulp or two; a changed value is still a problem."""
    import numpy as np

    from rvdata.cache.validate import DERIVATION_MAX_ULP, _same_derivation

    derived = np.linspace(-3.1, 3.1, 64, dtype=np.float32).reshape(4, 16)
    two_ulp = np.nextafter(np.nextafter(derived, np.float32(9)), np.float32(9))
    assert _same_derivation(derived, two_ulp)
    far = derived.copy()
    for _ in range(DERIVATION_MAX_ULP + 1):
        far[1, 3] = np.nextafter(far[1, 3], np.float32(9))
    assert not _same_derivation(derived, far)
    changed = derived.copy()
    changed[0, 0] += 1e-3
    assert not _same_derivation(derived, changed)
    ints = np.arange(6, dtype=np.int32)
    assert not _same_derivation(ints, ints + np.array([0, 0, 0, 0, 0, 1], dtype=np.int32))
    assert not _same_derivation(derived, derived.astype(np.float64))
