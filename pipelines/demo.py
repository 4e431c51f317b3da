"""`make demo`: the whole product on built-in synthetic data, in a few minutes on a laptop.

synthetic nuScenes-format dataset -> cache (parallel build) -> validate -> train the tiny
RV-FuseNet -> evaluate -> pictures, then a summary of where everything is. Re-running it
reuses what exists (the dataset, committed cache parts, a finished training run).

    python -m pipelines.demo [--out demo_out] [--scenes 5] [--seconds 10] [--steps 1000]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

log = logging.getLogger("demo")

CONFIG_DIR = Path(__file__).parent / "configs"


def _step(title: str) -> float:
    print(f"\n== {title}", flush=True)
    return time.perf_counter()


class _Bar:
    """Progress fed by the (done, total, ...) callbacks of train and evaluate: a bar on a
    terminal, a plain line every 10 s in a log (pipelines.progress)."""

    def __init__(self, desc: str) -> None:
        self.desc = desc
        self.bar: Any = None

    def __call__(self, done: int, total: int, metrics: dict[str, float] | None = None) -> None:
        from pipelines.progress import Progress

        if self.bar is None:
            self.bar = Progress(total, desc=self.desc, unit="step" if metrics is not None else "sample")
        if metrics:
            self.bar.postfix(f"loss={metrics.get('loss', float('nan')):.3f}")
        self.bar.set(done)
        if done >= total:
            self.bar.close()


def run_demo(out: Path, *, scenes: int, seconds: float, steps: int, workers: int) -> dict[str, Any]:
    from pipelines.build import build_nuscenes
    from rvdata.cache import inspect_cache, validate_cache
    from rvdata.render import render_cache_sample
    from rvdata.synth import generate_nuscenes
    from rvmodel.config import TrainConfig
    from rvmodel.evaluate import evaluate
    from rvmodel.train import train

    out.mkdir(parents=True, exist_ok=True)
    dataroot, cache_url, run_dir, eval_dir = out / "nuscenes", out / "cache", out / "run", out / "eval"
    timings: dict[str, float] = {}

    t = _step(f"1/6 synthetic nuScenes v1.0-mini: {scenes} scenes x {seconds:g} s -> {dataroot}")
    done_marker = dataroot / ".rvfuse-synth-done"
    if done_marker.exists():
        print("   reusing the existing dataset")
    else:
        summary = generate_nuscenes(dataroot, scenes=scenes, seconds=seconds, seed=0)
        done_marker.write_text(json.dumps({"scenes": list(summary.scene_names)}))
        print(f"   {summary}")
    timings["synth_s"] = time.perf_counter() - t

    t = _step(f"2/6 rvdata build nuscenes -> {cache_url} ({workers} workers)")
    report = build_nuscenes(dataroot, "v1.0-mini", out=str(cache_url), workers=workers, append=cache_url.exists())
    timings["build_s"] = time.perf_counter() - t

    t = _step("3/6 rvdata validate --deep")
    validation = validate_cache(str(cache_url), deep=True)
    print(f"   {'clean' if validation.ok else 'PROBLEMS'}: {validation}")
    if not validation.ok:
        raise SystemExit(1)
    print(inspect_cache(str(cache_url)).to_text())
    timings["validate_s"] = time.perf_counter() - t

    t = _step(f"4/6 rvmodel train (tiny config, incremental fusion, {steps} steps) -> {run_dir}")
    cfg = TrainConfig.from_toml(CONFIG_DIR / "train-tiny.toml").with_overrides(
        steps=steps, eval_every=max(1, steps // 4))  # learning_curve.png: 4 held-out points
    # Train on mini_train only: the headline is measured on mini_val, never trained on.
    # Batch 2 and 1000 steps, not the recipe's batch 4 and 2000 steps: `make demo` stays within
    # 5 minutes on a 2-core CPU machine (a batch-2 step costs ~130 ms there), and the headline
    # still shows detections and forecasts well below the zero-motion baseline (README: Results).
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, split=("mini_train",), batch_size=2))
    result = train(str(cache_url), run_dir, cfg, resume=(run_dir / "checkpoint.pt").exists(),
                   progress=_Bar("train"))
    timings["train_s"] = time.perf_counter() - t

    t = _step(f"5/6 rvmodel eval -> {eval_dir}")
    ev = evaluate(str(cache_url), run_dir, eval_dir, num_pictures=4, progress=_Bar("eval"))
    timings["eval_s"] = time.perf_counter() - t

    t = _step("6/6 rvdata render")
    picture = render_cache_sample(str(cache_url), 0, out / "render_sample0.png")
    timings["render_s"] = time.perf_counter() - t

    mean = ev.metrics["mean"]
    losses = _losses(run_dir / "metrics.csv")
    summary_doc = {
        "dataset": str(dataroot),
        "cache": str(cache_url),
        "build_report": str(cache_url / "build_report.json"),
        "run": str(run_dir),
        "metrics": str(ev.out_dir / "metrics.json"),
        "pictures": [str(picture), *map(str, ev.pictures)],
        "samples": int(report.num_samples) if hasattr(report, "num_samples") else None,
        "train_result": str(result),
        "ap_0.7": mean["ap"].get("0.7"),
        "ap_0.5": mean["ap"].get("0.5"),
        "loss_first_last": losses,
        "l2_m": mean["l2_m"],
        "l2_zero_motion_m": mean.get("l2_zero_motion_m"),
        "l2_vs_zero_motion": mean.get("l2_vs_zero_motion"),
        "eval_samples": ev.metrics.get("num_samples"),
        "eval_splits": ev.metrics.get("splits"),
        "learning_curve": str(run_dir / "learning_curve.png"),
        "timings_s": {k: round(v, 1) for k, v in timings.items()},
    }
    (out / "summary.json").write_text(json.dumps(summary_doc, indent=2, default=str) + "\n")
    return summary_doc


def _fmt(v: Any, digits: int = 2) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def _headline(s: dict[str, Any]) -> str:
    """What the trained model does on the scenes it never saw, beside the zero-motion baseline."""
    l2, zm, ratio = s["l2_m"], s.get("l2_zero_motion_m") or {}, s.get("l2_vs_zero_motion") or {}
    where = f"{'/'.join(s.get('eval_splits') or [])}, {s.get('eval_samples')} samples never trained on"
    lines = [
        f"\n   headline (held out: {where}):",
        f"     detection  AP@0.5 = {_fmt(s['ap_0.5'])}, AP@0.7 = {_fmt(s['ap_0.7'])}",
    ]
    for h in ("1", "3"):
        lines.append(f"     forecast   L2 at {h} s = {_fmt(l2.get(h))} m, zero-motion baseline "
                     f"{_fmt(zm.get(h))} m (ratio {_fmt(ratio.get(h))})")
    lines.append(f"     training loss {s['loss_first_last']} (mean of the first / last 20 steps)")
    return "\n".join(lines)


def _losses(metrics_csv: Path, n: int = 20) -> tuple[float, float] | None:
    """Mean training loss of the first and the last n logged steps."""
    import csv

    rows = list(csv.DictReader(metrics_csv.open())) if metrics_csv.exists() else []
    if len(rows) < 2:
        return None
    first = [float(r["loss"]) for r in rows[:n]]
    last = [float(r["loss"]) for r in rows[-n:]]
    return round(sum(first) / len(first), 2), round(sum(last) / len(last), 2)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m pipelines.demo", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("demo_out"))
    p.add_argument("--scenes", type=int, default=5)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    s = run_demo(args.out, scenes=args.scenes, seconds=args.seconds, steps=args.steps, workers=args.workers)
    print("\n== done. Where everything is:")
    for key in ("dataset", "cache", "build_report", "run", "metrics"):
        print(f"   {key:<13} {s[key]}")
    for pic in s["pictures"]:
        print(f"   picture       {pic}")
    print(f"   learning curve {s['learning_curve']}")
    print(_headline(s))
    print(f"   timings (s): {s['timings_s']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
