"""open_cache / Cache: the contract dict of any sample of an rvcache at any fsspec URL.

Fast path (the default): the part's array metadata and shard indexes are read once and
cached; a sample is one byte-range read per stored array (``os.pread`` on local disk, one
concurrent ``cat_ranges`` on object storage), a crc32c check, decompression straight into
one allocation holding the whole sample, and rvdata.derive for the derived keys.
``Cache.read_zarr(i)`` reads the same sample through zarr-python (the reference path).

A cache is untrusted input (schemas/SPEC.md sections 1 and 9): every path it names must stay
inside its root, every size and count it declares is bounded (rvdata/cache/limits.py)
before anything is allocated or read with it, a listed sample whose chunk is missing is a
CorruptionError on every read path (zarr-python alone would return fill values), and the
manifest's bytes reach pyarrow as a buffer, never as a Python file object.

Notation: K: sweeps, H x W: range image, M: objects of the sample, S: samples per shard.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
from collections import OrderedDict
from collections.abc import Iterator
from typing import Any

import numpy as np

from rvdata.cache.codecs import (
    FEATURE_CHANNEL_ARRAYS,
    STORED_ARRAYS,
    crc_ok,
    decode_chunk,
    entry_problem,
)
from rvdata.cache.layout import (
    MANIFEST_NAME,
    cache_fs,
    check_inside,
    is_local,
    join,
    retry_reads,
)
from rvdata.cache.limits import check_shape
from rvdata.cache.manifest import manifest_problems, read_manifest_file
from rvdata.cache.parts import _Part, carve
from rvdata.cache.read_tables import prefetch_tables, read_table_sample, read_zarr_table_sample
from rvdata.cache.spec import read_cache_metadata
from rvdata.cache.sweep_cache import PER_CALL_ROWS, SweepCache
from rvdata.contract import INDEX_ARRAYS, KEY_BY_NAME, value_bounds
from rvdata.derive import CURRENT_KEYS, SPHERICAL_KEYS, SweepMemo, derive_sample
from rvdata.errors import CorruptionError, SchemaError

logger = logging.getLogger(__name__)

# decoded straight into the sample's output arrays (the others into per-thread scratch)
_OUT = ("features", "warp_offset", "current_offset", *INDEX_ARRAYS, "valid", "cell_class")
_DIRECT = tuple(n for n in _OUT if n != "valid")
_MAX_FDS = 256


class Cache:
    """An opened rvcache: ``len(cache)``, ``cache.manifest``, ``cache.spec``, ``cache[i]``."""

    def __init__(self, url: str, storage_options: dict[str, Any] | None = None) -> None:
        self.url = url
        self.storage_options = dict(storage_options or {})
        self._fds: OrderedDict[str, int] = OrderedDict()
        self._fd_lock = threading.Lock()
        self._zarr_arrays: dict[tuple[str, str], Any] = {}
        self._sweeps: SweepCache | None = None  # keep_sweeps
        self.fs, self.root = cache_fs(url, self.storage_options)
        self._local = is_local(self.fs)
        try:
            self.spec: dict[str, Any] = read_cache_metadata(self.fs, self.root)
        except FileNotFoundError:
            raise SchemaError(f"{url}: no rvcache.json (not an rvcache, or a build that never started)") from None
        try:
            self.manifest = read_manifest_file(self.fs, self.root)
        except FileNotFoundError:
            raise SchemaError(f"{url}: no manifest.parquet (a build that has not finished)") from None
        self.K, self.H, self.W = check_shape(self.spec["shape"], "rvcache.json")
        cols = self.manifest.select(["sample_id", "part", "row", "part_path", "num_objects"]).to_pydict()
        problems = manifest_problems(cols, join(self.root, MANIFEST_NAME), limit=1)
        if problems:
            raise SchemaError(problems[0])
        self._row = np.asarray(cols["row"], dtype=np.int64)
        groups = cols["part_path"]
        self._parts: dict[str, _Part] = {}
        for sid, part, row, group, nobj in zip(cols["sample_id"], cols["part"], cols["row"], groups,
                                               cols["num_objects"], strict=True):
            p = self._parts.get(group)
            if p is None:
                p = self._parts[group] = _Part(self, part, group)
            p.rows[row] = (sid, nobj)
        self._part_of = [self._parts[g] for g in groups]

    # -------------------------------------------------------------------- public API
    def __len__(self) -> int:
        return self.manifest.num_rows

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        return f"Cache({self.url!r}, samples={len(self)}, parts={len(self._parts)})"

    @property
    def parts(self) -> list[str]:
        """Group paths (relative to the cache root) of the parts the manifest lists."""
        return list(self._parts)

    def __getitem__(self, i: int) -> dict[str, Any]:
        """The contract dict of manifest row ``i`` (rvdata/contract.py)."""
        part, row = self._locate(i)
        stored, out = self._read_stored(part, row)
        return _derive_checked(part, row, stored, out)

    def read_stored(self, i: int) -> dict[str, Any]:
        """The stored arrays of manifest row ``i`` (schemas/SPEC.md), without derivation, as
        one sample's quantities (3.x: its K sweep rows stacked); fresh arrays the caller owns."""
        part, row = self._locate(i)
        stored, _ = self._read_stored(part, row, owned=True)
        return stored

    def read_zarr(self, i: int) -> dict[str, Any]:
        """The contract dict of row ``i`` read through zarr-python (reference / slow path)."""
        import zarr

        part, row = self._locate(i)
        if part.load_layouts() and part.tables:
            return read_zarr_table_sample(self, part, row)
        # zarr-python reads a missing or short chunk as fill values: check every chunk first
        shard, ranges, names = self._plan(part, row)
        for name, blob in zip(names, self._read_ranges(ranges, part, row), strict=True):
            if not crc_ok(blob):
                raise CorruptionError(f"{part.where(row)}: chunk of array {name!r} (shard {shard}) "
                                      "fails its crc32c checksum")
        stored: dict[str, Any] = {}
        try:
            for name in part.load_layouts():
                key = (part.group, name)
                arr = self._zarr_arrays.get(key)
                if arr is None:
                    arr = zarr.open_array(self._zarr_store(f"{part.group}/{name}"), mode="r")
                    self._zarr_arrays[key] = arr
                stored[name] = arr[row]
        except Exception as e:  # zarr-python's own errors for damaged bytes
            raise CorruptionError(f"{part.where(row)}: zarr-python cannot read it "
                                  f"({type(e).__name__}: {e})") from None
        return _derive_checked(part, row, self._check_values(part, row, _split_features(stored)))

    def _zarr_array(self, part: _Part, name: str) -> Any:
        import zarr

        key = (part.group, name)
        arr = self._zarr_arrays.get(key)
        if arr is None:
            arr = zarr.open_array(self._zarr_store(f"{part.group}/{name}"), mode="r")
            self._zarr_arrays[key] = arr
        return arr

    def close(self) -> None:
        with self._fd_lock:
            for fd in self._fds.values():
                os.close(fd)
            self._fds.clear()

    def __getstate__(self) -> dict[str, Any]:
        return {"url": self.url, "storage_options": self.storage_options}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["url"], state["storage_options"])  # type: ignore[misc]

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # interpreter shutdown
            self.close()

    # --------------------------------------------------------------------- internals
    def _locate(self, i: int) -> tuple[_Part, int]:
        n = len(self)
        if not isinstance(i, int | np.integer):
            raise TypeError(f"cache index must be an int, got {type(i).__name__}")
        j = int(i) + n if i < 0 else int(i)
        if not 0 <= j < n:
            raise IndexError(f"sample {i} out of range for a cache of {n} samples")
        return self._part_of[j], int(self._row[j])

    def _zarr_store(self, rel: str) -> Any:
        import zarr.storage

        if self._local:
            return zarr.storage.LocalStore(join(self.root, rel), read_only=True)
        return zarr.storage.FsspecStore.from_url(
            f"{self.url.rstrip('/')}/{rel}", storage_options=self.storage_options, read_only=True
        )

    def _fd(self, path: str) -> int:
        with self._fd_lock:
            fd = self._fds.get(path)
            if fd is not None:
                self._fds.move_to_end(path)
                return fd
            check_inside(self.fs, self.root, path, "shard file")
            fd = os.open(path, os.O_RDONLY)
            self._fds[path] = fd
            if len(self._fds) > _MAX_FDS:
                _, old = self._fds.popitem(last=False)
                os.close(old)
            return fd

    def _cat_many(self, paths: list[str]) -> dict[str, bytes]:
        if self._local:
            out = {}
            for p in paths:
                with open(p, "rb") as f:
                    out[p] = f.read()
            return out
        blobs = retry_reads(lambda: self.fs.cat(paths, on_error="raise"),
                            what=f"{self.url}: reading {len(paths)} files")
        return {p: blobs[p] if p in blobs else blobs[self.fs._strip_protocol(p)] for p in paths}

    def _read_ranges(self, ranges: list[tuple[str, int, int]], part: _Part, row: int) -> list[bytes]:
        """Bytes [start, end) of each (path, start, end); CorruptionError if a file is missing
        or shorter. Every range was bounded (codecs.entry_problem) before it gets here.
        Ranges a read_many prefetched (object stores) come from memory."""
        pre = getattr(_tls, "prefetched", None)
        if pre and all(r in pre for r in ranges):
            return [pre[r] for r in ranges]
        try:
            if self._local:
                out = _pread_coalesced(self._fd, ranges)
            else:
                out = retry_reads(lambda: list(self.fs.cat_ranges(
                    [r[0] for r in ranges], [r[1] for r in ranges], [r[2] for r in ranges],
                    on_error="raise")), what=f"{part.where(row)}: reading shard ranges")
        except FileNotFoundError as e:
            raise CorruptionError(f"{part.where(row)}: missing file ({e})") from None
        except IsADirectoryError as e:
            raise CorruptionError(f"{part.where(row)}: a folder where a shard file belongs ({e})") from None
        for (path, start, end), blob in zip(ranges, out, strict=True):
            if len(blob) != end - start:
                raise CorruptionError(f"{part.where(row)}: {path} ends before byte {end} "
                                      f"(got {len(blob)} of bytes {start}..{end})")
        return out

    def _read_stored(self, part: _Part, row: int, owned: bool = False
                     ) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        if part.load_layouts() and part.tables:
            stored, out, _ = read_table_sample(self, part, row, owned)
            return stored, out
        shard, ranges, names = self._plan(part, row)
        blobs = self._read_ranges(ranges, part, row)
        return self._decode(part, row, shard, dict(zip(names, blobs, strict=True)), owned)

    def _allocate(self, given: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """One sample's output arrays (catalog dtypes and shapes), carved out of one allocation;
        ``given``: preallocated ones for some keys (C-contiguous, checked), used as they are."""
        shapes = {n: KEY_BY_NAME[n].shape(K=self.K, H=self.H, W=self.W, M=0) for n in _OUT}
        given = {n: a for n, a in (given or {}).items() if n in shapes}
        for n, a in given.items():
            if a.shape != shapes[n] or a.dtype != KEY_BY_NAME[n].numpy_dtype or not a.flags.c_contiguous:
                raise ValueError(f"out[{n!r}]: expected a C-contiguous {KEY_BY_NAME[n].numpy_dtype} "
                                 f"array of shape {shapes[n]}, got {a.dtype} {a.shape}")
        rest = carve([(n, KEY_BY_NAME[n].numpy_dtype, shapes[n]) for n in _OUT if n not in given])
        return {**rest, **given}

    def keep_sweeps(self, rows: int) -> None:
        """Keep up to ``rows`` decoded sweep rows (3.x parts) across ``read_many`` calls, with
        their per-sweep derived arrays (rvdata/cache/sweep_cache.py; about 2.4 MB a row at
        32 x 1088): a stream reading runs of consecutive frames decodes each sweep once.
        0: keep nothing between calls (each call still shares rows among its samples)."""
        self._sweeps = SweepCache(rows, self.K) if rows > 0 else None

    def read_many(self, indices: Any, out: list[dict[str, np.ndarray]] | None = None
                  ) -> list[dict[str, Any]]:
        """The contract dicts of many manifest rows; on object storage every byte range of
        all of them is fetched in one concurrent request batch (local disk: one by one).
        3.x parts: each sweep row is decoded (and its per-sweep arrays derived) once per call,
        or once while kept (``keep_sweeps``). ``out`` (3.x parts): per sample, preallocated
        arrays for some keys of its dict (e.g. slots of a batch) that the sample is written
        into; the bits are those of ``cache[i]`` either way."""
        locs = [self._locate(int(i)) for i in indices]
        if out is not None and len(out) != len(locs):
            raise ValueError(f"read_many: {len(out)} output dicts for {len(locs)} samples")
        if any(p.load_layouts() is not None and p.tables for p, _ in locs):
            sweeps = self._sweeps if self._sweeps is not None else SweepCache(PER_CALL_ROWS, self.K)
            tables = [(p, r) for p, r in locs if p.tables]
            _tls.prefetched = None if self._local or not tables else prefetch_tables(self, tables)
            try:
                return [_derive_checked(p, r, *(read_table_sample(self, p, r, False, sweeps,
                                                                  out[j] if out is not None else None)
                                                if p.tables else self._read_stored(p, r)))
                        for j, (p, r) in enumerate(locs)]
            finally:
                _tls.prefetched = None
        if self._local:
            return [_derive_checked(p, r, *self._read_stored(p, r)) for p, r in locs]
        by_part: dict[str, tuple[_Part, set[int], int]] = {}
        for p, r in locs:  # shard indexes of every part and shard involved, in one batch
            lay = next(iter(p.load_layouts().values()))
            entry = by_part.setdefault(p.group, (p, set(), r))
            entry[1].add(r // lay.samples_per_shard)
        todo = []
        for p, shards, r in by_part.values():
            for shard in sorted(shards):
                todo += [(p, shard, r, lay) for name, lay in p.load_layouts().items()
                         if (name, shard) not in p.indexes]
        if todo:
            raws = self._read_ranges([(p.shard_path(lay, sh), 0, lay.index_bytes) for p, sh, _, lay in todo],
                                     todo[0][0], todo[0][2])
            for (p, sh, r, lay), raw in zip(todo, raws, strict=True):
                p.store_index(lay, sh, raw, r)
        plans = [self._plan(p, r) for p, r in locs]
        flat = [rng for _, ranges, _ in plans for rng in ranges]
        blobs = self._read_ranges(flat, locs[0][0], locs[0][1]) if flat else []
        out, pos = [], 0
        for (p, r), (shard, ranges, names) in zip(locs, plans, strict=True):
            mine = dict(zip(names, blobs[pos : pos + len(ranges)], strict=True))
            pos += len(ranges)
            out.append(_derive_checked(p, r, *self._decode(p, r, shard, mine)))
        return out

    def _plan(self, part: _Part, row: int, names_in: list[str] | None = None, where: str | None = None
              ) -> tuple[int, list[tuple[str, int, int]], list[str]]:
        """(shard, byte ranges, array names) of the chunks of one row of the arrays
        ``names_in`` (default: every array of the part; 3.x: one table's)."""
        layouts = part.load_layouts()
        S = next(iter(layouts.values())).samples_per_shard
        shard, j = divmod(row, S)
        part.ensure_indexes(shard, row, names_in, where)
        ranges, names = [], []
        for name in layouts if names_in is None else names_in:  # names_in: in layout order
            lay = layouts[name]
            off, nbytes = part.indexes[(name, shard)][j].tolist()
            problem = entry_problem(off, nbytes, lay)
            if problem is not None:
                raise CorruptionError(f"{where or part.where(row)}: chunk of array {name!r} (shard {shard}) "
                                      f"{problem}")
            ranges.append((part.shard_path(lay, shard), off, off + nbytes))
            names.append(name)
        return shard, ranges, names

    def _decode(self, part: _Part, row: int, shard: int, blobs: dict[str, bytes], owned: bool = False
                ) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """Decode one 2.x sample's chunks into one allocation; -> (stored arrays, output
        arrays). ``owned``: the spherical channels get fresh arrays, not per-thread scratch."""
        out = self._allocate()
        scratch = {} if owned else _spherical_scratch(self.K, self.H, self.W)
        stored: dict[str, Any] = {}
        for name, lay in part.load_layouts().items():
            dest = out.get(name) if name in _DIRECT else scratch.get(name)
            try:
                stored[name] = decode_chunk(blobs[name], lay, dest)
            except CorruptionError as e:
                raise CorruptionError(f"{part.where(row)}: chunk of array {name!r} (shard {shard}) {e}") from None
        return self._check_values(part, row, _split_features(stored)), out

    def _check_values(self, part: _Part, row: int, stored: dict[str, Any]) -> dict[str, Any]:
        """Values the reader indexes with, checked (SPEC.md "Limits"); then the padded object
        arrays cut to the sample's object count."""
        M = int(stored.pop("num_objects"))
        m_rows = len(stored["boxes"])
        listed = part.rows[row][1]
        if not 0 <= M <= m_rows or listed != M:
            raise CorruptionError(f"{part.where(row)}: stored num_objects {M}, the manifest says "
                                  f"{listed} (the part has {m_rows} object rows)")
        for name in INDEX_ARRAYS:  # the catalog's index arrays, bounded (SPEC.md section 9)
            lo, hi = value_bounds(name, H=self.H, W=self.W, M=M)
            a = stored[name]
            if a.size and (int(a.min()) < lo or (hi is not None and int(a.max()) >= hi)):
                raise CorruptionError(f"{part.where(row)}: {name} holds values outside "
                                      f"[{lo}, {hi if hi is not None else 'inf'})")
        for a in STORED_ARRAYS:
            if a.per_object:
                stored[a.name] = np.ascontiguousarray(stored[a.name][:M])
        return stored


_tls = threading.local()


def _pread_coalesced(fd_of: Any, ranges: list[tuple[str, int, int]]) -> list[Any]:
    """Local reads, in the order asked: ranges that continue one another in the same file
    (a sample's sweep rows are consecutive rows of a shard) are read with one pread and
    handed out as memoryview slices; a short read gives short slices (the caller checks
    every length)."""
    out: list[Any] = [None] * len(ranges)
    order = sorted(range(len(ranges)), key=lambda i: ranges[i][:2])
    i, n = 0, len(order)
    while i < n:
        path, start, end = ranges[order[i]]
        k = i + 1
        while k < n and ranges[order[k]][0] == path and ranges[order[k]][1] == end:
            end = ranges[order[k]][2]
            k += 1
        blob = os.pread(fd_of(path), end - start, start)
        if k == i + 1:
            out[order[i]] = blob
        else:
            mv = memoryview(blob)
            for j in order[i:k]:
                out[j] = mv[ranges[j][1] - start : ranges[j][2] - start]
        i = k
    return out


def _derive_checked(part: _Part, row: int, stored: dict[str, Any],
                    out: dict[str, np.ndarray] | None = None,
                    memos: list[SweepMemo | None] | None = None) -> dict[str, Any]:
    try:
        return derive_sample(stored, out=out, memos=memos)
    except np.linalg.LinAlgError as e:  # a singular current_SE3_sensor
        raise CorruptionError(f"{part.where(row)}: current_SE3_sensor cannot be inverted ({e})") from None


def _split_features(stored: dict[str, Any]) -> dict[str, Any]:
    """A stored whole ``features`` array stands for its six channel arrays (views)."""
    features = stored.pop("features", None)
    if features is not None:
        for slot, name in enumerate(FEATURE_CHANNEL_ARRAYS):
            stored[name] = features[:, slot]
    return stored


def _spherical_scratch(K: int, H: int, W: int) -> dict[str, np.ndarray]:
    """Per-thread (K, H, W) float32 buffers the spherical channels decode into (then copied)."""
    s = getattr(_tls, "spherical", None)
    if s is None or s["range_m"].shape != (K, H, W):
        s = {name: np.empty((K, H, W), np.float32) for name in (*SPHERICAL_KEYS, *CURRENT_KEYS)}
        _tls.spherical = s
    return s


def open_cache(url: str, **storage_options: Any) -> Cache:
    """Open the rvcache at ``url`` (local path, ``s3://``, ``memory://``, any fsspec URL).

    SchemaError when there is no rvcache there or it has another major format version.
    """
    return Cache(url, storage_options)
