"""Build benchmark: `rvdata build` with 1 vs 2 workers, and the driver on a trainval-sized plan.

1. Scaling: the same synthetic scenes (generated once under bench/out/) are built into a
   fresh cache by `rvdata build nuscenes` subprocesses with --workers 1 and --workers 2,
   alternated (1, 2, 1, 2, ...) so machine contention hits both alike. Reported: end-to-end
   frames/s (frames / wall time of the whole command: planning, pool start-up, conversion,
   manifest), the conversion-phase frames/s (excluding planning), the ratio 2w / 1w, and
   each worker task's peak RSS from the build report, and the cores the build actually got
   (CPU seconds of the build and its workers / wall seconds): on a machine shared with
   other busy jobs (Linux autogroup fair share) 2 workers may get no more CPU than 1,
   and the ratio then says nothing about the build.
2. Memory: one scene of 5 s and one of 20 s, each built alone: a worker's peak RSS per
   task should not grow with the scene's length (one scene at a time, a sliding window of
   sweeps, one shard of samples buffered).
3. Driver: the synthetic trainval-sized metadata of bench/bench_plan.py (JSON tables only,
   no point files) goes through the real driver path (planning with the devkit, frame
   schedules, task dispatch, report, manifest) with every task failing fast on its first
   (absent) sweep file: the driver's planning time, its peak RSS, the pickled task sizes,
   and the dispatch rate (tasks/s) the driver sustains.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_build --scenes 6 --seconds 10
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.datasets import synth_dataset

REPO = Path(__file__).resolve().parent.parent

_DRIVER_CHILD = r"""
import json, pickle, resource, sys, time
from pipelines.build import BuildOptions, build_cache, resolve_config
from pipelines.tasks import PartTask
from rvdata.sources.nuscenes import plan_nuscenes
dataroot, version, out, workers = sys.argv[1:5]
config = resolve_config()
sizes = []
def planner(failures):
    plans = plan_nuscenes(dataroot, version, failures=failures)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    sizes.extend(len(pickle.dumps(PartTask(part_id="p", plan=p, config=config, cache_url=out,
                 sensor={}), protocol=pickle.HIGHEST_PROTOCOL)) for p in plans)
    sizes.append(rss)
    return plans
t = time.perf_counter()
report = build_cache(planner, source="nuscenes", config=config,
                     options=BuildOptions(out=out, workers=int(workers), quiet=True))
wall = time.perf_counter() - t
rss_after_plan = sizes.pop()
print(json.dumps({"wall_s": wall, "planning_s": report.planning_s,
                  "driver_peak_rss_mb": report.driver_peak_rss_mb,
                  "rss_after_planning_mb": rss_after_plan, "task_bytes": sizes,
                  "scenes": len(report.scenes), "failed": len(report.failed),
                  "first_error": report.failed[0].reason if report.failed else None}))
