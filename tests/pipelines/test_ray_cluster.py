"""A real Ray cluster: a build reaches a two-node cluster started outside it (``ray start
--head`` + ``ray start --address``, tests/fixtures/ray.py) with ``--ray-address``; a Ray worker
process is SIGKILLed mid-task; the task runs again elsewhere and the cache equals the local
pool build. ``rvdata gc`` then removes the dead attempt, leaving the content unchanged."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipelines.build import build_nuscenes
from pipelines.report import read_report
from rvdata.cache import open_cache
from rvdata.synth import SynthSummary, generate_nuscenes
from tests.fixtures.ray import RayClusterProcs

REPO = Path(__file__).resolve().parents[2]
VERSION = "v1.0-mini"
TASK_TITLE = b"ray::_run_in_ray_worker"  # the process title of a Ray worker running our task


def _task_workers() -> list[int]:
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/cmdline", "rb") as f:
                    if f.read().startswith(TASK_TITLE):
                        pids.append(int(entry))
            except OSError:
                continue
    return pids


@pytest.fixture(scope="module")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> SynthSummary:
    return generate_nuscenes(tmp_path_factory.mktemp("ray_nuscenes"), scenes=2, seconds=3.0,
                             seed=7, version=VERSION)


@pytest.mark.slow
def test_build_on_an_external_cluster_survives_a_killed_worker(
    external_ray_cluster: RayClusterProcs, scenes: SynthSummary, tmp_path: Path
) -> None:
    pool = build_nuscenes(scenes.dataroot, VERSION, out=str(tmp_path / "pool"), workers=2,
                          quiet=True)
    assert pool.exit_code == 0
    out = tmp_path / "ray"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    build = subprocess.Popen(
        [sys.executable, "-m", "pipelines.cli_rvdata", "build", "nuscenes", "--dataroot",
         str(scenes.dataroot), "--version", VERSION, "--out", str(out), "--engine", "ray",
         "--ray-address", external_ray_cluster.address, "--quiet"],
        cwd=REPO, env=env, stderr=subprocess.PIPE, text=True)
    killed = None
    deadline = time.monotonic() + 240
    while killed is None and time.monotonic() < deadline and build.poll() is None:
        workers = _task_workers()
        if workers:
            time.sleep(0.5)  # mid-task: reading sweeps, building samples
            try:
                os.kill(workers[0], signal.SIGKILL)
                killed = workers[0]
            except ProcessLookupError:
                continue
        time.sleep(0.05)
    _, err = build.communicate(timeout=300)
    assert killed is not None, f"no Ray task process seen; build said: {err}"
    assert build.returncode == 0, err
    report = read_report(str(out))
    assert report["engine"] == "ray"
    assert report["workers"] == 2  # both nodes' CPUs
    assert report["content_hash"] == pool.content_hash
    assert report["part_hashes"] == pool.part_hashes
    a, b = open_cache(str(out)), open_cache(pool.cache_url)
    assert len(a) == len(b)
    rows_a = sorted(a.manifest.column("sample_id").to_pylist())
    assert rows_a == sorted(b.manifest.column("sample_id").to_pylist())

    from pipelines.gc import collect_garbage

    leftovers = set(report["staged_leftovers"])
    result = collect_garbage(str(out))
    assert set(result.removed) >= leftovers
    assert read_report(str(out))["content_hash"] == pool.content_hash
    assert len(open_cache(str(out))) == len(b)
