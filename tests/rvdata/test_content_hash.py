"""content_hash is reproducible from schemas/SPEC.md alone: the SPEC's pseudo-code, run on
the committed tiny cache tests/data/hash_vector/cache, gives the test vector the SPEC states
and the hash in each part's commit marker; the writer gives the same hash for the same content.

The committed caches (2 parts, K = 3, 4 x 16 images; part ``scene-a`` stores every optional
array, ``scene-b`` none): ``cache`` is rvcache 3.0 (sweep + frame tables), made by
``write_vector_cache`` (``python -m tests.rvdata.test_content_hash OUT`` writes a new one: new
attempt ids, the same hashes); ``cache_2`` is the same content as rvcache 2.0.0 wrote it (per-sample
arrays, ``features`` whole in ``scene-a``). The hash covers content, not layout: both give the
SPEC's vector, and rvdata reads both as the same samples.
"""

from __future__ import annotations

import json
import re
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest

from rvdata.errors import SchemaError

REPO = Path(__file__).resolve().parents[2]
VECTOR = REPO / "tests" / "data" / "hash_vector" / "cache"
VECTOR_2 = REPO / "tests" / "data" / "hash_vector" / "cache_2"  # rvcache 2.0.0, the same content
SPEC = REPO / "schemas" / "SPEC.md"


def spec_hash_code() -> str:
    text = SPEC.read_text()
    section = text[text.index("**content_hash, exactly**"):]
    return textwrap.dedent(re.search(r"```python\n(.*?)```", section, re.S).group(1))


def spec_vector() -> dict[str, str]:
    """The test vector as SPEC.md states it: part id -> content_hash."""
    text = SPEC.read_text()
    section = text[text.index("**Test vector**"):]
    line = section[: section.index("\n\n")]
    return dict(re.findall(r"`([A-Za-z0-9_.-]+)`: `([0-9a-f]{32})`", line))


def spec_inline_vector() -> str:
    """The SPEC's test vector without files: code that builds one stored sample and its row
    and asserts the hash SPEC.md states."""
    text = SPEC.read_text()
    section = text[text.index("**Test vector without files**"):]
    return textwrap.dedent(re.search(r"```python\n(.*?)```", section, re.S).group(1))


def write_vector_cache(url: str) -> list[Any]:
    from rvdata.cache import PartWriter, write_cache_metadata, write_manifest
    from rvdata.derive import OPTIONAL_STORED_KEYS
    from tests.rvdata.cache_factories import TINY_SENSOR, make_row, make_sample

    write_cache_metadata(url, config={"num_sweeps": 3, "class_map": {"vehicle": ["vehicle.car"]}},
                         sensor=TINY_SENSOR, source="nuscenes", build_id="hash-vector")
    parts = {
        "scene-a": ([(make_sample(i, num_objects=i % 3), make_row(i, "scene-a")) for i in range(3)],
                    OPTIONAL_STORED_KEYS),
        "scene-b": ([(make_sample(7, num_objects=1), make_row(0, "scene-b", variant=1))], ()),
    }
    infos = []
    for part_id, (items, store) in parts.items():
        with PartWriter(url, part_id, sensor=TINY_SENSOR, samples_per_shard=2, store=store) as w:
            for sample, row in items:
                w.append(sample, row)
            infos.append(w.commit())
    write_manifest(url, infos)
    return infos


def _markers(root: Path = VECTOR) -> dict[str, dict[str, Any]]:
    return {p.name.split(".")[0]: json.loads(p.read_text()) for p in (root / "parts").glob("*.commit.json")}


@pytest.mark.parametrize("root", [VECTOR, VECTOR_2], ids=["3.0", "2.0"])
def test_committed_vector_cache_is_small_and_complete(root):
    files = [p for p in root.rglob("*") if p.is_file()]
    assert sum(p.stat().st_size for p in files) < 1_000_000
    assert sorted(_markers(root)) == ["scene-a", "scene-b"]
    assert pq.read_table(root / "manifest.parquet").num_rows == 4
    version = json.loads((root / "rvcache.json").read_text())["format_version"]
    assert version == ("3.0.0" if root == VECTOR else "2.0.0")


@pytest.mark.parametrize("root", [VECTOR, VECTOR_2], ids=["3.0", "2.0"])
def test_spec_pseudo_code_reproduces_the_vector_and_the_markers(root):
    scope: dict[str, Any] = {}
    exec(compile(spec_hash_code(), "SPEC.md content_hash", "exec"), scope)
    vector = spec_vector()
    assert sorted(vector) == ["scene-a", "scene-b"], vector
    for part, marker in _markers(root).items():
        got = scope["content_hash"](str(root), marker["group"])
        assert got == vector[part] == marker["content_hash"], part


