"""CacheStream(augment_online=N): variant-0 rows served as variants 0..N, the augmented ones
re-projected in the workers with the A the build drew (the tiny cache stores variant 1 of
each scene's first frame: the online one has the same A and the same labels)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from rvdata.cache import open_cache
from rvdata.errors import ConfigError
from rvmodel.data import CacheStream, StreamLoader


def _epoch(stream: CacheStream, workers: int = 0) -> list[dict[str, Any]]:
    loader = StreamLoader(stream, num_workers=workers)
    return [next(loader) for _ in range(len(stream))]


def test_online_variants_cover_each_frame_and_draw_the_build_s_a(tiny_cache: Any) -> None:
    cache = open_cache(tiny_cache.url)
    rows = cache.manifest.to_pylist()
    v0 = [i for i, r in enumerate(rows) if r["variant"] == 0]
    built = {r["source_frame_id"]: i for i, r in enumerate(rows) if r["variant"] == 1}
    assert built  # the fixture stores some variant 1
    stream = CacheStream(tiny_cache.url, batch_size=3, shuffle=False, augment_online=1)
    assert stream.num_samples == 2 * len(v0)
    batches = _epoch(stream, workers=1)  # in a DataLoader worker process
    index = [int(i) for b in batches for i in b["index"]]
    assert sorted(index) == sorted(v0 * 2)  # every variant-0 row twice per epoch
    seen = 0
    for b in batches:
        for j, i in enumerate(b["index"].tolist()):
            aug = b["augmentation"][j].numpy()
            if not np.any(aug):  # variant 0: the cache's sample
                assert np.array_equal(b["features"][j].numpy(), cache[i]["features"])
                continue
            fid = rows[i]["source_frame_id"]
            if fid in built:  # the same A and labels as the stored variant 1
                ref = cache[built[fid]]
                assert aug.tobytes() == ref["augmentation"].tobytes()
                m = len(ref["boxes"])
                assert b["boxes"][j, :m].numpy().tobytes() == ref["boxes"].tobytes()
                assert int(b["object_mask"][j].sum()) == m
                seen += 1
    assert seen == len(built)


def test_online_options_are_checked(tiny_cache: Any) -> None:
    with pytest.raises(ConfigError, match="augment_online"):
        CacheStream(tiny_cache.url, batch_size=2, augment_online=-1)
    with pytest.raises(ConfigError, match="variants"):
        CacheStream(tiny_cache.url, batch_size=2, augment_online=2, variants=[0, 1])
    plain = CacheStream(tiny_cache.url, batch_size=2, variants=[0])
    assert CacheStream(tiny_cache.url, batch_size=2, augment_online=2).num_samples == 3 * plain.num_samples


def test_training_config_serves_online_variants(tiny_cache: Any, tmp_path: Any) -> None:
    """``data.augment_online`` reaches the training stream: one epoch of variant 0 is twice as
    long with one online variant."""
    import csv
    from dataclasses import replace
    from pathlib import Path

    from rvmodel.config import TrainConfig
    from rvmodel.train import train

    root = Path(__file__).resolve().parents[2]
    base = TrainConfig.from_toml(root / "pipelines" / "configs" / "train-tiny.toml")
    n = len(CacheStream(tiny_cache.url, batch_size=base.data.batch_size, variants=[0], shuffle=False))
    last_epoch = {}
    for online in (0, 1):
        cfg = replace(base, data=replace(base.data, split=(), variants=(0,), augment_online=online,
                                         shuffle=False),
                      train=replace(base.train, steps=n + 1, log_every=1, checkpoint_every=n + 1))
        train(tiny_cache.url, tmp_path / f"run{online}", cfg)
        rows = list(csv.DictReader((tmp_path / f"run{online}" / "metrics.csv").open()))
        last_epoch[online] = int(rows[-1]["epoch"])
    assert last_epoch == {0: 1, 1: 0}
    with pytest.raises(ConfigError, match="augment_online"):
        replace(base.data, augment_online=-1)
