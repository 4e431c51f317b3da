"""Build configuration: frozen, validated, round-trips through dict/TOML/JSON.

The resolved config is stored in rvcache.json, so everything that changes a sample's
content lives here.
"""

from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, cast

from rvdata.errors import ConfigError
from rvdata.sensors import SENSOR_FILE_SUFFIXES, SensorSpec, resolve_sensor


def load_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a dict; ConfigError naming the file when it is missing or invalid."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: invalid TOML: {e}") from None


DEFAULT_VEHICLE_CATEGORIES = (
    "vehicle.car",
    "vehicle.truck",
    "vehicle.bus.bendy",
    "vehicle.bus.rigid",
    "vehicle.trailer",
    "vehicle.construction",
    "vehicle.emergency.ambulance",
    "vehicle.emergency.police",
)


@dataclass(frozen=True)
class ClassMap:
    """Class names (index 1..C; 0 is background) and the source categories of each."""

    names: tuple[str, ...] = ("vehicle",)
    categories: tuple[tuple[str, ...], ...] = (DEFAULT_VEHICLE_CATEGORIES,)

    def __post_init__(self) -> None:
        if len(self.names) != len(self.categories):
            raise ConfigError("class_map: names and categories must have the same length")
        if not 1 <= len(self.names) <= 254:
            raise ConfigError("class_map: needs 1..254 classes")
        seen: dict[str, str] = {}
        for name, cats in zip(self.names, self.categories, strict=True):
            for c in cats:
                if c in seen:
                    raise ConfigError(f"class_map: category {c!r} in both {seen[c]!r} and {name!r}")
                seen[c] = name

    def class_of(self, category: str) -> int:
        """1..C for a mapped category, 0 for anything else (not a labelled object)."""
        for i, cats in enumerate(self.categories):
            if category in cats:
                return i + 1
        return 0

    def to_dict(self) -> dict[str, Any]:
        return {n: list(c) for n, c in zip(self.names, self.categories, strict=True)}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> ClassMap:
        if not isinstance(d, dict) or not d:
            raise ConfigError("class_map: expected a table {class_name = [categories...]}")
        return ClassMap(tuple(d), tuple(tuple(v) for v in d.values()))


@dataclass(frozen=True)
class AugmentationConfig:
    max_dx_m: float = 1.0
    max_dy_m: float = 1.0
    max_dz_m: float = 0.2
    max_yaw_deg: float = 45.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, int | float) and v >= 0):
                raise ConfigError(f"augmentation.{f.name}: expected a number >= 0, got {v!r}")


@dataclass(frozen=True)
class BuildConfig:
    """``sensor``: a built-in profile name or a profile / vendor calibration file
    (rvdata.sensors.resolve_sensor), read once: ``sensor_spec`` is the spec it named then,
    and travels with the config (to workers, into rvcache.json) so no worker reads the file.
    ``native_min_kept_fraction``: a sweep whose native image keeps less of its points at or
    beyond min range fails its scene."""

    sensor: str = "hdl32"
    num_sweeps: int = 5  # K
    frame_rate_hz: float = 10.0
    sweep_tolerance_s: float = 0.025
    roi_half_size_m: float = 50.0
    future_steps: int = 6  # T
    future_step_s: float = 0.5
    max_interp_gap_s: float = 1.5
    max_nonfinite_fraction: float = 0.5
    seed: int = 0  # build seed: augmented variants are drawn from (seed, sample id, variant)
    augmentations: int = 0  # N: augmented variants per frame (1..N) besides variant 0
    class_map: ClassMap = field(default_factory=ClassMap)
    augmentation: AugmentationConfig = field(default_factory=AugmentationConfig)
    storage: dict[str, Any] = field(default_factory=dict)  # fsspec storage options
    native_min_kept_fraction: float = 0.95
    resolved_sensor: SensorSpec | None = field(default=None, repr=False)  # None: read `sensor`

    def __post_init__(self) -> None:
        if not isinstance(self.sensor, str) or not self.sensor:
            raise ConfigError(f"sensor: expected a profile name or file, got {self.sensor!r}")
        if self.resolved_sensor is None:
            object.__setattr__(self, "resolved_sensor", resolve_sensor(self.sensor))
        elif not isinstance(self.resolved_sensor, SensorSpec):
            raise ConfigError("resolved_sensor: expected a SensorSpec")
        f = self.native_min_kept_fraction
        if isinstance(f, bool) or not isinstance(f, int | float) or not 0 <= f <= 1:
            raise ConfigError(f"native_min_kept_fraction: expected a number in [0, 1], got {f!r}")
        if self.num_sweeps < 2:
            raise ConfigError(f"num_sweeps: expected >= 2, got {self.num_sweeps}")
        if self.frame_rate_hz <= 0 or self.sweep_tolerance_s <= 0 or self.roi_half_size_m <= 0:
            raise ConfigError("frame_rate_hz, sweep_tolerance_s and roi_half_size_m must be > 0")
        for name in ("seed", "augmentations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"{name}: expected an integer >= 0, got {v!r}")
        if self.future_steps != 6:
            raise ConfigError("future_steps: rvcache stores exactly 6 future steps")

    @property
    def sensor_spec(self) -> SensorSpec:
        return cast(SensorSpec, self.resolved_sensor)  # set in __post_init__

    def with_sensor(self, sensor: str) -> BuildConfig:
        """This config with another sensor (a name or file, read now)."""
        return replace(self, sensor=sensor, resolved_sensor=None)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("resolved_sensor")
        d["class_map"] = self.class_map.to_dict()
        d["sensor_spec"] = self.sensor_spec.to_dict()
        return d

    @staticmethod
    def from_dict(d: dict[str, Any], *, source: str = "config") -> BuildConfig:
        """A config from its dict (a TOML [build] table, or rvcache.json's config, whose
        ``sensor_spec`` is then the spec: the file ``sensor`` names is not read again)."""
        d = dict(d)
        stored = d.pop("sensor_spec", None)
        known = {f.name for f in fields(BuildConfig)} - {"resolved_sensor"}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"{source}: unknown keys {sorted(unknown)}; known: {sorted(known)}")
        try:
            if stored is not None:
                d["resolved_sensor"] = SensorSpec.from_dict(stored)
            if "class_map" in d:
                d["class_map"] = ClassMap.from_dict(d["class_map"])
            if "augmentation" in d:
                d["augmentation"] = AugmentationConfig(**d["augmentation"])
            return BuildConfig(**d)
        except TypeError as e:
            raise ConfigError(f"{source}: {e}") from None
        except ConfigError as e:
            raise ConfigError(f"{source}: {e}") from None

    @staticmethod
    def from_toml(path: str | Path) -> BuildConfig:
        data = load_toml(path)
        table = dict(data.get("build", data))
        sensor = table.get("sensor")
        if isinstance(sensor, str) and Path(sensor).suffix.lower() in SENSOR_FILE_SUFFIXES:
            beside = Path(path).parent / sensor  # a relative profile file: beside the config first
            if not Path(sensor).is_absolute() and beside.is_file():
                table["sensor"] = str(beside)
        return BuildConfig.from_dict(table, source=str(path))
