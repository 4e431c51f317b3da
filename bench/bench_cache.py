"""rvcache storage and read speed, side by side on the same real samples (one core).

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_cache [--samples 32] [--reads 96]

Samples come from the real chain (rvdata.synth nuScenes -> planner -> frames ->
rvdata.range_view.SampleBuilder). The same samples are written as:
  rvcache  storage choices (derive everything / store offsets / store every derived
           array / the writer's default) x codec profiles (CODEC_PROFILES), local disk,
           page cache warm;
  npz      one uncompressed np.savez per sample (the baseline);
  tar      WebDataset-style tar shards of 16 samples, one .npy member per key, read at
           random through a member index;
and read at random, full samples, in interleaved rounds so that load on this shared
machine hits every method alike. zarr-python's default read path (Cache.read_zarr) reads
the default cache; the fast path also reads it from a moto S3 server on 127.0.0.1 (in
its own process, then in-process as the test fixture runs it).
Streaming (issue 16): CacheStream with one DataLoader worker (its batch buffers reused, as
StreamLoader runs it, and fresh per batch) against the same batches read from the npz files
by the same DataLoader machinery (one worker, same collate: the target's baseline,
bench/README.md) and against the npz loop (np.load per sample in the reading process, no
hand-over): each loader runs several epochs in one DataLoader iteration, and samples/s of
wall time are printed for its first epoch (after the first batch: the warm-up) and its
later ones (steady state) apart, in interleaved rounds; the CPU time per sample of each way
of reading in one process is printed beside it.
Ratios are against npz measured in the same run. No timing is asserted anywhere.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLOSC_NTHREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import io  # noqa: E402
import itertools  # noqa: E402
import shutil  # noqa: E402
import tarfile  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

# Codec profiles written side by side (issue 16: "codecs chosen by measurement"), as catalog
# codec strings per stored array; arrays not named keep the catalog's codec. bench_codecs.py
# measures every alternative per array; these are its candidates for whole caches.
LZ4 = "blosc:lz4:5:shuffle"
CODEC_PROFILES: dict[str, dict[str, str]] = {
    "catalog": {},
    "zstd-1": {n: "zstd:1" for n in ("range_m", "azimuth_rad", "intensity", "elevation_rad", "point_index",
                                     "warp_index", "current_index", "warp_offset", "current_offset",
                                     "range_current_m", "azimuth_current_rad", "features")},
    "lz4": {n: LZ4 for n in ("range_m", "intensity", "elevation_rad", "point_index", "warp_index",
                             "current_index", "warp_offset", "current_offset", "range_current_m",
                             "azimuth_current_rad", "features")} | {"azimuth_rad": "zstd:1"},
    "small": {"range_m": "blosc:zstd:3:shuffle", "azimuth_rad": "zstd:1",
              **{n: "blosc:zstd:3:bitshuffle" for n in ("intensity", "elevation_rad", "point_index",
                                                        "warp_index", "current_index")}},
}


class codec_profile:  # noqa: N801 (a context manager used like a function)
    """Write caches with a codec profile: the writer's per-array codec (catalog data) is
    replaced for the arrays the profile names. Readers need nothing: zarr.json says it."""

    def __init__(self, name: str) -> None:
        self.override = CODEC_PROFILES[name]

    def __enter__(self) -> None:
        import dataclasses

        from rvdata.cache import codecs, writer

        self._orig = writer.zarr_serializer
        orig, override = self._orig, self.override

        def serializer(a: Any, chunk: tuple[int, ...]) -> Any:
            if a.name in override:
                a = dataclasses.replace(a, codec=codecs.parse_codec(override[a.name]))
            return orig(a, chunk)

        writer.zarr_serializer = serializer  # type: ignore[assignment]

    def __exit__(self, *exc: Any) -> None:
        from rvdata.cache import writer

        writer.zarr_serializer = self._orig  # type: ignore[assignment]


def make_samples(root: str, n: int) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    from rvdata.config import BuildConfig
    from rvdata.synth import generate_nuscenes
    from tests.fixtures.cache import real_samples

    seconds = max(2.0, n / 10 + 0.6)
    s = generate_nuscenes(os.path.join(root, "ds"), scenes=1, seconds=seconds, seed=3, sensor="hdl32")
    by_scene = real_samples(s.dataroot, s.version, BuildConfig(), frames_per_scene=n, augmented_frames=0)
    return [p for items in by_scene.values() for p in items][:n]


def dict_bytes(sample: dict[str, Any]) -> int:
    return sum(v.nbytes if v.dtype != object else sum(len(x.encode()) for x in v) for v in sample.values())


def write_npz(folder: str, samples: list[dict[str, Any]]) -> list[str]:
    os.makedirs(folder)
    paths = []
    for i, s in enumerate(samples):
        p = os.path.join(folder, f"{i:05d}.npz")
        np.savez(p, **{k: (v.astype(str) if v.dtype == object else v) for k, v in s.items()})
        paths.append(p)
    return paths


def read_npz(path: str) -> dict[str, Any]:
    with np.load(path) as z:
        out = {k: z[k] for k in z.files}
    out["box_id"] = out["box_id"].astype(object)
    return out


def write_tar(folder: str, samples: list[dict[str, Any]], per_shard: int = 16) -> list[tuple[str, dict[str, tuple[int, int]]]]:
    """-> per sample (tar path, {key: (data offset, size)}) found by scanning the tars once."""
    os.makedirs(folder)
    for start in range(0, len(samples), per_shard):
        with tarfile.open(os.path.join(folder, f"shard-{start // per_shard:05d}.tar"), "w") as tar:
            for i in range(start, min(start + per_shard, len(samples))):
                for k, v in samples[i].items():
                    buf = io.BytesIO()
                    np.save(buf, v.astype(str) if v.dtype == object else v, allow_pickle=False)
                    info = tarfile.TarInfo(f"{i:05d}.{k}.npy")
                    info.size = buf.tell()
                    buf.seek(0)
                    tar.addfile(info, buf)
    index: list[tuple[str, dict[str, tuple[int, int]]]] = [("", {}) for _ in samples]
    for name in sorted(os.listdir(folder)):
        path = os.path.join(folder, name)
        with tarfile.open(path) as tar:
            for m in tar.getmembers():
                num, key, _ = m.name.split(".")
                index[int(num)] = (path, {**index[int(num)][1], key: (m.offset_data, m.size)})
    return index


def read_tar(entry: tuple[str, dict[str, tuple[int, int]]]) -> dict[str, Any]:
    path, members = entry
    out = {}
    with open(path, "rb") as f:
        for key, (off, size) in members.items():
            f.seek(off)
            out[key] = np.lib.format.read_array(io.BytesIO(f.read(size)), allow_pickle=False)
    out["box_id"] = out["box_id"].astype(object)
    return out


def du(path: str) -> int:
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs)


def timed_rounds(methods: dict[str, Callable[[int], Any]], n: int, reads: int, rounds: int = 4) -> dict[str, float]:
    """samples/s of each method over ``reads`` random reads, interleaved in rounds."""
    rng = np.random.default_rng(0)
    order = rng.integers(0, n, size=reads)
    spent = dict.fromkeys(methods, 0.0)
    for fn in methods.values():  # warm: page cache, shard indexes, scratch buffers
        for i in range(n):
            fn(i)
    per = max(1, reads // rounds)
    for r in range(rounds):
        chunk = order[r * per : (r + 1) * per]
        for name, fn in methods.items():
            t = time.perf_counter()
            for i in chunk:
                fn(int(i))
            spent[name] += time.perf_counter() - t
    return {name: per * rounds / s for name, s in spent.items()}


def stream_rates(url: str, npz: list[str], *, batch_size: int, rounds: int, epochs: int, workers: int = 1
                 ) -> dict[str, tuple[float, float, float, float]]:
    """Per way of streaming, medians over ``rounds`` of a new loader running ``epochs``
    epochs: (samples/s of wall time, worker CPU ms per sample) of its first epoch after its
    first batch (the warm-up: a worker's first batches allocate its buffers), then of its
    later epochs (steady state). CacheStream through StreamLoader (one DataLoader iteration
    for every epoch), and the same batches of the same epochs read from npz files by one
    DataLoader iteration with ``workers`` workers and the same collate."""
    from torch.utils.data import DataLoader, IterableDataset

    from rvmodel.data import CacheStream, StreamLoader, collate

    class NpzStream(IterableDataset):  # type: ignore[type-arg]
        def __init__(self, batches: list[np.ndarray]) -> None:
            self.batches = batches

        def __iter__(self) -> Any:
            from torch.utils.data import get_worker_info

            info = get_worker_info()
            wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
            for idx in self.batches[wid::nw]:
                yield collate([read_npz(npz[int(i)]) for i in idx], idx.tolist())

    def worker_cpu(loader: Any) -> float:
        """CPU seconds the (first) worker process has used so far (Linux /proc)."""
        dl = getattr(loader, "_it", loader)  # StreamLoader wraps the DataLoader iterator
        with open(f"/proc/{dl._workers[0].pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def run(make: Callable[[], Any]) -> tuple[float, float, float, float]:
        it = iter(make())
        next(it)  # worker started, first batch delivered
        marks = [(time.perf_counter(), worker_cpu(it), 0)]
        for n_batches in (per_epoch - 1, (epochs - 1) * per_epoch):
            got = sum(len(next(it)["index"]) for _ in range(n_batches))
            marks.append((time.perf_counter(), worker_cpu(it), got))
        if hasattr(it, "close"):
            it.close()
        out: list[float] = []
        for (t0, c0, _), (t1, c1, got) in itertools.pairwise(marks):
            out += [got / (t1 - t0), (c1 - c0) / got * 1e3]
        return out[0], out[1], out[2], out[3]

    stream = CacheStream(url, batch_size=batch_size, seed=0)
    per_epoch = len(stream)
    batches = [b for e in range(epochs) for b in stream.batches(e)]
    methods = {
        f"CacheStream, {workers} worker": lambda: StreamLoader(CacheStream(url, batch_size=batch_size, seed=0),
                                                               num_workers=workers),
        "  same, fresh buffers per batch": lambda: StreamLoader(CacheStream(url, batch_size=batch_size, seed=0),
                                                                num_workers=workers, reuse_buffers=False),
        f"npz via DataLoader, {workers} worker": lambda: DataLoader(NpzStream(batches), batch_size=None,
                                                                    num_workers=workers),
    }
    rates: dict[str, list[tuple[float, float, float, float]]] = {k: [] for k in methods}
    for _ in range(rounds):
        for name, make in methods.items():
            rates[name].append(run(make))
    return {k: tuple(float(np.median([r[j] for r in v])) for j in range(4)) for k, v in rates.items()}  # type: ignore[misc]


def stream_cpu(url: str, npz: list[str], *, batch_size: int, rounds: int) -> dict[str, float]:
    """CPU-ms per sample in one process (what one DataLoader worker spends, without the
    hand-over to the training process), best of interleaved rounds, in the stream's order."""
    from rvdata.cache import open_cache
    from rvmodel.data import CacheStream

    cache = open_cache(url)
    stream = CacheStream(url, batch_size=batch_size, seed=0)
    batches = stream.batches(0)
    n = sum(len(b) for b in batches)
    methods: dict[str, Callable[[], Any]] = {
        "np.load loop (stream order)": lambda: [read_npz(npz[int(i)]) for b in batches for i in b],
        "cache[i] per sample": lambda: [cache[int(i)] for b in batches for i in b],
        "cache.read_many per batch": lambda: [cache.read_many(b) for b in batches],
        "CacheStream in-process (+ collate)": lambda: list(iter(stream)),
    }
    best = dict.fromkeys(methods, float("inf"))
    for _ in range(rounds):
        for name, fn in methods.items():
            t = time.process_time()
            fn()
            best[name] = min(best[name], (time.process_time() - t) / n * 1e3)
    return best


def _s3_servers() -> Any:
    """moto in its own process (client and server do not share one GIL), then in-process."""
    import socket
    import subprocess
    import sys

    from tests.fixtures.s3 import S3Server, start_s3_server

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    env = {**os.environ, "AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing"}
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    endpoint = f"http://127.0.0.1:{port}"
    so = {"key": "testing", "secret": "testing",
          "client_kwargs": {"endpoint_url": endpoint, "region_name": "us-east-1"}}
    server = S3Server(endpoint_url=endpoint, bucket="bench", storage_options=so)
    deadline = time.monotonic() + 30
    while True:
        try:
            server.filesystem().call_s3("create_bucket", Bucket="bench")
            break
        except Exception:
            if time.monotonic() > deadline:
                proc.kill()
                raise
            time.sleep(0.3)
    def stop() -> None:
        proc.terminate()
        proc.wait()

    yield "own process", server, stop
    threaded, handle = start_s3_server("bench2")
    yield "ThreadedMotoServer in the reader's process", threaded, handle.stop


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--reads", type=int, default=96)
    ap.add_argument("--s3-reads", type=int, default=24)
    ap.add_argument("--no-s3", action="store_true")
    ap.add_argument("--no-stream", action="store_true")
    ap.add_argument("--profiles", default="zstd-1,lz4,small",
                    help=f"codec profiles, comma-separated, of {list(CODEC_PROFILES)}")
    ap.add_argument("--stores", default="derive-all,+offsets,store-all",
                    help="which derived arrays the caches store: derive-all, +offsets, store-all, default")
    ap.add_argument("--stream-rounds", type=int, default=3)
    ap.add_argument("--stream-epochs", type=int, default=4,
                    help="epochs per loader: the first (warm-up) and the later ones (steady state) apart")
    ap.add_argument("--batch", type=int, default=8, help="stream batch size")
    ap.add_argument("--keep", help="work folder to keep (default: a temp folder, removed)")
    args = ap.parse_args(argv)

    import numcodecs.blosc

    numcodecs.blosc.set_nthreads(1)
    from rvdata.cache import inspect_cache, open_cache
    from rvdata.derive import OFFSET_KEYS, OPTIONAL_STORED_KEYS
    from tests.fixtures.cache import make_cache

    work = args.keep or tempfile.mkdtemp(prefix="bench_cache_")
    try:
        t0 = time.perf_counter()
        pairs = make_samples(work, args.samples)
        samples = [s for s, _ in pairs]
        n = len(samples)
        raw = float(np.mean([dict_bytes(s) for s in samples]))
        print(f"{n} real samples (K={samples[0]['features'].shape[0]}, H x W = "
              f"{samples[0]['valid'].shape[1]} x {samples[0]['valid'].shape[2]}), "
              f"{raw / 1e6:.2f} MB each as the contract dict; made in {time.perf_counter() - t0:.0f} s")

        stores: dict[str, tuple[str, ...] | None] = {
            "derive-all": (), "+offsets": OFFSET_KEYS, "store-all": OPTIONAL_STORED_KEYS, "default": None}
        choices = [("default", "catalog")] + [(st, prof) for prof in args.profiles.split(",")
                                              for st in args.stores.split(",")]
        caches = {}
        for store, prof in dict.fromkeys(choices):
            label = "rvcache default" if (store, prof) == ("default", "catalog") else f"rvcache {store} {prof}"
            url = os.path.join(work, f"{store.strip('+')}_{prof}_cache")
            with codec_profile(prof):
                make_cache(url, {"scene": pairs}, samples_per_shard=16, store=stores[store])
            caches[label] = url
        npz = write_npz(os.path.join(work, "npz"), samples)
        tar = write_tar(os.path.join(work, "tar"), samples)

        print("\nBytes per sample (x the uncompressed contract dict)")
        sizes = {label: du(os.path.join(url, "parts")) / n for label, url in caches.items()}
        sizes["npz (uncompressed)"] = du(os.path.join(work, "npz")) / n
        sizes["tar (WebDataset-style)"] = du(os.path.join(work, "tar")) / n
        for label, b in sizes.items():
            print(f"  {label:30s} {b / 1e6:8.3f} MB  {b / raw:6.3f}x")

        opened = {label: open_cache(url) for label, url in caches.items()}
        default = opened["rvcache default"]
        for i in range(n):  # the cache returns exactly what was built
            got = default[i]
            assert all(got[k].tobytes() == samples[i][k].tobytes() for k in samples[i] if samples[i][k].dtype != object)
        methods: dict[str, Callable[[int], Any]] = {"npz (np.load)": lambda i: read_npz(npz[i])}
        for label, c in opened.items():
            methods[label] = c.__getitem__
        methods["zarr-python, default cache"] = default.read_zarr
        methods["tar (WebDataset-style)"] = lambda i: read_tar(tar[i])
        rates = timed_rounds(methods, n, args.reads)
        base = rates["npz (np.load)"]
        zr = rates["zarr-python, default cache"]
        print(f"\nRandom full-sample reads, one core, page cache warm ({args.reads} reads per method)")
        print(f"  {'method':30s} {'samples/s':>10s} {'x npz':>7s} {'x zarr-py':>9s}")
        for label, r in rates.items():
            print(f"  {label:30s} {r:10.1f} {r / base:7.2f} {r / zr:9.2f}")

        if not args.no_stream:
            load = os.getloadavg()[0]
            t_cpu = time.process_time()
            srates = stream_rates(caches["rvcache default"], npz, batch_size=args.batch, rounds=args.stream_rounds,
                                  epochs=args.stream_epochs)
            loop = rates["npz (np.load)"]
            per_epoch = -(-n // args.batch)
            print(f"\nStreaming, default cache, batch {args.batch}: a new loader per round runs "
                  f"{args.stream_epochs} epochs of {n} samples ({per_epoch} batches); median of "
                  f"{args.stream_rounds} rounds (load average {load:.1f} before, {os.getloadavg()[0]:.1f} after; "
                  f"reading process CPU {time.process_time() - t_cpu:.1f} s)")
            like = srates["npz via DataLoader, 1 worker"]
            print("  target (issue 16, bench/README.md): CacheStream >= 2x the same batches of the npz files "
                  "through the same one-worker DataLoader and collate (like for like: both pay the hand-over)")
            print("  first epoch: after the loader's first batch (warm-up: the worker's first batches allocate "
                  f"its buffers); later epochs: epochs 2-{args.stream_epochs} (steady state)")
            print(f"  {'':36s} {'first epoch':>29s}   {'later epochs':>29s}")
            print(f"  {'method':36s} {'samples/s':>10s} {'x npz DL':>8s} {'CPU ms':>9s}   "
                  f"{'samples/s':>10s} {'x npz DL':>8s} {'CPU ms':>9s}  (CPU: the worker's, per sample)")
            print(f"  {'npz loop (np.load, random reads)':36s} {loop:10.1f} {loop / like[0]:8.2f} {'':9s}   "
                  f"{loop:10.1f} {loop / like[2]:8.2f}")
            for label, (r0, ms0, r1, ms1) in srates.items():
                print(f"  {label:36s} {r0:10.1f} {r0 / like[0]:8.2f} {ms0:9.2f}   {r1:10.1f} {r1 / like[2]:8.2f} "
                      f"{ms1:9.2f}")
            cpu = stream_cpu(caches["rvcache default"], npz, batch_size=args.batch, rounds=args.stream_rounds)
            base_ms = cpu["np.load loop (stream order)"]
            print(f"  CPU per sample in one process, best of {args.stream_rounds} rounds:")
            for label, ms in cpu.items():
                print(f"    {label:38s} {ms:6.2f} ms = {base_ms / ms:5.2f}x the np.load loop's samples per CPU-second")

        if not args.no_s3:
            b = sizes["rvcache default"]
            for where, server, stop in _s3_servers():
                try:
                    url = server.url("cache")
                    server.filesystem().put(caches["rvcache default"] + "/", url + "/", recursive=True)
                    c = open_cache(url, **server.storage_options)
                    c[0]
                    order = np.random.default_rng(1).integers(0, n, size=args.s3_reads)
                    t = time.perf_counter()
                    for i in order:
                        c[int(i)]
                    dt = time.perf_counter() - t
                    t = time.perf_counter()
                    for k in range(0, len(order), 8):
                        c.read_many(order[k : k + 8])
                    dt8 = time.perf_counter() - t
                    print(f"\nS3-compatible server (moto, 127.0.0.1, {where}), default cache, fast path, "
                          f"{len(order)} random reads: one by one {len(order) / dt:.1f} samples/s "
                          f"({len(order) * b / dt / 1e6:.1f} MB/s of stored bytes); read_many by 8 "
                          f"{len(order) / dt8:.1f} samples/s ({len(order) * b / dt8 / 1e6:.1f} MB/s)")
                finally:
                    stop()

        print("\nPer-array compression, default cache (rvdata inspect)")
        print(inspect_cache(caches["rvcache default"]).to_text())
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
