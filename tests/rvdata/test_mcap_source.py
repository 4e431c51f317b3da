"""rvdata.sources.mcap on hand-written MCAP logs whose every pose and point is known.

Logs are written with the real writers (Foxglove SDK, mcap-ros2-support), then planned and
read back. Notation: S sweeps at 20 Hz, N points per sweep.
"""

from __future__ import annotations

import pickle
import struct
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from rvdata.config import BuildConfig
from rvdata.errors import ConfigError, InputError
from rvdata.frames import assemble_frames
from rvdata.geometry import SE3, quat_from_yaw
from rvdata.sources import mcap_decode
from rvdata.sources.mcap import McapSourceConfig, plan_mcap, plan_mcap_file, read_mcap_sweep
from rvdata.sources.mcap_decode import PointFieldNames
from rvdata.sources.mcap_file import McapIndex
from rvdata.synth.mcap_writer import MARKERARRAY_MSGDEF, POINTCLOUD2_MSGDEF, TFMESSAGE_MSGDEF

T0_US = 1_600_000_000_000_000
DT_US = 50_000
EGO_SENSOR = SE3.from_quaternion(quat_from_yaw(-np.pi / 2), [0.94, 0.0, 1.84])
FOX = McapSourceConfig.defaults("foxglove")
ROS = McapSourceConfig.defaults("ros2")
CONFIG = BuildConfig()


def ego_pose(t_us: int) -> SE3:
    """A known trajectory: 8 m/s along a slow left turn (yaw 0.2 rad/s)."""
    t = (t_us - T0_US) * 1e-6
    yaw = 0.2 * t
    return SE3.from_quaternion(quat_from_yaw(yaw), [8.0 * t, 0.5 * t * t, 0.0])


def points_of(i: int, n: int = 300) -> np.ndarray:
    rng = np.random.default_rng(i)
    pts = rng.uniform(-30, 30, (n, 5)).astype(np.float32)
    pts[:, 3] = rng.integers(0, 255, n)
    pts[:, 4] = rng.integers(0, 32, n)
    return pts


