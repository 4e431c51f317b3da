"""Augmented variants: stored in the cache vs re-projected online from variant 0 (issue 16).

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_augment [--frames 16] [--flops]

On one default ``rvdata synth`` scene (nuScenes density), each frame's variant 0 and
variant 1 (A drawn by the build's sampler) are built by the build's loop
(rvdata.samples.scene_samples). Then, side by side:
  bytes     a cache of variant 0 only vs one that also stores variant 1 (the writer's
            default codecs and layout), per frame and x the contract dict;
  CPU       per sample, one core: reading variant 0 from the cache, re-projecting variant 1
            from it (rvdata.augment_online), and building variant 1 from the raw frame
            (what a build spends on a stored variant);
  agreement online vs built variant 1: cells filled by the same raw point, largest range
            difference there, labels bit-equal;
  stream    CacheStream with one worker: the stored-variants cache (variants 0, 1) vs the
            variant-0 cache with augment_online=1 (wall samples/s after the first batch).
``--flops`` also counts the training FLOPs per sample of the full-width model
(pipelines/configs/train-default.toml, one 32 x 1088 sample, forward + loss + backward,
torch.utils.flop_counter) to bound what one GPU can eat and the cores online augmentation
needs to feed it.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLOSC_NTHREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
H100_BF16_DENSE_FLOPS = 989.4e12  # NVIDIA H100 SXM datasheet, bf16 tensor core, dense (no sparsity)


def du(path: str) -> int:
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs)


def training_flops(sample: dict[str, Any]) -> float:
    """FLOPs of one training step on one sample of the full-width model, train-default.toml (fwd + loss + bwd)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from rvmodel.config import TrainConfig
    from rvmodel.data import collate
    from rvmodel.loss import rv_loss
    from rvmodel.model import RVFuseNet
    from rvmodel.targets import build_targets

    torch.set_num_threads(1)
    cfg = TrainConfig.from_toml(ROOT / "pipelines" / "configs" / "train-default.toml")
    model = RVFuseNet(cfg.model)
    batch = collate([sample])
    with FlopCounterMode(display=False) as counter:
        out = model(batch)
        loss = rv_loss(out, build_targets(batch), cfg.loss).total(cfg.loss.regression_weight)
        loss.backward()
    return float(counter.get_total_flops())


