"""Sensor profiles from files: our TOML profile and the vendors' own calibration files.

* TOML profile (schemas/SENSORS.md): a ``[sensor]`` table with either ``elevations_deg``
  (row order, descending) and ``ring_order``, or ``[[sensor.lasers]]`` (one table per laser,
  with its ``elevation_deg`` and optionally ``ring``, ``azimuth_offset_deg``,
  ``origin_z_m``), or ``calibration = "FILE"`` (a vendor file, relative to the profile)
  whose values the profile's other keys override.
* Ouster metadata JSON (as ouster-sdk and ouster-ros save it): ``beam_altitude_angles``,
  ``beam_azimuth_angles`` (deg, index = ouster-ros ``ring``, 0 = the top beam),
  ``lidar_origin_to_beam_origin_mm``, ``columns_per_frame`` and ``lidar_to_sensor_transform``
  (mm), at the top level (older firmware) or nested under ``beam_intrinsics``,
  ``lidar_data_format`` / ``data_format``, ``lidar_intrinsics`` and ``config_params``.
  The z of lidar_to_sensor_transform is the beams' origin height in ``os_sensor``.
* Velodyne calibration YAML (as the velodyne and nebula ROS drivers ship it): ``lasers``
  (``laser_id``, ``vert_correction`` and ``rot_correction`` in rad, ``vert_offset_correction``
  in m) and ``num_lasers`` (lasers with laser_id >= num_lasers are ignored, as the driver
  does). The driver numbers rings by vertical angle, ring 0 = the lowest laser. The file
  does not give the columns: the reader assumes 600 rpm and takes W just above the firings
  per turn (``VELODYNE_WIDTHS``); a TOML profile with ``calibration`` sets another.

Every reader gives one ConfigError line naming the file and the problem.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from rvdata.errors import ConfigError
from rvdata.sensors import SensorSpec, load_toml_profile

# Columns of a Velodyne calibration at 600 rpm: just above the firings per turn (firing
# cycle 55.296 us for the VLP-16 / VLP-32C, 46.08 us for the HDL-32E, ~48 us for the HDL-64E),
# divisible by 8 for the model's scales.
VELODYNE_WIDTHS = {"vlp": 1824, "hdl32": 2176, "hdl64": 2088}

_PROFILE_KEYS = {"name", "width", "min_range_m", "native_rows", "native_collisions", "ring_order",
                 "ring_rows", "elevations_deg", "azimuth_offsets_deg", "beam_origin_m",
                 "beam_origin_z_m", "lasers", "calibration"}
_LASER_KEYS = {"elevation_deg", "ring", "azimuth_offset_deg", "origin_z_m"}
FILE_DEFAULTS = {"native_rows": "laser", "native_collisions": "ordered", "min_range_m": 1.0}


def spec_from_lasers(
    name: str,
    elevations_by_ring_deg: list[float],
    *,
    width: int,
    azimuths_by_ring_deg: list[float] | None = None,
    origin_z_by_ring_m: list[float] | None = None,
    **kwargs: Any,
) -> SensorSpec:
    """A spec from per-ring laser values (ring r = index r): rows sorted by elevation,
    descending; the ring order is ``lowest_first`` / ``highest_first`` when the rings follow
    the elevations that way, else an explicit table (two lasers at one elevation are refused)."""
    el = np.asarray(elevations_by_ring_deg, np.float64)
    if el.ndim != 1 or len(el) == 0 or not np.all(np.isfinite(el)):
        raise ConfigError(f"sensor {name!r}: needs finite per-laser elevations")
    order = np.argsort(-el, kind="stable")  # row -> ring
    if len(np.unique(el)) != len(el):
        dup = float(el[np.flatnonzero(np.diff(el[order]) == 0)[0] if len(el) > 1 else 0])
        raise ConfigError(f"sensor {name!r}: two lasers share the elevation {dup:g} deg")
    rows = np.empty(len(el), np.int64)
    rows[order] = np.arange(len(el))  # ring -> row
    h = len(el)
    table: tuple[int, ...] = ()
    if np.array_equal(rows, h - 1 - np.arange(h)):
        ring_order = "lowest_first"
    elif np.array_equal(rows, np.arange(h)):
        ring_order = "highest_first"
    else:
        ring_order, table = "table", tuple(int(r) for r in rows)

    def by_row(values: list[float] | None) -> tuple[float, ...]:
        if values is None:
            return ()
        v = np.asarray(values, np.float64)
        if v.shape != el.shape:
            raise ConfigError(f"sensor {name!r}: expected {h} per-laser values, got {v.shape[0]}")
        return tuple(float(x) for x in v[order])

    return SensorSpec(
        name=name,
        elevations_deg=tuple(float(e) for e in el[order]),
        width=width,
        ring_order=ring_order,  # type: ignore[arg-type]
        ring_rows=table,
        azimuth_offsets_deg=by_row(azimuths_by_ring_deg),
        beam_origin_z_m=by_row(origin_z_by_ring_m),
        **kwargs,
    )


# -- TOML profile ----------------------------------------------------------------------
def profile_from_toml_text(text: str, *, source: str, base_dir: Path | None = None) -> SensorSpec:
    """A TOML profile (schemas/SENSORS.md) -> its spec."""
    table = dict(load_toml_profile(text, source))
    unknown = set(table) - _PROFILE_KEYS
    if unknown:
        raise ConfigError(f"{source}: unknown sensor keys {sorted(unknown)}; known: {sorted(_PROFILE_KEYS)}")
    try:
        if "calibration" in table:
            return _from_calibration(table, source, base_dir)
        if "lasers" in table:
            return _from_laser_tables(table, source)
        if "elevations_deg" not in table:
            raise ConfigError("give elevations_deg, [[sensor.lasers]] or calibration")
        table.setdefault("name", Path(source).stem)
        if "width" not in table:
            raise ConfigError("missing key 'width' (azimuth columns)")
        return SensorSpec.from_dict({**FILE_DEFAULTS, **table})
    except ConfigError as e:
        raise ConfigError(_prefixed(source, e)) from None


def _prefixed(source: str, e: ConfigError) -> str:
    msg = str(e)
    return msg if msg.startswith(source) else f"{source}: {msg}"


def _from_laser_tables(table: dict[str, Any], source: str) -> SensorSpec:
    lasers = table.pop("lasers")
    if not isinstance(lasers, list) or not lasers or not all(isinstance(x, dict) for x in lasers):
        raise ConfigError("[[sensor.lasers]] must be a list of tables")
    for i, laser in enumerate(lasers):
        bad = set(laser) - _LASER_KEYS
        if bad:
            raise ConfigError(f"laser {i}: unknown keys {sorted(bad)}; known: {sorted(_LASER_KEYS)}")
        if "elevation_deg" not in laser:
            raise ConfigError(f"laser {i}: missing elevation_deg")
    for key in ("elevations_deg", "ring_rows", "azimuth_offsets_deg", "beam_origin_z_m"):
        if key in table:
            raise ConfigError(f"{key} comes from [[sensor.lasers]]: give one or the other")
    order = table.pop("ring_order", None)
    if any("ring" in laser for laser in lasers):
        if order is not None or not all("ring" in laser for laser in lasers):
            raise ConfigError("give every laser a ring, or none (and a ring_order)")
        rings = [laser["ring"] for laser in lasers]
        if sorted(rings) != list(range(len(lasers))):
            raise ConfigError(f"the lasers' rings must be 0..{len(lasers) - 1}, each once")
        lasers = [lasers[rings.index(r)] for r in range(len(lasers))]
    else:  # rings by elevation, as the velodyne driver numbers them (or from the top)
        if order not in (None, "lowest_first", "highest_first"):
            raise ConfigError("ring_order with [[sensor.lasers]] is lowest_first or highest_first")
        el = [float(laser["elevation_deg"]) for laser in lasers]
        rank = sorted(range(len(el)), key=lambda i: el[i], reverse=order == "highest_first")
        lasers = [lasers[i] for i in rank]
    has_az = any("azimuth_offset_deg" in laser for laser in lasers)
    has_z = any("origin_z_m" in laser for laser in lasers)
    if "width" not in table:
        raise ConfigError("missing key 'width' (azimuth columns)")
    return spec_from_lasers(
        str(table.pop("name", Path(source).stem)),
        [float(laser["elevation_deg"]) for laser in lasers],
        width=table.pop("width"),
        azimuths_by_ring_deg=[float(laser.get("azimuth_offset_deg", 0.0)) for laser in lasers] if has_az else None,
        origin_z_by_ring_m=[float(laser.get("origin_z_m", 0.0)) for laser in lasers] if has_z else None,
        **{**FILE_DEFAULTS, **table},
    )


def _from_calibration(table: dict[str, Any], source: str, base_dir: Path | None) -> SensorSpec:
    cal = Path(str(table.pop("calibration")))
    if not cal.is_absolute():
        cal = (base_dir if base_dir is not None else Path(source).parent) / cal
    if cal.suffix.lower() == ".toml":
        raise ConfigError(f"calibration {cal}: expected a vendor file (.json, .yaml), not a profile")
    from rvdata.sensors import resolve_sensor

    spec = resolve_sensor(str(cal))
    for key in ("elevations_deg", "lasers", "ring_rows", "azimuth_offsets_deg", "beam_origin_z_m"):
        if key in table:
            raise ConfigError(f"{key} comes from the calibration {cal.name}: give one or the other")
    d = spec.to_dict()
    d.update(table)
    if "ring_order" in table and table["ring_order"] != spec.ring_order:
        d["ring_rows"] = []
    return SensorSpec.from_dict(d)


# -- Ouster metadata JSON --------------------------------------------------------------
def _find(doc: dict[str, Any], key: str, sections: tuple[str, ...]) -> Any:
    if key in doc:
        return doc[key]
    for s in sections:
        sub = doc.get(s)
        if isinstance(sub, dict) and key in sub:
            return sub[key]
    return None


def profile_from_ouster_json(text: str, *, source: str, default_name: str) -> SensorSpec:
    """An Ouster metadata JSON -> its spec (ring = the beam index, 0 = the top beam)."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(f"{source}: invalid JSON: {e}") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"{source}: expected an Ouster metadata object")
    try:
        alt = _find(doc, "beam_altitude_angles", ("beam_intrinsics",))
        if not isinstance(alt, list) or not alt:
            raise ConfigError("no beam_altitude_angles (not an Ouster metadata file?)")
        az = _find(doc, "beam_azimuth_angles", ("beam_intrinsics",))
        if az is not None and (not isinstance(az, list) or len(az) != len(alt)):
            raise ConfigError(f"beam_azimuth_angles has {len(az) if isinstance(az, list) else az!r} "
                              f"entries, beam_altitude_angles {len(alt)}")
        ppc = _find(doc, "pixels_per_column", ("lidar_data_format", "data_format"))
        if ppc is not None and int(ppc) != len(alt):
            raise ConfigError(f"pixels_per_column is {ppc} but beam_altitude_angles has {len(alt)} beams")
        cols = _find(doc, "columns_per_frame", ("lidar_data_format", "data_format"))
        if cols is None:
            mode = _find(doc, "lidar_mode", ("config_params",))
            try:
                cols = int(str(mode).split("x")[0])
            except ValueError:
                raise ConfigError("no columns_per_frame and no lidar_mode like '1024x10'") from None
        origin_mm = _find(doc, "lidar_origin_to_beam_origin_mm", ("beam_intrinsics",)) or 0.0
        l2s = _find(doc, "lidar_to_sensor_transform", ("lidar_intrinsics",))
        z_m = 0.0
        if l2s is not None:
            if not isinstance(l2s, list) or len(l2s) != 16:
                raise ConfigError("lidar_to_sensor_transform must hold 16 numbers (row-major 4 x 4, mm)")
            z_m = float(l2s[11]) / 1000.0
        name = default_name
        prod = _find(doc, "prod_line", ("sensor_info",))
        if isinstance(prod, str) and prod:
            name = f"{default_name} ({prod})"
        return spec_from_lasers(
            name, [float(a) for a in alt], width=int(cols),
            azimuths_by_ring_deg=[-float(a) for a in az] if az is not None else None,  # theta_enc - az
            origin_z_by_ring_m=[z_m] * len(alt) if z_m else None,
            beam_origin_m=float(origin_mm) / 1000.0, **FILE_DEFAULTS,
        )
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{source}: bad Ouster metadata: {e}") from None
    except ConfigError as e:
        raise ConfigError(_prefixed(source, e)) from None


