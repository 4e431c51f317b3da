"""Batch buffers reused across batches (rvmodel/batch_buffers.py): a worker refills a batch's
shared memory only once the training process holds nothing of it; batches are bit for bit
those of fresh buffers and of collate(cache[i])."""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import pytest
import torch

from rvdata import open_cache
from rvmodel.batch_buffers import RING_SLOTS, BatchBuffer, LeaseTable
from rvmodel.data import CacheStream, StreamLoader, collate, crop_columns, fixed_layout


def _bytes(batch: dict[str, Any]) -> dict[str, Any]:
    """A batch as plain bytes (a deep copy that no buffer reuse can touch)."""
    return {k: (v.dtype, tuple(v.shape), v.numpy().tobytes()) if isinstance(v, torch.Tensor) else v
            for k, v in batch.items()}


def _want(cache: Any, idx: list[int], crop: int = 0) -> dict[str, Any]:
    samples = [cache[i] for i in idx]
    if crop:
        samples = [crop_columns(s, crop) for s in samples]
    return _bytes(collate(samples, idx))


class _Counting(StreamLoader):
    """StreamLoader that counts the ring slots' batches it receives (tag -> times; ``order``:
    each batch's tag, None for a one-off buffer)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.tags: dict[tuple[int, ...], int] = {}
        self.order: list[tuple[int, ...] | None] = []

    def _start(self) -> None:
        super()._start()
        leases = self._leases
        if leases is not None:
            received = leases.received

            def counting(batch: dict[str, Any]) -> dict[str, Any]:
                tag = batch.get("_batch_slot")
                self.order.append(None if tag is None else tuple(tag))
                if tag is not None:
                    self.tags[tuple(tag)] = self.tags.get(tuple(tag), 0) + 1
                return received(batch)

            leases.received = counting  # type: ignore[method-assign]


@pytest.mark.parametrize(("batch", "crop", "online", "mp"), [(1, 0, 0, None), (2, 64, 1, None), pytest.param(1, 0, 0, "spawn", marks=pytest.mark.slow)])
def test_reused_buffers_give_the_batches_of_fresh_ones(tiny_cache: Any, batch: int, crop: int, online: int,
                                                       mp: str | None) -> None:
    """Against the same stream read in-process (fresh arrays, no worker): direct reads,
    crops and online-augmented variants (objects padded: 9-12 per sample) into refilled slots."""
    def stream() -> CacheStream:
        return CacheStream(tiny_cache.url, batch_size=batch, seed=2, block_size=4, crop_width=crop,
                           augment_online=online)

    n = len(stream())
    ref = StreamLoader(stream(), num_workers=0)
    want = [_bytes(next(ref)) for _ in range(2 * n)]
    loader = _Counting(stream(), num_workers=1, mp_context=mp)
    for j in range(2 * n):  # two epochs; each batch dropped at once, so its slot is refilled
        got = next(loader)
        assert _bytes(got) == want[j], j
        del got
    assert max(loader.tags.values()) > 1, loader.tags  # slots were refilled (the test is not vacuous)
    if not crop and not online:
        cache = open_cache(tiny_cache.url)
        assert want == [_want(cache, np.frombuffer(w["index"][2], np.int64).tolist()) for w in want]


def test_workers_and_their_buffers_live_through_epochs(tiny_cache: Any) -> None:
    """One DataLoader iteration for the whole run: the second epoch's first batch is refilled
    into a buffer the worker made in the first (same shared file), and three epochs of
    batches dropped at once never need more buffers than the ring's slots."""
    stream = CacheStream(tiny_cache.url, batch_size=1, seed=4, block_size=2)
    n = len(stream)
    loader = _Counting(stream, num_workers=1)
    for _ in range(3 * n):
        batch = next(loader)
        del batch
    assert loader.epoch == 2
    assert None not in loader.order
    assert loader.order[n] in loader.order[:n], loader.order  # a buffer of epoch 0
    assert len(set(loader.order)) <= RING_SLOTS, loader.order


