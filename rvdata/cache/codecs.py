"""How each stored array is encoded, and the 1.x / 2.x per-sample storage plan.

(3.x's sweep and frame tables: rvdata/cache/tables.py; both read codecs off the catalog.)
Every stored array has a leading row axis (2.x: ``sample``) and one inner chunk per row, inside
shards of ``samples_per_shard`` rows (Zarr v3 ``sharding_indexed`` with the shard index
at the start of each shard file). Inner chunks are ``bytes`` (little endian) or
``vlen-utf8``, then a compressor, then ``crc32c``; the shard index is ``bytes`` + ``crc32c``.
Object arrays are padded per part to its largest object count (``num_objects`` says how
many rows of a sample are real).

This module also decodes one inner chunk without zarr-python (the reader's fast path):
check the crc32c, decompress straight into the destination array, done.

Notation: N: samples of a part, M_max: objects of the part's fullest sample.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Literal

import crc32c as _crc32c
import numcodecs.blosc as _blosc
import numpy as np
import zstandard

from rvdata.cache.limits import (
    MAX_BOX_ID_BYTES,
    MAX_OBJECTS,
    MAX_PART_SAMPLES,
    MAX_SAMPLES_PER_SHARD,
    blosc_sizes,
    zstd_bound,
    zstd_content_size,
)
from rvdata.contract import BY_NAME, CATALOG, CHANNEL_ARRAYS, HASH_ORDER, KeySpec, dim_sizes
from rvdata.errors import ConfigError, CorruptionError, SchemaError

EMPTY_CHUNK = 2**64 - 1  # offset and nbytes of an inner chunk that was never written
INDEX_ENTRY_BYTES = 16


@dataclass(frozen=True)
class CodecSpec:
    """One compressor: blosc (cname, clevel, shuffle) or zstd (clevel)."""

    kind: Literal["blosc", "zstd"]
    clevel: int
    cname: Literal["zstd", "lz4", "lz4hc", "blosclz", "zlib"] = "zstd"
    shuffle: Literal["noshuffle", "shuffle", "bitshuffle"] = "shuffle"

    def __post_init__(self) -> None:
        if self.kind not in ("blosc", "zstd"):
            raise ConfigError(f"codec kind {self.kind!r}: expected 'blosc' or 'zstd'")
        if not 0 <= self.clevel <= 22:
            raise ConfigError(f"codec clevel {self.clevel}: expected 0..22")

    def zarr_codec(self, itemsize: int) -> Any:
        from zarr.codecs import BloscCodec, ZstdCodec

        if self.kind == "zstd":
            return ZstdCodec(level=self.clevel, checksum=False)
        return BloscCodec(cname=self.cname, clevel=self.clevel, shuffle=self.shuffle,
                          typesize=max(1, itemsize))


@dataclass(frozen=True)
class StoredArray:
    name: str
    dtype: str  # numpy dtype name, or "str" (zarr "string", vlen-utf8)
    dims: tuple[str, ...]  # after the leading "sample" axis
    codec: CodecSpec
    per_object: bool = False  # padded to M_max along its first dim
    units: str = ""
    meaning: str = ""
    optional: bool = False  # a derived array the writer may store (else the reader derives it)
    table: str = "sample"  # "sample" (2.x per-sample layout), "frames" or "sweeps" (3.x)

    @property
    def path(self) -> str:
        """Its folder in the part's group: the name, under its table's group in 3.x."""
        return self.name if self.table == "sample" else f"{self.table}/{self.name}"

    @property
    def numpy_dtype(self) -> np.dtype[Any]:
        return np.dtype(object) if self.dtype == "str" else np.dtype(self.dtype)


def parse_codec(text: str) -> CodecSpec:
    """A catalog codec string: "zstd:<level>" or "blosc:<cname>:<level>:<shuffle>"."""
    parts = text.split(":")
    try:
        if parts[0] == "zstd" and len(parts) == 2:
            return CodecSpec("zstd", int(parts[1]))
        if parts[0] == "blosc" and len(parts) == 4:
            return CodecSpec("blosc", int(parts[2]), cname=parts[1], shuffle=parts[3])  # type: ignore[arg-type]
    except ValueError:
        pass
    raise ConfigError(f"codec {text!r}: expected 'zstd:<level>' or 'blosc:<cname>:<level>:<shuffle>'")


def _stored(a: KeySpec, *, table: str = "sample") -> StoredArray:
    stored = a.stored_v2 if table == "sample" else a.stored_v3
    meaning = a.meaning
    if a.name == "features":
        meaning += (" (stored whole when channels 3-4 are stored: replaces the six channel arrays)")
    elif stored == "optional" and "stored for speed" not in meaning:
        meaning += " (derived; stored for speed)"
    return StoredArray(a.name, a.dtype, a.dims if table == "sample" else a.dims_v3, parse_codec(a.codec),
                       per_object=a.per_object, units=a.units, meaning=meaning,
                       optional=stored == "optional", table=table)


def _plan() -> tuple[StoredArray, ...]:
    """The 2.x per-sample layout: every catalog array stored in 2.x, hashed ones first.

    Codecs are catalog data (rvdata/contract.py; SPEC.md "Storage choices").
    """
    always = [_stored(BY_NAME[n]) for n in HASH_ORDER]
    optional = [_stored(a) for a in CATALOG if a.stored_v2 == "optional" and a.name != "features"]
    return (*always, *optional, _stored(BY_NAME["features"]))


ALL_STORED_ARRAYS: tuple[StoredArray, ...] = _plan()
STORED_ARRAYS = tuple(a for a in ALL_STORED_ARRAYS if not a.optional)  # always stored
OPTIONAL_ARRAYS = tuple(a for a in ALL_STORED_ARRAYS if a.optional)
STORED_BY_NAME = {a.name: a for a in ALL_STORED_ARRAYS}
FEATURE_CHANNEL_ARRAYS = tuple(a.name for a in CHANNEL_ARRAYS)  # = features[:, 0..5]


def physical_arrays(store: tuple[str, ...]) -> tuple[StoredArray, ...]:
    """The arrays a part holds when it also stores the derived arrays ``store``.

    With both ``_current`` channels stored, the whole ``features`` array is stored instead
    of its six channel arrays (one chunk: compresses smaller and decodes faster).
    """
    whole = "range_current_m" in store and "azimuth_current_rad" in store
    out = [a for a in STORED_ARRAYS if not (whole and a.name in FEATURE_CHANNEL_ARRAYS)]
    for a in OPTIONAL_ARRAYS:
        if a.name == "features":
            if whole:
                out.insert(0, a)
        elif a.name in store and not (whole and a.name in FEATURE_CHANNEL_ARRAYS):
            out.append(a)
    return tuple(out)


def required_arrays(present: list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """Array names a part must hold, given those it holds (features replaces its channels)."""
    whole = "features" in present
    return tuple(a.name for a in STORED_ARRAYS if not (whole and a.name in FEATURE_CHANNEL_ARRAYS))


def stored_shape(a: StoredArray, *, K: int, H: int, W: int, M: int) -> tuple[int, ...]:
    """Shape of one sample's chunk of a stored array (M: the part's padded object count)."""
    sizes = dim_sizes(K=K, H=H, W=W, M=M)
    return tuple(sizes[d] for d in a.dims)


def zarr_serializer(a: StoredArray, chunk_shape: tuple[int, ...]) -> Any:
    """The sharding codec of one stored array (inner chunk = one sample)."""
    from zarr.codecs import BytesCodec, Crc32cCodec, ShardingCodec, VLenUTF8Codec

    first = VLenUTF8Codec() if a.dtype == "str" else BytesCodec(endian="little")
    return ShardingCodec(
        chunk_shape=chunk_shape,
        codecs=[first, a.codec.zarr_codec(a.numpy_dtype.itemsize if a.dtype != "str" else 1),
                Crc32cCodec()],
        index_codecs=[BytesCodec(endian="little"), Crc32cCodec()],
        index_location="start",
    )


# ----------------------------------------------------------------------------- fast decode

_DTYPES = ("float32", "float64", "int32", "int64", "uint8", "bool", "string")


@dataclass(frozen=True)
class ChunkLayout:
    """What the fast path needs from one array's zarr.json."""

    name: str
    dtype: np.dtype[Any]  # object for strings
    shape: tuple[int, ...]  # full array shape (N, ...)
    inner: tuple[int, ...]  # inner chunk shape (1, ...)
    samples_per_shard: int
    compressor: str  # "blosc" | "zstd"
    fill_value: Any

    @property
    def index_bytes(self) -> int:
        return self.samples_per_shard * INDEX_ENTRY_BYTES + 4

    @cached_property
    def items(self) -> int:
        return math.prod(self.inner[1:])

    @cached_property
    def raw_nbytes(self) -> int:
        """Decoded bytes of one chunk (strings: the most the format allows)."""
        if self.dtype == object:
            return 4 + self.items * (4 + MAX_BOX_ID_BYTES)
        return self.items * self.dtype.itemsize

    @cached_property
    def max_chunk_bytes(self) -> int:
        """The largest a stored inner chunk (compressed + crc32c) of this array can be."""
        n = self.raw_nbytes
        return (zstd_bound(n) if self.compressor == "zstd" else n + 16) + 4

    def shard_key(self, shard: int) -> str:
        return "c/" + "/".join([str(shard)] + ["0"] * (len(self.shape) - 1))


