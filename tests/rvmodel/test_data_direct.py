"""CacheStream's fast path (the reader writes each sample straight into the batch tensors,
sweep rows kept per worker): batches are bit for bit collate() of cache[i]."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from rvdata import open_cache
from rvmodel.data import CacheStream, StreamLoader, collate, crop_columns


def _same_batch(got: dict, want: dict) -> None:
    assert got.keys() == want.keys()
    for k, w in want.items():
        g = got[k]
        if isinstance(w, torch.Tensor):
            assert g.dtype == w.dtype, k
            assert g.shape == w.shape, k
            assert g.numpy().tobytes() == w.numpy().tobytes(), k
        else:
            assert g == w, k


@pytest.mark.parametrize(("workers", "sweep_rows", "crop"), [(0, None, 0), (1, None, 0), (0, 1, 0), (1, None, 64)])
def test_stream_batches_are_collated_cache_samples(tiny_cache, workers, sweep_rows, crop) -> None:
    cache = open_cache(tiny_cache.url)
    stream = CacheStream(tiny_cache.url, batch_size=3, seed=1, block_size=4, sweep_rows=sweep_rows,
                         crop_width=crop)
    n = len(stream)
    batches = list(itertools.islice(StreamLoader(stream, num_workers=workers), 2 * n))  # two epochs
    seen = set()
    for batch in batches:
        idx = batch["index"].tolist()
        seen.update(idx)
        want = [cache[i] for i in idx]
        if crop:
            want = [crop_columns(s, crop) for s in want]
        _same_batch(batch, collate(want, idx))
    assert seen == set(range(len(cache)))  # every sample, both variants, both parts


def test_collate_copies_what_is_not_in_its_slot(tiny_cache) -> None:
    from rvmodel.data import DIRECT_KEYS, batch_slots

    cache = open_cache(tiny_cache.url)
    samples = [cache[0], cache[1]]
    shapes = {k: samples[0][k].shape for k in DIRECT_KEYS}
    slots = batch_slots(DIRECT_KEYS, 2, shapes)
    for t in slots.values():
        t.zero_()
    _same_batch(collate(samples, [0, 1], slots), collate(samples, [0, 1]))
    assert np.shares_memory(collate(samples, None, slots)["features"].numpy(), slots["features"].numpy())