def _ts(t_us: int):
    from foxglove.messages import Timestamp

    return Timestamp((t_us * 1000) // 10**9, (t_us * 1000) % 10**9)


def write_fox(path: Path, n: int = 30, *, tf_every: int = 1, tf_until: int | None = None,
              tf_skip: range = range(0), latency_us: int = 0,
              sensor_tf: bool = True, fields: list | None = None, stride: int = 20,
              data_of=None, boxes: dict[int, list] | None = None, lidar_kind: str = "pointcloud",
              compression: bool = True, chunk_size: int = 8 * 1024) -> list[int]:
    """A Foxglove log; returns the sweep times (µs). data_of(i) -> bytes overrides the points."""
    import foxglove
    import foxglove.messages as m
    from foxglove.channels import (
        FrameTransformChannel,
        PointCloudChannel,
        RawImageChannel,
        SceneUpdateChannel,
    )
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    ctx = foxglove.Context()
    opts = MCAPWriteOptions(compression=MCAPCompression.Zstd if compression else None,
                            chunk_size=chunk_size, compression_threads=0)
    if fields is None:
        fields = [m.PackedElementField(name=c, offset=4 * k, type=m.PackedElementFieldNumericType.Float32)
                  for k, c in enumerate(("x", "y", "z", "intensity", "ring"))]
    times = [T0_US + i * DT_US for i in range(n)]
    with foxglove.open_mcap(path, allow_overwrite=True, context=ctx, writer_options=opts):
        pc = (PointCloudChannel if lidar_kind == "pointcloud" else RawImageChannel)("/lidar_top", context=ctx)
        tf = FrameTransformChannel("/tf", context=ctx)
        su = SceneUpdateChannel("/markers/annotations", context=ctx)
        for i, t in enumerate(times):
            t_ns = t * 1000
            if i % tf_every == 0 and (tf_until is None or i <= tf_until) and i not in tf_skip:
                for parent, child, pose in (("map", "base_link", ego_pose(t)),
                                            ("base_link", "lidar_top", EGO_SENSOR)):
                    if child == "lidar_top" and not sensor_tf:
                        continue
                    w, x, y, z = pose.to_quaternion()
                    tr = pose.translation
                    tf.log(m.FrameTransform(timestamp=_ts(t), parent_frame_id=parent, child_frame_id=child,
                                            translation=m.Vector3(x=tr[0], y=tr[1], z=tr[2]),
                                            rotation=m.Quaternion(x=x, y=y, z=z, w=w)), log_time=t_ns)
            if boxes and i in boxes:
                ents = []
                for eid, frame, center, yaw, size, cat in boxes[i]:
                    q = quat_from_yaw(yaw)
                    ents.append(m.SceneEntity(
                        timestamp=_ts(t), frame_id=frame, id=eid,
                        metadata=[m.KeyValuePair(key="category", value=cat)],
                        cubes=[m.CubePrimitive(
                            pose=m.Pose(position=m.Vector3(x=center[0], y=center[1], z=center[2]),
                                        orientation=m.Quaternion(x=q[1], y=q[2], z=q[3], w=q[0])),
                            size=m.Vector3(x=size[0], y=size[1], z=size[2]))]))
                su.log(m.SceneUpdate(entities=ents), log_time=t_ns)
            data = data_of(i) if data_of is not None else points_of(i).tobytes()
            if lidar_kind == "pointcloud":
                pc.log(m.PointCloud(timestamp=_ts(t), frame_id="lidar_top", point_stride=stride,
                                    fields=fields, data=data), log_time=t_ns + latency_us * 1000)
            else:
                pc.log(m.RawImage(timestamp=_ts(t), frame_id="lidar_top", width=1, height=1,
                                  encoding="mono8", step=1, data=b"\0"), log_time=t_ns)
    return times


def write_ros(path: Path, n: int = 20, *, fields: list | None = None, point_step: int = 20,
              data_of=None, height: int = 1, width_of=None, row_step_of=None,
              big_endian: bool = False, markers: dict[int, list] | None = None,
              latency_us: int = 0) -> list[int]:
    from mcap_ros2.writer import Writer

    times = [T0_US + i * DT_US for i in range(n)]
    if fields is None:
        fields = [{"name": c, "offset": 4 * k, "datatype": 7, "count": 1}
                  for k, c in enumerate(("x", "y", "z", "intensity", "ring"))]

    def header(t: int, frame: str) -> dict:
        return {"stamp": {"sec": (t * 1000) // 10**9, "nanosec": (t * 1000) % 10**9}, "frame_id": frame}

    def tf(pose: SE3) -> dict:
        w, x, y, z = pose.to_quaternion()
        tr = pose.translation
        return {"translation": {"x": tr[0], "y": tr[1], "z": tr[2]},
                "rotation": {"x": x, "y": y, "z": z, "w": w}}

    with open(path, "wb") as f:
        w = Writer(f, chunk_size=8 * 1024)
        pc_s = w.register_msgdef("sensor_msgs/msg/PointCloud2", POINTCLOUD2_MSGDEF)
        tf_s = w.register_msgdef("tf2_msgs/msg/TFMessage", TFMESSAGE_MSGDEF)
        mk_s = w.register_msgdef("visualization_msgs/msg/MarkerArray", MARKERARRAY_MSGDEF)
        w.write_message("/tf_static", tf_s, {"transforms": [
            {"header": header(times[0], "base_link"), "child_frame_id": "lidar_top",
             "transform": tf(EGO_SENSOR)}]}, log_time=times[0] * 1000)
        for i, t in enumerate(times):
            w.write_message("/tf", tf_s, {"transforms": [
                {"header": header(t, "map"), "child_frame_id": "base_link",
                 "transform": tf(ego_pose(t))}]}, log_time=t * 1000)
            if markers and i in markers:
                ms = []
                for k, (text, ns, center, yaw, size) in enumerate(markers[i]):
                    q = quat_from_yaw(yaw)
                    ms.append({"header": header(t, "map"), "ns": ns, "id": k, "type": 1, "action": 0,
                               "pose": {"position": dict(zip("xyz", center, strict=True)),
                                        "orientation": {"x": q[1], "y": q[2], "z": q[3], "w": q[0]}},
                               "scale": dict(zip("xyz", size, strict=True)),
                               "color": {"r": 1.0, "g": 0.0, "b": 0.0, "a": 1.0},
                               "lifetime": {"sec": 0, "nanosec": 0}, "frame_locked": False,
                               "points": [], "colors": [], "text": text, "mesh_resource": "",
                               "mesh_use_embedded_materials": False})
                w.write_message("/markers/annotations", mk_s, {"markers": ms}, log_time=t * 1000)
            data = data_of(i) if data_of is not None else points_of(i).tobytes()
            width = width_of(i) if width_of is not None else len(data) // point_step
            row_step = row_step_of(i) if row_step_of is not None else width * point_step
            w.write_message("/lidar_top", pc_s, {
                "header": header(t, "lidar_top"), "height": height, "width": width, "fields": fields,
                "is_bigendian": big_endian, "point_step": point_step, "row_step": row_step,
                "data": data, "is_dense": True}, log_time=(t + latency_us) * 1000)
        w.finish()
    return times


def expected_pose(t_us: int) -> np.ndarray:
    return ego_pose(t_us).compose(EGO_SENSOR).to_matrix()


# -- planning and reading ------------------------------------------------------------


@pytest.mark.parametrize("flavour", ["foxglove", "ros2"])
def test_plan_gives_exact_poses_times_and_points(tmp_path: Path, flavour: str) -> None:
    path = tmp_path / "log.mcap"
    times = (write_fox if flavour == "foxglove" else write_ros)(path)
    plan = plan_mcap_file(str(path), McapSourceConfig.defaults(flavour))  # type: ignore[arg-type]
    assert plan.source == f"mcap-{flavour}"
    assert plan.scene == "log"
    assert plan.num_sweeps == len(times)
    assert not plan.bad_sweeps
    np.testing.assert_array_equal(plan.timestamps_us, times)
    assert plan.sweep_tokens == tuple(str(t * 1000) for t in times)
    assert set(plan.sweep_paths) == {str(path)}
    for i, t in enumerate(times):
        np.testing.assert_allclose(plan.global_SE3_sensor[i], expected_pose(t), atol=1e-12)
    for i in (0, 7, len(times) - 1):
        np.testing.assert_array_equal(read_mcap_sweep(plan, i), points_of(i))
    assert len(pickle.dumps(plan)) < 20_000  # a few KB: offsets and the schema, no points
    assert plan.tracks == ()
    assert not plan.is_keyframe.any()


def test_planning_never_decodes_point_clouds(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "log.mcap"
    write_fox(path, boxes={0: [("a", "map", (5.0, 0.0, 1.0), 0.0, (4.0, 2.0, 1.5), "vehicle.car")]})
    decoded: list[str] = []
    real = mcap_decode.decoder_for

    def spy(name: str, *args: object) -> object:
        dec = real(name, *args)  # type: ignore[arg-type]

        def counted(buf: bytes) -> object:
            decoded.append(name)
            return dec(buf)

        return counted

    monkeypatch.setattr("rvdata.sources.mcap.decoder_for", spy)
    monkeypatch.setattr("rvdata.sources.mcap.points_from_cloud",
                        lambda *a: pytest.fail("the planner decoded a point cloud"))
    plan = plan_mcap_file(str(path), FOX)
    assert "foxglove.PointCloud" not in decoded
    assert decoded.count("foxglove.FrameTransform") == 2 * 30  # two per sweep
    assert decoded.count("foxglove.SceneUpdate") == 1
    assert len(plan.tracks) == 1


def test_ros2_planning_reads_stamps_not_clouds(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """With time_source = header_stamp only the stamp prefix of each cloud is read."""
    path = tmp_path / "log.mcap"
    write_ros(path, n=10)
    decoded: list[str] = []
    real = mcap_decode.decoder_for

    def spy(name: str, *args: object) -> object:
        dec = real(name, *args)  # type: ignore[arg-type]
        return lambda buf: (decoded.append(name), dec(buf))[1]

    monkeypatch.setattr("rvdata.sources.mcap.decoder_for", spy)
    monkeypatch.setattr("rvdata.sources.mcap.points_from_cloud",
                        lambda *a: pytest.fail("the planner decoded a point cloud"))
    plan = plan_mcap_file(str(path), ROS)
    assert ROS.time_source == "header_stamp"
    assert set(decoded) == {"tf2_msgs/msg/TFMessage"}
    assert plan.num_sweeps == 10


def test_tf_between_samples_is_lerp_slerp(tmp_path: Path) -> None:
    """/tf at 10 Hz, sweeps at 20 Hz: odd sweeps sit halfway between two ego poses."""
    path = tmp_path / "log.mcap"
    times = write_fox(path, n=21, tf_every=2)
    plan = plan_mcap_file(str(path), FOX)
    assert not plan.bad_sweeps
    for i in range(1, 20, 2):
        a, b = ego_pose(times[i - 1]), ego_pose(times[i + 1])
        mid_t = 0.5 * (a.translation + b.translation)  # lerp
        yaw_mid = 0.2 * (times[i] - T0_US) * 1e-6  # slerp of two yaw rotations = mean yaw
        want = SE3.from_quaternion(quat_from_yaw(yaw_mid), mid_t).compose(EGO_SENSOR).to_matrix()
        np.testing.assert_allclose(plan.global_SE3_sensor[i], want, atol=1e-12)
    # the true trajectory curves (y = 0.5 t^2): halfway lerp is off by a known amount
    off = plan.global_SE3_sensor[1][:3, 3] - expected_pose(times[1])[:3, 3]
    assert 1e-5 < abs(off[1]) < 1e-2


def test_extrapolation_within_tolerance_else_bad_sweep(tmp_path: Path) -> None:
    """Ego poses stop at sweep 10: sweep 11 is 50 ms past them (tolerance 50 ms), 12+ beyond."""
    path = tmp_path / "log.mcap"
    times = write_fox(path, n=16, tf_until=10)
    plan = plan_mcap_file(str(path), FOX)
    assert sorted(plan.bad_sweeps) == [12, 13, 14, 15]
    np.testing.assert_allclose(plan.global_SE3_sensor[11], expected_pose(times[10]), atol=1e-12)
    reason = plan.bad_sweeps[12]
    assert str(path) in reason
    assert "/lidar_top" in reason
    assert str(times[12] * 1000) in reason
    assert "extrapolation" in reason
    assert np.isnan(plan.global_SE3_sensor[12]).all()
    strict = plan_mcap_file(str(path), McapSourceConfig(max_extrapolation_s=0.01))
    assert sorted(strict.bad_sweeps) == [11, 12, 13, 14, 15]
    frames = list(assemble_frames(plan, CONFIG, read_sweep=read_mcap_sweep))
    assert frames
    assert all(max(f.sweep_indices) <= 11 for f in frames)


def test_gap_in_ego_poses_is_not_interpolated_across(tmp_path: Path) -> None:
    """No ego pose for sweeps 5..15 (0.6 s between neighbours > max_gap_s = 0.5 s)."""
    path = tmp_path / "log.mcap"
    times = write_fox(path, n=20, tf_skip=range(5, 16))
    plan = plan_mcap_file(str(path), FOX)
    assert sorted(plan.bad_sweeps) == list(range(5, 16))
    assert "gap" in plan.bad_sweeps[9]
    assert str(times[9] * 1000) in plan.bad_sweeps[9]
    lenient = plan_mcap_file(str(path), McapSourceConfig(max_gap_s=1.0))
    assert not lenient.bad_sweeps


def test_missing_transform_chain_is_an_input_error(tmp_path: Path) -> None:
    bad, good = tmp_path / "no_sensor_tf.mcap", tmp_path / "good.mcap"
    times = write_fox(bad, n=6, sensor_tf=False)
    write_fox(good, n=6)
    with pytest.raises(InputError) as e:
        plan_mcap_file(str(bad), FOX)
    msg = str(e.value)
    assert str(bad) in msg
    assert "/tf" in msg
    assert str(times[0] * 1000) in msg
    assert "lidar_top" in msg
    assert "map" in msg
    failures: list[InputError] = []
    plans = plan_mcap([bad, good], FOX, failures=failures)
    assert [p.scene for p in plans] == ["good"]
    assert len(failures) == 1
    assert failures[0].scene == "no_sensor_tf"
    assert failures[0].path == str(bad)
    with pytest.raises(InputError, match="1 MCAP file"):
        plan_mcap([bad, good], FOX)


def test_truncated_file_names_file_topic_and_time(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    write_fox(path, n=20)
    raw = path.read_bytes()
    index = McapIndex(str(path))
    cut = index.chunks[3].start_offset + 100  # inside chunk 3
    path.write_bytes(raw[:cut])
    with pytest.raises(InputError) as e:
        plan_mcap_file(str(path), FOX)
    msg = str(e.value)
    assert str(path) in msg
    assert "/lidar_top" in msg
    assert "truncated" in msg
    assert f"{index.chunks[2].end_time_ns} ns" in msg  # the last complete chunk
    path.write_bytes(raw[:5])
    with pytest.raises(InputError, match="not an MCAP file"):
        plan_mcap_file(str(path), FOX)


def _chunk_of_sweep(plan, i: int) -> int:
    return int(plan.sweep_locator["chunk_offsets"][i])


def test_bad_chunk_crc(tmp_path: Path) -> None:
    """A corrupted chunk: its sweeps become bad sweeps at planning; the rest converts."""
    path = tmp_path / "log.mcap"
    write_fox(path, n=20, compression=False)
    plan = plan_mcap_file(str(path), FOX)
    start = _chunk_of_sweep(plan, 10)
    raw = bytearray(path.read_bytes())
    raw[start + 9 + 32 + 4 + 8 + 40] ^= 0xFF  # a byte of the (uncompressed) records
    path.write_bytes(bytes(raw))
    bad_plan = plan_mcap_file(str(path), FOX)
    in_chunk = [i for i in range(20) if _chunk_of_sweep(plan, i) == start]
    assert 10 in in_chunk
    assert sorted(bad_plan.bad_sweeps) == in_chunk
    reason = bad_plan.bad_sweeps[10]
    assert "CRC" in reason
    assert str(path) in reason
    assert "log time" in reason
    # a worker that reads it anyway gets an InputError naming file, topic and time
    with pytest.raises(InputError, match="CRC") as e:
        read_mcap_sweep(plan, 10)
    assert str(path) in str(e.value)
    assert "/lidar_top" in str(e.value)
    np.testing.assert_array_equal(read_mcap_sweep(bad_plan, 0), points_of(0))


def test_corrupt_summary_is_an_input_error(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    write_fox(path, n=6)
    raw = bytearray(path.read_bytes())
    (summary_start,) = struct.unpack_from("<Q", raw, len(raw) - 37 + 9)
    raw[summary_start + 30] ^= 0x01
    path.write_bytes(bytes(raw))
    with pytest.raises(InputError, match=r"summary section .* fails its CRC") as e:
        plan_mcap_file(str(path), FOX)
    assert str(path) in str(e.value)


def test_corrupt_compressed_chunk_is_an_input_error(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    write_fox(path, n=10)
    plan = plan_mcap_file(str(path), FOX)
    start = _chunk_of_sweep(plan, 5)
    raw = bytearray(path.read_bytes())
    (clen,) = struct.unpack_from("<I", raw, start + 9 + 28)
    body = start + 9 + 32 + clen + 8
    raw[body + 200: body + 260] = b"\x55" * 60
    path.write_bytes(bytes(raw))
    with pytest.raises(InputError) as e:
        read_mcap_sweep(plan, 5)
    assert str(path) in str(e.value)
    assert "/lidar_top" in str(e.value)
    assert "log time" in str(e.value)


def _fox_fields(spec: list[tuple[str, int, int]]) -> list:
    import foxglove.messages as m

    types = {int(v.value): v for v in (getattr(m.PackedElementFieldNumericType, k) for k in
             ("Unknown", "Uint8", "Int8", "Uint16", "Int16", "Uint32", "Int32", "Float32", "Float64"))}
    return [m.PackedElementField(name=n, offset=o, type=types[t]) for n, o, t in spec]


def test_fields_by_name_offset_and_type_foxglove(tmp_path: Path) -> None:
    """A 32-byte point: float64 x, y, z at 8.., uint8 intensity at 0, uint16 ring at 2."""
    path = tmp_path / "log.mcap"
    dt = np.dtype({"names": ["intensity", "ring", "x", "y", "z"],
                   "formats": ["u1", "<u2", "<f8", "<f8", "<f8"],
                   "offsets": [0, 2, 8, 16, 24], "itemsize": 32})

    def data_of(i: int) -> bytes:
        p = points_of(i)
        rec = np.zeros(len(p), dt)
        for k, c in enumerate(("x", "y", "z", "intensity", "ring")):
            rec[c] = p[:, k]
        return rec.tobytes()

    write_fox(path, n=4, stride=32, data_of=data_of,
              fields=_fox_fields([("intensity", 0, 1), ("ring", 2, 3), ("x", 8, 8), ("y", 16, 8), ("z", 24, 8)]))
    plan = plan_mcap_file(str(path), FOX)
    np.testing.assert_array_equal(read_mcap_sweep(plan, 2), points_of(2))


def test_fields_ros2_big_endian_padded_rows(tmp_path: Path) -> None:
    """2 rows of 150 points, 4 padding bytes per row, big-endian, fields renamed and reordered."""
    path = tmp_path / "log.mcap"
    fields = [{"name": "ring", "offset": 0, "datatype": 4, "count": 1},  # uint16
              {"name": "i", "offset": 4, "datatype": 7, "count": 1},
              {"name": "x", "offset": 8, "datatype": 7, "count": 1},
              {"name": "y", "offset": 12, "datatype": 7, "count": 1},
              {"name": "z", "offset": 16, "datatype": 7, "count": 1}]
    dt = np.dtype({"names": ["ring", "i", "x", "y", "z"], "formats": [">u2", ">f4", ">f4", ">f4", ">f4"],
                   "offsets": [0, 4, 8, 12, 16], "itemsize": 24})

    def data_of(i: int) -> bytes:
        p = points_of(i)
        rec = np.zeros(len(p), dt)
        for c, k in (("x", 0), ("y", 1), ("z", 2), ("i", 3), ("ring", 4)):
            rec[c] = p[:, k]
        rows = rec.tobytes()
        half = len(rows) // 2
        return rows[:half] + b"PADS" + rows[half:] + b"PADS"

    write_ros(path, n=3, fields=fields, point_step=24, data_of=data_of, height=2,
              width_of=lambda i: 150, row_step_of=lambda i: 150 * 24 + 4, big_endian=True)
    cfg = McapSourceConfig(flavour="ros2", tf_static_topic="/tf_static",
                           fields=PointFieldNames(intensity="i"))
    plan = plan_mcap_file(str(path), cfg)
    np.testing.assert_array_equal(read_mcap_sweep(plan, 1), points_of(1))


def test_unknown_point_layout_is_an_input_error(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    times = write_fox(path, n=4, stride=16, data_of=lambda i: points_of(i)[:, :4].tobytes(),
                      fields=_fox_fields([("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7)]))
    # the laser field is optional: a cloud without it has no laser (ring NaN)
    for config in (FOX, McapSourceConfig(fields=PointFieldNames(ring=""))):
        got = read_mcap_sweep(plan_mcap_file(str(path), config), 2)
        np.testing.assert_array_equal(got[:, :4], points_of(2)[:, :4])
        assert np.isnan(got[:, 4]).all()
    with pytest.raises(InputError) as e:  # a configured x / y / z / intensity field is not
        read_mcap_sweep(plan_mcap_file(str(path), McapSourceConfig(fields=PointFieldNames(intensity="i"))), 2)
    msg = str(e.value)
    assert str(path) in msg
    assert "/lidar_top" in msg
    assert str(times[2] * 1000) in msg
    assert "no field 'i'" in msg
    assert "stride 16" in msg
    # a field whose numeric type is unknown, and data that is not whole points
    write_fox(path, n=2, fields=_fox_fields([("x", 0, 0), ("y", 4, 7), ("z", 8, 7),
                                              ("intensity", 12, 7), ("ring", 16, 7)]))
    with pytest.raises(InputError, match="numeric type 0"):
        read_mcap_sweep(plan_mcap_file(str(path), FOX), 0)
    write_fox(path, n=2, data_of=lambda i: points_of(i).tobytes()[:-3])
    with pytest.raises(InputError, match="not a whole number"):
        read_mcap_sweep(plan_mcap_file(str(path), FOX), 1)


def test_unknown_schema_and_missing_topic(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    write_fox(path, n=3, lidar_kind="image")
    with pytest.raises(InputError, match=r"unknown point cloud schema .foxglove\.RawImage.") as e:
        plan_mcap_file(str(path), FOX)
    assert f"log time {T0_US * 1000} ns" in str(e.value)
    assert str(path) in str(e.value)
    assert "/lidar_top" in str(e.value)
    with pytest.raises(InputError, match="no such topic"):
        plan_mcap_file(str(path), McapSourceConfig(lidar_topic="/velodyne_points"))
    write_fox(path, n=3)
    with pytest.raises(InputError, match=r"ros2 log|foxglove log"):
        plan_mcap_file(str(path), ROS)
    # annotations on a topic whose schema holds no boxes
    with pytest.raises(InputError, match=r"topic /tf: unknown schema 'foxglove\.FrameTransform'") as e:
        plan_mcap_file(str(path), McapSourceConfig(annotation_topic="/tf"))
    assert f"log time {T0_US * 1000} ns" in str(e.value)


def test_sceneupdate_tracks_in_map_frame(tmp_path: Path) -> None:
    """Boxes in map and in base_link; category through category_map; entity id = track id."""
    path = tmp_path / "log.mcap"
    boxes = {0: [("car1", "map", (10.0, 2.0, 1.0), 0.3, (4.5, 1.9, 1.6), "car"),
                 ("bike", "base_link", (5.0, -2.0, 0.8), 0.0, (1.8, 0.6, 1.4), "vehicle.bicycle")],
             10: [("car1", "map", (12.0, 2.5, 1.0), 0.35, (4.6, 1.9, 1.6), "car")]}
    times = write_fox(path, n=11, boxes=boxes)
    cfg = McapSourceConfig(category_map={"car": "vehicle.car"})
    plan = plan_mcap_file(str(path), cfg)
    tracks = {t.track_id: t for t in plan.tracks}
    assert set(tracks) == {"car1", "bike"}
    car = tracks["car1"]
    assert car.category == "vehicle.car"
    np.testing.assert_array_equal(car.times_us, [times[0], times[10]])
    np.testing.assert_allclose(car.centers_global_m, [[10, 2, 1], [12, 2.5, 1]])
    np.testing.assert_allclose(car.sizes_lwh_m[1], [4.6, 1.9, 1.6])
    np.testing.assert_allclose(np.abs(car.rotations_global_wxyz[1] @ quat_from_yaw(0.35)), 1.0)
    bike = tracks["bike"]  # base_link at t0 = ego_pose(t0) = identity
    g = ego_pose(times[0])
    np.testing.assert_allclose(bike.centers_global_m[0], g.transform_points([[5.0, -2.0, 0.8]])[0])
    assert plan.is_keyframe.nonzero()[0].tolist() == [0, 10]
    frames = list(assemble_frames(plan, CONFIG, read_sweep=read_mcap_sweep))
    kf = [f for f in frames if f.is_keyframe]
    assert [f.timestamp_us for f in kf] == [times[10]]  # sweep 0 has no history
    assert list(kf[0].labels.box_id) == ["car1"]  # the bicycle is not in the class map


def test_marker_array_tracks(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    markers = {0: [("abcd1234", "vehicle.car", (10.0, 2.0, 1.0), 0.3, (4.5, 1.9, 1.6))],
               4: [("abcd1234", "vehicle.car", (11.0, 2.0, 1.0), 0.3, (4.5, 1.9, 1.6)),
                   ("", "vehicle.truck", (30.0, 2.0, 1.5), 0.0, (8.0, 2.5, 3.0))]}
    write_ros(path, n=6, markers=markers)
    plan = plan_mcap_file(str(path), ROS)
    tracks = {t.track_id: t for t in plan.tracks}
    assert set(tracks) == {"abcd1234", "vehicle.truck/1"}  # text, else ns/id
    assert tracks["abcd1234"].category == "vehicle.car"
    assert len(tracks["abcd1234"].times_us) == 2
    np.testing.assert_allclose(tracks["vehicle.truck/1"].sizes_lwh_m, [[8.0, 2.5, 3.0]])


def test_log_without_annotations_gives_empty_labels(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    times = write_fox(path, n=30)
    plan = plan_mcap_file(str(path), FOX)
    frames = list(assemble_frames(plan, CONFIG, read_sweep=read_mcap_sweep))
    # anchored at the first sweep: frames every 0.1 s from sweep 8 (0.4 s of history) on
    assert [f.timestamp_us for f in frames] == times[8::2]
    assert all(f.labels.num_objects == 0 for f in frames)
    assert frames[0].source_frame_id == str(times[8] * 1000)


def test_shipped_configs_and_bad_keys(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[2] / "pipelines" / "configs"
    assert McapSourceConfig.from_toml(root / "mcap-foxglove.toml") == FOX
    assert McapSourceConfig.from_toml(root / "mcap-ros2.toml") == ROS
    assert BuildConfig.from_toml(root / "mcap-ros2.toml") == BuildConfig.from_toml(root / "nuscenes.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text('[mcap]\nlidar_topik = "/x"\n')
    with pytest.raises(ConfigError, match="lidar_topik"):
        McapSourceConfig.from_toml(bad)
    with pytest.raises(ConfigError, match="flavour"):
        McapSourceConfig(flavour="bag")  # type: ignore[arg-type]


def test_plan_and_read_from_object_storage(tmp_path: Path, s3_server, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    """A log on an S3-compatible server (moto on 127.0.0.1), reached through fsspec."""
    monkeypatch.setenv("AWS_ENDPOINT_URL", s3_server.endpoint_url)
    path = tmp_path / "log.mcap"
    times = write_fox(path, n=8)
    url = s3_server.url("mcap", "log.mcap")
    s3_server.filesystem().put(str(path), url)
    (plan,) = plan_mcap([url], FOX)
    assert plan.sweep_paths[0] == url
    np.testing.assert_allclose(plan.global_SE3_sensor[3], expected_pose(times[3]), atol=1e-12)
    np.testing.assert_array_equal(read_mcap_sweep(plan, 6), points_of(6))


def test_long_log_sliced_into_scenes(tmp_path: Path) -> None:
    """A 3 s annotated log in 1 s slices: the whole log's frames minus the first 0.4 s of each."""
    path = tmp_path / "long.mcap"
    box = [("car1", "map", (15.0, 3.0, 1.0), 0.0, (4.5, 1.9, 1.6), "vehicle.car")]
    times = write_fox(path, n=61, boxes={i: box for i in range(0, 61, 10)})
    whole = plan_mcap_file(str(path), FOX)
    plans = plan_mcap([path], McapSourceConfig(slice_s=1.0))
    assert [p.scene for p in plans] == ["long.000", "long.001", "long.002", "long.003"]
    assert sum(p.num_sweeps for p in plans) == whole.num_sweeps
    assert plans[1].timestamps_us[0] == times[20]
    assert {p.log for p in plans} == {"long"}
    ref = {f.timestamp_us: f for f in assemble_frames(whole, CONFIG, read_sweep=read_mcap_sweep)}
    got = [f for p in plans for f in assemble_frames(p, CONFIG, read_sweep=read_mcap_sweep)]
    starts = [int(p.timestamps_us[0]) for p in plans]
    lost = {t for t in ref if any(s <= t < s + 400_000 for s in starts)}
    assert [f.timestamp_us for f in got] == sorted(set(ref) - lost)
    assert len(got) > 10
    for f in got:
        r = ref[f.timestamp_us]
        np.testing.assert_array_equal(f.points_sensor[-1], r.points_sensor[-1])
        np.testing.assert_array_equal(f.labels.boxes, r.labels.boxes)
        np.testing.assert_array_equal(f.labels.box_valid, r.labels.box_valid)


@pytest.mark.parametrize("flavour", ["foxglove", "ros2"])
def test_header_stamp_time_source(tmp_path: Path, flavour: str) -> None:
    """Clouds logged 37 ms after their stamp: poses at the stamp, tokens stay log times."""
    path = tmp_path / "log.mcap"
    latency_us = 37_000
    times = (write_fox if flavour == "foxglove" else write_ros)(path, n=12, latency_us=latency_us)
    stamped = McapSourceConfig(flavour=flavour, tf_static_topic="/tf_static" if flavour == "ros2" else "",  # type: ignore[arg-type]
                               time_source="header_stamp")
    plan = plan_mcap_file(str(path), stamped)
    np.testing.assert_array_equal(plan.timestamps_us, times)
    assert plan.sweep_tokens == tuple(str((t + latency_us) * 1000) for t in times)
    for i in (0, 5, 10):
        np.testing.assert_allclose(plan.global_SE3_sensor[i], expected_pose(times[i]), atol=1e-12)
    np.testing.assert_array_equal(read_mcap_sweep(plan, 4), points_of(4))
    by_log_time = plan_mcap_file(str(path), replace(stamped, time_source="log_time"))
    np.testing.assert_array_equal(by_log_time.timestamps_us, np.array(times) + latency_us)
    assert not by_log_time.bad_sweeps  # the last is 37 ms past the last ego pose: within 50 ms
    moved = np.linalg.norm(by_log_time.global_SE3_sensor[5][:3, 3] - plan.global_SE3_sensor[5][:3, 3])
    assert moved > 0.2  # 8 m/s x 37 ms: what the wrong clock would cost
