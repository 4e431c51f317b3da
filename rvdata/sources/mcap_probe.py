"""What an MCAP log holds, and the `rvdata build mcap` command for it (`rvdata probe LOG`).

``probe_mcap(path)`` reads the summary, the index and a few point clouds (``sweeps``,
spread over the log), never the whole file:

* topics: schema and message count of each;
* each point cloud topic: its frame id, point fields (name, offset, type), organized or not
  (a PointCloud2 with height > 1: lasers x columns, as ouster-ros writes it), points and
  rings per sweep, the sweep rate (from the index's log times);
* frames and the pose chain: the /tf and /tf_static edges (parent -> child, static or
  dynamic, samples), the Odometry / PoseStamped topics with their frames, and the chain
  from each cloud's frame up to its root;
* the built-in profiles that fit: each ring's median elevation over its far points (range
  >= FAR_M, where the beams' origin offsets are below a hundredth of a degree) against
  every built-in profile with that many beams, in both ring orders; ranked by the mean
  absolute difference, with the ring order that fits;
* the sensor's own metadata where the log carries it (ouster-ros' /ouster/metadata, a
  std_msgs/msg/String JSON), fitted like the built-ins and saved on request;
* the build command for that log: topic, frame, pose source, sensor and K.

Notation: R: rings of a cloud, S: sweeps read.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rvdata.errors import InputError
from rvdata.sensors import PROFILES
from rvdata.sources.mcap_decode import (
    POINTCLOUD_SCHEMAS,
    POSE_SCHEMAS,
    TF_SCHEMAS,
    DecodeError,
    PointFieldNames,
    decoder_for,
    points_from_cloud,
    poses_from,
    transforms_from,
)
from rvdata.sources.mcap_file import McapIndex, message_at, open_binary, read_chunk

__all__ = ["CloudTopic", "ProbeReport", "ProfileFit", "format_probe", "probe_mcap"]

logger = logging.getLogger(__name__)

FAR_M = 5.0  # rings' elevations are measured on points at least this far ...
NEAR_M = 2.0  # ... or this far for a ring without such points
MAX_FITS = 3
LIDAR_CHILD = "(the lidar frame)"  # what a PoseStamped's pose is of, as the build reads it
_TYPE_NAMES = {"ros2": {1: "int8", 2: "uint8", 3: "int16", 4: "uint16", 5: "int32", 6: "uint32",
                        7: "float32", 8: "float64"},
               "foxglove": {1: "uint8", 2: "int8", 3: "uint16", 4: "int16", 5: "uint32",
                            6: "int32", 7: "float32", 8: "float64"}}


@dataclass(frozen=True)
class ProfileFit:
    """A built-in profile against a cloud's measured ring elevations."""

    name: str
    height: int
    width: int
    ring_order: str  # the order that fits the points ("lowest_first" / "highest_first")
    profile_ring_order: str  # what the profile says
    mean_abs_error_deg: float
    max_abs_error_deg: float
    fits: bool  # in that ring order, every measured ring passes the build's check (rvdata.rings)


@dataclass(frozen=True)
class CloudTopic:
    topic: str
    schema: str
    frame_id: str
    messages: int
    sweep_hz: float  # from the log times of the index; 0 with one message
    fields: tuple[str, ...]  # "name@offset:type"
    organized: bool  # height > 1 (lasers x columns)
    height: int  # 1 for an unorganized cloud
    width: int
    points_per_sweep: int  # median over the sweeps read
    returns_per_sweep: int  # ... finite points >= 1 m
    ring_field: str  # "" without one
    rings: int  # distinct rings in the sweeps read
    ring_elevations_deg: tuple[float, ...]  # (R,) median elevation of ring 0, 1, ...; NaN = none
    fits: tuple[ProfileFit, ...]  # best first


