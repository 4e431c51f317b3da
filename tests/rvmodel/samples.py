"""Factories of contract-conforming samples for model / loss / target tests.

``make_sample`` builds a small scene (ground ring + moving box-shaped cars), projects every
sweep with the real ``rvdata.projection.project`` and labels the current sweep's cells by
the t=0 boxes, so geometry, labels and boxes agree. The ego is static (every pose is the
identity) and warp/current indices link a cell to the same cell of the earlier sweep when
both hold a point: plausible, not what rvdata.range_view computes. Derived keys (offsets,
current-frame channels, valid) come from ``rvdata.derive`` so the cache writer accepts the
samples as they are. ``write_cache`` stores such samples as a real rvcache (zarr parts +
manifest) with the cache engineer's writer.
"""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np

from rvdata.contract import check_sample
from rvdata.derive import derive_sample, split_sample
from rvdata.sensors import SensorSpec

SPEC = SensorSpec("test16", tuple(np.linspace(2.0, -24.0, 16)), width=128)
K, T = 5, 6


def _box_surface(rng: np.random.Generator, box: np.ndarray, n: int) -> np.ndarray:
    """n points on the vertical faces of box (x, y, z, l, w, h, yaw): (n, 3)."""
    x, y, z, length, w, h, yaw = box
    side = rng.integers(0, 4, n)
    u = rng.uniform(-0.5, 0.5, n)
    local = np.where(side[:, None] < 2,
                     np.stack([u * length, np.where(side == 0, 0.5, -0.5) * w], 1),
                     np.stack([np.where(side == 2, 0.5, -0.5) * length, u * w], 1))
    c, s = np.cos(yaw), np.sin(yaw)
    xy = local @ np.array([[c, s], [-s, c]]) + [x, y]
    return np.column_stack([xy, z + rng.uniform(-h / 2, h / 2, n)])


def _in_box(p: np.ndarray, box: np.ndarray) -> np.ndarray:
    x, y, z, length, w, h, yaw = box
    d = p[:, :2] - [x, y]
    c, s = np.cos(-yaw), np.sin(-yaw)
    lx, ly = c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]
    return (np.abs(lx) <= length / 2 + 0.05) & (np.abs(ly) <= w / 2 + 0.05) & (np.abs(p[:, 2] - z) <= h / 2 + 0.05)


