"""The sample contract of rvcache format v1: what ``cache[i]`` returns.

Every key with its dtype, dims and units. Writers, readers, the validator, the spec in
``schemas/`` and rvmodel all read this table; nothing else restates it.

Notation: K: sweeps (0 = oldest, K-1 = current), C = 6 feature channels, H x W: range
image, M: objects, T = 6 future steps (T + 1 boxes per object, t = 0, 0.5, ..., 3.0 s).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from rvdata.errors import SchemaError

FORMAT_NAME = "rvcache"
FORMAT_VERSION = "2.0.0"  # 2.0: native images by laser rows and neighbour columns (CHANGELOG)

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


@dataclass(frozen=True)
class KeySpec:
    name: str
    dtype: str  # numpy dtype name; "str" for object arrays of Python str
    dims: tuple[str, ...]
    units: str
    meaning: str

    def shape(self, *, K: int, H: int, W: int, M: int, T: int = NUM_FUTURE_STEPS) -> tuple[int, ...]:
        sizes = {
            "sweep": K, "pair": K - 1, "channel": len(FEATURE_CHANNELS), "offset": 3,
            "row": H, "col": W, "object": M, "step": T + 1, "box_field": 7,
            "aug_field": 4, "i4": 4, "j4": 4,
        }
        return tuple(sizes[d] for d in self.dims)


SAMPLE_KEYS: tuple[KeySpec, ...] = (
    KeySpec("features", "float32", ("sweep", "channel", "row", "col"), "see channels",
            "per-sweep range image in its own viewpoint; channels FEATURE_CHANNELS; empty cells 0"),
    KeySpec("valid", "bool", ("sweep", "row", "col"), "",
            "cell holds a point"),
    KeySpec("point_index", "int32", ("sweep", "row", "col"), "",
            "index of the winning point in the raw sweep file, -1 empty"),
    KeySpec("warp_index", "int32", ("pair", "row", "col"), "",
            "for cell i of sweep k+1: flat index row*W+col of the cell of sweep k whose point, "
            "moved into sweep k+1's frame, projects to i with the smallest range; -1 none"),
    KeySpec("warp_offset", "float32", ("pair", "offset", "row", "col"), "m",
            "R_z(-theta_i) (p_{k->k+1} - p_{k+1,i}); zero where either point is missing"),
    KeySpec("current_index", "int32", ("pair", "row", "col"), "",
            "as warp_index, from sweep k (k = 0..K-2) straight into current (sweep K-1)"),
    KeySpec("current_offset", "float32", ("pair", "offset", "row", "col"), "m",
            "as warp_offset, from sweep k into current"),
    KeySpec("cell_class", "uint8", ("row", "col"), "",
            "class of the object whose t=0 box contains the current sweep's cell point; 0 background"),
    KeySpec("cell_instance", "int32", ("row", "col"), "",
            "object index (into boxes) of that object; -1 background or empty"),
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
)

SAMPLE_KEY_NAMES = tuple(k.name for k in SAMPLE_KEYS)
KEY_BY_NAME = {k.name: k for k in SAMPLE_KEYS}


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
