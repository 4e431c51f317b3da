"""What the motion prior's velocity estimators cost in a CPU training step, side by side in
one run.

``model.motion_prior_estimator``: "mean" (the row segment's mean of the offsets'
velocities), "median" (its median per axis) and "track" (the median along the ray, the
segment's tracked centroid across it, with the committed ``motion_prior_track_agree_mps``).
Interleaved over several rounds (contention hits all alike), on real batches of the tiny config
(pipelines/configs/train-tiny.toml): the estimator alone (``rvmodel.model.measured_velocity``)
and one whole optimisation step (forward, loss, backward, Adam) of a model built with each.
Prints ms per batch and the ratio to "mean". One thread.

    .venv/bin/python -m bench.bench_prior [--cache CACHE] [--batches 6] [--rounds 5]

Without --cache, bench_stream's cache is built (synthetic nuScenes, 2 scenes x 4 s).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_v] = "1"

import statistics  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402

import torch  # noqa: E402

from bench.bench_loss import tiny_bench_setup  # noqa: E402
from rvmodel import loss as loss_mod  # noqa: E402
from rvmodel.config import PRIOR_ESTIMATORS  # noqa: E402
from rvmodel.model import RVFuseNet, measured_velocity  # noqa: E402
from rvmodel.segments import row_segments  # noqa: E402
from rvmodel.targets import build_targets  # noqa: E402


def main() -> int:
    args, cfg, batches = tiny_bench_setup(__doc__)
    targets = [build_targets(b, min_motion_m=cfg.loss.min_motion_m) for b in batches]
    keys = [row_segments(b["features"][:, -1], b["valid"][:, -1]) for b in batches]
    m = cfg.model
    models, opts = {}, {}
    for name in PRIOR_ESTIMATORS:
        torch.manual_seed(0)
        models[name] = RVFuseNet(replace(m, motion_prior=True, motion_prior_pool=True, motion_prior_estimator=name))
        opts[name] = torch.optim.Adam(models[name].parameters(), lr=1e-3)

    def estimate(name: str) -> None:
        for b, k in zip(batches, keys, strict=True):
            measured_velocity(b, k, m.motion_prior_max_mps, pool=True, estimator=name,
                              track_agree_mps=m.motion_prior_track_agree_mps)

    def train_step(name: str) -> None:
        for b, tg in zip(batches, targets, strict=True):
            terms = loss_mod.rv_loss(models[name](b), tg, cfg.loss)
            opts[name].zero_grad()
            terms.total(cfg.loss.regression_weight).backward()
            opts[name].step()

    times: dict[tuple[str, str], list[float]] = {(n, w): [] for n in PRIOR_ESTIMATORS for w in ("prior", "step")}
    for r in range(args.rounds + 1):  # round 0 warms up
        for name in PRIOR_ESTIMATORS:
            for what, run in (("prior", estimate), ("step", train_step)):
                t0 = time.perf_counter()
                run(name)
                if r:
                    times[(name, what)].append((time.perf_counter() - t0) / len(batches))
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"batch {cfg.data.batch_size} (crop {cfg.data.crop_width}), {args.rounds} rounds x "
          f"{len(batches)} batches, medians, one thread; track_agree_mps {m.motion_prior_track_agree_mps:g}")
    print(f"{'estimator':<12}{'prior ms':>10}{'step ms':>10}{'step / mean':>13}")
    for name in PRIOR_ESTIMATORS:
        p, s = med[(name, "prior")], med[(name, "step")]
        print(f"{name:<12}{1e3 * p:>10.1f}{1e3 * s:>10.1f}{s / med[('mean', 'step')]:>13.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