"""


def _env() -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def ensure_scenes(scenes: int, seconds: float) -> Path:
    return synth_dataset(f"build_mini_{scenes}x{seconds:g}s", scenes=scenes, seconds=seconds, seed=0,
                         version="v1.0-mini")


def build_once(root: Path, workers: int, augmentations: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench_build_") as tmp:
        out = Path(tmp) / "cache"
        cmd = [sys.executable, "-m", "pipelines.cli_rvdata", "build", "nuscenes",
               "--dataroot", str(root), "--version", "v1.0-mini", "--out", str(out),
               "--workers", str(workers), "--augmentations", str(augmentations), "--quiet"]
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, env=_env(), cwd=REPO)
        wall = time.perf_counter() - t
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        if proc.returncode != 0:
            raise SystemExit(f"build failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
        report = json.loads((out / "build_report.json").read_text())
    frames = report["summary"]["frames_converted"]
    convert_s = report["duration_s"] - report["planning_s"]
    return {
        "wall_s": wall, "frames": frames,
        "cores_used": (r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime) / wall,
        "frames_per_cpu_s": frames / (r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime),
        "driver_cpu_s": report.get("driver_cpu_s", 0.0), "fps": frames / wall, "convert_fps": frames / convert_s,
        "planning_s": report["planning_s"], "content_hash": report["content_hash"],
        "task_rss_mb": [s["peak_rss_mb"] for s in report["scenes"]],
        "driver_rss_mb": report["driver_peak_rss_mb"],
    }


def scaling(args: argparse.Namespace) -> None:
    root = ensure_scenes(args.scenes, args.seconds)
    runs: dict[int, list[dict]] = {1: [], 2: []}
    for _ in range(args.repeats):
        for w in (1, 2):
            runs[w].append(build_once(root, w, args.augmentations))
    hashes = {r["content_hash"] for rs in runs.values() for r in rs}
    best = {w: max(rs, key=lambda r: r["fps"]) for w, rs in runs.items()}
    med = {w: statistics.median(r["fps"] for r in rs) for w, rs in runs.items()}
    print(f"\n## Scaling: {args.scenes} scenes x {args.seconds:g} s, "
          f"{best[1]['frames']} frames, augmentations={args.augmentations}, "
          f"{args.repeats} alternated runs each, {os.cpu_count()} cores (shared machine)\n")
    print("| workers | wall s (best) | frames/s end-to-end (best / median) | "
          "frames/s conversion phase | planning s | task peak RSS MB (max) | cores used | "
          "frames per CPU-s | driver CPU s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for w in (1, 2):
        b = best[w]
        print(f"| {w} | {b['wall_s']:.1f} | {b['fps']:.1f} / {med[w]:.1f} | "
              f"{b['convert_fps']:.1f} | {b['planning_s']:.1f} | {max(b['task_rss_mb']):.0f} | "
              f"{b['cores_used']:.2f} | {b['frames_per_cpu_s']:.1f} | {b['driver_cpu_s']:.1f} |")
    print(f"\nratio 2 workers / 1 worker: end-to-end {best[2]['fps'] / best[1]['fps']:.2f}x "
          f"(median {med[2] / med[1]:.2f}x), conversion phase "
          f"{best[2]['convert_fps'] / best[1]['convert_fps']:.2f}x")
    print(f"identical content across all runs: {len(hashes) == 1} ({sorted(hashes)[0]})")


def memory(args: argparse.Namespace) -> None:
    """Worker peak RSS per task for short and long scenes: bounded by one scene's window."""
    rows = []
    for seconds in args.memory_seconds:
        root = ensure_scenes(1, seconds)
        r = build_once(root, 1, 0)
        rows.append((seconds, r["frames"], max(r["task_rss_mb"]), r["driver_rss_mb"]))
    print("\n## Worker memory vs scene length (1 scene, 1 worker, augmentations=0)\n")
    print("| scene s | frames | task peak RSS MB | driver peak RSS MB |")
    print("|---|---|---|---|")
    for seconds, frames, task_mb, driver_mb in rows:
        print(f"| {seconds:g} | {frames} | {task_mb:.0f} | {driver_mb:.0f} |")


def driver(args: argparse.Namespace) -> None:
    sys.path.insert(0, str(REPO))
    from bench.bench_plan import ensure_dataset

    root = ensure_dataset(args.plan_scenes, args.plan_seconds, "v1.0-trainval")
    with tempfile.TemporaryDirectory(prefix="bench_driver_") as tmp:
        proc = subprocess.run(
            [sys.executable, "-c", _DRIVER_CHILD, str(root), "v1.0-trainval",
             str(Path(tmp) / "cache"), "2"],
            capture_output=True, text=True, env=_env(), cwd=REPO)
    if proc.returncode not in (0, 1):
        raise SystemExit(f"driver run failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    d = json.loads(proc.stdout.strip().splitlines()[-1])
    sizes = d["task_bytes"]
    dispatch_s = d["wall_s"] - d["planning_s"]
    print(f"\n## Driver on a trainval-sized plan: {d['scenes']} scenes x {args.plan_seconds:g} s "
          "(metadata only: every task fails fast on its absent first sweep)\n")
    print("| planning s | RSS after planning MB | driver peak RSS MB | task pickle KB "
          "(median / max) | dispatch + report s | tasks/s dispatched |")
    print("|---|---|---|---|---|---|")
    print(f"| {d['planning_s']:.1f} | {d['rss_after_planning_mb']:.0f} | "
          f"{d['driver_peak_rss_mb']:.0f} | {statistics.median(sizes) / 1024:.0f} / "
          f"{max(sizes) / 1024:.0f} | {dispatch_s:.1f} | {d['scenes'] / dispatch_s:.0f} |")
    print(f"\nfailed as expected: {d['failed']} of {d['scenes']} "
          f"(first: {str(d['first_error'])[:160]})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--augmentations", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--plan-scenes", type=int, default=850)
    ap.add_argument("--plan-seconds", type=float, default=20.0)
    ap.add_argument("--memory-seconds", type=float, nargs="*", default=[5.0, 20.0])
    ap.add_argument("--skip-scaling", action="store_true")
    ap.add_argument("--skip-driver", action="store_true")
    args = ap.parse_args()
    if not args.skip_scaling:
        scaling(args)
    if args.memory_seconds:
        memory(args)
    if not args.skip_driver:
        driver(args)


if __name__ == "__main__":
    main()
