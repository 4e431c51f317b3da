"""MCAP planner and sweep reader: Foxglove protobuf and ROS 2 CDR logs -> ScenePlan.

One MCAP file is one scene (or, with ``slice_s``, scenes of that many seconds: parts a
build can convert in parallel and resume one by one). ``plan_mcap`` (driver) reads each file's summary and index
(rvdata.sources.mcap_file), never a point cloud:

* sweeps: the lidar topic's messages from the MessageIndex records, sorted by time;
  ``timestamps_us = log_time_ns // 1000`` (``time_source = "header_stamp"``: the cloud's
  header stamp, read from the first bytes of each message, points untouched; the default
  of the ROS 2 config, as rosbag2 logs receive times), ``sweep_tokens`` = the log time in
  ns (str),
  ``sweep_paths`` = the file, ``sweep_locator`` = the chunk offset/length and the offset of
  each message inside its decompressed chunk, plus the schema to decode it with;
* poses: the /tf (and static) transforms, and the messages of ``pose_topic`` (Odometry /
  PoseStamped: edges frame_id -> pose_frame), are decoded (small) and chained at each
  sweep's time: ``global_SE3_sensor = map_SE3_lidar`` (rvdata.sources.mcap_tf: lerp + slerp
  between neighbours, extrapolation only within ``max_extrapolation_s``). A sweep without
  a pose goes to ``bad_sweeps`` with a reason naming file, topic and time, pose NaN.
  ``static_pose`` (a sensor standing still) replaces all of them with one static edge
  map -> lidar. A log with no pose source at all fails with one line naming the options;
* annotations (optional): SceneUpdate cube entities / MarkerArray CUBE markers, one Track
  per entity id (``track_id``), category from the metadata key (Foxglove) or the marker
  namespace (ROS 2), mapped through ``category_map``; boxes not in the map frame are
  moved there with the tf tree. A log without annotations plans with no tracks (its
  frames then have empty labels);
* keyframes: MCAP has none; when every annotation message time is a sweep time, those
  sweeps are flagged ``is_keyframe`` (the frame grid is anchored at the annotation times
  either way, DESIGN.md "Sweeps of a frame").

``read_mcap_sweep(plan, i)`` (worker) re-reads message i: one chunk read + CRC check,
decoded by the schema, fields by name/offset/type (rvdata.sources.mcap_decode). With the
build's sensor in the plan, a sweep that records rings has them checked against its points
(rvdata.rings: each ring's far points' median elevation against its row's): a wrong profile
or ring order fails the scene with one line naming the ring and both elevations.

Failures: a file that cannot be planned (truncated, no lidar topic, unknown schema, no
transform chain from the lidar frame to the map frame, message indexes that disagree with
the summary statistics or with the chunk they point into) is an
InputError naming the file, the topic and the log time; other files still plan (pass
``failures=[]``). A chunk with a bad CRC found while reading /tf makes its sweeps bad
sweeps; one found by the worker is an InputError for that scene.

Notation: S: sweeps of a log, n: annotations of one track.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rvdata.errors import InputError
from rvdata.geometry import matrix_to_quat, quat_multiply
from rvdata.plan import ScenePlan, Track
from rvdata.rings import ring_agreement
from rvdata.sensors import SensorSpec
from rvdata.sources.mcap_config import Flavour, McapSourceConfig, mcap_inputs, stem_of
from rvdata.sources.mcap_decode import (
    BOX_SCHEMAS,
    POINTCLOUD_SCHEMAS,
    POSE_SCHEMAS,
    TF_SCHEMAS,
    BoxSample,
    DecodeError,
    PointFieldNames,
    TransformSample,
    boxes_from,
    decoder_for,
    points_from_cloud,
    poses_from,
    stamp_reader_for,
    transforms_from,
)
from rvdata.sources.mcap_file import (
    ChunkCache,
    ChunkCRCError,
    IndexEntries,
    McapIndex,
    message_at,
    open_binary,
    read_chunk,
    time_str,
)
from rvdata.sources.mcap_tf import TfTree

__all__ = [
    "Flavour",
    "McapSourceConfig",
    "detect_flavour",
    "mcap_inputs",
    "plan_mcap",
    "plan_mcap_file",
    "read_mcap_sweep",
    "slice_plan",
]

logger = logging.getLogger(__name__)

def detect_flavour(path: str) -> Flavour:
    """"foxglove" or "ros2" from the point cloud schemas of a file's summary."""
    index = McapIndex(path)
    families = {POINTCLOUD_SCHEMAS[s.name] for s in index.schemas.values() if s.name in POINTCLOUD_SCHEMAS}
    if len(families) != 1:
        raise index.error(f"cannot tell the MCAP flavour: point cloud schemas {sorted(families)} "
                          f"(topics: {index.topics()}); pass the flavour explicitly")
    return families.pop()  # type: ignore[return-value]