def _int_tuple(v: Any, what: str, where: str) -> tuple[int, ...]:
    if not isinstance(v, list) or not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0
                                          for x in v):
        raise SchemaError(f"{where}: {what} {v!r} is not a list of non-negative integers")
    return tuple(v)


def layout_from_metadata(name: str, meta: dict[str, Any], where: str = "") -> ChunkLayout:
    """Parse an array's zarr.json; SchemaError if it is not the layout the fast path reads.

    Every size is bounded here (limits.py), before anything is read or allocated with it.
    """
    where = f"{where or 'array'} {name!r}"
    try:
        if meta.get("zarr_format") != 3 or meta.get("node_type") != "array":
            raise SchemaError(f"{where}: not a Zarr v3 array (zarr_format {meta.get('zarr_format')!r}, "
                              f"node_type {meta.get('node_type')!r})")
        codecs = meta["codecs"]
        if len(codecs) != 1 or codecs[0]["name"] != "sharding_indexed":
            raise SchemaError(f"{where}: expected one sharding_indexed codec")
        cfg = codecs[0]["configuration"]
        for c in [codecs[0], *cfg["codecs"], *cfg["index_codecs"]]:  # what zarr-python requires
            if not set(c) <= {"name", "configuration"} or not isinstance(c.get("configuration", {}), dict):
                raise SchemaError(f"{where}: codec entry {c!r} is not {{name, configuration}}")
        shape = _int_tuple(meta["shape"], "shape", where)
        inner = _int_tuple(cfg["chunk_shape"], "inner chunk_shape", where)
        shard = _int_tuple(meta["chunk_grid"]["configuration"]["chunk_shape"], "shard chunk_shape", where)
        if meta["chunk_grid"].get("name") != "regular":
            raise SchemaError(f"{where}: expected a regular chunk grid")
        names = [c["name"] for c in cfg["codecs"]]
        if cfg.get("index_location", "end") != "start":
            raise SchemaError(f"{where}: expected index_location 'start'")
        if [c["name"] for c in cfg["index_codecs"]] != ["bytes", "crc32c"]:
            raise SchemaError(f"{where}: expected index codecs bytes + crc32c")
        if cfg["index_codecs"][0].get("configuration", {}).get("endian", "little") != "little":
            raise SchemaError(f"{where}: expected a little-endian shard index")
        if len(names) != 3 or names[0] not in ("bytes", "vlen-utf8") or names[2] != "crc32c":
            raise SchemaError(f"{where}: expected inner codecs bytes|vlen-utf8, compressor, crc32c; got {names}")
        if names[0] == "bytes" and cfg["codecs"][0].get("configuration", {}).get("endian", "little") != "little":
            raise SchemaError(f"{where}: expected little-endian bytes")
        if names[1] not in ("blosc", "zstd"):
            raise SchemaError(f"{where}: unsupported compressor {names[1]!r}")
        if not (len(shape) == len(inner) == len(shard) >= 1):
            raise SchemaError(f"{where}: shape {shape}, shards {shard} and inner chunks {inner} "
                              "differ in rank")
        if inner[0] != 1 or inner[1:] != shard[1:] or shard[1:] != shape[1:]:
            raise SchemaError(f"{where}: expected one sample per inner chunk and one shard across "
                              f"the sample axis, got inner {inner} in shards {shard} of {shape}")
        if not 1 <= shard[0] <= MAX_SAMPLES_PER_SHARD:
            raise SchemaError(f"{where}: {shard[0]} samples per shard, expected 1..{MAX_SAMPLES_PER_SHARD}")
        if shape[0] > MAX_PART_SAMPLES:
            raise SchemaError(f"{where}: {shape[0]} samples, more than {MAX_PART_SAMPLES}")
        dtype_name = meta["data_type"]
        if dtype_name not in _DTYPES:
            raise SchemaError(f"{where}: data_type {dtype_name!r}, expected one of {list(_DTYPES)}")
        if (dtype_name == "string") != (names[0] == "vlen-utf8"):
            raise SchemaError(f"{where}: data_type {dtype_name!r} with inner codec {names[0]!r}")
        dtype = np.dtype(object) if dtype_name == "string" else np.dtype(dtype_name)
        return ChunkLayout(
            name=name, dtype=dtype, shape=shape, inner=inner,
            samples_per_shard=shard[0], compressor=names[1], fill_value=meta.get("fill_value"),
        )
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
        raise SchemaError(f"{where}: unreadable zarr.json ({type(e).__name__}: {e})") from None


