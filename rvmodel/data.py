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

Epochs: ``StreamLoader`` runs one endless DataLoader iteration from its position (the
stream goes on into the next epochs), so its workers, their decoded sweep rows and their
reused batch buffers live through the whole run, with no pause at an epoch's end. The
dealing to workers counts batches from the position across epochs: the DataLoader asks
worker t mod n_workers for the t-th batch, whatever epoch it belongs to.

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
from rvmodel.batch_buffers import (
    SLOT_KEY,
    BatchBuffer,
    BatchRing,
    LeaseTable,
    tail_nbytes,
    torch_dtype,
)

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


def crop_columns(sample: dict[str, np.ndarray], width: int, start: int | None = None,
                 out: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Keep ``width`` columns [start, start + width) of every image (default: centred on
    azimuth 0, i.e. column W/2; see ``crop_start``), remapping warp/current indices; links
    leaving the crop become -1 and objects keep their boxes (the cells outside are simply gone).
    ``out``: arrays of the cropped shapes to write some keys into (a stream's batch slots);
    the others are new arrays."""
    W = sample["valid"].shape[-1]
    if width <= 0 or width >= W:
        return sample
    c0 = (W - width) // 2 if start is None else start
    if not 0 <= c0 <= W - width:
        raise ConfigError(f"crop: start {c0} with width {width} does not fit in {W} columns")
    cols = slice(c0, c0 + width)
    out = dict(out or {})
    res = dict(sample)
    for key in IMAGE_KEYS:
        if key not in sample:  # the stream drops point_index (not batched)
            continue
        if key in out:
            np.copyto(out[key], sample[key][..., cols])
            res[key] = out[key]
        else:
            res[key] = np.ascontiguousarray(sample[key][..., cols])
    for key in CELL_INDEX_KEYS:
        idx = sample[key][..., cols]  # (K-1, H, width) flat index into the full H*W source
        row, col = np.divmod(idx, W)
        inside = (idx >= 0) & (col >= c0) & (col < c0 + width)
        if key in out:
            out[key].fill(-1)
            np.copyto(out[key], row * width + (col - c0), where=inside, casting="same_kind")
            res[key] = out[key]
        else:
            res[key] = np.where(inside, row * width + (col - c0), -1).astype(np.int32)
    return res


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


def _stack(arrays: Sequence[np.ndarray], out: torch.Tensor) -> torch.Tensor:
    """np.stack into ``out`` (B, ...); arrays already in their slot (a sample read straight
    into its batch slot) are not copied again."""
    dst = out.numpy()
    for b, a in enumerate(arrays):
        slot = dst[b]
        if a.shape != slot.shape:
            raise ValueError(f"collate: sample {b} has shape {a.shape}, the batch {slot.shape}")
        if not (a.ctypes.data == slot.ctypes.data and a.strides == slot.strides and a.dtype == slot.dtype):
            slot[...] = a
    return out


def fixed_layout(K: int, H: int, W: int) -> dict[str, tuple[tuple[int, ...], np.dtype[Any]]]:
    """Per-sample (shape, dtype) of the fixed-size batch keys, off the catalog."""
    return {k: (KEY_BY_NAME[k].shape(K=K, H=H, W=W, M=0), KEY_BY_NAME[k].numpy_dtype) for k in FIXED_KEYS}


def batch_slots(keys: Sequence[str], B: int, shapes: dict[str, tuple[int, ...]]) -> dict[str, torch.Tensor]:
    """Uninitialised (B, ...) tensors of the catalog dtypes for ``keys``, views of one
    allocation (shared memory in a worker), into which a reader can write each sample's
    arrays directly. 64-byte aligned."""
    return BatchBuffer({k: (tuple(shapes[k]), KEY_BY_NAME[k].numpy_dtype) for k in keys}, B, 0).fixed(B)


def collate(samples: Sequence[dict[str, np.ndarray]], indices: Sequence[int] | None = None,
            slots: dict[str, torch.Tensor] | None = None, buffer: BatchBuffer | None = None) -> dict[str, Any]:
    """Stack samples into tensors; objects are padded to the batch's largest M.

    Adds ``object_mask`` (B, M) bool; ``box_valid`` is False on padding, ``box_class`` 0.
    ``box_id`` becomes a list (B) of lists of str (torch cannot carry str tensors);
    ``index`` (B,) int64 holds the cache index of each sample when given.
    Every tensor is a view of one allocation (``BatchBuffer``; shared memory in a DataLoader
    worker: one file handed over per batch). ``buffer``: the one to fill (a stream's reused
    buffer); ``slots``: (B, ...) tensors that become the batch's tensors of their keys.
    Arrays already in their slot are not copied.
    """
    B = len(samples)
    M = max(1, max(len(s["boxes"]) for s in samples))
    T1 = samples[0]["box_valid"].shape[1] if samples[0]["box_valid"].ndim == 2 else 7
    specs: list[tuple[tuple[int, ...], np.dtype[Any]]] = [
        ((B, M, T1, 7), np.dtype(np.float32)), ((B, M, T1), np.dtype(bool)), ((B, M), np.dtype(np.uint8)),
        ((B, M), np.dtype(np.int32)), ((B, M), np.dtype(bool))]
    if indices is not None:
        specs.append(((B,), np.dtype(np.int64)))
    slots = dict(slots or {})
    if buffer is None:
        free = [k for k in FIXED_KEYS if k not in slots]
        buffer = BatchBuffer({k: (samples[0][k].shape, samples[0][k].dtype) for k in free}, B, tail_nbytes(specs))
    slots = {**buffer.fixed(B), **slots}
    batch: dict[str, Any] = {k: _stack([s[k] for s in samples], slots[k]) for k in FIXED_KEYS}
    tail = buffer.tail(specs)
    if tail is None:  # a reused buffer too small for this batch's objects
        tail = [torch.zeros(shape, dtype=torch_dtype(dtype)) for shape, dtype in specs]
    boxes, box_valid, box_class, nump, mask = (t.numpy() for t in tail[:5])
    for b, s in enumerate(samples):
        m = len(s["boxes"])
        boxes[b, :m], box_valid[b, :m] = s["boxes"], s["box_valid"]
        box_class[b, :m], nump[b, :m], mask[b, :m] = s["box_class"], s["box_num_points"], True
    batch.update(zip(("boxes", "box_valid", "box_class", "box_num_points", "object_mask"), tail[:5], strict=True))
    batch["box_id"] = [[str(x) for x in s["box_id"]] for s in samples]
    if indices is not None:
        tail[5].numpy()[:] = np.asarray(indices, np.int64)
        batch["index"] = tail[5]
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
        self._scratch: dict[str, np.ndarray] | None = None  # per worker (see _samples)
        # sweep rows each worker keeps decoded (rvdata Cache.keep_sweeps; None: 2 (block + K))
        self.sweep_rows = sweep_rows
        self.epoch, self.skip = 0, 0
        self.endless = False  # iterate on into the next epochs (StreamLoader's use)
        # Batch buffers reused across batches (rvmodel/batch_buffers.py): ``lease`` is the
        # table StreamLoader shares with the workers (None: a fresh buffer every batch).
        self.lease: torch.Tensor | None = None
        self._ring: BatchRing | None = None
        self._ring_pid = -1

    @property
    def num_samples(self) -> int:
        return len(self.indices)

    def set_position(self, epoch: int, skip_batches: int = 0, *, endless: bool = False) -> None:
        """Next iteration serves ``epoch`` from its batch ``skip_batches`` on; ``endless``:
        then every later epoch in turn (else it ends with ``epoch``)."""
        self.epoch, self.skip, self.endless = int(epoch), int(skip_batches), bool(endless)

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
        if self._ring is None or self._ring_pid != os.getpid():
            self._ring, self._ring_pid = BatchRing(self.lease, wid), os.getpid()
        K, H, W = self._shape
        cropped = 0 < self.crop_width < W
        fixed = fixed_layout(K, H, self.crop_width if cropped else W)
        # one layout for every batch of every epoch (sizes depend on the position only)
        capacity = max(len(idx) for idx in self.batches(self.epoch))
        direct = not self.augment_online and not cropped
        for epoch, idx in self._mine(wid, nw):
            buf = self._ring.acquire(fixed, capacity)
            slots = buf.fixed(len(idx))
            samples = self._samples(idx, slots if direct else None)
            if cropped:  # cropped straight into the batch's slots
                views = {k: slots[k].numpy() for k in (*IMAGE_KEYS, *CELL_INDEX_KEYS) if k in slots}
                samples = [self._crop(s, int(i), epoch, {k: a[b] for k, a in views.items()})
                           for b, (s, i) in enumerate(zip(samples, idx, strict=True))]
            batch = collate(samples, (idx // (self.augment_online + 1)).tolist(), buffer=buf)
            if buf.tail_short:
                self._ring.grow_tail(buf.tail_short)
            tag = buf.slot_tag()
            if tag is not None:  # StreamLoader pops it and frees the slot when the batch dies
                batch[SLOT_KEY] = tag
            yield batch

    def _mine(self, wid: int, nw: int) -> Iterator[tuple[int, np.ndarray]]:
        """(epoch, batch) of worker ``wid`` of ``nw``: the t-th batch from the position on
        (t = 0, 1, ... through this epoch and, if ``endless``, the next ones) when t % nw == wid."""
        epoch, skip, t = self.epoch, self.skip, 0
        while True:
            batches = self.batches(epoch)
            for idx in batches[skip:]:
                if t % nw == wid:
                    yield epoch, idx
                t += 1
            if not self.endless:
                return
            epoch, skip = epoch + 1, 0

    def _samples(self, items: np.ndarray, slots: dict[str, torch.Tensor] | None = None
                 ) -> list[dict[str, np.ndarray]]:
        """Stream items -> samples, one ``read_many`` per batch (the reader shares work and
        requests between them; ``slots``: written straight into the batch's tensors); with
        augment_online, variants re-projected from variant 0."""
        v = self.augment_online + 1
        rows = [int(i) // v for i in items]
        # Full-width arrays the reader writes into: the batch's slots (uncropped, not
        # augmented) or this worker's scratch, reused batch after batch (collate or the crop
        # copies out of it); point_index is not batched (collate drops it): scratch too.
        K, H, W = self._shape
        if self._scratch is None or len(self._scratch["point_index"]) < len(rows):
            keys = ("point_index",) if slots is not None else ("point_index", *DIRECT_KEYS)
            self._scratch = {k: np.empty((len(rows), *KEY_BY_NAME[k].shape(K=K, H=H, W=W, M=0)),
                                         KEY_BY_NAME[k].numpy_dtype) for k in keys}
        arrays = dict(self._scratch)
        if slots is not None:
            arrays.update({k: slots[k].numpy() for k in DIRECT_KEYS})
        samples = list(self._cache.read_many(rows, out=[{k: a[b] for k, a in arrays.items()}
                                                        for b in range(len(rows))]))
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

    def _crop(self, sample: dict[str, np.ndarray], index: int, epoch: int,
              out: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        W = sample["valid"].shape[-1]
        if not 0 < self.crop_width < W:
            return sample
        center = self.crop_center_deg
        if self.crop_jitter_deg > 0:
            rng = np.random.default_rng([self.seed, epoch, index])
            center += float(rng.uniform(-self.crop_jitter_deg, self.crop_jitter_deg))
        sample = {k: v for k, v in sample.items() if k != "point_index"}  # not batched
        return crop_columns(sample, self.crop_width, crop_start(W, self.crop_width, center), out)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_cache"] = None  # never ship an open cache to a spawned worker
        state["_scratch"] = None
        state["_augmenter"] = None
        state["_ring"] = None
        return state


@dataclass
class StreamLoader:
    """Endless iterator over epochs of a CacheStream with a resumable position: one
    DataLoader iteration from the position on, its workers kept for the whole run (their
    reused batch buffers too); ``load_state_dict`` restarts them at the new position."""

    stream: CacheStream
    num_workers: int = 0
    mp_context: str | None = None  # "fork" / "spawn" / None (the platform default)
    epoch: int = 0
    batch: int = 0  # batches of ``epoch`` already delivered
    # workers refill a batch's shared memory once nothing here refers to it any more
    # (rvmodel/batch_buffers.py); False: fresh shared memory every batch
    reuse_buffers: bool = True

    def __post_init__(self) -> None:
        self._it: Iterator[dict[str, Any]] | None = None
        self._leases: LeaseTable | None = None
        self._per_epoch = len(self.stream)  # batches per epoch, the same in every epoch

    def _start(self) -> None:
        self.stream.set_position(self.epoch, self.batch, endless=True)
        self._leases = LeaseTable(self.num_workers) if self.reuse_buffers and self.num_workers else None
        self.stream.lease = self._leases.table if self._leases is not None else None
        loader = DataLoader(self.stream, batch_size=None, num_workers=self.num_workers,
                            pin_memory=self.num_workers > 0 and torch.cuda.is_available(),
                            multiprocessing_context=self.mp_context if self.num_workers else None)
        self._it = iter(loader)

    def close(self) -> None:
        """Stops the workers now (else when the loader is garbage); the next batch restarts them."""
        it, self._it = self._it, None
        shutdown = getattr(it, "_shutdown_workers", None)
        if shutdown is not None:
            shutdown()

    def __iter__(self) -> StreamLoader:
        return self

    def __next__(self) -> dict[str, Any]:
        if self._it is None:
            self._start()
        if self._leases is not None:
            self._leases.release_dead()
        out = next(self._it)  # type: ignore[arg-type]  # endless
        if self.batch >= self._per_epoch:  # the first batch of the next epoch
            self.epoch, self.batch = self.epoch + 1, 0
            log.info("data: starting epoch %d", self.epoch)
        self.batch += 1
        return self._leases.received(out) if self._leases is not None else out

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
        self.close()
        self.epoch, self.batch = int(state["epoch"]), int(state["batch"])

