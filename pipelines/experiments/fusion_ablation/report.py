"""The fusion ablation's report: seed statistics, Table II, Fig. 4 with the warp loss beside it.

Inputs are the per-run metrics.json dicts (``<fusion>-s<seed>``) and the warp-loss
summary of run.py; outputs go to the experiment's results folder:

* ``results.md``: the command, the data, Table II (mean +- spread over seeds), the
  per-seed table, L2 at 3 s and improvement over the baseline per ego- and actor-speed
  bin (mean +- spread), the warp-loss table beside the ego-speed bins;
* ``fig4_speed_bins.png``: improvement over the baseline by actor and ego speed (bars =
  mean over seeds, error bars = min..max over seeds) and the warp loss by ego speed;
* ``seed<s>/comparison.md`` + ``seed<s>/speed_bins_l2_3s.png``: rvmodel.evaluate.compare_runs
  of each seed's runs;
* ``summary.json``: every number of the above.

Spread: half the range over seeds, (max - min) / 2 (with 2 seeds: the distance of each
seed from the mean); where some seeds have no value (no true positive in a bin) the mean
of the others is given with ``(n=...)`` instead. Improvement of a run over the baseline is taken per seed (same seed,
same data order) and then summarised over seeds.

Notation: F: fusions, S: seeds, B: speed bins.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

if TYPE_CHECKING:
    from pipelines.experiments.fusion_ablation.experiment import Experiment

LABELS = {"early": "Early Fusion", "late": "Late Fusion", "incremental": "Incremental Fusion"}
HORIZONS = ("0", "1", "3")
ZERO_MOTION_HORIZONS = ("1", "3")


def _stat(values: list[float | None]) -> dict[str, Any]:
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return {"mean": None, "spread": None, "values": values}
    return {"mean": float(np.mean(v)), "spread": float((max(v) - min(v)) / 2), "min": float(min(v)),
            "max": float(max(v)), "values": values}


def _fmt(s: dict[str, Any], scale: float, digits: int, sign: bool = False) -> str:
    if s["mean"] is None:
        return "-"
    m = f"{s['mean'] * scale:+.{digits}f}" if sign else f"{s['mean'] * scale:.{digits}f}"
    n = sum(v is not None and math.isfinite(v) for v in s["values"])
    if n < len(s["values"]):  # some seeds have no value (no true positive): no spread to give
        return f"{m} (n={n})"
    return f"{m} ± {s['spread'] * scale:.{digits}f}"


def _bin_label(lo: float, hi: float | None) -> str:
    return f"{lo:g}+" if hi is None else f"{lo:g}-{hi:g}"


def _write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def summarise(exp: Experiment, metrics: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Per fusion: headline stats over seeds; per bin: L2 at 3 s and improvement over baseline."""
    from rvmodel.metrics import relative_improvement

    out: dict[str, Any] = {"headline": {}, "bins": {}}
    for f in exp.fusions:
        ms = [metrics[f"{f}-s{s}"] for s in exp.seeds]
        out["headline"][f] = {
            **{f"ap_{t:g}": _stat([m["mean"]["ap"].get(f"{t:g}") for m in ms]) for t in exp.eval_ap_ious},
            **{f"l2_{h}s_m": _stat([m["mean"]["l2_m"].get(h) for m in ms]) for h in HORIZONS},
            **{f"zero_motion_l2_{h}s_m": _stat([m["mean"]["l2_zero_motion_m"].get(h) for m in ms])
               for h in ZERO_MOTION_HORIZONS},
            "num_gt": [sum(c["num_gt"] for c in m["classes"].values()) for m in ms],
            "num_samples": [m["num_samples"] for m in ms],
        }
    out["heldout_loss"] = {}
    for f in exp.fusions:
        hs = [metrics[f"{f}-s{s}"]["heldout_loss"] for s in exp.seeds]
        out["heldout_loss"][f] = {
            "all": {k: _stat([h["all"][k] for h in hs]) for k in ("cls", "reg")},
            "ego_speed_bins": [{"lo": b["lo"], "hi": b["hi"], "samples": b["samples"], "objects": b["objects"],
                                "reg": _stat([h["ego_speed_bins"][k]["reg"] for h in hs])}
                               for k, b in enumerate(hs[0]["ego_speed_bins"])],
        }
    for by in ("ego_speed_bins", "actor_speed_bins"):
        first = metrics[f"{exp.baseline}-s{exp.seeds[0]}"]["classes"]["1"][by]
        rows = []
        for k, b in enumerate(first):
            row: dict[str, Any] = {"lo": b["lo"], "hi": b["hi"], "l2_3s_m": {}, "zero_motion_3s_m": {},
                                   "improvement_pct": {}, "tp": {}}
            for f in exp.fusions:
                row["l2_3s_m"][f] = _stat([metrics[f"{f}-s{s}"]["classes"]["1"][by][k]["l2_m"].get("3")
                                           for s in exp.seeds])
                row["zero_motion_3s_m"][f] = _stat([
                    metrics[f"{f}-s{s}"]["classes"]["1"][by][k].get("l2_zero_motion_m", {}).get("3")
                    for s in exp.seeds])
                row["tp"][f] = [metrics[f"{f}-s{s}"]["classes"]["1"][by][k]["l2_count"].get("3", 0)
                                for s in exp.seeds]
                if f != exp.baseline:
                    row["improvement_pct"][f] = _stat([
                        relative_improvement(metrics[f"{f}-s{s}"], metrics[f"{exp.baseline}-s{s}"], by=by)[k][
                            "improvement_pct"] for s in exp.seeds])
            rows.append(row)
        out["bins"][by] = rows
    return out


