"""schemas/ stands on its own: the SPEC's example reads a cache with plain zarr + pyarrow,
rvcache.json passes its JSON Schema, and the manifest matches manifest.schema.json."""

from __future__ import annotations

import json
import re
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from rvdata import open_cache
from rvdata.cache import MANIFEST_SCHEMA
from tests.fixtures.cache import make_cache
from tests.rvdata.cache_factories import assert_same_sample

SCHEMAS = Path(__file__).resolve().parents[2] / "schemas"


def spec_example() -> str:
    text = (SCHEMAS / "SPEC.md").read_text()
    section = text[text.index("## 8. Worked example"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.fixture(scope="module")
def store_all_cache(tmp_path_factory, tiny_samples):
    """The tiny real samples stored with every optional array (the default derives them)."""
    from rvdata.derive import OPTIONAL_STORED_KEYS

    url = str(tmp_path_factory.mktemp("store_all") / "cache")
    make_cache(url, tiny_samples, store=OPTIONAL_STORED_KEYS)
    return url


@pytest.mark.parametrize("which", ["default", "store-all", "2.0"])
def test_spec_example_reads_the_same_sample(which, tiny_cache, store_all_cache):
    if which == "2.0":  # the committed 2.0.0 cache: the example reads the per-sample layout too
        from tests.rvdata.test_content_hash import VECTOR_2

        scope: dict = {"CACHE": str(VECTOR_2)}
        exec(compile(spec_example(), "SPEC.md example", "exec"), scope)
        assert_same_sample(scope["sample"], open_cache(str(VECTOR_2))[0], where="SPEC example (2.0)")
        return
    url = tiny_cache.url if which == "default" else store_all_cache
    scope = {"CACHE": url}
    exec(compile(spec_example(), "SPEC.md example", "exec"), scope)
    assert_same_sample(scope["sample"], open_cache(url)[0], where=f"SPEC example ({which})")
    assert_same_sample(scope["sample"], tiny_cache.samples[0])


def spec_block_reader() -> str:
    text = (SCHEMAS / "SPEC.md").read_text()
    section = text[text.index("## 10. Reading with zarr-python alone"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.mark.parametrize("which", ["default", "store-all", "vector"])
def test_spec_block_reader_reads_what_rvdata_reads(which, tiny_cache, store_all_cache):
    """Section 10's whole-shard reader (zarr-python alone) gives every manifest row's stored
    arrays as rvdata's read_stored does, bit for bit, and refuses a chunk never written."""
    from tests.rvdata.test_content_hash import VECTOR

    url = {"default": tiny_cache.url, "store-all": store_all_cache, "vector": str(VECTOR)}[which]
    scope: dict = {"CACHE": url}
    exec(compile(spec_block_reader(), "SPEC.md section 10", "exec"), scope)
    cache = open_cache(url)
    rows = cache.manifest.select(["part_path", "row"]).to_pylist()
    for i, r in enumerate(rows):
        got, want = scope["stored"][(r["part_path"], r["row"])], cache.read_stored(i)
        assert set(got) == set(want), (which, i)
        for k, w in want.items():
            g = np.asarray(got[k])
            same = list(g) == list(w) if w.dtype == object else (g.dtype, g.shape, g.tobytes()) == (
                w.dtype, w.shape, w.tobytes())
            assert same, (which, i, k)


def test_spec_block_reader_refuses_a_chunk_never_written(tiny_cache, tmp_path):
    import shutil

    import crc32c

    url = tmp_path / "cache"
    shutil.copytree(tiny_cache.url, url)
    group = open_cache(str(url)).manifest.column("part_path")[0].as_py()
    shard = url / group / "frames" / "num_objects" / "c" / "0"  # 1-d: rows only
    S = json.loads((url / group / "zarr.json").read_text())["attributes"]["rvcache"]["samples_per_shard"]
    raw = bytearray(shard.read_bytes())
    raw[16:32] = b"\xff" * 16  # row 1's index entry: never written, under a valid index crc32c
    raw[16 * S:16 * S + 4] = crc32c.crc32c(bytes(raw[:16 * S])).to_bytes(4, "little")
    shard.write_bytes(bytes(raw))
    with pytest.raises(AssertionError, match="row 1 never written"):
        exec(compile(spec_block_reader(), "SPEC.md section 10", "exec"), {"CACHE": str(url)})


def test_rvcache_json_matches_its_schema(tiny_cache):
    schema = json.loads((SCHEMAS / "rvcache.schema.json").read_text())
    doc = json.loads((Path(tiny_cache.url) / "rvcache.json").read_text())
    jsonschema.Draft202012Validator(schema).validate(doc)
    bad = dict(doc, format_version="one")
    assert list(jsonschema.Draft202012Validator(schema).iter_errors(bad))


def test_manifest_schema_file_matches_the_writer(tiny_cache):
    doc = json.loads((SCHEMAS / "manifest.schema.json").read_text())
    from rvdata.contract import FORMAT_VERSION

    assert doc["metadata"]["format_version"] == FORMAT_VERSION == MANIFEST_SCHEMA.metadata[b"format_version"].decode()
    assert [(f["name"], f["type"]) for f in doc["fields"]] == [(f.name, str(f.type)) for f in MANIFEST_SCHEMA]
    assert open_cache(tiny_cache.url).manifest.schema.remove_metadata() == MANIFEST_SCHEMA.remove_metadata()


def test_spec_tables_are_the_catalog():
    """SPEC.md's tables of the sample (section 3) and of the stored arrays (section 4) are the
    ones rvdata.cache.spec.catalog_tables generates from rvdata/contract.py, row for row."""
    from rvdata.cache.spec import catalog_tables

    text = (SCHEMAS / "SPEC.md").read_text()
    for name, table in catalog_tables().items():
        assert table in text, f"SPEC.md lacks the generated {name} table:\n{table}"
    section3 = text[text.index("## 3. The sample"):text.index("## 4. Stored arrays")]
    rows = [line for line in section3.splitlines() if line.startswith("| ") and not line.startswith("| key")]
    assert len(rows) == len(catalog_tables()["sample"].splitlines()) - 2  # nothing else listed


def test_rvcache_json_describes_every_stored_array_of_the_catalog(tiny_cache):
    from rvdata.cache.tables import TABLE_ARRAYS

    doc = json.loads((Path(tiny_cache.url) / "rvcache.json").read_text())
    assert set(doc["stored_arrays"]) == set(TABLE_ARRAYS)
    for path, a in TABLE_ARRAYS.items():
        assert doc["stored_arrays"][path]["dtype"] == a.dtype
        assert doc["stored_arrays"][path]["dims"][1:] == list(a.dims)



def test_json_schema_agrees_with_the_catalog():
    """rvcache.schema.json's constants are the catalog's: channel and field names, dtypes,
    readable major versions."""
    from rvdata.cache.spec import READABLE_MAJORS
    from rvdata.contract import (
        AUGMENTATION_FIELDS,
        BOX_FIELDS,
        CATALOG,
        FEATURE_CHANNELS,
        FORMAT_VERSION,
        OFFSET_CHANNELS,
    )

    schema = json.loads((SCHEMAS / "rvcache.schema.json").read_text())
    channels = schema["properties"]["channels"]["properties"]
    assert channels["features"]["const"] == list(FEATURE_CHANNELS)
    assert channels["offsets"]["const"] == list(OFFSET_CHANNELS)
    assert channels["box_fields"]["const"] == list(BOX_FIELDS)
    assert channels["augmentation"]["const"] == list(AUGMENTATION_FIELDS)
    assert {a.dtype for a in CATALOG} <= set(schema["$defs"]["array"]["properties"]["dtype"]["enum"])
    pattern = re.compile(schema["properties"]["format_version"]["pattern"])
    assert pattern.match(FORMAT_VERSION)
    assert all(pattern.match(f"{m}.0.0") for m in READABLE_MAJORS)
    assert not pattern.match(f"{max(READABLE_MAJORS) + 1}.0.0")
