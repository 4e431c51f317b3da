"""rvcache 3: each sweep stored once per part (sweep table), referenced by the frame table.

The reader returns every sample bit for bit as it was appended, whether its sweeps were
shared or not; sharing is verified by value (never assumed from a timestamp); augmented
samples share nothing; ``read_stored`` hands out arrays the caller owns.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zarr

from rvdata import open_cache
from rvdata.cache import (
    PartWriter,
    inspect_cache,
    validate_cache,
    write_cache_metadata,
    write_manifest,
)
from rvdata.derive import derive_sample
from tests.rvdata.cache_factories import TINY_SENSOR, K, assert_same_sample, make_row
from tests.rvdata.test_cache import backend  # noqa: F401  (fixture)

H, W = 4, 16


def _scene(n_frames: int, seed: int = 0) -> list[dict[str, Any]]:
    """Consecutive frames of one scene: frame f uses sweeps f..f+K-1 (its own native images
    and warps, shared with its neighbours), its own poses into its current sweep."""
    rng = np.random.default_rng(seed)
    n = n_frames + K - 1
    valid = rng.random((n, H, W)) < 0.7
    el = np.deg2rad(np.asarray(TINY_SENSOR.elevations_deg))[None, :, None]
    az = (-np.pi + (np.arange(W) + 0.5) * 2 * np.pi / W)[None, None, :]
    sweeps = {
        "range_m": np.where(valid, 2 + 30 * rng.random((n, H, W)), 0).astype(np.float32),
        "azimuth_rad": np.where(valid, az + rng.normal(0, 1e-3, (n, H, W)), 0).astype(np.float32),
        "intensity": np.where(valid, rng.integers(0, 255, (n, H, W)), 0).astype(np.float32),
        "elevation_rad": np.where(valid, el + rng.normal(0, 1e-3, (n, H, W)), 0).astype(np.float32),
        "point_index": np.where(valid, np.arange(H * W).reshape(H, W), -1).astype(np.int32),
    }
    cells = np.arange(H * W).reshape(H, W)
    warps = np.where(rng.random((n - 1, H, W)) < 0.6,
                     np.clip(cells + rng.integers(-1, 2, (n - 1, H, W)), 0, H * W - 1), -1).astype(np.int32)
    world = np.tile(np.eye(4), (n, 1, 1))
    world[:, 0, 3] = 0.8 * np.arange(n)
    out = []
    for f in range(n_frames):
        s = slice(f, f + K)
        inv_cur = np.linalg.inv(world[f + K - 1])
        current = np.where(rng.random((K - 1, H, W)) < 0.6, cells, -1).astype(np.int32)
        current[K - 2] = warps[f + K - 2]
        stored = {name: a[s] for name, a in sweeps.items()}
        stored.update(
            warp_index=warps[f : f + K - 1], current_index=current,
            cell_class=rng.integers(0, 2, (H, W)).astype(np.uint8),
            cell_instance=np.full((H, W), -1, np.int32),
            boxes=np.zeros((0, 7, 7), np.float32), box_valid=np.zeros((0, 7), bool),
            box_class=np.zeros(0, np.uint8), box_id=np.empty(0, dtype=object),
            box_num_points=np.zeros(0, np.int32),
            current_SE3_sensor=np.stack([inv_cur @ world[k] for k in range(f, f + K)]),
            sweep_timestamps_us=(1_600_000_000_000_000 + 50_000 * np.arange(f, f + K)).astype(np.int64),
            augmentation=np.zeros(4),
        )
        out.append({k: np.array(v, copy=True) for k, v in derive_sample(stored).items()})
    return out


def _write(url: str, items: list[tuple[dict[str, Any], dict[str, Any]]], **kw: Any) -> Any:
    so = kw.get("storage_options")
    write_cache_metadata(url, config={"num_sweeps": K}, sensor=TINY_SENSOR, source="nuscenes",
                         build_id="t", storage_options=so)
    with PartWriter(url, "scene-a", sensor=TINY_SENSOR, samples_per_shard=2, **kw) as w:
        for s, r in items:
            w.append(s, r)
        info = w.commit()
    write_manifest(url, [info], storage_options=so)
    return info


def _attrs(url: str) -> dict[str, Any]:
    group = next(Path(url).glob("parts/scene-a.*.zarr"))
    return json.loads((group / "zarr.json").read_text())["attributes"]["rvcache"]


@pytest.mark.parametrize("backend", ["local", "memory", pytest.param("s3", marks=pytest.mark.slow)],
                         indirect=True)  # S3 reads of every key: test_cache's roundtrip
def test_consecutive_frames_store_each_sweep_once_and_read_bit_for_bit(backend):  # noqa: F811
    url, so = backend
    frames = _scene(6)
    _write(url, [(s, make_row(i)) for i, s in enumerate(frames)], storage_options=so)
    cache = open_cache(url, **(so or {}))
    for i, s in enumerate(frames):
        assert_same_sample(cache[i], s, where=f"frame {i}")
        assert_same_sample(cache.read_zarr(i), s, where=f"frame {i} (zarr-python)")
    for got, s in zip(cache.read_many([5, 0, 3]), [frames[5], frames[0], frames[3]], strict=True):
        assert_same_sample(got, s)
    rep = validate_cache(url, deep=True, storage_options=so)
    assert rep.ok, rep.problems
    assert rep.checked["sweep links"] == 6 * K


def test_the_sweep_table_holds_each_sweep_once(tmp_path):
    url = str(tmp_path / "c")
    frames = _scene(6)
    _write(url, [(s, make_row(i)) for i, s in enumerate(frames)])
    attrs = _attrs(url)
    assert attrs["layout"] == "tables"
    assert attrs["num_sweep_rows"] == 6 + K - 1  # 8 distinct sweeps for 18 references
    group = zarr.open_group(str(next(Path(url).glob("parts/scene-a.*.zarr"))), mode="r")
    assert group["frames/sweep_rows"][:].tolist() == [[f, f + 1, f + 2] for f in range(6)]
    assert group["sweeps/prev_row"][:].tolist() == [-1, *range(7)]
    summary = inspect_cache(url)
    assert summary.sweep_rows == 8
    assert summary.sweep_bytes > 0
    assert summary.frame_bytes > 0
    assert "8 stored for 18 sweep references" in summary.to_text()


def test_a_sweep_is_shared_only_when_bit_equal(tmp_path):
    """Same timestamps, one float one ulp apart (still a valid sample): a new sweep row, and
    each sample reads back as appended."""
    url = str(tmp_path / "c")
    a, b = _scene(2)
    stored = {k: np.array(v, copy=True) for k, v in b.items()}
    f = stored["features"]
    cell = tuple(np.argwhere(b["valid"][0])[0])
    f[0, 0][cell] = np.nextafter(f[0, 0][cell], np.float32(100))
    from rvdata.derive import split_sample

    b2 = {k: np.array(v, copy=True) for k, v in derive_sample(split_sample(stored)).items()}
    _write(url, [(a, make_row(0)), (b2, make_row(1))])
    assert _attrs(url)["num_sweep_rows"] == K + K - 1 + 1  # b's sweep 0 not shared: and so not its sweep 1
    cache = open_cache(url)
    assert_same_sample(cache[0], a)
    assert_same_sample(cache[1], b2)


def test_augmented_samples_share_nothing(tmp_path):
    url = str(tmp_path / "c")
    (a,) = _scene(1)
    _write(url, [(a, make_row(0)), (a, make_row(0, variant=1))])  # identical arrays, variant 1
    assert _attrs(url)["num_sweep_rows"] == 2 * K
    cache = open_cache(url)
    assert_same_sample(cache[0], a)
    assert_same_sample(cache[1], a)


def test_read_stored_returns_arrays_the_caller_owns(tmp_path):
    url = str(tmp_path / "c")
    frames = _scene(3)
    _write(url, [(s, make_row(i)) for i, s in enumerate(frames)])
    cache = open_cache(url)
    first = cache.read_stored(0)
    kept = {k: v.copy() for k, v in first.items()}
    cache.read_stored(1)
    cache[2]
    for k, v in first.items():
        assert v.tobytes() == kept[k].tobytes(), k
    assert first["range_m"].tobytes() == frames[0]["features"][:, 0].tobytes()


@pytest.mark.parametrize("store", [(), ("range_current_m", "azimuth_current_rad", "warp_offset", "current_offset")])
def test_stored_derived_arrays_are_frame_arrays(tmp_path, store):
    url = str(tmp_path / "c")
    frames = _scene(3)
    _write(url, [(s, make_row(i)) for i, s in enumerate(frames)], store=store)
    names = set(_attrs(url)["arrays"])
    assert {f"frames/{n}" for n in store} <= names
    assert not any(n.startswith("sweeps/") and n.split("/")[1] in store for n in names)
    cache = open_cache(url)
    for i, s in enumerate(frames):
        assert_same_sample(cache[i], s)


def test_read_many_on_an_object_store_fetches_in_a_few_batches(s3_server, s3_url):
    """A batch of consecutive frames from S3: one request batch for the frame chunks and one
    for the distinct sweep rows (the shard indexes are cached after the first call)."""
    so = dict(s3_server.storage_options)
    frames = _scene(8)
    _write(s3_url, [(s, make_row(i)) for i, s in enumerate(frames)], storage_options=so)
    cache = open_cache(s3_url, **so)
    cache.read_many(range(8))  # layouts and shard indexes
    calls = []
    real = cache.fs.cat_ranges
    cache.fs.cat_ranges = lambda paths, *a, **k: (calls.append(len(paths)), real(paths, *a, **k))[1]
    got = cache.read_many([4, 5, 6, 7])
    for g, i in zip(got, [4, 5, 6, 7], strict=True):
        assert_same_sample(g, frames[i], where=f"frame {i}")
    assert len(calls) == 2, calls  # frames, then the 4 + K - 1 distinct sweep rows

