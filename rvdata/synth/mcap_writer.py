"""Synthetic scenes as MCAP logs: Foxglove protobuf (Foxglove SDK) and ROS 2 CDR (mcap-ros2).

The same ``simulate_scene`` result that ``generate_nuscenes`` writes as nuScenes tables is
written here the way the usual converters do, so one scene exists in three formats:

* Foxglove (as foxglove's nuscenes2mcap): ``foxglove.PointCloud`` on /lidar_top in frame
  lidar_top, float32 x, y, z, intensity and uint16 ring at an 18-byte stride; ``foxglove.FrameTransform``
  on /tf: map -> base_link and base_link -> lidar_top at every sweep; ``foxglove.SceneUpdate``
  on /markers/annotations at every keyframe, one entity per box in frame map: a
  CubePrimitive (size x = length, y = width, z = height), a short entity id derived from the
  instance, the category and num_lidar_pts in ``metadata``.
* ROS 2 (as rosbag2 records): ``sensor_msgs/msg/PointCloud2`` (same fields: FLOAT32, ring UINT16),
  ``tf2_msgs/msg/TFMessage`` on /tf (map -> base_link) and /tf_static (base_link ->
  lidar_top, once), ``visualization_msgs/msg/MarkerArray`` (CUBE markers: ns = category,
  text = entity id), ros2msg schema text, CDR messages.

Log time = sensor time = the nuScenes timestamp (µs) in ns. Dropped sweeps are absent.
Files appear atomically (written under a temporary name, then renamed).

Notation: P: points of a sweep, M: boxes of a keyframe.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from rvdata.errors import ConfigError, InputError
from rvdata.geometry import SE3
from rvdata.synth.config import SynthConfig
from rvdata.synth.names import scene_names
from rvdata.synth.scene import SimulatedScene, simulate_scene

log = logging.getLogger(__name__)

McapFlavour = Literal["foxglove", "ros2"]
PoseSource = Literal["tf", "odometry", "pose", "none"]
FIELDS = ("x", "y", "z", "intensity", "ring")
# float32 x, y, z, intensity at 0, 4, 8, 12 and the laser as uint16 ring at 16, as the
# Velodyne ROS 2 driver writes it (ring 0 = the lowest laser)
POINT_DTYPE = np.dtype({"names": list(FIELDS), "formats": ["<f4"] * 4 + ["<u2"], "offsets": [0, 4, 8, 12, 16],
                        "itemsize": 18})
POINT_STEP = POINT_DTYPE.itemsize


def _point_bytes(points: np.ndarray) -> bytes:
    """(N, 5) float32 sweep rows -> packed POINT_DTYPE records."""
    rec = np.empty(len(points), POINT_DTYPE)
    for i, name in enumerate(FIELDS):
        rec[name] = points[:, i]
    return rec.tobytes()
ENTITY_ID_CHARS = 8  # nuscenes2mcap uses 4; 8 makes collisions within a scene negligible


@dataclass(frozen=True)
class McapSynthSummary:
    out_dir: str
    flavour: McapFlavour
    files: tuple[str, ...]
    scene_names: tuple[str, ...]
    num_sweeps: int
    num_boxes: int


def instance_token(version: str, cfg: SynthConfig, scene_name: str, actor: int) -> str:
    """The nuScenes instance token the nuScenes writer gives this actor (same recipe)."""
    from rvdata.synth.nuscenes_writer import _token

    ns = _token("rvdata.synth", version, cfg.seed, cfg.seconds, cfg.sensor)
    return _token(ns, scene_name, "instance", actor)


def entity_id(token: str) -> str:
    """The short MCAP entity id of an instance token (its first ENTITY_ID_CHARS characters)."""
    return token[:ENTITY_ID_CHARS]


def _split_of(version: str, name: str) -> str:
    from nuscenes.utils.splits import create_splits_scenes

    names = ("mini_train", "mini_val") if "mini" in version else ("train", "val", "test")
    splits = create_splits_scenes()
    return next((s for s in names if name in splits[s]), "train")


def _ns(t_us: int) -> tuple[int, int, int]:
    t_ns = int(t_us) * 1000
    return t_ns, t_ns // 1_000_000_000, t_ns % 1_000_000_000


def _xyzw(q_wxyz: Any) -> tuple[float, float, float, float]:
    w, x, y, z = (float(v) for v in q_wxyz)
    return x, y, z, w


class _Foxglove:
    def __init__(self, path: str, chunk_size: int) -> None:
        import foxglove
        from foxglove.channels import FrameTransformChannel, PointCloudChannel, SceneUpdateChannel
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        self.m = __import__("foxglove.messages", fromlist=["PointCloud"])
        self.ctx = foxglove.Context()
        opts = MCAPWriteOptions(compression=MCAPCompression.Zstd, chunk_size=chunk_size,
                                compression_threads=0)
        self.writer = foxglove.open_mcap(path, allow_overwrite=True, context=self.ctx,
                                         writer_options=opts)
        self.pc = PointCloudChannel("/lidar_top", context=self.ctx)
        self.tf = FrameTransformChannel("/tf", context=self.ctx)
        self.boxes = SceneUpdateChannel("/markers/annotations", context=self.ctx)
        m = self.m
        numeric = m.PackedElementFieldNumericType
        self.fields = [m.PackedElementField(name=n, offset=4 * i, type=numeric.Uint16 if n == "ring" else numeric.Float32)
                       for i, n in enumerate(FIELDS)]

    def metadata(self, meta: dict[str, str]) -> None:
        self.writer.write_metadata("rvfuse", meta)

    def _tf(self, t_us: int, parent: str, child: str, pose: SE3) -> None:
        m = self.m
        t_ns, sec, nsec = _ns(t_us)
        x, y, z, w = _xyzw(pose.to_quaternion())
        tr = pose.translation
        self.tf.log(m.FrameTransform(
            timestamp=m.Timestamp(sec, nsec), parent_frame_id=parent, child_frame_id=child,
            translation=m.Vector3(x=float(tr[0]), y=float(tr[1]), z=float(tr[2])),
            rotation=m.Quaternion(x=x, y=y, z=z, w=w)), log_time=t_ns)

    def poses(self, t_us: int, global_SE3_ego: SE3, ego_SE3_sensor: SE3) -> None:
        self._tf(t_us, "map", "base_link", global_SE3_ego)
        self._tf(t_us, "base_link", "lidar_top", ego_SE3_sensor)

    def sweep(self, t_us: int, points: np.ndarray) -> None:
        m = self.m
        t_ns, sec, nsec = _ns(t_us)
        self.pc.log(m.PointCloud(
            timestamp=m.Timestamp(sec, nsec), frame_id="lidar_top",
            pose=m.Pose(position=m.Vector3(), orientation=m.Quaternion(w=1.0)),
            point_stride=POINT_STEP, fields=self.fields, data=_point_bytes(points)), log_time=t_ns)

    def annotations(self, t_us: int, ids: list[str], cats: tuple[str, ...], centers: np.ndarray,
                    rots_wxyz: np.ndarray, sizes: np.ndarray, npts: np.ndarray) -> None:
        m = self.m
        t_ns, sec, nsec = _ns(t_us)
        ents = []
        for i in range(len(ids)):
            x, y, z, w = _xyzw(rots_wxyz[i])
            c, s = centers[i], sizes[i]
            ents.append(m.SceneEntity(
                timestamp=m.Timestamp(sec, nsec), frame_id="map", id=ids[i],
                metadata=[m.KeyValuePair(key="category", value=cats[i]),
                          m.KeyValuePair(key="num_lidar_pts", value=str(int(npts[i])))],
                cubes=[m.CubePrimitive(
                    pose=m.Pose(position=m.Vector3(x=float(c[0]), y=float(c[1]), z=float(c[2])),
                                orientation=m.Quaternion(x=x, y=y, z=z, w=w)),
                    size=m.Vector3(x=float(s[0]), y=float(s[1]), z=float(s[2])),
                    color=m.Color(r=1.0, g=0.5, b=0.0, a=0.5))]))
        self.boxes.log(m.SceneUpdate(entities=ents), log_time=t_ns)

    def close(self) -> None:
        self.writer.close()


_HEADER = """================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
_GEOMETRY = """================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1
"""
POINTCLOUD2_MSGDEF = """std_msgs/Header header
uint32 height
uint32 width
PointField[] fields
bool is_bigendian
uint32 point_step
uint32 row_step
uint8[] data
bool is_dense
""" + _HEADER + """================================================================================
MSG: sensor_msgs/PointField
uint8 INT8 = 1
uint8 UINT8 = 2
uint8 INT16 = 3
uint8 UINT16 = 4
uint8 INT32 = 5
uint8 UINT32 = 6
uint8 FLOAT32 = 7
uint8 FLOAT64 = 8
string name
uint32 offset
uint8 datatype
uint32 count
"""
TFMESSAGE_MSGDEF = """geometry_msgs/TransformStamped[] transforms
================================================================================
MSG: geometry_msgs/TransformStamped
std_msgs/Header header
string child_frame_id
Transform transform
================================================================================
MSG: geometry_msgs/Transform
Vector3 translation
Quaternion rotation
""" + _GEOMETRY + _HEADER
MARKERARRAY_MSGDEF = """Marker[] markers
================================================================================
MSG: visualization_msgs/Marker
int32 ARROW=0
int32 CUBE=1
int32 SPHERE=2
int32 CYLINDER=3
int32 LINE_STRIP=4
int32 LINE_LIST=5
int32 CUBE_LIST=6
int32 SPHERE_LIST=7
int32 POINTS=8
int32 TEXT_VIEW_FACING=9
int32 MESH_RESOURCE=10
int32 TRIANGLE_LIST=11
int32 ADD=0
int32 MODIFY=0
int32 DELETE=2
int32 DELETEALL=3
std_msgs/Header header
string ns
int32 id
int32 type
int32 action
geometry_msgs/Pose pose
geometry_msgs/Vector3 scale
std_msgs/ColorRGBA color
builtin_interfaces/Duration lifetime
bool frame_locked
geometry_msgs/Point[] points
std_msgs/ColorRGBA[] colors
string text
string mesh_resource
bool mesh_use_embedded_materials
================================================================================
MSG: geometry_msgs/Pose
Point position
Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: std_msgs/ColorRGBA
float32 r
float32 g
float32 b
float32 a
================================================================================
MSG: builtin_interfaces/Duration
int32 sec
uint32 nanosec
""" + _GEOMETRY + _HEADER


