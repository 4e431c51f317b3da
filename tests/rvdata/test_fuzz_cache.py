"""Damaged and hostile caches: every read path gives correct data or an RVDataError.

Each case copies a small real cache (tests/rvdata/cache_factories.py samples, 2 parts, 2
samples per shard) and damages it as a hostile or unlucky user would: manifest rows,
rvcache.json, zarr.json, shard indexes, chunk bytes (with and without a matching crc32c),
commit markers, missing files. A child process (tests/rvdata/fuzz_child.py) then opens each
under an address-space cap and a time limit and runs open_cache, every sample (fast path,
read_many, zarr-python), validate, validate --deep and inspect. Required of every case:
* each operation returns the pristine sample at the same part and row, or raises an
  RVDataError with a one-line message (never another exception, a hang or a memory bomb);
* no file outside the cache root is opened (an audit hook watches every ``open``);
* whatever the reader refuses, ``validate --deep`` reports.
The named cases include every probe of issue 17; the default run adds a few seeded random
mutations (bytes flipped or cut; one hostile value in a manifest cell or a JSON leaf),
``-m slow`` six hundred.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import crc32c
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from numcodecs.zstd import Zstd

from rvdata.cache.manifest import MANIFEST_SCHEMA
from tests.rvdata.test_cache import _parts, _write

REPO = Path(__file__).resolve().parents[2]
MEMORY_CAP = 1536 * 2**20  # bytes of address space for the child (it peaks near 600 MB)
S = 2  # samples per shard of the base cache
EMPTY = 2**64 - 1

Mutation = Callable[[Path], None]


# ------------------------------------------------------------------------------ helpers
def _group(root: Path, part: str = "scene-a") -> Path:
    return next(root.glob(f"parts/{part}.*.zarr"))


def _shard(root: Path, array: str, shard: int = 0, part: str = "scene-a") -> Path:
    top = _group(root, part) / array / "c" / str(shard)
    return top if top.is_file() else next(p for p in top.rglob("*") if p.is_file())


def _index(path: Path) -> np.ndarray:
    return np.frombuffer(path.read_bytes()[: 16 * S], dtype="<u8").reshape(S, 2).copy()


def _set_entry(path: Path, j: int, off: int, nbytes: int) -> None:
    data = bytearray(path.read_bytes())
    index = np.frombuffer(bytes(data[: 16 * S]), dtype="<u8").reshape(S, 2).copy()
    index[j] = (off, nbytes)
    raw = index.tobytes()
    data[: 16 * S + 4] = raw + crc32c.crc32c(raw).to_bytes(4, "little")
    path.write_bytes(bytes(data))


def _append_chunk(path: Path, j: int, payload: bytes) -> None:
    """Replace chunk j by ``payload`` + its correct crc32c, appended at the end of the shard."""
    chunk = payload + crc32c.crc32c(payload).to_bytes(4, "little")
    off = path.stat().st_size
    with open(path, "ab") as f:
        f.write(chunk)
    _set_entry(path, j, off, len(chunk))


def _chunk(path: Path, j: int) -> bytes:
    off, nb = (int(x) for x in _index(path)[j])
    return path.read_bytes()[off : off + nb]


def _recode(array: str, dtype: str, edit: Callable[[np.ndarray], None], j: int = 1) -> Mutation:
    """Decode chunk j of ``array``, edit its values, store it back with a valid crc32c."""
    def mutate(root: Path) -> None:
        path = _shard(root, array)
        meta = json.loads((_group(root) / array / "zarr.json").read_text())
        codec = meta["codecs"][0]["configuration"]["codecs"][1]  # the array's own compressor
        if codec["name"] == "blosc":
            from numcodecs import Blosc

            cfg = codec["configuration"]
            shuffle = {"noshuffle": Blosc.NOSHUFFLE, "shuffle": Blosc.SHUFFLE, "bitshuffle": Blosc.BITSHUFFLE}
            comp: Any = Blosc(cname=cfg["cname"], clevel=cfg["clevel"], shuffle=shuffle[cfg["shuffle"]])
        else:
            comp = Zstd(level=1)
        raw = bytes(comp.decode(_chunk(path, j)[:-4]))
        values = np.frombuffer(raw, dtype=dtype).copy()
        edit(values)
        _append_chunk(path, j, bytes(comp.encode(values.tobytes())))
    return mutate


def _rows(root: Path) -> list[dict[str, Any]]:
    return pq.read_table(root / "manifest.parquet").to_pylist()


def _put_rows(root: Path, rows: list[dict[str, Any]]) -> None:  # bypasses write_manifest's checks
    pq.write_table(pa.Table.from_pylist(rows, schema=MANIFEST_SCHEMA), root / "manifest.parquet")


def _manifest(i: int, **values: Any) -> Mutation:
    def mutate(root: Path) -> None:
        rows = _rows(root)
        rows[i].update({k: (v(root, rows) if callable(v) else v) for k, v in values.items()})
        _put_rows(root, rows)
    return mutate


def _edit_json(rel: str | Callable[[Path], Path], edit: Callable[[dict[str, Any]], None]) -> Mutation:
    def mutate(root: Path) -> None:
        path = rel(root) if callable(rel) else root / rel
        doc = json.loads(path.read_text())
        edit(doc)
        path.write_text(json.dumps(doc))
    return mutate


def _array_json(array: str, edit: Callable[[dict[str, Any]], None]) -> Mutation:
    return _edit_json(lambda root: _group(root) / array / "zarr.json", edit)


def _group_json(edit: Callable[[dict[str, Any]], None]) -> Mutation:
    return _edit_json(lambda root: _group(root) / "zarr.json", lambda d: edit(d["attributes"]["rvcache"]))


def _write_bytes(rel: str | Callable[[Path], Path], fn: Callable[[bytes], bytes]) -> Mutation:
    def mutate(root: Path) -> None:
        path = rel(root) if callable(rel) else root / rel
        path.write_bytes(fn(path.read_bytes()))
    return mutate


def _zstd_claiming(size: int) -> bytes:
    """A zstd frame header declaring ``size`` content bytes (single segment, 8-byte FCS)."""
    return b"\x28\xb5\x2f\xfd" + bytes([0xE0]) + size.to_bytes(8, "little") + b"\x01\x00\x00"


def _blosc_claiming(size: int) -> bytes:
    """A blosc1 header (16 bytes, sizes are uint32) claiming ``size`` uncompressed bytes."""
    head = bytes([2, 1, 1, 4]) + size.to_bytes(4, "little") + (2**16).to_bytes(4, "little")
    return head + (16 + 8).to_bytes(4, "little") + b"\x00" * 8


def _set(d: dict[str, Any], path: str, value: Any) -> None:
    *head, last = path.split(".")
    for k in head:
        d = d[k]
    if value is _DELETE:
        del d[last]
    else:
        d[last] = value


_DELETE = object()


def _shape_bomb(doc: dict[str, Any]) -> None:  # boxes claim 10**9 objects, consistently
    for key in ("shape",):
        doc[key][1] = 10**9
    doc["chunk_grid"]["configuration"]["chunk_shape"][1] = 10**9
    doc["codecs"][0]["configuration"]["chunk_shape"][1] = 10**9


def _other_group(root: Path, rows: list[dict[str, Any]]) -> str:
    return _group(root, "scene-b").relative_to(root).as_posix()


# (name, mutation, op that must fail or None, regex its message must match)
CASES: list[tuple[str, Mutation, str | None, str]] = [
    # --- issue 17 probes
    ("part_path_outside", _manifest(0, part_path="../../elsewhere/x.zarr"), "open", r"manifest.*part path '\.\./\.\./elsewhere/x\.zarr'"),
    ("part_path_absolute", _manifest(0, part_path=lambda r, rows: str(r.parent.parent / "elsewhere" / "x.zarr")), "open", "part path"),
    ("marker_group_outside", _edit_json("parts/scene-a.commit.json", lambda d: _set(d, "group", "../../elsewhere/x.zarr")), None, ""),
    ("row_2_28", _manifest(0, row=2**28), "read", r"scene-a.*lists row 268435456, the part holds 3"),
    ("vlen_count_ffffffff", lambda r: _append_chunk(_shard(r, "frames/box_id"), 1, bytes(Zstd(level=1).encode(b"\xff\xff\xff\xff"))), "read", r"box_id.*(claims 4294967295 strings|declares)"),
    ("zstd_1tib", lambda r: _append_chunk(_shard(r, "frames/cell_instance"), 1, _zstd_claiming(2**40)), "read", r"cell_instance.*declares 1099511627776 bytes"),
    ("blosc_1tib", lambda r: _append_chunk(_shard(r, "sweeps/range_m"), 1, _blosc_claiming(2**31)), "read", r"range_m.*blosc header declares 2147483648 bytes"),
    ("shard_index_2_40", _array_json("sweeps/range_m", lambda d: _set(d, "chunk_grid.configuration.chunk_shape", [2**40, 4, 16])), "read", r"range_m.*samples per shard"),
    ("boxes_1e9_objects", _array_json("frames/boxes", _shape_bomb), "read", r"boxes.*1000000000 object rows"),
    ("hw_100000", _edit_json("rvcache.json", lambda d: d["shape"].update(H=100000, W=100000)), "open", r"shape\.H = 100000"),
    ("index_empty_range_m", lambda r: _set_entry(_shard(r, "sweeps/range_m", 1), 1, EMPTY, EMPTY), "read", r"part scene-a .*sample 'scene-a/1/0' \(row 1\), sweep 0 \(sweep row 3\).*range_m.*never written"),
    ("index_empty_num_objects", lambda r: _set_entry(_shard(r, "frames/num_objects", 1), 0, EMPTY, EMPTY), "read", r"scene-a/2/0.*num_objects.*never written"),
    ("manifest_truncated", _write_bytes("manifest.parquet", lambda b: b[: len(b) // 2]), "open", r"manifest\.parquet: not a readable Parquet manifest"),
    ("spec_without_shape", _edit_json("rvcache.json", lambda d: _set(d, "shape", _DELETE)), "open", r"rvcache\.json: 'shape' is missing"),
    ("part_folder_deleted", lambda r: shutil.rmtree(_group(r, "scene-b")), "read", r"scene-b.*missing"),
    # --- manifest rows
    ("row_negative", _manifest(1, row=-1), "open", "negative or listed twice"),
    ("row_duplicate", _manifest(1, row=0), "open", "listed twice"),
    ("row_of_other_part", _manifest(0, part_path=_other_group), "open", "part path .*scene-b.* for part 'scene-a'"),
    ("part_renamed", _manifest(0, part="scene-zz"), "open", "part path"),
    ("num_objects_plus_one", _manifest(1, num_objects=2), "read", "num_objects"),
    ("num_objects_huge", _manifest(1, num_objects=10**9), "open", "num_objects"),
    ("sample_id_duplicate", _manifest(1, sample_id="scene-a/0/0"), "open", "sample_id"),
    ("benign_split_change", _manifest(1, split="val"), None, ""),
    ("manifest_empty_file", _write_bytes("manifest.parquet", lambda b: b""), "open", "manifest"),
    ("manifest_deleted", lambda r: (r / "manifest.parquet").unlink(), "open", "no manifest"),
    ("manifest_flip_footer", _write_bytes("manifest.parquet", lambda b: b[:-6] + bytes([b[-6] ^ 0x55]) + b[-5:]), "open", "manifest"),
    ("manifest_null_column", lambda r: pq.write_table(pa.Table.from_pylist(
        [dict(x, scene=None) for x in _rows(r)],
        schema=pa.schema([f.with_nullable(True) for f in MANIFEST_SCHEMA])), r / "manifest.parquet"), "open", "null"),
    # --- rvcache.json
    ("spec_k_huge", _edit_json("rvcache.json", lambda d: d["shape"].update(K=10**6)), "open", "shape.K"),
    ("spec_k_string", _edit_json("rvcache.json", lambda d: d["shape"].update(K="3")), "open", "shape.K"),
    ("spec_sensor_mismatch", _edit_json("rvcache.json", lambda d: d["shape"].update(W=32)), "open", "sensor"),
    ("spec_without_source", _edit_json("rvcache.json", lambda d: _set(d, "source", _DELETE)), "open", "source"),
    ("spec_truncated", _write_bytes("rvcache.json", lambda b: b[:40]), "open", "not valid JSON"),
    ("spec_deep_nesting", _write_bytes("rvcache.json", lambda b: b"[" * 200000), "open", "not valid JSON"),
    ("spec_a_list", _write_bytes("rvcache.json", lambda b: b"[1, 2]"), "open", "JSON object"),
    # --- zarr.json of arrays and groups
    ("array_dtype_changed", _array_json("frames/cell_class", lambda d: _set(d, "data_type", "float64")), "read", "dtype"),
    ("array_dtype_exotic", _array_json("frames/cell_class", lambda d: _set(d, "data_type", "V1000000000")), "read", "data_type"),
    ("array_shape_rows_huge", _array_json("sweeps/point_index", lambda d: d["shape"].__setitem__(0, 2**28)), "read", "shape"),
    ("array_codec_gzip", _array_json("sweeps/warp_index", lambda d: d["codecs"][0]["configuration"]["codecs"][1].update(name="gzip")), "read", "compressor"),
    ("array_json_garbage", _write_bytes(lambda r: _group(r) / "frames" / "boxes" / "zarr.json", lambda b: b"\x00\xff"), "read", "JSON"),
    ("group_array_outside", _group_json(lambda a: a["arrays"].append("../../../elsewhere")), "read", "unknown"),
    ("group_num_samples_huge", _group_json(lambda a: a.update(num_samples=2**40)), "read", "shape"),
    ("group_k_changed", _group_json(lambda a: a.update(K=4)), "read", "group attributes"),
    ("group_shard_size_differs", _group_json(lambda a: a.update(samples_per_shard=4)), "read", "samples per shard"),
    ("group_attrs_missing", _edit_json(lambda r: _group(r) / "zarr.json", lambda d: d["attributes"].clear()), "read", "rvcache attributes"),
    # --- shard indexes and files
    ("index_nbytes_2_40", lambda r: _set_entry(_shard(r, "frames/current_index"), 1, 36, 2**40), "read", "claims 1099511627776 bytes"),
    ("index_offset_past_end", lambda r: _set_entry(_shard(r, "frames/current_index"), 1, 10**9, 100), "read", "ends before|outside"),
    ("index_crc_broken", _write_bytes(lambda r: _shard(r, "frames/cell_class"), lambda b: bytes([b[0] ^ 1]) + b[1:]), "read", "shard index"),
    ("shard_truncated", _write_bytes(lambda r: _shard(r, "frames/boxes"), lambda b: b[:10]), "read", "ends before byte 36"),
    ("shard_deleted", lambda r: _shard(r, "frames/current_index").unlink(), "read", "missing"),
    ("shard_is_a_folder", lambda r: (lambda p: (p.unlink(), p.mkdir()))(_shard(r, "frames/augmentation")), "read", "folder|missing"),
    ("chunk_byte_flipped", lambda r: (lambda p, o: p.write_bytes(p.read_bytes()[:o] + bytes([p.read_bytes()[o] ^ 0x10]) + p.read_bytes()[o + 1:]))(
        _shard(r, "sweeps/range_m"), int(_index(_shard(r, "sweeps/range_m"))[1, 0]) + 20), "read", "crc32c"),
    ("chunk_shortened", lambda r: (lambda p: _set_entry(p, 1, int(_index(p)[1, 0]), int(_index(p)[1, 1]) - 1))(_shard(r, "frames/boxes")), "read", "crc32c"),
    ("chunk_not_zstd", lambda r: _append_chunk(_shard(r, "frames/cell_instance"), 1, b"not a zstd frame at all"), "read", "content size"),
    ("chunk_zstd_too_small", lambda r: _append_chunk(_shard(r, "frames/cell_instance"), 1, bytes(Zstd(level=1).encode(b"\x00" * 12))), "read", "declares 12 bytes"),
    ("chunk_zstd_lies", lambda r: _append_chunk(_shard(r, "frames/cell_instance"), 1, _zstd_claiming(4 * 4 * 16)), "read", "decompress"),
    ("vlen_string_too_long", lambda r: _append_chunk(_shard(r, "frames/box_id", 1), 0, bytes(Zstd(level=1).encode(
        (2).to_bytes(4, "little") + (2**31).to_bytes(4, "little")))), "read", "string 0 claims 2147483648 bytes"),
    ("vlen_not_utf8", lambda r: _append_chunk(_shard(r, "frames/box_id", 1), 0, bytes(Zstd(level=1).encode(
        (2).to_bytes(4, "little") + b"".join((1).to_bytes(4, "little") + b"\xff" for _ in range(2))))), "read", "UTF-8"),
    ("warp_index_out_of_range", _recode("sweeps/warp_index", "<i4", lambda v: v.__setitem__(3, 10**6)), "read", "warp_index holds values"),
    ("warp_index_negative", _recode("sweeps/warp_index", "<i4", lambda v: v.__setitem__(3, -7)), "read", "warp_index holds values"),
    ("cell_instance_past_objects", _recode("frames/cell_instance", "<i4", lambda v: v.__setitem__(0, 99)), "read", "cell_instance"),
    ("stored_num_objects_huge", _recode("frames/num_objects", "<i4", lambda v: v.__setitem__(0, 10**9)), "read", "num_objects"),
    # --- 3.x sweep references (bounded before anything is read with them)
    ("sweep_rows_out_of_range", _recode("frames/sweep_rows", "<i4", lambda v: v.__setitem__(1, 10**6)), "read", r"scene-a/1/0.*sweep_rows\[1\] = 1000000 is outside the part's 9 sweep rows"),
    ("sweep_rows_negative", _recode("frames/sweep_rows", "<i4", lambda v: v.__setitem__(0, -1)), "read", r"sweep_rows\[0\] = -1 is outside"),
    ("sweep_rows_other_chain", _recode("frames/sweep_rows", "<i4", lambda v: v.__setitem__(2, 8)), "read", r"scene-a/1/0.*sweep row 8 \(sweep 2\) holds the warp from sweep row 7"),
    ("prev_row_changed", _recode("sweeps/prev_row", "<i4", lambda v: v.__setitem__(0, 5)), "read", r"sweep row 1 \(sweep 1\) holds the warp from sweep row 5"),
    ("num_sweep_rows_huge", _group_json(lambda a: a.update(num_sweep_rows=2**40)), "read", "num_sweep_rows"),
    ("num_sweep_rows_short", _group_json(lambda a: a.update(num_sweep_rows=4)), "read", "shape"),
    # --- commit markers (readers follow the manifest; validate reports)
    ("marker_deleted", lambda r: (r / "parts" / "scene-a.commit.json").unlink(), None, ""),
    ("marker_rows_wrong", _edit_json("parts/scene-a.commit.json", lambda d: d["rows"][0].update(row=5)), None, ""),
    ("marker_nbytes_wrong", _edit_json("parts/scene-a.commit.json", lambda d: d.update(nbytes=d["nbytes"] + 1)), None, ""),
    ("marker_garbage", _write_bytes("parts/scene-b.commit.json", lambda b: b"{" * 5000), None, ""),
]
VALIDATE_MUST_FAIL = {"marker_group_outside", "marker_deleted", "marker_rows_wrong",
                      "marker_nbytes_wrong", "marker_garbage"}


def _random_mutation(seed: int) -> Mutation:
    """Random bytes flipped in, or a file cut short, of a random file of the cache."""
    def mutate(root: Path) -> None:
        rng = random.Random(seed)
        files = sorted(p for p in root.rglob("*") if p.is_file() and p.name != "build_report.json")
        path = rng.choice(files)
        data = bytearray(path.read_bytes())
        if not data:
            return
        if rng.random() < 0.25:
            del data[rng.randrange(len(data)) :]
        else:
            for _ in range(rng.choice((1, 1, 2, 8))):
                data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        path.write_bytes(bytes(data))
    return mutate


_HOSTILE: list[Any] = [-1, 0, 1, 7, 2**31 - 1, 2**40, 10**9, 1.5, True, None, "", "../x", "/etc",
                       "parts/../../elsewhere/x.zarr", [], {}, [2**40], "zstd", "string"]
_HOSTILE_COLUMNS = {"string": ["", "../../elsewhere/x.zarr", "scene-a/0/0", "parts/scene-b.000000000000.zarr",
                               "scene-b", "\x00", "x" * 300],
                    "int": [-1, 0, 1, 2, 4, 2**28, 2**31 - 1, -(2**31)], "bool": [True, False],
                    "double": [0.0, -1.0, float("nan"), 1e300]}


def _leaves(doc: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    if isinstance(doc, dict):
        return [p for k, v in doc.items() for p in _leaves(v, (*path, k))] or [path]
    if isinstance(doc, list):
        return [p for i, v in enumerate(doc) for p in _leaves(v, (*path, i))] or [path]
    return [path]


def _random_structured(seed: int) -> Mutation:
    """One hostile value put into a random manifest cell or a random leaf of a JSON file."""
    def mutate(root: Path) -> None:
        rng = random.Random(seed)
        if rng.random() < 0.35:
            rows = _rows(root)
            field = rng.choice(MANIFEST_SCHEMA)
            kind = {"string": "string", "bool": "bool", "double": "double"}.get(str(field.type), "int")
            value = rng.choice(_HOSTILE_COLUMNS[kind])
            if str(field.type) == "int32" and not -(2**31) <= value < 2**31:
                value = -1
            rng.choice(rows)[field.name] = value
            _put_rows(root, rows)
            return
        files = sorted(p for p in root.rglob("*.json"))
        path = rng.choice(files)
        doc = json.loads(path.read_text())
        leaf = rng.choice(_leaves(doc))
        if not leaf:
            return
        target = doc
        for k in leaf[:-1]:
            target = target[k]
        target[leaf[-1]] = rng.choice(_HOSTILE)
        path.write_text(json.dumps(doc))
    return mutate


# ------------------------------------------------------------------------------ running
@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("fuzz_pristine") / "cache"
    _write(str(root), _parts(), samples_per_shard=S)
    return root


def _decoy(root: Path, part_path: str, base: Path) -> None:
    """Put a real group wherever a hostile part path points (inside ``base``), so that following
    it would read data rather than fail on a missing file."""
    target = Path(os.path.normpath(root / part_path)) if not os.path.isabs(part_path) else Path(part_path)
    if str(target).startswith(str(base)) and not target.exists():
        shutil.copytree(_group(root), target)


def run_cases(pristine: Path, base: Path, cases: list[tuple[str, Mutation]], timeout: float) -> dict[str, Any]:
    specs = []
    for name, mutate in cases:
        root = base / "cases" / name / "cache"
        shutil.copytree(pristine, root)
        mutate(root)
        for rel in ("../../elsewhere/x.zarr",):
            _decoy(root, rel, base)
        specs.append({"name": name, "root": str(root), "pristine": str(pristine), "base": str(base)})
    cases_path, results_path = base / "cases.json", base / "results.json"
    cases_path.write_text(json.dumps(specs))
    # Arrow's default pool (jemalloc) reserves ~1 GB of address space on first use: the system
    # pool keeps the cap meaningful (the child peaks near 0.6 GB; every bomb asks for >= 4 GB).
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MALLOC_ARENA_MAX="2",
               ARROW_DEFAULT_MEMORY_POOL="system", PYTHONPATH=str(REPO))
    proc = subprocess.run(
        [sys.executable, "-m", "tests.rvdata.fuzz_child", str(cases_path), str(results_path), str(MEMORY_CAP)],
        cwd=str(REPO), env=env, capture_output=True, text=True, timeout=timeout,
    )
    results = json.loads(results_path.read_text()) if results_path.exists() else {}
    assert proc.returncode == 0, f"child exited {proc.returncode} after {list(results)[-1:]}: {proc.stderr[-3000:]}"
    return results


def _findings(results: dict[str, Any]) -> list[str]:
    out = []
    for name, r in results.items():
        for op, res in r["ops"].items():
            if not (res == "ok" or res.startswith("error ")):
                out.append(f"{name}/{op}: {res[:600]}")
        if r["outside"]:
            out.append(f"{name}: opened files outside the cache root {r['outside']}")
        if r["read_failed"] and r["deep_ok"]:
            out.append(f"{name}: the reader refuses it but validate --deep passes ({r['ops']})")
    return out


def test_named_damage_reads_correctly_or_fails_in_one_line(pristine, tmp_path):
    results = run_cases(pristine, tmp_path, [(n, m) for n, m, _, _ in CASES], timeout=240)
    assert sorted(results) == sorted(n for n, *_ in CASES)
    findings = _findings(results)
    assert not findings, "\n".join(findings)
    import re

    wrong = []
    for name, _, op, pattern in CASES:
        r = results[name]
        if op is None:
            if any(r["ops"][o] != "ok" for o in ("open", "read", "read_many", "read_zarr")):
                wrong.append(f"{name}: expected to read correctly, got {r['ops']}")
            if name in VALIDATE_MUST_FAIL and r["validate_ok"]:
                wrong.append(f"{name}: validate passes")
            continue
        got = r["ops"].get(op, "")
        if not got.startswith("error ") or not re.search(pattern, got):
            wrong.append(f"{name}: {op} should fail matching {pattern!r}, got {got!r}")
        if r["validate_ok"] is not False and r["deep_ok"] is not False:
            wrong.append(f"{name}: neither validate nor validate --deep reports it")
    assert not wrong, "\n".join(wrong)


@pytest.mark.slow  # random cases; the named damage cases are in the default suite
def test_random_damage_default(pristine, tmp_path):
    cases = [(f"random{i}", _random_mutation(i)) for i in range(10)]
    cases += [(f"structured{i}", _random_structured(i)) for i in range(10)]
    results = run_cases(pristine, tmp_path, cases, timeout=240)
    findings = _findings(results)
    assert not findings, "\n".join(findings)


@pytest.mark.slow
def test_random_damage_long(pristine, tmp_path):
    """RVFUSE_FUZZ_CASES seeds of each kind after the default ones (20 in `make test-all`,
    about 20 s; 300 took 6 min on the 2-core CI machine)."""
    n = int(os.environ.get("RVFUSE_FUZZ_CASES", "20"))
    cases = [(f"random{i}", _random_mutation(i)) for i in range(10, 10 + n)]
    cases += [(f"structured{i}", _random_structured(i)) for i in range(10, 10 + n)]
    results = run_cases(pristine, tmp_path, cases, timeout=1800)
    findings = _findings(results)
    assert not findings, "\n".join(findings)
