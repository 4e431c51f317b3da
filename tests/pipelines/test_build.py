"""`rvdata build nuscenes`: pool and Ray give the same cache, reruns are idempotent, a
SIGKILLed build resumes to the same content, --append adds scenes, another config into an
existing cache is exit 2 (unless --force), and the CLI maps errors to exit codes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipelines.build import build_nuscenes, resolve_config
from pipelines.cli_rvdata import main
from pipelines.engines import LocalPoolEngine
from pipelines.report import BuildReport, read_report
from pipelines.tasks import PartTask, convert_part, part_id_for
from rvdata.cache import list_committed_parts, open_cache
from rvdata.config import BuildConfig
from rvdata.contract import check_sample
from rvdata.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]
AUGMENTATIONS = 1  # every build in this module: variants 0 and 1


@dataclass(frozen=True)
class Built:
    url: str
    report: BuildReport


def _build(ds: Any, out: Path | str, **kwargs: Any) -> BuildReport:
    kwargs.setdefault("augmentations", AUGMENTATIONS)
    kwargs.setdefault("workers", 2)
    kwargs.setdefault("quiet", True)
    return build_nuscenes(ds.dataroot, ds.version, out=str(out), **kwargs)


def _manifest_rows(url: str) -> list[dict[str, Any]]:
    """Manifest rows by sample_id, without part_path (it names a random write attempt)."""
    rows = open_cache(url).manifest.to_pylist()
    for r in rows:
        r.pop("part_path", None)
    return sorted(rows, key=lambda r: r["sample_id"])


def _assert_same_samples(url_a: str, url_b: str, picks: int = 4) -> None:
    a, b = open_cache(url_a), open_cache(url_b)
    ids_a = a.manifest.column("sample_id").to_pylist()
    ids_b = b.manifest.column("sample_id").to_pylist()
    assert sorted(ids_a) == sorted(ids_b)
    where_b = {s: i for i, s in enumerate(ids_b)}
    for i in np.linspace(0, len(ids_a) - 1, picks).astype(int):
        sa, sb = a[int(i)], b[where_b[ids_a[int(i)]]]
        assert sa.keys() == sb.keys()
        for key in sa:
            assert np.array_equal(sa[key], sb[key]), f"{ids_a[int(i)]}: {key} differs"


@pytest.fixture(scope="module")
def pool_build(tiny_nuscenes: Any, tmp_path_factory: pytest.TempPathFactory) -> Built:
    out = tmp_path_factory.mktemp("build") / "pool"
    return Built(str(out), _build(tiny_nuscenes, out, engine="local"))


def test_pool_build_commits_every_scene(pool_build: Built, tiny_nuscenes: Any) -> None:
    report = pool_build.report
    assert report.exit_code == 0
    assert [s.scene for s in report.converted] == list(tiny_nuscenes.scene_names)
    cache = open_cache(pool_build.url)
    rows = cache.manifest.to_pylist()
    assert len(cache) == report.samples_in_manifest == sum(s.samples for s in report.converted)
    assert len(rows) == 2 * report.frames  # variant 0 and 1 of every frame
    assert len({r["sample_id"] for r in rows}) == len(rows)
    assert {r["variant"] for r in rows} == {0, 1}
    assert {r["scene"] for r in rows} == set(tiny_nuscenes.scene_names)
    sample = cache[len(cache) - 1]
    check_sample(sample, K=5, H=32, W=1088)
    assert sample["augmentation"].any() == (rows[-1]["variant"] == 1)
    for s in report.converted:
        assert s.peak_rss_mb > 50  # measured in the worker (python + numpy alone is more)
        assert s.content_hash == report.part_hashes[s.part_id]
        assert s.frames > 0
        assert s.frame_stats["frames"] == s.frames
    on_disk = read_report(pool_build.url)
    assert on_disk["exit_code"] == 0
    assert on_disk["content_hash"] == report.content_hash
    assert on_disk["summary"]["scenes_converted"] == 2
    spec = json.loads(Path(pool_build.url, "rvcache.json").read_text())
    assert spec["config"]["augmentations"] == AUGMENTATIONS
    assert "storage" not in spec["config"]


def test_workers_never_import_the_devkit(tiny_nuscenes: Any, tmp_path: Path) -> None:
    from rvdata.sources.nuscenes import plan_nuscenes

    plan = plan_nuscenes(tiny_nuscenes.dataroot, tiny_nuscenes.version)[0]
    config = BuildConfig()
    task = PartTask(part_id=part_id_for(plan.scene), plan=plan, config=config,
                    cache_url=str(tmp_path / "c"), sensor=config.sensor_spec.to_dict())
    engine = LocalPoolEngine(1)
    try:
        [result] = list(engine.run(convert_part, [task]))
    finally:
        engine.close()
    assert "nuscenes" in sys.modules  # the driver (this process) planned with the devkit
    assert result.ok, result.error
    assert not result.devkit_imported
    assert result.worker_pid != os.getpid()


@pytest.mark.slow  # Ray builds in the default suite: test_build_engines, test_build_s3
def test_ray_build_equals_pool_build(
    ray_cluster: str, pool_build: Built, tiny_nuscenes: Any, tmp_path: Path
) -> None:
    report = _build(tiny_nuscenes, tmp_path / "ray", engine="ray")
    assert report.exit_code == 0
    assert report.engine == "ray"
    assert report.part_hashes == pool_build.report.part_hashes
    assert report.content_hash == pool_build.report.content_hash
    assert _manifest_rows(str(tmp_path / "ray")) == _manifest_rows(pool_build.url)
    _assert_same_samples(str(tmp_path / "ray"), pool_build.url)


def test_rerun_skips_committed_parts_and_changes_nothing(
    pool_build: Built, tiny_nuscenes: Any
) -> None:
    manifest = Path(pool_build.url, "manifest.parquet").read_bytes()
    rows = _manifest_rows(pool_build.url)
    report = _build(tiny_nuscenes, pool_build.url)
    assert report.exit_code == 0
    assert [s.status for s in report.scenes] == ["skipped", "skipped"]
    assert all(s.reason == "already committed" for s in report.skipped)
    assert report.content_hash == pool_build.report.content_hash
    assert _manifest_rows(pool_build.url) == rows
    assert Path(pool_build.url, "manifest.parquet").read_bytes() == manifest


def _has_staged_files(out: Path) -> bool:
    return any(files for _, _, files in os.walk(out / "parts"))


def _children(pid: int) -> list[int]:
    kids: list[int] = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def _wait_gone(pids: list[int], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not any(Path(f"/proc/{p}").exists() and "Z" not in _state(p) for p in pids):
            return True
        time.sleep(0.05)
    return False


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return "X"


@pytest.mark.parametrize(
    "kill_at",
    [
        pytest.param("metadata", marks=pytest.mark.slow),  # before any part is staged
        pytest.param("staging", marks=pytest.mark.slow),  # while the first part is written
        "first_commit",  # right after the first part committed
    ],
)
def test_sigkilled_build_resumes_to_the_same_content(
    kill_at: str, pool_build: Built, tiny_nuscenes: Any, tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "pipelines.cli_rvdata", "build", "nuscenes",
           "--dataroot", tiny_nuscenes.dataroot, "--version", tiny_nuscenes.version,
           "--out", str(out), "--workers", "1", "--augmentations", str(AUGMENTATIONS),
           "--quiet"]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 180
    workers_stopped = True
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            if (out / "rvcache.json").exists() and (
                kill_at == "metadata"
                or (kill_at == "staging" and _has_staged_files(out))
                or (kill_at == "first_commit" and list_committed_parts(str(out)))
            ):
                break
            time.sleep(0.02)
        if kill_at == "first_commit":
            # SIGKILL the driver alone: its orphaned pool worker must stop on its own,
            # without committing the part it was converting.
            workers = _children(proc.pid)
            os.kill(proc.pid, signal.SIGKILL)
            workers_stopped = _wait_gone(workers, timeout_s=60)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and any pool worker left
        _, err = proc.communicate()
    assert proc.returncode == -signal.SIGKILL, err.decode()[-2000:]
    assert workers_stopped
    assert not (out / "manifest.parquet").exists()  # killed mid-build: nothing visible
    committed = list_committed_parts(str(out))
    if kill_at == "first_commit":
        assert len(committed) == 1

    report = _build(tiny_nuscenes, out, workers=1, quiet=False)
    err_text = capsys.readouterr().err
    assert report.exit_code == 0
    assert sorted(s.status for s in report.scenes).count("skipped") == len(committed)
    if kill_at == "first_commit":  # the orphaned worker aborted its staged part itself
        assert report.staged_leftovers == ()
    assert report.part_hashes == pool_build.report.part_hashes
    assert report.content_hash == pool_build.report.content_hash
    assert _manifest_rows(str(out)) == _manifest_rows(pool_build.url)
    _assert_same_samples(str(out), pool_build.url, picks=2)
    assert "frame" in err_text
    assert "scenes converted" in err_text


def test_append_adds_scenes_and_other_configs_need_force(
    pool_build: Built, tiny_nuscenes: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    first, second = tiny_nuscenes.scene_names
    out = tmp_path / "appended"
    r1 = _build(tiny_nuscenes, out, scenes=[first], workers=1)
    assert [s.scene for s in r1.converted] == [first]
    hash_first = r1.part_hashes[part_id_for(first)]
    with pytest.raises(ConfigError, match="--append"):
        _build(tiny_nuscenes, out, scenes=[second], workers=1)
    r2 = _build(tiny_nuscenes, out, scenes=[second], workers=1, append=True)
    assert [s.scene for s in r2.scenes] == [second]  # the first scene was not touched
    assert r2.part_hashes[part_id_for(first)] == hash_first
    assert r2.content_hash == pool_build.report.content_hash  # = building both at once
    assert {r["scene"] for r in _manifest_rows(str(out))} == {first, second}

    # Another config into this cache: exit 2 naming the key, nothing changed ...
    base = ["build", "nuscenes", "--dataroot", tiny_nuscenes.dataroot, "--version",
            tiny_nuscenes.version, "--scenes", first, "--out", str(out), "--workers", "1",
            "--augmentations", str(AUGMENTATIONS), "--quiet"]
    capsys.readouterr()
    assert main([*base, "--seed", "7"]) == 2
    err = capsys.readouterr().err
    assert "seed" in err
    assert "--force" in err
    assert json.loads((out / "rvcache.json").read_text())["config"]["seed"] == 0
    assert len(open_cache(str(out)).manifest) == pool_build.report.samples_in_manifest
    # ... unless forced: the cache is rebuilt from scratch with the new config.
    assert main([*base, "--seed", "7", "--force"]) == 0
    assert json.loads((out / "rvcache.json").read_text())["config"]["seed"] == 7
    assert set(list_committed_parts(str(out))) == {part_id_for(first)}
    assert set(open_cache(str(out)).manifest.column("scene").to_pylist()) == {first}


def test_cli_usage_and_config_errors_exit_2(
    tiny_nuscenes: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    common = ["--version", tiny_nuscenes.version, "--out", str(tmp_path / "x"), "--quiet"]
    assert main(["build", "nuscenes", "--dataroot", tiny_nuscenes.dataroot, "--split",
                 "no_such_split", *common]) == 2
    assert "no_such_split" in capsys.readouterr().err
    assert main(["build", "nuscenes", "--dataroot", str(tmp_path / "missing"), *common]) == 2
    assert "v1.0-mini" in capsys.readouterr().err
    assert main(["build", "nuscenes", "--dataroot", tiny_nuscenes.dataroot, "--scenes",
                 "scene-9999", *common]) == 2
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("[build]\nnum_sweeps = 1\n")
    assert main(["build", "nuscenes", "--dataroot", tiny_nuscenes.dataroot, "--config",
                 str(bad_toml), *common]) == 2
    assert "num_sweeps" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["build", "nuscenes", "--dataroot", tiny_nuscenes.dataroot, "--split", "a",
              "--scenes", "b", *common])
    assert e.value.code == 2
    (tmp_path / "notacache").mkdir()
    (tmp_path / "notacache" / "thesis.tex").write_text("precious")
    assert main(["build", "nuscenes", "--dataroot", tiny_nuscenes.dataroot, "--version",
                 tiny_nuscenes.version, "--out", str(tmp_path / "notacache"), "--force",
                 "--quiet"]) == 2
    assert (tmp_path / "notacache" / "thesis.tex").read_text() == "precious"


def test_default_config_file_is_the_documented_default() -> None:
    assert resolve_config() == BuildConfig()
    assert resolve_config(seed=3, augmentations=2) == BuildConfig(seed=3, augmentations=2)