def _header(t_us: int, frame: str) -> dict[str, Any]:
    _, sec, nsec = _ns(t_us)
    return {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame}


def _ros_pose(pose: SE3) -> dict[str, Any]:
    x, y, z, w = _xyzw(pose.to_quaternion())
    tr = [float(v) for v in pose.translation]
    return {"translation": {"x": tr[0], "y": tr[1], "z": tr[2]},
            "rotation": {"x": x, "y": y, "z": z, "w": w}}


class _Ros2:
    def __init__(self, path: str, chunk_size: int) -> None:
        from mcap_ros2.writer import Writer

        self.f = open(path, "wb")  # noqa: SIM115 (closed in close())
        self.writer = Writer(self.f, chunk_size=chunk_size)
        self.pc_schema = self.writer.register_msgdef("sensor_msgs/msg/PointCloud2", POINTCLOUD2_MSGDEF)
        self.tf_schema = self.writer.register_msgdef("tf2_msgs/msg/TFMessage", TFMESSAGE_MSGDEF)
        self.box_schema = self.writer.register_msgdef("visualization_msgs/msg/MarkerArray",
                                                      MARKERARRAY_MSGDEF)
        self.fields = [{"name": n, "offset": 4 * i, "datatype": 4 if n == "ring" else 7, "count": 1}
                       for i, n in enumerate(FIELDS)]  # PointField UINT16 = 4, FLOAT32 = 7
        self.static_written = False

    def metadata(self, meta: dict[str, str]) -> None:
        self.writer.add_metadata("rvfuse", meta)

    def poses(self, t_us: int, global_SE3_ego: SE3, ego_SE3_sensor: SE3) -> None:
        t_ns = _ns(t_us)[0]
        if not self.static_written:  # /tf_static is latched: written once, first
            self.writer.write_message("/tf_static", self.tf_schema, {"transforms": [
                {"header": _header(t_us, "base_link"), "child_frame_id": "lidar_top",
                 "transform": _ros_pose(ego_SE3_sensor)}]}, log_time=t_ns)
            self.static_written = True
        self.writer.write_message("/tf", self.tf_schema, {"transforms": [
            {"header": _header(t_us, "map"), "child_frame_id": "base_link",
             "transform": _ros_pose(global_SE3_ego)}]}, log_time=t_ns)

    def sweep(self, t_us: int, points: np.ndarray) -> None:
        self.writer.write_message("/lidar_top", self.pc_schema, {
            "header": _header(t_us, "lidar_top"), "height": 1, "width": len(points),
            "fields": self.fields, "is_bigendian": False, "point_step": POINT_STEP,
            "row_step": POINT_STEP * len(points), "data": _point_bytes(points), "is_dense": False},
            log_time=_ns(t_us)[0])

    def annotations(self, t_us: int, ids: list[str], cats: tuple[str, ...], centers: np.ndarray,
                    rots_wxyz: np.ndarray, sizes: np.ndarray, npts: np.ndarray) -> None:
        markers = []
        for i in range(len(ids)):
            x, y, z, w = _xyzw(rots_wxyz[i])
            c, s = [float(v) for v in centers[i]], [float(v) for v in sizes[i]]
            markers.append({
                "header": _header(t_us, "map"), "ns": cats[i], "id": i, "type": 1, "action": 0,
                "pose": {"position": {"x": c[0], "y": c[1], "z": c[2]},
                         "orientation": {"x": x, "y": y, "z": z, "w": w}},
                "scale": {"x": s[0], "y": s[1], "z": s[2]},
                "color": {"r": 1.0, "g": 0.5, "b": 0.0, "a": 0.5},
                "lifetime": {"sec": 0, "nanosec": 0}, "frame_locked": False, "points": [],
                "colors": [], "text": ids[i], "mesh_resource": "",
                "mesh_use_embedded_materials": False})
        self.writer.write_message("/markers/annotations", self.box_schema, {"markers": markers},
                                  log_time=_ns(t_us)[0])

    def close(self) -> None:
        self.writer.finish()
        self.f.close()


