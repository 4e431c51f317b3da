"""rvcache write -> read: the same contract assertions on every backend; storage choices; manifest."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rvdata import open_cache
from rvdata.cache import (
    PartWriter,
    list_committed_parts,
    write_cache_metadata,
    write_manifest,
)
from rvdata.cache.manifest import COLUMN_NAMES
from rvdata.derive import OFFSET_KEYS
from rvdata.errors import ConfigError, SchemaError
from tests.rvdata.cache_factories import TINY_SENSOR, assert_same_sample, make_row, make_sample


def _write(url, parts, *, storage_options=None, samples_per_shard=2, store=None):
    write_cache_metadata(url, config={"num_sweeps": 3}, sensor=TINY_SENSOR, source="nuscenes",
                         build_id="test", storage_options=storage_options)
    infos = []
    for part_id, items in parts.items():
        w = PartWriter(url, part_id, sensor=TINY_SENSOR.to_dict(), storage_options=storage_options,
                       samples_per_shard=samples_per_shard, store=store)
        for s, r in items:
            w.append(s, r)
        infos.append(w.commit())
    write_manifest(url, infos, storage_options=storage_options)
    return infos


def _parts(n_a=3, n_b=2):
    return {
        "scene-a": [(make_sample(i, num_objects=i % 3), make_row(i, "scene-a")) for i in range(n_a)],
        "scene-b": [(make_sample(10 + i, num_objects=4), make_row(i, "scene-b")) for i in range(n_b)],
    }


@pytest.fixture(params=["local", "memory", "s3"])
def backend(request, tmp_path):
    """(cache url, storage options) on each storage backend."""
    if request.param == "local":
        return str(tmp_path / "cache"), None
    if request.param == "memory":
        return f"memory://rvcache-test-{tmp_path.name}", None
    server = request.getfixturevalue("s3_server")
    return request.getfixturevalue("s3_url"), dict(server.storage_options)


def test_roundtrip_every_key_every_backend(backend):
    url, so = backend
    parts = _parts()
    infos = _write(url, parts, storage_options=so)
    cache = open_cache(url, **(so or {}))
    pairs = [p for items in parts.values() for p in items]
    assert len(cache) == len(pairs) == sum(i.num_samples for i in infos)
    assert cache.spec["format_version"] == "3.1.0"
    assert cache.spec["shape"] == {"K": 3, "H": 4, "W": 16, "T": 6}
    assert cache.manifest.column_names == list(COLUMN_NAMES)
    for i, (sample, row) in enumerate(pairs):
        assert_same_sample(cache[i], sample, where=f"fast {i}")
        m = {c: cache.manifest[c][i].as_py() for c in COLUMN_NAMES}
        assert {k: m[k] for k in row} == row
        assert m["num_objects"] == len(sample["boxes"])
    assert_same_sample(cache[-1], pairs[-1][0])
    assert_same_sample(cache.read_zarr(1), pairs[1][0], where="zarr-python path")
    for got, j in zip(cache.read_many([4, 0, 2, 0]), [4, 0, 2, 0], strict=True):
        assert_same_sample(got, pairs[j][0], where=f"read_many {j}")
    with pytest.raises(IndexError):
        cache[len(pairs)]


@pytest.mark.parametrize("store", [(), OFFSET_KEYS, None], ids=["derive-all", "offsets", "default"])
def test_storage_choices_return_the_same_dict_and_hash(tmp_path, store):
    parts = _parts(3, 1)
    infos = _write(str(tmp_path / "c"), parts, store=store)
    ref = _write(str(tmp_path / "ref"), parts, samples_per_shard=5)
    cache = open_cache(str(tmp_path / "c"))
    for i, (s, _) in enumerate(p for items in parts.values() for p in items):
        assert_same_sample(cache[i], s)
    # the content hash covers the content, not how it is stored or sharded
    assert [i.content_hash for i in infos] == [i.content_hash for i in ref]
    other = _write(str(tmp_path / "other"), {"scene-a": [(make_sample(99), make_row(0))]})
    assert other[0].content_hash != infos[0].content_hash


def test_real_samples_roundtrip(tiny_cache):
    cache = open_cache(tiny_cache.url)
    assert len(cache) == len(tiny_cache.samples)
    for i, s in enumerate(tiny_cache.samples):
        assert_same_sample(cache[i], s, where=tiny_cache.rows[i]["sample_id"])
    assert cache.manifest["sample_id"].to_pylist() == [r["sample_id"] for r in tiny_cache.rows]
    assert set(cache.manifest["variant"].to_pylist()) == {0, 1}


def test_committed_parts_listed_without_manifest(tmp_path):
    url = str(tmp_path / "c")
    parts = _parts()
    infos = _write(url, parts)
    (tmp_path / "c" / "manifest.parquet").unlink()
    with pytest.raises(SchemaError, match="no manifest"):
        open_cache(url)
    listed = list_committed_parts(url)
    assert sorted(listed) == ["scene-a", "scene-b"]
    for info in infos:
        got = listed[info.part_id]
        assert (got.num_samples, got.content_hash, got.group, got.rows) == (
            info.num_samples, info.content_hash, info.group, info.rows)
    # append mode: old parts + a new one, manifest rewritten over all of them
    w = PartWriter(url, "scene-c", sensor=TINY_SENSOR)
    w.append(make_sample(50), make_row(0, "scene-c"))
    w.commit()
    write_manifest(url, list_committed_parts(url).values())
    cache = open_cache(url)
    assert len(cache) == 6
    assert cache.manifest["part"].to_pylist()[-1] == "scene-c"
    assert_same_sample(cache[5], make_sample(50))


def test_manifest_lists_only_what_it_lists(tmp_path):
    url = str(tmp_path / "c")
    infos = _write(url, _parts())
    w = PartWriter(url, "scene-late", sensor=TINY_SENSOR)
    w.append(make_sample(7), make_row(0, "scene-late"))
    w.commit()  # committed, but the manifest was written before it
    assert len(open_cache(url)) == sum(i.num_samples for i in infos)


def test_recommit_makes_a_new_attempt_and_old_manifest_still_reads(tmp_path):
    url = str(tmp_path / "c")
    first = _write(url, {"scene-a": [(make_sample(1), make_row(1))]})
    old = open_cache(url)
    w = PartWriter(url, "scene-a", sensor=TINY_SENSOR)
    w.append(make_sample(2), make_row(2))
    second = w.commit()
    assert second.group != first[0].group
    assert list_committed_parts(url)["scene-a"].group == second.group
    assert_same_sample(old[0], make_sample(1))  # readers of the old manifest are unaffected


def test_writer_rejects_bad_input_naming_the_sample(tmp_path):
    url = str(tmp_path / "c")
    w = PartWriter(url, "scene-a", sensor=TINY_SENSOR, store=())
    s = make_sample(0)
    bad_row = make_row(0)
    del bad_row["split"]
    with pytest.raises(SchemaError, match=r"scene-a/0/0.*missing \['split'\]"):
        w.append(s, bad_row)
    with pytest.raises(SchemaError, match="timestamp_us"):
        w.append(s, {**make_row(0), "timestamp_us": "soon"})
    wrong = dict(s, valid=s["valid"][:, :2])
    with pytest.raises(SchemaError, match="valid has shape"):
        w.append(wrong, make_row(0))
    tampered = dict(s, warp_offset=s["warp_offset"] + np.float32(0.5))
    with pytest.raises(SchemaError, match=r"warp_offset is not what rvdata\.derive computes"):
        w.append(tampered, make_row(0))
    w.append(s, make_row(0))
    with pytest.raises(SchemaError, match="appears twice"):
        w.append(make_sample(1), make_row(0))
    w.abort()
    assert not list(tmp_path.glob("c/parts/*.zarr"))
    stores_all = PartWriter(url, "scene-b", sensor=TINY_SENSOR)  # stores the derived arrays too
    with pytest.raises(SchemaError, match="warp_offset is not what"):
        stores_all.append(tampered, make_row(0))
    stores_all.abort()
    with pytest.raises(ConfigError, match="part id"):
        PartWriter(url, "../escape", sensor=TINY_SENSOR)
    with pytest.raises(ConfigError, match="not optional stored arrays"):
        PartWriter(url, "p", sensor=TINY_SENSOR, store=("features",))


def test_exception_in_with_block_aborts(tmp_path):
    url = str(tmp_path / "c")
    def write_then_fail() -> None:
        with PartWriter(url, "scene-a", sensor=TINY_SENSOR, samples_per_shard=1) as w:
            w.append(make_sample(0), make_row(0))
            w.append(make_sample(1), make_row(1))  # a shard was flushed to storage
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        write_then_fail()
    assert list_committed_parts(url) == {}
    assert not list(tmp_path.glob("c/parts/*"))


def test_duplicate_sample_ids_across_parts_are_refused(tmp_path):
    url = str(tmp_path / "c")
    parts = {"p1": [(make_sample(0), make_row(0, "s"))], "p2": [(make_sample(1), make_row(0, "s"))]}
    with pytest.raises(SchemaError, match="appears in rows 0 and 1"):
        _write(url, parts)


def test_empty_part_commits(tmp_path):
    url = str(tmp_path / "c")
    _write(url, {"empty": [], "scene-a": [(make_sample(3), make_row(3))]})
    info = list_committed_parts(url)["empty"]
    assert info.num_samples == 0
    assert info.rows == ()
    assert len(open_cache(url)) == 1


def test_spec_json_describes_the_arrays(tmp_path):
    url = str(tmp_path / "c")
    _write(url, _parts(1, 1))
    spec = json.loads((tmp_path / "c" / "rvcache.json").read_text())
    assert spec["stored_arrays"]["sweeps/range_m"]["dims"] == ["sweep_row", "row", "col"]
    assert spec["stored_arrays"]["frames/current_index"]["dims"] == ["sample", "pair", "row", "col"]
    assert spec["stored_arrays"]["frames/sweep_rows"]["dims"] == ["sample", "sweep"]
    assert spec["sample_keys"]["features"]["dtype"] == "float32"
    assert set(spec["derived_keys"]) == {"features", "valid", "warp_offset", "current_offset"}


def test_object_store_part_is_staged_locally_until_commit(s3_server, s3_url):
    so = dict(s3_server.storage_options)
    fs = s3_server.filesystem()
    w = PartWriter(s3_url, "scene-a", sensor=TINY_SENSOR, storage_options=so, samples_per_shard=1)
    for i in range(3):
        w.append(make_sample(i), make_row(i))  # shards flushed, but only to the local stage
    stage = w._stage
    assert stage is not None
    fs.invalidate_cache()
    assert not fs.exists(f"{s3_url}/parts")
    w.abort()
    assert not Path(stage).exists()
    w = PartWriter(s3_url, "scene-a", sensor=TINY_SENSOR, storage_options=so)
    w.append(make_sample(5), make_row(5))
    info = w.commit()
    assert info.nbytes == fs.du(f"{s3_url}/{info.group}")
    assert list(list_committed_parts(s3_url, so)) == ["scene-a"]


def test_writer_takes_the_spec_dict_and_checks_its_shape(tmp_path):
    url = str(tmp_path / "c")
    assert list_committed_parts(url) == {}  # nothing there yet
    spec = write_cache_metadata(url, config={"num_sweeps": 3}, sensor=TINY_SENSOR, source="nuscenes",
                                build_id="b")
    w = PartWriter(url, "p", spec=spec)
    w.append(make_sample(0), make_row(0))
    w.commit()
    bad = PartWriter(url, "q", spec={**spec, "shape": {**spec["shape"], "K": 5}})
    with pytest.raises(SchemaError, match=r"features has shape \(3, 6, 4, 16\), expected \(5, 6, 4, 16\)"):
        bad.append(make_sample(1), make_row(1))
    bad.abort()
    with pytest.raises(ConfigError, match="sensor="):
        PartWriter(url, "r")
