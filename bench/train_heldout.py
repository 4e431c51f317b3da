"""One row of docs/training.md's tables: train the tiny model with overrides on
one split, evaluate on the held-out split, print one JSON line.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.train_heldout NAME --cache data/cache \
        --steps 2000 [--set loss.alpha_t=0.25] [--set 'model.backbone_channels=[32,32,64]']

Runs go to bench/out/train_heldout/NAME (the checkpoint, metrics.csv, eval/).
``--also CACHE`` evaluates as well on every third sample of a cache built from another seed
(scenes of another world: a held-out set 5x the size of one mini_val scene).
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def every_third(cache_url: str, run: Path) -> dict:
    """Held-out metrics ("mean" over classes) of the run on every third sample of a cache,
    through the training crop, with the default decoding."""
    from rvdata import open_cache
    from rvmodel.checkpoint import load_model
    from rvmodel.data import CroppedCache
    from rvmodel.evaluate import measure

    model, cfg = load_model(run)
    model.eval()
    cache = CroppedCache(open_cache(cache_url), cfg.data.crop_width, cfg.data.crop_center_deg)
    ego = cache.manifest.column("ego_speed_mps").to_numpy(zero_copy_only=False)
    return measure(model, cache, list(range(0, len(cache), 3)), ego_speed_mps=ego)["mean"]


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
    p.add_argument("--also", help="a second cache (another synth seed): evaluate on every 3rd sample")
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
    out = {
        "name": a.name, "set": a.set, "steps": a.steps, "train_cpu_s": round(train_cpu_s),
        "cls_loss_last20": round(sum(float(r["cls_loss"]) for r in rows) / len(rows), 4),
        "ap": m["ap"], "l2_m": m["l2_m"], "l2_zero_motion_m": m["l2_zero_motion_m"],
        "l2_vs_zero_motion": m["l2_vs_zero_motion"],
    }
    if a.also:
        also = every_third(a.also, run)
        out["also"] = {k: also[k] for k in ("ap", "l2_m", "l2_zero_motion_m", "l2_vs_zero_motion")}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
