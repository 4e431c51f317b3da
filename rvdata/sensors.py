"""LiDAR sensor specs: the range image is H beams (row 0 = highest) by W azimuth columns.

A spec is data: a built-in profile (``rvdata/sensor_profiles/*.toml``, from the makers'
published beam tables), a profile file a user writes (TOML, schemas/SENSORS.md), or the
vendor's own calibration (an Ouster metadata JSON, a Velodyne calibration YAML;
rvdata.sensor_files). ``resolve_sensor(name_or_path)`` is the one entry point for all of them.

``ring_order`` says how the driver numbers the lasers (the ``ring`` a sweep records):
``"lowest_first"`` (nuScenes, the velodyne driver: ring 0 = the lowest laser, row H-1-ring),
``"highest_first"`` (ouster-ros: ring 0 = the top beam, row = ring) or ``"table"`` (row
``ring_rows[ring]``). ``SensorSpec.ring_to_row`` is the one place that maps rings to rows.

``native_rows`` says how a sweep's own (native) image picks rows: ``"laser"`` = the laser
that fired the point where the sweep records it, nearest elevation for points without one;
``"elevation"`` = nearest elevation for every point (rvcache 1.x). Moved points (warps,
current maps, augmented sweeps) always use nearest elevation. ``native_collisions`` says
what happens to a native point that loses its cell: ``"drop"`` (rvcache 1.x),
``"neighbour"``: it moves to the nearer free neighbour column of its row, or ``"ordered"``:
each row's points keep their azimuth order in distinct columns, each as near its own as that
order allows (rvdata.projection). A spec read from JSON
without these keys is a 1.x spec; without the 3.1 keys (ring order, azimuth offsets, beam
origin) it has the defaults below, which are what every earlier cache meant.
"""

from __future__ import annotations

import itertools
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rvdata.errors import ConfigError

NativeRows = Literal["laser", "elevation"]
NativeCollisions = Literal["drop", "neighbour", "ordered"]
RingOrder = Literal["lowest_first", "highest_first", "table"]

RING_ORDERS = ("lowest_first", "highest_first", "table")


def _floats(name: str, key: str, values: Any) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ConfigError(f"sensor {name!r}: {key} must be a list of numbers") from None
    if not all(np.isfinite(out)):
        raise ConfigError(f"sensor {name!r}: {key} must be finite")
    return out


