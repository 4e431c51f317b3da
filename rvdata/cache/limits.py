"""Bounds on every size a cache declares, checked before anything is allocated.

A cache is untrusted input: its JSON and Parquet metadata, shard indexes and frame headers
all claim sizes (rows, samples per shard, objects, image shape, decompressed bytes). Each
claim is checked here against the spec's limits (schemas/SPEC.md "Limits") and against the
part's own metadata before the reader or ``validate`` allocates or reads what it claims.

Notation: K: sweeps, H x W: range image, S: samples per shard, M: object rows of a part.
"""

from __future__ import annotations

import re
from typing import Any

# --- limits of the format (SPEC.md "Limits"); a cache beyond them is refused
MAX_SWEEPS = 32  # K
MAX_ROWS = 1024  # H
MAX_COLS = 65536  # W
MAX_CELLS = 2**24  # K * H * W: a sample's features are at most 6 * 4 * 2**24 bytes = 384 MiB
MAX_OBJECTS = 4096  # object rows of a part (its fullest sample's M, padded)
MAX_BOX_ID_BYTES = 1024  # UTF-8 bytes of one box_id
MAX_SAMPLES_PER_SHARD = 4096
MAX_PART_SAMPLES = 2**31 - 1  # manifest row is int32
MAX_MANIFEST_ROWS = 2**27
MAX_MANIFEST_BYTES = 2**32  # uncompressed Arrow bytes the Parquet footer declares
MAX_JSON_BYTES = 2**28  # rvcache.json, zarr.json and commit markers

ATTEMPT_RE = re.compile(r"^[0-9a-f]{12}$")
_PART_RE = r"[A-Za-z0-9_\-][A-Za-z0-9_.\-]{0,199}"
GROUP_RE = re.compile(rf"^parts/(?P<part>{_PART_RE})\.(?P<attempt>[0-9a-f]{{12}})\.zarr$")


def check_shape(shape: Any, where: str) -> tuple[int, int, int]:
    """(K, H, W) of an rvcache.json ``shape``; a message naming the bad key otherwise.

    Raises SchemaError (imported lazily to keep this module dependency-free for tests).
    """
    from rvdata.errors import SchemaError

    if not isinstance(shape, dict):
        raise SchemaError(f"{where}: 'shape' is missing or not an object (got {type(shape).__name__})")
    out = []
    for key, lo, hi in (("K", 2, MAX_SWEEPS), ("H", 1, MAX_ROWS), ("W", 1, MAX_COLS), ("T", 6, 6)):
        v = shape.get(key)
        if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
            raise SchemaError(f"{where}: shape.{key} = {v!r}, expected an integer in [{lo}, {hi}]")
        out.append(v)
    K, H, W, _ = out
    if K * H * W > MAX_CELLS:
        raise SchemaError(f"{where}: shape K*H*W = {K}*{H}*{W} = {K * H * W} cells, more than the "
                          f"format's limit of {MAX_CELLS}")
    return K, H, W


def zstd_bound(n: int) -> int:
    """ZSTD_COMPRESSBOUND(n): the largest a zstd frame of n content bytes can be."""
    return n + (n >> 8) + ((128 * 1024 - n) >> 11 if n < 128 * 1024 else 0)


def zstd_content_size(payload: bytes | memoryview) -> int | None:
    """Frame_Content_Size of a zstd frame header (RFC 8878 3.1.1.1); None if absent/unreadable."""
    mv = memoryview(payload)
    if len(mv) < 6 or bytes(mv[:4]) != b"\x28\xb5\x2f\xfd":
        return None
    fhd = mv[4]
    fcs_flag, single_segment, dict_flag = fhd >> 6, (fhd >> 5) & 1, fhd & 3
    if fhd & 0x08:  # reserved bit
        return None
    pos = 5 + (0 if single_segment else 1) + (0, 1, 2, 4)[dict_flag]
    size = (1 if single_segment else 0, 2, 4, 8)[fcs_flag]
    if size == 0 or len(mv) < pos + size:
        return None
    value = int.from_bytes(mv[pos : pos + size], "little")
    return value + 256 if size == 2 else value


def blosc_sizes(payload: bytes | memoryview) -> tuple[int, int] | None:
    """(uncompressed nbytes, compressed cbytes) of a blosc1 header; None if too short."""
    mv = memoryview(payload)
    if len(mv) < 16:
        return None
    return int.from_bytes(mv[4:8], "little"), int.from_bytes(mv[12:16], "little")