def plan_mcap(
    inputs: Sequence[str | Path],
    config: McapSourceConfig | None = None,
    *,
    split: str | None = None,
    failures: list[InputError] | None = None,
    sensor: SensorSpec | None = None,
) -> list[ScenePlan]:
    """One ScenePlan per MCAP file (directories: their ``*.mcap``), in input order.

    Files that cannot be planned are collected in ``failures`` when given; without it,
    one InputError listing them is raised after planning all. ``sensor``: the build's
    profile, whose rings ``read_mcap_sweep`` checks against each sweep's points.
    """
    config = config if config is not None else McapSourceConfig()
    plans, errors = [], []
    for path in mcap_inputs(inputs):
        try:
            plan = plan_mcap_file(path, config, split=split, sensor=sensor)
            plans.extend(slice_plan(plan, config.slice_s, margin_s=config.slice_margin_s)
                         if config.slice_s > 0 else [plan])
        except InputError as e:  # name the scene (the file's stem) so builds report it
            err = InputError(str(e).removeprefix(f"{path}: "), path=path, scene=stem_of(path))
            logger.warning("%s", err)
            errors.append(err)
    if failures is not None:
        failures.extend(errors)
    elif errors:
        raise InputError(f"{len(errors)} MCAP file(s) cannot be planned (pass failures=[] to "
                         "keep the others): " + "; ".join(str(e) for e in errors))
    return plans


def slice_plan(plan: ScenePlan, seconds: float, *, margin_s: float = 4.5) -> list[ScenePlan]:
    """Cut a long log's plan into scenes of ``seconds`` each: "<scene>.000", "<scene>.001", ...

    Slice k holds the sweeps with t_first + k * seconds <= t < t_first + (k + 1) * seconds
    and the annotations within ``margin_s`` of it (for interpolation and future boxes).
    Slices flag no keyframes, so an annotated slice anchors its grid at the annotation
    times (those in the margin too) and keeps the grid of the whole log: it loses only the
    frames of its first (K - 1) / frame rate seconds, which lack history inside the slice.
    An unannotated slice anchors at its own first sweep.
    """
    ts = np.asarray(plan.timestamps_us, np.int64)
    if seconds <= 0 or len(ts) == 0:
        return [plan]
    step_us = round(seconds * 1e6)
    which = (ts - ts[0]) // step_us  # (S,) slice of each sweep
    out = []
    loc = plan.sweep_locator
    for k in np.unique(which):
        idx = np.flatnonzero(which == k)
        lo, hi = int(idx[0]), int(idx[-1]) + 1
        start, end = int(ts[0] + k * step_us), int(ts[0] + (k + 1) * step_us)
        tracks = []
        for t in plan.tracks:
            keep = (t.times_us >= start - margin_s * 1e6) & (t.times_us < end + margin_s * 1e6)
            if keep.any():
                tracks.append(Track(t.track_id, t.category, t.times_us[keep], t.centers_global_m[keep],
                                    t.rotations_global_wxyz[keep], t.sizes_lwh_m[keep],
                                    t.num_lidar_pts[keep]))
        sliced = {key: (v[lo:hi] if isinstance(v, np.ndarray) and v.shape[:1] == ts.shape else v)
                  for key, v in loc.items()}
        out.append(ScenePlan(
            scene=f"{plan.scene}.{int(k):03d}", log=plan.log, split=plan.split, source=plan.source,
            sweep_paths=plan.sweep_paths[lo:hi], sweep_tokens=plan.sweep_tokens[lo:hi],
            timestamps_us=ts[lo:hi].copy(), global_SE3_sensor=plan.global_SE3_sensor[lo:hi].copy(),
            is_keyframe=np.zeros(hi - lo, bool), tracks=tuple(tracks), sweep_locator=sliced,
            bad_sweeps={i - lo: r for i, r in plan.bad_sweeps.items() if lo <= i < hi},
        ))
    return out