def stream_rate(url: str, batch_size: int, rounds: int, **kw: Any) -> float:
    from rvmodel.data import CacheStream, StreamLoader

    rates = []
    for _ in range(rounds):
        stream = CacheStream(url, batch_size=batch_size, seed=0, **kw)
        loader = StreamLoader(stream, num_workers=1)
        n = len(stream)
        next(loader)
        t = time.perf_counter()
        got = sum(len(next(loader)["index"]) for _ in range(n - 1))
        rates.append(got / (time.perf_counter() - t))
    return float(np.median(rates))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--flops", action="store_true")
    args = ap.parse_args(argv)
    import itertools

    from rvdata.augment_online import OnlineAugmenter
    from rvdata.cache import open_cache
    from rvdata.config import BuildConfig
    from rvdata.frames import assemble_frames
    from rvdata.range_view import SampleBuilder
    from rvdata.samples import frame_variant, sample_row
    from rvdata.sources.nuscenes import plan_nuscenes
    from rvdata.synth import generate_nuscenes
    from tests.fixtures.cache import make_cache

    work = tempfile.mkdtemp(prefix="bench_augment_")
    try:
        config = BuildConfig(augmentations=1)
        ds = generate_nuscenes(os.path.join(work, "ds"), scenes=1, seconds=args.frames / 10 + 0.6, seed=3)
        [plan] = plan_nuscenes(ds.dataroot, ds.version)
        frames = list(itertools.islice(assemble_frames(plan, config), args.frames))
        builder = SampleBuilder(config)
        v0 = [(builder.build(f), sample_row(f, 0)) for f in frames]
        sampler = OnlineAugmenter({**config.to_dict(), "storage": None}).sampler
        aug_frames = [frame_variant(f, 1, sampler) for f in frames]
        build_ms = float("inf")
        for _ in range(args.rounds):
            t = time.process_time()
            v1 = [(builder.build(f), sample_row(f, 1)) for f in aug_frames]
            build_ms = min(build_ms, (time.process_time() - t) / len(frames) * 1e3)
        F = len(frames)
        raw = float(np.mean([sum(v.nbytes for k, v in s.items() if v.dtype != object) for s, _ in v0]))

        only0, both = os.path.join(work, "v0"), os.path.join(work, "v01")
        make_cache(only0, {"s": v0}, config=BuildConfig(), samples_per_shard=16)
        make_cache(both, {"s": [p for pair in zip(v0, v1, strict=True) for p in pair]}, config=config,
                   samples_per_shard=16)
        b0, b01 = du(os.path.join(only0, "parts")), du(os.path.join(both, "parts"))
        print(f"{F} frames (dense default synth), contract dict {raw / 1e6:.2f} MB per sample")
        print("\nStored bytes (writer defaults)")
        print(f"  variant 0 only            {b0 / F / 1e6:7.3f} MB per frame = {b0 / F / raw:.4f}x per sample")
        print(f"  variants 0 + 1 stored     {b01 / F / 1e6:7.3f} MB per frame = {b01 / F / raw:.4f}x per frame, "
              f"{b01 / (2 * F) / raw:.4f}x per sample; the stored variant 1 costs {(b01 - b0) / F / 1e6:.3f} MB "
              f"= {(b01 - b0) / F / raw:.4f}x")

        cache = open_cache(only0)
        aug = OnlineAugmenter(cache.spec["config"] | {"augmentations": 1})
        rows = cache.manifest.to_pylist()
        for i in range(len(cache)):  # warm
            cache[i]
        read_ms = online_ms = float("inf")
        for _ in range(args.rounds):  # interleaved rounds, best CPU time of each
            t = time.process_time()
            stored = [cache[i] for i in range(len(cache))]
            read_ms = min(read_ms, (time.process_time() - t) / F * 1e3)
            t = time.process_time()
            online = [aug(stored[i], rows[i]["scene"], rows[i]["source_frame_id"], 1) for i in range(F)]
            online_ms = min(online_ms, (time.process_time() - t) / F * 1e3)
        same = filled = 0
        worst = 0.0
        labels_equal = True
        for o, (b, _) in zip(online, v1, strict=True):
            m = b["valid"] & o["valid"] & (b["point_index"] == o["point_index"])
            same += int(m.sum())
            filled += int(b["valid"].sum())
            worst = max(worst, float(np.abs(o["features"][:, 0][m] - b["features"][:, 0][m]).max()))
            labels_equal &= all(o[k].tobytes() == b[k].tobytes() for k in ("boxes", "box_valid", "box_num_points",
                                                                            "augmentation", "current_SE3_sensor"))
        per_core = 1e3 / (read_ms + online_ms)
        print(f"\nCPU per sample, one core (best of {args.rounds} rounds)")
        print(f"  read variant 0 from the cache          {read_ms:7.2f} ms")
        print(f"  re-project variant 1 online            {online_ms:7.2f} ms  -> {per_core:.1f} augmented "
              f"samples/s per core (read + re-project)")
        print(f"  build variant 1 from the raw frame     {build_ms:7.2f} ms  (the build's cost of a stored variant)")
        print(f"\nOnline vs built variant 1: {same / filled:.4%} of the built cells hold the same raw point, "
              f"largest range difference there {worst:.2e} m; labels, poses, A bit-equal: {labels_equal}")

        r_stored = stream_rate(both, args.batch, args.rounds)
        r_online = stream_rate(only0, args.batch, args.rounds, augment_online=1)
        print(f"\nCacheStream, 1 worker, batch {args.batch}, median of {args.rounds} epochs (load average "
              f"{os.getloadavg()[0]:.1f}): stored variants {r_stored:.1f} samples/s, augment_online=1 "
              f"{r_online:.1f} samples/s ({r_online / r_stored:.2f}x)")

        if args.flops:
            flops = training_flops(v0[0][0])
            bound = H100_BF16_DENSE_FLOPS / flops
            print(f"\nPaper-sized model (train-default.toml), one 32 x 1088 sample: {flops / 1e9:.1f} GFLOP per "
                  f"training step (fwd + loss + bwd, torch.utils.flop_counter)")
            print(f"  an H100 at its bf16 dense peak ({H100_BF16_DENSE_FLOPS / 1e12:.0f} TFLOP/s, datasheet) eats at "
                  f"most {bound:.0f} samples/s; at 40 % of peak {0.4 * bound:.0f} samples/s")
            for n in (1, 2):
                ms = (n * (read_ms + online_ms) + read_ms) / (n + 1)  # per sample, 1 of n + 1 is variant 0
                print(f"  augment_online={n}: {ms:.1f} CPU-ms per sample -> {bound * ms / 1e3:.0f} cores at peak, "
                      f"{0.4 * bound * ms / 1e3:.0f} at 40 %; stored variants: {read_ms:.1f} CPU-ms -> "
                      f"{bound * read_ms / 1e3:.0f} / {0.4 * bound * read_ms / 1e3:.0f} cores")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
