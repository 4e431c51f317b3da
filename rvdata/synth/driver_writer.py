"""Synthetic scenes as a vendor's ROS 2 driver publishes them (written with mcap-ros2).

The simulated sweep (rvdata.synth.lidar.Scan: firing by firing, the beams of a firing
highest first) is laid out the way each driver's ``sensor_msgs/msg/PointCloud2`` is:

* ouster-ros (``driver = "ouster"``): organized, height = beams, width = columns, row-major;
  ``ring`` = the row, 0 = the top beam; each beam's column is shifted by its azimuth offset
  (``SensorSpec.azimuth_offsets_deg`` in whole columns): the cloud is *staggered*, a column
  holds one measurement (encoder angle), its beams point ``azimuth_offsets_deg`` away.
  Columns run clockwise, as the encoder counts. No-returns stay in the raster as zeros.
  Fields as ouster_ros::Point (48-byte point): x, y, z, intensity (float32), t (uint32 ns
  since the first column), reflectivity, ring, ambient (uint16), range (uint32 mm).
  Frame ``os_sensor`` on ``/ouster/points``.
* velodyne (``driver = "velodyne"``): unorganized (height 1), only returns; ``ring`` 0 = the
  lowest laser (the driver sorts lasers by vertical angle). Fields as velodyne_pointcloud's
  PointXYZIRT (22-byte point): x, y, z, intensity (float32), ring (uint16), time (float32 s
  since the first firing). Frame ``velodyne`` on ``/velodyne_points``.

An Ouster sensor given by its metadata JSON also gets that JSON once on ``/ouster/metadata``
(``std_msgs/msg/String``), as ouster-ros publishes it.

Poses (``poses``): "tf" (map -> base_link on /tf, base_link -> sensor on /tf_static),
"odometry" (nav_msgs/msg/Odometry map -> base_link on /odom, the static edge on
/tf_static), "pose" (geometry_msgs/msg/PoseStamped: the sensor's own pose in map on /pose,
no /tf at all, as a SLAM or GNSS/INS node may publish it) or "none" (the velodyne driver alone records no poses; annotations are then
not written, they would have no frame to live in). Header stamp = sweep time; log time =
stamp + RECEIVE_LATENCY_US (rosbag2 records the receive time). ``flip_rings`` writes ring
H-1-ring: a log whose ring order is the other driver's (what a wrong profile sees).

Notation: H: beams, F: firings (columns), P = H * F points.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from rvdata.geometry import SE3
from rvdata.sensors import SensorSpec

PoseSource = Literal["tf", "odometry", "pose", "none"]
METADATA_TOPIC = "/ouster/metadata"  # std_msgs/msg/String: the unit's metadata JSON (ouster-ros)
RECEIVE_LATENCY_US = 4_000

# PointField datatypes
_U16, _U32, _F32 = 4, 6, 7


@dataclass(frozen=True)
class DriverStyle:
    name: str
    topic: str
    frame: str
    organized: bool
    dtype: np.dtype  # one point's record
    datatypes: dict[str, int]  # field -> PointField datatype

    def fields(self) -> list[dict[str, Any]]:
        layout: dict[str, Any] = dict(self.dtype.fields or {})
        return [{"name": n, "offset": int(layout[n][1]), "datatype": self.datatypes[n],
                 "count": 1} for n in self.dtype.names or ()]


OUSTER = DriverStyle(
    "ouster", "/ouster/points", "os_sensor", True,
    np.dtype({"names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range"],
              "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2", "<u2", "<u2", "<u4"],
              "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32], "itemsize": 48}),
    {"x": _F32, "y": _F32, "z": _F32, "intensity": _F32, "t": _U32, "reflectivity": _U16,
     "ring": _U16, "ambient": _U16, "range": _U32})
VELODYNE = DriverStyle(
    "velodyne", "/velodyne_points", "velodyne", False,
    np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
              "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
              "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22}),
    {"x": _F32, "y": _F32, "z": _F32, "intensity": _F32, "ring": _U16, "time": _F32})
STYLES = {"ouster": OUSTER, "velodyne": VELODYNE}

_POSE_MSGDEFS = """================================================================================
MSG: geometry_msgs/Pose
Point position
Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
"""
ODOMETRY_MSGDEF_HEAD = """std_msgs/Header header
string child_frame_id
geometry_msgs/PoseWithCovariance pose
geometry_msgs/TwistWithCovariance twist
================================================================================
MSG: geometry_msgs/PoseWithCovariance
Pose pose
float64[36] covariance
================================================================================
MSG: geometry_msgs/TwistWithCovariance
Twist twist
float64[36] covariance
================================================================================
MSG: geometry_msgs/Twist
Vector3 linear
Vector3 angular
""" + _POSE_MSGDEFS
POSESTAMPED_MSGDEF_HEAD = """std_msgs/Header header
geometry_msgs/Pose pose
"""


def stagger_shifts(spec: SensorSpec, columns: int) -> NDArray[np.int64]:
    """(H,) whole columns by which each beam's azimuth offset shifts it (0 without offsets)."""
    if not spec.azimuth_offsets_deg:
        return np.zeros(spec.height, np.int64)
    return np.rint(np.asarray(spec.azimuth_offsets_deg) / 360.0 * columns).astype(np.int64)


