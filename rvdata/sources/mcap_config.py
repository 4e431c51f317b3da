"""McapSourceConfig: the topics, frames and point fields of an MCAP log family.

Lives in the [mcap] table of pipelines/configs/mcap-foxglove.toml / mcap-ros2.toml (next
to [build]); the defaults match foxglove's nuscenes2mcap (Foxglove) and rosbag2 (ROS 2).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from rvdata.config import load_toml
from rvdata.errors import ConfigError
from rvdata.sources.mcap_decode import PointFieldNames

__all__ = ["Flavour", "McapSourceConfig", "PointFieldNames", "mcap_inputs", "parse_pose",
           "static_pose_matrix", "stem_of"]

Flavour = Literal["foxglove", "ros2"]


@dataclass(frozen=True)
class McapSourceConfig:
    """Topics, frames and fields of a log family. Defaults: foxglove's nuscenes2mcap."""

    flavour: Flavour = "foxglove"
    lidar_topic: str = "/lidar_top"
    tf_topic: str = "/tf"
    tf_static_topic: str = ""  # "" = none (Foxglove); "/tf_static" for rosbag2
    annotation_topic: str = "/markers/annotations"  # "" = ignore annotations
    map_frame: str = "map"
    lidar_frame: str = "lidar_top"
    fields: PointFieldNames = field(default_factory=PointFieldNames)
    category_key: str = "category"  # SceneUpdate entity metadata key (Foxglove)
    category_map: dict[str, str] = field(default_factory=dict)  # log label -> category
    max_extrapolation_s: float = 0.05
    max_gap_s: float = 0.5
    split: str = "train"  # when the file's metadata names none
    # Sweep time: the message log time (nuscenes2mcap writes the sensor time there), or the
    # cloud's header stamp (rosbag2's log time is the receive time). Poses are looked up at it.
    time_source: Literal["log_time", "header_stamp"] = "log_time"
    # Long logs: > 0 cuts a log into scenes (parts) of this many seconds, "<scene>.000", ...
    slice_s: float = 0.0
    slice_margin_s: float = 4.5  # annotations kept around a slice (interp gap + future)
    # Poses besides /tf: a nav_msgs/msg/Odometry, geometry_msgs/msg/PoseStamped (or
    # PoseWithCovarianceStamped, foxglove.PoseInFrame) topic whose messages are tf edges
    # header.frame_id -> pose_frame ("" = Odometry's child_frame_id; for the other types the
    # lidar frame), chained with /tf and /tf_static like any transform.
    pose_topic: str = ""
    pose_frame: str = ""
    # A sensor standing still: map_SE3_lidar of every sweep, (x, y, z, qw, qx, qy, qz) or a
    # row-major 4x4 (16 numbers); () = none. It replaces /tf and the pose topic.
    static_pose: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.flavour not in ("foxglove", "ros2"):
            raise ConfigError(f"mcap.flavour: expected 'foxglove' or 'ros2', got {self.flavour!r}")
        for name in ("lidar_topic", "tf_topic", "map_frame", "lidar_frame"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ConfigError(f"mcap.{name}: expected a non-empty string")
        for col in ("x", "y", "z"):
            if not getattr(self.fields, col):
                raise ConfigError(f"mcap.fields.{col}: expected a field name")
        if not (self.max_extrapolation_s >= 0 and self.max_gap_s > 0):
            raise ConfigError("mcap: max_extrapolation_s must be >= 0 and max_gap_s > 0")
        if self.time_source not in ("log_time", "header_stamp"):
            raise ConfigError(f"mcap.time_source: expected 'log_time' or 'header_stamp', "
                              f"got {self.time_source!r}")
        if not (self.slice_s >= 0 and self.slice_margin_s >= 0):
            raise ConfigError("mcap: slice_s and slice_margin_s must be >= 0")
        object.__setattr__(self, "static_pose", tuple(float(v) for v in self.static_pose))
        if self.static_pose:
            static_pose_matrix(self.static_pose)  # raises ConfigError when it is no rigid pose
            if self.pose_topic:
                raise ConfigError("mcap: static_pose and pose_topic exclude each other")

    def static_SE3(self) -> NDArray[np.float64] | None:
        """map_SE3_lidar (4, 4) of a static sensor, None when the poses come from the log."""
        return static_pose_matrix(self.static_pose) if self.static_pose else None

    @property
    def source(self) -> str:
        return f"mcap-{self.flavour}"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["static_pose"] = list(self.static_pose)
        return d

    @staticmethod
    def defaults(flavour: Flavour) -> McapSourceConfig:
        if flavour == "ros2":
            return McapSourceConfig(flavour="ros2", tf_static_topic="/tf_static",
                                    time_source="header_stamp")
        return McapSourceConfig()

    @staticmethod
    def from_dict(d: dict[str, Any], *, source: str = "config") -> McapSourceConfig:
        d = dict(d)
        known = {f.name for f in fields(McapSourceConfig)}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"{source}: [mcap] unknown keys {sorted(unknown)}; known: {sorted(known)}")
        try:
            if "fields" in d:
                d["fields"] = PointFieldNames(**d["fields"])
            if "static_pose" in d:
                d["static_pose"] = tuple(d["static_pose"])
            if "category_map" in d:
                d["category_map"] = {str(k): str(v) for k, v in dict(d["category_map"]).items()}
            return McapSourceConfig(**d)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{source}: [mcap] {e}") from None
        except ConfigError as e:
            raise ConfigError(f"{source}: {e}") from None

    @staticmethod
    def from_toml(path: str | Path) -> McapSourceConfig:
        return McapSourceConfig.from_dict(load_toml(path).get("mcap", {}), source=str(path))


