"""`rvmodel train`: train RV-FuseNet on a cache (rvmodel.train.train). DDP: run under torchrun."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from pipelines.commands.args import non_negative_int, positive_int
from rvmodel.config import FUSIONS, TrainConfig

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "train-tiny.toml"


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("train", help="train RV-FuseNet by streaming a cache")
    p.add_argument("--cache", required=True, help="cache URL or path (rvdata.open_cache)")
    p.add_argument("--out", required=True, type=Path, help="run directory (checkpoint, metrics.csv)")
    p.add_argument("--fusion", choices=FUSIONS, help="override model.fusion")
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="train TOML (default: tiny)")
    p.add_argument("--steps", type=positive_int, help="override train.steps (total, also when resuming)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--eval-every", type=non_negative_int, metavar="N",
                   help="override train.eval_every: held-out AP / L2 every N steps into metrics.csv and "
                        "OUT/learning_curve.png (0: never)")
    p.add_argument("--eval-split", action="append", default=None, metavar="SPLIT",
                   help="override train.eval_split (repeatable; default: the splits not trained on)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pipelines.progress import Progress
    from rvmodel.train import train

    cfg = TrainConfig.from_toml(args.config).with_overrides(
        fusion=args.fusion, steps=args.steps, eval_every=args.eval_every,
        eval_split=None if args.eval_split is None else tuple(args.eval_split))
    rank0 = int(os.environ.get("RANK", "0")) == 0  # under torchrun only rank 0 shows a bar
    # a bar on a terminal, a line every 10 s in a log (pipelines.progress)
    bar = None if args.no_progress or not rank0 else Progress(cfg.train.steps, unit="step",
                                                              desc="train")

    def progress(step: int, total: int, row: dict[str, float]) -> None:
        if bar is not None:
            bar.postfix(f"loss={row['loss']:.4f}, lr={row['lr']:.1e}")
            bar.set(step)

    try:
        train(args.cache, args.out, cfg, resume=args.resume, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    return 0
