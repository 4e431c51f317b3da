"""The one catalog of rvcache: every sample key and every stored array, defined here only.

``cache[i]`` returns the contract dict: the keys of ``SAMPLE_KEYS`` with their dtypes and
dims. ``CATALOG`` holds every array the format knows (the contract keys, the feature
channels stored on their own, and the arrays that exist only in storage) with its dtype,
dims, units, meaning, whether a cache stores it (always / optional / never) in the 2.x
per-sample layout and in the 3.x sweep + frame tables, its placement in 3.x (``sweep``:
one row per distinct sweep of a part; ``frame``: one row per sample) and its codec.
Derivation (rvdata/derive.py), codecs, reader, writer, validate, the spec in
``schemas/`` (tests/rvdata/test_cache_spec.py checks SPEC.md's tables against this module)
and rvmodel's collate read this table; nothing else restates it.

Notation: K: sweeps (0 = oldest, K-1 = current), C = 6 feature channels, H x W: range
image, M: objects, T = 6 future steps (T + 1 boxes per object, t = 0, 0.5, ..., 3.0 s).
Dims: sweep K, pair K-1 (pair k: sweep k -> k+1, or k -> current), channel 6, offset 3, row H, col W, object M, step T+1, box_field 7,
aug_field 4, i4 / j4 4.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from rvdata.errors import SchemaError

FORMAT_NAME = "rvcache"
FORMAT_VERSION = "3.1.0"  # 3.0: sweep table + frame table, each sweep stored once; 3.1: the sensor profile whole (CHANGELOG)

FEATURE_CHANNELS = (
    "range_m",
    "azimuth_rad",
    "intensity",
    "range_current_m",
    "azimuth_current_rad",
    "elevation_rad",
)
OFFSET_CHANNELS = ("radial_m", "tangential_m", "vertical_m")
BOX_FIELDS = ("x_m", "y_m", "z_m", "length_m", "width_m", "height_m", "yaw_rad")
AUGMENTATION_FIELDS = ("dx_m", "dy_m", "dz_m", "yaw_rad")
NUM_FUTURE_STEPS = 6
FUTURE_STEP_S = 0.5

Stored = Literal["always", "optional", "never"]
Placement = Literal["sweep", "frame", "none"]

# Codec of a stored array (rvdata/cache/codecs.py parses it): "zstd:<level>" or
# "blosc:<cname>:<level>:<shuffle>". Chosen by measurement (bench/bench_codecs.py,
# bench/bench_cache.py; SPEC.md "Storage choices"): blosc lz4 + byte shuffle for the big
# sweep channels and index maps (zstd-1's bytes or fewer, 2-3x its decode speed), plain zstd 1
# for the small frame arrays. azimuth_rad: lz4 too since rvcache 3.0 readers of issue 16
# (zstd 1 is 2.6x smaller on its near-linear rows, but decodes 5x slower: +0.003x bytes per
# sample buys 4 % of a random read).
ZSTD1 = "zstd:1"
LZ4 = "blosc:lz4:5:shuffle"


def dim_sizes(*, K: int, H: int, W: int, M: int, T: int = NUM_FUTURE_STEPS) -> dict[str, int]:
    return {
        "sweep": K, "pair": K - 1, "channel": len(FEATURE_CHANNELS),
        "offset": 3, "row": H, "col": W, "object": M, "step": T + 1, "box_field": 7,
        "aug_field": 4, "i4": 4, "j4": 4,
    }


@dataclass(frozen=True)
class KeySpec:
    """One array of the catalog.

    ``dims``: of one sample (a contract key's dims, or a stored array's after its leading
    ``sample`` axis in the 2.x layout). ``key``: returned by ``cache[i]``. ``channel``: its
    slot in ``features``. ``stored_v2`` / ``stored_v3``: stored always, optionally (a derived
    array a writer may store for read speed) or never. ``placement``: its 3.x table;
    ``table_dims``: its dims in that table after the leading row axis. ``values``: what an
    integer array indexes, so readers bound it (SPEC.md section 9): "cell_index" (flat
    ``row*W+col``, -1..H*W-1; remapped when columns are cropped), "object_index" (-1..M-1),
    "point_index" (a raw file's row, >= -1).
    """

    name: str
    dtype: str  # numpy dtype name; "str" for object arrays of Python str
    dims: tuple[str, ...]
    units: str
    meaning: str
    key: bool = True
    channel: int | None = None
    stored_v2: Stored = "always"
    stored_v3: Stored = "always"
    placement: Placement = "frame"
    table_dims: tuple[str, ...] | None = None  # None: the same as dims
    codec: str = ZSTD1
    values: str = ""

    @property
    def per_object(self) -> bool:
        return self.dims[:1] == ("object",)

    @property
    def dims_v3(self) -> tuple[str, ...]:
        return self.dims if self.table_dims is None else self.table_dims

    @property
    def numpy_dtype(self) -> np.dtype[Any]:
        return np.dtype(object) if self.dtype == "str" else np.dtype(self.dtype)

    def shape(self, *, K: int, H: int, W: int, M: int, T: int = NUM_FUTURE_STEPS) -> tuple[int, ...]:
        sizes = dim_sizes(K=K, H=H, W=W, M=M, T=T)
        return tuple(sizes[d] for d in self.dims)

    def table_shape(self, *, K: int, H: int, W: int, M: int) -> tuple[int, ...]:
        sizes = dim_sizes(K=K, H=H, W=W, M=M)
        return tuple(sizes[d] for d in self.dims_v3)


_SWEEP_IMG = ("sweep", "row", "col")
_IMG = ("row", "col")


def _channel(name: str, units: str, meaning: str, *, derived: bool = False) -> KeySpec:
    slot = FEATURE_CHANNELS.index(name)
    if derived:
        return KeySpec(name, "float32", _SWEEP_IMG, units, meaning + " (derived; stored for speed)",
                       key=False, channel=slot, stored_v2="optional", stored_v3="optional", codec=LZ4)
    return KeySpec(name, "float32", _SWEEP_IMG, units, meaning, key=False, channel=slot,
                   placement="sweep", table_dims=_IMG, codec=LZ4)


# In the order of the contract dict (keys) and of the content hash (HASH_ORDER, below).
CATALOG: tuple[KeySpec, ...] = (
    KeySpec("features", "float32", ("sweep", "channel", "row", "col"), "see channels",
            "per-sweep range image in its own viewpoint; channels FEATURE_CHANNELS; empty cells 0",
            stored_v2="optional", stored_v3="never", placement="none"),
    KeySpec("valid", "bool", _SWEEP_IMG, "", "cell holds a point (= point_index >= 0)",
            stored_v2="never", stored_v3="never", placement="none"),
    KeySpec("point_index", "int32", _SWEEP_IMG, "",
            "index of the winning point in the raw sweep file, -1 empty",
            placement="sweep", table_dims=_IMG, codec=LZ4, values="point_index"),
    KeySpec("warp_index", "int32", ("pair", "row", "col"), "",
            "for cell i of sweep k+1: flat index row*W+col of the cell of sweep k whose point, "
            "moved into sweep k+1's frame, projects to i with the smallest range; -1 none "
            "(3.x: stored in the row of sweep k+1, as the warp from sweep row prev_row)",
            placement="sweep", table_dims=_IMG, values="cell_index", codec=LZ4),
    KeySpec("warp_offset", "float32", ("pair", "offset", "row", "col"), "m",
            "R_z(-theta_i) (p_{k->k+1} - p_{k+1,i}); zero where either point is missing",
            stored_v2="optional", stored_v3="optional", codec=LZ4),
    KeySpec("current_index", "int32", ("pair", "row", "col"), "",
            "as warp_index, from sweep k (k = 0..K-2) straight into current (sweep K-1) "
            "(3.x stores map K-2 XOR warp_index[K-2]: the same move, so 0 as built)",
            values="cell_index", codec=LZ4),
    KeySpec("current_offset", "float32", ("pair", "offset", "row", "col"), "m",
            "as warp_offset, from sweep k into current", stored_v2="optional", stored_v3="optional",
            codec=LZ4),
    KeySpec("cell_class", "uint8", _IMG, "",
            "class of the object whose t=0 box contains the current sweep's cell point; 0 background"),
    KeySpec("cell_instance", "int32", _IMG, "",
            "object index (into boxes) of that object; -1 background or empty", values="object_index"),
    KeySpec("boxes", "float32", ("object", "step", "box_field"), "m, rad",
            "boxes at t0 + 0.5 j s (j = 0..T) in current: x, y, z, length, width, height, yaw"),
    KeySpec("box_valid", "bool", ("object", "step"), "",
            "box exists (annotated span covers the time)"),
    KeySpec("box_class", "uint8", ("object",), "", "class index, 1..C"),
    KeySpec("box_id", "str", ("object",), "",
            "track id: nuScenes instance token / MCAP entity id"),
    KeySpec("box_num_points", "int32", ("object",), "",
            "points of the current sweep inside the t=0 box"),
    KeySpec("current_SE3_sensor", "float64", ("sweep", "i4", "j4"), "m",
            "pose of sweep k's sensor in current (after augmentation)"),
    KeySpec("sweep_timestamps_us", "int64", ("sweep",), "us", "timestamp of each sweep"),
    KeySpec("augmentation", "float64", ("aug_field",), "m, rad",
            "A = (dx_m, dy_m, dz_m, yaw_rad); zeros for variant 0"),
    # feature channels stored on their own (features[:, channel])
    _channel("range_m", "m", "r of the cell's point in its sweep's own frame; 0 empty"),
    _channel("azimuth_rad", "rad", "theta = atan2(y, x) in [-pi, pi); 0 empty"),
    _channel("intensity", "", "intensity of the point as in the raw file; 0 empty"),
    _channel("elevation_rad", "rad", "phi = atan2(z, hypot(x, y)); 0 empty"),
    _channel("range_current_m", "m", "features channel 3", derived=True),
    _channel("azimuth_current_rad", "rad", "features channel 4", derived=True),
    # storage only
    KeySpec("num_objects", "int32", (), "", "objects of the sample (rows of the object arrays that are real)",
            key=False),
    KeySpec("sweep_rows", "int32", ("sweep",), "",
            "row of the sweep table holding sweep k of this sample", key=False, stored_v2="never"),
    KeySpec("prev_row", "int32", (), "",
            "sweep row whose warp into this sweep is this row's warp_index; -1: none (warp_index all -1)",
            key=False, stored_v2="never", placement="sweep"),
    KeySpec("timestamp_us", "int64", (), "us", "timestamp of the sweep (= sweep_timestamps_us[k] of "
            "every sample that uses it)", key=False, stored_v2="never", placement="sweep"),
)

BY_NAME: dict[str, KeySpec] = {a.name: a for a in CATALOG}
SAMPLE_KEYS: tuple[KeySpec, ...] = tuple(a for a in CATALOG if a.key)
SAMPLE_KEY_NAMES = tuple(k.name for k in SAMPLE_KEYS)
KEY_BY_NAME = {k.name: k for k in SAMPLE_KEYS}
CHANNEL_ARRAYS = tuple(sorted((a for a in CATALOG if a.channel is not None), key=lambda a: a.channel or 0))
# The per-sample stored quantities, in the order of the content hash (SPEC.md section 1).
HASH_ORDER = (
    "range_m", "azimuth_rad", "intensity", "elevation_rad", "point_index", "warp_index",
    "current_index", "cell_class", "cell_instance", "boxes", "box_valid", "box_class", "box_id",
    "box_num_points", "current_SE3_sensor", "sweep_timestamps_us", "augmentation", "num_objects",
)


def names(*, key: bool | None = None, stored_v2: tuple[str, ...] | None = None,
          stored_v3: tuple[str, ...] | None = None, placement: str | None = None) -> tuple[str, ...]:
    """Catalog names, in catalog order, filtered by the given properties."""
    return tuple(
        a.name for a in CATALOG
        if (key is None or a.key == key)
        and (stored_v2 is None or a.stored_v2 in stored_v2)
        and (stored_v3 is None or a.stored_v3 in stored_v3)
        and (placement is None or a.placement == placement)
    )


def value_bounds(name: str, *, H: int, W: int, M: int) -> tuple[int, int | None]:
    """[lo, hi) of an index array's values (hi None: unbounded above)."""
    values = BY_NAME[name].values
    return -1, {"cell_index": H * W, "object_index": M, "point_index": None}[values]


INDEX_ARRAYS = tuple(a.name for a in CATALOG if a.values)


def as_array(name: str, value: Any) -> np.ndarray:
    """``value`` as a new array of catalog array ``name``'s dtype (str: an object array of str)."""
    spec = BY_NAME[name]
    if spec.dtype == "str":
        out = np.empty(len(value), dtype=object)
        out[:] = [str(v) for v in value]
        return out
    return np.array(value, dtype=spec.numpy_dtype, copy=True)


def check_sample(sample: dict[str, Any], *, K: int, H: int, W: int, where: str = "sample") -> None:
    """Raise SchemaError unless ``sample`` has exactly the contract's keys, dtypes and shapes."""
    missing = set(SAMPLE_KEY_NAMES) - set(sample)
    extra = set(sample) - set(SAMPLE_KEY_NAMES)
    if missing or extra:
        raise SchemaError(f"{where}: missing keys {sorted(missing)}, unexpected keys {sorted(extra)}")
    M = len(sample["boxes"])
    for spec in SAMPLE_KEYS:
        a = sample[spec.name]
        if not isinstance(a, np.ndarray):
            raise SchemaError(f"{where}: {spec.name} is {type(a).__name__}, expected numpy array")
        want = spec.shape(K=K, H=H, W=W, M=M)
        if a.shape != want:
            raise SchemaError(f"{where}: {spec.name} has shape {a.shape}, expected {want}")
        if spec.dtype == "str":
            if a.dtype != object or not all(isinstance(x, str) for x in a):
                raise SchemaError(f"{where}: {spec.name} must be an object array of str")
        elif a.dtype != np.dtype(spec.dtype):
            raise SchemaError(f"{where}: {spec.name} has dtype {a.dtype}, expected {spec.dtype}")