def stem_of(path: str) -> str:
    return Path(path).name.removesuffix(".mcap")


def mcap_inputs(inputs: Sequence[str | Path]) -> list[str]:
    """Files as given plus the ``*.mcap`` files of directories (sorted)."""
    out: list[str] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            found = sorted(str(q) for q in p.glob("*.mcap"))
            if not found:
                raise ConfigError(f"{p}: directory holds no .mcap files")
            out.extend(found)
        elif "://" in str(item) or p.is_file():
            out.append(str(item))
        else:
            raise ConfigError(f"{p}: no such MCAP file or directory")
    return out


IDENTITY_POSE = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)


def static_pose_matrix(values: Sequence[float]) -> NDArray[np.float64]:
    """(x, y, z, qw, qx, qy, qz) (the quaternion normalised) or 16 numbers of a row-major
    4x4 -> the 4x4 pose; ConfigError for another count, a zero quaternion or a 4x4 that is
    no rigid motion (rotation off orthonormal by > 1e-6, last row not 0 0 0 1)."""
    from rvdata.geometry import quat_to_matrix

    v = np.asarray(values, np.float64)
    if not np.isfinite(v).all():
        raise ConfigError(f"mcap.static_pose: non-finite value in {list(values)}")
    out = np.eye(4)
    if len(v) == 7:
        q = v[3:]
        if not np.linalg.norm(q) > 1e-9:
            raise ConfigError("mcap.static_pose: the quaternion (qw, qx, qy, qz) is zero")
        out[:3, :3] = quat_to_matrix(q / np.linalg.norm(q))
        out[:3, 3] = v[:3]
        return out
    if len(v) == 16:
        m = v.reshape(4, 4)
        r = m[:3, :3]
        if (not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0
                or not np.allclose(m[3], [0, 0, 0, 1])):
            raise ConfigError("mcap.static_pose: the 4x4 is not a rigid motion (rotation "
                              "orthonormal with det +1, last row 0 0 0 1)")
        return m.copy()
    raise ConfigError(f"mcap.static_pose: expected 7 numbers (x, y, z, qw, qx, qy, qz) or 16 "
                      f"(a row-major 4x4), got {len(v)}")


def parse_pose(text: str) -> tuple[float, ...]:
    """``--static-pose`` text: "identity", "x,y,z,qw,qx,qy,qz" or 16 comma-separated numbers
    of a row-major 4x4 -> the static_pose tuple (checked)."""
    t = text.strip()
    if t.lower() in ("", "identity"):
        return IDENTITY_POSE
    try:
        values = tuple(float(x) for x in t.replace(" ", ",").split(",") if x)
    except ValueError:
        raise ConfigError(f"--static-pose: expected 'identity', 7 or 16 comma-separated "
                          f"numbers, got {text!r}") from None
    static_pose_matrix(values)
    return values