def test_later_epochs_are_those_of_a_loader_started_there(tiny_cache: Any) -> None:
    """Batches of epochs 1 and 2 of one running loader (workers dealt batches across the
    epoch boundary: 3 batches per epoch) are bit for bit those of a fresh in-process loader
    started at that epoch, jittered crops (drawn per epoch) and online variants included."""
    def stream() -> CacheStream:
        return CacheStream(tiny_cache.url, batch_size=4, seed=6, block_size=2, crop_width=64,
                           crop_jitter_deg=40.0, augment_online=1)

    n = len(stream())
    assert n == 3  # odd: the two workers' turns cross the epoch boundary
    running = StreamLoader(stream(), num_workers=2)
    got = [_bytes(next(running)) for _ in range(3 * n)]
    for epoch in (1, 2):
        fresh = StreamLoader(stream(), num_workers=0)
        fresh.load_state_dict({**fresh.state_dict(), "epoch": epoch, "batch": 0})
        assert [_bytes(next(fresh)) for _ in range(n)] == got[epoch * n:(epoch + 1) * n], epoch
    assert got[n:2 * n] != got[:n]  # epochs differ (order, crops): the comparison is not vacuous


def test_resume_restarts_a_running_loader_exactly(tiny_cache: Any) -> None:
    """load_state_dict on a loader whose workers run (mid-epoch, or at an epoch's last
    batch) restarts them at that position: the straight run's batches follow, and a batch
    held from before the restart stays intact."""
    def stream() -> CacheStream:
        return CacheStream(tiny_cache.url, batch_size=2, seed=7, block_size=2)

    n = len(stream())
    straight_loader = StreamLoader(stream(), num_workers=2)
    straight, states = [], []
    for _ in range(3 * n):
        straight.append(_bytes(next(straight_loader)))
        states.append(straight_loader.state_dict())
    loader = StreamLoader(stream(), num_workers=2)
    held = next(loader)
    want_held = _bytes(held)
    for j in (n + 1, n - 1, 2):  # mid epoch 1, the last batch of epoch 0, early in epoch 0
        for _ in range(3):
            next(loader)
        loader.load_state_dict(states[j - 1])
        assert (loader.epoch, loader.batch) == (j // n if j % n else j // n - 1, j % n or n)
        assert [_bytes(next(loader)) for _ in range(n + 1)] == straight[j:j + n + 1], j
    assert _bytes(held) == want_held


def test_a_held_batch_is_never_overwritten(tiny_cache: Any) -> None:
    """The batch held whole, a view of its images and a view of its object tail are kept
    while the other slots are refilled, then through later epochs: none of them changes."""
    stream = CacheStream(tiny_cache.url, batch_size=1, seed=0, block_size=2)
    loader = _Counting(stream, num_workers=1)
    first = next(loader)
    want_first = _bytes(first)
    second = next(loader)
    features_view, boxes_view = second["features"][0, 1], second["boxes"][0]  # views only
    want_views = features_view.clone(), boxes_view.clone()
    del second
    for _ in range(len(stream) - 2):  # the rest of epoch 0
        next(loader)
    assert max(loader.tags.values()) > 1  # other slots were refilled meanwhile
    leases = loader._leases
    assert leases is not None
    assert leases.release_dead() == 2
    for _ in range(2 * len(stream)):
        next(loader)
    assert _bytes(first) == want_first
    assert torch.equal(features_view, want_views[0])
    assert torch.equal(boxes_view, want_views[1])
    del first
    assert leases.release_dead() == 1  # the views hold the second batch's slot
    del features_view
    assert leases.release_dead() == 1
    del boxes_view
    assert leases.release_dead() == 0


@pytest.mark.slow  # the reused-buffer batches are compared with fresh ones in the default suite
def test_streams_with_and_without_reuse_agree(tiny_cache: Any) -> None:
    """Same batches in the same order with two workers, reused buffers or fresh ones, and
    in-process; online-augmented variants included."""
    def epoch(workers: int, reuse_buffers: bool) -> list[dict[str, Any]]:
        stream = CacheStream(tiny_cache.url, batch_size=2, seed=5, block_size=2, augment_online=1)
        loader = StreamLoader(stream, num_workers=workers, reuse_buffers=reuse_buffers)
        return [_bytes(next(loader)) for _ in range(2 * len(stream))]

    want = epoch(0, False)
    assert epoch(2, True) == want
    assert epoch(2, False) == want


def test_collate_into_a_stale_buffer_and_one_too_small(tiny_cache: Any) -> None:
    """A reused buffer holds the previous batch's bytes: collate overwrites every byte it
    hands out (object padding zeroed); objects that do not fit its tail go elsewhere."""
    cache = open_cache(tiny_cache.url)
    samples = [cache[i] for i in (0, 6)]  # 9 and 12 objects: padding
    want = _bytes(collate(samples, [0, 6]))
    K, H, W = samples[0]["features"].shape[0], *samples[0]["valid"].shape[1:]
    for tail_bytes in (1 << 16, 16):
        buf = BatchBuffer(fixed_layout(K, H, W), 3, tail_bytes)
        buf.tensor.fill_(0xA5)
        got = collate(samples, [0, 6], buffer=buf)
        assert _bytes(got) == want
        in_buffer = np.shares_memory(got["boxes"].numpy(), buf.tensor.numpy())
        assert in_buffer == (tail_bytes > 16)
        assert (buf.tail_short > tail_bytes) == (not in_buffer)  # what the ring grows its slots to
    assert np.shares_memory(got["features"].numpy(), buf.tensor.numpy())


def test_lease_table_frees_a_slot_only_when_its_storage_dies() -> None:
    """The training side's bookkeeping on its own: a batch not found in torch's IPC cache
    (not from a worker) is never freed; batches without a tag pass through."""
    leases = LeaseTable(num_workers=1)
    leases.table.fill_(1)
    plain = {"x": torch.zeros(2)}
    assert leases.received(plain) is plain
    assert leases.release_dead() == 0
    tagged = {"x": torch.zeros(2), "_batch_slot": (0, 3, -1, -1)}  # no such shared file
    assert "_batch_slot" not in leases.received(tagged)
    leases.release_dead()
    assert leases.table.tolist() == [[1] * leases.table.shape[1]]


def test_many_batches_held_fall_back_to_fresh_buffers(tiny_cache: Any) -> None:
    """Every batch of two epochs held at once (more than the ring's slots): all intact."""
    cache = open_cache(tiny_cache.url)
    stream = CacheStream(tiny_cache.url, batch_size=1, seed=3)
    held = list(itertools.islice(StreamLoader(stream, num_workers=1), 2 * len(stream)))
    for batch in held:
        assert _bytes(batch) == _want(cache, batch["index"].tolist())


def test_crop_into_given_arrays_matches_the_plain_crop(tiny_cache: Any) -> None:
    """crop_columns(out=): stale arrays of the cropped shapes end with the plain crop's bits."""
    sample = open_cache(tiny_cache.url)[5]
    want = crop_columns(sample, 100, 900)
    keys = ("features", "valid", "warp_index", "current_index", "cell_instance")
    out = {k: np.full_like(want[k], 7) for k in keys}
    got = crop_columns(sample, 100, 900, out=out)
    assert got.keys() == want.keys()
    for k in want:
        assert got[k].dtype == want[k].dtype, k
        assert got[k].tobytes() == want[k].tobytes(), k
    assert all(got[k] is out[k] for k in keys)
    assert np.any(want["warp_index"] == -1)
    assert np.any(want["warp_index"] >= 0)