@dataclass(frozen=True)
class ProbeReport:
    path: str
    flavour: str
    duration_s: float
    topics: tuple[tuple[str, str, int], ...]  # (topic, schema, messages)
    clouds: tuple[CloudTopic, ...]
    tf_edges: tuple[tuple[str, str, bool, int], ...]  # (parent, child, static, samples)
    pose_topics: tuple[tuple[str, str, str, str, int], ...]  # (topic, schema, frame, child, n)
    chains: dict[str, tuple[str, ...]] = field(default_factory=dict)  # cloud frame -> up to root
    command: str = ""
    # the sensor's own calibration found in the log (ouster-ros' /ouster/metadata):
    # (topic, profile name, H, W, saved to ("" = not saved))
    sensor_metadata: tuple[tuple[str, str, int, int, str], ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _sample_positions(n: int, k: int) -> list[int]:
    return sorted({round(float(x)) for x in np.linspace(0, n - 1, min(n, k))}) if n else []


def _read_messages(index: McapIndex, cid: int, positions: list[int] | None = None
                   ) -> list[tuple[int, Any, str]]:
    """(log time, decoded message, schema name) of a channel's messages at these positions
    in time order (None: all)."""
    ch = index.channels[cid]
    schema = index.schemas.get(ch.schema_id)
    if schema is None:
        return []
    try:
        decode = decoder_for(schema.name, schema.encoding, ch.message_encoding, schema.data)
    except DecodeError as e:
        raise index.error(str(e), topic=ch.topic) from None
    out = []
    with open_binary(index.path) as f:
        entries = index.entries([cid], f)
        picks = range(len(entries.log_times_ns)) if positions is None else positions
        chunks: dict[int, bytes] = {}
        for j in picks:
            ci = int(entries.chunk_indices[j])
            if ci not in chunks:
                chunk = index.chunks[ci]
                chunks = {ci: read_chunk(f, index.path, chunk.start_offset, chunk.length,
                                         topic=ch.topic)}
            _, t, payload = message_at(chunks[ci], int(entries.offsets[j]))
            try:
                out.append((t, decode(payload), schema.name))
            except DecodeError as e:
                raise index.error(f"message at {t} ns: {e}", topic=ch.topic) from None
    return out


def ring_elevations(points: NDArray[np.float32], far_m: float = FAR_M
                    ) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """(N, 5) points -> rings present (R,) ascending and each one's median elevation (deg)
    over its points at least ``far_m`` away; a ring without such points (a steep beam that
    meets the ground nearer) over its points >= NEAR_M; NaN where it has none."""
    ring = points[:, 4]
    ok = np.isfinite(points).all(axis=1)
    xyz = points[ok, :3].astype(np.float64)
    ring = ring[ok].astype(np.int64)
    r = np.linalg.norm(xyz, axis=1)
    el = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    order = np.argsort(ring, kind="stable")
    rings, starts = np.unique(ring[order], return_index=True)
    med = np.full(len(rings), np.nan)
    for i, group in enumerate(np.split(order, starts[1:])):
        for floor in (far_m, NEAR_M):
            sel = group[r[group] >= floor]
            if len(sel):
                med[i] = float(np.median(el[sel]))
                break
    return rings, med


def fit_profiles(points: NDArray[np.float32], extra: dict[str, Any] | None = None
                 ) -> list[ProfileFit]:
    """Every built-in profile (and ``extra``: name -> SensorSpec) with max ring + 1 beams
    against (N, 5) points with rings: each ring's far points' median elevation, seen from the
    profile's beam origin (rvdata.rings.ring_elevations), against its row's elevation in
    either ring order; each profile in its better order, ranked by the mean absolute
    difference over the measured rings. It fits when the build's ring check
    (rvdata.rings.ring_agreement) passes in that order."""
    from dataclasses import replace

    from rvdata.rings import ring_agreement
    from rvdata.rings import ring_elevations as measured_elevations

    ring = np.asarray(points[:, 4], np.float64)
    if not np.isfinite(ring).any():
        return []
    h = int(np.nanmax(ring)) + 1
    fits = []
    for name, spec in [*sorted(PROFILES.items()), *sorted((extra or {}).items())]:
        if spec.height != h or spec.ring_order == "table":
            continue
        best = None
        for order in ("lowest_first", "highest_first"):
            as_order = replace(spec, ring_order=order)
            rings, el, _ = measured_elevations(points, ring, as_order)
            if not len(rings):
                continue
            table = np.asarray(spec.elevations_deg)[as_order.ring_to_row(rings)]
            err = np.abs(table - el)
            cand = (float(err.mean()), float(err.max()), order, as_order)
            if best is None or cand[:3] < best[:3]:
                best = cand
        if best is not None:
            ok = ring_agreement(best[3], points[:, :3], ring).ok
            fits.append(ProfileFit(name, spec.height, spec.width, best[2], spec.ring_order,
                                   round(best[0], 4), round(best[1], 4), ok))
    return sorted(fits, key=lambda f: (f.mean_abs_error_deg, f.name))


def _field_strings(msg: Any, family: str) -> tuple[str, ...]:
    names = _TYPE_NAMES[family]
    if family == "ros2":
        return tuple(f"{f.name}@{int(f.offset)}:{names.get(int(f.datatype), int(f.datatype))}"
                     + (f"x{int(f.count)}" if int(f.count) != 1 else "") for f in msg.fields)
    return tuple(f"{f.name}@{int(f.offset)}:{names.get(int(f.type), int(f.type))}" for f in msg.fields)


def _sensor_metadata(index: McapIndex) -> list[tuple[str, str, Any]]:
    """(topic, JSON text, SensorSpec) of each std_msgs/msg/String topic named *metadata whose
    first message is an Ouster metadata JSON (ouster-ros latches it on /ouster/metadata)."""
    from rvdata.errors import ConfigError
    from rvdata.sensor_files import profile_from_ouster_json

    out = []
    for cid, ch in sorted(index.channels.items()):
        schema = index.schemas.get(ch.schema_id)
        if schema is None or schema.name != "std_msgs/msg/String" or not ch.topic.endswith("metadata"):
            continue
        first = _read_messages(index, cid, [0]) if len(index.entries([cid]).log_times_ns) else []
        if not first:
            continue
        text = str(first[0][1].data)
        try:
            spec = profile_from_ouster_json(text, source=f"{index.path}: topic {ch.topic}",
                                            default_name=ch.topic.strip("/").replace("/", "_"))
        except ConfigError as e:
            logger.info("%s", e)
            continue
        out.append((ch.topic, text, spec))
    return out


def _cloud(index: McapIndex, cid: int, sweeps: int, extra: dict[str, Any] | None = None
           ) -> CloudTopic:
    ch = index.channels[cid]
    sname = index.schemas[ch.schema_id].name
    family = POINTCLOUD_SCHEMAS[sname]
    times = index.entries([cid]).log_times_ns
    n = len(times)
    hz = float(1e9 / np.median(np.diff(times))) if n > 1 and np.median(np.diff(times)) > 0 else 0.0
    msgs = _read_messages(index, cid, _sample_positions(n, sweeps))
    if not msgs:
        return CloudTopic(ch.topic, sname, "", n, hz, (), False, 0, 0, 0, 0, "", 0, (), ())
    msg = msgs[0][1]
    fields = _field_strings(msg, family)
    names = {f.split("@")[0] for f in fields}
    ring_field = "ring" if "ring" in names else ""
    height = int(msg.height) if family == "ros2" else 1
    width = int(msg.width) if family == "ros2" else 0
    cols = PointFieldNames(intensity="intensity" if "intensity" in names else "",
                           ring=ring_field)
    pts, counts, returns, frame = [], [], [], ""
    for _, m, _ in msgs:
        try:
            p, frame = points_from_cloud(m, family, cols)
        except DecodeError as e:
            raise index.error(str(e), topic=ch.topic) from None
        pts.append(p)
        counts.append(len(p))
        r = np.linalg.norm(p[:, :3], axis=1)
        returns.append(int(np.count_nonzero(np.isfinite(r) & (r >= 1.0))))
    if width == 0:
        width = int(np.median(counts))
    rings_present: NDArray[np.int64] = np.zeros(0, np.int64)
    elev: tuple[float, ...] = ()
    fits: tuple[ProfileFit, ...] = ()
    if ring_field:
        every = np.concatenate(pts)
        rings_present, med = ring_elevations(every)
        if len(rings_present) and rings_present.min() >= 0:
            full = np.full(int(rings_present.max()) + 1, np.nan)
            full[rings_present] = med
            elev = tuple(round(float(v), 4) for v in full)
            fits = tuple(fit_profiles(every, extra))
    return CloudTopic(ch.topic, sname, frame, n, round(hz, 3), fields, height > 1, height, width,
                      int(np.median(counts)), int(np.median(returns)), ring_field,
                      len(rings_present), elev, fits)


def _tf(index: McapIndex) -> tuple[list[tuple[str, str, bool, int]], dict[str, str]]:
    edges: dict[tuple[str, str], list[Any]] = {}
    for cid, ch in sorted(index.channels.items()):
        schema = index.schemas.get(ch.schema_id)
        if schema is None or schema.name not in TF_SCHEMAS:
            continue
        static = "static" in ch.topic
        for _, msg, sname in _read_messages(index, cid):
            for s in transforms_from(msg, sname):
                e = edges.setdefault((s.parent, s.child), [static, 0])
                e[0] = e[0] or static
                e[1] += 1
    out = [(p, c, bool(v[0] or v[1] == 1), int(v[1])) for (p, c), v in sorted(edges.items())]
    return out, {c: p for p, c, _, _ in out}


def _pose_topics(index: McapIndex) -> list[tuple[str, str, str, str, int]]:
    out = []
    for cid, ch in sorted(index.channels.items()):
        schema = index.schemas.get(ch.schema_id)
        if schema is None or schema.name not in POSE_SCHEMAS:
            continue
        count = len(index.entries([cid]).log_times_ns)
        first = _read_messages(index, cid, [0]) if count else []
        frame = child = ""
        if first:
            try:
                (s,) = poses_from(first[0][1], schema.name,
                                  "" if schema.name == "nav_msgs/msg/Odometry" else LIDAR_CHILD)
                frame, child = s.parent, s.child
            except DecodeError:
                pass
        out.append((ch.topic, schema.name, frame, child, count))
    return out


def _chain(frame: str, parents: dict[str, str]) -> tuple[str, ...]:
    out = [frame]
    while out[-1] in parents and parents[out[-1]] not in out:
        out.append(parents[out[-1]])
    return tuple(out)


def _command(path: str, cloud: CloudTopic, chain: tuple[str, ...], via: dict[str, str],
             from_log: dict[str, str]) -> str:
    """The build command; ``from_log``: profiles read from the log -> the file saved ("")."""
    parts = ["rvdata build mcap", f"--input {path}", f"--lidar-topic {cloud.topic}"]
    if cloud.frame_id:
        parts.append(f"--lidar-frame {cloud.frame_id}")
    fits = [f for f in cloud.fits if f.fits and f.ring_order == f.profile_ring_order]
    own = next((f for f in fits if f.name in from_log), None)  # the unit's own calibration first
    fit = own or next((f for f in fits if f.name not in from_log), None)
    if own is not None:
        parts.append(f"--sensor {from_log[own.name] or 'METADATA.json'}")
    else:
        parts.append(f"--sensor {fit.name}" if fit is not None
                     else "--sensor <profile or calibration file>")
    root = chain[-1] if len(chain) > 1 else ""
    if root:
        topic = next((via[f] for f in chain if f in via), None)
        if topic is not None:
            parts.append(f"--pose-topic {topic}")
        if root != "map":
            parts.append(f"--map-frame {root}")
    else:
        parts.append("--static-pose")
    k = 5  # the model's K, or what the log's span at the 10 Hz frame rate allows
    if cloud.sweep_hz > 0 and cloud.messages:
        span_s = (cloud.messages - 1) / cloud.sweep_hz
        k = int(max(2, min(5, np.floor(span_s * 10 + 0.25) + 1)))
    elif cloud.messages < 5:
        k = 2
    parts.append(f"--num-sweeps {k}")
    parts.append("--out CACHE")
    return " ".join(parts)


def probe_mcap(path: str, *, sweeps: int = 3, save_metadata: str | None = None) -> ProbeReport:
    """What the log at ``path`` holds (module docstring); InputError for a file that cannot
    be read (the same checks as planning: truncation, CRCs, unknown schemas).

    A log that carries its sensor's metadata JSON (ouster-ros' /ouster/metadata) has it
    fitted with the built-ins; ``save_metadata`` writes it to that file, which the build
    command then names as ``--sensor``."""
    import time

    t0 = time.perf_counter()
    index = McapIndex(path)
    counts = {cid: len(index.entries([cid]).log_times_ns) for cid in index.channels}
    topics = tuple((ch.topic, index.schemas[ch.schema_id].name if ch.schema_id in index.schemas
                    else "", counts[cid]) for cid, ch in sorted(index.channels.items(),
                                                                 key=lambda x: x[1].topic))
    cloud_ids = [cid for cid, ch in sorted(index.channels.items(), key=lambda x: x[1].topic)
                 if ch.schema_id in index.schemas
                 and index.schemas[ch.schema_id].name in POINTCLOUD_SCHEMAS]
    if not cloud_ids:
        raise InputError(f"no point cloud topic (schemas {sorted(POINTCLOUD_SCHEMAS)}); topics: "
                         f"{dict(index.topics())}", path=path)
    found = _sensor_metadata(index)
    saved = ""
    if found and save_metadata:
        from pathlib import Path

        Path(save_metadata).write_text(found[0][1])
        saved = str(save_metadata)
    metadata = tuple((topic, spec.name, spec.height, spec.width, saved if i == 0 else "")
                     for i, (topic, _, spec) in enumerate(found))
    extra = {spec.name: spec for _, _, spec in found}
    clouds = tuple(_cloud(index, cid, sweeps, extra) for cid in cloud_ids)
    families = {POINTCLOUD_SCHEMAS[c.schema] for c in clouds}
    edges, parents = _tf(index)
    poses = _pose_topics(index)
    best = max(clouds, key=lambda c: (c.messages, c.points_per_sweep))
    via: dict[str, str] = {}  # child frame -> the pose topic whose edge it is
    for topic, _, frame, child, _ in poses:  # a pose topic is an edge too (as the build sees it)
        child = best.frame_id if child == LIDAR_CHILD else child
        if frame and child and child not in parents:
            parents[child] = frame
            via[child] = topic
    chains = {c.frame_id: _chain(c.frame_id, parents) for c in clouds if c.frame_id}
    command = _command(path, best, chains.get(best.frame_id, (best.frame_id,)), via,
                       {spec.name: (saved if i == 0 else "") for i, (_, _, spec) in enumerate(found)})
    return ProbeReport(path, "/".join(sorted(families)), round(time.perf_counter() - t0, 3),
                       topics, clouds, tuple(edges), tuple(poses), chains, command, metadata)


def format_probe(report: ProbeReport) -> str:
    """The report as the lines `rvdata probe` prints."""
    lines = [f"{report.path}: {report.flavour} log"]
    lines.append("topics:")
    width = max(len(t) for t, _, _ in report.topics)
    for topic, schema, n in report.topics:
        lines.append(f"  {topic:<{width}}  {schema}  {n} messages")
    for c in report.clouds:
        shape = f"organized {c.height} x {c.width}" if c.organized else f"unorganized, width {c.width}"
        lines.append(f"point cloud {c.topic} ({c.schema}) in frame {c.frame_id!r}: {c.messages} "
                     f"sweeps at {c.sweep_hz:.2f} Hz, {shape}")
        lines.append(f"  fields: {', '.join(c.fields)}")
        lines.append(f"  per sweep: {c.points_per_sweep} points, {c.returns_per_sweep} returns "
                     f">= 1 m, {c.rings} rings" + ("" if c.ring_field else " (no ring field)"))
        if c.ring_elevations_deg:
            el = [v for v in c.ring_elevations_deg if np.isfinite(v)]
            lines.append(f"  ring 0 at {c.ring_elevations_deg[0]:+.2f} deg, ring "
                         f"{len(c.ring_elevations_deg) - 1} at {c.ring_elevations_deg[-1]:+.2f} deg "
                         f"(span {min(el):+.2f} .. {max(el):+.2f} deg, points >= {FAR_M:g} m)")
        if c.fits:
            lines.append("  profiles (mean / max |elevation error| over the rings):")
            for f in c.fits[:MAX_FITS]:
                note = "fits" if f.fits else "does not fit"
                if f.fits and f.ring_order != f.profile_ring_order:
                    note += (f", but with ring_order {f.ring_order} (the profile says "
                             f"{f.profile_ring_order}: use the vendor's calibration file)")
                lines.append(f"    {f.name:<12} {f.height} x {f.width}  {f.mean_abs_error_deg:.3f} / "
                             f"{f.max_abs_error_deg:.3f} deg, ring 0 = "
                             f"{'lowest' if f.ring_order == 'lowest_first' else 'top'} beam: {note}")
        elif c.ring_field:
            lines.append(f"  profiles: no built-in profile has {c.rings} beams (pass --sensor FILE)")
    lines.append("frames and poses:")
    if report.tf_edges:
        for parent, child, static, n in report.tf_edges:
            lines.append(f"  {parent} -> {child}: {'static' if static else 'dynamic'}, {n} samples")
    else:
        lines.append("  no /tf or /tf_static transforms")
    for topic, schema, frame, child, n in report.pose_topics:
        lines.append(f"  pose topic {topic} ({schema}): {frame} -> {child}, {n} messages")
    for frame, chain in report.chains.items():
        lines.append(f"  chain of {frame}: " + (" <- ".join(chain) if len(chain) > 1 else
                                                 "no pose (pass --static-pose or --pose-topic)"))
    for topic, name, h, w, saved in report.sensor_metadata:
        lines.append(f"sensor metadata on {topic}: {name}, {h} x {w}; "
                     + (f"saved to {saved}" if saved else
                        "save it with `rvdata probe LOG --save-metadata METADATA.json`"))
    lines.append("build it with:")
    lines.append(f"  {report.command}")
    return "\n".join(lines)