def _lidar_channel(index: McapIndex, config: McapSourceConfig) -> tuple[int, Any]:
    ids = index.channel_ids(config.lidar_topic)
    if not ids:
        raise index.error(f"no such topic in the log; topics: {index.topics()}")
    if len(ids) > 1:
        raise index.error(f"{len(ids)} channels publish this topic; expected one")
    ch = index.channels[ids[0]]
    schema = index.schemas.get(ch.schema_id)
    name = schema.name if schema is not None else "<no schema>"
    family = POINTCLOUD_SCHEMAS.get(name)
    first = _first_time(index, ids[0])
    if schema is None or family is None:
        raise index.error(f"unknown point cloud schema {name!r} (encoding "
                          f"{schema.encoding if schema else '-'}) from {first}; "
                          f"known: {sorted(POINTCLOUD_SCHEMAS)}")
    if family != config.flavour:
        raise index.error(f"schema {name!r} is a {family} log but the config is for "
                          f"{config.flavour} (use pipelines/configs/mcap-{family}.toml)")
    try:  # builds the decoder from the schema (no message is decoded here)
        decoder_for(schema.name, schema.encoding, ch.message_encoding, schema.data)
    except DecodeError as e:
        raise index.error(f"{e} (messages from {first})") from None
    return ids[0], schema


def _first_time(index: McapIndex, channel_id: int) -> str:
    """'log time ...' of the channel's first message, from the index."""
    times = index.entries([channel_id]).log_times_ns
    return time_str(int(times[0])) if len(times) else "no message"