def layout_problems(lay: ChunkLayout, *, n: int, K: int, H: int, W: int) -> list[str]:
    """What is wrong with an array's layout against the spec's shapes and its part (n samples)."""
    return array_layout_problems(lay, STORED_BY_NAME.get(lay.name),
                                 lambda a, m: (n, *stored_shape(a, K=K, H=H, W=W, M=m)))


def array_layout_problems(lay: ChunkLayout, a: StoredArray | None,
                          want_shape: Callable[[StoredArray, int], tuple[int, ...]]) -> list[str]:
    """Layout problems of one array against its catalog entry ``a`` (None: unknown) and the
    shape ``want_shape(a, object rows)`` it must have (any layout version)."""
    if a is None:
        return [f"array {lay.name!r} is unknown to this reader"]
    out = []
    if lay.dtype != a.numpy_dtype:
        out.append(f"array {lay.name!r}: dtype {lay.dtype}, expected {a.dtype}")
    m = lay.shape[1] if a.per_object and len(lay.shape) > 1 else 0
    if a.per_object and not 1 <= m <= MAX_OBJECTS:
        out.append(f"array {lay.name!r}: {m} object rows, expected 1..{MAX_OBJECTS}")
        return out
    want = want_shape(a, m)
    if lay.shape != want:
        out.append(f"array {lay.name!r}: shape {lay.shape}, expected {want}")
    return out


