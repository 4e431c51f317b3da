"""rvcache 2.0: native images by laser rows and neighbour columns, and how 1.x caches are read.

A 1.x cache holds the same arrays; only how its native images were built differs (nearest
elevation, cell losers dropped). This reader reads it and says so in ``cache.spec``; a 3.x
cache is refused naming both versions (test_cache_integrity).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rvdata import open_cache
from rvdata.cache import validate_cache
from rvdata.contract import FORMAT_VERSION
from rvdata.errors import SchemaError
from rvdata.sensors import SensorSpec
from tests.rvdata.cache_factories import assert_same_sample
from tests.rvdata.test_cache import _parts, _write


def _as_version_1(url: Path) -> None:
    """Rewrite a cache written by this writer as rvcache 1.0.0 wrote it: the version in
    rvcache.json, the group attributes and the commit markers, and no native rules."""
    meta = url / "rvcache.json"
    doc = json.loads(meta.read_text())
    doc["format_version"] = "1.0.0"
    for key in ("native_rows", "native_collisions"):
        doc["sensor"].pop(key)
        doc["config"].get("sensor_spec", {}).pop(key, None)
    meta.write_text(json.dumps(doc))
    for path in [*url.glob("parts/*.commit.json"), *url.glob("parts/*.zarr/zarr.json")]:
        text = path.read_text()
        assert f'"format_version": "{FORMAT_VERSION}"' in text.replace('":"', '": "'), path
        path.write_text(text.replace(FORMAT_VERSION, "1.0.0"))


def test_this_writer_writes_2_0_with_its_native_rules(tmp_path: Path) -> None:
    url = tmp_path / "c"
    _write(str(url), _parts(1, 1))
    cache = open_cache(str(url))
    assert FORMAT_VERSION == "2.0.0"
    assert cache.spec["format_version"] == "2.0.0"
    sensor = SensorSpec.from_dict(cache.spec["sensor"])
    assert (sensor.native_rows, sensor.native_collisions) == ("laser", "drop")  # TINY_SENSOR's defaults


def test_a_1x_cache_is_read_and_says_its_native_rows_are_nearest_elevation(tmp_path: Path) -> None:
    url = tmp_path / "c"
    parts = _parts(2, 1)
    _write(str(url), parts)
    _as_version_1(url)
    cache = open_cache(str(url))
    assert cache.spec["format_version"] == "1.0.0"
    assert cache.spec["sensor"]["native_rows"] == "elevation"
    assert cache.spec["sensor"]["native_collisions"] == "drop"
    sensor = SensorSpec.from_dict(json.loads((url / "rvcache.json").read_text())["sensor"])
    assert (sensor.native_rows, sensor.native_collisions) == ("elevation", "drop")  # absent = 1.x
    samples = [s for items in parts.values() for s, _ in items]
    assert len(cache) == len(samples)
    for i, s in enumerate(samples):
        assert_same_sample(cache[i], s, where=f"1.x sample {i}")
    assert validate_cache(str(url)).ok


def test_a_group_of_another_major_version_than_rvcache_json_is_refused(tmp_path: Path) -> None:
    url = tmp_path / "c"
    _write(str(url), _parts(1, 1))
    meta = url / "rvcache.json"
    doc = json.loads(meta.read_text())
    doc["format_version"] = "1.0.0"  # parts still say 2.0.0: a mixed cache is not read silently
    meta.write_text(json.dumps(doc))
    cache = open_cache(str(url))
    with pytest.raises(SchemaError, match=r"2\.0\.0.*1\.0\.0|1\.0\.0.*2\.0\.0"):
        cache[0]
