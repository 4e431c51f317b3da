"""Cost of the held-out evaluation during training (``[train] eval_every``, rvmodel.learning_curve).

Two trainings of the same config in this one process, one after the other: without
held-out evaluation, then with it every ``--eval-every`` steps on ``--eval-samples``
held-out samples. CPU time (``time.process_time``, this process) is compared, so the
ratio holds on a loaded machine; wall time is printed beside it.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_learning_curve --cache CACHE \\
        --config pipelines/configs/train-tiny.toml --split mini_train --steps 500 --eval-every 250
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from rvmodel.config import TrainConfig
from rvmodel.train import train


def _timed(cache: str, run: Path, cfg: TrainConfig) -> tuple[float, float]:
    c0, w0 = time.process_time(), time.perf_counter()
    train(cache, run, cfg)
    return time.process_time() - c0, time.perf_counter() - w0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bench_learning_curve", description=__doc__.splitlines()[0])
    p.add_argument("--cache", required=True)
    p.add_argument("--config", type=Path, default=Path("pipelines/configs/train-tiny.toml"))
    p.add_argument("--split", action="append", default=None, help="training split(s) (default: the config's)")
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--eval-every", type=int, default=250)
    p.add_argument("--eval-samples", type=int, default=64)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = TrainConfig.from_toml(args.config)
    data = cfg.data if args.split is None else replace(cfg.data, split=tuple(args.split))
    base = replace(cfg, data=data, train=replace(cfg.train, steps=args.steps, checkpoint_every=args.steps,
                                                 eval_every=0, eval_max_samples=args.eval_samples))
    with tempfile.TemporaryDirectory() as tmp:
        plain = _timed(args.cache, Path(tmp) / "plain", base)
        curve_run = Path(tmp) / "curve"
        curve = _timed(args.cache, curve_run, replace(base, train=replace(base.train, eval_every=args.eval_every)))
        with (curve_run / "metrics.csv").open(newline="") as f:
            evals = [r for r in csv.DictReader(f) if r["heldout_samples"]]
    print(f"| {args.steps} steps, batch {base.data.batch_size}, crop {base.data.crop_width} | CPU s | wall s |")
    print("|---|---|---|")
    print(f"| training only | {plain[0]:.1f} | {plain[1]:.1f} |")
    print(f"| + held-out every {args.eval_every} steps ({len(evals)} evaluations x "
          f"{evals[0]['heldout_samples'] if evals else 0} samples) | {curve[0]:.1f} | {curve[1]:.1f} |")
    print(f"| added | {100 * (curve[0] / plain[0] - 1):+.1f}% | {100 * (curve[1] / plain[1] - 1):+.1f}% |")
    for r in evals:
        print(f"step {r['step']}: held-out wall {r['heldout_s']} s, AP@0.5 {r['heldout_ap_0.5']}, "
              f"L2 3s {r['heldout_l2_3s_m']} m (zero motion {r['heldout_zero_motion_l2_3s_m']} m)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
