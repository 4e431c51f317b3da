"""Training RV-FuseNet by streaming an rvcache: one process, or DDP under ``torchrun``.

``train(cache_url, run_dir, cfg)`` runs ``cfg.train.steps`` optimisation steps of Adam with
the paper's exponential schedule (OptimConfig.lr_at), bf16 autocast on CUDA, and writes
into ``run_dir``:

* ``checkpoint.pt``: model, optimizer, step, data position and config (rvmodel.checkpoint),
  every ``checkpoint_every`` steps and at the end, atomically.
* ``metrics.csv``: one row per logged step: step, epoch, loss, cls_loss, reg_loss, lr,
  samples_per_s. A resumed run drops rows after its checkpoint before appending, so the
  file always reads as one uninterrupted run.
* with ``[train] eval_every`` (``--eval-every``): held-out AP / L2 / zero-motion L2 columns
  in the rows of the evaluated steps and ``learning_curve.png`` (rvmodel.learning_curve;
  rank 0 evaluates, the other ranks wait).

Resume (``resume=True``) restores everything and continues with the identical data order;
losses then match an uninterrupted run step for step (on the same device and threads).

Data parallel: when WORLD_SIZE > 1 in the environment (torchrun, or the tests' spawn),
the process group is initialised (NCCL on CUDA, gloo on CPU), each rank streams its own
batches (rvmodel.data) and the loss is normalised by the all-reduced cell and object
counts, so the loss and gradients equal those of one process on the global batch.
"""

from __future__ import annotations

import copy
import csv
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from rvdata.errors import ConfigError
from rvmodel.checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint
from rvmodel.config import TrainConfig
from rvmodel.data import CacheStream, StreamLoader
from rvmodel.learning_curve import HELDOUT_COLUMNS, HeldoutEval
from rvmodel.loss import rv_loss
from rvmodel.model import RVFuseNet
from rvmodel.targets import build_targets

log = logging.getLogger(__name__)

METRICS_NAME = "metrics.csv"
METRIC_COLUMNS = ("step", "epoch", "loss", "cls_loss", "reg_loss", "lr", "samples_per_s", *HELDOUT_COLUMNS)
Progress = Callable[[int, int, dict[str, float]], None]  # (step done, total steps, metrics)


@dataclass(frozen=True)
class Dist:
    rank: int = 0
    world_size: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    owns_group: bool = False  # this call initialised the process group and must destroy it

    @staticmethod
    def from_env() -> Dist:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        cuda = torch.cuda.is_available()
        local = int(os.environ.get("LOCAL_RANK", os.environ.get("RANK", "0")))
        device = torch.device(f"cuda:{local}") if cuda else torch.device("cpu")
        if cuda:
            torch.cuda.set_device(device)
        if world <= 1:
            return Dist(device=device)
        owns = not dist.is_initialized()
        if owns:
            dist.init_process_group(backend="nccl" if cuda else "gloo")
        return Dist(dist.get_rank(), dist.get_world_size(), device, owns)

    def all_sum(self, t: torch.Tensor) -> torch.Tensor:
        if self.world_size > 1:
            t = t.clone()
            dist.all_reduce(t)
        return t


@dataclass(frozen=True)
class TrainResult:
    run_dir: Path
    step: int  # steps completed in total
    losses: tuple[float, ...]  # global loss of each step run by this call


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v
            for k, v in batch.items()}


def _metrics_rows(path: Path, upto_step: int) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return [r for r in csv.DictReader(f) if int(r["step"]) <= upto_step]


def _rewrite_metrics(path: Path, rows: list[dict[str, str]]) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=METRIC_COLUMNS)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def train(cache_url: str, run_dir: str | Path, cfg: TrainConfig, *, resume: bool = False,
          stop_at: int | None = None, progress: Progress | None = None) -> TrainResult:
    """Train to ``cfg.train.steps`` steps (or stop early after ``stop_at``, checkpointed)."""
    run = Path(run_dir)
    ckpt_path, metrics_path = run / CHECKPOINT_NAME, run / METRICS_NAME
    env = Dist.from_env()
    try:
        return _train(cache_url, run, ckpt_path, metrics_path, cfg, env, resume, stop_at, progress)
    finally:
        if env.owns_group:
            dist.destroy_process_group()