def parse_shard_index(raw: bytes, layout: ChunkLayout) -> np.ndarray | None:
    """(S, 2) uint64 (offset, nbytes) of a shard's inner chunks, or None if its crc fails."""
    if len(raw) != layout.index_bytes or not crc_ok(raw):
        return None
    return np.frombuffer(raw, dtype="<u8", count=2 * layout.samples_per_shard).reshape(-1, 2)


def entry_problem(off: int, nbytes: int, layout: ChunkLayout, file_size: int | None = None) -> str | None:
    """What is wrong with a shard index entry (offset, nbytes) of a listed sample; None if fine."""
    if off == EMPTY_CHUNK and nbytes == EMPTY_CHUNK:
        return "was never written (empty shard index entry)"
    if nbytes < 5 or nbytes > layout.max_chunk_bytes:
        return f"claims {nbytes} bytes, outside 5..{layout.max_chunk_bytes} for this array"
    if off < layout.index_bytes or off + nbytes > (file_size if file_size is not None else 2**62):
        where = f"the {file_size}-byte shard file" if file_size is not None else "its shard file"
        return f"lies outside {where} (offset {off}, {nbytes} bytes)"
    return None


def crc_ok(data: bytes | memoryview) -> bool:
    mv = memoryview(data)
    if len(mv) < 4:
        return False
    return _crc32c.crc32c(mv[:-4]) == int.from_bytes(mv[-4:], "little")


_tls = threading.local()