# -- Velodyne calibration YAML ---------------------------------------------------------
def profile_from_velodyne_yaml(text: str, *, source: str, default_name: str) -> SensorSpec:
    """A Velodyne calibration YAML -> its spec (rings by vertical angle, 0 = the lowest)."""
    try:
        import yaml
    except ImportError:
        raise ConfigError(f"{source}: reading a Velodyne calibration needs PyYAML (pip install pyyaml)") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{source}: invalid YAML: {str(e).splitlines()[0]}") from None
    try:
        if not isinstance(doc, dict) or not isinstance(doc.get("lasers"), list):
            raise ConfigError("no 'lasers' list (not a Velodyne calibration file?)")
        lasers = doc["lasers"]
        n = int(doc.get("num_lasers", len(lasers)))
        by_id: dict[int, dict[str, Any]] = {}
        for i, laser in enumerate(lasers):
            if not isinstance(laser, dict) or "laser_id" not in laser or "vert_correction" not in laser:
                raise ConfigError(f"lasers[{i}] needs laser_id and vert_correction")
            lid = int(laser["laser_id"])
            if lid >= n:
                continue  # the driver reads num_lasers lasers only
            if lid < 0 or lid in by_id:
                raise ConfigError(f"lasers[{i}]: laser_id {lid} is negative or repeated")
            by_id[lid] = laser
        if sorted(by_id) != list(range(n)):
            missing = sorted(set(range(n)) - set(by_id))
            raise ConfigError(f"num_lasers is {n} but laser_id {missing[0]} is missing")
        ids = list(range(n))
        # degrees to 1e-9 (radians -> degrees leaves 14.999999999999998 for 15)
        vert = [round(math.degrees(float(by_id[i]["vert_correction"])), 9) for i in ids]
        rot = [round(math.degrees(float(by_id[i].get("rot_correction", 0.0))), 9) for i in ids]
        vo = [float(by_id[i].get("vert_offset_correction", 0.0)) * math.cos(math.radians(v))
              for i, v in zip(ids, vert, strict=True)]
        ring_of = sorted(ids, key=lambda i: (vert[i], i))  # ring r -> laser id (driver rule)
        if n == 64:
            width = VELODYNE_WIDTHS["hdl64"]
        elif n == 32 and min(vert) < -28.0:
            width = VELODYNE_WIDTHS["hdl32"]
        else:
            width = VELODYNE_WIDTHS["vlp"]
        return spec_from_lasers(
            default_name, [vert[i] for i in ring_of], width=width,
            azimuths_by_ring_deg=[rot[i] for i in ring_of] if any(rot) else None,
            origin_z_by_ring_m=[vo[i] for i in ring_of] if any(vo) else None,
            **FILE_DEFAULTS,
        )
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{source}: bad Velodyne calibration: {e}") from None
    except ConfigError as e:
        raise ConfigError(_prefixed(source, e)) from None