def write_mcap_scene(
    sim: SimulatedScene,
    path: str | os.PathLike[str],
    flavour: McapFlavour,
    *,
    scene: str,
    version: str = "v1.0-mini",
    annotations: bool = True,
    chunk_size: int = 1 << 20,
    poses: PoseSource | None = None,
    flip_rings: bool = False,
) -> tuple[int, int]:
    """Write one simulated scene as an MCAP file; returns (sweeps, boxes) written.

    A scene of a vendor driver (``sim.config.driver_name`` "ouster" / "velodyne") is written
    as that ROS 2 driver publishes it (rvdata.synth.driver_writer: ``poses`` "tf" /
    "odometry" / "pose" / "none", default "tf", "none" for velodyne; ``flip_rings``)."""
    if flavour not in ("foxglove", "ros2"):
        raise ConfigError(f"mcap flavour: expected 'foxglove' or 'ros2', got {flavour!r}")
    driver = sim.config.driver_name
    if driver != "nuscenes" and flavour != "ros2":
        raise ConfigError(f"synth: the {driver} driver writes ROS 2 logs (--format mcap-ros2)")
    if driver == "nuscenes" and (poses not in (None, "tf") or flip_rings):
        raise ConfigError("synth: poses and flip_rings apply to a vendor driver's logs")
    final = Path(path)
    tmp = final.with_name(f".{final.name}.partial")
    if driver != "nuscenes":
        from rvdata.synth.driver_writer import STYLES, DriverLog

        source = poses if poses is not None else ("none" if driver == "velodyne" else "tf")
        if source not in ("tf", "odometry", "pose", "none"):
            raise ConfigError(f"synth poses: expected tf, odometry, pose or none, got {source!r}")
        annotations = annotations and source != "none"  # boxes need a map frame
        sensor_file = Path(sim.config.sensor)
        meta = (sensor_file.read_text() if driver == "ouster" and sensor_file.suffix.lower() == ".json"
                and sensor_file.is_file() else None)
        out: Any = DriverLog(str(tmp), sim.sensor, STYLES[driver], poses=source,
                             sweep_s=1.0 / sim.config.sweep_hz, flip_rings=flip_rings,
                             chunk_size=chunk_size, sensor_metadata=meta)
    else:
        make: Callable[[str, int], Any] = _Foxglove if flavour == "foxglove" else _Ros2
        out = make(str(tmp), chunk_size)
    n_sweeps = n_boxes = 0
    try:
        if driver == "nuscenes":  # a vendor driver's log names no scene (its file stem does)
            out.metadata({"scene": scene, "log": scene, "split": _split_of(version, scene),
                          "generator": "rvdata.synth", "profile": sim.profile})
        kf_of_sweep = {kf.sweep_index: kf for kf in sim.keyframes}
        for s in sim.sweeps:
            if s.dropped:
                continue
            if s.points_sensor is None:
                raise InputError("simulated sweep has no points (simulate with cast_points=True)",
                                 path=str(final), scene=scene)
            out.poses(s.timestamp_us, s.global_SE3_ego, sim.ego_SE3_sensor)
            kf = kf_of_sweep.get(s.index)
            if annotations and kf is not None:
                ids = [entity_id(instance_token(version, sim.config, scene, int(a))) for a in kf.instance]
                out.annotations(s.timestamp_us, ids, kf.category, kf.center_global_m,
                                kf.rotation_wxyz, kf.size_lwh_m, kf.num_lidar_pts)
                n_boxes += len(ids)
            out.sweep(s.timestamp_us, s.points_sensor)
            n_sweeps += 1
    except BaseException:
        out.close()
        tmp.unlink(missing_ok=True)
        raise
    out.close()
    os.replace(tmp, final)
    return n_sweeps, n_boxes