@dataclass(frozen=True)
class SensorSpec:
    """A spinning LiDAR as the range image sees it.

    Per row (row 0 = the highest beam): ``elevations_deg`` (strictly descending),
    ``azimuth_offsets_deg`` (each beam's azimuth minus the firing's, () = all 0) and
    ``beam_origin_z_m`` (height of each beam's origin above the frame origin, () = all 0).
    ``beam_origin_m``: the beams' origin lies this far from the frame's z axis, toward the
    point (Ouster's lidar_origin_to_beam_origin). ``ring_order`` / ``ring_rows``: module
    docstring.
    """

    name: str
    elevations_deg: tuple[float, ...]  # sorted descending: row 0 is the highest beam
    width: int
    min_range_m: float = 1.0
    native_rows: NativeRows = "laser"
    native_collisions: NativeCollisions = "drop"
    ring_order: RingOrder = "lowest_first"
    ring_rows: tuple[int, ...] = ()  # ring_order "table": ring r -> row ring_rows[r]
    azimuth_offsets_deg: tuple[float, ...] = ()
    beam_origin_m: float = 0.0
    beam_origin_z_m: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        n = self.name
        el = _floats(n, "elevations_deg", self.elevations_deg)
        object.__setattr__(self, "elevations_deg", el)
        if len(el) < 1:
            raise ConfigError(f"sensor {n!r}: needs at least one beam")
        if any(a <= b for a, b in itertools.pairwise(el)):
            raise ConfigError(f"sensor {n!r}: beam elevations must be strictly descending")
        if any(abs(e) >= 90 for e in el):
            raise ConfigError(f"sensor {n!r}: beam elevations must lie in (-90, 90) deg")
        if isinstance(self.width, bool) or not isinstance(self.width, int | np.integer) or self.width < 1:
            raise ConfigError(f"sensor {n!r}: width must be a positive integer, got {self.width!r}")
        object.__setattr__(self, "width", int(self.width))
        if not (isinstance(self.min_range_m, int | float) and self.min_range_m >= 0):
            raise ConfigError(f"sensor {n!r}: min_range_m must be >= 0")
        if self.native_rows not in ("laser", "elevation"):
            raise ConfigError(f"sensor {n!r}: native_rows must be 'laser' or 'elevation', "
                              f"got {self.native_rows!r}")
        if self.native_collisions not in ("drop", "neighbour", "ordered"):
            raise ConfigError(f"sensor {n!r}: native_collisions must be 'drop', 'neighbour' or "
                              f"'ordered', got {self.native_collisions!r}")
        if self.ring_order not in RING_ORDERS:
            raise ConfigError(f"sensor {n!r}: ring_order must be one of {', '.join(RING_ORDERS)}, "
                              f"got {self.ring_order!r}")
        try:
            table = tuple(int(r) for r in self.ring_rows)
        except (TypeError, ValueError):
            raise ConfigError(f"sensor {n!r}: ring_rows must be a list of rows") from None
        object.__setattr__(self, "ring_rows", table)
        if self.ring_order == "table":
            if sorted(table) != list(range(len(el))):
                raise ConfigError(f"sensor {n!r}: ring_rows must list each row 0..{len(el) - 1} once "
                                  f"(ring r -> row ring_rows[r]), got {len(table)} entries")
        elif table:
            raise ConfigError(f"sensor {n!r}: ring_rows is for ring_order = 'table' only")
        for key in ("azimuth_offsets_deg", "beam_origin_z_m"):
            v = getattr(self, key)
            vals = (float(v),) * len(el) if isinstance(v, int | float) else _floats(n, key, v)
            if vals and len(vals) != len(el):
                raise ConfigError(f"sensor {n!r}: {key} needs one value per beam ({len(el)}), got {len(vals)}")
            object.__setattr__(self, key, vals if any(vals) else ())
        if not (isinstance(self.beam_origin_m, int | float) and np.isfinite(self.beam_origin_m)
                and 0 <= self.beam_origin_m < 1):
            raise ConfigError(f"sensor {n!r}: beam_origin_m must be in [0, 1) m, got {self.beam_origin_m!r}")
        object.__setattr__(self, "beam_origin_m", float(self.beam_origin_m))

    @property
    def height(self) -> int:
        return len(self.elevations_deg)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @property
    def elevations_rad(self) -> NDArray[np.float64]:
        return np.deg2rad(np.asarray(self.elevations_deg, dtype=np.float64))

    @property
    def vertical_fov_deg(self) -> tuple[float, float]:
        """(highest, lowest) beam elevation."""
        return (self.elevations_deg[0], self.elevations_deg[-1])

    def ring_to_row(self, rings: ArrayLike) -> NDArray[np.int64]:
        """(N,) rings as the driver numbers them (any numeric dtype; NaN = not recorded) ->
        (N,) rows, -1 where the ring is not recorded, not a whole number, or beyond H."""
        ring = np.asarray(rings, dtype=np.float64)
        h = self.height
        with np.errstate(invalid="ignore"):
            ok = (ring >= 0) & (ring <= h - 1) & (ring == np.floor(ring))  # False for NaN / inf
        idx = np.where(ok, ring, 0).astype(np.int64)
        if self.ring_order == "lowest_first":
            rows = (h - 1) - idx
        elif self.ring_order == "highest_first":
            rows = idx
        else:
            rows = np.asarray(self.ring_rows, np.int64)[idx]
        return np.where(ok, rows, -1).astype(np.int64)

    def row_to_ring(self) -> NDArray[np.int64]:
        """(H,) the ring of each row (the inverse of ring_to_row)."""
        rings = np.arange(self.height)
        out = np.empty(self.height, np.int64)
        out[self.ring_to_row(rings)] = rings
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "elevations_deg": list(self.elevations_deg),
            "width": self.width,
            "min_range_m": self.min_range_m,
            "native_rows": self.native_rows,
            "native_collisions": self.native_collisions,
            "ring_order": self.ring_order,
            "ring_rows": list(self.ring_rows),
            "azimuth_offsets_deg": list(self.azimuth_offsets_deg),
            "beam_origin_m": self.beam_origin_m,
            "beam_origin_z_m": list(self.beam_origin_z_m),
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> SensorSpec:
        """A spec from its dict (rvcache.json, a TOML profile). Keys an older cache lacks take
        the values that cache meant: native rows by elevation, dropped losers (1.x), ring 0 =
        lowest, no azimuth offsets, no beam-origin offset (before 3.1)."""
        if not isinstance(d, dict):
            raise ConfigError(f"sensor spec: expected a table, got {type(d).__name__}")
        try:
            return SensorSpec(
                name=str(d["name"]),
                elevations_deg=tuple(d["elevations_deg"]),
                width=d["width"],
                min_range_m=float(d.get("min_range_m", 1.0)),
                native_rows=d.get("native_rows", "elevation"),  # absent: an rvcache 1.x spec
                native_collisions=d.get("native_collisions", "drop"),
                ring_order=d.get("ring_order", "lowest_first"),
                ring_rows=tuple(d.get("ring_rows", ())),
                azimuth_offsets_deg=d.get("azimuth_offsets_deg", ()),
                beam_origin_m=d.get("beam_origin_m", 0.0),
                beam_origin_z_m=d.get("beam_origin_z_m", ()),
            )
        except KeyError as e:
            raise ConfigError(f"sensor spec: missing key {e.args[0]!r}") from None
        except TypeError as e:
            raise ConfigError(f"sensor spec: {e}") from None


