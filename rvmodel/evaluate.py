"""``rvmodel eval``: run a trained model over a cache, decode, measure, write a report.

``evaluate(cache, checkpoint, out_dir)`` selects the cache's samples of the given splits
and variants (default: the validation splits, variant 0 = no augmentation), runs the
model in batches (no gradients), decodes every sample (rvmodel.decode) and accumulates
the metrics (rvmodel.metrics). It writes into ``out_dir``:

* ``metrics.json``: the metrics dict (AP per IoU, L2 per horizon, per-bin breakdowns, the
  evaluation and decoding configs, the checkpoint's model config, the cache and counts);
* ``table.md``: a row like the paper's Tables I-II (AP_0.7 %, L2 in cm at 0 / 1 / 3 s) with
  the zero-motion baseline of the same true positives beside it (rvmodel.metrics), then L2
  at 1 s and 3 s per actor- and ego-speed bin, each beside its zero-motion L2;
* ``bev/<index>.png``: BEV pictures (paper Fig. 5) of the first ``num_pictures`` samples.

``measure`` is the loop itself (predict, decode, accumulate), shared by ``evaluate``, the
held-out evaluation during training (rvmodel.learning_curve) and the fusion ablation.

``compare_runs`` merges several runs' metrics.json into one Markdown table and the Fig. 4
style speed-bin plots (improvement over a baseline run), for the fusion ablation.

Every file is written to a temporary name and moved into place.

Notation: B: batch, N: cells of a sample, D: detections.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rvdata.errors import ConfigError, InputError
from rvmodel.decode import DecodeConfig, Detections, decode
from rvmodel.metrics import EvalConfig, MetricAccumulator
from rvmodel.plots import plot_bev, plot_speed_bins

log = logging.getLogger(__name__)

METRICS_NAME = "metrics.json"
TABLE_NAME = "table.md"
DEFAULT_SPLITS = ("val", "mini_val")
Progress = Callable[[int, int], None]  # (samples done, total)


@dataclass(frozen=True)
class EvalResult:
    out_dir: Path
    metrics: dict[str, Any]
    pictures: tuple[Path, ...]


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def select_eval_samples(cache: Any, *, splits: Sequence[str], variants: Sequence[int],
                        max_samples: int | None = None, where: str = "cache") -> np.ndarray:
    """Cache indices of the samples to evaluate; ConfigError naming what exists otherwise."""
    from rvmodel.data import select_samples

    idx = select_samples(cache.manifest, split=tuple(splits), variants=tuple(variants))
    if idx.size == 0:
        have = sorted(set(cache.manifest.column("split").to_pylist())) if "split" in cache.manifest.column_names else []
        raise ConfigError(f"{where}: no samples with split in {list(splits)} and variant in {list(variants)}; "
                          f"the cache has splits {have}")
    return idx[:max_samples] if max_samples else idx


def predict(model: torch.nn.Module, cache: Any, indices: Sequence[int] | np.ndarray, *, decode_config: DecodeConfig,
            batch_size: int = 4, device: str | torch.device = "cpu",
            progress: Progress | None = None) -> Iterator[tuple[int, dict[str, np.ndarray], Detections]]:
    """(cache index, sample, detections) for every index, in order, model in eval mode."""
    from rvmodel.data import collate
    from rvmodel.targets import cell_predictions

    dev = torch.device(device)
    model = model.to(dev).eval()
    idx = [int(i) for i in indices]
    for start in range(0, len(idx), batch_size):
        chunk = idx[start : start + batch_size]
        samples = [cache[i] for i in chunk]
        batch = collate(samples, chunk)
        on_dev = {k: (v.to(dev) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
        with torch.no_grad():
            outputs = model(on_dev)
            preds = cell_predictions(outputs, on_dev["features"][:, -1], on_dev["valid"][:, -1])
        for i, sample, p in zip(chunk, samples, preds, strict=True):
            det = decode(p.boxes.cpu().numpy(), p.log_sigma.cpu().numpy(), p.class_prob.cpu().numpy(),
                         decode_config, points_xy=p.xy.cpu().numpy())
            yield i, sample, det
        if progress is not None:
            progress(min(start + batch_size, len(idx)), len(idx))


def measure(model: torch.nn.Module, cache: Any, indices: Sequence[int] | np.ndarray, *,
            ego_speed_mps: np.ndarray, decode_config: DecodeConfig | None = None,
            eval_config: EvalConfig | None = None, batch_size: int = 4, device: str | torch.device = "cpu",
            progress: Progress | None = None,
            on_sample: Callable[[int, int, dict[str, np.ndarray], Detections], None] | None = None,
            ) -> dict[str, Any]:
    """Predict, decode and accumulate the metrics of ``indices`` -> MetricAccumulator.compute().

    ``ego_speed_mps`` is indexed by cache index (the manifest column). ``on_sample(n, index,
    sample, detections)`` sees every sample as it is measured (pictures)."""
    acc = MetricAccumulator(eval_config or EvalConfig())
    for n, (i, sample, det) in enumerate(predict(model, cache, indices, decode_config=decode_config or DecodeConfig(),
                                                 batch_size=batch_size, device=device, progress=progress)):
        acc.add(det_boxes=det.boxes, det_scores=det.score, det_labels=det.label, boxes=sample["boxes"],
                box_valid=sample["box_valid"], box_class=sample["box_class"],
                box_num_points=sample["box_num_points"], ego_speed_mps=float(ego_speed_mps[i]))
        if on_sample is not None:
            on_sample(n, i, sample, det)
    return acc.compute()


def _fmt(v: float | None, scale: float, digits: int) -> str:
    return "-" if v is None else f"{v * scale:.{digits}f}"


def _ratio(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def markdown_table(rows: dict[str, dict[str, Any]], *, ap_iou: str = "0.7") -> str:
    """Runs -> the paper's table: AP (%) and L2 (cm) at 0, 1, 3 s (mean over classes), then the
    zero-motion L2 of the same true positives at 1 and 3 s and the ratio model / zero motion."""
    lines = [
        f"| Method | AP_{ap_iou} (%) | L2 0s (cm) | L2 1s (cm) | L2 3s (cm) | zero-motion 1s (cm) | "
        "zero-motion 3s (cm) | L2 / zero-motion 1s | L2 / zero-motion 3s | samples | GT |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in rows.items():
        mean = m["mean"]
        l2 = mean["l2_m"]
        zm, ratio = mean.get("l2_zero_motion_m", {}), mean.get("l2_vs_zero_motion", {})
        num_gt = sum(c["num_gt"] for c in m["classes"].values())
        lines.append(f"| {name} | {_fmt(mean['ap'].get(ap_iou), 100, 1)} | {_fmt(l2.get('0'), 100, 0)} | "
                     f"{_fmt(l2.get('1'), 100, 0)} | {_fmt(l2.get('3'), 100, 0)} | {_fmt(zm.get('1'), 100, 0)} | "
                     f"{_fmt(zm.get('3'), 100, 0)} | {_ratio(ratio.get('1'))} | {_ratio(ratio.get('3'))} | "
                     f"{m['num_samples']} | {num_gt} |")
    return "\n".join(lines) + "\n"


def zero_motion_table(metrics: dict[str, Any], *, class_id: int = 1, keys: Sequence[str] = ("1", "3")) -> str:
    """One run, per actor- and ego-speed bin: true positives, then L2 (cm) beside the zero-motion
    L2 (cm) of the same true positives and their ratio, at each horizon of ``keys``."""
    lines: list[str] = []
    cls = metrics["classes"][str(class_id)]
    for by, title in (("actor_speed_bins", "actor speed"), ("ego_speed_bins", "ego speed")):
        lines.append(f"\nL2 (cm) beside the zero-motion L2 (cm) of the same true positives, by {title} (m/s)\n")
        head = ["bin", *(f"TP {k}s | L2 {k}s | zero-motion {k}s | ratio {k}s" for k in keys)]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|---|" + "---|---|---|---|" * len(keys))
        for b in cls[by]:
            label = f"{b['lo']:g}+" if b["hi"] is None else f"{b['lo']:g}-{b['hi']:g}"
            cells = [label]
            for k in keys:
                cells += [str(b["l2_count"].get(k, 0)), _fmt(b["l2_m"].get(k), 100, 0),
                          _fmt(b.get("l2_zero_motion_m", {}).get(k), 100, 0),
                          _ratio(b.get("l2_vs_zero_motion", {}).get(k))]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def improvement_table(runs: dict[str, dict[str, Any]], baseline: str, *, key: str = "3",
                      class_id: int = 1) -> str:
    """Per speed bin: L2 at ``key`` s (cm) of every run / the zero-motion L2 of its own true
    positives (cm), and the improvement (%) of the L2 over ``baseline``."""
    from rvmodel.metrics import relative_improvement

    def zero(run: str, k: int) -> str:
        z = runs[run]["classes"][str(class_id)][by][k].get("l2_zero_motion_m", {}).get(key)
        return "" if z is None else f" / {100 * z:.0f}"

    lines = []
    for by, title in (("actor_speed_bins", "actor speed"), ("ego_speed_bins", "ego speed")):
        others = [n for n in runs if n != baseline]
        lines.append(f"\nL2 at {key} s (cm) / zero-motion L2 of the same true positives (cm) by {title} (m/s); "
                     f"improvement of the L2 over {baseline} in brackets\n")
        lines.append("| bin | TP | " + " | ".join([baseline, *others]) + " |")
        lines.append("|---|---|" + "---|" * (1 + len(others)))
        base_bins = runs[baseline]["classes"][str(class_id)][by]
        per_run = {n: relative_improvement(runs[n], runs[baseline], by=by, key=key, class_id=class_id)
                   for n in others}
        for k, b in enumerate(base_bins):
            label = f"{b['lo']:g}+" if b["hi"] is None else f"{b['lo']:g}-{b['hi']:g}"
            bv = b["l2_m"].get(key)
            cells = ["-" if bv is None else f"{100 * bv:.0f}{zero(baseline, k)}"]
            for n in others:
                r = per_run[n][k]
                v = "-" if r["run"] is None else f"{100 * r['run']:.0f}{zero(n, k)}"
                pct = "" if r["improvement_pct"] is None else f" ({r['improvement_pct']:+.1f}%)"
                cells.append(v + pct)
            lines.append(f"| {label} | {b['l2_count'].get(key, 0)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _run_name(checkpoint: str | Path) -> str:
    """A run is named by its directory (the checkpoint file's parent, or the run dir itself)."""
    p = Path(checkpoint).resolve()
    return p.parent.name if p.is_file() else p.name


def evaluate(
    cache_url: str,
    checkpoint: str | Path,
    out_dir: str | Path,
    *,
    splits: Sequence[str] = DEFAULT_SPLITS,
    variants: Sequence[int] = (0,),
    max_samples: int | None = None,
    decode_config: DecodeConfig | None = None,
    eval_config: EvalConfig | None = None,
    batch_size: int = 4,
    device: str = "cpu",
    num_pictures: int = 4,
    name: str | None = None,
    progress: Progress | None = None,
    crop: bool = True,
) -> EvalResult:
    """Evaluate ``checkpoint`` (a checkpoint file or run directory) on ``cache_url`` (module doc)."""
    from rvdata import open_cache
    from rvdata.render import sweep_points
    from rvmodel.checkpoint import load_model
    from rvmodel.data import CroppedCache

    dcfg = decode_config or DecodeConfig()
    ecfg = eval_config or EvalConfig()
    model, train_cfg = load_model(checkpoint, map_location=device)
    if ecfg.classes != tuple(range(1, train_cfg.model.num_classes + 1)):
        ecfg = EvalConfig(**{**asdict(ecfg), "classes": tuple(range(1, train_cfg.model.num_classes + 1))})
    cache = open_cache(cache_url)
    if crop and train_cfg.data.crop_width:
        # A model trained on a crop sees azimuth as an input: evaluate it on the same crop.
        cache = CroppedCache(cache, train_cfg.data.crop_width, train_cfg.data.crop_center_deg)
    indices = select_eval_samples(cache, splits=splits, variants=variants, max_samples=max_samples,
                                  where=cache_url)
    if "ego_speed_mps" not in cache.manifest.column_names:
        raise InputError("manifest has no ego_speed_mps column", path=cache_url)
    ego = cache.manifest.column("ego_speed_mps").to_numpy(zero_copy_only=False)
    out = Path(out_dir)
    (out / "bev").mkdir(parents=True, exist_ok=True)
    pictures: list[Path] = []

    def picture(n: int, i: int, sample: dict[str, np.ndarray], det: Detections) -> None:
        if n < num_pictures:
            xyz, _ = sweep_points(sample, -1)
            pictures.append(plot_bev(out / "bev" / f"{i:06d}.png", gt_boxes=sample["boxes"],
                                     gt_valid=sample["box_valid"], detections=det, points_xy=xyz[:, :2],
                                     title=f"sample {i}: ground truth (green), predictions (red), 1-sigma (blue)"))

    metrics = measure(model, cache, indices, ego_speed_mps=ego, decode_config=dcfg, eval_config=ecfg,
                      batch_size=batch_size, device=device, progress=progress, on_sample=picture)
    metrics.update(
        name=name or _run_name(checkpoint),
        cache=str(cache_url), checkpoint=str(checkpoint), splits=list(splits), variants=list(variants),
        decode=asdict(dcfg), model=train_cfg.to_dict()["model"],
        crop=({"width": train_cfg.data.crop_width, "center_deg": train_cfg.data.crop_center_deg}
              if crop and train_cfg.data.crop_width else None),
    )
    _write_text(out / METRICS_NAME, json.dumps(metrics, indent=2, sort_keys=True) + "\n")
    runs = {metrics["name"]: metrics}
    _write_text(out / TABLE_NAME, markdown_table(runs) + zero_motion_table(metrics, class_id=ecfg.classes[0]))
    c = metrics["mean"]
    log.info("eval: %d samples, AP_0.7 %s, L2 (m) %s, zero-motion L2 (m) %s -> %s", metrics["num_samples"],
             c["ap"].get("0.7"), c["l2_m"], c["l2_zero_motion_m"], out)
    return EvalResult(out, metrics, tuple(pictures))


def load_metrics(path: str | Path) -> dict[str, Any]:
    """metrics.json of a run (the file, or the eval directory holding it)."""
    p = Path(path)
    if p.is_dir():
        p = p / METRICS_NAME
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise InputError("metrics.json not found", path=str(p)) from None
    except ValueError as e:
        raise InputError(f"not valid JSON: {e}", path=str(p)) from None
    if not isinstance(data, dict) or "classes" not in data or "mean" not in data:
        raise InputError("not an rvmodel metrics.json (no 'classes' / 'mean')", path=str(p))
    return data


def compare_runs(runs: dict[str, str | Path] | Sequence[str | Path], out_dir: str | Path, *,
                 baseline: str | None = None, key: str = "3") -> dict[str, Any]:
    """Several runs' metrics.json -> ``comparison.md`` + Fig. 4 plots (``speed_bins_l2_<key>s.png``).

    ``runs``: name -> eval dir / metrics.json, or a list (named by each metrics.json's name).
    ``baseline``: the run the improvements are relative to (default: the first).
    """
    items = runs.items() if isinstance(runs, dict) else [(None, r) for r in runs]
    loaded: dict[str, dict[str, Any]] = {}
    for name, path in items:
        m = load_metrics(path)
        label = name or m.get("name") or Path(path).name
        if label in loaded:
            raise ConfigError(f"compare: two runs named {label!r}; pass names explicitly")
        loaded[label] = m
    if not loaded:
        raise ConfigError("compare: no runs given")
    base = baseline or next(iter(loaded))
    if base not in loaded:
        raise ConfigError(f"compare: baseline {base!r} is not one of {sorted(loaded)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _write_text(out / "comparison.md", markdown_table(loaded) + improvement_table(loaded, base, key=key))
    fig = plot_speed_bins(out / f"speed_bins_l2_{key}s.png", loaded, baseline=base, metric="l2_m", key=key)
    return {"baseline": base, "runs": list(loaded), "table": str(out / "comparison.md"), "plot": str(fig)}