def make_sample(seed: int = 0, num_objects: int = 2, spec: SensorSpec = SPEC,
                max_speed_mps: float = 6.0) -> dict[str, np.ndarray]:
    from rvdata.projection import project

    rng = np.random.default_rng(seed)
    H, W = spec.shape
    # Objects: position, heading, speed; boxes at t = 0..T (0.5 s) and at the K sweep times.
    bearing = rng.uniform(-np.pi, np.pi, num_objects)
    dist = rng.uniform(6.0, 18.0, num_objects)
    yaw0 = rng.uniform(-np.pi, np.pi, num_objects)
    speed = rng.uniform(0.0, max_speed_mps, num_objects)
    size = np.column_stack([rng.uniform(3.8, 5.0, num_objects), rng.uniform(1.7, 2.1, num_objects),
                            rng.uniform(1.4, 1.8, num_objects)])

    def box_at(j: int, t_s: float) -> np.ndarray:
        c = np.array([dist[j] * np.cos(bearing[j]), dist[j] * np.sin(bearing[j])])
        c = c + speed[j] * t_s * np.array([np.cos(yaw0[j]), np.sin(yaw0[j])])
        return np.array([c[0], c[1], -1.7 + size[j, 2] / 2, *size[j], yaw0[j]])

    ground_r = rng.uniform(3.0, 40.0, 4000)
    ground_a = rng.uniform(-np.pi, np.pi, 4000)
    ground = np.column_stack([ground_r * np.cos(ground_a), ground_r * np.sin(ground_a),
                              np.full(4000, -1.7)])
    features = np.zeros((K, 6, H, W), np.float32)
    valid = np.zeros((K, H, W), bool)
    point_index = np.full((K, H, W), -1, np.int32)
    for k in range(K):
        t_s = -0.1 * (K - 1 - k)
        pts = np.concatenate([ground] + [_box_surface(rng, box_at(j, t_s), 600) for j in range(num_objects)])
        ri = project(pts, spec)
        v = ri.valid
        valid[k], point_index[k] = v, ri.point_index
        inten = rng.uniform(0, 100, len(pts))
        features[k, 0] = np.where(v, ri.range_m, 0)
        features[k, 1] = np.where(v, ri.azimuth_rad, 0)
        features[k, 2] = np.where(v, inten[np.maximum(ri.point_index, 0)], 0)
        features[k, 3], features[k, 4] = features[k, 0], features[k, 1]  # static ego
        features[k, 5] = np.where(v, ri.elevation_rad, 0)
        if k == K - 1:
            cur_pts = pts[np.maximum(ri.point_index, 0)].reshape(H, W, 3)
    flat = np.arange(H * W, dtype=np.int32).reshape(H, W)
    link = np.stack([np.where(valid[k] & valid[k + 1], flat, -1) for k in range(K - 1)]).astype(np.int32)
    cur_link = np.stack([np.where(valid[k] & valid[K - 1], flat, -1) for k in range(K - 1)]).astype(np.int32)
    boxes = np.stack([np.stack([box_at(j, 0.5 * t) for t in range(T + 1)]) for j in range(num_objects)]
                     ).astype(np.float32).reshape(num_objects, T + 1, 7)
    cell_instance = np.full((H, W), -1, np.int32)
    nump = np.zeros(num_objects, np.int32)
    cp = cur_pts.reshape(-1, 3)
    for j in range(num_objects):
        inside = _in_box(cp, boxes[j, 0].astype(np.float64)) & valid[K - 1].reshape(-1)
        cell_instance.reshape(-1)[inside] = j
        nump[j] = inside.sum()
    sample = {
        "features": features,
        "valid": valid,
        "point_index": point_index,
        "warp_index": link,
        "warp_offset": np.zeros((K - 1, 3, H, W), np.float32),
        "current_index": cur_link,
        "current_offset": np.zeros((K - 1, 3, H, W), np.float32),
        "cell_class": (cell_instance >= 0).astype(np.uint8),
        "cell_instance": cell_instance,
        "boxes": boxes,
        "box_valid": np.ones((num_objects, T + 1), bool),
        "box_class": np.ones(num_objects, np.uint8),
        "box_id": np.array([f"obj{seed}-{j}" for j in range(num_objects)], dtype=object),
        "box_num_points": nump,
        "current_SE3_sensor": np.tile(np.eye(4), (K, 1, 1)),
        "sweep_timestamps_us": (np.arange(K, dtype=np.int64) * 100_000),
        "augmentation": np.zeros(4),
    }
    sample = derive_sample(split_sample(sample))
    check_sample(sample, K=K, H=H, W=W)
    return sample


def write_cache(root: Path | str, parts: dict[str, list[dict]], *,
                split_of: dict[str, str] | None = None, variants: int = 1,
                storage_options: dict | None = None) -> str:
    """A real rvcache at ``root``: part id -> samples (each stored ``variants`` times, variant
    v in the manifest; scene = part id). Returns the cache URL."""
    from rvdata.cache.manifest import write_manifest
    from rvdata.cache.spec import write_cache_metadata
    from rvdata.cache.writer import PartWriter

    url = str(root)
    write_cache_metadata(url, config={"num_sweeps": K}, sensor=SPEC, source="test", build_id="test",
                         storage_options=storage_options)
    infos = []
    for part, samples in parts.items():
        with PartWriter(url, part, sensor=SPEC, samples_per_shard=4,
                        storage_options=storage_options) as w:
            for i, smp in enumerate(samples):
                for v in range(variants):
                    w.append(smp, {
                        "sample_id": f"{part}-{i}-{v}", "scene": part, "log": part,
                        "split": (split_of or {}).get(part, "train"), "source": "test",
                        "source_frame_id": f"{part}-{i}", "timestamp_us": 100_000 * i,
                        "is_keyframe": i % 5 == 0, "variant": v, "ego_speed_mps": 0.0,
                    })
            infos.append(w.commit())
    write_manifest(url, infos, storage_options=storage_options)
    return url


def free_port() -> int:
    """A free TCP port on 127.0.0.1 (for a DDP rendezvous)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
