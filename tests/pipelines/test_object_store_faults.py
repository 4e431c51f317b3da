"""Object-store faults survived: a build to S3 and a training stream from it, through a proxy
that answers 10 % of requests with 503, resets 5 % mid-reply (after the store did the work)
and delays 5 % (tests/fixtures/faults.py), finish with content equal to a fault-free run:
S3 access retries with backoff (rvdata.cache.layout.S3_RETRY_DEFAULTS)."""

from __future__ import annotations

import json
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipelines.build import build_nuscenes
from pipelines.cli_rvdata import main
from pipelines.report import read_report
from rvdata.synth import SynthSummary, generate_nuscenes
from tests.fixtures.faults import FaultyS3
from tests.fixtures.s3 import S3Server

REPO = Path(__file__).resolve().parents[2]
VERSION = "v1.0-mini"


@pytest.fixture(scope="module")
def one_scene(tmp_path_factory: pytest.TempPathFactory) -> SynthSummary:
    return generate_nuscenes(tmp_path_factory.mktemp("faults_nuscenes"), scenes=1, seconds=1.5,
                             seed=6, version=VERSION)


def _toml_with_storage(path: Path, storage: dict[str, Any]) -> Path:
    default = (REPO / "pipelines/configs/nuscenes.toml").read_text()
    kwargs = storage["client_kwargs"]
    path.write_text(default.replace("[build.storage]\n", (
        "[build.storage]\n"
        f"key = {json.dumps(storage['key'])}\n"
        f"secret = {json.dumps(storage['secret'])}\n"
        "[build.storage.client_kwargs]\n"
        f"endpoint_url = {json.dumps(kwargs['endpoint_url'])}\n"
        f"region_name = {json.dumps(kwargs['region_name'])}\n")))
    return path


@pytest.fixture(scope="module")
def clean_build(one_scene: SynthSummary, tmp_path_factory: pytest.TempPathFactory) -> Any:
    out = tmp_path_factory.mktemp("faults_clean") / "cache"
    return build_nuscenes(one_scene.dataroot, VERSION, out=str(out), workers=1, quiet=True)


def test_build_through_faults_equals_a_fault_free_build(
    faulty_s3: FaultyS3, one_scene: SynthSummary, clean_build: Any, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("AWS_ENDPOINT_URL", raising=False)
    config = _toml_with_storage(tmp_path / "faulty.toml", faulty_s3.storage_options)
    url = faulty_s3.server.url(uuid.uuid4().hex[:12])
    argv = ["build", "nuscenes", "--dataroot", str(one_scene.dataroot), "--version", VERSION,
            "--out", url, "--config", str(config), "--workers", "1",
            "--quiet"]
    assert main(argv) == 0
    counts = faulty_s3.plan.counts
    assert counts["error"] > 0
    assert counts["reset"] > 0
    report = read_report(url, faulty_s3.server.storage_options)  # read back fault-free
    assert report["content_hash"] == clean_build.content_hash
    assert report["part_hashes"] == clean_build.part_hashes
    from rvdata.cache import open_cache

    stored, clean = open_cache(url, **faulty_s3.server.storage_options), open_cache(clean_build.cache_url)
    assert stored.manifest.column("sample_id").to_pylist() == clean.manifest.column("sample_id").to_pylist()
    for i in range(len(clean)):
        a, b = stored[i], clean[i]
        assert all(np.array_equal(a[k], b[k]) for k in b), i


@pytest.mark.slow  # the build through the same faults is in the default suite
def test_training_stream_through_faults_equals_a_fault_free_stream(
    faulty_s3: FaultyS3, s3_server: S3Server, clean_build: Any,
) -> None:
    from rvdata.cache import open_cache
    from rvmodel.data import CacheStream

    url = s3_server.url(uuid.uuid4().hex[:12])
    fs = s3_server.filesystem()
    fs.put(clean_build.cache_url + "/", url.removeprefix("s3://") + "/", recursive=True)
    fs.invalidate_cache()
    assert len(open_cache(url, **s3_server.storage_options)) == clean_build.samples_in_manifest
    before = dict(faulty_s3.plan.counts)
    faulty = CacheStream(url, batch_size=2, seed=3, storage_options=faulty_s3.storage_options)
    direct = CacheStream(url, batch_size=2, seed=3, storage_options=s3_server.storage_options)
    n = 0
    for a, b in zip(faulty, direct, strict=True):
        assert a.keys() == b.keys()
        for key, value in a.items():
            if hasattr(value, "numpy"):
                assert np.array_equal(value.numpy(), b[key].numpy()), key
            else:
                assert value == b[key], key
        n += len(a["index"])
    assert n == clean_build.samples_in_manifest
    assert faulty_s3.plan.counts["error"] > before.get("error", 0)
    assert faulty_s3.plan.counts["reset"] > before.get("reset", 0)


def test_range_reads_retry_transient_errors_only(caplog: pytest.LogCaptureFixture) -> None:
    from rvdata.cache.layout import retry_reads

    calls: list[int] = []

    def flaky() -> bytes:
        calls.append(1)
        if len(calls) < 3:
            raise ConnectionResetError(104, "Connection reset by peer")
        return b"shard bytes"

    assert retry_reads(flaky, what="part p, shard 0", first_wait_s=0.01) == b"shard bytes"
    assert len(calls) == 3
    assert sum("retry" in r.getMessage() for r in caplog.records) == 2

    def missing() -> bytes:
        calls.append(1)
        raise FileNotFoundError("parts/p.zarr/features/c/0")

    calls.clear()
    with pytest.raises(FileNotFoundError):
        retry_reads(missing, what="part p", first_wait_s=0.01)
    assert len(calls) == 1  # a missing object is damage, not a hiccup: no retry
