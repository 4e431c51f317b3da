"""Reading an rvcache with zarr-python alone vs rvdata, side by side (schemas/SPEC.md section 10).

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_plain_zarr [--cache CACHE] [--samples 24]
    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_plain_zarr --trig [--cache CACHE]
    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_plain_zarr --facts [--cache CACHE]

Without --cache a small cache is built first in a temporary folder: ``rvdata synth`` (2
scenes x 4 s, nuScenes format) and ``rvdata build nuscenes --augmentations 1`` with the default
config (hdl32: K = 5, 32 x 1088), 118 samples. Ways of reading one sample, in interleaved
rounds over the same random samples, ms per sample (wall and CPU of this process):

  spec-example  SPEC.md section 8's code as written, once per sample: it reads the manifest,
                opens the group and every array, checks each chunk's shard-index entry, reads
                one chunk per array and row, and derives the derived keys with numpy;
  zarr-opened   the stored arrays only, every array opened once beforehand (zarr.open_array),
                ``arr[row]`` per frame array and ``arr[r]`` per sweep row;
  zarr-async    the same reads gathered concurrently on one event loop (zarr.api.asynchronous
                ``open_array``, then ``AsyncArray.getitem``): the frame arrays, then the K sweep
                rows of every sweep array;
  zarr-block    B consecutive frame rows of a part at once (``--block``, default 16 = S: one
                whole shard): ``arr[a:b]`` per frame array and one slice over the sweep rows
                they use per sweep array (consecutive frames share K-1 of their sweeps);
                per sample = the block's time / B;
  rvdata-stored ``rvdata.open_cache(p).read_stored(i)`` (the same stored arrays);
  rvdata        ``rvdata.open_cache(p)[i]`` (the contract dict: stored + derived keys);
  rvdata-many   ``cache.read_many`` of the same blocks (per sample = the block's time / B).

Every way is checked once against rvdata (the same arrays, bit for bit) before timing. Chunks
per sample and store reads per sample are counted through zarr's LoggingStore. ``--trig``
prints instead how numpy's float32 cos / sin / arctan2 compare with float64-then-round, glibc
and numpy's own baseline (non-AVX2) code path, and what each does to the derived keys (SPEC.md
section 5); ``--facts`` the checks of what augmented variants, invalid boxes, box_num_points
and columns hold that SPEC.md sections 3 and 6 quote. No timing is asserted anywhere.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLOSC_NTHREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import asyncio  # noqa: E402
import re  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

SPEC = Path(__file__).resolve().parents[1] / "schemas" / "SPEC.md"
SPHERICAL = ("range_m", "azimuth_rad", "intensity", "elevation_rad", "point_index")
NO_AVX2 = "AVX2 FMA3 F16C AVX"  # NPY_DISABLE_CPU_FEATURES: numpy's baseline float32 loops


def spec_example() -> str:
    text = SPEC.read_text()
    return re.search(r"```python\n(.*?)```", text[text.index("## 8. Worked example"):], re.S).group(1)


def build_small_cache(root: Path) -> str:
    from pipelines.build import build_nuscenes
    from rvdata.synth import generate_nuscenes

    generate_nuscenes(root / "data", scenes=2, seconds=4.0)
    build_nuscenes(root / "data", "v1.0-mini", out=str(root / "cache"), augmentations=1,
                   workers=1, quiet=True)
    return str(root / "cache")


class PlainZarr:
    """A cache read with zarr-python alone, every array of every part opened once
    (``count``: through zarr's LoggingStore, which counts the store's calls)."""

    def __init__(self, cache: str, *, count: bool = False) -> None:
        import pyarrow.parquet as pq
        import zarr
        import zarr.api.asynchronous as zarr_async
        from zarr.storage import LocalStore, LoggingStore

        local = LocalStore(cache, read_only=True)
        self.store = LoggingStore(local, log_level="WARNING") if count else local
        manifest = pq.read_table(f"{cache}/manifest.parquet").select(["part_path", "row"]).to_pydict()
        self.where = list(zip(manifest["part_path"], manifest["row"], strict=True))
        self.arrays: dict[str, dict[str, Any]] = {}
        self.async_arrays: dict[str, dict[str, Any]] = {}
        self.loop = asyncio.new_event_loop()
        for group in sorted(set(manifest["part_path"])):
            names = zarr.open_group(self.store, path=group, mode="r").attrs["rvcache"]["arrays"]
            self.arrays[group] = {n: zarr.open_array(self.store, path=f"{group}/{n}", mode="r") for n in names}
            async def open_all(group: str = group, names: list[str] = names) -> list[Any]:
                return await asyncio.gather(*(zarr_async.open_array(store=self.store, path=f"{group}/{n}",
                                                                    mode="r") for n in names))

            opened = self.loop.run_until_complete(open_all())
            self.async_arrays[group] = dict(zip(names, opened, strict=True))

    @staticmethod
    def assemble(frames: dict[str, Any], sweeps: list[dict[str, Any]]) -> dict[str, Any]:
        """One sample's stored arrays (as rvdata's read_stored gives them) from its rows."""
        out = {k: v for k, v in frames.items() if k != "sweep_rows"}
        for name in SPHERICAL:
            out[name] = np.stack([s[name] for s in sweeps])
        out["warp_index"] = np.stack([s["warp_index"] for s in sweeps[1:]])
        out["current_index"] = out["current_index"].copy()
        out["current_index"][-1] ^= out["warp_index"][-1]
        m = int(out.pop("num_objects"))
        for name in ("boxes", "box_valid", "box_class", "box_id", "box_num_points"):
            out[name] = out[name][:m]
        return out

    def _split(self, group: str) -> tuple[dict[str, Any], dict[str, Any]]:
        arrays = self.arrays[group]
        return ({n[7:]: a for n, a in arrays.items() if n.startswith("frames/")},
                {n[7:]: a for n, a in arrays.items() if n.startswith("sweeps/")})

    def read(self, i: int) -> dict[str, Any]:
        group, row = self.where[i]
        frames, sweeps = self._split(group)
        f = {n: a[row] for n, a in frames.items()}
        return self.assemble(f, [{n: a[int(r)] for n, a in sweeps.items()} for r in f["sweep_rows"]])

    def read_async(self, i: int) -> dict[str, Any]:
        group, row = self.where[i]
        arrays = self.async_arrays[group]

        async def go() -> dict[str, Any]:
            fn = [n for n in arrays if n.startswith("frames/")]
            got = await asyncio.gather(*(arrays[n].getitem(row) for n in fn))
            f = {n[7:]: v for n, v in zip(fn, got, strict=True)}
            rows = [int(r) for r in f["sweep_rows"]]
            sn = [n for n in arrays if n.startswith("sweeps/")]
            got = await asyncio.gather(*(arrays[n].getitem(r) for r in rows for n in sn))
            sweeps = [{n[7:]: got[k * len(sn) + j] for j, n in enumerate(sn)} for k in range(len(rows))]
            return self.assemble(f, sweeps)

        return self.loop.run_until_complete(go())

    def read_block(self, group: str, a: int, b: int) -> list[dict[str, Any]]:
        """Frame rows a..b-1 of one part: one slice per frame array, one per sweep array."""
        frames, sweeps = self._split(group)
        f = {n: arr[a:b] for n, arr in frames.items()}
        lo, hi = int(f["sweep_rows"].min()), int(f["sweep_rows"].max()) + 1
        s = {n: arr[lo:hi] for n, arr in sweeps.items()}
        out = []
        for j in range(b - a):
            rows = [int(r) - lo for r in f["sweep_rows"][j]]
            out.append(self.assemble({n: v[j] for n, v in f.items()},
                                     [{n: v[r] for n, v in s.items()} for r in rows]))
        return out


def same(got: dict[str, Any], want: dict[str, Any], where: str) -> None:
    assert set(got) == set(want), (where, sorted(set(got) ^ set(want)))
    for k, w in want.items():
        g = np.asarray(got[k])
        ok = (list(g) == list(w)) if w.dtype == object else (g.dtype == w.dtype and g.tobytes() == w.tobytes())
        assert ok, f"{where}: {k} differs from rvdata's"


def blocks_of(cache: Any, starts: list[int], block: int) -> list[tuple[str, int, int, list[int]]]:
    """(group, a, b, manifest indices): the B consecutive frame rows a..b-1 of one part from
    each start's row rounded down to a multiple of B (B = S: whole shards), each block once."""
    cols = cache.manifest.select(["part_path", "row"]).to_pydict()
    index = {(g, r): i for i, (g, r) in enumerate(zip(cols["part_path"], cols["row"], strict=True))}
    out, seen = [], set()
    for i in starts:
        g, a = cols["part_path"][i], cols["row"][i] // block * block
        if (g, a) in seen:
            continue
        seen.add((g, a))
        b = a
        while b < a + block and (g, b) in index:
            b += 1
        out.append((g, a, b, [index[(g, r)] for r in range(a, b)]))
    return out


