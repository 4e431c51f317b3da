"""Native images by laser rows and neighbour columns (since 2.0), and how 1.x and 2.x caches
are read.

1.x and 2.x caches hold the per-sample arrays (one row per sample of every array); 1.x's
native images were built by nearest elevation with cell losers dropped. This reader (3.x:
sweep + frame tables) reads both and says how 1.x was built in ``cache.spec``; a 4.x cache is
refused naming both versions (test_cache_integrity). The 2.x cache is the committed
tests/data/hash_vector/cache_2 (rvcache 2.0.0 as its writer wrote it).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from rvdata import open_cache
from rvdata.cache import validate_cache
from rvdata.contract import FORMAT_VERSION
from rvdata.errors import SchemaError
from rvdata.sensors import SensorSpec
from tests.rvdata.cache_factories import TINY_SENSOR, assert_same_sample, make_sample
from tests.rvdata.test_cache import _parts, _write
from tests.rvdata.test_content_hash import VECTOR, VECTOR_2

VECTOR_2_SAMPLES = [make_sample(i, num_objects=i % 3) for i in range(3)] + [make_sample(7, num_objects=1)]


def _as_version_1(url: Path) -> None:
    """Rewrite the 2.0.0 cache at ``url`` as rvcache 1.0.0 wrote it: the version in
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
        assert '"format_version": "2.0.0"' in text.replace('":"', '": "'), path
        path.write_text(text.replace("2.0.0", "1.0.0"))


def test_this_writer_writes_3_1_with_its_native_rules(tmp_path: Path) -> None:
    url = tmp_path / "c"
    _write(str(url), _parts(1, 1))
    cache = open_cache(str(url))
    assert FORMAT_VERSION == "3.1.0"
    assert cache.spec["format_version"] == "3.1.0"
    sensor = SensorSpec.from_dict(cache.spec["sensor"])
    assert (sensor.native_rows, sensor.native_collisions) == ("laser", "drop")  # TINY_SENSOR's defaults
    assert sensor == TINY_SENSOR  # the profile is stored whole: ring order, offsets, beam origin
    assert cache.spec["sensor"]["ring_order"] == "lowest_first"


def test_a_3_0_cache_reads_with_the_old_sensor_defaults() -> None:
    """rvcache.json of a 3.0 cache has no ring order, azimuth offsets or beam origin: they
    are what a 3.0 cache meant (ring 0 = lowest laser, none, none)."""
    cache = open_cache(str(VECTOR))
    assert cache.spec["format_version"] == "3.0.0"
    assert "ring_order" not in json.loads((VECTOR / "rvcache.json").read_text())["sensor"]
    sensor = SensorSpec.from_dict(cache.spec["sensor"])
    assert (sensor.ring_order, sensor.azimuth_offsets_deg, sensor.beam_origin_m) == ("lowest_first", (), 0.0)
    assert sensor.ring_to_row([0, sensor.height - 1]).tolist() == [sensor.height - 1, 0]


@pytest.mark.parametrize("version", ["2.0.0", "1.0.0"])
def test_a_1x_or_2x_cache_is_read_as_its_samples(version: str, tmp_path: Path) -> None:
    url = tmp_path / "c"
    shutil.copytree(VECTOR_2, url)
    if version == "1.0.0":
        _as_version_1(url)
    cache = open_cache(str(url))
    assert cache.spec["format_version"] == version
    rules = ("elevation", "drop") if version == "1.0.0" else ("laser", "drop")
    assert (cache.spec["sensor"]["native_rows"], cache.spec["sensor"]["native_collisions"]) == rules
    if version == "1.0.0":
        sensor = SensorSpec.from_dict(json.loads((url / "rvcache.json").read_text())["sensor"])
        assert (sensor.native_rows, sensor.native_collisions) == ("elevation", "drop")  # absent = 1.x
    assert len(cache) == len(VECTOR_2_SAMPLES)
    for i, s in enumerate(VECTOR_2_SAMPLES):
        # VECTOR_2_SAMPLES are derived on this CPU: float32 arctan2 may differ by an ulp or two
        # from the CPU family that wrote the vector (README Limitations)
        assert_same_sample(cache[i], s, where=f"{version} sample {i}", max_ulp=2)
        stored = cache.read_stored(i)
        first = {k: v.copy() for k, v in stored.items()}
        cache.read_stored((i + 1) % len(cache))  # a later read leaves the caller's arrays alone
        assert all(v.tobytes() == first[k].tobytes() for k, v in stored.items() if v.dtype != object)
    assert validate_cache(str(url), deep=True).ok


def test_a_group_of_another_major_version_than_rvcache_json_is_refused(tmp_path: Path) -> None:
    url = tmp_path / "c"
    _write(str(url), _parts(1, 1))
    meta = url / "rvcache.json"
    doc = json.loads(meta.read_text())
    doc["format_version"] = "2.0.0"  # parts still say 3.1.0: a mixed cache is not read silently
    meta.write_text(json.dumps(doc))
    cache = open_cache(str(url))
    with pytest.raises(SchemaError, match=r"3\.1\.0.*2\.0\.0|2\.0\.0.*3\.1\.0"):
        cache[0]


@pytest.mark.parametrize("old", ["2.0.0", "1.0.0"])
def test_a_build_into_a_1x_or_2x_cache_is_refused_naming_both_versions(old: str) -> None:
    """The 3.0 writer never adds 3.0 parts to an older cache (a reader refuses a mix)."""
    from pipelines.store import CacheState, check_compatible
    from rvdata.errors import ConfigError

    state = CacheState(has_metadata=True, stored_config={}, source="nuscenes", format_version=old)
    with pytest.raises(ConfigError, match=rf"rvcache {old}.*rvcache {FORMAT_VERSION}.*--force"):
        check_compatible("CACHE", state, {}, "nuscenes")
    check_compatible("CACHE", CacheState(has_metadata=True, stored_config={}, source="nuscenes",
                                         format_version=FORMAT_VERSION), {}, "nuscenes")