def _zstd_decode(payload: memoryview, size: int) -> bytes:
    """One zstd frame of declared content size ``size`` -> its bytes. A per-thread
    zstandard decompression context: numcodecs' Zstd makes a new one per call (about 20 us,
    more than decoding a small chunk). Trailing data after the frame is an error."""
    d = getattr(_tls, "zstd", None)
    if d is None:
        d = _tls.zstd = zstandard.ZstdDecompressor()
    try:
        raw = d.decompress(payload, allow_extra_data=False)
    except zstandard.ZstdError as e:
        raise CorruptionError(f"does not decompress (zstd: {e})") from None
    if len(raw) != size:
        raise CorruptionError(f"decompressed to {len(raw)} bytes, header says {size}")
    return raw


def decode_chunk(data: bytes | memoryview, layout: ChunkLayout, out: np.ndarray | None = None) -> np.ndarray:
    """One inner chunk -> an array of shape inner[1:]; CorruptionError saying what is wrong.

    The crc32c is checked first; then the compressor's header must declare exactly the
    chunk's size (strings: at most the format's bound) before anything is decompressed.
    ``out`` (C-contiguous, right dtype and shape) receives the data without a copy.
    """
    if not crc_ok(data):
        raise CorruptionError("fails its crc32c checksum")
    payload = memoryview(data)[:-4]
    shape = layout.inner[1:]
    want = layout.raw_nbytes
    if layout.compressor == "zstd":
        size = zstd_content_size(payload)
    else:
        sizes = blosc_sizes(payload)
        size = sizes[0] if sizes is not None and sizes[1] == len(payload) else None
    if size is None:
        raise CorruptionError(f"{layout.compressor} header does not declare its content size")
    if (size > want) if layout.dtype == object else (size != want):
        raise CorruptionError(f"{layout.compressor} header declares {size} bytes, expected "
                              f"{'at most ' if layout.dtype == object else ''}{want}")
    try:
        if layout.dtype == object:
            raw = _zstd_decode(payload, size) if layout.compressor == "zstd" else _blosc.decompress(payload)
            if len(raw) != size:
                raise CorruptionError(f"decompressed to {len(raw)} bytes, header says {size}")
            return decode_vlen_utf8(bytes(raw), shape)
        if out is None:
            out = np.empty(shape, dtype=layout.dtype)
        elif out.shape != shape or out.dtype != layout.dtype or not out.flags.c_contiguous:
            raise CorruptionError(f"does not match the array's shape {shape}")
        if layout.compressor == "blosc":
            _blosc.decompress(payload, out)
        else:
            out.reshape(-1).view(np.uint8)[:] = np.frombuffer(_zstd_decode(payload, size), np.uint8)
        return out
    except CorruptionError:
        raise
    except (RuntimeError, ValueError, TypeError, MemoryError) as e:
        raise CorruptionError(f"does not decompress ({type(e).__name__}: {e})") from None


def decode_vlen_utf8(raw: bytes, shape: tuple[int, ...]) -> np.ndarray:
    """numcodecs vlen-utf8: uint32 count, then per item uint32 length + utf-8 bytes.

    The count must be exactly the chunk's item count and every length must fit in what is
    left (and in MAX_BOX_ID_BYTES), checked before anything is allocated for it.
    """
    want = int(np.prod(shape, dtype=np.int64))
    if len(raw) < 4:
        raise CorruptionError(f"vlen-utf8 chunk of {len(raw)} bytes has no item count")
    n = int.from_bytes(raw[:4], "little")
    if n != want:
        raise CorruptionError(f"vlen-utf8 chunk claims {n} strings, the array's chunk holds {want}")
    items = []
    pos = 4
    for i in range(n):
        if pos + 4 > len(raw):
            raise CorruptionError(f"vlen-utf8 chunk ends inside the length of string {i}")
        ln = int.from_bytes(raw[pos : pos + 4], "little")
        pos += 4
        if ln > MAX_BOX_ID_BYTES or pos + ln > len(raw):
            raise CorruptionError(f"vlen-utf8 string {i} claims {ln} bytes, {len(raw) - pos} left "
                                  f"(at most {MAX_BOX_ID_BYTES})")
        try:
            items.append(raw[pos : pos + ln].decode("utf-8"))
        except UnicodeDecodeError as e:
            raise CorruptionError(f"vlen-utf8 string {i} is not UTF-8 ({e})") from None
        pos += ln
    if pos != len(raw):
        raise CorruptionError(f"vlen-utf8 chunk has {len(raw) - pos} bytes after its last string")
    arr = np.empty(n, dtype=object)
    arr[:] = items
    return arr.reshape(shape)
