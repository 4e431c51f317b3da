"""Streaming an rvcache into training batches: partitioning, block shuffle, resume.

The epoch order is a function of (seed, epoch) and the selected samples only, never of the
number of ranks or workers:

1. Selection: manifest rows passing the filters (split, variant, scene), in manifest order.
2. Block shuffle: each part's selected samples, in row order, are cut into blocks of
   ``block_size``; the blocks of all parts are shuffled together, then the samples inside
   each block. Reads stay local (a block is a run of one part's shards) while batches
   mix parts. ``shuffle=False`` keeps manifest order.
3. Rounds: the global order is cut into rounds of world_size x batch_size samples; a round
   is split into world_size contiguous near-equal chunks and chunk r is rank r's next
   batch. A final round smaller than world_size merges into the round before, so every
   rank has the same number of batches (no DDP hang) and every selected sample appears
   exactly once per epoch. Rank r's batch list is then dealt to DataLoader workers
   round-robin (worker w takes batches w, w + n_workers, ...), which the DataLoader's
   in-order delivery turns back into the rank's batch order.

Resume: ``StreamLoader.state_dict()`` is {epoch, batch, ...}: the position in the rank's
batch list. A restarted loader skips the consumed batches without reading them and
delivers the identical remaining order. Workers open the cache lazily (fork and spawn
safe); batches are collated in the workers.

Notation: B: batch, K: sweeps, H x W: range image, M: objects (padded per batch).
"""

from __future__ import annotations

import itertools
import logging
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from rvdata.contract import KEY_BY_NAME, SAMPLE_KEYS
from rvdata.errors import ConfigError

log = logging.getLogger(__name__)

# Read off the catalog (rvdata/contract.py): the fixed-size keys (the model does not use the raw
# files' point_index) and the numeric per-object keys (box_id strings are not collated).
FIXED_KEYS = tuple(k.name for k in SAMPLE_KEYS if not k.per_object and k.name != "point_index")
OBJECT_KEYS = tuple(k.name for k in SAMPLE_KEYS if k.per_object and k.dtype != "str")
# Images (last dims row, col) cropped as they are, and the flat cell-index maps remapped.
IMAGE_KEYS = tuple(k.name for k in SAMPLE_KEYS if k.dims[-2:] == ("row", "col") and k.values != "cell_index")
CELL_INDEX_KEYS = tuple(k.name for k in SAMPLE_KEYS if k.values == "cell_index")
# Batch keys the reader writes straight into the batch tensors (uncropped streams): the images.
DIRECT_KEYS = tuple(k for k in FIXED_KEYS if KEY_BY_NAME[k].dims[-2:] == ("row", "col"))


def _open(url: str, storage_options: dict[str, Any]) -> Any:
    from rvdata import open_cache

    return open_cache(url, **storage_options)


# ---------------------------------------------------------------------------- transforms