def generate_mcap(
    out_dir: str | os.PathLike[str],
    flavour: McapFlavour,
    scenes: int = 3,
    seconds: float = 10.0,
    seed: int = 0,
    sensor: str = "hdl32",
    version: str = "v1.0-mini",
    *,
    annotations: bool = True,
    config: SynthConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
    poses: PoseSource | None = None,
    flip_rings: bool = False,
) -> McapSynthSummary:
    """The scenes ``generate_nuscenes`` makes with these arguments, as ``<scene>.mcap`` files
    (a vendor profile's scenes as its driver writes them: ``write_mcap_scene``)."""
    cfg = config if config is not None else SynthConfig(seconds=seconds, seed=seed, sensor=sensor)  # type: ignore[arg-type]
    names = scene_names(version, scenes)
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    files, total_sweeps, total_boxes = [], 0, 0
    for i, name in enumerate(names):
        sim = simulate_scene(i, config=cfg)
        path = root / f"{name}.mcap"
        n_s, n_b = write_mcap_scene(sim, path, flavour, scene=name, version=version,
                                    annotations=annotations, poses=poses, flip_rings=flip_rings)
        files.append(str(path))
        total_sweeps += n_s
        total_boxes += n_b
        log.debug("scene %s: %d sweeps, %d boxes -> %s", name, n_s, n_b, path)
        if progress is not None:
            progress(i + 1, len(names))
    return McapSynthSummary(str(root), flavour, tuple(files), tuple(names), total_sweeps, total_boxes)
