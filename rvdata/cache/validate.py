"""validate_cache: is an rvcache complete and consistent? (``rvdata validate CACHE [--deep]``)

Checks, each problem reported with the file, part and sample it concerns:
* rvcache.json: valid JSON, this reader's major version, its JSON Schema (schemas/);
* manifest.parquet: readable, columns and types, the rules of SPEC.md section 7 (part paths
  inside the cache, unique sample ids and rows), rows 0..n-1 of each part;
* manifest <-> parts: every listed part has its commit marker (itself checked as input),
  whose group, rows, sample count and nbytes agree with the manifest and the storage, and
  its group with every stored array and the attributes SPEC.md section 4 lists;
* arrays: shape, dtype and chunk layout against the spec (K, H, W), the part and the
  format's limits (the same checks the reader makes before it allocates anything);
* shards: present, shard index checksum, every listed sample's chunk written, of a size
  its array allows and inside its file;
* --deep: every chunk's crc32c, decoded, and every sample through the reader against the
  contract (rvdata.contract.check_sample), its manifest row (num_objects), and stored
  derived arrays against their derivation (SPEC.md section 5).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rvdata.cache.codecs import (
    STORED_BY_NAME,
    crc_ok,
    entry_problem,
    layout_from_metadata,
    layout_problems,
    parse_shard_index,
    required_arrays,
)
from rvdata.cache.layout import (
    METADATA_NAME,
    cache_fs,
    check_group_path,
    check_inside,
    join,
    marker_name,
    parse_json,
    read_json,
    resolve,
)
from rvdata.cache.manifest import manifest_problems, read_manifest_file
from rvdata.cache.tables import (
    FRAMES,
    LAYOUT,
    SWEEPS,
    TABLE_ARRAYS,
    required_paths,
    table_layout_problems,
)
from rvdata.errors import RVDataError, SchemaError

logger = logging.getLogger(__name__)

# schemas/rvcache.schema.json: rvdata/_schemas links to schemas/ in the repository, and the
# wheel holds the files themselves (pyproject.toml package-data).
SCHEMA_PATH = Path(__file__).resolve().parents[1] / "_schemas" / "rvcache.schema.json"
MAX_PROBLEMS = 200


@dataclass
class ValidationReport:
    url: str
    deep: bool
    problems: list[str] = field(default_factory=list)
    checked: dict[str, int] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, msg: str) -> None:
        if len(self.problems) < MAX_PROBLEMS:
            self.problems.append(msg)
        elif len(self.problems) == MAX_PROBLEMS:
            self.problems.append("... more problems not shown")

    def count(self, what: str, n: int = 1) -> None:
        self.checked[what] = self.checked.get(what, 0) + n

    def __str__(self) -> str:
        checked = ", ".join(f"{v} {k}" for k, v in self.checked.items())
        return (f"{len(self.problems)} problem(s) in " if self.problems else "checked ") + checked

    def to_text(self) -> str:
        head = f"{self.url}: {'OK' if self.ok else f'{len(self.problems)} problem(s)'}"
        head += " (deep)" if self.deep else ""
        checked = ", ".join(f"{v} {k}" for k, v in self.checked.items())
        return "\n".join([head, f"  checked {checked}", *(f"  - {p}" for p in self.problems)])


def _schema_problems(doc: dict[str, Any]) -> list[str]:
    if not SCHEMA_PATH.is_file():  # a broken installation, not a problem of the cache
        raise FileNotFoundError(f"{SCHEMA_PATH}: the JSON Schema of {METADATA_NAME} is missing "
                                f"from this installation of rvfuse")
    import jsonschema

    schema = json.loads(SCHEMA_PATH.read_text())
    validator = jsonschema.Draft202012Validator(schema)
    return [f"{METADATA_NAME}: {'/'.join(str(p) for p in e.absolute_path) or '(root)'}: {e.message}"
            for e in sorted(validator.iter_errors(doc), key=lambda e: list(e.absolute_path))]


def validate_cache(url: str, *, deep: bool = False, storage_options: dict[str, Any] | None = None) -> ValidationReport:
    """Check the cache at ``url``; the report lists every problem found (ok when none)."""
    from rvdata.cache.spec import check_metadata

    rep = ValidationReport(url=url, deep=deep)
    fs, root = cache_fs(url, storage_options)
    try:
        spec = read_json(fs, join(root, METADATA_NAME))
    except FileNotFoundError:
        rep.add(f"{METADATA_NAME}: missing")
        return rep
    except SchemaError as e:
        rep.add(str(e))
        return rep
    for p in _schema_problems(spec):
        rep.add(p)
    try:
        K, H, W = check_metadata(spec, METADATA_NAME)
    except SchemaError as e:
        rep.add(str(e))
        return rep
    rep.count("metadata files")
    try:
        manifest = read_manifest_file(fs, root)
    except FileNotFoundError:
        rep.add("manifest.parquet: missing (a build that has not finished?)")
        return rep
    except SchemaError as e:
        rep.add(str(e))
        return rep
    cols = manifest.to_pydict()
    rep.count("manifest rows", manifest.num_rows)
    problems = manifest_problems(cols, "manifest.parquet", limit=50)
    for p in problems:
        rep.add(p)
    if problems:  # part paths or rows the reader refuses: nothing below is safe to follow
        return rep
    by_group: dict[str, list[int]] = {}
    for i, g in enumerate(cols["part_path"]):
        by_group.setdefault(g, []).append(i)
    for group, idx in by_group.items():
        _check_part(fs, root, group, idx, cols, (K, H, W), deep, rep)
    if deep and rep.ok:
        _check_samples(url, storage_options, (K, H, W), rep)
    return rep


def _check_marker(fs: Any, root: str, part_id: str, group: str, n: int, sid_of: dict[int, str],
                  gpath: str, rep: ValidationReport) -> None:
    from rvdata.cache.writer import PartInfo

    marker = join(root, marker_name(part_id))
    try:
        info = PartInfo.from_dict(read_json(fs, marker), where=marker_name(part_id))
    except FileNotFoundError:
        rep.add(f"part {part_id}: no commit marker {marker_name(part_id)} (part was never committed)")
        return
    except SchemaError as e:
        rep.add(f"part {part_id}: commit marker unreadable ({e})")
        return
    rep.count("commit markers")
    if info.group != group:
        rep.add(f"part {part_id}: commit marker names group {info.group}, manifest {group} "
                "(a build stopped between the marker and the manifest: rerun it)")
        return
    if info.num_samples != n:
        rep.add(f"part {part_id}: commit marker has {info.num_samples} samples, manifest {n}")
    if [r.get("sample_id") for r in info.rows] != [sid_of.get(r) for r in range(n)]:
        rep.add(f"part {part_id}: commit marker rows differ from the manifest's")
    try:
        nbytes = sum(int(d.get("size") or 0) for d in fs.find(gpath, detail=True).values())
    except FileNotFoundError:
        return  # reported with the group
    if nbytes and nbytes != info.nbytes:
        rep.add(f"part {part_id}: {group} holds {nbytes} bytes, its commit marker says {info.nbytes}")


def _check_part(fs: Any, root: str, group: str, idx: list[int], cols: dict[str, list[Any]],
                khw: tuple[int, int, int], deep: bool, rep: ValidationReport) -> None:
    K, H, W = khw
    part_id = cols["part"][idx[0]]
    rows = [cols["row"][i] for i in idx]
    n = len(idx)
    if sorted(rows) != list(range(n)):
        rep.add(f"part {part_id}: manifest rows are {sorted(rows)[:10]}..., expected 0..{n - 1}")
    sid_of = {cols["row"][i]: cols["sample_id"][i] for i in idx}
    try:
        attempt = check_group_path(group, part_id, "manifest.parquet")
        gpath = resolve(root, group, "manifest.parquet")
        check_inside(fs, root, gpath, f"part {part_id}")
    except SchemaError as e:
        rep.add(str(e))
        return
    _check_marker(fs, root, part_id, group, n, sid_of, gpath, rep)
    try:
        attrs = parse_json(fs.cat_file(f"{gpath}/zarr.json"), f"{group}/zarr.json")["attributes"]["rvcache"]
        names = list(attrs["arrays"])
        if not all(isinstance(x, str) for x in names):
            raise TypeError(f"arrays {names!r} are not names")
    except FileNotFoundError:
        rep.add(f"part {part_id}: group {group} is missing")
        return
    except (KeyError, TypeError, SchemaError) as e:
        rep.add(f"part {part_id}: {group}/zarr.json lacks the rvcache attributes ({e})")
        return
    got = tuple(attrs.get(k) for k in ("part_id", "attempt", "num_samples", "K", "H", "W"))
    if got != (part_id, attempt, max(rows) + 1, K, H, W):
        rep.add(f"part {part_id}: group attributes (part_id, attempt, num_samples, K, H, W) = {got}, "
                f"expected {(part_id, attempt, max(rows) + 1, K, H, W)}")
    tables = attrs.get("layout") == LAYOUT
    R = attrs.get("num_sweep_rows", 0)
    if tables and (not isinstance(R, int) or isinstance(R, bool) or not 0 <= R <= K * n):
        rep.add(f"part {part_id}: num_sweep_rows {R!r} is not an integer in [0, K * num_samples]")
        return
    for name in required_paths(K) if tables else required_arrays(names):
        if name not in names:
            rep.add(f"part {part_id}: stored array {name!r} missing from {group}")
    num_obj = [cols["num_objects"][i] for i in sorted(idx, key=lambda i: cols["row"][i])]
    for name in names:
        a = (TABLE_ARRAYS if tables else STORED_BY_NAME).get(name)
        if a is None:
            rep.add(f"part {part_id}: unknown array {name!r} in {group}")
            continue
        where = f"{group}/{name}"
        try:
            meta = parse_json(fs.cat_file(f"{gpath}/{name}/zarr.json"), f"{where}/zarr.json")
            lay = layout_from_metadata(name, meta, where=f"part {part_id}: array")
        except FileNotFoundError:
            rep.add(f"{where}: zarr.json missing")
            continue
        except SchemaError as e:
            rep.add(f"{where}: {e}")
            continue
        rep.count("arrays")
        rows_of = R if a.table == SWEEPS else n
        problems = (table_layout_problems(lay, n=n, rows=R, K=K, H=H, W=W) if tables
                    else layout_problems(lay, n=n, K=K, H=H, W=W))
        if lay.samples_per_shard != attrs.get("samples_per_shard"):
            problems.append(f"{lay.samples_per_shard} samples per shard, the group says "
                            f"{attrs.get('samples_per_shard')}")
        for p in problems:
            rep.add(f"{where}: {p}")
        if problems:
            continue
        m_max = lay.shape[1] if a.per_object else 0
        if a.per_object and num_obj and m_max < max(num_obj):
            rep.add(f"{where}: {m_max} object rows, but a sample has {max(num_obj)} objects")
        _check_shards(fs, f"{gpath}/{name}", lay, rows_of, part_id,
                      {} if a.table == SWEEPS else sid_of, deep, rep)


def _check_sweep_links(cache: Any, group: str, rep: ValidationReport) -> None:
    """--deep, 3.x: each sample's sweep rows exist, chain by prev_row and carry its timestamps."""
    import numpy as np
    import zarr

    try:
        part = cache._parts[group]
        part.load_layouts()
        if not part.tables:
            return
        R, K = part.num_sweep_rows, cache.K
        g: Any = zarr.open_group(cache._zarr_store(group), mode="r")
        rows = np.asarray(g[f"{FRAMES}/sweep_rows"][:])
        times = np.asarray(g[f"{FRAMES}/sweep_timestamps_us"][:])
        prev = np.asarray(g[f"{SWEEPS}/prev_row"][:])
        stamp = np.asarray(g[f"{SWEEPS}/timestamp_us"][:])
    except RVDataError:
        return  # the layout's problem is reported per sample below
    except Exception as e:  # damaged bytes are reported by the shard checks
        rep.add(f"{group}: sweep links unreadable ({type(e).__name__}: {e})")
        return
    n = len(rows)
    for i in range(n):
        r = rows[i]
        if ((r < 0) | (r >= R)).any():
            rep.add(f"{group} sample row {i}: sweep_rows {r.tolist()} outside the {R} sweep rows")
            continue
        if (prev[r[1:]] != r[:-1]).any():
            rep.add(f"{group} sample row {i}: sweep rows {r.tolist()} do not chain by prev_row "
                    f"({prev[r].tolist()})")
        if (stamp[r] != times[i]).any():
            rep.add(f"{group} sample row {i}: sweep_timestamps_us {times[i].tolist()} differ from its "
                    f"sweep rows' timestamp_us {stamp[r].tolist()}")
    rep.count("sweep links", n * K)