def crop_start(W: int, width: int, center_azimuth_deg: float) -> int:
    """First column of a ``width``-column crop centred on an azimuth of the sensor frame.

    Column of azimuth theta: floor((theta + pi) / (2 pi) * W) (DESIGN.md). nuScenes' LIDAR_TOP
    has x to the ego's right and y forward, so 90 deg is straight ahead; the crop does not
    wrap around the +-pi seam (it is clipped to [0, W - width]).
    """
    theta = np.deg2rad(((center_azimuth_deg + 180.0) % 360.0) - 180.0)
    center = int(np.floor((theta + np.pi) / (2 * np.pi) * W)) % W
    return int(np.clip(center - width // 2, 0, W - width))


def crop_columns(sample: dict[str, np.ndarray], width: int, start: int | None = None) -> dict[str, np.ndarray]:
    """Keep ``width`` columns [start, start + width) of every image (default: centred on
    azimuth 0, i.e. column W/2; see ``crop_start``), remapping warp/current indices; links
    leaving the crop become -1 and objects keep their boxes (the cells outside are simply gone)."""
    W = sample["valid"].shape[-1]
    if width <= 0 or width >= W:
        return sample
    c0 = (W - width) // 2 if start is None else start
    if not 0 <= c0 <= W - width:
        raise ConfigError(f"crop: start {c0} with width {width} does not fit in {W} columns")
    cols = slice(c0, c0 + width)
    out = dict(sample)
    for key in IMAGE_KEYS:
        out[key] = np.ascontiguousarray(sample[key][..., cols])
    for key in CELL_INDEX_KEYS:
        idx = sample[key][..., cols]  # (K-1, H, width) flat index into the full H*W source
        row, col = np.divmod(idx, W)
        inside = (idx >= 0) & (col >= c0) & (col < c0 + width)
        out[key] = np.where(inside, row * width + (col - c0), -1).astype(np.int32)
    return out


class CroppedCache:
    """A cache seen through a training crop: ``cache[i]`` cropped to ``width`` columns centred
    on ``center_deg`` (as CacheStream crops), for evaluating a model on what it was trained to
    see. Ground truth keeps every box, but ``box_num_points`` becomes the object's number of
    current-sweep cells inside the crop, so objects outside it do not count (rvmodel.metrics
    ignores ground truth with fewer than ``min_points``)."""

    def __init__(self, cache: Any, width: int, center_deg: float = 0.0) -> None:
        self._cache, self.width, self.center_deg = cache, int(width), float(center_deg)
        self.manifest = cache.manifest
        self.spec = cache.spec

    def __len__(self) -> int:
        return len(self._cache)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        sample = self._cache[i]
        W = sample["valid"].shape[-1]
        if not 0 < self.width < W:
            return sample
        s = crop_columns(sample, self.width, crop_start(W, self.width, self.center_deg))
        inst = s["cell_instance"][s["valid"][-1]]  # (N,) object index of each current cell
        M = len(s["boxes"])
        counts = np.bincount(inst[inst >= 0], minlength=M)[:M]
        return {**s, "box_num_points": counts.astype(np.int32)}


def _torch_dtype(dtype: np.dtype[Any]) -> torch.dtype:
    return torch.from_numpy(np.empty(0, dtype)).dtype


def _empty(shape: tuple[int, ...], dtype: np.dtype[Any]) -> torch.Tensor:
    """An uninitialised tensor; in a DataLoader worker in shared memory, as torch's default
    collate makes them (else pickling the batch copies every tensor into shared memory once
    more: 4.2 ms per dense sample, bench/bench_cache.py)."""
    tdtype = _torch_dtype(dtype)
    if get_worker_info() is None:
        return torch.empty(shape, dtype=tdtype)
    nbytes = max(1, int(np.prod(shape)) * np.dtype(dtype).itemsize)
    storage = torch.UntypedStorage._new_shared(nbytes)
    if nbytes >= 1 << 20:
        _populate(storage.data_ptr(), nbytes)
    return torch.empty(0, dtype=tdtype).set_(storage).view(shape)


_MADV_POPULATE_WRITE = 23  # Linux >= 5.14
_madvise: Any = None


def _populate(ptr: int, nbytes: int) -> None:
    """Map a fresh shared-memory buffer's pages in one madvise call instead of one page
    fault per 4 KiB page on first write; a no-op where the kernel lacks it."""
    global _madvise
    if _madvise is None:
        import ctypes
        import ctypes.util

        try:
            f = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True).madvise
            f.argtypes, f.restype = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int], ctypes.c_int
            _madvise = f
        except (OSError, AttributeError):
            _madvise = False
    if _madvise:
        start = ptr - ptr % 4096
        _madvise(start, nbytes + ptr - start, _MADV_POPULATE_WRITE)


def _stack(arrays: Sequence[np.ndarray], out: torch.Tensor | None = None) -> torch.Tensor:
    """np.stack as a tensor (``_empty``); ``out``: a tensor whose slots may already hold
    the arrays (a sample read straight into its batch slot is not copied again)."""
    first = arrays[0]
    if out is None:
        out = _empty((len(arrays), *first.shape), first.dtype)
    dst = out.numpy()
    for b, a in enumerate(arrays):
        slot = dst[b]
        if not (a.ctypes.data == slot.ctypes.data and a.strides == slot.strides and a.shape == slot.shape
                and a.dtype == slot.dtype):
            slot[...] = a
    return out