def test_spec_inline_vector_is_the_writers_hash(tmp_path):
    """The vector SPEC.md gives without files: its code asserts the stated hash with the SPEC's
    hash_samples, and rvdata's writer gives that hash for the same sample and row; one changed
    value (the box id) changes it."""
    from rvdata.cache import PartWriter, write_cache_metadata
    from rvdata.derive import derive_sample
    from rvdata.sensors import SensorSpec

    scope: dict[str, Any] = {}
    exec(compile(spec_hash_code(), "SPEC.md content_hash", "exec"), scope)
    exec(compile(spec_inline_vector(), "SPEC.md test vector", "exec"), scope)  # asserts the hash
    stated = re.search(r'== "([0-9a-f]{32})"', spec_inline_vector()).group(1)
    stored, row = scope["stored"], scope["row"]
    sensor = SensorSpec(name="vector", elevations_deg=(0.0,), width=2)
    url = str(tmp_path / "cache")
    write_cache_metadata(url, config={"num_sweeps": 2, "class_map": {"vehicle": ["vehicle.car"]}},
                         sensor=sensor, source="nuscenes", build_id="vector")
    with PartWriter(url, row["part"], sensor=sensor, samples_per_shard=1) as w:
        sample = {k: np.array(v, copy=True) for k, v in derive_sample(dict(stored)).items()}
        w.append(sample, {k: v for k, v in row.items() if k not in ("num_objects", "part", "row")})
        assert w.commit().content_hash == stated
    other = dict(stored, box_id=np.array(["car-e"], object))
    assert scope["hash_samples"]([(other, row)]) != stated


def test_the_2_0_and_3_0_vectors_read_as_the_same_samples_bit_for_bit():
    """The same content in both layouts: rvdata returns every key bit for bit alike, and
    exactly the samples write_vector_cache made (rvdata and zarr-python paths)."""
    from rvdata import open_cache
    from tests.rvdata.cache_factories import assert_same_sample, make_sample

    new, old = open_cache(str(VECTOR)), open_cache(str(VECTOR_2))
    made = {("scene-a", i): make_sample(i, num_objects=i % 3) for i in range(3)}
    made[("scene-b", 0)] = make_sample(7, num_objects=1)
    assert len(new) == len(old) == len(made)
    ids = new.manifest.column("sample_id").to_pylist()
    assert old.manifest.column("sample_id").to_pylist() == ids
    for i, sid in enumerate(ids):
        part, frame = sid.split("/")[0], int(sid.split("/")[1].removeprefix("token") or 0)
        reads = (new[i], old[i], new.read_zarr(i), old.read_zarr(i))
        for got in reads[1:]:  # the two layouts and both read paths: bit for bit alike
            assert_same_sample(got, reads[0], where=sid)
        # make_sample derives azimuth_current with this CPU's float32 arctan2, which may differ
        # from the vector's (written on another CPU family) by an ulp or two (README Limitations)
        assert_same_sample(reads[0], made[(part, frame)], where=sid, max_ulp=2)


def test_writer_gives_the_same_hash_for_the_same_content(tmp_path):
    """The committed content read back with plain zarr, written again by PartWriter."""
    import zarr

    from rvdata.cache import PartWriter, write_cache_metadata
    from rvdata.cache.codecs import FEATURE_CHANNEL_ARRAYS, STORED_ARRAYS
    from rvdata.derive import derive_sample

    spec = json.loads((VECTOR_2 / "rvcache.json").read_text())
    url = str(tmp_path / "again")
    write_cache_metadata(url, config=spec["config"], sensor=spec["sensor"], source="nuscenes", build_id="x")
    manifest = pq.read_table(VECTOR_2 / "manifest.parquet").to_pylist()
    vector = spec_vector()
    for part, marker in _markers(VECTOR_2).items():  # 2.0 content, written again as 3.0
        group = zarr.open_group(str(VECTOR_2 / marker["group"]), mode="r")
        store = tuple(group.attrs["rvcache"]["stored_derived"])
        with PartWriter(url, part, spec=spec, samples_per_shard=3, store=store) as w:
            for row in sorted((r for r in manifest if r["part"] == part), key=lambda r: r["row"]):
                stored = {name: group[name][row["row"]] for name in group.attrs["rvcache"]["arrays"]}
                features = stored.pop("features", None)
                if features is not None:
                    stored.update({n: features[:, c] for c, n in enumerate(FEATURE_CHANNEL_ARRAYS)})
                M = int(stored.pop("num_objects"))
                for a in STORED_ARRAYS:
                    if a.per_object:
                        stored[a.name] = stored[a.name][:M]
                sample = {k: np.array(v, copy=True) for k, v in derive_sample(stored).items()}
                try:
                    w.append(sample, {k: v for k, v in row.items()
                                      if k not in ("num_objects", "part", "row", "part_path")})
                except SchemaError as e:  # the writer re-derives the vector's float32 channels here
                    if "is not what rvdata.derive computes" not in str(e):
                        raise
                    pytest.skip(f"derived float32 values differ by an ulp on this CPU family "
                                f"(README Limitations): {e}")
            assert w.commit().content_hash == vector[part] == marker["content_hash"], part


@pytest.mark.parametrize("part", ["scene-a", "scene-b"])
def test_vector_changes_with_content(part, tmp_path):
    """A hash that ignored content would pass the tests above: one changed value changes it."""
    import shutil

    scope: dict[str, Any] = {}
    exec(compile(spec_hash_code(), "SPEC.md content_hash", "exec"), scope)
    root = tmp_path / "cache"
    shutil.copytree(VECTOR, root)
    rows = pq.read_table(root / "manifest.parquet")
    df = rows.to_pylist()
    for r in df:
        if r["part"] == part and r["row"] == 0:
            r["ego_speed_mps"] += 1e-9
    pq.write_table(rows.from_pylist(df, schema=rows.schema), root / "manifest.parquet")
    assert scope["content_hash"](str(root), _markers()[part]["group"]) != spec_vector()[part]


if __name__ == "__main__":
    for info in write_vector_cache(sys.argv[1]):
        print(f"`{info.part_id}`: `{info.content_hash}`")