def _check_shards(fs: Any, apath: str, lay: Any, n: int, part_id: str, sid_of: dict[int, str],
                  deep: bool, rep: ValidationReport) -> None:
    S = lay.samples_per_shard
    for shard in range(-(-n // S)):
        path = f"{apath}/{lay.shard_key(shard)}"
        where = f"part {part_id}: array {lay.name!r} shard {shard}"
        try:
            size = int(fs.size(path))
            raw = fs.cat_file(path) if deep else fs.cat_file(path, start=0, end=min(size, lay.index_bytes))
        except FileNotFoundError:
            rep.add(f"{where}: shard file missing ({path})")
            continue
        except IsADirectoryError:
            rep.add(f"{where}: a folder where the shard file belongs ({path})")
            continue
        index = parse_shard_index(bytes(raw[: lay.index_bytes]), lay)
        rep.count("shards")
        if index is None:
            rep.add(f"{where}: shard index fails its crc32c checksum or is truncated")
            continue
        for j in range(min(S, n - shard * S)):
            row = shard * S + j
            off, nb = (int(x) for x in index[j])
            sample = f"sample {sid_of.get(row, '?')!r} (row {row})" if sid_of else f"sweep row {row}"
            problem = entry_problem(off, nb, lay, size)
            if problem is not None:
                rep.add(f"{where}: chunk of {sample} {problem}")
                continue
            if deep:
                rep.count("chunks")
                if not crc_ok(raw[off : off + nb]):
                    rep.add(f"{where}: chunk of {sample} fails its crc32c checksum")


def _check_samples(url: str, storage_options: dict[str, Any] | None, khw: tuple[int, int, int],
                   rep: ValidationReport) -> None:
    from rvdata.cache.reader import open_cache
    from rvdata.contract import check_sample
    from rvdata.derive import DERIVED_KEYS, derive_sample, split_sample

    K, H, W = khw
    try:
        cache = open_cache(url, **(storage_options or {}))
    except RVDataError as e:
        rep.add(str(e))
        return
    for group in cache.parts:
        _check_sweep_links(cache, group, rep)
    ids = cache.manifest.column("sample_id").to_pylist()
    nobj = cache.manifest.column("num_objects").to_pylist()
    groups = cache.manifest.column("part_path").to_pylist()
    first_of: dict[str, int] = {}
    for i, g in enumerate(groups):
        first_of.setdefault(g, i)
    for i in range(len(cache)):
        try:
            s = cache[i]
            if first_of[groups[i]] == i:  # plain zarr-python reads the part's metadata alike
                rep.count("samples read with zarr-python")
                z = cache.read_zarr(i)
                if any((list(z[k]) != list(s[k])) if s[k].dtype == object else
                       (z[k].dtype != s[k].dtype or z[k].tobytes() != s[k].tobytes()) for k in s):
                    rep.add(f"sample {ids[i]!r}: zarr-python reads other values than the fast path")
            check_sample(s, K=K, H=H, W=W, where=f"sample {ids[i]!r}")
            if len(s["boxes"]) != nobj[i]:
                rep.add(f"sample {ids[i]!r}: {len(s['boxes'])} objects, manifest says {nobj[i]}")
            if (s["cell_instance"] >= len(s["boxes"])).any():
                rep.add(f"sample {ids[i]!r}: cell_instance points past its {len(s['boxes'])} objects")
            derived = derive_sample(split_sample(s))  # stored derived arrays = SPEC section 5
            for key in DERIVED_KEYS:
                if not _same_derivation(derived[key], s[key]):
                    rep.add(f"sample {ids[i]!r}: stored {key} differs from its derivation (SPEC.md section 5)")
        except RVDataError as e:
            rep.add(str(e))
        rep.count("samples decoded")


DERIVATION_MAX_ULP = 4


def _same_derivation(derived: np.ndarray, stored: np.ndarray) -> bool:
    """A stored derived array against this machine's derivation: integers bit for bit; floats
    within DERIVATION_MAX_ULP units in the last place, because float32 transcendental functions
    (the current-view azimuth's arctan2) may differ by an ulp or two between CPU families, and a
    cache written on one is read on another (README Limitations)."""
    if derived.dtype != stored.dtype or derived.shape != stored.shape:
        return False
    if derived.tobytes() == stored.tobytes():
        return True
    if derived.dtype.kind != "f":
        return False
    a, b = derived.astype(np.float64), stored.astype(np.float64)
    if not np.array_equal(np.isnan(a), np.isnan(b)):
        return False
    ok = ~np.isnan(a)
    tol = DERIVATION_MAX_ULP * np.spacing(np.maximum(np.abs(derived[ok]), np.abs(stored[ok])))
    return bool(np.all(np.abs(a[ok] - b[ok]) <= tol))