def _read_topics(index: McapIndex, topics: dict[str, str],
                 stamps: tuple[int, Callable[[Any], int]] | None = None,
                 ) -> tuple[dict[str, list[tuple[int, Any, str]]], dict[int, str]]:
    """Decode every message of these topics (role -> topic): role -> [(log time, msg, schema)].

    ``stamps`` = (channel id, stamp reader): also role "stamps" -> [(log time, (chunk,
    offset, header stamp ns), "")], reading only the stamp of those messages.
    Also returns the chunks whose CRC failed: chunk index -> reason.
    """
    by_channel: dict[int, str] = {}
    for role, topic in topics.items():
        if topic:
            for cid in index.channel_ids(topic):
                by_channel[cid] = role
    if stamps is not None:
        by_channel[stamps[0]] = "stamps"
    out: dict[str, list[tuple[int, Any, str]]] = defaultdict(list)
    bad_chunks: dict[int, str] = {}
    if not by_channel:
        return out, bad_chunks
    with open_binary(index.path) as f:
        entries = index.entries(sorted(by_channel), f)
        decoders: dict[int, Any] = {}
        for cid in by_channel:
            if by_channel[cid] == "stamps":
                decoders[cid] = (stamps[1], "")  # type: ignore[index]
                continue
            ch = index.channels[cid]
            schema = index.schemas.get(ch.schema_id)
            topic = ch.topic
            known = {"boxes": BOX_SCHEMAS, "pose": POSE_SCHEMAS}.get(by_channel[cid], TF_SCHEMAS)
            sel = entries.log_times_ns[entries.channel_ids == cid]
            first = time_str(int(sel[0])) if len(sel) else "no message"
            if schema is None or schema.name not in known:
                raise index.error(f"unknown schema {schema.name if schema else None!r} from "
                                  f"{first}; known: {sorted(known)}", topic=topic)
            try:
                decoders[cid] = (decoder_for(schema.name, schema.encoding, ch.message_encoding,
                                             schema.data), schema.name)
            except DecodeError as e:
                raise index.error(f"{e} (messages from {first})", topic=topic) from None
        for ci in np.unique(entries.chunk_indices):
            chunk = index.chunks[int(ci)]
            sel = np.flatnonzero(entries.chunk_indices == ci)
            try:
                data = read_chunk(f, index.path, chunk.start_offset, chunk.length,
                                  topic=index.channels[int(entries.channel_ids[sel[0]])].topic)
            except ChunkCRCError as e:
                bad_chunks[int(ci)] = str(e)
                logger.warning("%s", e)
                continue
            for j in sel:
                cid = int(entries.channel_ids[j])
                topic = index.channels[cid].topic
                t = int(entries.log_times_ns[j])
                try:
                    got_cid, log_time, payload = message_at(data, int(entries.offsets[j]))
                    if got_cid != cid or log_time != t:
                        raise DecodeError(f"index says channel {cid} at {t} ns, chunk has "
                                          f"channel {got_cid} at {log_time} ns")
                    decode, sname = decoders[cid]
                    if by_channel[cid] == "stamps":
                        out["stamps"].append((t, (int(ci), int(entries.offsets[j]), decode(payload)), ""))
                    else:
                        out[by_channel[cid]].append((t, decode(payload), sname))
                except (ValueError, DecodeError) as e:
                    raise index.error(f"message at {time_str(t)}: {e}", topic=topic) from None
    return out, bad_chunks


def _tracks(boxes: list[tuple[int, BoxSample]], tree: TfTree, config: McapSourceConfig,
            path: str) -> tuple[Track, ...]:
    groups: dict[str, list[tuple[int, BoxSample]]] = defaultdict(list)
    for t_ns, b in boxes:
        groups[b.track_id].append((t_ns, b))
    tracks = []
    dropped = 0
    for track_id in sorted(groups):
        items = sorted(groups[track_id], key=lambda x: x[0])
        times = np.array([t for t, _ in items], np.int64)
        if len(np.unique(times)) != len(times):
            raise InputError(f"topic {config.annotation_topic}: entity {track_id!r} has two boxes "
                             f"at one time ({time_str(int(times[np.argmax(np.diff(times) == 0)]))})",
                             path=path)
        centers = np.array([b.center_m for _, b in items], np.float64)
        rots = np.array([b.rotation_wxyz for _, b in items], np.float64)
        sizes = np.array([b.size_lwh_m for _, b in items], np.float64)
        keep = np.ones(len(items), bool)
        for frame in {b.frame_id for _, b in items if b.frame_id != config.map_frame}:
            sel = np.array([b.frame_id == frame for _, b in items])
            try:
                m, ok, _ = tree.lookup(config.map_frame, frame, times[sel],
                                       max_extrapolation_ns=round(config.max_extrapolation_s * 1e9),
                                       max_gap_ns=round(config.max_gap_s * 1e9))
            except LookupError as e:
                raise InputError(f"topic {config.annotation_topic}: boxes of {track_id!r}: {e}",
                                 path=path) from None
            idx = np.flatnonzero(sel)
            for i, mi, good in zip(idx, m, ok, strict=True):
                if not good:
                    keep[i] = False
                    continue
                centers[i] = mi[:3, :3] @ centers[i] + mi[:3, 3]
                rots[i] = quat_multiply(matrix_to_quat(mi[:3, :3]), rots[i])
        dropped += int(np.count_nonzero(~keep))
        if not keep.any():
            continue
        raw = items[int(np.flatnonzero(keep)[-1])][1].category
        tracks.append(Track(
            track_id=track_id,
            category=config.category_map.get(raw, raw),
            times_us=times[keep] // 1000,
            centers_global_m=centers[keep],
            rotations_global_wxyz=rots[keep] / np.linalg.norm(rots[keep], axis=1, keepdims=True),
            sizes_lwh_m=sizes[keep],
            num_lidar_pts=np.array([b.num_lidar_pts for _, b in items], np.int32)[keep],
        ))
    if dropped:
        logger.warning("%s: %d annotation boxes dropped: no transform to %s at their time",
                       path, dropped, config.map_frame)
    return tuple(tracks)