def organized_cloud(points: NDArray[np.float32], spec: SensorSpec, sweep_s: float
                    ) -> NDArray[Any]:
    """ouster-ros layout of a simulated sweep: (P, 5) firing-major points -> (H, F) records.

    Beam b of firing f goes to column (shift_b - f) mod F (clockwise columns, staggered);
    a no-return (the ray's optical centre: x = y = 0) is all zeros, as ouster-ros writes it.
    """
    h = spec.height
    f = len(points) // h
    if f * h != len(points):
        raise ValueError(f"{len(points)} points are not whole firings of {h} beams")
    fir = points.reshape(f, h, 5)  # (F, H, 5)
    col = (stagger_shifts(spec, f)[None, :] - np.arange(f)[:, None]) % f  # (F, H)
    out = np.zeros((h, f), OUSTER.dtype)
    rows = np.broadcast_to(np.arange(h)[None, :], (f, h))
    hit = (fir[..., 0] != 0) | (fir[..., 1] != 0)
    cell = out[rows[hit], col[hit]]
    p = fir[hit]
    cell["x"], cell["y"], cell["z"], cell["intensity"] = p[:, 0], p[:, 1], p[:, 2], p[:, 3]
    cell["reflectivity"] = np.clip(p[:, 3], 0, 255).astype(np.uint16)
    cell["range"] = np.rint(np.linalg.norm(p[:, :3], axis=1) * 1000).astype(np.uint32)
    out[rows[hit], col[hit]] = cell
    out["ring"] = spec.row_to_ring()[:, None]  # highest_first: ring = row, 0 = top
    out["t"] = (np.arange(f) * (sweep_s * 1e9 / f)).astype(np.uint32)[None, :]
    return out


