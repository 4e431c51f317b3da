"""Where a random rvcache read and a stream worker's sample spend their CPU (issue 16).

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_read_profile [--samples 48] [--reads 200]

Same real samples as bench_cache (rvdata.synth -> SampleBuilder), written as the default
cache and as one .npz per sample. Prints CPU ms per sample, interleaved rounds in one
process: np.load, cache[i], its read part (no derivation) and derive_sample alone (compiled
loops and numpy passes); then cProfile's top functions of cache[i] and of the stream as a
DataLoader worker runs it (shared-memory batches, fresh per batch and reused as
StreamLoader's workers reuse them; run here in one process, so without the hand-over). No timing is
asserted anywhere.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLOSC_NTHREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import cProfile  # noqa: E402
import io  # noqa: E402
import pstats  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402


def _rounds(methods: dict[str, Callable[[int], Any]], order: np.ndarray, rounds: int = 4) -> dict[str, float]:
    spent = dict.fromkeys(methods, 0.0)
    per = max(1, len(order) // rounds)
    for r in range(rounds):
        for name, fn in methods.items():
            t = time.process_time()
            for i in order[r * per : (r + 1) * per]:
                fn(int(i))
            spent[name] += time.process_time() - t
    return {k: v / (per * rounds) * 1e3 for k, v in spent.items()}


def _top(fn: Callable[[], Any], n: int, lines: int) -> str:
    pr = cProfile.Profile(time.process_time)  # CPU time: the machine may be shared
    pr.enable()
    fn()
    pr.disable()
    out = io.StringIO()
    st = pstats.Stats(pr, stream=out).sort_stats("tottime")
    st.print_stats(lines)
    text = out.getvalue()
    body = text[text.index("ncalls"):] if "ncalls" in text else text
    return f"  (per call of {n} samples; tottime in s)\n" + "\n".join("  " + x for x in body.splitlines() if x.strip())


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=48)
    ap.add_argument("--reads", type=int, default=200)
    ap.add_argument("--top", type=int, default=14)
    args = ap.parse_args(argv)
    import numcodecs.blosc

    numcodecs.blosc.set_nthreads(1)
    import torch

    torch.set_num_threads(1)
    import rvmodel.batch_buffers as batch_buffers
    import rvmodel.data as data
    from bench.bench_cache import make_samples, read_npz, write_npz
    from rvdata import derive
    from rvdata.cache import open_cache
    from tests.fixtures.cache import make_cache

    work = tempfile.mkdtemp(prefix="bench_read_profile_")
    try:
        pairs = make_samples(work, args.samples)
        url = os.path.join(work, "cache")
        make_cache(url, {"scene": pairs}, samples_per_shard=16)
        npz = write_npz(os.path.join(work, "npz"), [s for s, _ in pairs])
        cache = open_cache(url)
        n = len(cache)
        stored = cache.read_stored(n // 2)
        out = derive.allocate_derived(*stored["range_m"].shape)

        def read_only(i: int) -> Any:
            return cache._read_stored(*cache._locate(i))

        def derive_with(kernels: bool) -> Callable[[int], Any]:
            def fn(_: int) -> Any:
                derive.USE_KERNELS = kernels and derive._kernels.AVAILABLE
                try:
                    return derive.derive_sample(stored, out=out)
                finally:
                    derive.USE_KERNELS = derive._kernels.AVAILABLE
            return fn

        methods = {"np.load (.npz)": lambda i: read_npz(npz[i]), "cache[i]": cache.__getitem__,
                   "  read part (decode, no derive)": read_only,
                   "  derive_sample, compiled loops": derive_with(True),
                   "  derive_sample, numpy passes": derive_with(False)}
        for fn in methods.values():  # warm: page cache, compiled loops, glibc's mmap threshold
            for i in range(n):
                fn(i)
        order = np.random.default_rng(0).integers(0, n, size=args.reads)
        print(f"{n} samples, {args.reads} random reads, CPU ms per sample (interleaved rounds):")
        for name, ms in _rounds(methods, order).items():
            print(f"  {name:34s} {ms:6.2f}")
        print("\ncProfile of cache[i]:")
        print(_top(lambda: [cache[int(i)] for i in order[:100]], 100, args.top))

        def worker_epoch(stream: Any, reuse: bool) -> int:
            """One epoch as a DataLoader worker runs it; ``reuse``: slots freed as each batch
            is dropped (what StreamLoader does once the training process lets go of one)."""
            n = 0
            for batch in iter(stream):
                n += len(batch["index"])
                del batch
                if reuse:
                    stream.lease.zero_()
            return n

        real = data.get_worker_info, batch_buffers.get_worker_info
        fake = lambda: types.SimpleNamespace(id=0, num_workers=1)  # noqa: E731
        data.get_worker_info = batch_buffers.get_worker_info = fake  # type: ignore[assignment]
        try:
            for reuse in (False, True):
                stream = data.CacheStream(url, batch_size=8, seed=0)
                if reuse:
                    stream.lease = torch.zeros((1, batch_buffers.RING_SLOTS), dtype=torch.int8)
                worker_epoch(stream, reuse)
                t = time.process_time()
                worker_epoch(stream, reuse)
                ms = (time.process_time() - t) / stream.num_samples * 1e3
                how = "batch buffers reused" if reuse else "fresh shared memory per batch"
                print(f"\nCacheStream as a DataLoader worker runs it ({how}): {ms:.2f} CPU ms per sample")
                print(_top(lambda: worker_epoch(stream, reuse), stream.num_samples, args.top))  # noqa: B023
        finally:
            data.get_worker_info, batch_buffers.get_worker_info = real  # type: ignore[assignment]
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
