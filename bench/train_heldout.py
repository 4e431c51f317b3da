"""One row of the README's "Training recipe" table: train the tiny model with overrides on
one split, evaluate on the held-out split, print one JSON line.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.train_heldout NAME --cache data/cache \
        --steps 2000 [--set loss.alpha_t=0.25] [--set 'model.backbone_channels=[32,32,64]']

Runs go to bench/out/train_heldout/NAME (the checkpoint, metrics.csv, eval/).
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    import torch

    from rvmodel.config import TrainConfig
    from rvmodel.evaluate import evaluate
    from rvmodel.train import train

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("name")
    p.add_argument("--cache", required=True)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--split", default="mini_train")
    p.add_argument("--eval-split", default="mini_val")
    p.add_argument("--config", default=str(ROOT / "pipelines" / "configs" / "train-tiny.toml"))
    p.add_argument("--set", action="append", default=[], help="section.key=JSON value (repeatable)")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "train_heldout")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    d = TrainConfig.from_toml(a.config).to_dict()
    d["data"]["split"] = [a.split] if a.split else []
    d["train"].update(steps=a.steps, log_every=10, checkpoint_every=a.steps)
    for kv in a.set:
        key, value = kv.split("=", 1)
        section, name = key.split(".")
        d[section][name] = json.loads(value)
    cfg = TrainConfig.from_dict(d, source="--set")
    run = a.out / a.name
    shutil.rmtree(run, ignore_errors=True)
    t0 = time.process_time()
    train(a.cache, run, cfg)
    train_cpu_s = time.process_time() - t0
    rows = list(csv.DictReader((run / "metrics.csv").open()))[-20:]
    m = evaluate(a.cache, run, run / "eval", splits=(a.eval_split,), num_pictures=2).metrics["mean"]
    print(json.dumps({
        "name": a.name, "set": a.set, "steps": a.steps, "train_cpu_s": round(train_cpu_s),
        "cls_loss_last20": round(sum(float(r["cls_loss"]) for r in rows) / len(rows), 4),
        "ap": m["ap"], "l2_m": m["l2_m"], "l2_zero_motion_m": m["l2_zero_motion_m"],
        "l2_vs_zero_motion": m["l2_vs_zero_motion"],
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
