"""Reading rvcache 3.x parts: the sweep table and the frame table (SPEC.md section 4).

The reader's side of rvdata/cache/tables.py, called by rvdata/cache/reader.py for parts whose
group says ``layout: "tables"``: array layouts of both tables (checked against the catalog's
shapes, the group's ``num_sweep_rows`` and the format's limits before anything is read), one
sample through the fast path (frame row, then its K sweep rows, each reference bounded and
its warp chain checked first), and the same through zarr-python (the reference path).

Notation: K: sweeps, H x W: range image, R: sweep rows of a part.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from rvdata.cache.codecs import ChunkLayout, crc_ok, decode_chunk, layout_from_metadata
from rvdata.cache.layout import parse_json
from rvdata.cache.sweep_cache import SweepCache
from rvdata.cache.tables import (
    FRAMES,
    SWEEPS,
    TABLE_ARRAYS,
    check_prev,
    check_sweep_rows,
    current_index_stored,
    required_paths,
    table_layout_problems,
)
from rvdata.derive import FEATURE_SLOTS, SPHERICAL_KEYS, SweepMemo
from rvdata.errors import CorruptionError, SchemaError


def load_table_layouts(part: Any, attrs: dict[str, Any], names: list[str], n: int, S: int,
                        here: str) -> dict[str, ChunkLayout]:
    """A 3.x part: the frame table's and the sweep table's arrays (SPEC.md section 4)."""
    cache = part.cache
    R = attrs.get("num_sweep_rows")
    if not isinstance(R, int) or isinstance(R, bool) or not 0 <= R <= cache.K * max(n, 0):
        raise SchemaError(f"{here}: num_sweep_rows {R!r} is not an integer in [0, K * num_samples]")
    part.num_sweep_rows = R
    return check_layouts(part, names, n=n, S=S, here=here, required=required_paths(cache.K),
                         known=TABLE_ARRAYS,
                         problems_of=lambda lay: table_layout_problems(lay, n=n, rows=R, K=cache.K,
                                                                       H=cache.H, W=cache.W))


def check_layouts(part: Any, names: list[str], *, n: int, S: int, here: str,
                  required: Any, known: dict[str, Any],
                  problems_of: Callable[[ChunkLayout], list[str]]) -> dict[str, ChunkLayout]:
    """The layouts of a part's arrays ``names`` (any layout version), each checked: the
    manifest's rows exist, every ``required`` array is there and none is unknown, each
    zarr.json parses, ``problems_of`` finds nothing, shards hold S samples, object arrays
    agree on their object rows. SchemaError / CorruptionError naming ``here``."""
    cache = part.cache
    top = max(part.rows, default=-1)
    if top >= n:
        raise SchemaError(f"{part.where(top)}: the manifest lists row {top}, the part holds "
                          f"{n} samples")
    missing = [a for a in required if a not in names]
    unknown = [a for a in names if a not in known]
    if missing or unknown:
        raise SchemaError(f"{here}: arrays {missing} missing, {unknown} unknown to this reader")
    paths = {name: f"{part.path}/{name}/zarr.json" for name in names}
    try:
        blobs = cache._cat_many(list(paths.values()))
    except FileNotFoundError as e:
        raise CorruptionError(f"{here}: missing {e}") from None
    layouts = {}
    m_rows = set()
    for name, p in paths.items():
        lay = layout_from_metadata(name, parse_json(blobs[p], p, CorruptionError),
                                   where=f"part {part.part_id}: array")
        problems = problems_of(lay)
        if lay.samples_per_shard != S:
            problems.append(f"array {name!r}: {lay.samples_per_shard} samples per shard, the "
                            f"group says {S}")
        if problems:
            raise SchemaError(f"{here}: {problems[0]}")
        if known[name].per_object:
            m_rows.add(lay.shape[1])
        layouts[name] = lay
    if len(m_rows) > 1:
        raise SchemaError(f"{here}: object arrays disagree on their object rows {sorted(m_rows)}")
    return layouts



def read_table_sample(cache: Any, part: Any, row: int, owned: bool,
                      sweeps: SweepCache | None = None, out: dict[str, np.ndarray] | None = None,
                      ) -> tuple[dict[str, Any], dict[str, np.ndarray], list[SweepMemo | None] | None]:
    """A 3.x sample: its frame row, then the K sweep rows it names (SPEC.md section 4).
    -> (stored arrays, output arrays, per-sweep derivation memos or None).

    ``sweeps`` (read_many): sweep rows decoded earlier (rvdata/cache/sweep_cache.py); each
    row is read and decoded once while it is kept and copied into every sample that uses
    it. ``out``: preallocated output arrays for some of the sample's keys (the rest are
    allocated). A sweep reference is bounded before anything is read with it.
    """
    K = cache.K
    layouts = part.load_layouts()
    frame_names = [n for n in layouts if n.startswith(FRAMES + "/")]
    shard, ranges, names = cache._plan(part, row, frame_names)
    out = cache._allocate(out)
    stored: dict[str, Any] = {}
    for name, blob in zip(names, cache._read_ranges(ranges, part, row), strict=True):
        short = name.split("/", 1)[1]
        try:
            stored[short] = decode_chunk(blob, layouts[name], out.get(short))
        except CorruptionError as e:
            raise CorruptionError(f"{part.where(row)}: chunk of array {name!r} (shard {shard}) {e}") from None
    where = part.where(row)
    rows = check_sweep_rows(stored.pop("sweep_rows"), part.num_sweep_rows, where)
    sweep_all = [n for n in layouts if n.startswith(SWEEPS + "/") and not n.endswith("/timestamp_us")]
    sweep_first = [n for n in sweep_all if not n.endswith(("/warp_index", "/prev_row"))]
    H, W = cache.H, cache.W
    # straight into the sample's features slots (derive then copies nothing); owned: own arrays
    spherical = ({n: np.empty((K, H, W), np.float32) for n in SPHERICAL_KEYS} if owned
                 else {n: out["features"][:, FEATURE_SLOTS[n]] for n in SPHERICAL_KEYS})

    def dest_of(short: str, k: int) -> np.ndarray | None:
        if short == "point_index":
            return out["point_index"][k]
        if short == "warp_index":
            return out["warp_index"][k - 1]
        return None if short == "prev_row" else spherical[short][k]

    todo: list[tuple[int, Any]] = []  # (k, plan) to read
    entries = [sweeps.entry(part.group, r) for r in rows] if sweeps is not None else None
    for k, r in enumerate(rows):
        names_k = sweep_all if k else sweep_first
        if entries is not None:
            names_k = [n for n in names_k if n not in entries[k].arrays]
        if names_k:
            todo.append((k, cache._plan(part, r, names_k, where=f"{where}, sweep {k} (sweep row {r})")))
    blobs = cache._read_ranges([rng for _, (_, rngs, _) in todo for rng in rngs], part, row)
    pos = 0
    for k, (sh, rngs, nms) in todo:
        for name, blob in zip(nms, blobs[pos : pos + len(rngs)], strict=True):
            try:  # kept rows decode into arrays of their own (the sample gets a copy)
                value = decode_chunk(blob, layouts[name],
                                     None if entries is not None else dest_of(name.split("/", 1)[1], k))
            except CorruptionError as e:
                raise CorruptionError(f"{where}: chunk of array {name!r} (sweep row {rows[k]}, "
                                      f"shard {sh}) {e}") from None
            if entries is not None:
                entries[k].arrays[name] = value
            elif name.endswith("/prev_row"):
                check_prev(int(value), rows[k - 1], k, rows[k], where)
        pos += len(rngs)
    for k, entry in enumerate(entries or ()):
        for name in sweep_all if k else sweep_first:
            short = name.split("/", 1)[1]
            if short == "prev_row":
                check_prev(int(entry.arrays[name]), rows[k - 1], k, rows[k], where)
            else:
                dest = dest_of(short, k)
                assert dest is not None
                dest[...] = entry.arrays[name]
    out["current_index"][K - 2] ^= out["warp_index"][K - 2]  # stored XOR the warp (SPEC.md §4)
    stored.update({n: spherical[n] for n in SPHERICAL_KEYS})
    for n in ("point_index", "warp_index", "current_index", "cell_class", "cell_instance"):
        stored[n] = out[n]
    memos: list[SweepMemo | None] | None = None
    if entries is not None:
        memos = [entry.memo for entry in entries]
        sweeps.trim()  # type: ignore[union-attr]
    return cache._check_values(part, row, stored), out, memos


def read_zarr_table_sample(cache: Any, part: Any, row: int) -> dict[str, Any]:
    """read_zarr of a 3.x sample: every chunk's crc32c first (zarr-python reads missing
    data as fill values), then frame row and sweep rows through zarr-python."""
    layouts = part.load_layouts()
    K, where = cache.K, part.where(row)
    frame_names = [n for n in layouts if n.startswith(FRAMES + "/")]
    sweep_names = [n for n in layouts if n.startswith(SWEEPS + "/")]
    _, ranges, names = cache._plan(part, row, frame_names)
    todo = list(zip(names, cache._read_ranges(ranges, part, row), strict=True))
    try:
        frame = {n.split("/", 1)[1]: cache._zarr_array(part, n)[row] for n in frame_names}
        rows = check_sweep_rows(frame.pop("sweep_rows"), part.num_sweep_rows, where)
        for r in rows:
            _, rngs, nms = cache._plan(part, r, sweep_names, where=f"{where}, sweep row {r}")
            todo += list(zip(nms, cache._read_ranges(rngs, part, row), strict=True))
        for name, blob in todo:
            if not crc_ok(blob):
                raise CorruptionError(f"{where}: chunk of array {name!r} fails its crc32c checksum")
        sweeps = [{n.split("/", 1)[1]: cache._zarr_array(part, n)[r] for n in sweep_names} for r in rows]
    except CorruptionError:
        raise
    except Exception as e:  # zarr-python's own errors for damaged bytes
        raise CorruptionError(f"{where}: zarr-python cannot read it ({type(e).__name__}: {e})") from None
    for k in range(1, K):
        check_prev(int(sweeps[k]["prev_row"]), rows[k - 1], k, rows[k], where)
    stored = dict(frame)
    for n in (*SPHERICAL_KEYS, "point_index"):
        stored[n] = np.stack([s[n] for s in sweeps])
    stored["warp_index"] = np.stack([s["warp_index"] for s in sweeps[1:]])
    stored["current_index"] = current_index_stored(frame["current_index"], stored["warp_index"])
    return _derive_checked(part, row, cache._check_values(part, row, stored))


def _derive_checked(part: Any, row: int, stored: dict[str, Any]) -> dict[str, Any]:
    from rvdata.cache.reader import _derive_checked as derive

    return derive(part, row, stored)


def prefetch_tables(cache: Any, locs: list[tuple[Any, int]]) -> dict[tuple[str, int, int], bytes]:
    """Object stores, read_many: every byte range the samples ``locs`` (3.x parts) need, in
    four request batches (frame shard indexes, frame chunks, sweep shard indexes, the distinct
    sweep rows' chunks) instead of a few requests per sample. -> (path, start, end) -> bytes.
    Damage stops the prefetch silently: the per-sample reads then report it precisely."""
    from rvdata.errors import RVDataError

    got: dict[tuple[str, int, int], bytes] = {}
    kept = getattr(cache, "_sweeps", None)

    def fetch(ranges: list[tuple[str, int, int]], part: Any, row: int) -> None:
        todo = [r for r in dict.fromkeys(ranges) if r not in got]
        if todo:
            got.update(zip(todo, cache._read_ranges(todo, part, row), strict=True))

    def load_indexes(items: list[tuple[Any, list[str], int]]) -> None:
        todo: dict[tuple[int, str, int], tuple[Any, ChunkLayout, int]] = {}
        for p, names, r in items:
            for n in names:
                lay = p.layouts[n]
                shard = r // lay.samples_per_shard
                if (n, shard) not in p.indexes:
                    todo.setdefault((id(p), n, shard), (p, lay, r))
        if todo:
            items_ = list(todo.values())
            raws = cache._read_ranges([(p.shard_path(lay, r // lay.samples_per_shard), 0, lay.index_bytes)
                                       for p, lay, r in items_], items_[0][0], items_[0][2])
            for (p, lay, r), raw in zip(items_, raws, strict=True):
                p.store_index(lay, r // lay.samples_per_shard, raw, r)

    try:
        frames = {id(p): [n for n in p.load_layouts() if n.startswith(FRAMES + "/")] for p, _ in locs}
        load_indexes([(p, frames[id(p)], r) for p, r in locs])
        plans = [(p, r, cache._plan(p, r, frames[id(p)])) for p, r in locs]
        fetch([rng for _, _, (_, rngs, _) in plans for rng in rngs], locs[0][0], locs[0][1])
        wanted: dict[tuple[int, int], tuple[Any, int, list[str]]] = {}
        for p, r, (_, rngs, names) in plans:
            at = names.index(f"{FRAMES}/sweep_rows")
            rows = check_sweep_rows(decode_chunk(got[rngs[at]], p.layouts[names[at]]),
                                    p.num_sweep_rows, p.where(r))
            sweep_all = [n for n in p.layouts if n.startswith(SWEEPS + "/") and not n.endswith("/timestamp_us")]
            for k, sr in enumerate(rows):
                names_k = sweep_all if k else [n for n in sweep_all if not n.endswith(("/warp_index", "/prev_row"))]
                entry = kept.rows.get((p.group, sr)) if kept is not None else None
                if entry is not None:  # decoded rows a kept sweep cache holds are not fetched again
                    names_k = [n for n in names_k if n not in entry.arrays]
                old = wanted.get((id(p), sr))
                wanted[(id(p), sr)] = (p, sr, sorted(set(names_k) | set(old[2] if old else ())))
        wanted = {key: w for key, w in wanted.items() if w[2]}
        load_indexes([(p, names, sr) for p, sr, names in wanted.values()])
        ranges = [rng for p, sr, names in wanted.values() for rng in cache._plan(p, sr, names)[1]]
        fetch(ranges, locs[0][0], locs[0][1])
    except RVDataError:
        pass
    return got
