"""What the corner loss costs in a CPU training step: the fused Laplace KL against its
two-part definition, side by side in one run.

Measures, interleaved over several rounds (so contention hits both alike), on real batches
of the tiny config (pipelines/configs/train-tiny.toml, its batch size and crop):
* loss: rv_loss forward + backward from fixed model outputs, with
  ``rvmodel.loss.scaled_laplace_kl`` (one autograd function on contiguous tensors) and with
  ``two_part_laplace_kl`` (the definition from detached copies, the earlier implementation);
* step: one whole optimisation step (model forward, loss, backward, Adam) with each.
Prints ms per batch, the ratio fused / two-part and the loss's share of a step. One thread.

    .venv/bin/python -m bench.bench_loss [--cache CACHE] [--batches 6] [--rounds 5]

Without --cache, bench_stream's cache is built (synthetic nuScenes, 2 scenes x 4 s).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

from bench.bench_stream import ROOT, build_cache  # noqa: E402
from rvmodel import loss as loss_mod  # noqa: E402
from rvmodel.config import TrainConfig  # noqa: E402
from rvmodel.data import CacheStream, StreamLoader  # noqa: E402
from rvmodel.model import RVFuseNet  # noqa: E402
from rvmodel.targets import build_targets  # noqa: E402

KL = {"fused": loss_mod.scaled_laplace_kl, "two-part": loss_mod.two_part_laplace_kl}


def tiny_batches(config: Path, cache: str | None, workdir: Path, n: int) -> tuple[TrainConfig, list[dict]]:
    """The config and its first ``n`` training batches (its batch size, split and crop) from
    ``cache``, or from bench_stream's cache built under ``workdir``."""
    cfg = TrainConfig.from_toml(config)
    d = cfg.data
    stream = CacheStream(cache or build_cache(workdir), batch_size=d.batch_size, seed=0,
                         shuffle=d.shuffle, block_size=d.block_size, split=d.split, variants=d.variants, scenes=d.scenes,
                         crop_width=d.crop_width, crop_center_deg=d.crop_center_deg)
    loader = StreamLoader(stream)
    return cfg, [next(loader) for _ in range(n)]


def tiny_bench_setup(doc: str | None) -> tuple[argparse.Namespace, TrainConfig, list[dict]]:
    """The command line of a tiny-step benchmark (--cache, --workdir, --config, --batches,
    --rounds), one thread, and its config and batches (``tiny_batches``)."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", help="cache URL (default: bench_stream's, built under --workdir)")
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/rvfuse-bench-stream"))
    ap.add_argument("--config", type=Path, default=ROOT / "pipelines" / "configs" / "train-tiny.toml")
    ap.add_argument("--batches", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg, batches = tiny_batches(args.config, args.cache, args.workdir, args.batches)
    return args, cfg, batches


def main() -> int:
    args, cfg, batches = tiny_bench_setup(__doc__)
    d = cfg.data
    targets = [build_targets(b, min_motion_m=cfg.loss.min_motion_m) for b in batches]
    torch.manual_seed(0)
    model = RVFuseNet(cfg.model)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    with torch.no_grad():
        outputs = [model(b) for b in batches]
    n_fg = sum(int(t.fg_cell.numel()) for t in targets) / len(targets)

    def loss_only() -> None:
        for out, tg in zip(outputs, targets, strict=True):
            o = {k: v.detach().requires_grad_() for k, v in out.items()}
            loss_mod.rv_loss(o, tg, cfg.loss).total(cfg.loss.regression_weight).backward()

    def train_step() -> None:
        for b, tg in zip(batches, targets, strict=True):
            terms = loss_mod.rv_loss(model(b), tg, cfg.loss)
            opt.zero_grad()
            terms.total(cfg.loss.regression_weight).backward()
            opt.step()

    times: dict[tuple[str, str], list[float]] = {(k, w): [] for k in KL for w in ("loss", "step")}
    for r in range(args.rounds + 1):  # round 0 warms up
        for name, fn in KL.items():
            loss_mod.scaled_laplace_kl = fn  # corner_kl looks the name up at call time
            for what, run in (("loss", loss_only), ("step", train_step)):
                t0 = time.perf_counter()
                run()
                if r:
                    times[(name, what)].append((time.perf_counter() - t0) / len(batches))
    loss_mod.scaled_laplace_kl = KL["fused"]
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"batch {d.batch_size} (crop {d.crop_width}), {n_fg:.0f} foreground cells per batch; "
          f"{args.rounds} rounds x {len(batches)} batches, medians, one thread")
    print(f"{'what':<26}{'fused ms':>10}{'two-part ms':>13}{'fused / two-part':>18}")
    for what in ("loss", "step"):
        f, t = med[("fused", what)], med[("two-part", what)]
        label = "loss forward + backward" if what == "loss" else "training step"
        print(f"{label:<26}{1e3 * f:>10.1f}{1e3 * t:>13.1f}{f / t:>18.2f}")
    print(f"loss share of a step: fused {med[('fused', 'loss')] / med[('fused', 'step')]:.2f}, "
          f"two-part {med[('two-part', 'loss')] / med[('two-part', 'step')]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