def velodyne_cloud(points: NDArray[np.float32], spec: SensorSpec, sweep_s: float
                   ) -> NDArray[Any]:
    """velodyne driver layout: the returns in firing order, ring 0 = the lowest laser."""
    h = spec.height
    hit = (points[:, 0] != 0) | (points[:, 1] != 0)
    firing = np.arange(len(points)) // h
    out = np.zeros(int(hit.sum()), VELODYNE.dtype)
    p = points[hit]
    out["x"], out["y"], out["z"], out["intensity"] = p[:, 0], p[:, 1], p[:, 2], p[:, 3]
    out["ring"] = spec.row_to_ring()[h - 1 - p[:, 4].astype(np.int64)]  # the scan's ring: 0 = lowest
    out["time"] = (firing[hit] * (sweep_s / max(len(points) // h, 1))).astype(np.float32)
    return out


def cloud_message(points: NDArray[np.float32], spec: SensorSpec, style: DriverStyle,
                  header: dict[str, Any], *, sweep_s: float, flip_rings: bool) -> dict[str, Any]:
    """The PointCloud2 message (as a dict for mcap_ros2) of one simulated sweep."""
    rec = organized_cloud(points, spec, sweep_s) if style.organized else \
        velodyne_cloud(points, spec, sweep_s)
    if flip_rings:
        rec["ring"] = spec.height - 1 - rec["ring"]
    height, width = (rec.shape if rec.ndim == 2 else (1, len(rec)))
    step = style.dtype.itemsize
    return {"header": header, "height": int(height), "width": int(width),
            "fields": style.fields(), "is_bigendian": False, "point_step": step,
            "row_step": step * int(width), "data": rec.tobytes(), "is_dense": False}


def odometry_message(header: dict[str, Any], child: str, pose: dict[str, Any]) -> dict[str, Any]:
    zeros = [0.0] * 36
    t, r = pose["translation"], pose["rotation"]
    return {"header": header, "child_frame_id": child,
            "pose": {"pose": {"position": t, "orientation": r}, "covariance": zeros},
            "twist": {"twist": {"linear": {"x": 0.0, "y": 0.0, "z": 0.0},
                                "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                      "covariance": zeros}}


class DriverLog:
    """One MCAP file as the driver (plus a recorder of poses) writes it."""

    def __init__(self, path: str, spec: SensorSpec, style: DriverStyle, *, poses: PoseSource,
                 sweep_s: float, flip_rings: bool, chunk_size: int,
                 sensor_metadata: str | None = None) -> None:
        from mcap_ros2.writer import Writer

        from rvdata.synth import mcap_writer as mw

        self.mw = mw
        self.spec, self.style, self.pose_source = spec, style, poses
        self.sweep_s, self.flip_rings = sweep_s, flip_rings
        self.f = open(path, "wb")  # noqa: SIM115 (closed in close())
        self.writer = Writer(self.f, chunk_size=chunk_size)
        self.pc_schema = self.writer.register_msgdef("sensor_msgs/msg/PointCloud2",
                                                     mw.POINTCLOUD2_MSGDEF)
        self.tf_schema = self.writer.register_msgdef("tf2_msgs/msg/TFMessage", mw.TFMESSAGE_MSGDEF)
        self.odom_schema = self.writer.register_msgdef(
            "nav_msgs/msg/Odometry", ODOMETRY_MSGDEF_HEAD + mw._GEOMETRY + mw._HEADER) \
            if poses == "odometry" else None
        self.pose_schema = self.writer.register_msgdef(
            "geometry_msgs/msg/PoseStamped", POSESTAMPED_MSGDEF_HEAD + _POSE_MSGDEFS
            + mw._GEOMETRY + mw._HEADER) if poses == "pose" else None
        self.box_schema = self.writer.register_msgdef("visualization_msgs/msg/MarkerArray",
                                                      mw.MARKERARRAY_MSGDEF)
        self.static_written = False
        self.sensor_metadata = sensor_metadata
        self.string_schema = self.writer.register_msgdef("std_msgs/msg/String", "string data") \
            if sensor_metadata is not None else None

    def metadata(self, meta: dict[str, str]) -> None:
        self.writer.add_metadata("rvfuse", meta)

    def poses(self, t_us: int, global_SE3_ego: SE3, ego_SE3_sensor: SE3) -> None:
        if self.pose_source == "none":
            return
        mw = self.mw
        t_ns = mw._ns(t_us)[0]
        if self.pose_schema is not None:  # the sensor's pose itself, no transforms
            pose = mw._ros_pose(global_SE3_ego.compose(ego_SE3_sensor))
            self.writer.write_message("/pose", self.pose_schema, {
                "header": mw._header(t_us, "map"),
                "pose": {"position": pose["translation"], "orientation": pose["rotation"]}},
                log_time=t_ns)
            return
        if not self.static_written:
            self.writer.write_message("/tf_static", self.tf_schema, {"transforms": [
                {"header": mw._header(t_us, "base_link"), "child_frame_id": self.style.frame,
                 "transform": mw._ros_pose(ego_SE3_sensor)}]}, log_time=t_ns)
            self.static_written = True
        if self.pose_source == "tf":
            self.writer.write_message("/tf", self.tf_schema, {"transforms": [
                {"header": mw._header(t_us, "map"), "child_frame_id": "base_link",
                 "transform": mw._ros_pose(global_SE3_ego)}]}, log_time=t_ns)
        elif self.odom_schema is not None:
            self.writer.write_message("/odom", self.odom_schema, odometry_message(
                mw._header(t_us, "map"), "base_link", mw._ros_pose(global_SE3_ego)),
                log_time=t_ns)

    def sweep(self, t_us: int, points: NDArray[np.float32]) -> None:
        mw = self.mw
        if self.sensor_metadata is not None and self.string_schema is not None:  # latched, once
            self.writer.write_message(METADATA_TOPIC, self.string_schema,
                                      {"data": self.sensor_metadata}, log_time=mw._ns(t_us)[0])
            self.sensor_metadata = None
        msg = cloud_message(points, self.spec, self.style, mw._header(t_us, self.style.frame),
                            sweep_s=self.sweep_s, flip_rings=self.flip_rings)
        self.writer.write_message(self.style.topic, self.pc_schema, msg,
                                  log_time=mw._ns(t_us + RECEIVE_LATENCY_US)[0])

    def annotations(self, t_us: int, *args: Any) -> None:
        if self.pose_source == "none":
            return
        self.mw._Ros2.annotations(self, t_us, *args)  # type: ignore[arg-type]

    def close(self) -> None:
        self.writer.finish()
        self.f.close()
