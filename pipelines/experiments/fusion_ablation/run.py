"""Fusion ablation (issue 11): Early / Late / Incremental Fusion on one synthetic cache.

The paper's Table II / Fig. 4 claim, tested end to end with our own pipeline:

1. synthetic nuScenes-format data (rvdata.synth, v1.0-mini names: mini_train / mini_val);
2. one cache (pipelines.build.build_nuscenes);
3. warp information loss of the held-out samples (rvdata.warp_stats), by ego speed;
4. every fusion x seed trained with the same config, data and step budget (rvmodel.train);
5. every run evaluated on the held-out split with rvmodel.evaluate.measure (the loop of
   ``rvmodel eval``), through the training crop (rvmodel.data.CroppedCache) as ``rvmodel
   eval`` does, plus the held-out loss (heldout.py);
6. the report: mean +- spread over seeds (Table II), Fig. 4 plots (improvement over the
   baseline by ego- and actor-speed bin, error bars = seed spread), the warp-loss table
   beside it, per-seed comparison (rvmodel.evaluate.compare_runs).

Every step leaves a marker and is skipped when re-run (a killed run resumes; an
interrupted training resumes from its checkpoint).

    OMP_NUM_THREADS=1 .venv/bin/python -m pipelines.experiments.fusion_ablation.run \\
        --config pipelines/experiments/fusion_ablation/config.toml

Notation: F: fusions, S: seeds, B: speed bins.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shlex
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from pipelines.experiments.fusion_ablation import report  # noqa: E402
from pipelines.experiments.fusion_ablation.experiment import HERE, Experiment  # noqa: E402
from pipelines.experiments.fusion_ablation.heldout import heldout_loss  # noqa: E402
from rvdata.errors import ConfigError  # noqa: E402
from rvmodel.data import CroppedCache  # noqa: E402

log = logging.getLogger("fusion_ablation")

__all__ = ["Experiment", "main", "run"]


def _say(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")
    os.replace(tmp, path)


# ---------------------------------------------------------------------------- steps


def make_dataset(exp: Experiment) -> Path:
    from rvdata.synth import generate_nuscenes

    root = exp.out / "nuscenes"
    marker = root / ".rvfuse-synth-done"
    if marker.exists():
        done = json.loads(marker.read_text())
        if done["synth"] != exp.synth.to_dict() or done["scenes"] != exp.scenes:
            raise ConfigError(f"{root}: made with other [synth] settings; remove it or choose another out")
        _say(f"1/6 dataset: reusing {root}")
        return root
    _say(f"1/6 dataset: {exp.scenes} synthetic scenes x {exp.synth.seconds:g} s -> {root}")
    summary = generate_nuscenes(root, scenes=exp.scenes, version=exp.version, config=exp.synth,
                                progress=lambda i, n: _say(f"    scene {i}/{n}"))
    _write_json(marker, {"synth": exp.synth.to_dict(), "scenes": exp.scenes, "summary": str(summary)})
    return root


def make_cache(exp: Experiment, dataroot: Path) -> str:
    from pipelines.build import build_nuscenes

    cache = exp.out / "cache"
    marker = exp.out / ".cache-done"
    if marker.exists():
        _say(f"2/6 cache: reusing {cache}")
        return str(cache)
    _say(f"2/6 cache: build -> {cache} ({exp.workers} workers)")
    build_nuscenes(dataroot, exp.version, out=str(cache), config_path=exp.build_config, workers=exp.workers,
                   append=cache.exists(), quiet=True)
    marker.write_text("ok\n")
    return str(cache)


def eval_indices(exp: Experiment, cache: Any) -> np.ndarray:
    """The held-out samples: [eval] splits and / or scenes, variant 0 (no augmentation)."""
    from rvmodel.data import select_samples

    idx = select_samples(cache.manifest, split=exp.eval_splits, variants=(0,), scenes=exp.eval_scenes)
    if idx.size == 0:
        raise ConfigError(f"{exp.source}: no cache sample in [eval] splits {list(exp.eval_splits)} / "
                          f"scenes {list(exp.eval_scenes)}")
    return idx[: exp.eval_max_samples] if exp.eval_max_samples else idx


def warp_loss(exp: Experiment, cache_url: str) -> dict[str, Any]:
    """Cells lost warping k -> k+1 vs k -> current, over the held-out samples (full width)."""
    from rvdata import open_cache
    from rvdata.sensors import sensor_profile
    from rvdata.warp_stats import loss_by_speed, sample_warp_loss
    from rvmodel.metrics import EvalConfig

    path = exp.out / "warp_loss.json"
    if path.exists():
        _say("3/6 warp loss: reusing")
        return json.loads(path.read_text())
    _say("3/6 warp loss: held-out samples")
    cache = open_cache(cache_url)
    idx = eval_indices(exp, cache)[:: exp.warp_every]
    ego = cache.manifest.column("ego_speed_mps").to_numpy(zero_copy_only=False)
    spec = sensor_profile(exp.synth.sensor)
    losses = [sample_warp_loss(cache[int(i)], spec, ego_speed_mps=float(ego[i])) for i in idx]
    bins = loss_by_speed(losses, EvalConfig().ego_speed_bins_mps)
    k_src = np.sum([x.source_points for x in losses], axis=0)
    doc = {
        "samples": len(losses), "every": exp.warp_every, "splits": list(exp.eval_splits),
        "scenes": list(exp.eval_scenes),
        "bins": [{**asdict(b), "high_mps": None if math.isinf(b.high_mps) else b.high_mps} for b in bins],
        "per_k": {
            "incremental_lost_fraction": (np.sum([x.incremental_lost for x in losses], axis=0) / k_src).tolist(),
            "current_lost_fraction": (np.sum([x.current_lost for x in losses], axis=0) / k_src).tolist(),
        },
    }
    _write_json(path, doc)
    return doc


def train_runs(exp: Experiment, cache_url: str, *, train_missing: bool = True) -> dict[str, Path]:
    """Train every fusion x seed (seed-major, so a seed's fusions finish together).

    train_missing=False only lists the finished runs (a partial report)."""
    from rvmodel.train import train

    runs: dict[str, Path] = {}
    todo = [(f, s) for s in exp.seeds for f in exp.fusions]
    for n, (fusion, seed) in enumerate(todo, 1):
        name = f"{fusion}-s{seed}"
        run_dir = exp.runs_dir / name
        done = run_dir / "done.json"
        if done.exists():
            _say(f"4/6 train {n}/{len(todo)} {name}: done before")
            runs[name] = run_dir
            continue
        if not train_missing:
            _say(f"4/6 train {n}/{len(todo)} {name}: not finished, left out (--report-only)")
            continue
        runs[name] = run_dir
        cfg = exp.run_config(fusion, seed)
        every = max(1, cfg.train.steps // 10)

        def progress(step: int, total: int, row: dict[str, Any], name: str = name, every: int = every) -> None:
            if step % every == 0 or step == total:
                _say(f"    {name} step {step}/{total} loss {row['loss']:.3f} ({row['samples_per_s']:.1f} samples/s)")

        _say(f"4/6 train {n}/{len(todo)} {name}: {cfg.train.steps} steps")
        t0 = time.perf_counter()
        result = train(cache_url, run_dir, cfg, resume=(run_dir / "checkpoint.pt").exists(), progress=progress)
        _write_json(done, {"steps": result.step, "wall_s": round(time.perf_counter() - t0, 1),
                           "final_loss": result.losses[-1] if result.losses else None})
    return runs


def evaluate_runs(exp: Experiment, cache_url: str, runs: dict[str, Path]) -> dict[str, dict[str, Any]]:
    from rvdata import open_cache
    from rvmodel.evaluate import load_metrics

    out: dict[str, dict[str, Any]] = {}
    cache = None
    for name, run_dir in runs.items():
        eval_dir = exp.eval_dir / name
        if _same_eval(exp, eval_dir):
            _say(f"5/6 eval {name}: done before")
        else:
            cache = cache or open_cache(cache_url)
            _say(f"5/6 eval {name}")
            evaluate_cropped(exp, cache, run_dir, eval_dir, name=name)
        out[name] = load_metrics(eval_dir)
    return out


def _same_eval(exp: Experiment, eval_dir: Path) -> bool:
    """An earlier metrics.json measured with this experiment's [eval] settings and decoding."""
    path = eval_dir / "metrics.json"
    if not path.exists():
        return False
    m = json.loads(path.read_text())
    c = m.get("config", {})
    return (tuple(c.get("ap_ious", ())) == exp.eval_ap_ious and c.get("l2_iou") == exp.eval_l2_iou
            and tuple(m.get("splits", ())) == exp.eval_splits and tuple(m.get("scenes", ())) == exp.eval_scenes
            and m.get("max_samples") == exp.eval_max_samples and "heldout_loss" in m
            and "l2_zero_motion_m" in m.get("mean", {}) and m.get("decode") == _decode_dict())


def _decode_dict() -> dict[str, Any]:
    """The decoding the evaluation uses now (a changed default re-evaluates old runs)."""
    from rvmodel.decode import DecodeConfig

    return asdict(DecodeConfig())


def evaluate_cropped(exp: Experiment, cache: Any, run_dir: Path, eval_dir: Path, *, name: str) -> dict[str, Any]:
    """rvmodel.evaluate.measure on the held-out samples seen through the training crop (as
    ``rvmodel eval`` does), plus the held-out loss; writes metrics.json."""
    import torch

    from rvmodel.checkpoint import load_model
    from rvmodel.decode import DecodeConfig
    from rvmodel.evaluate import METRICS_NAME, measure
    from rvmodel.metrics import EvalConfig

    device = "cuda" if torch.cuda.is_available() else "cpu"  # as training (rvmodel.train.Dist)
    model, cfg = load_model(run_dir, map_location=device)
    ecfg = EvalConfig(classes=tuple(range(1, cfg.model.num_classes + 1)), ap_ious=exp.eval_ap_ious,
                      l2_iou=exp.eval_l2_iou)
    dcfg = DecodeConfig()
    view = CroppedCache(cache, cfg.data.crop_width, cfg.data.crop_center_deg)
    indices = eval_indices(exp, cache)
    ego = cache.manifest.column("ego_speed_mps").to_numpy(zero_copy_only=False)
    metrics = measure(model, view, indices, ego_speed_mps=ego, decode_config=dcfg, eval_config=ecfg,
                      batch_size=exp.eval_batch_size, device=device)
    metrics["heldout_loss"] = heldout_loss(model, cfg, view, indices, ego, ecfg.ego_speed_bins_mps, device=device)
    metrics.update(name=name, checkpoint=str(run_dir), splits=list(exp.eval_splits),
                   scenes=list(exp.eval_scenes), variants=[0], max_samples=exp.eval_max_samples,
                   crop_width=cfg.data.crop_width, decode=asdict(dcfg), model=cfg.to_dict()["model"],
                   seed=cfg.train.seed, fusion=cfg.model.fusion)
    _write_json(eval_dir / METRICS_NAME, metrics)
    return metrics


def dataset_facts(exp: Experiment, cache_url: str) -> dict[str, Any]:
    from rvdata import open_cache

    cache = open_cache(cache_url)
    m = cache.manifest
    split = np.array(m.column("split").to_pylist())
    ego = m.column("ego_speed_mps").to_numpy(zero_copy_only=False)
    scene = np.array(m.column("scene").to_pylist()) if "scene" in m.column_names else None
    facts: dict[str, Any] = {"_width": int(cache.spec["shape"]["W"])}
    for s in sorted(set(split)):
        sel = split == s
        facts[s] = {"samples": int(sel.sum()), "scenes": sorted(set(scene[sel])) if scene is not None else None,
                    "ego_speed_mps": {"min": float(ego[sel].min()), "median": float(np.median(ego[sel])),
                                      "max": float(ego[sel].max()),
                                      "fraction_ge_15": float(np.mean(ego[sel] >= 15.0))}}
    ev = eval_indices(exp, cache)
    e = ego[ev]
    facts["_eval"] = {"samples": int(ev.size), "ego_speed_mps_min": round(float(e.min()), 1),
                      "max": round(float(e.max()), 1),
                      "per_ego_bin_5_10_15": np.histogram(e, [0, 5, 10, 15, np.inf])[0].tolist()}
    return facts


def complete_seeds(exp: Experiment, runs: dict[str, Path]) -> Experiment:
    """The experiment restricted to the seeds whose every fusion finished."""
    seeds = tuple(s for s in exp.seeds if all(f"{f}-s{s}" in runs for f in exp.fusions))
    if not seeds:
        raise ConfigError("no seed has all its fusions trained yet; nothing to report")
    if seeds != exp.seeds:
        _say(f"    PARTIAL report: seeds {list(seeds)} of {list(exp.seeds)}")
    return replace(exp, seeds=seeds)


def run(exp: Experiment, command: str, *, report_only: bool = False) -> dict[str, Any]:
    t0 = time.perf_counter()
    exp.out.mkdir(parents=True, exist_ok=True)
    dataroot = make_dataset(exp)
    cache_url = make_cache(exp, dataroot)
    warp = warp_loss(exp, cache_url)
    runs = train_runs(exp, cache_url, train_missing=not report_only)
    metrics = evaluate_runs(exp, cache_url, runs)
    _say(f"6/6 report -> {exp.results}")
    done = complete_seeds(exp, runs)
    doc = report.write_report(done, metrics, warp, dataset_facts(exp, cache_url), command=command,
                              wall_s=time.perf_counter() - t0, planned_seeds=exp.seeds)
    return doc


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m pipelines.experiments.fusion_ablation.run",
                                description=__doc__.splitlines()[0])
    p.add_argument("--config", type=Path, default=HERE / "config.toml")
    p.add_argument("--out", type=Path, default=None, help="work folder (default: the config's experiment.out)")
    p.add_argument("--results", type=Path, default=None, help="report folder (default: experiment.results)")
    p.add_argument("--report-only", action="store_true",
                   help="train nothing: evaluate the finished runs and report over the complete seeds")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    command = "OMP_NUM_THREADS=1 .venv/bin/python -m pipelines.experiments.fusion_ablation.run " + " ".join(
        shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    try:
        exp = Experiment.from_toml(args.config, out=args.out, results=args.results)
        doc = run(exp, command, report_only=args.report_only)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print("\n" + Path(doc["table"]).read_text(), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