def timed(methods: dict[str, Callable[[Any], int]], items: list[Any], rounds: int) -> dict[str, tuple[float, float]]:
    """Interleaved rounds; each call returns how many samples it read -> (wall ms, CPU ms) per sample."""
    wall = dict.fromkeys(methods, 0.0)
    cpu = dict.fromkeys(methods, 0.0)
    count = dict.fromkeys(methods, 0)
    per = max(1, len(items) // rounds)
    for r in range(rounds):
        chunk = items[r * per:(r + 1) * per]
        for name, fn in methods.items():
            w, c = time.perf_counter(), time.process_time()
            for it in chunk:
                count[name] += fn(it)
            wall[name] += time.perf_counter() - w
            cpu[name] += time.process_time() - c
    return {k: (wall[k] / count[k] * 1e3, cpu[k] / count[k] * 1e3) for k in methods}


def run_reads(url: str, samples: int, block: int, rounds: int) -> None:
    from rvdata import open_cache

    cache = open_cache(url)
    plain = PlainZarr(url)
    rng = np.random.default_rng(0)
    order = [int(i) for i in rng.permutation(len(cache))[:samples]]
    specs = {i: compile(spec_example().replace("i = 0 ", f"i = {i} ", 1), "SPEC.md example", "exec")
             for i in order}

    def spec_example_read(i: int) -> dict[str, Any]:
        scope: dict[str, Any] = {"CACHE": url}
        exec(specs[i], scope)
        return scope["sample"]

    blocks = blocks_of(cache, order, block)[: max(2, samples // block)]
    # every way reads what rvdata reads, checked once before any timing
    i0 = order[0]
    same(spec_example_read(i0), cache[i0], "spec-example")
    same(plain.read(i0), cache.read_stored(i0), "zarr-opened")
    same(plain.read_async(i0), cache.read_stored(i0), "zarr-async")
    g, a, b, idx = blocks[0]
    for got, i in zip(plain.read_block(g, a, b), idx, strict=True):
        same(got, cache.read_stored(i), "zarr-block")

    counted = PlainZarr(url, count=True)
    counted.read(i0)  # warm: what a first read fetches besides (metadata) is not counted
    counted.store.counter.clear()
    counted.read(i0)
    gets = counted.store.counter["get"]
    frames, sweeps = counted._split(counted.where[i0][0])
    K = cache.K
    chunks = len(frames) + K * len(sweeps)
    counted.store.counter.clear()
    for g, a, b, _ in blocks:
        counted.read_block(g, a, b)
    block_gets = counted.store.counter["get"] / sum(len(x[3]) for x in blocks)

    methods: dict[str, Callable[[Any], int]] = {
        "spec-example": lambda i: (spec_example_read(i), 1)[1],
        "zarr-opened": lambda i: (plain.read(i), 1)[1],
        "zarr-async": lambda i: (plain.read_async(i), 1)[1],
        "rvdata-stored": lambda i: (cache.read_stored(i), 1)[1],
        "rvdata": lambda i: (cache[i], 1)[1],
    }
    res = timed(methods, order, rounds)
    res.update(timed({
        "zarr-block": lambda blk: len(plain.read_block(*blk[:3])),
        "rvdata-many": lambda blk: len(cache.read_many(blk[3])),
    }, blocks, rounds))
    base, base_cpu = res["rvdata"]
    print(f"cache: {len(cache)} samples, K={K} H={cache.H} W={cache.W}; {len(order)} random samples, "
          f"blocks of {block} consecutive frame rows, {rounds} interleaved rounds")
    print(f"one sample: {chunks} chunks ({len(frames)} frame arrays + K x {len(sweeps)} sweep arrays); "
          f"zarr-python makes {gets} store reads for them (shard index + chunk each); "
          f"{block_gets:.1f} store reads per sample in blocks")
    print(f"{'way':15s} {'ms/sample':>10s} {'CPU ms':>8s} {'x rvdata[i]':>12s} {'(CPU)':>6s}")
    for name, (w, c) in res.items():
        print(f"{name:15s} {w:10.2f} {c:8.2f} {w / base:12.2f} {c / base_cpu:6.2f}")


def _trig_child(url: str, out: str, samples: list[int]) -> None:
    """Runs SPEC section 8's code on ``samples`` and saves its float32 derived keys (the
    parent runs this under NPY_DISABLE_CPU_FEATURES)."""
    saved = {}
    for i in samples:
        scope: dict[str, Any] = {"CACHE": url}
        exec(compile(spec_example().replace("i = 0 ", f"i = {i} ", 1), "SPEC.md example", "exec"), scope)
        for k in ("features", "warp_offset", "current_offset"):
            saved[f"{i}/{k}"] = scope["sample"][k]
    x = np.random.default_rng(0).uniform(-np.pi, np.pi, 1_000_000).astype(np.float32)
    saved["cos"], saved["sin"] = np.cos(x), np.sin(x)
    np.savez(out, **saved)


def _ulps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ia, ib = (v.view(np.int32).astype(np.int64) for v in (a, b))
    ia, ib = (np.where(v < 0, -(v & 0x7FFFFFFF), v) for v in (ia, ib))
    return np.abs(ia - ib)


def _derived_diffs(got: dict[str, np.ndarray], want: dict[str, Any], acc: dict[str, list[float]]) -> None:
    rng = want["features"][:, 0]
    for key in ("range_current_m", "azimuth_current_rad", "warp_offset", "current_offset"):
        if key.endswith(("_m", "_rad")) and not key.endswith("offset"):
            ch = 3 if key == "range_current_m" else 4
            g, w = got["features"][:, ch], want["features"][:, ch]
            scale = np.maximum(want["features"][:, 3], 1)
        else:
            g, w = got[key], want[key]
            scale = np.maximum(rng[1:] if key == "warp_offset" else rng[-1:], 1)[:, None]
        nz = w != 0
        d = np.abs(g.astype(np.float64) - w)
        ulp = d / np.spacing(np.abs(w)).astype(np.float64)
        a = acc.setdefault(key, [0, 0, 0.0, 0.0, 0.0])
        a[0] += int((g != w)[nz].sum())
        a[1] += int(nz.sum())
        a[2], a[3] = max(a[2], float(d.max())), max(a[3], float(ulp[nz].max()) if nz.any() else 0.0)
        a[4] = max(a[4], float((d / scale).max()))


def _rounded(f: Callable[..., np.ndarray]) -> Callable[..., np.ndarray]:
    """f evaluated in float64 of float32 arguments, then rounded to float32."""
    return lambda *a: f(*(np.asarray(v, np.float64) for v in a)).astype(np.float32)


def run_trig(url: str, samples: int) -> None:
    import ctypes
    import ctypes.util

    from rvdata import open_cache

    cache = open_cache(url)
    picks = list(range(0, len(cache), max(1, len(cache) // samples)))[:samples]
    libm = ctypes.CDLL(ctypes.util.find_library("m"))
    for n, args in (("cosf", 1), ("sinf", 1), ("atan2f", 2)):
        getattr(libm, n).restype = ctypes.c_float
        getattr(libm, n).argtypes = [ctypes.c_float] * args
    rng = np.random.default_rng(0)
    az, el, qx, qy = [], [], [], []
    for i in picks:
        s, d = cache.read_stored(i), cache[i]
        v = s["point_index"] >= 0
        az.append(s["azimuth_rad"][v])
        el.append(s["elevation_rad"][v])
        r, th = d["features"][:, 3][v], d["features"][:, 4][v]
        qx.append((r * np.cos(th)).astype(np.float32))
        qy.append((r * np.sin(th)).astype(np.float32))
    az_all, el_all = np.concatenate(az), np.concatenate(el)
    az_s, el_s = (x[rng.choice(len(x), 100_000, replace=False)] for x in (az_all, el_all))
    qi = rng.choice(sum(map(len, qx)), 100_000, replace=False)
    qx_s, qy_s = np.concatenate(qx)[qi], np.concatenate(qy)[qi]
    print(f"float32 functions on 10^5 values of the cache ({len(picks)} samples), numpy "
          f"{np.__version__}, vs numpy's float32 ufunc:")
    print(f"{'function':16s} {'float64-then-round':>20s} {'glibc':>14s}")
    for name, x, f, g in (("cos(azimuth)", (az_s,), np.cos, libm.cosf), ("sin(azimuth)", (az_s,), np.sin, libm.sinf),
                          ("cos(elevation)", (el_s,), np.cos, libm.cosf), ("sin(elevation)", (el_s,), np.sin, libm.sinf),
                          ("atan2(qy, qx)", (qy_s, qx_s), np.arctan2, libm.atan2f)):
        ours = f(*x)
        rounded = f(*(v.astype(np.float64) for v in x)).astype(np.float32)
        glibc = np.array([g(*map(float, t)) for t in zip(*x, strict=True)], np.float32)
        cells = []
        for other in (rounded, glibc):
            u = _ulps(ours, other)
            cells.append(f"{100 * np.mean(u > 0):5.1f}% (<= {u.max()} ulp)")
        print(f"{name:16s} {cells[0]:>20s} {cells[1]:>14s}")

    text = spec_example()
    r64 = {n: _rounded(f) for n, f in (("cos64", np.cos), ("sin64", np.sin), ("atan64", np.arctan2))}
    alt = text.replace("np.cos(", "cos64(").replace("np.sin(", "sin64(").replace("np.arctan2(", "atan64(")
    with tempfile.TemporaryDirectory() as tmp:
        out = f"{tmp}/child.npz"
        env = dict(os.environ, NPY_DISABLE_CPU_FEATURES=NO_AVX2)
        subprocess.run([sys.executable, "-m", "bench.bench_plain_zarr", "--trig-child", out, "--cache", url,
                        "--picks", ",".join(map(str, picks))], check=True, env=env,
                       cwd=Path(__file__).resolve().parents[1])
        child = dict(np.load(out))
    x = np.random.default_rng(0).uniform(-np.pi, np.pi, 1_000_000).astype(np.float32)
    print(f"numpy's baseline loops (NPY_DISABLE_CPU_FEATURES='{NO_AVX2}') vs this CPU's, 10^6 uniform "
          f"angles: cos {100 * np.mean(child['cos'] != np.cos(x)):.1f}%, sin "
          f"{100 * np.mean(child['sin'] != np.sin(x)):.1f}% differ")
    acc64: dict[str, list[float]] = {}
    acc_base: dict[str, list[float]] = {}
    for i in picks:
        want = cache[i]
        scope: dict[str, Any] = {"CACHE": url, **r64}
        exec(compile(alt.replace("i = 0 ", f"i = {i} ", 1), "SPEC.md example", "exec"), scope)
        _derived_diffs(scope["sample"], want, acc64)
        _derived_diffs({k: child[f"{i}/{k}"] for k in ("features", "warp_offset", "current_offset")}, want, acc_base)
    print(f"SPEC section 8's derived keys vs rvdata's, {len(picks)} samples (non-zero values):")
    for label, acc in (("float64-then-round", acc64), ("numpy baseline loops", acc_base)):
        for key, (n, tot, dmax, umax, rel) in acc.items():
            print(f"  {label:20s} {key:20s} {100 * n / tot:5.1f}% differ, max |d| {dmax:.2e} "
                  f"(<= {umax:.0f} ulp), max |d| / max(r, 1 m) {rel:.1e}")


def run_facts(url: str) -> None:
    """The checks SPEC.md sections 3 and 6 quote, over every sample of the cache (not timings)."""
    from rvdata import open_cache
    from rvdata.augment import augmentation_matrix
    from rvdata.geometry.rotation import wrap_angle

    cache = open_cache(url)
    roi = float(cache.spec["config"]["roi_half_size_m"])
    rows = cache.manifest.select(["scene", "source_frame_id", "variant"]).to_pylist()
    variant0 = {(r["scene"], r["source_frame_id"]): i for i, r in enumerate(rows) if r["variant"] == 0}
    n_aug = poses = moved = kept = beyond = 0
    invalid = invalid_nonzero = count_differs = 0
    cols: dict[int, int] = {}
    at_boundary = 0  # off by one within 1e-4 column of a column boundary (float32 rounding)
    off_two = []
    W = cache.W
    for i, r in enumerate(rows):
        s = cache[i]
        inv = ~s["box_valid"]
        invalid += int(inv.sum())
        invalid_nonzero += int((s["boxes"][inv] != 0).any(axis=-1).sum())
        cells = s["cell_instance"][s["cell_instance"] >= 0]
        count_differs += not np.array_equal(np.bincount(cells, minlength=len(s["boxes"])), s["box_num_points"])
        th = s["features"][:, 1].astype(np.float64)
        c = (th + np.pi) / (2 * np.pi) * W
        col = np.floor(c).astype(np.int64) % W
        d = ((col - np.arange(W) + W // 2) % W - W // 2)[s["valid"]]
        near = (np.abs(c - np.round(c)) < 1e-4)[s["valid"]]
        at_boundary += int(((np.abs(d) == 1) & near).sum())
        for v, c in zip(*np.unique(d, return_counts=True), strict=True):
            cols[int(v)] = cols.get(int(v), 0) + int(c)
        for k, h, w in zip(*np.nonzero(s["valid"] & (np.abs((col - np.arange(W) + W // 2) % W - W // 2) >= 2)),
                           strict=True):
            off_two.append((i, int(k), int(h), int(w), float(s["features"][k, 1, h, w]),
                            (float(np.float32(s["features"][k, 1, h, w])) + np.pi) / (2 * np.pi) * W))
        if r["variant"] == 0:
            continue
        s0 = cache[variant0[(r["scene"], r["source_frame_id"])]]
        n_aug += 1
        poses += s["current_SE3_sensor"].tobytes() == s0["current_SE3_sensor"].tobytes()
        a = augmentation_matrix(s["augmentation"])
        b = s0["boxes"].astype(np.float64)
        m = b.copy()
        m[..., :3] = b[..., :3] @ a[:3, :3].T + a[:3, 3]
        m[..., 6] = wrap_angle(b[..., 6] + s["augmentation"][3])
        m[~s0["box_valid"]] = 0.0
        m = m.astype(np.float32)
        m[..., 6][m[..., 6] >= np.float32(np.pi)] = -np.float32(np.pi)
        moved += m.tobytes() == s["boxes"].tobytes()
        kept += all(list(s[k]) == list(s0[k]) if k == "box_id" else np.array_equal(s[k], s0[k])
                    for k in ("box_id", "box_class", "box_valid", "box_num_points"))
        if len(s["boxes"]):
            beyond = max(beyond, float(np.abs(s["boxes"][:, 0, :2]).max()) - roi)
    print(f"{len(rows)} samples, {n_aug} augmented: poses = variant 0's bit for bit in {poses}; boxes = "
          f"A(variant 0's boxes) bit for bit in {moved}; box_id, box_class, box_valid, box_num_points "
          f"= variant 0's in {kept}; furthest t=0 centre beyond the +-{roi:g} m square: {beyond:.2f} m")
    print(f"invalid boxes: {invalid}, of them not all zero: {invalid_nonzero}")
    print(f"samples whose box_num_points differ from their cells per object: {count_differs}")
    print(f"filled cells: {sum(cols.values())}; column from the stored azimuth minus the cell's column: "
          f"{dict(sorted(cols.items()))}; of those off by one, {at_boundary} lie within 1e-4 "
          f"column of a boundary (the rest: neighbour columns)")
    for i, k, h, w, az, c in off_two:
        print(f"  off by >= 2: sample {i}, sweep {k}, row {h}, column {w}: azimuth {az!r}, c = {c:.7f}")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", help="an existing rvcache 3.x (default: build a small one)")
    p.add_argument("--samples", type=int, default=12, help="random samples to read")
    p.add_argument("--block", type=int, default=16,
                   help="frame rows per block read (default 16 = S, the rows of one shard)")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--trig", action="store_true", help="float32 cos/sin/atan2 figures instead")
    p.add_argument("--facts", action="store_true", help="the checks SPEC sections 3 and 6 quote instead")
    p.add_argument("--trig-child", help=argparse.SUPPRESS)
    p.add_argument("--picks", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.trig_child:
        _trig_child(args.cache, args.trig_child, [int(i) for i in args.picks.split(",")])
        return
    with tempfile.TemporaryDirectory() as tmp:
        url = args.cache or build_small_cache(Path(tmp))
        if args.trig:
            run_trig(url, min(args.samples, 12))
        elif args.facts:
            run_facts(url)
        else:
            run_reads(url, args.samples, args.block, args.rounds)


if __name__ == "__main__":
    main()
