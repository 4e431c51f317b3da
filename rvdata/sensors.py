"""LiDAR sensor specs: the range image is H beams (row 0 = highest) by W azimuth columns.

``native_rows`` says how a sweep's own (native) image picks rows: ``"laser"`` = the laser
that fired the point where the sweep records it (ring r -> row H-1-r), nearest elevation for
points without one; ``"elevation"`` = nearest elevation for every point (rvcache 1.x).
Moved points (warps, current maps, augmented sweeps) always use nearest elevation.
``native_collisions`` says what happens to a native point that loses its cell: ``"drop"``
(rvcache 1.x), or ``"neighbour"``: it moves to the nearer free neighbour column of its row
(rvdata.projection). A spec read from JSON without these keys is a 1.x spec.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from rvdata.errors import ConfigError

NativeRows = Literal["laser", "elevation"]
NativeCollisions = Literal["drop", "neighbour"]


@dataclass(frozen=True)
class SensorSpec:
    name: str
    elevations_deg: tuple[float, ...]  # sorted descending: row 0 is the highest beam
    width: int
    min_range_m: float = 1.0
    native_rows: NativeRows = "laser"
    native_collisions: NativeCollisions = "drop"

    def __post_init__(self) -> None:
        el = tuple(float(e) for e in self.elevations_deg)
        object.__setattr__(self, "elevations_deg", el)
        if len(el) < 1:
            raise ConfigError(f"sensor {self.name!r}: needs at least one beam")
        if any(a <= b for a, b in itertools.pairwise(el)):
            raise ConfigError(f"sensor {self.name!r}: beam elevations must be strictly descending")
        if self.width < 1:
            raise ConfigError(f"sensor {self.name!r}: width must be positive, got {self.width}")
        if not self.min_range_m >= 0:
            raise ConfigError(f"sensor {self.name!r}: min_range_m must be >= 0")
        if self.native_rows not in ("laser", "elevation"):
            raise ConfigError(f"sensor {self.name!r}: native_rows must be 'laser' or 'elevation', "
                              f"got {self.native_rows!r}")
        if self.native_collisions not in ("drop", "neighbour"):
            raise ConfigError(f"sensor {self.name!r}: native_collisions must be 'drop' or 'neighbour', "
                              f"got {self.native_collisions!r}")

    @property
    def height(self) -> int:
        return len(self.elevations_deg)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @property
    def elevations_rad(self) -> NDArray[np.float64]:
        return np.deg2rad(np.asarray(self.elevations_deg, dtype=np.float64))

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "elevations_deg": list(self.elevations_deg),
            "width": self.width,
            "min_range_m": self.min_range_m,
            "native_rows": self.native_rows,
            "native_collisions": self.native_collisions,
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> SensorSpec:
        try:
            return SensorSpec(
                name=str(d["name"]),
                elevations_deg=tuple(d["elevations_deg"]),
                width=int(d["width"]),
                min_range_m=float(d.get("min_range_m", 1.0)),
                native_rows=d.get("native_rows", "elevation"),  # absent: an rvcache 1.x spec
                native_collisions=d.get("native_collisions", "drop"),
            )
        except KeyError as e:
            raise ConfigError(f"sensor spec: missing key {e.args[0]!r}") from None


# nuScenes HDL-32E: 32 beams from +10.67 deg down to -30.67 deg in steps of 4/3 deg, laser
# rows, and 1088 azimuth columns (just above the ~1,085 firings per turn, divisible by 4 for
# the model's 3 scales) whose cell losers move to a free neighbour column: on sweeps with the
# real statistics this keeps >= 98 % of the points >= 1 m (bench/bench_native.py, SPEC.md).
HDL32E = SensorSpec(
    name="hdl32",
    elevations_deg=tuple(10.67 - i * (4.0 / 3.0) for i in range(32)),
    width=1088,
    native_rows="laser",
    native_collisions="neighbour",
)

# A 64-beam, 2048-column profile standing for the paper's high-resolution LiDAR.
LIDAR64 = SensorSpec(
    name="lidar64",
    elevations_deg=tuple(float(e) for e in np.linspace(15.0, -25.0, 64)),
    width=2048,
    native_rows="laser",
    native_collisions="neighbour",
)

PROFILES: dict[str, SensorSpec] = {"hdl32": HDL32E, "lidar64": LIDAR64}


def sensor_profile(name: str) -> SensorSpec:
    try:
        return PROFILES[name]
    except KeyError:
        raise ConfigError(
            f"unknown sensor profile {name!r}; known: {', '.join(sorted(PROFILES))}"
        ) from None
