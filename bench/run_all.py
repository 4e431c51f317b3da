"""`make bench`: every benchmark of bench/ at its documented small size, one after another.

Each benchmark measures its own baseline side by side in the same run and prints a table;
this only runs them in turn (one thread each) and stops at the first failure.

    .venv/bin/python -m bench.run_all [--only cache,range_view]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

BENCHES: dict[str, list[str]] = {
    "plan": ["-m", "bench.bench_plan", "--scenes", "850", "--seconds", "20"],
    "frames": ["-m", "bench.bench_frames", "--scenes", "2", "--seconds", "10"],
    "range_view": ["-m", "bench.bench_range_view", "--seconds", "6", "--repeats", "3"],
    "warp_loss": ["-m", "bench.bench_warp_loss", "--scenes", "4", "--seconds", "10"],
    "cache": ["-m", "bench.bench_cache", "--samples", "48", "--reads", "96"],
    "codecs": ["-m", "bench.bench_codecs", "--frames", "40", "--repeats", "3"],
    "augment": ["-m", "bench.bench_augment", "--frames", "16", "--flops"],
    "build_cpu": ["-m", "bench.bench_build_cpu", "--seconds", "6", "--repeats", "2"],
    "build": ["-m", "bench.bench_build", "--scenes", "4", "--seconds", "8"],
    "mcap": ["-m", "bench.bench_mcap", "--scenes", "2", "--seconds", "8", "--repeats", "3"],
    "stream": ["bench/bench_stream.py"],
    "loss": ["-m", "bench.bench_loss"],
    "prior": ["-m", "bench.bench_prior"],
    "eval": ["-m", "bench.bench_eval", "--repeats", "3"],
    "gpu_train": ["bench/gpu_train.py", "--smoke"],
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.run_all")
    p.add_argument("--only", default="", help=f"comma-separated subset of {','.join(BENCHES)}")
    args = p.parse_args(argv)
    names = [n for n in args.only.split(",") if n] or list(BENCHES)
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        p.error(f"unknown benchmarks {unknown}; known: {list(BENCHES)}")
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    for name in names:
        print(f"\n######## bench {name}: {' '.join(BENCHES[name])}", flush=True)
        rc = subprocess.call([sys.executable, *BENCHES[name]], env=env)
        if rc != 0:
            print(f"bench {name} failed with exit code {rc}", file=sys.stderr)
            return rc
    return 0


if __name__ == "__main__":
    sys.exit(main())
