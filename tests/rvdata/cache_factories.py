"""Tiny contract-conformant samples (H x W = 4 x 16) for fast cache tests, made through derive_sample."""

from __future__ import annotations

from typing import Any

import numpy as np

from rvdata.derive import derive_sample
from rvdata.sensors import SensorSpec

TINY_SENSOR = SensorSpec(name="tiny4", elevations_deg=(6.0, 2.0, -2.0, -6.0), width=16)
K = 3


def make_sample(seed: int, *, num_objects: int = 2, H: int = 4, W: int = 16) -> dict[str, Any]:
    """A contract dict: random points in 70% of the cells, near-identity warps, M objects."""
    rng = np.random.default_rng(seed)
    P = H * W
    valid = rng.random((K, H, W)) < 0.7
    el = np.deg2rad(np.asarray(TINY_SENSOR.elevations_deg))[None, :, None]
    az = (-np.pi + (np.arange(W) + 0.5) * 2 * np.pi / W)[None, None, :]
    f32 = np.float32
    stored: dict[str, Any] = {
        "range_m": np.where(valid, 2 + 30 * rng.random((K, H, W)), 0).astype(f32),
        "azimuth_rad": np.where(valid, az + rng.normal(0, 1e-3, (K, H, W)), 0).astype(f32),
        "intensity": np.where(valid, rng.integers(0, 255, (K, H, W)), 0).astype(f32),
        "elevation_rad": np.where(valid, el + rng.normal(0, 1e-3, (K, H, W)), 0).astype(f32),
        "point_index": np.where(valid, np.arange(P).reshape(H, W), -1).astype(np.int32),
    }
    cells = np.arange(P).reshape(H, W)
    for key in ("warp_index", "current_index"):
        shifted = np.clip(cells + rng.integers(-1, 2, (K - 1, H, W)), 0, P - 1)
        stored[key] = np.where(rng.random((K - 1, H, W)) < 0.6, shifted, -1).astype(np.int32)
    M = num_objects
    stored["cell_class"] = rng.integers(0, 2, (H, W)).astype(np.uint8)
    stored["cell_instance"] = rng.integers(-1, M, (H, W)).astype(np.int32) if M else np.full((H, W), -1, np.int32)
    stored["boxes"] = rng.normal(size=(M, 7, 7)).astype(f32)
    stored["box_valid"] = rng.random((M, 7)) < 0.8
    stored["box_class"] = np.ones(M, np.uint8)
    ids = np.empty(M, dtype=object)
    ids[:] = [f"instance-{seed}-{i}-ü" for i in range(M)]
    stored["box_id"] = ids
    stored["box_num_points"] = rng.integers(0, 50, M).astype(np.int32)
    poses = np.tile(np.eye(4), (K, 1, 1))
    for k in range(K):
        th = 0.02 * (K - 1 - k)
        poses[k, :2, :2] = [[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]
        poses[k, 0, 3] = -0.8 * (K - 1 - k)
    stored["current_SE3_sensor"] = poses
    stored["sweep_timestamps_us"] = (1_600_000_000_000_000 + 100_000 * np.arange(K)).astype(np.int64)
    stored["augmentation"] = np.array([0.1, -0.2, 0.05, 0.3]) if seed % 2 else np.zeros(4)
    return {k: np.array(v, copy=True) for k, v in derive_sample(stored).items()}


def make_row(i: int, scene: str = "scene-a", variant: int = 0) -> dict[str, Any]:
    return {
        "sample_id": f"{scene}/{i}/{variant}", "scene": scene, "log": "log-1", "split": "train",
        "source": "nuscenes", "source_frame_id": f"token{i}", "timestamp_us": 1_600_000_000_000_000 + i,
        "is_keyframe": i % 5 == 0, "variant": variant, "ego_speed_mps": 3.5 + i,
    }


def assert_same_sample(got: dict[str, Any], want: dict[str, Any], where: str = "", *, max_ulp: int = 0) -> None:
    """Exactly the contract keys, dtypes, shapes and bytes (``max_ulp`` > 0: float arrays within
    that many units in the last place, for values derived on another CPU family)."""
    assert set(got) == set(want), where
    for k, w in want.items():
        g = got[k]
        assert isinstance(g, np.ndarray), (where, k)
        assert g.dtype == w.dtype, (where, k, g.dtype, w.dtype)
        assert g.shape == w.shape, (where, k, g.shape, w.shape)
        if w.dtype == object:
            assert [type(x) for x in g] == [str] * len(g), (where, k)
            assert list(g) == list(w), (where, k)
        elif max_ulp and w.dtype.kind == "f":
            np.testing.assert_array_max_ulp(g, w, maxulp=max_ulp)
        else:
            assert g.tobytes() == w.tobytes(), (where, k)