def plan_mcap_file(path: str, config: McapSourceConfig, *, split: str | None = None,
                   sensor: SensorSpec | None = None) -> ScenePlan:
    """The ScenePlan of one MCAP file; InputError (file, topic, time) when it cannot be.
    ``sensor`` (optional): the profile the sweeps' rings are checked against when read."""
    index = McapIndex(path, topic=config.lidar_topic)
    lidar_id, schema = _lidar_channel(index, config)
    sweeps = index.entries([lidar_id])
    if len(sweeps.log_times_ns) == 0:
        raise index.error("the lidar topic has no messages")
    counted = index.message_counts.get(lidar_id)
    if counted is not None and counted != len(sweeps.log_times_ns):
        raise index.error(f"the message indexes list {len(sweeps.log_times_ns)} messages, the "
                          f"summary statistics {counted} (from {time_str(int(sweeps.log_times_ns[0]))}); "
                          "reindex the file with `mcap recover`")
    static = config.static_SE3()
    roles = {"tf": config.tf_topic if static is None else "",
             "static": config.tf_static_topic if static is None else "",
             "pose": config.pose_topic, "boxes": config.annotation_topic}
    if config.pose_topic and not index.channel_ids(config.pose_topic):
        raise index.error(f"pose topic {config.pose_topic} is not in the log; pose topics: "
                          f"{_pose_topics(index) or 'none'}")
    stamp_reader = None
    if config.time_source == "header_stamp":
        try:
            stamp_reader = (lidar_id, stamp_reader_for(schema.name, schema.encoding, schema.data))
        except DecodeError as e:
            raise index.error(f"time_source = header_stamp: {e}") from None
    msgs, bad_chunks = _read_topics(index, roles, stamp_reader)
    log_ns = sweeps.log_times_ns
    if stamp_reader is not None:  # sweep time = the cloud's header stamp; sorted by it
        got = {(c, o): st for _, (c, o, st), _ in msgs.get("stamps", [])}
        sensor_ns = np.array([got.get((int(c), int(o)), 0) or int(t) for c, o, t in
                              zip(sweeps.chunk_indices, sweeps.offsets, log_ns, strict=True)], np.int64)
        order = np.argsort(sensor_ns, kind="stable")
        sweeps = IndexEntries(sensor_ns[order], sweeps.channel_ids[order],
                              sweeps.chunk_indices[order], sweeps.offsets[order])
        log_ns = log_ns[order]
    tree = _pose_tree(index, config, msgs, static)

    times_ns = sweeps.log_times_ns
    try:
        poses, ok, reasons = tree.lookup(
            config.map_frame, config.lidar_frame, times_ns,
            max_extrapolation_ns=round(config.max_extrapolation_s * 1e9),
            max_gap_ns=round(config.max_gap_s * 1e9))
    except LookupError as e:
        raise index.error(f"missing transform at {time_str(int(times_ns[0]))}: {e}",
                          topic=config.tf_topic) from None
    bad: dict[int, str] = {}
    for i in np.flatnonzero(~ok):
        bad[int(i)] = (f"{path}: topic {config.lidar_topic}: no pose at "
                       f"{time_str(int(times_ns[i]))}: {reasons[i]}")
    for i in np.flatnonzero(np.isin(sweeps.chunk_indices, list(bad_chunks))):
        bad[int(i)] = bad_chunks[int(sweeps.chunk_indices[i])]
        poses[i] = np.nan
    if bad:
        logger.warning("%s: %d of %d sweeps have no pose or sit in a corrupt chunk; first: %s",
                       path, len(bad), len(times_ns), next(iter(bad.values())))

    boxes: list[tuple[int, BoxSample]] = []
    box_times: set[int] = set()
    for t_ns, msg, sname in msgs.get("boxes", []):
        for b in boxes_from(msg, sname, config.category_key):
            boxes.append((b.stamp_ns or t_ns, b))
        box_times.add(t_ns)
    tracks = _tracks(boxes, tree, config, path)
    timestamps_us = times_ns // 1000
    is_kf = np.zeros(len(times_ns), bool)
    if box_times and box_times <= set(times_ns.tolist()):
        is_kf = np.isin(times_ns, list(box_times))

    meta = index.metadata.get("rvfuse", {})
    chunk_refs = [index.chunks[int(c)] for c in sweeps.chunk_indices]
    stem = stem_of(path)
    return ScenePlan(
        scene=meta.get("scene", stem),
        log=meta.get("log", stem),
        split=split or meta.get("split", config.split),
        source=config.source,  # type: ignore[arg-type]
        sweep_paths=(path,) * len(times_ns),
        sweep_tokens=tuple(str(int(t)) for t in log_ns),
        timestamps_us=timestamps_us.astype(np.int64),
        global_SE3_sensor=poses,
        is_keyframe=is_kf,
        tracks=tracks,
        sweep_locator={
            "topic": config.lidar_topic,
            "channel_id": lidar_id,
            "family": config.flavour,
            "schema_name": schema.name,
            "schema_encoding": schema.encoding,
            "message_encoding": index.channels[lidar_id].message_encoding,
            "schema_data": schema.data,
            "lidar_frame": config.lidar_frame,
            "fields": asdict(config.fields),
            "log_times_ns": log_ns.copy(),
            "chunk_offsets": np.array([c.start_offset for c in chunk_refs], np.int64),
            "chunk_lengths": np.array([c.length for c in chunk_refs], np.int64),
            "message_offsets": sweeps.offsets.copy(),
            "sensor": sensor.to_dict() if sensor is not None else None,
        },
        bad_sweeps=bad,
    )


