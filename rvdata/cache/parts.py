"""One part of an opened rvcache: its array layouts and shard indexes, read lazily and
cached (rvdata/cache/reader.py uses it; 3.x parts' tables via rvdata/cache/read_tables.py).

Every layout is checked against the spec's shapes, the group's attributes and the format's
limits before anything is read with it (SPEC.md sections 4 and 9).
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from rvdata.cache.codecs import (
    STORED_BY_NAME,
    ChunkLayout,
    layout_problems,
    parse_shard_index,
    required_arrays,
)
from rvdata.cache.layout import MANIFEST_NAME, check_group_path, check_inside, parse_json, resolve
from rvdata.cache.read_tables import check_layouts, load_table_layouts
from rvdata.cache.spec import major_of
from rvdata.cache.tables import LAYOUT
from rvdata.errors import CorruptionError, SchemaError

_ALIGN = 64
def carve(specs: list[tuple[str, np.dtype[Any], tuple[int, ...]]]) -> dict[str, np.ndarray]:
    """Arrays of the given dtypes and shapes, carved out of one allocation (64-byte aligned)."""
    offsets, total = [], 0
    for _, dt, shape in specs:
        offsets.append(total)
        total += -(-int(np.prod(shape)) * dt.itemsize // _ALIGN) * _ALIGN
    buf = np.empty(total + _ALIGN, dtype=np.uint8)
    base = (-buf.ctypes.data) % _ALIGN
    out = {}
    for (name, dt, shape), off in zip(specs, offsets, strict=True):
        n = int(np.prod(shape)) * dt.itemsize
        out[name] = buf[base + off : base + off + n].view(dt).reshape(shape)
    return out


class _Part:
    """One part's group: array layouts and shard indexes, read lazily and cached."""

    def __init__(self, cache: Any, part_id: str, group: str) -> None:
        self.cache = cache
        self.part_id = part_id
        self.group = group
        where = f"{cache.root}/{MANIFEST_NAME}: part {part_id}"
        self.attempt = check_group_path(group, part_id, where)
        self.path = resolve(cache.root, group, where)
        self.rows: dict[int, tuple[str, int]] = {}  # row -> (sample_id, manifest num_objects)
        self.layouts: dict[str, ChunkLayout] | None = None
        self.tables = False  # 3.x: sweep table + frame table (rvdata/cache/tables.py)
        self.num_sweep_rows = 0
        self.indexes: dict[tuple[str, int], np.ndarray] = {}
        self.lock = threading.Lock()

    def where(self, row: int) -> str:
        sid = self.rows.get(row, ("?", 0))[0]
        return f"part {self.part_id} ({self.group}), sample {sid!r} (row {row})"

    def load_layouts(self) -> dict[str, ChunkLayout]:
        if self.layouts is None:
            self.layouts = self._load_layouts()
        return self.layouts

    def _load_layouts(self) -> dict[str, ChunkLayout]:
        """Array layouts, each checked against the spec's shapes and the group's attributes."""
        cache = self.cache
        check_inside(cache.fs, cache.root, self.path, f"part {self.part_id}")
        gpath = f"{self.path}/zarr.json"
        try:
            group = parse_json(cache._cat_many([gpath])[gpath], gpath, CorruptionError)
            attrs = group["attributes"]["rvcache"]
            names = attrs["arrays"]
            n, S = attrs["num_samples"], attrs["samples_per_shard"]
            if not (isinstance(names, list) and all(isinstance(x, str) for x in names)
                    and len(set(names)) == len(names)):
                raise TypeError(f"arrays {names!r} is not a list of distinct names")
            if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in (n, S)):
                raise TypeError(f"num_samples {n!r} / samples_per_shard {S!r} are not integers")
        except FileNotFoundError:
            raise CorruptionError(f"part {self.part_id}: group {self.group} is missing") from None
        except (KeyError, TypeError) as e:
            raise CorruptionError(f"part {self.part_id}: {self.group}/zarr.json lacks the "
                                  f"rvcache attributes ({type(e).__name__}: {e})") from None
        here = f"part {self.part_id} ({self.group})"
        got = tuple(attrs.get(k) for k in ("part_id", "attempt", "K", "H", "W"))
        want = (self.part_id, self.attempt, cache.K, cache.H, cache.W)
        if got != want:
            raise SchemaError(f"{here}: group attributes (part_id, attempt, K, H, W) = {got}, "
                              f"expected {want} from the manifest and rvcache.json")
        if "format_version" in attrs and major_of(attrs["format_version"], here) != major_of(
                cache.spec["format_version"], "rvcache.json"):
            raise SchemaError(f"{here}: group format_version {attrs['format_version']} differs in "
                              f"major version from rvcache.json's {cache.spec['format_version']}")
        self.tables = attrs.get("layout") == LAYOUT
        if self.tables:
            return load_table_layouts(self, attrs, names, n, S, here)
        return check_layouts(self, names, n=n, S=S, here=here, required=required_arrays(names),
                             known=STORED_BY_NAME,
                             problems_of=lambda lay: layout_problems(lay, n=n, K=cache.K, H=cache.H,
                                                                     W=cache.W))

    def shard_path(self, layout: ChunkLayout, shard: int) -> str:
        return f"{self.path}/{layout.name}/{layout.shard_key(shard)}"

    def ensure_indexes(self, shard: int, row: int, names: list[str] | None = None,
                       where: str | None = None) -> None:
        layouts = self.load_layouts()
        todo = [layouts[name] for name in (layouts if names is None else names)
                if (name, shard) not in self.indexes]
        if not todo:
            return
        blobs = self.cache._read_ranges(
            [(self.shard_path(lay, shard), 0, lay.index_bytes) for lay in todo], self, row
        )
        for lay, raw in zip(todo, blobs, strict=True):
            self.store_index(lay, shard, raw, row, where)

    def store_index(self, lay: ChunkLayout, shard: int, raw: bytes, row: int,
                    where: str | None = None) -> None:
        index = parse_shard_index(raw, lay)
        if index is None:
            raise CorruptionError(
                f"{where or self.where(row)}: shard index of array {lay.name!r} (shard {shard}) "
                "fails its crc32c checksum or is truncated"
            )
        self.indexes[(lay.name, shard)] = index
