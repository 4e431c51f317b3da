"""Cache.read_many's sweep cache (rvdata/cache/sweep_cache.py): the samples are bit for bit
those of cache[i] in any order (across parts, with augmented variants, after eviction), the
bound holds, returned arrays are the caller's, and ``out`` slots receive the sample."""

from __future__ import annotations

import numpy as np
import pytest

from rvdata.cache import open_cache
from rvdata.cache.sweep_cache import SweepCache


def _bits(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k, v in b.items():
        if v.dtype == object:
            assert list(a[k]) == list(v), k
        else:
            assert a[k].dtype == v.dtype, k
            assert a[k].shape == v.shape, k
            assert a[k].tobytes() == v.tobytes(), k


def _orders(n: int) -> list[list[int]]:
    rng = np.random.default_rng(0)
    return [list(range(n)), list(range(n))[::-1], *[list(rng.permutation(n)) for _ in range(3)]]


@pytest.mark.parametrize("keep", [0, 6, 64])
def test_read_many_gives_the_samples_of_getitem_bit_for_bit(tiny_cache, keep):
    cache = open_cache(tiny_cache.url)
    want = [cache[i] for i in range(len(cache))]
    assert {int(s["augmentation"].any()) for s in want} == {0, 1}  # variants 0 and 1 present
    cache.keep_sweeps(keep)
    for order in _orders(len(cache)):
        for lo in range(0, len(order), 3):  # batches of 3 across parts and variant boundaries
            batch = order[lo : lo + 3]
            for i, got in zip(batch, cache.read_many(batch), strict=True):
                _bits(got, want[i])
    if keep:
        s = cache._sweeps
        assert s is not None
        assert s.hits > 0  # rows were reused across calls
        assert len(s) <= s.max_rows


def test_kept_rows_are_bounded_and_evicted(tiny_cache):
    cache = open_cache(tiny_cache.url)
    cache.keep_sweeps(1)  # raised to 2 K: a sample's own rows are never evicted while read
    s = cache._sweeps
    assert s is not None
    assert s.max_rows == 2 * cache.K
    for i in range(len(cache)):
        cache.read_many([i])
        assert len(s) <= s.max_rows
    assert s.evicted > 0
    before = s.misses
    cache.read_many([0])  # evicted long ago: decoded again
    assert s.misses > before


def test_sweep_cache_lru_order():
    c = SweepCache(4, K=2)
    for r in range(4):
        c.entry("g", r)
    c.entry("g", 0)  # 0 is now the most recent
    c.entry("g", 4)
    c.trim()
    assert list(c.rows) == [("g", 2), ("g", 3), ("g", 0), ("g", 4)]
    assert (c.hits, c.misses, c.evicted) == (1, 5, 1)


def test_returned_arrays_are_the_callers(tiny_cache):
    cache = open_cache(tiny_cache.url)
    cache.keep_sweeps(64)
    want = cache[1]
    first = cache.read_many([0, 1])
    for s in first:
        for v in s.values():
            if v.dtype != object:
                v[...] = 0  # the caller owns them: kept rows must not change
    _bits(cache.read_many([1])[0], want)
    _bits(cache.read_many([0, 1])[1], want)


def test_read_many_writes_into_given_slots(tiny_cache):
    cache = open_cache(tiny_cache.url)
    want = [cache[i] for i in (0, 1)]
    slots = [{k: np.full_like(want[j][k], 7) for k in ("features", "valid", "warp_offset", "cell_class")}
             for j in range(2)]
    got = cache.read_many([0, 1], out=slots)
    for j in range(2):
        _bits(got[j], want[j])
        for k, a in slots[j].items():
            assert got[j][k] is a or np.shares_memory(got[j][k], a), k
    with pytest.raises(ValueError, match="features"):
        cache.read_many([0], out=[{"features": np.zeros((1, 2), np.float32)}])
    with pytest.raises(ValueError, match="output dicts"):
        cache.read_many([0, 1], out=slots[:1])


@pytest.mark.slow  # the local-store tests of the kept rows are in the default suite
def test_kept_rows_on_an_object_store(tiny_cache, s3_server, s3_url):
    """read_many on S3 with kept rows: the prefetch skips kept rows; samples unchanged."""
    so = dict(s3_server.storage_options)
    s3_server.filesystem().put(tiny_cache.url + "/", s3_url + "/", recursive=True)
    local = open_cache(tiny_cache.url)
    remote = open_cache(s3_url, **so)
    remote.keep_sweeps(64)
    for order in _orders(len(local))[:3]:
        for lo in range(0, len(order), 3):
            batch = order[lo : lo + 3]
            for i, got in zip(batch, remote.read_many(batch), strict=True):
                _bits(got, local[i])
    assert remote._sweeps is not None
    assert remote._sweeps.hits > 0