def _pose_topics(index: McapIndex) -> list[str]:
    return sorted(t for t, sname in index.topics().items() if sname in POSE_SCHEMAS)


def _pose_tree(index: McapIndex, config: McapSourceConfig,
               msgs: dict[str, list[tuple[int, Any, str]]], static: NDArray[np.float64] | None
               ) -> TfTree:
    """The transform tree: /tf, /tf_static and the pose topic's edges, or the static pose."""
    if static is not None:
        q = matrix_to_quat(static[:3, :3])
        edge = TransformSample(config.map_frame, config.lidar_frame, 0,
                               tuple(float(v) for v in static[:3, 3]),  # type: ignore[arg-type]
                               tuple(float(v) for v in q))  # type: ignore[arg-type]
        return TfTree([], [edge])
    samples: dict[str, list[TransformSample]] = {"tf": [], "static": []}
    for role in ("tf", "static", "pose"):
        for t_ns, msg, sname in msgs.get(role, []):
            try:
                got = (transforms_from(msg, sname) if role != "pose" else
                       poses_from(msg, sname, config.pose_frame or (
                           "" if sname == "nav_msgs/msg/Odometry" else config.lidar_frame)))
            except DecodeError as e:
                raise index.error(f"message at {time_str(t_ns)}: {e}",
                                  topic=config.pose_topic if role == "pose" else None) from None
            for s in got:
                samples["static" if role == "static" else "tf"].append(
                    s if s.stamp_ns else TransformSample(s.parent, s.child, t_ns,
                                                         s.translation_m, s.rotation_wxyz))
    if not samples["tf"] and not samples["static"]:
        if config.pose_topic:
            raise index.error(f"no poses: pose topic {config.pose_topic} and {config.tf_topic} "
                              "have no messages", topic=config.pose_topic)
        others = _pose_topics(index)
        hint = (f"pass --pose-topic ({', '.join(others)} in this log holds poses) or "
                if others else "pass --pose-topic TOPIC (nav_msgs/msg/Odometry or "
                "geometry_msgs/msg/PoseStamped) or ")
        raise index.error(f"no poses: topic {config.tf_topic} has no messages (needed for "
                          f"{config.map_frame} -> {config.lidar_frame}); {hint}--static-pose "
                          "for a sensor standing still", topic=config.tf_topic)
    try:
        return TfTree(samples["tf"], samples["static"])
    except ValueError as e:
        raise index.error(str(e), topic=config.tf_topic) from None


