"""Native range images: which rows and columns keep the sensor's points (issue 15).

Candidates side by side on synthetic nuScenes-format sweeps that look like real LIDAR_TOP
sweeps (every firing written, 32 points per firing, rings, the measured near-point
parallax; tests/rvdata/test_synth.py holds the real figures):

* rows: ``elevation`` (nearest beam elevation, rvcache 1.x) or ``laser`` (row = H-1-ring);
* columns: azimuth columns at W = 1024 / 1088 / 2048 where a cell's loser is dropped
  (``drop``, rvcache 1.x) or moves to the nearer free neighbour column (``neighbour``); and
  firing-order columns (column = point index // 32, W = 1088 >= the most firings), which
  keep every point but are not azimuths, so no warp can use them without each sweep's
  firing-azimuth table (no warp figures).

Per candidate: points >= 1 m kept (worst sweep and mean), kept points in their laser's row,
the warp losses k -> k+1 and k -> current (the SampleBuilder a build uses, every
``--every``-th frame; rvdata.warp_stats), uncompressed bytes of one sample's contract dict,
CPU ms per native image, and full samples (5 sweeps, all maps) per CPU-second.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_native --scenes 2 --seconds 6
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from bench.datasets import synth_dataset  # noqa: E402
from rvdata.config import BuildConfig  # noqa: E402
from rvdata.projection import spherical  # noqa: E402
from rvdata.range_view import SampleBuilder, laser_rows, native_image  # noqa: E402
from rvdata.sensors import HDL32E, SensorSpec  # noqa: E402
from rvdata.warp_stats import sample_warp_loss  # noqa: E402

CANDIDATES: tuple[tuple[str, int, str, str], ...] = (  # (label, W, rows, collisions)
    ("1024 elevation drop (1.x)", 1024, "elevation", "drop"),
    ("1024 laser drop", 1024, "laser", "drop"),
    ("1024 laser neighbour", 1024, "laser", "neighbour"),
    ("1088 elevation drop", 1088, "elevation", "drop"),
    ("1088 laser drop", 1088, "laser", "drop"),
    ("1088 laser neighbour", 1088, "laser", "neighbour"),
    ("2048 laser drop", 2048, "laser", "drop"),
    ("2048 laser neighbour", 2048, "laser", "neighbour"),
)
FIRING_ORDER_W = 1088


def _firing_order_kept(points: np.ndarray, spec: SensorSpec) -> int:
    """Points kept by firing-order columns: cell = (H-1-ring) * W + index // H (laser rows)."""
    h = spec.height
    r, _, _ = spherical(points[:, :3].astype(np.float64))
    keep = r >= spec.min_range_m
    col = np.arange(len(points)) // h
    cells = laser_rows(points, spec) * FIRING_ORDER_W + col
    return len(np.unique(cells[keep & (col < FIRING_ORDER_W)]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--every", type=int, default=3, help="warp figures on every n-th frame")
    args = ap.parse_args()

    from rvdata.frames import assemble_frames
    from rvdata.sources.nuscenes import plan_nuscenes

    version = "v1.0-mini"
    # "-every-firing": datasets of the earlier generator (about 17k points) had other names
    root = synth_dataset(f"native_{args.scenes}x{args.seconds:g}s_seed{args.seed}-every-firing",
                         scenes=args.scenes, seconds=args.seconds, seed=args.seed, sensor="hdl32",
                         version=version)
    config = BuildConfig(sensor="hdl32")
    plans = list(plan_nuscenes(root, version))
    frames = [f for plan in plans for f in assemble_frames(plan, config)]
    sweeps: dict[tuple[str, int], np.ndarray] = {}
    for f in frames:
        for k, idx in enumerate(f.sweep_indices):
            sweeps.setdefault((f.scene, idx), f.points_sensor[k])
    pts = list(sweeps.values())
    returns = [int(np.count_nonzero(np.linalg.norm(p[:, :3], axis=1) >= 1.0)) for p in pts]
    print(f"{args.scenes} synthetic scenes x {args.seconds:g} s (seed {args.seed}): {len(frames)} frames, "
          f"{len(pts)} sweeps, {np.mean([len(p) for p in pts]):.0f} points per sweep, "
          f"{np.mean(returns):.0f} of them >= 1 m\n")
    print("| candidate | kept >= 1 m (worst sweep / mean) | kept in laser row | lost k->k+1 | lost k->current "
          "| MB per sample (raw) | ms per native image (CPU) | samples per CPU-s |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for label, width, rows, collisions in CANDIDATES:
        spec = dataclasses.replace(HDL32E, width=width, native_rows=rows, native_collisions=collisions)  # type: ignore[arg-type]
        kept, in_row = [], []
        t0 = time.process_time()
        for p in pts:
            img = native_image(p, spec)
            kept.append(img.loss.kept)
            in_row.append(int(np.count_nonzero(img.cells // width == 31 - p[img.point_index[img.cells], 4].astype(int))))
        native_ms = (time.process_time() - t0) / len(pts) * 1e3
        builder = SampleBuilder(config, spec=spec)
        inc = cur = src = 0
        nbytes = 0
        t0 = time.process_time()
        samples = 0
        losses = []
        for i, frame in enumerate(frames):
            sample = builder.build(frame)
            samples += 1
            if i % args.every == 0:
                losses.append(sample_warp_loss(sample, spec))
            nbytes = sum(np.asarray(v).nbytes for v in sample.values())
        rate = samples / (time.process_time() - t0)
        for x in losses:
            inc += int(x.incremental_lost.sum())
            cur += int(x.current_lost.sum())
            src += int(x.source_points.sum())
        frac = np.array(kept) / np.array(returns)
        print(f"| {label} | {frac.min():.2%} / {frac.mean():.2%} | {np.sum(in_row) / np.sum(kept):.2%} | "
              f"{inc / src:.2%} | {cur / src:.2%} | {nbytes / 1e6:.2f} | {native_ms:.2f} | {rate:.1f} |")
    t0 = time.process_time()
    fo = [_firing_order_kept(p, HDL32E) for p in pts]
    fo_ms = (time.process_time() - t0) / len(pts) * 1e3
    frac = np.array(fo) / np.array(returns)
    print(f"| firing order, W = {FIRING_ORDER_W} | {frac.min():.2%} / {frac.mean():.2%} | 100.00% | n/a | n/a "
          f"| (as 1088) | {fo_ms:.2f} | n/a |")


if __name__ == "__main__":
    main()