def _train(cache_url: str, run: Path, ckpt_path: Path, metrics_path: Path, cfg: TrainConfig,
           env: Dist, resume: bool, stop_at: int | None, progress: Progress | None) -> TrainResult:
    if ckpt_path.exists() and not resume:
        raise ConfigError(f"{run}: already holds {CHECKPOINT_NAME}; pass --resume or a new --out")
    tc, dc = cfg.train, cfg.data
    torch.manual_seed(tc.seed)  # identical initial weights on every rank
    stream = CacheStream(cache_url, batch_size=dc.batch_size, rank=env.rank,
                         world_size=env.world_size, seed=tc.seed, block_size=dc.block_size,
                         shuffle=dc.shuffle, split=dc.split, variants=dc.variants,
                         scenes=dc.scenes, crop_width=dc.crop_width,
                         crop_center_deg=dc.crop_center_deg, crop_jitter_deg=dc.crop_jitter_deg,
                         augment_online=dc.augment_online,
                         storage_options=dc.storage)
    loader = StreamLoader(stream, num_workers=dc.num_workers)
    model = RVFuseNet(cfg.model).to(env.device)
    ddp: nn.Module = model
    if env.world_size > 1:
        ddp = nn.parallel.DistributedDataParallel(
            model, device_ids=[env.device.index] if env.device.type == "cuda" else None)
    opt = torch.optim.Adam(model.parameters(), lr=tc.lr_start, weight_decay=tc.weight_decay)
    ema = EMA(model, tc.ema_decay) if tc.ema_decay > 0 else None

    step = 0
    if resume and ckpt_path.exists():
        state = load_checkpoint(ckpt_path, env.device)
        saved = TrainConfig.from_dict(state["config"], source=str(ckpt_path))
        if (saved.model, saved.loss, saved.data) != (cfg.model, cfg.loss, cfg.data):
            raise ConfigError(f"{ckpt_path}: model / loss / data config differs from this run's")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        loader.load_state_dict(state["data"])
        step = int(state["step"])
        if ema is not None:
            if "ema" not in state:
                raise ConfigError(f"{ckpt_path}: has no averaged weights (\"ema\") to resume")
            ema.model.load_state_dict(state["ema"])
        log.info("train: resumed %s at step %d (epoch %d, batch %d)", run, step,
                 loader.epoch, loader.batch)
    elif resume:
        log.info("train: --resume but no checkpoint in %s; starting fresh", run)

    run.mkdir(parents=True, exist_ok=True)
    if env.rank == 0:
        _rewrite_metrics(metrics_path, _metrics_rows(metrics_path, step))

    def checkpoint() -> None:
        if env.rank == 0:
            save_checkpoint(ckpt_path, {
                "step": step, "model": model.state_dict(), "optimizer": opt.state_dict(),
                "data": loader.state_dict(), "config": cfg.to_dict(),
                **({"ema": ema.model.state_dict()} if ema is not None else {}),
            })
        if env.world_size > 1:
            dist.barrier()

    cuda = env.device.type == "cuda"
    end = tc.steps if stop_at is None else min(tc.steps, stop_at)
    losses: list[float] = []
    heldout = HeldoutEval(cache_url, cfg, device=env.device) if tc.eval_every else None
    metrics_file = metrics_path.open("a", newline="") if env.rank == 0 else None
    writer = csv.DictWriter(metrics_file, fieldnames=METRIC_COLUMNS) if metrics_file else None
    ddp.train()
    try:
        while step < end:
            t0 = time.perf_counter()
            lr = tc.lr_at(step)
            for g in opt.param_groups:
                g["lr"] = lr
            batch = to_device(next(loader), env.device)
            _check_batch(batch, cfg, step)
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=cuda):
                outputs = ddp(batch)
            terms = rv_loss(outputs, build_targets(batch, min_motion_m=cfg.loss.min_motion_m),
                            cfg.loss)
            counts = env.all_sum(torch.stack((terms.n_cells, terms.n_objects)).to(torch.float64))
            n_cells, n_objects = counts[0].clamp(min=1), counts[1].clamp(min=1)
            cls_part = terms.cls_sum / n_cells.float()
            reg_part = terms.reg_sum / n_objects.float()
            loss = cls_part + cfg.loss.regression_weight * reg_part
            opt.zero_grad(set_to_none=True)
            (loss * env.world_size).backward()  # DDP averages gradients over ranks
            if tc.grad_clip > 0:
                nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
            opt.step()
            if ema is not None:
                ema.update(model, step)
            step += 1
            parts = env.all_sum(torch.stack((loss, cls_part, reg_part)).detach().float())
            row = {"step": step, "epoch": loader.epoch, "loss": float(parts[0]),
                   "cls_loss": float(parts[1]), "reg_loss": float(parts[2]), "lr": lr,
                   "samples_per_s": dc.batch_size * env.world_size / (time.perf_counter() - t0)}
            losses.append(row["loss"])
            evaluated = heldout is not None and heldout.due(step)
            if heldout is not None and evaluated:  # held-out evaluation (rvmodel.learning_curve)
                if env.rank == 0:
                    row.update(heldout(ema.model if ema is not None else model, step))  # type: ignore[arg-type]
                    ddp.train()
                if env.world_size > 1:
                    dist.barrier()
            if writer is not None and (step % tc.log_every == 0 or step == end or evaluated):
                writer.writerow(row)
                metrics_file.flush()  # type: ignore[union-attr]
                if heldout is not None and evaluated:
                    heldout.plot(metrics_path)
            if progress is not None and env.rank == 0:
                progress(step, tc.steps, row)
            if step % tc.checkpoint_every == 0 or step == end:
                checkpoint()
    finally:
        if metrics_file is not None:
            metrics_file.close()
    return TrainResult(run, step, tuple(losses))


class EMA:
    """Exponential moving average of a model's weights (Polyak averaging, ``train.ema_decay``).

    After optimizer step n (0-based) every float parameter and buffer becomes
    ``avg + (1 - d) (w - avg)`` with ``d = min(decay, (1 + n) / (10 + n))``.
    """

    def __init__(self, model: nn.Module, decay: float) -> None:
        self.decay = decay
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: nn.Module, step: int) -> None:
        d = min(self.decay, (1 + step) / (10 + step))
        avg = [t for t in self.model.state_dict().values() if t.is_floating_point()]
        now = [t for t in model.state_dict().values() if t.is_floating_point()]
        torch._foreach_lerp_(avg, now, 1.0 - d)


def _check_batch(batch: dict[str, Any], cfg: TrainConfig, step: int) -> None:
    if step and step % 50:  # cheap, but only worth doing now and then
        return
    K, W = batch["features"].shape[1], batch["features"].shape[-1]
    if cfg.model.num_sweeps != K:
        raise ConfigError(f"model.num_sweeps = {cfg.model.num_sweeps} but the cache has K = {K}")
    if W % cfg.model.width_multiple:
        raise ConfigError(f"image width {W} is not a multiple of {cfg.model.width_multiple} "
                          f"(2 ** (scales - 1)); set data.crop_width or model.backbone_channels")