def load_toml_profile(text: str, source: str) -> dict[str, Any]:
    """The [sensor] table (or top level) of a TOML profile text."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: invalid TOML: {e}") from None
    table = data.get("sensor", data)
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [sensor] must be a table")
    return table


# -- built-in profiles: data files shipped in the package ------------------------------
def _builtin_files() -> dict[str, Any]:
    root = resources.files("rvdata") / "sensor_profiles"
    return {p.name[: -len(".toml")]: p for p in root.iterdir() if p.name.endswith(".toml")}


def _load_builtins() -> dict[str, SensorSpec]:
    from rvdata.sensor_files import profile_from_toml_text

    out: dict[str, SensorSpec] = {}
    for stem, path in sorted(_builtin_files().items()):
        spec = profile_from_toml_text(path.read_text(), source=f"built-in profile {stem}")
        if spec.name != stem:
            raise ConfigError(f"built-in profile {stem}.toml names itself {spec.name!r}")
        out[stem] = spec
    return out


PROFILES: dict[str, SensorSpec] = _load_builtins()
HDL32E = PROFILES["hdl32"]  # nuScenes LIDAR_TOP
LIDAR64 = PROFILES["lidar64"]  # a 64-beam, 2048-column profile standing for the paper's LiDAR


def sensor_profile(name: str) -> SensorSpec:
    """A built-in profile by name; ConfigError naming the known ones."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ConfigError(
            f"unknown sensor profile {name!r}; known: {', '.join(sorted(PROFILES))} "
            "(or a profile file: .toml, Ouster metadata .json, Velodyne calibration .yaml)"
        ) from None


SENSOR_FILE_SUFFIXES = (".toml", ".json", ".yaml", ".yml")


def resolve_sensor(name_or_path: str | Path) -> SensorSpec:
    """THE way to get a sensor spec: a built-in name (``rvdata sensors`` lists them), a TOML
    profile (schemas/SENSORS.md), an Ouster metadata .json or a Velodyne calibration
    .yaml/.yml. Anything else: one ConfigError line naming the file and the problem."""
    text = str(name_or_path)
    if text in PROFILES:
        return sensor_profile(text)
    suffix = Path(text).suffix.lower()
    if suffix not in SENSOR_FILE_SUFFIXES:
        return sensor_profile(text)  # names the known profiles
    from rvdata import sensor_files

    path = Path(text)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{path}: sensor file not found") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read sensor file: {e.strerror}") from None
    if suffix == ".toml":
        return sensor_files.profile_from_toml_text(_text(path, raw), source=str(path))
    if suffix == ".json":
        return sensor_files.profile_from_ouster_json(_text(path, raw), source=str(path),
                                                     default_name=path.stem)
    return sensor_files.profile_from_velodyne_yaml(_text(path, raw), source=str(path),
                                                   default_name=path.stem)


def _text(path: Path, raw: bytes) -> str:
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: sensor file is not UTF-8 text") from None


def describe_profiles(names_or_paths: list[str] | None = None) -> list[dict[str, Any]]:
    """One row per profile (the built-ins when none are named): name, H, W, vertical field
    of view, ring order, columns rule, source."""
    specs = ([(n, PROFILES[n], "built-in") for n in sorted(PROFILES)] if not names_or_paths
             else [(n, resolve_sensor(n), "built-in" if n in PROFILES else "file") for n in names_or_paths])
    rows = []
    for given, spec, kind in specs:
        top, bottom = spec.vertical_fov_deg
        rows.append({"name": spec.name, "given": given, "source": kind, "H": spec.height, "W": spec.width,
                     "fov_up_deg": top, "fov_down_deg": bottom, "ring_order": spec.ring_order,
                     "native_collisions": spec.native_collisions, "min_range_m": spec.min_range_m})
    return rows


def profiles_text(rows: list[dict[str, Any]]) -> str:
    """describe_profiles' rows as an aligned table."""
    head = f"{'profile':<22} {'H x W':>10}  {'vertical field of view':<26} {'ring 0':<8} columns"
    lines = [head]
    for r in rows:
        fov = f"{r['fov_up_deg']:+.2f} to {r['fov_down_deg']:+.2f} deg ({r['fov_up_deg'] - r['fov_down_deg']:.1f})"
        ring0 = {"lowest_first": "lowest", "highest_first": "top"}.get(r["ring_order"], "table")
        name = r["name"] if r["source"] == "built-in" else f"{r['name']} [{r['given']}]"
        lines.append(f"{name:<22} {str(r['H']) + ' x ' + str(r['W']):>10}  {fov:<26} {ring0:<8} {r['native_collisions']}")
    return "\n".join(lines)