def table_ii(exp: Experiment, summary: dict[str, Any]) -> str:
    ious = [f"{t:g}" for t in exp.eval_ap_ious]
    zm = [f"zero-motion {k}s (cm)" for k in ZERO_MOTION_HORIZONS]
    lines = ["| Method | " + " | ".join(f"AP_{t} (%)" for t in ious) + " | L2 0s (cm) | L2 1s (cm) | L2 3s (cm) | "
             + " | ".join(zm) + " | GT objects |",
             "|---|" + "---|" * (len(ious) + 4 + len(zm))]
    for f in exp.fusions:
        h = summary["headline"][f]
        lines.append(f"| {LABELS[f]} | " + " | ".join(_fmt(h[f"ap_{t}"], 100, 1) for t in ious) + " | " + " | ".join(
            [_fmt(h[f"l2_{k}s_m"], 100, 1) for k in HORIZONS]
            + [_fmt(h[f"zero_motion_l2_{k}s_m"], 100, 1) for k in ZERO_MOTION_HORIZONS]) + f" | {h['num_gt'][0]} |")
    return "\n".join(lines) + "\n"


def bins_table(exp: Experiment, summary: dict[str, Any], by: str, warp: dict[str, Any] | None) -> str:
    others = [f for f in exp.fusions if f != exp.baseline]
    head = ["bin (m/s)", f"TP {exp.baseline} (per seed)", *[f"L2 3s {LABELS[f]} (cm)" for f in exp.fusions],
            *[f"zero-motion 3s {LABELS[f]} (cm)" for f in exp.fusions],
            *[f"{LABELS[f]} vs {LABELS[exp.baseline]} (%)" for f in others]]
    if warp is not None:
        head += ["samples (warp)", "lost k->k+1", "lost k->current"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for k, row in enumerate(summary["bins"][by]):
        cells = [_bin_label(row["lo"], row["hi"]), "/".join(str(t) for t in row["tp"][exp.baseline])]
        cells += [_fmt(row["l2_3s_m"][f], 100, 1) for f in exp.fusions]
        cells += [_fmt(row["zero_motion_3s_m"][f], 100, 1) for f in exp.fusions]
        cells += [_fmt(row["improvement_pct"][f], 1, 1, sign=True) for f in others]
        if warp is not None:
            w = warp["bins"][k]
            n = w["source_points"]
            cells += [str(w["samples"]), f"{w['incremental_lost'] / n:.2%}" if n else "-",
                      f"{w['current_lost'] / n:.2%}" if n else "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def heldout_table(exp: Experiment, summary: dict[str, Any], warp: dict[str, Any]) -> str:
    """Held-out loss per fusion: overall, then the regression term per ego-speed bin + warp loss."""
    hl = summary["heldout_loss"]
    lines = ["| Method | cls (focal, per cell, x1e3) | reg (corner KL, per object) |", "|---|---|---|"]
    for f in exp.fusions:
        lines.append(f"| {LABELS[f]} | {_fmt(hl[f]['all']['cls'], 1e3, 2)} | {_fmt(hl[f]['all']['reg'], 1, 2)} |")
    others = [f for f in exp.fusions if f != exp.baseline]
    head = ["ego speed (m/s)", "samples", "objects", *[f"reg {LABELS[f]}" for f in exp.fusions],
            *[f"{LABELS[f]} vs {LABELS[exp.baseline]} (%)" for f in others], "lost k->k+1", "lost k->current"]
    lines += ["", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    base = hl[exp.baseline]["ego_speed_bins"]
    for k, b in enumerate(base):
        cells = [_bin_label(b["lo"], b["hi"]), str(b["samples"]), str(b["objects"])]
        cells += [_fmt(hl[f]["ego_speed_bins"][k]["reg"], 1, 2) for f in exp.fusions]
        for f in others:  # improvement per seed, as for L2: 100 (base - run) / base
            vals = [None if (r is None or bb is None or bb == 0) else 100.0 * (bb - r) / bb
                    for r, bb in zip(hl[f]["ego_speed_bins"][k]["reg"]["values"], b["reg"]["values"], strict=True)]
            cells.append(_fmt(_stat(vals), 1, 1, sign=True))
        w = warp["bins"][k]
        n = w["source_points"]
        cells += [f"{w['incremental_lost'] / n:.2%}" if n else "-", f"{w['current_lost'] / n:.2%}" if n else "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def warp_table(warp: dict[str, Any]) -> str:
    from rvdata.warp_stats import SpeedBinLoss, markdown_table

    rows = [SpeedBinLoss(**{**b, "high_mps": math.inf if b["high_mps"] is None else b["high_mps"]})
            for b in warp["bins"]]
    per_k = warp["per_k"]
    ks = range(len(per_k["incremental_lost_fraction"]))
    return (markdown_table(rows) + "\n\n| source sweep k (0 = oldest) | " + " | ".join(map(str, ks)) + " |\n|---|"
            + "---:|" * len(ks) + "\n| k->k+1 lost | " + " | ".join(f"{v:.2%}" for v in per_k["incremental_lost_fraction"])
            + " |\n| k->current lost | " + " | ".join(f"{v:.2%}" for v in per_k["current_lost_fraction"]) + " |\n")


def plot_fig4(path: Path, exp: Experiment, summary: dict[str, Any], warp: dict[str, Any]) -> Path:
    others = [f for f in exp.fusions if f != exp.baseline]
    fig = Figure(figsize=(15, 4.4), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3)
    for ax, by, title in zip(axes[:2], ("actor_speed_bins", "ego_speed_bins"), ("actor speed", "ego speed"),
                             strict=True):
        rows = summary["bins"][by]
        width = 0.8 / max(len(others), 1)
        for j, f in enumerate(others):
            st = [r["improvement_pct"][f] for r in rows]
            mean = np.array([np.nan if s["mean"] is None else s["mean"] for s in st])
            lo = np.array([np.nan if s["mean"] is None else s["mean"] - s["min"] for s in st])
            hi = np.array([np.nan if s["mean"] is None else s["max"] - s["mean"] for s in st])
            x = np.arange(len(rows)) + (j - (len(others) - 1) / 2) * width
            ax.bar(x, np.nan_to_num(mean), width=width, color=f"C{j + 1}", label=LABELS[f],
                   yerr=np.nan_to_num(np.vstack([lo, hi])), capsize=3)
            for xi, v in zip(x, mean, strict=True):
                if np.isnan(v):
                    ax.text(xi, 0, "n/a", ha="center", va="bottom", fontsize=7)
        ax.axhline(0.0, color="black", linewidth=0.8)
        ax.set_xticks(np.arange(len(rows)))
        ax.set_xticklabels([_bin_label(r["lo"], r["hi"]) for r in rows])
        ax.set_xlabel(f"{title} (m/s)")
        ax.set_ylabel(f"L2 at 3 s: improvement over {LABELS[exp.baseline]} (%)")
        ax.set_title(f"{title}; mean over seeds {list(exp.seeds)}, bars min..max", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=8)
    ax = axes[2]
    bins = warp["bins"]
    xb = np.arange(len(bins), dtype=np.float64)
    frac = lambda key: np.array([b[key] / b["source_points"] if b["source_points"] else np.nan for b in bins])  # noqa: E731
    ax.bar(xb - 0.2, 100 * np.nan_to_num(frac("incremental_lost")), width=0.4, label="k -> k+1 (Incremental)")
    ax.bar(xb + 0.2, 100 * np.nan_to_num(frac("current_lost")), width=0.4, label="k -> current (Early / Late)")
    ax.set_xticks(xb)
    ax.set_xticklabels([_bin_label(b["low_mps"], b["high_mps"]) for b in bins])
    ax.set_xlabel("ego speed (m/s)")
    ax.set_ylabel("points of sweeps k = 0..K-2 lost (%)")
    ax.set_title(f"warp information loss, {warp['samples']} held-out samples", fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fig.savefig(tmp, format="png")
    tmp.replace(path)
    return path


def write_report(exp: Experiment, metrics: dict[str, dict[str, Any]], warp: dict[str, Any],
                 facts: dict[str, Any], *, command: str, wall_s: float,
                 planned_seeds: tuple[int, ...] | None = None) -> dict[str, Any]:
    from rvmodel.evaluate import compare_runs, markdown_table

    res = exp.results
    res.mkdir(parents=True, exist_ok=True)
    summary = summarise(exp, metrics)
    per_seed = {}
    for s in exp.seeds:
        runs: dict[str, str | Path] = {f"{f}-s{s}": exp.eval_dir / f"{f}-s{s}" for f in exp.fusions}
        per_seed[s] = compare_runs(runs, res / f"seed{s}", baseline=f"{exp.baseline}-s{s}")
    fig = plot_fig4(res / "fig4_speed_bins.png", exp, summary, warp)
    tc = exp.train
    train_wall = {}
    for s in exp.seeds:
        for f in exp.fusions:
            done = exp.runs_dir / f"{f}-s{s}" / "done.json"
            if done.exists():
                train_wall[f"{f}-s{s}"] = json.loads(done.read_text())
    train_min = sum(float(d.get("wall_s") or 0.0) for d in train_wall.values()) / 60
    width = facts.pop("_width", "?")
    facts_eval = ", ".join(f"{k} {v}" for k, v in facts.pop("_eval").items())
    split_lines = "\n".join(
        f"* `{name}`: {v['samples']} samples, scenes {', '.join(v['scenes'] or [])}; ego speed "
        f"{v['ego_speed_mps']['min']:.1f}-{v['ego_speed_mps']['max']:.1f} m/s (median "
        f"{v['ego_speed_mps']['median']:.1f}, {v['ego_speed_mps']['fraction_ge_15']:.0%} at >= 15 m/s)"
        for name, v in facts.items())
    partial = planned_seeds is not None and tuple(planned_seeds) != tuple(exp.seeds)
    banner = (f"\n**PARTIAL RESULTS: only seeds {list(exp.seeds)} of the planned {list(planned_seeds or ())} "
              "finished every fusion.**\n" if partial else "")
    md = f"""# Fusion ablation on synthetic data (paper Table II / Fig. 4)
{banner}
Produced by `pipelines/experiments/fusion_ablation/run.py` (nothing here is typed by hand):

    {command}

Data: {exp.scenes} synthetic {exp.version} scenes x {exp.synth.seconds:g} s ({exp.synth.sensor}, synth seed
{exp.synth.seed}); one cache, {len(exp.seeds)} training seeds {list(exp.seeds)} per fusion, identical config
and data. Training on split `{list(tc.data.split)}` scenes `{list(tc.data.scenes)}`; evaluation (held out) on
split `{list(exp.eval_splits)}` scenes `{list(exp.eval_scenes)}` (empty = no filter). The cache by devkit split:

{split_lines}

Held-out samples: {facts_eval}

Training (each run): {tc.train.steps} steps x batch {tc.data.batch_size}, crop {tc.data.crop_width} of {width} columns
centred on sensor azimuth {tc.data.crop_center_deg:g} deg (90 = ahead; train and eval), encoder {tc.model.encoder_channels} ch, backbone {list(tc.model.backbone_channels)},
K = {tc.model.num_sweeps} sweeps. Training wall time, summed over the runs: {train_min:.1f} min; this
script run (training, evaluation and report; with --report-only the last two only): {wall_s / 60:.1f} min.

## Table II (mean ± spread over seeds; spread = half the range)

{table_ii(exp, summary)}
AP at BEV IoU {", ".join(f"{t:g}" for t in exp.eval_ap_ious)} (the paper: 0.7); L2 of the BEV centre of true
positives matched at IoU {exp.eval_l2_iou:g} (the paper and rvmodel's default: 0.5) at 0 / 1 / 3 s; zero-motion:
the L2 of the same true positives with their predicted t = 0 centre held still (rvmodel.metrics).

## Held-out loss (the training loss on the held-out samples; lower is better)

{heldout_table(exp, summary, warp)}
The regression term covers every future step of every object with a cell in the crop, so
it measures the forecast without the detection threshold or box matching (heldout.py).

## Per seed

{markdown_table({n: metrics[n] for s in exp.seeds for n in (f"{f}-s{s}" for f in exp.fusions)})}
## Fig. 4: improvement over {LABELS[exp.baseline]} by speed, warp loss beside it

![Fig. 4](fig4_speed_bins.png)

L2 at 3 s by **ego speed**, with the information lost by warping the held-out samples'
history (full {width}-column images) in the same bins:

{bins_table(exp, summary, "ego_speed_bins", warp)}
L2 at 3 s by **actor speed**:

{bins_table(exp, summary, "actor_speed_bins", None)}
## Warp information loss (rvdata.warp_stats, held-out samples, every n-th with n = {warp['every']})

{warp_table(warp)}
Per-seed comparisons (rvmodel.evaluate.compare_runs): {", ".join(f"[seed {s}](seed{s}/comparison.md)" for s in exp.seeds)}.
"""
    _write_text(res / "results.md", md)
    doc = {"command": command, "partial": partial, "planned_seeds": list(planned_seeds or exp.seeds), "wall_s": round(wall_s, 1), "data": facts, "summary": summary, "warp_loss": warp,
           "train": train_wall, "config": {"train": tc.to_dict(), "synth": exp.synth.to_dict(),
                                           "scenes": exp.scenes, "seeds": list(exp.seeds),
                                           "eval_splits": list(exp.eval_splits)},
           "per_seed": {str(k): v for k, v in per_seed.items()}, "figure": str(fig),
           "table": str(res / "results.md")}
    _write_text(res / "summary.json", json.dumps(doc, indent=2, sort_keys=True, default=str) + "\n")
    return doc
