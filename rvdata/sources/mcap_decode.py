"""Decoding MCAP messages by their schema: Foxglove protobuf and ROS 2 CDR.

Decoders are built from the schema stored in the file (a protobuf FileDescriptorSet or
ros2msg text), never from compiled-in classes, so a file is read the way it was written.

* ``points_from_cloud``: a ``foxglove.PointCloud`` or ``sensor_msgs/msg/PointCloud2`` ->
  (N, 5) float32 (x, y, z, intensity, ring). Fields are found by name, offset and numeric
  type in the message (endianness, row padding and point stride included); an unknown
  layout is an error, never a guess.
* ``transforms_from``: ``foxglove.FrameTransform(s)`` / ``tf2_msgs/msg/TFMessage``.
* ``poses_from``: ``nav_msgs/msg/Odometry``, ``geometry_msgs/msg/PoseStamped`` (and
  PoseWithCovarianceStamped), ``foxglove.PoseInFrame`` as transforms frame -> child.
* ``boxes_from``: ``foxglove.SceneUpdate`` cube entities / ``visualization_msgs/msg/
  MarkerArray`` CUBE markers, sizes as (l, w, h) = (size.x, size.y, size.z).

Quaternions leave this module as (w, x, y, z) (the sources store x, y, z, w).

Notation: N: points of a cloud.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rvdata.geometry import quat_to_matrix

POINTCLOUD_SCHEMAS = {"foxglove.PointCloud": "foxglove", "sensor_msgs/msg/PointCloud2": "ros2"}
TF_SCHEMAS = {"foxglove.FrameTransform", "foxglove.FrameTransforms", "tf2_msgs/msg/TFMessage"}
BOX_SCHEMAS = {"foxglove.SceneUpdate", "visualization_msgs/msg/MarkerArray"}
POSE_SCHEMAS = {"nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped",
                "geometry_msgs/msg/PoseWithCovarianceStamped", "foxglove.PoseInFrame"}

# Numeric type codes -> numpy kinds. They differ between the two families.
_FOXGLOVE_TYPES = {1: "u1", 2: "i1", 3: "u2", 4: "i2", 5: "u4", 6: "i4", 7: "f4", 8: "f8"}
_ROS_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_MARKER_CUBE = 1
_MARKER_ADD = 0

Decoder = Callable[[bytes | memoryview], Any]
_DECODERS: dict[tuple[str, str, str], Decoder] = {}


class DecodeError(ValueError):
    """Internal: a message that does not decode; callers add file, topic and time."""


def decoder_for(schema_name: str, schema_encoding: str, message_encoding: str,
                schema_data: bytes) -> Decoder:
    """A function bytes -> message object for this schema (cached by schema content)."""
    key = (schema_name, message_encoding, hashlib.blake2b(schema_data, digest_size=16).hexdigest())
    dec = _DECODERS.get(key)
    if dec is None:
        if message_encoding == "protobuf" and schema_encoding == "protobuf":
            dec = _protobuf_decoder(schema_name, schema_data)
        elif message_encoding == "cdr" and schema_encoding == "ros2msg":
            dec = _cdr_decoder(schema_name, schema_data)
        else:
            raise DecodeError(f"unsupported encoding: schema {schema_name!r} is {schema_encoding!r}, "
                              f"messages are {message_encoding!r} (expected protobuf or ros2msg+cdr)")
        _DECODERS[key] = dec
    return dec


def _protobuf_decoder(name: str, data: bytes) -> Decoder:
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from google.protobuf.message import DecodeError as PbDecodeError

    try:
        fds = descriptor_pb2.FileDescriptorSet.FromString(data)
    except PbDecodeError as e:
        raise DecodeError(f"schema {name!r}: not a FileDescriptorSet: {e}") from None
    files = {fd.name: fd for fd in fds.file}
    pool = descriptor_pool.DescriptorPool()
    added: set[str] = set()

    def add(fname: str) -> None:  # dependencies first
        if fname in added:
            return
        added.add(fname)
        fd = files.get(fname)
        if fd is None:
            raise DecodeError(f"schema {name!r}: FileDescriptorSet lacks {fname!r}")
        for dep in fd.dependency:
            add(dep)
        pool.Add(fd)

    for fname in files:
        add(fname)
    try:
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
    except KeyError:
        raise DecodeError(f"schema {name!r}: message type not in its FileDescriptorSet") from None

    def decode(buf: bytes | memoryview) -> Any:
        try:
            return cls.FromString(bytes(buf))
        except PbDecodeError as e:
            raise DecodeError(f"protobuf {name} does not decode: {e}") from None

    return decode


def _cdr_decoder(name: str, data: bytes) -> Decoder:
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory

    try:
        dec = DecoderFactory().decoder_for("cdr", Schema(id=1, name=name, encoding="ros2msg",
                                                         data=data))
    except Exception as e:  # the msg parser raises assorted types for bad text
        raise DecodeError(f"schema {name!r}: ros2msg text does not parse: {e}") from None
    if dec is None:
        raise DecodeError(f"schema {name!r}: no CDR decoder")

    def decode(buf: bytes | memoryview) -> Any:
        try:
            return dec(bytes(buf))
        except Exception as e:  # truncated CDR raises struct/index errors
            raise DecodeError(f"CDR {name} does not decode: {type(e).__name__}: {e}") from None

    return decode


def stamp_reader_for(schema_name: str, schema_encoding: str, schema_data: bytes
                     ) -> Callable[[bytes | memoryview], int]:
    """A function payload -> the cloud's header stamp (ns) that reads only the stamp.

    Foxglove: the ``timestamp`` field (its number from the schema), found by walking the
    protobuf tags and skipping the others (the point data is never parsed). ROS 2: the
    first field must be ``std_msgs/Header header``; its stamp follows the CDR
    encapsulation header.
    """
    if schema_encoding == "protobuf":
        from google.protobuf import descriptor_pb2

        fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
        package, _, short = schema_name.rpartition(".")
        number = next((f.number for fd in fds.file if fd.package == package
                       for m in fd.message_type if m.name == short
                       for f in m.field if f.name == "timestamp"), None)
        if number is None:
            raise DecodeError(f"schema {schema_name!r} has no timestamp field")
        return lambda buf: _protobuf_stamp_ns(bytes(buf[:256]), number)
    if schema_encoding == "ros2msg":
        first = next((ln.split("#")[0].split() for ln in schema_data.decode().splitlines()
                      if ln.split("#")[0].strip()), [])
        if len(first) < 2 or first[0] not in ("std_msgs/Header", "std_msgs/msg/Header", "Header"):
            raise DecodeError(f"schema {schema_name!r} does not start with a std_msgs/Header")
        return _cdr_stamp_ns
    raise DecodeError(f"schema {schema_name!r}: no stamp reader for encoding {schema_encoding!r}")


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if i >= len(buf) or shift > 63:
            raise DecodeError("truncated protobuf varint")
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, i
        shift += 7


def _protobuf_stamp_ns(buf: bytes, number: int) -> int:
    """google.protobuf.Timestamp field ``number`` of a message prefix; 0 when absent."""
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        field_number, wire = key >> 3, key & 7
        if wire == 0:
            _, i = _varint(buf, i)
        elif wire == 1:
            i += 8
        elif wire == 5:
            i += 4
        elif wire == 2:
            length, i = _varint(buf, i)
            if field_number == number:
                sub, j, sec, nsec = buf[i: i + length], 0, 0, 0
                while j < len(sub):
                    k, j = _varint(sub, j)
                    if k & 7 != 0:
                        break
                    v, j = _varint(sub, j)
                    if k >> 3 == 1:
                        sec = v
                    elif k >> 3 == 2:
                        nsec = v
                return sec * 1_000_000_000 + nsec
            i += length  # another field; the point data runs past the prefix and ends the walk
        else:
            raise DecodeError(f"protobuf wire type {wire} in a message prefix")
    return 0


def _cdr_stamp_ns(buf: bytes | memoryview) -> int:
    if len(buf) < 12:
        raise DecodeError(f"CDR message of {len(buf)} bytes has no header stamp")
    end = ">" if buf[1] == 0 else "<"
    sec, nsec = struct.unpack_from(end + "iI", buf, 4)
    return int(sec) * 1_000_000_000 + int(nsec)


@dataclass(frozen=True)
class PointFieldNames:
    """Which message fields make the five columns. Intensity "" means zeros. The laser field
    (``ring``: uint16 in Velodyne / Ouster ROS 2 drivers, optional in foxglove.PointCloud) is
    optional: "" or a cloud without that field gives ring NaN (no laser recorded: native rows
    by nearest elevation)."""

    x: str = "x"
    y: str = "y"
    z: str = "z"
    intensity: str = "intensity"
    ring: str = "ring"

    def columns(self) -> tuple[str, ...]:
        return (self.x, self.y, self.z, self.intensity, self.ring)


def _stamp_ns(stamp: Any) -> int:
    if stamp is None:
        return 0
    if hasattr(stamp, "nanosec"):  # builtin_interfaces/Time
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return int(stamp.seconds) * 1_000_000_000 + int(stamp.nanos)  # google.protobuf.Timestamp


def _layout_str(fields: list[tuple[str, int, int, int]], stride: int) -> str:
    return f"stride {stride}, fields " + ", ".join(
        f"{n}@{o}:type{t}" + (f"x{c}" if c != 1 else "") for n, o, t, c in fields)


def _columns(data: bytes | memoryview, n: int, stride: int, fields: list[tuple[str, int, int, int]],
             types: dict[int, str], names: PointFieldNames, big_endian: bool) -> NDArray[np.float32]:
    by_name = {f[0]: f for f in fields}
    end = ">" if big_endian else "<"
    formats, offsets, cols = [], [], []
    for i_col, col in enumerate(names.columns()):
        if col == "" and col not in by_name:
            continue
        if i_col == 4 and col not in by_name:  # no laser field: ring NaN
            continue
        if col not in by_name:
            raise DecodeError(f"unknown point layout: no field {col!r} ({_layout_str(fields, stride)})")
        _, off, code, count = by_name[col]
        kind = types.get(code)
        if kind is None or count < 1:
            raise DecodeError(f"unknown point layout: field {col!r} has numeric type {code} "
                              f"({_layout_str(fields, stride)})")
        if off < 0 or off + int(kind[1]) > stride:
            raise DecodeError(f"unknown point layout: field {col!r} at offset {off} does not fit "
                              f"the {stride}-byte point ({_layout_str(fields, stride)})")
        formats.append(end + kind)
        offsets.append(off)
        cols.append(col)
    out = np.zeros((n, 5), np.float32)
    if len(cols) < 5 and names.ring not in cols:
        out[:, 4] = np.nan
    if n == 0:
        return out
    if formats == ["<f4"] * 5 and offsets == [0, 4, 8, 12, 16] and stride == 20:
        out[:] = np.frombuffer(data, "<f4", count=n * 5).reshape(n, 5)
        return out
    dt = np.dtype({"names": [f"c{i}" for i in range(len(cols))], "formats": formats,
                   "offsets": offsets, "itemsize": stride})
    rec = np.frombuffer(data, dt, count=n)
    for i, col in enumerate(cols):
        out[:, names.columns().index(col)] = rec[f"c{i}"]
    return out


def points_from_cloud(msg: Any, family: str, names: PointFieldNames) -> tuple[NDArray[np.float32], str]:
    """(N, 5) float32 (x, y, z, intensity, ring) and the message's frame id."""
    if family == "foxglove":
        stride = int(msg.point_stride)
        fields = [(f.name, int(f.offset), int(f.type), 1) for f in msg.fields]
        data = msg.data
        if stride <= 0 or len(data) % stride:
            raise DecodeError(f"point data of {len(data)} bytes is not a whole number of "
                              f"{stride}-byte points ({_layout_str(fields, stride)})")
        pts = _columns(data, len(data) // stride, stride, fields, _FOXGLOVE_TYPES, names, False)
        if msg.HasField("pose"):
            q = msg.pose.orientation
            p = msg.pose.position
            quat = np.array([q.w, q.x, q.y, q.z], np.float64)
            t = np.array([p.x, p.y, p.z], np.float64)
            if not quat.any():  # an unset orientation is the identity
                quat[0] = 1.0
            if np.any(t != 0) or not np.allclose(quat, [1, 0, 0, 0]):
                rot = quat_to_matrix(quat)
                pts[:, :3] = (pts[:, :3].astype(np.float64) @ rot.T + t).astype(np.float32)
        return pts, str(msg.frame_id)
    if family == "ros2":
        stride = int(msg.point_step)
        height, width, row_step = int(msg.height), int(msg.width), int(msg.row_step)
        fields = [(f.name, int(f.offset), int(f.datatype), int(f.count)) for f in msg.fields]
        data = msg.data
        if stride <= 0 or row_step < width * stride or len(data) < row_step * height:
            raise DecodeError(f"PointCloud2 of {height}x{width} points, point_step {stride}, "
                              f"row_step {row_step} does not fit its {len(data)} data bytes")
        if row_step != width * stride and height > 1:  # padded rows: drop the padding
            rows = np.frombuffer(data, np.uint8, count=row_step * height).reshape(height, row_step)
            data = rows[:, : width * stride].tobytes()
        pts = _columns(data, height * width, stride, fields, _ROS_TYPES, names, bool(msg.is_bigendian))
        return pts, str(msg.header.frame_id)
    raise DecodeError(f"unknown point cloud family {family!r}")


@dataclass(frozen=True)
class TransformSample:
    parent: str
    child: str
    stamp_ns: int  # 0 when the message carries none
    translation_m: tuple[float, float, float]
    rotation_wxyz: tuple[float, float, float, float]


def transforms_from(msg: Any, schema_name: str) -> list[TransformSample]:
    if schema_name == "foxglove.FrameTransform":
        items = [msg]
    elif schema_name == "foxglove.FrameTransforms":
        items = list(msg.transforms)
    elif schema_name == "tf2_msgs/msg/TFMessage":
        out = []
        for ts in msg.transforms:
            t, r = ts.transform.translation, ts.transform.rotation
            out.append(TransformSample(str(ts.header.frame_id), str(ts.child_frame_id),
                                       _stamp_ns(ts.header.stamp), (t.x, t.y, t.z),
                                       (r.w, r.x, r.y, r.z)))
        return out
    else:
        raise DecodeError(f"unknown transform schema {schema_name!r} (known: {sorted(TF_SCHEMAS)})")
    out = []
    for ft in items:
        t, r = ft.translation, ft.rotation
        stamp = _stamp_ns(ft.timestamp) if ft.HasField("timestamp") else 0
        out.append(TransformSample(str(ft.parent_frame_id), str(ft.child_frame_id), stamp,
                                   (t.x, t.y, t.z), (r.w, r.x, r.y, r.z)))
    return out


def poses_from(msg: Any, schema_name: str, child: str) -> list[TransformSample]:
    """One pose message as a transform header.frame_id -> child (Odometry: its own
    child_frame_id when ``child`` is "")."""
    if schema_name == "foxglove.PoseInFrame":
        stamp = _stamp_ns(msg.timestamp) if msg.HasField("timestamp") else 0
        parent, pose = str(msg.frame_id), msg.pose
    elif schema_name in POSE_SCHEMAS:
        stamp, parent = _stamp_ns(msg.header.stamp), str(msg.header.frame_id)
        pose = msg.pose.pose if schema_name != "geometry_msgs/msg/PoseStamped" else msg.pose
        if schema_name == "nav_msgs/msg/Odometry" and not child:
            child = str(msg.child_frame_id)
    else:
        raise DecodeError(f"unknown pose schema {schema_name!r} (known: {sorted(POSE_SCHEMAS)})")
    if not parent or not child:
        raise DecodeError(f"pose message without a frame (frame_id {parent!r}, child {child!r})")
    p, q = pose.position, pose.orientation
    return [TransformSample(parent, child, stamp, (p.x, p.y, p.z), (q.w, q.x, q.y, q.z))]


@dataclass(frozen=True)
class BoxSample:
    """One annotated box as the log has it (its own frame, quaternion w, x, y, z)."""

    track_id: str
    category: str
    frame_id: str
    stamp_ns: int  # 0 when the message carries none
    center_m: tuple[float, float, float]
    rotation_wxyz: tuple[float, float, float, float]
    size_lwh_m: tuple[float, float, float]
    num_lidar_pts: int  # -1 when unknown


def boxes_from(msg: Any, schema_name: str, category_key: str) -> list[BoxSample]:
    out: list[BoxSample] = []
    if schema_name == "foxglove.SceneUpdate":
        for ent in msg.entities:
            meta = {kv.key: kv.value for kv in ent.metadata}
            stamp = _stamp_ns(ent.timestamp) if ent.HasField("timestamp") else 0
            try:
                npts = int(meta.get("num_lidar_pts", -1))
            except ValueError:
                npts = -1
            for cube in ent.cubes:
                p, q, s = cube.pose.position, cube.pose.orientation, cube.size
                out.append(BoxSample(str(ent.id), meta.get(category_key, ""), str(ent.frame_id),
                                     stamp, (p.x, p.y, p.z), (q.w, q.x, q.y, q.z), (s.x, s.y, s.z),
                                     npts))
        return out
    if schema_name == "visualization_msgs/msg/MarkerArray":
        for m in msg.markers:
            if int(m.type) != _MARKER_CUBE or int(m.action) != _MARKER_ADD:
                continue
            p, q, s = m.pose.position, m.pose.orientation, m.scale
            track = str(m.text) if getattr(m, "text", "") else f"{m.ns}/{m.id}"
            out.append(BoxSample(track, str(m.ns), str(m.header.frame_id), _stamp_ns(m.header.stamp),
                                 (p.x, p.y, p.z), (q.w, q.x, q.y, q.z), (s.x, s.y, s.z), -1))
        return out
    raise DecodeError(f"unknown annotation schema {schema_name!r} (known: {sorted(BOX_SCHEMAS)})")