_CHUNKS = ChunkCache()


def read_mcap_sweep(plan: ScenePlan, index: int) -> NDArray[np.float32]:
    """Sweep ``index`` of an MCAP plan -> (N, 5) float32 (x, y, z, intensity, ring).

    Pass as ``read_sweep=`` to ``rvdata.frames.assemble_frames``. InputError (file, topic,
    log time) for a truncated file, a bad CRC, a message that does not decode, a point
    layout without the configured fields, or a cloud in another frame than planned.
    """
    loc = plan.sweep_locator
    path = plan.sweep_paths[index]
    topic = str(loc["topic"])
    t_ns = int(loc["log_times_ns"][index])  # type: ignore[index]
    where = f"topic {topic}: message at {time_str(t_ns)}"
    data = _CHUNKS.get(path, int(loc["chunk_offsets"][index]),  # type: ignore[index]
                       int(loc["chunk_lengths"][index]), topic=topic)  # type: ignore[index]
    try:
        cid, log_time, payload = message_at(data, int(loc["message_offsets"][index]))  # type: ignore[index]
        if cid != loc["channel_id"] or log_time != t_ns:
            raise DecodeError(f"the chunk holds channel {cid} at {log_time} ns there: "
                              "the file changed since planning")
        decode = decoder_for(str(loc["schema_name"]), str(loc["schema_encoding"]),
                             str(loc["message_encoding"]), loc["schema_data"])  # type: ignore[arg-type]
        names = PointFieldNames(**loc["fields"])  # type: ignore[arg-type]
        points, frame_id = points_from_cloud(decode(payload), str(loc["family"]), names)
    except (ValueError, DecodeError) as e:
        raise InputError(f"{where}: {e}", path=path, scene=plan.scene) from None
    if frame_id and frame_id != loc["lidar_frame"]:
        raise InputError(f"{where}: point cloud is in frame {frame_id!r}, the plan's poses are "
                         f"for {loc['lidar_frame']!r} (set mcap.lidar_frame)",
                         path=path, scene=plan.scene)
    sensor = loc.get("sensor")
    if sensor is not None and np.isfinite(points[:, 4]).any():  # rings against the points
        agreement = ring_agreement(_spec_of(sensor), points[:, :3], points[:, 4])  # type: ignore[arg-type]
        if not agreement.ok:
            raise InputError(f"{where}: {agreement.describe()}", path=path, scene=plan.scene)
    return points


_SPECS: dict[str, SensorSpec] = {}


def _spec_of(d: dict[str, Any]) -> SensorSpec:
    """The SensorSpec of a plan's sensor dict (parsed once per process)."""
    import json

    key = json.dumps(d, sort_keys=True)
    spec = _SPECS.get(key)
    if spec is None:
        spec = _SPECS[key] = SensorSpec.from_dict(d)
    return spec
