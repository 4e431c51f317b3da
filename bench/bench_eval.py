"""Evaluation kernels benchmark, each side by side with a reference in the same run:

* ``bev_iou`` (vectorised Sutherland-Hodgman) vs a shapely polygon loop, on detections x
  ground truth of a 100 m scene (sparse overlaps) and on a dense cluster (all overlap);
  the max |difference| is printed too.
* ``mean_shift`` (binned, LaserNet) vs scikit-learn's ``MeanShift(bin_seeding=True)`` on
  the predicted centres of a full 32 x 1024 frame's foreground cells; agreement is the
  adjusted Rand index of the two clusterings.
* ``decode`` of a whole frame (threshold, mean shift, aggregation, NMS), for scale.

With ``--cache URL`` it also decodes oracle per-cell predictions (every cell on object j
predicts j's ground truth, plus ``--noise`` metres) for the cache's samples of ``--split``
and prints the metrics: a check of decode + metrics on real cell labels.

The timings take the best of ``--repeats`` runs of each side, one after the other.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_eval --repeats 3 [--cache CACHE --split mini_val]
"""

from __future__ import annotations

import argparse
import os
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402


def _timed(fn, repeats: int) -> tuple[float, object]:  # type: ignore[no-untyped-def]
    best, out = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def _shapely_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    from shapely.geometry import Polygon

    from rvdata.geometry.boxes import boxes_bev_polygons

    pa = [Polygon(p) for p in boxes_bev_polygons(a)]
    pb = [Polygon(p) for p in boxes_bev_polygons(b)]
    out = np.zeros((len(a), len(b)))
    for i, x in enumerate(pa):
        for j, y in enumerate(pb):
            if x.intersects(y):
                inter = x.intersection(y).area
                out[i, j] = inter / (x.area + y.area - inter)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cache", default=None)
    ap.add_argument("--split", default="mini_val")
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.1, 0.3])
    args = ap.parse_args()
    if args.cache:
        oracle(args.cache, args.split, args.noise)
    from sklearn.cluster import MeanShift
    from sklearn.metrics import adjusted_rand_score

    from rvmodel.decode import DecodeConfig, decode, mean_shift
    from rvmodel.metrics import bev_iou
    from tests.rvmodel.eval_factories import cells_from_ground_truth, make_ground_truth

    rng = np.random.default_rng(0)
    rows = []

    def boxes(n: int, spread: float) -> np.ndarray:
        return np.c_[rng.uniform(-spread, spread, (n, 2)), rng.uniform(3.5, 5, n), rng.uniform(1.6, 2.1, n),
                     rng.uniform(-np.pi, np.pi, n)]

    for name, a, b in (("iou scene 200 det x 60 GT", boxes(200, 50), boxes(60, 50)),
                       ("iou dense 60 x 60", boxes(60, 1.5), boxes(60, 1.5))):
        t_ours, ours = _timed(lambda a=a, b=b: bev_iou(a, b), args.repeats)
        t_ref, ref = _timed(lambda a=a, b=b: _shapely_iou(a, b), args.repeats)
        err = float(np.abs(np.asarray(ours) - np.asarray(ref)).max())
        rows.append((name, t_ours, "shapely loop", t_ref, f"max |diff| {err:.1e}"))

    gt = make_ground_truth(36, seed=0, spacing_m=14.0)
    cells_boxes, ls, prob = cells_from_ground_truth(gt, cells_per_object=300, noise_m=0.3,
                                                   background_cells=20000, seed=0)
    fg = prob[:, 1] >= 0.5
    centres = cells_boxes[fg, 0, :2]
    t_ours, (labels, modes) = _timed(lambda: mean_shift(centres, 1.0, 5), args.repeats)  # type: ignore[misc]
    t_ref, ref_labels = _timed(lambda: MeanShift(bandwidth=1.0, bin_seeding=True).fit_predict(centres),
                               args.repeats)
    ari = adjusted_rand_score(ref_labels, labels)
    rows.append((f"mean shift {len(centres)} centres", t_ours, "sklearn MeanShift(bin_seeding)", t_ref,
                 f"{len(modes)} vs {len(set(ref_labels.tolist()))} clusters, ARI {ari:.3f}"))
    t_dec, det = _timed(lambda: decode(cells_boxes, ls, prob, DecodeConfig(), points_xy=cells_boxes[:, 0, :2]),
                        args.repeats)
    rows.append((f"decode frame, {len(prob)} cells", t_dec, "-", float("nan"), f"{len(det)} detections of 36"))

    print(f"{'case':38s} {'ours (ms)':>10s}  {'reference':32s} {'ref (ms)':>10s} {'speed-up':>9s}  note")
    for name, t1, ref_name, t2, note in rows:
        speed = f"{t2 / t1:8.1f}x" if t2 == t2 else "        -"
        print(f"{name:38s} {1e3 * t1:10.2f}  {ref_name:32s} {1e3 * t2:10.2f} {speed}  {note}")


def oracle(url: str, split: str, noises: list[float]) -> None:
    from rvdata import open_cache
    from rvmodel.data import select_samples
    from rvmodel.decode import decode
    from rvmodel.metrics import EvalConfig, MetricAccumulator
    from tests.rvmodel.eval_factories import cells_from_sample

    cache = open_cache(url)
    idx = select_samples(cache.manifest, split=(split,), variants=(0,))
    ego = cache.manifest.column("ego_speed_mps").to_numpy(zero_copy_only=False)
    samples = [cache[int(i)] for i in idx]
    print(f"oracle decode on {url} split {split}: {len(idx)} samples")
    print(f"{'noise (m)':>9s} {'GT':>5s} {'det':>5s} {'AP0.7 %':>8s} {'AP0.5 %':>8s} {'L2 0s cm':>9s} "
          f"{'L2 1s cm':>9s} {'L2 3s cm':>9s} {'decode ms/sample':>17s}")
    for noise in noises:
        acc = MetricAccumulator(EvalConfig())
        t_dec = 0.0
        for i, s in zip(idx, samples, strict=True):
            cells = cells_from_sample(s, noise_m=noise, seed=int(i))
            t = time.perf_counter()
            det = decode(*cells)
            t_dec += time.perf_counter() - t
            acc.add(det_boxes=det.boxes, det_scores=det.score, det_labels=det.label, boxes=s["boxes"],
                    box_valid=s["box_valid"], box_class=s["box_class"], box_num_points=s["box_num_points"],
                    ego_speed_mps=float(ego[i]))
        c = acc.compute()["classes"]["1"]
        l2 = c["l2_m"]
        print(f"{noise:9.2f} {c['num_gt']:5d} {c['num_det']:5d} {100 * c['ap']['0.7']:8.1f} {100 * c['ap']['0.5']:8.1f} "
              f"{100 * l2['0']:9.1f} {100 * l2['1']:9.1f} {100 * l2['3']:9.1f} {1e3 * t_dec / len(idx):17.1f}")


if __name__ == "__main__":
    main()