def batch_slots(keys: Sequence[str], B: int, shapes: dict[str, tuple[int, ...]]) -> dict[str, torch.Tensor]:
    """Uninitialised (B, ...) tensors of the catalog dtypes for ``keys``, views of one
    allocation (``_empty``: shared memory in a worker, so one file handed over per batch),
    into which a reader can write each sample's arrays directly. 64-byte aligned."""
    sizes = {k: int(np.prod((B, *shapes[k]))) * KEY_BY_NAME[k].numpy_dtype.itemsize for k in keys}
    starts, total = {}, 0
    for k in keys:
        starts[k] = total
        total += -(-sizes[k] // 64) * 64
    buf = _empty((total,), np.dtype(np.uint8))
    out = {}
    for k in keys:
        out[k] = buf[starts[k] : starts[k] + sizes[k]].view(_torch_dtype(KEY_BY_NAME[k].numpy_dtype)).view((B, *shapes[k]))
    return out


def collate(samples: Sequence[dict[str, np.ndarray]], indices: Sequence[int] | None = None,
            slots: dict[str, torch.Tensor] | None = None) -> dict[str, Any]:
    """Stack samples into tensors; objects are padded to the batch's largest M.

    Adds ``object_mask`` (B, M) bool; ``box_valid`` is False on padding, ``box_class`` 0.
    ``box_id`` becomes a list (B) of lists of str (torch cannot carry str tensors);
    ``index`` (B,) int64 holds the cache index of each sample when given.
    ``slots``: batch tensors (``batch_slots``) that become the batch's tensors of their keys;
    arrays already in their slot are not copied.
    """
    slots = slots or {}
    batch: dict[str, Any] = {k: _stack([s[k] for s in samples], slots.get(k)) for k in FIXED_KEYS}
    M = max(1, max(len(s["boxes"]) for s in samples))
    B = len(samples)
    T1 = samples[0]["box_valid"].shape[1] if samples[0]["box_valid"].ndim == 2 else 7
    boxes = np.zeros((B, M, T1, 7), np.float32)
    box_valid = np.zeros((B, M, T1), bool)
    box_class = np.zeros((B, M), np.uint8)
    nump = np.zeros((B, M), np.int32)
    mask = np.zeros((B, M), bool)
    for b, s in enumerate(samples):
        m = len(s["boxes"])
        boxes[b, :m], box_valid[b, :m] = s["boxes"], s["box_valid"]
        box_class[b, :m], nump[b, :m], mask[b, :m] = s["box_class"], s["box_num_points"], True
    batch.update(boxes=torch.from_numpy(boxes), box_valid=torch.from_numpy(box_valid),
                 box_class=torch.from_numpy(box_class), box_num_points=torch.from_numpy(nump),
                 object_mask=torch.from_numpy(mask))
    batch["box_id"] = [[str(x) for x in s["box_id"]] for s in samples]
    if indices is not None:
        batch["index"] = torch.as_tensor(np.asarray(indices, np.int64))
    return batch


# ---------------------------------------------------------------------------- order


def select_samples(manifest: Any, *, split: Sequence[str] = (), variants: Sequence[int] = (),
                   scenes: Sequence[str] = ()) -> np.ndarray:
    """Cache indices (manifest row positions) passing the filters; empty filters pass all."""
    import pyarrow.compute as pc

    keep = np.ones(manifest.num_rows, bool)
    for column, allowed in (("split", split), ("variant", variants), ("scene", scenes)):
        if allowed:
            if column not in manifest.column_names:
                raise ConfigError(f"data filter: manifest has no column {column!r}")
            keep &= pc.is_in(manifest[column], value_set=_value_set(manifest[column], allowed)
                             ).to_numpy(zero_copy_only=False)
    return np.flatnonzero(keep).astype(np.int64)


def _value_set(column: Any, allowed: Sequence[Any]) -> Any:
    import pyarrow as pa

    return pa.array(list(allowed), type=column.type)


def epoch_order(indices: np.ndarray, parts: np.ndarray, *, seed: int, epoch: int,
                block_size: int, shuffle: bool) -> np.ndarray:
    """The global order of one epoch (see the module docstring, step 2)."""
    if not shuffle:
        return indices.copy()
    rng = np.random.default_rng([seed, epoch])
    blocks: list[np.ndarray] = []
    for part in np.unique(parts):  # sorted: independent of manifest row order across parts
        idx = indices[parts == part]
        blocks += [idx[i:i + block_size] for i in range(0, len(idx), block_size)]
    order = rng.permutation(len(blocks))
    return np.concatenate([rng.permutation(blocks[i]) for i in order]) if blocks else indices[:0]


def rank_batches(order: np.ndarray, *, rank: int, world_size: int, batch_size: int) -> list[np.ndarray]:
    """Rank ``rank``'s batches of the epoch order (see the module docstring, step 3)."""
    n, per_round = len(order), world_size * batch_size
    if n < world_size:
        raise ConfigError(f"data: {n} selected samples cannot feed {world_size} ranks")
    bounds = [*range(0, n, per_round), n]
    if len(bounds) > 2 and bounds[-1] - bounds[-2] < world_size:
        del bounds[-2]  # merge a tiny final round into the previous one
    batches = []
    for lo, hi in itertools.pairwise(bounds):
        chunks = np.array_split(order[lo:hi], world_size)
        batches.append(chunks[rank])
    return batches


# ---------------------------------------------------------------------------- dataset


class CacheStream(IterableDataset):
    """Batches of one rank for one epoch position; iterate through a DataLoader with
    ``batch_size=None`` (``StreamLoader`` does this and tracks the position)."""

    def __init__(self, url: str, *, batch_size: int, rank: int = 0, world_size: int = 1,
                 seed: int = 0, block_size: int = 8, shuffle: bool = True,
                 split: Sequence[str] = (), variants: Sequence[int] = (),
                 scenes: Sequence[str] = (), crop_width: int = 0, crop_center_deg: float = 0.0,
                 crop_jitter_deg: float = 0.0,
                 storage_options: dict[str, Any] | None = None, augment_online: int = 0,
                 sweep_rows: int | None = None) -> None:
        super().__init__()
        if not 0 <= rank < world_size:
            raise ConfigError(f"data: rank {rank} outside world size {world_size}")
        self.url, self.batch_size, self.rank, self.world_size = url, batch_size, rank, world_size
        self.seed, self.block_size, self.shuffle, self.crop_width = seed, block_size, shuffle, crop_width
        self.crop_center_deg = float(crop_center_deg)
        # Training crops move by U(-jitter, +jitter) degrees, drawn per (seed, epoch, sample):
        # the same objects seen at other bearings (the encoding is bearing-relative).
        self.crop_jitter_deg = float(crop_jitter_deg)
        self.storage_options = dict(storage_options or {})  # fsspec options (e.g. an S3 endpoint)
        cache = _open(url, self.storage_options)  # the manifest only; workers reopen lazily
        manifest = cache.manifest
        # augment_online = N: each selected variant-0 sample is served as variants 0..N, the
        # augmented ones re-projected in the workers (rvdata.augment_online) with the A the
        # cache's build would draw; stream items are then cache index * (N + 1) + variant.
        self.augment_online = int(augment_online)
        if self.augment_online < 0:
            raise ConfigError(f"data: augment_online must be >= 0, got {augment_online}")
        if self.augment_online and set(variants) - {0}:
            raise ConfigError(f"data: augment_online={augment_online} re-projects variant 0; "
                              f"variants={list(variants)} cannot be selected with it")
        self.indices = select_samples(manifest, split=split, scenes=scenes,
                                      variants=[0] if self.augment_online else variants)
        if len(self.indices) == 0:
            raise ConfigError(f"{url}: no samples pass the filters split={list(split)} "
                              f"variants={list(variants)} scenes={list(scenes)}")
        self.parts = np.asarray(manifest["part"].to_pylist(), dtype=object)[self.indices].astype(str)
        self._frame_ids: dict[int, tuple[str, str]] = {}
        if self.augment_online:
            v = self.augment_online + 1
            scene_col, frame_col = manifest["scene"].to_pylist(), manifest["source_frame_id"].to_pylist()
            self._frame_ids = {int(i): (scene_col[i], frame_col[i]) for i in self.indices}
            self.indices = (self.indices[:, None] * v + np.arange(v)).ravel()
            self.parts = np.repeat(self.parts, v)
        self._augmenter: Any = None
        self.spec = dict(cache.spec)
        self._shape = (int(cache.K), int(cache.H), int(cache.W))
        del cache
        self._cache: Any = None
        self._cache_pid = -1
        self._point_index: np.ndarray | None = None
        # sweep rows each worker keeps decoded (rvdata Cache.keep_sweeps; None: 2 (block + K))
        self.sweep_rows = sweep_rows
        self.epoch, self.skip = 0, 0

    @property
    def num_samples(self) -> int:
        return len(self.indices)

    def set_position(self, epoch: int, skip_batches: int = 0) -> None:
        """Next iteration serves ``epoch`` from its batch ``skip_batches`` on."""
        self.epoch, self.skip = int(epoch), int(skip_batches)

    def batches(self, epoch: int) -> list[np.ndarray]:
        order = epoch_order(self.indices, self.parts, seed=self.seed, epoch=epoch,
                            block_size=self.block_size, shuffle=self.shuffle)
        return rank_batches(order, rank=self.rank, world_size=self.world_size,
                            batch_size=self.batch_size)

    def __len__(self) -> int:
        return len(self.batches(0))  # the same for every epoch and rank

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        if self._cache is None or self._cache_pid != os.getpid():  # per process: no handle crosses a fork
            self._cache, self._cache_pid = _open(self.url, self.storage_options), os.getpid()
            if hasattr(self._cache, "keep_sweeps"):  # a block's frames share their sweeps
                self._cache.keep_sweeps(self.sweep_rows if self.sweep_rows is not None
                                        else 2 * (self.block_size + self._shape[0]))
        mine = self.batches(self.epoch)[self.skip:][wid::nw]
        direct = not self.augment_online and not 0 < self.crop_width < self._shape[2]
        for idx in mine:
            slots = self._slots(len(idx)) if direct else None
            samples = [self._crop(s, int(i)) for s, i in zip(self._samples(idx, slots), idx, strict=True)]
            yield collate(samples, (idx // (self.augment_online + 1)).tolist(), slots)

    def _slots(self, B: int) -> dict[str, torch.Tensor]:
        """The batch's image tensors, which the reader fills sample by sample (no crop)."""
        K, H, W = self._shape
        return batch_slots(DIRECT_KEYS, B, {k: KEY_BY_NAME[k].shape(K=K, H=H, W=W, M=0) for k in DIRECT_KEYS})

    def _samples(self, items: np.ndarray, slots: dict[str, torch.Tensor] | None = None
                 ) -> list[dict[str, np.ndarray]]:
        """Stream items -> samples, one ``read_many`` per batch (the reader shares work and
        requests between them; ``slots``: written straight into the batch's tensors); with
        augment_online, variants re-projected from variant 0."""
        v = self.augment_online + 1
        rows = [int(i) // v for i in items]
        if slots is not None:
            arrays = {k: t.numpy() for k, t in slots.items()}
            # point_index is not batched: one buffer per worker, reused (collate drops it)
            K, H, W = self._shape
            if self._point_index is None or len(self._point_index) < len(rows):
                self._point_index = np.empty((len(rows), K, H, W), np.int32)
            arrays["point_index"] = self._point_index
            samples = list(self._cache.read_many(rows, out=[{k: a[b] for k, a in arrays.items()}
                                                            for b in range(len(rows))]))
        else:
            samples = list(self._cache.read_many(rows))
        if not self.augment_online:
            return samples
        for j, item in enumerate(items):
            i, variant = divmod(int(item), v)
            if variant:
                if self._augmenter is None:
                    from rvdata.augment_online import OnlineAugmenter

                    self._augmenter = OnlineAugmenter(self.spec["config"])
                scene, frame_id = self._frame_ids[i]
                samples[j] = self._augmenter(samples[j], scene, frame_id, variant)
        return samples

    def _crop(self, sample: dict[str, np.ndarray], index: int) -> dict[str, np.ndarray]:
        W = sample["valid"].shape[-1]
        if not 0 < self.crop_width < W:
            return sample
        center = self.crop_center_deg
        if self.crop_jitter_deg > 0:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            center += float(rng.uniform(-self.crop_jitter_deg, self.crop_jitter_deg))
        return crop_columns(sample, self.crop_width, crop_start(W, self.crop_width, center))

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_cache"] = None  # never ship an open cache to a spawned worker
        state["_point_index"] = None
        state["_augmenter"] = None
        return state


@dataclass
class StreamLoader:
    """Endless iterator over epochs of a CacheStream with a resumable position."""

    stream: CacheStream
    num_workers: int = 0
    mp_context: str | None = None  # "fork" / "spawn" / None (the platform default)
    epoch: int = 0
    batch: int = 0  # batches of ``epoch`` already delivered

    def __post_init__(self) -> None:
        self._it: Iterator[dict[str, Any]] | None = None

    def _start(self) -> None:
        self.stream.set_position(self.epoch, self.batch)
        loader = DataLoader(self.stream, batch_size=None, num_workers=self.num_workers,
                            pin_memory=self.num_workers > 0 and torch.cuda.is_available(),
                            multiprocessing_context=self.mp_context if self.num_workers else None)
        self._it = iter(loader)

    def __iter__(self) -> StreamLoader:
        return self

    def __next__(self) -> dict[str, Any]:
        while True:
            if self._it is None:
                self._start()
            try:
                out = next(self._it)  # type: ignore[arg-type]
            except StopIteration:
                self._it = None
                self.epoch, self.batch = self.epoch + 1, 0
                log.info("data: starting epoch %d", self.epoch)
                continue
            self.batch += 1
            return out

    def state_dict(self) -> dict[str, int]:
        s = self.stream
        return {"epoch": self.epoch, "batch": self.batch, "seed": s.seed,
                "world_size": s.world_size, "num_samples": s.num_samples,
                "batch_size": s.batch_size}

    def load_state_dict(self, state: dict[str, int]) -> None:
        s = self.stream
        want = {"seed": s.seed, "world_size": s.world_size, "num_samples": s.num_samples,
                "batch_size": s.batch_size}
        got = {k: int(state[k]) for k in want}
        if got != want:
            raise ConfigError(f"data state: cannot resume the same order, saved {got}, now {want}")
        self.epoch, self.batch, self._it = int(state["epoch"]), int(state["batch"]), None

